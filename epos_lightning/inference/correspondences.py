"""Many-to-many 2D-3D correspondences from the network outputs (paper Sec. 3.2, "Establishing Correspondences").

For every object i and output pixel u with a_i(u) > tau_a (a per-object threshold, not an argmax), u is linked to
every fragment j with b_ij(u) / max_k b_ik(u) > tau_b; the 3D point is x = g_ij + h_ij * r_ij(u) (mm, model
frame), the 2D point the centre of u at input resolution under the project's stride rule, the confidence
s = a_i(u) * b_ij(u). Everything stays on the outputs' device and batched over images; grouping into fitting
problems (one per image and object) pads to the largest problem. Written by hand: no library has this step.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from epos_lightning.geometry.camera import cell_center
from epos_lightning.model.outputs import EposSparseOutput
from epos_lightning.utils import check_shape


@dataclass
class Correspondences:
    """Flat correspondences of a batch (C rows).

    Attributes:
        batch: (C,) image index; obj: (C,) object index; frag: (C,) fragment index.
        pixel_id: (C,) int64 output-pixel id ``i * w + j`` (alternatives at one pixel share it).
        points_2d: (C, 2) px at input resolution; points_3d: (C, 3) mm in the model frame.
        confidence: (C,) s = a * b; obj_prob: (C,) a; frag_prob: (C,) b.
    """

    batch: torch.Tensor
    obj: torch.Tensor
    frag: torch.Tensor
    pixel_id: torch.Tensor
    points_2d: torch.Tensor
    points_3d: torch.Tensor
    confidence: torch.Tensor
    obj_prob: torch.Tensor
    frag_prob: torch.Tensor

    def __len__(self) -> int:
        return int(self.batch.shape[0])

    def select(self, mask: torch.Tensor) -> Correspondences:
        return Correspondences(**{k: v[mask] for k, v in self.__dict__.items()})


def establish_correspondences(output: EposSparseOutput, fragment_centers: torch.Tensor,
                              fragment_sizes: torch.Tensor, stride: int = 4, tau_a: float = 0.1,
                              tau_b: float = 0.5, use_regression: bool = True) -> Correspondences:
    """Correspondences of an inference-path output (rows of ``output.index`` are the (pixel, object) pairs).

    Args:
        output: from ``EposNet.forward_infer`` (or any sparse output whose rows should be considered).
        fragment_centers: (m, n, 3) g in mm; fragment_sizes: (m, n) h in mm.
        stride: output stride (pixel centres follow ``geometry.camera``'s rule).
        tau_a: object-probability threshold (strict >); rows below it are dropped.
        tau_b: relative fragment-probability threshold (strict >).
        use_regression: if False, the fragment centres replace the regressed points (the paper's ablation).
    """
    m = output.obj_logits.shape[1] - 1
    n = output.frag_logits.shape[1] if output.frag_logits.ndim == 2 else fragment_centers.shape[1]
    check_shape(fragment_centers, "fragment_centers", f"{m} {n} 3")
    check_shape(fragment_sizes, "fragment_sizes", f"{m} {n}")
    b, k, i, j = output.index.unbind(1)
    w = output.obj_logits.shape[-1]
    a = output.obj_logits.softmax(dim=1)[b, k + 1, i, j]  # (P,)
    bprob = output.frag_logits.softmax(dim=1)  # (P, n)
    rel = bprob / bprob.amax(dim=1, keepdim=True)
    keep = (rel > tau_b) & (a > tau_a)[:, None]
    row, frag = keep.nonzero(as_tuple=True)
    obj = k[row]
    g = fragment_centers.to(output.frag_coords)[obj, frag]
    if use_regression:
        h = fragment_sizes.to(output.frag_coords)[obj, frag]
        xyz = g + h[:, None] * output.frag_coords[row, frag]
    else:
        xyz = g
    uv = torch.stack([cell_center(j[row], stride), cell_center(i[row], stride)], dim=1).to(xyz.dtype)
    return Correspondences(batch=b[row], obj=obj, frag=frag, pixel_id=i[row] * w + j[row], points_2d=uv,
                           points_3d=xyz, confidence=a[row] * bprob[row, frag], obj_prob=a[row],
                           frag_prob=bprob[row, frag])


@dataclass
class FittingProblems:
    """Correspondences grouped per (image, object), padded to N: the inputs of ``fitting.fit_poses``.

    Attributes:
        image: (Q,) image index and obj: (Q,) object index of each problem.
        points_2d (Q, N, 2), points_3d (Q, N, 3), confidences (Q, N), pixel_ids (Q, N), valid (Q, N).
    """

    image: torch.Tensor
    obj: torch.Tensor
    points_2d: torch.Tensor
    points_3d: torch.Tensor
    confidences: torch.Tensor
    pixel_ids: torch.Tensor
    valid: torch.Tensor


def group_problems(corr: Correspondences, problems: list[tuple[int, int]],
                   max_correspondences: int | None = None) -> FittingProblems:
    """Pad the correspondences of each requested (image, object) problem; with a cap, keep the highest s first.

    Within a problem rows are ordered by descending confidence (PROSAC order).
    """
    device = corr.points_3d.device
    Q = len(problems)
    rows = []
    for b, k in problems:
        idx = torch.nonzero((corr.batch == b) & (corr.obj == k), as_tuple=True)[0]
        idx = idx[torch.argsort(corr.confidence[idx], descending=True, stable=True)]
        if max_correspondences is not None:
            idx = idx[:max_correspondences]
        rows.append(idx)
    N = max([len(r) for r in rows], default=0)
    dt = corr.points_3d.dtype
    out = FittingProblems(
        image=torch.tensor([p[0] for p in problems], dtype=torch.int64, device=device),
        obj=torch.tensor([p[1] for p in problems], dtype=torch.int64, device=device),
        points_2d=torch.zeros(Q, N, 2, dtype=dt, device=device),
        points_3d=torch.zeros(Q, N, 3, dtype=dt, device=device),
        confidences=torch.zeros(Q, N, dtype=dt, device=device),
        pixel_ids=torch.full((Q, N), -1, dtype=torch.int64, device=device),
        valid=torch.zeros(Q, N, dtype=torch.bool, device=device))
    for q, idx in enumerate(rows):
        c = len(idx)
        out.points_2d[q, :c] = corr.points_2d[idx]
        out.points_3d[q, :c] = corr.points_3d[idx]
        out.confidences[q, :c] = corr.confidence[idx]
        out.pixel_ids[q, :c] = corr.pixel_id[idx]
        out.valid[q, :c] = True
    return out
