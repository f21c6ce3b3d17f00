"""Ground-truth "network" outputs: sparse outputs that reproduce a batch's GT maps exactly.

Used to measure the fitter apart from the network (how well poses come out of perfect correspondences, one per
pixel, as the GT maps assign them) and to test the inference path end to end without a trained model.
"""

from __future__ import annotations

import torch

from epos_lightning.model.deeplab import EposSparseOutput, foreground_index


def oracle_output(obj_label: torch.Tensor, frag_label: torch.Tensor, frag_coords: torch.Tensor, num_objects: int,
                  num_fragments: int, logit: float = 20.0) -> EposSparseOutput:
    """A sparse output whose softmaxes are (almost) one-hot on the GT object and fragment, with the GT coordinates.

    Shape:
        - obj_label, frag_label: (B, h, w) int64; frag_coords: (B, h, w, 3) -> rows at the foreground pixels
    """
    B, h, w = obj_label.shape
    obj_logits = torch.zeros(B, num_objects + 1, h, w, dtype=frag_coords.dtype, device=obj_label.device)
    obj_logits.scatter_(1, obj_label.clamp(0, num_objects)[:, None], logit)
    index = foreground_index(obj_label, num_objects)
    b, k, i, j = index.unbind(1)
    P = index.shape[0]
    frag_logits = torch.zeros(P, num_fragments, dtype=frag_coords.dtype, device=obj_label.device)
    frag_logits[torch.arange(P), frag_label[b, i, j]] = logit
    coords = torch.zeros(P, num_fragments, 3, dtype=frag_coords.dtype, device=obj_label.device)
    coords[torch.arange(P), frag_label[b, i, j]] = frag_coords[b, i, j]
    return EposSparseOutput(obj_logits=obj_logits, index=index, frag_logits=frag_logits, frag_coords=coords)


class OracleNet(torch.nn.Module):
    """Stands in for ``EposNet`` in ``PoseEstimator``: ``forward_infer`` returns the oracle output of the batch
    given to :meth:`set_batch`."""

    def __init__(self, num_objects: int, num_fragments: int):
        super().__init__()
        self.num_objects, self.num_fragments = num_objects, num_fragments
        self._batch: dict | None = None

    def set_batch(self, batch: dict) -> OracleNet:
        self._batch = batch
        return self

    def forward_infer(self, image: torch.Tensor, tau_a: float = 0.1) -> EposSparseOutput:
        if self._batch is None:
            raise RuntimeError("OracleNet: call set_batch(batch) first")
        b = self._batch
        return oracle_output(b["obj_label"].to(image.device), b["frag_label"].to(image.device),
                             b["frag_coords"].to(image.device), self.num_objects, self.num_fragments)
