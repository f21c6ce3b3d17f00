"""The epoch-level pixel metrics of validation and test as a ``torchmetrics.Metric``: counts summed over batches and
ranks (``dist_reduce_fx="sum"``), so that the object IoU is a dataset-level one and every rank takes part in the
same reduction even when its batches lack foreground. Written by hand: only which counts are kept; the summing
across ranks is torchmetrics'.
"""

from __future__ import annotations

import torch
from torchmetrics import Metric

from epos_lightning.model import PixelMetrics


class PixelMetricSums(Metric):
    """Per-object intersection and union pixel counts, correct-fragment and foreground pixel counts, and the summed
    coordinate error of the batches seen since the last ``reset``.

    ``compute()`` gives ``obj_iou`` (mean over the objects present in the GT or the prediction), ``frag_acc`` and
    ``coord_err`` (the unit of the batches' :class:`~epos_lightning.model.PixelMetrics`); a metric that is undefined
    (no object, no foreground pixel) is left out.
    """

    full_state_update = False

    def __init__(self, num_objects: int):
        super().__init__()
        for name, shape in (("obj_inter", (num_objects,)), ("obj_union", (num_objects,)), ("frag_correct", ()),
                            ("foreground", ()), ("coord_err_sum", ())):
            self.add_state(name, default=torch.zeros(shape, dtype=torch.float64), dist_reduce_fx="sum")

    def update(self, metrics: PixelMetrics) -> None:
        self.obj_inter += metrics.obj_inter.to(self.obj_inter)
        self.obj_union += metrics.obj_union.to(self.obj_union)
        self.frag_correct += metrics.frag_hit.sum().to(self.frag_correct)
        self.foreground += metrics.frag_hit.numel()
        self.coord_err_sum += metrics.pixel_coord_err.sum().to(self.coord_err_sum)

    def compute(self) -> dict[str, torch.Tensor]:
        out = {}
        present = self.obj_union > 0
        if bool(present.any()):
            out["obj_iou"] = (self.obj_inter[present] / self.obj_union[present]).mean().float()
        if self.foreground > 0:
            out["frag_acc"] = (self.frag_correct / self.foreground).float()
            out["coord_err"] = (self.coord_err_sum / self.foreground).float()
        return out
