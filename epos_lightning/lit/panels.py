"""Image panels for TensorBoard: input, GT vs predicted object labels, GT vs predicted fragment labels, and a
coordinate-error heat map, built as RGB tensors in [0, 1] with torch only (matplotlib is not a dependency).

Written by hand: the label palette (golden-ratio hues, background black, ignore grey), the nearest-neighbour
upsampling of stride-4 maps to the input size and the blue-to-red error ramp are small and specific to the EPOS
outputs; the HSV-to-RGB conversion is kornia's.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from kornia.color import hsv_to_rgb

from epos_lightning.model.loss import IGNORE_LABEL
from epos_lightning.model.metrics import PixelMetrics
from epos_lightning.model.outputs import EposSparseOutput

_GOLDEN = (math.sqrt(5.0) - 1.0) / 2.0


def label_palette(num_labels: int, device=None) -> torch.Tensor:
    """Distinct colours for labels 0..num_labels-1; label 0 is black.

    Shape:
        - output: (num_labels, 3) in [0, 1]
    """
    idx = torch.arange(num_labels, dtype=torch.float32, device=device)
    hue = (idx * _GOLDEN % 1.0) * 2 * math.pi
    sat = torch.full_like(idx, 0.75)
    val = torch.where(idx % 2 == 0, 0.95, 0.7)
    rgb = hsv_to_rgb(torch.stack([hue, sat, val], dim=0).view(1, 3, -1, 1)).view(3, -1).t()
    rgb[0] = 0.0
    return rgb


def colorize_labels(label: torch.Tensor, num_labels: int, ignore_index: int = IGNORE_LABEL) -> torch.Tensor:
    """Colour a label map; ``ignore_index`` and out-of-range labels are grey.

    Shape:
        - label: (h, w) int64 -> (3, h, w)
    """
    palette = torch.cat([label_palette(num_labels, label.device), torch.full((1, 3), 0.5, device=label.device)])
    safe = torch.where((label >= 0) & (label < num_labels) & (label != ignore_index), label, num_labels)
    return palette[safe].permute(2, 0, 1)


def heat_map(values: torch.Tensor, mask: torch.Tensor, vmax: float | None = None) -> torch.Tensor:
    """Blue (0) to red (``vmax``, default the maximum) heat map of ``values`` where ``mask``; black elsewhere.

    Shape:
        - values, mask: (h, w) -> (3, h, w)
    """
    v = values.float()
    top = float(v[mask].max()) if vmax is None and bool(mask.any()) else (vmax or 1.0)
    t = (v / max(top, 1e-12)).clamp(0, 1)
    hsv = torch.stack([(1 - t) * (4 * math.pi / 3), torch.ones_like(t), torch.ones_like(t)], dim=0)
    rgb = hsv_to_rgb(hsv.unsqueeze(0))[0]
    return rgb * mask.to(rgb)


def _up(img: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
    return F.interpolate(img.unsqueeze(0), size=size, mode="nearest")[0]


@torch.no_grad()
def epos_panels(
    batch: dict[str, torch.Tensor],
    output: EposSparseOutput,
    metrics: PixelMetrics,
    num_fragments: int,
    sample: int = 0,
) -> dict[str, torch.Tensor]:
    """Panels of one sample of a training-path output, keyed by tag, each (3, H, W') in [0, 1].

    ``obj_labels`` and ``frag_labels`` are GT (left) next to prediction (right); fragment predictions are the GT
    object's argmax fragment at foreground pixels. ``coord_err`` is the error at the GT fragment (mm if fragment
    sizes are known), scaled to its maximum.
    """
    image = batch["image"][sample].detach().float().clamp(0, 1)
    size = tuple(image.shape[-2:])
    obj_gt = batch["obj_label"][sample]
    h, w = obj_gt.shape
    m = output.obj_logits.shape[1] - 1
    obj_pred = metrics.pred_obj_label[sample]

    rows = output.index[:, 0] == sample
    _, _, i, j = output.index[rows].unbind(1)
    fg = torch.zeros(h, w, dtype=torch.bool, device=obj_gt.device)
    fg[i, j] = True
    frag_gt = torch.zeros(h, w, dtype=torch.long, device=obj_gt.device)
    frag_pred = torch.zeros_like(frag_gt)
    frag_gt[i, j] = batch["frag_label"][sample][i, j] + 1
    frag_pred[i, j] = metrics.pred_frag[rows] + 1
    err = torch.zeros(h, w, device=obj_gt.device)
    err[i, j] = metrics.pixel_coord_err[rows].float()

    def pair(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
        return torch.cat([_up(a, size), _up(b, size)], dim=-1)

    return {
        "input": image,
        "obj_labels": pair(colorize_labels(obj_gt, m + 1), colorize_labels(obj_pred, m + 1)),
        "frag_labels": pair(colorize_labels(frag_gt, num_fragments + 1), colorize_labels(frag_pred, num_fragments + 1)),
        "coord_err": _up(heat_map(err, fg), size),
    }
