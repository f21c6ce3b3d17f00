"""Stand-in networks for the pose estimator: a fixed output (one computed earlier), and the ground-truth "network"
whose sparse output reproduces a batch's GT maps exactly.

The oracle is used to measure the fitter apart from the network (how well poses come out of perfect
correspondences, one per pixel, as the GT maps assign them) and to test the inference path end to end without a
trained model.
"""

from __future__ import annotations

import torch

from epos_lightning.model.outputs import EposSparseOutput, foreground_index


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


class FixedOutputNet(torch.nn.Module):
    """Stands in for ``EposNet`` in ``inference.PoseEstimator``: ``forward_infer`` returns an output given
    beforehand (a network pass computed earlier, e.g. ``inference.diagnostics.network_outputs(...).infer``, or the
    GT-derived :func:`oracle_net`), moved to the images' device, so the estimator fits poses to it.

    Args:
        output: the inference-path output of the images the estimator will be called with.
        tau_a: the object threshold it was computed with, which the estimator must use; None: any (an oracle's
            one-hot object probabilities pass every threshold).
    """

    def __init__(self, output: EposSparseOutput, tau_a: float | None = None):
        super().__init__()
        self.output, self.tau_a = output, None if tau_a is None else float(tau_a)

    def forward_infer(self, image: torch.Tensor, tau_a: float = 0.1) -> EposSparseOutput:
        if self.tau_a is not None and float(tau_a) != self.tau_a:
            raise ValueError(f"tau_a: the output was computed with tau_a={self.tau_a}, the estimator asks for {tau_a}")
        if image.shape[0] != self.output.obj_logits.shape[0]:
            raise ValueError(f"image: the output is of {self.output.obj_logits.shape[0]} images, got a batch of "
                             f"{image.shape[0]}")
        o = self.output
        if o.obj_logits.device == image.device:
            return o
        return EposSparseOutput(obj_logits=o.obj_logits.to(image.device), index=o.index.to(image.device),
                                frag_logits=o.frag_logits.to(image.device), frag_coords=o.frag_coords.to(image.device))


def oracle_net(batch: dict, num_objects: int, num_fragments: int) -> FixedOutputNet:
    """The stand-in network whose output is :func:`oracle_output` of ``batch`` (its GT maps)."""
    return FixedOutputNet(oracle_output(batch["obj_label"], batch["frag_label"], batch["frag_coords"], num_objects,
                                        num_fragments))
