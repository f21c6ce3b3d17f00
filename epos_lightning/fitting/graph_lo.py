"""Spatially coherent inliers for the optional graph local optimisation: a batched mean-field stand-in for
GC-RANSAC's s-t graph cut on the 5D neighbourhood graph ``[u, v, 0.1 x, 0.1 y, 0.1 z]`` (radius ``tau_d``).

Written by hand on torch: no library has a batched graph cut.
"""

from __future__ import annotations

import torch

from epos_lightning.fitting.kernels import Problems, gather_rows
from epos_lightning.fitting.quality import pixel_min, soft_support


def neighbour_lists(u: torch.Tensor, X: torch.Tensor, valid: torch.Tensor, candidates: torch.Tensor, radius: float,
                    k: int):
    """Up to ``k`` neighbours within ``radius`` of each candidate correspondence in the 5D descriptor space
    ``[u, v, 0.1 x, 0.1 y, 0.1 z]``.

    Shape: u (B, N, 2), X (B, N, 3), valid (B, N), candidates (B, C) indices -> idx (B, C, k), mask (B, C, k)
    """
    Xc = torch.cat([gather_rows(u, candidates), 0.1 * gather_rows(X, candidates)], -1)  # (B, C, 5)
    vc = gather_rows(valid, candidates)
    d = torch.cdist(Xc, Xc)
    d = torch.where(vc.unsqueeze(1) & vc.unsqueeze(2), d, torch.full_like(d, float("inf")))
    d.diagonal(dim1=1, dim2=2).fill_(float("inf"))
    kk = min(k, d.shape[-1])
    dist, nb = d.topk(kk, dim=-1, largest=False)
    return nb, dist < radius


def coherent_inliers(p: Problems, valid: torch.Tensor, e2: torch.Tensor, w: torch.Tensor, tau: float,
                     tau_d: float, weight: float, max_candidates: int = 1024, k: int = 8,
                     sweeps: int = 3) -> torch.Tensor:
    """Spatially coherent inlier labels: a batched mean-field stand-in for GC-RANSAC's s-t graph cut.

    Energy per correspondence: unary ``1 - s`` for inlier and ``s`` for outlier (s the soft support), pairwise
    Potts term of weight ``weight`` with neighbours in the 5D graph. Only the correspondences within 2x the
    threshold are candidates (others stay outliers), so the graph stays small.
    """
    s = soft_support(e2, 2 * tau) * valid
    C = min(max_candidates, s.shape[1])
    cand = s.topk(C, dim=1).indices
    sc = torch.gather(s, 1, cand)
    nb, nm = neighbour_lists(p.u, p.X, valid & (s > 0), cand, tau_d, k)
    s_in = soft_support(e2, tau) * valid
    unary = torch.gather(s_in, 1, cand)  # support for "inlier"
    lab = (torch.gather(w, 1, cand) > 0).to(e2.dtype)
    nmf = nm.to(e2.dtype)
    for _ in range(sweeps):
        nl = torch.gather(lab, 1, nb.reshape(len(cand), -1)).view_as(nmf)
        agree_in = (nl * nmf).sum(-1)
        agree_out = ((1 - nl) * nmf).sum(-1)
        e_in = (1 - unary) + weight * agree_out
        e_out = unary + weight * agree_in
        lab = ((e_in < e_out) & (sc > 0)).to(e2.dtype)
    out = torch.zeros_like(w)
    out.scatter_(1, cand, lab)
    # Keep one correspondence per pixel: the best one among the coherent inliers.
    e2m = torch.where(out > 0, e2, torch.full_like(e2, float("inf")))
    best = pixel_min(e2m.unsqueeze(1), p.pixels.index, p.pixels.num_slots)[:, 0]
    return ((out > 0) & (e2m <= torch.gather(best, 1, p.pixels.index))).to(e2.dtype)
