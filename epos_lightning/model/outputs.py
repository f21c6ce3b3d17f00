"""The network's outputs: the dense one, the sparse one with fragment heads at chosen (image, object, pixel) rows,
and the two row choices (the GT foreground in training, the confident objects at inference). Written by hand: the
EPOS output layout is this project's."""

from __future__ import annotations

from dataclasses import dataclass

import torch

from epos_lightning.utils import check_shape


@dataclass
class EposOutput:
    """Dense network output at stride 4 (h = H/4, w = W/4).

    Attributes:
        obj_logits: (B, m+1, h, w), channel 0 background, channel k+1 object k.
        frag_logits: (B, m, n, h, w), softmax over n separately per object.
        frag_coords: (B, m, n, 3, h, w), fragment coordinates (x - g) / h_frag, linear.
    """

    obj_logits: torch.Tensor
    frag_logits: torch.Tensor
    frag_coords: torch.Tensor


@dataclass
class EposSparseOutput:
    """Network output with fragment heads evaluated only at chosen (image, object, pixel) triples.

    In training the rows are the foreground pixels with their GT object (:func:`foreground_index`); at inference,
    every (pixel, object) whose object probability exceeds tau_a (:func:`confident_index`).

    Attributes:
        obj_logits: (B, m+1, h, w), dense (it is small).
        index: (P, 4) int64 rows ``[b, k, i, j]``: image b, object k in 0..m-1, output row i, column j.
        frag_logits: (P, n) fragment logits of object k at that pixel.
        frag_coords: (P, n, 3) fragment coordinates of object k at that pixel, for all n fragments.
    """

    obj_logits: torch.Tensor
    index: torch.Tensor
    frag_logits: torch.Tensor
    frag_coords: torch.Tensor

    def float(self) -> EposSparseOutput:
        """The same output with float32 logits and coordinates (a mixed-precision pass gives 16-bit ones)."""
        return EposSparseOutput(obj_logits=self.obj_logits.float(), index=self.index,
                                frag_logits=self.frag_logits.float(), frag_coords=self.frag_coords.float())


def foreground_index(obj_label: torch.Tensor, num_objects: int) -> torch.Tensor:
    """Rows ``[b, k, i, j]`` of the foreground pixels (1 <= label <= m) with their GT object k = label - 1.

    Background (0) and ignore (255, or anything above m) are excluded. Rows are in (b, i, j) raster order.

    Shape:
        - obj_label: (B, h, w) int64 -> (P, 4) int64
    """
    check_shape(obj_label, "obj_label", "B h w")
    fg = (obj_label >= 1) & (obj_label <= num_objects)
    bij = torch.nonzero(fg)
    k = obj_label[bij[:, 0], bij[:, 1], bij[:, 2]] - 1
    return torch.stack([bij[:, 0], k, bij[:, 1], bij[:, 2]], dim=1)


def confident_index(obj_logits: torch.Tensor, tau_a: float = 0.1) -> torch.Tensor:
    """Rows ``[b, k, i, j]`` of every (pixel, object) with softmax probability of object k above ``tau_a``.

    A pixel can appear for several objects (the paper's per-object threshold, not an argmax). Rows are in
    (b, k, i, j) order.

    Shape:
        - obj_logits: (B, m+1, h, w) -> (P, 4) int64
    """
    check_shape(obj_logits, "obj_logits", "B C h w")
    prob = torch.softmax(obj_logits, dim=1)[:, 1:]
    return torch.nonzero(prob > tau_a)


def gather_dense(output: EposOutput, index: torch.Tensor) -> EposSparseOutput:
    """Slice a dense output at the rows of ``index`` (the reference the sparse heads are tested against).

    Shape:
        - index: (P, 4) -> EposSparseOutput with frag_logits (P, n), frag_coords (P, n, 3)
    """
    check_shape(index, "index", "P 4")
    b, k, i, j = index.unbind(1)
    return EposSparseOutput(
        obj_logits=output.obj_logits,
        index=index,
        frag_logits=output.frag_logits[b, k, :, i, j],
        frag_coords=output.frag_coords[b, k, :, :, i, j],
    )
