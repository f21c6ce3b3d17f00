"""Pixel-level training and validation metrics of the EPOS network, computed on the stride-4 maps.

Object IoU (mean over objects present in the GT or the prediction of the batch), fragment accuracy on foreground
pixels (argmax of the GT object's fragment logits against the GT fragment) and coordinate error on foreground
(Euclidean distance between the GT fragment's predicted and GT coordinates, in mm when fragment sizes are known,
since ``x = g + h * r`` gives ``|x_pred - x_gt| = h * |r_pred - r_gt|``). Written by hand: they read the sparse
output layout of :class:`~epos_lightning.model.deeplab.EposSparseOutput`, which no metrics library knows.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from epos_lightning.model.outputs import EposSparseOutput


@dataclass
class PixelMetrics:
    """Scalar tensors, or ``None`` where undefined for the batch (no object / no foreground).

    Attributes:
        obj_iou: mean IoU over objects 1..m present in the GT or the prediction (background excluded).
        frag_acc: fraction of foreground pixels whose argmax fragment of the GT object is the GT fragment.
        coord_err: mean coordinate error at the GT fragment on foreground; mm if ``coord_err_mm`` else normalised.
        coord_err_mm: whether ``coord_err`` is in millimetres.
        pred_obj_label: (B, h, w) argmax object label (0 background).
        pixel_coord_err: (P,) per-foreground-pixel coordinate error, same unit as ``coord_err``.
        pred_frag: (P,) argmax fragment of the GT object at each foreground pixel.
        frag_hit: (P,) bool, whether that is the GT fragment.
        obj_inter, obj_union: (m,) float64 per-object intersection and union pixel counts, for accumulating a
            dataset-level IoU over batches.
    """

    obj_iou: torch.Tensor | None
    frag_acc: torch.Tensor | None
    coord_err: torch.Tensor | None
    coord_err_mm: bool
    pred_obj_label: torch.Tensor
    pixel_coord_err: torch.Tensor
    pred_frag: torch.Tensor
    frag_hit: torch.Tensor
    obj_inter: torch.Tensor
    obj_union: torch.Tensor


def object_iou_counts(pred: torch.Tensor, obj_label: torch.Tensor, num_objects: int):
    """Per-object intersection and union cell counts of a predicted and a GT label map, (m,) int64 each, over the
    cells whose GT label is an object or the background (0..m): the loss's ignore label and -1 count in neither.

    Shape:
        - pred, obj_label: (B, h, w) int64 -> (m,), (m,)
    """
    valid = (obj_label >= 0) & (obj_label <= num_objects)
    gt_v, pred_v = obj_label[valid], pred[valid]
    inter = torch.bincount(gt_v[gt_v == pred_v], minlength=num_objects + 1)[1:]
    union = (torch.bincount(gt_v, minlength=num_objects + 1)[1:] + torch.bincount(pred_v, minlength=num_objects + 1)[1:]
             - inter)
    return inter, union


@torch.no_grad()
def pixel_metrics(
    output: EposSparseOutput,
    obj_label: torch.Tensor,
    frag_label: torch.Tensor,
    frag_coords: torch.Tensor,
    fragment_sizes_mm: torch.Tensor | None = None,
) -> PixelMetrics:
    """Pixel metrics of a training-path output (``output.index`` = foreground pixels with their GT object); the IoU
    counts are :func:`object_iou_counts`'.

    Shape:
        - obj_label, frag_label: (B, h, w); frag_coords: (B, h, w, 3); fragment_sizes_mm: (m, n) or None
    """
    m = output.obj_logits.shape[1] - 1
    pred = output.obj_logits.argmax(dim=1)
    inter, union = (c.double() for c in object_iou_counts(pred, obj_label, m))
    present = union > 0
    obj_iou = (inter[present] / union[present]).mean().float() if bool(present.any()) else None

    b, k, i, j = output.index.unbind(1)
    P = output.index.shape[0]
    gt_frag = frag_label[b, i, j]
    pred_frag = output.frag_logits.argmax(dim=1)
    rows = torch.arange(P, device=gt_frag.device)
    err = (output.frag_coords[rows, gt_frag] - frag_coords[b, i, j]).norm(dim=1)
    coord_err_mm = fragment_sizes_mm is not None
    if coord_err_mm:
        err = err * fragment_sizes_mm.to(err)[k, gt_frag]
    frag_hit = pred_frag == gt_frag
    frag_acc = frag_hit.float().mean() if P else None
    coord_err = err.mean() if P else None
    return PixelMetrics(obj_iou=obj_iou, frag_acc=frag_acc, coord_err=coord_err, coord_err_mm=coord_err_mm,
                        pred_obj_label=pred, pixel_coord_err=err, pred_frag=pred_frag, frag_hit=frag_hit,
                        obj_inter=inter, obj_union=union)
