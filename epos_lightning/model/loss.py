"""The EPOS three-part training loss (paper Sec. 3.2 "Network Training"), normalised as the authors' code does.

``L = E_obj + lambda1 * E_frag + lambda2 * H_coord`` where

* ``E_obj`` is the softmax cross-entropy over objects + background, *summed* over pixels and divided by the number
  of all pixels of the batch; ignored pixels (label 255) contribute 0 but count in the denominator;
* ``E_frag`` is the cross-entropy over the GT object's n fragment logits, averaged over foreground pixels;
* ``H_coord`` is the Huber loss (delta 1) between the GT object's GT-fragment predicted coordinates and the GT
  coordinates (x - g) / h, averaged over foreground pixels x 3 components.

The cross-entropy and Huber primitives are torch's; the normalisation, the selection of the GT object's outputs and
the empty-foreground case (terms are 0, never NaN, and stay connected to the graph) are written here.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F

from epos_lightning.model.outputs import EposSparseOutput
from epos_lightning.utils import check_shape

IGNORE_LABEL = 255


@dataclass
class EposLossTerms:
    """Loss terms, all scalar tensors.

    Attributes:
        total: ``obj + lambda1 * frag + lambda2 * coord`` (the value to minimise).
        obj: object cross-entropy (unweighted).
        frag: fragment cross-entropy on foreground (unweighted).
        coord: Huber coordinate loss on foreground, per component (unweighted).
        num_fg: number of foreground pixels in the batch (int64).
    """

    total: torch.Tensor
    obj: torch.Tensor
    frag: torch.Tensor
    coord: torch.Tensor
    num_fg: torch.Tensor


def check_obj_label(obj_label: torch.Tensor, num_objects: int, ignore_index: int = IGNORE_LABEL) -> None:
    """Raise ``ValueError`` unless every label is 0..m or ``ignore_index``."""
    bad = (obj_label < 0) | ((obj_label > num_objects) & (obj_label != ignore_index))
    if bool(bad.any()):
        values = torch.unique(obj_label[bad])[:5].tolist()
        raise ValueError(f"obj_label: expected values 0..{num_objects} or {ignore_index}, got e.g. {values}")


def epos_loss(
    output: EposSparseOutput,
    obj_label: torch.Tensor,
    frag_label: torch.Tensor,
    frag_coords: torch.Tensor,
    lambda1: float = 1.0,
    lambda2: float = 100.0,
    huber_delta: float = 1.0,
    ignore_index: int = IGNORE_LABEL,
) -> EposLossTerms:
    """The three-part EPOS loss.

    ``output.index`` must hold the foreground pixels with their GT object (as built by
    :func:`~epos_lightning.model.deeplab.foreground_index`, i.e. by ``EposNet.forward_train`` or
    ``gather_dense(dense, foreground_index(obj_label, m))``).

    Shape:
        - output.obj_logits: (B, m+1, h, w); output.index: (P, 4); output.frag_logits: (P, n);
          output.frag_coords: (P, n, 3)
        - obj_label: (B, h, w) int64, 0 background, k+1 object k, ``ignore_index`` ignored
        - frag_label: (B, h, w) int64 GT fragment 0..n-1 (read at foreground pixels only)
        - frag_coords: (B, h, w, 3) GT fragment coordinates (read at foreground pixels only)
    """
    sizes = check_shape(output.obj_logits, "output.obj_logits", "B C h w")
    B, h, w = sizes["B"], sizes["h"], sizes["w"]
    check_shape(obj_label, "obj_label", f"{B} {h} {w}")
    check_shape(frag_label, "frag_label", f"{B} {h} {w}")
    check_shape(frag_coords, "frag_coords", f"{B} {h} {w} 3")
    P = check_shape(output.index, "output.index", "P 4")["P"]
    n = check_shape(output.frag_logits, "output.frag_logits", f"{P} n")["n"]
    check_shape(output.frag_coords, "output.frag_coords", f"{P} {n} 3")
    check_obj_label(obj_label, sizes["C"] - 1, ignore_index)

    obj = F.cross_entropy(output.obj_logits, obj_label, ignore_index=ignore_index, reduction="sum")
    obj = obj / obj_label.numel()

    b, _, i, j = output.index.unbind(1)
    gt_frag = frag_label[b, i, j]
    if P and bool(((gt_frag < 0) | (gt_frag >= n)).any()):
        raise ValueError(f"frag_label: expected fragment indices 0..{n - 1} at foreground pixels, "
                         f"got range {int(gt_frag.min())}..{int(gt_frag.max())}")
    frag = F.cross_entropy(output.frag_logits, gt_frag, reduction="sum") / max(P, 1)

    rows = torch.arange(P, device=gt_frag.device)
    pred_xyz = output.frag_coords[rows, gt_frag]  # (P, 3): the GT fragment's prediction
    coord = F.huber_loss(pred_xyz, frag_coords[b, i, j], delta=huber_delta, reduction="sum") / max(3 * P, 1)

    total = obj + lambda1 * frag + lambda2 * coord
    return EposLossTerms(total=total, obj=obj, frag=frag, coord=coord,
                         num_fg=torch.tensor(P, device=obj.device))
