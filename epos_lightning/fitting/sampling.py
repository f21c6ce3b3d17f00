"""Hypotheses of the fitter: the problems of one instance search with their sampling order, triplets drawn
uniformly or from a growing confidence-ordered top fraction, and P3P poses of the triplets that pass the degeneracy
tests (repeated pixel, small 2D triangle, collinear 3D points).

Written by hand on torch; P3P is this package's :func:`~epos_lightning.geometry.p3p.solve_p3p`.
"""

from __future__ import annotations

import torch

from epos_lightning.fitting.kernels import Problems, gather_rows, index_problems, pixels_of
from epos_lightning.fitting.options import FitOptions
from epos_lightning.fitting.quality import pixel_max
from epos_lightning.fitting.streams import uniforms
from epos_lightning.geometry.p3p import _cross, solve_p3p


def subset_problems(p: Problems, idx: torch.Tensor, conf: torch.Tensor | None, valid: torch.Tensor) -> Problems:
    """The problems ``idx`` with their still valid correspondences ordered first, by decreasing confidence when
    ``conf`` is given (the confidence-ordered sampler), else in index order (a stable partition, cheaper than a
    sort)."""
    v = valid[idx]
    if conf is not None:
        c = torch.where(v, conf[idx], torch.full_like(conf[idx], -float("inf")))
        order = c.argsort(dim=1, descending=True, stable=True)
    else:
        rank = torch.where(v, v.cumsum(1) - 1, v.sum(1, keepdim=True) + (~v).cumsum(1) - 1)
        order = torch.empty_like(rank).scatter_(1, rank, torch.arange(v.shape[1], device=v.device).expand_as(rank))
    pixels = pixels_of(p, idx)
    # |U| of the remaining pixels: early stop and hypothesis comparison look at what is left to explain.
    has = pixel_max(v.unsqueeze(1).long(), pixels.index, pixels.num_slots)[:, 0]
    pixels = pixels._replace(num_pixels=has.sum(1))
    sub = p if len(idx) == len(p.u) else index_problems(p._replace(pixels=None), idx)  # all: no copies
    return sub._replace(order=order, pixels=pixels)


def sample_triplets(p: Problems, valid: torch.Tensor, start_iter: torch.Tensor, n: int, opts: FitOptions
                    ) -> torch.Tensor:
    """(B, n, 3) correspondence indices of each problem's iterations ``start_iter[b]`` ... ``start_iter[b] + n - 1``
    (``start_iter`` (B,) int64): uniform over the valid correspondences, or (``sampler="confidence_ordered"``)
    uniform over the top fraction of the confidence order, the fraction growing linearly from
    ``ordered_start_fraction`` to 1 over ``ordered_growth_fraction`` of ``max_iterations`` (never fewer than 8
    correspondences). The draws are those of each problem's stream ``p.key`` at the iterations' counters."""
    B = valid.shape[0]
    device = valid.device
    nvalid = valid.sum(1).to(torch.float64)  # (B,)
    it = start_iter.to(device).unsqueeze(1) + torch.arange(n, device=device)  # (B, n)
    if opts.sampler == "confidence_ordered":
        f0 = opts.ordered_start_fraction
        frac = (f0 + (1 - f0) * it.double() / max(opts.ordered_growth_fraction * opts.max_iterations, 1.0)
                ).clamp(max=1.0)
        pool = torch.maximum(nvalid.unsqueeze(1) * frac, nvalid.clamp(max=8.0).unsqueeze(1))
    else:
        pool = nvalid.unsqueeze(1).expand(B, n)
    r = uniforms(p.key, 3 * it.unsqueeze(-1) + torch.arange(3, device=device))
    ranks = (r * pool.unsqueeze(-1)).floor().long().clamp_min(0)
    ranks = torch.minimum(ranks, (nvalid.long() - 1).clamp_min(0)[:, None, None])
    return torch.gather(p.order, 1, ranks.view(B, -1)).view(B, n, 3)


def hypotheses(p: Problems, valid: torch.Tensor, tri: torch.Tensor, tau_t_px2: float,
               p3p_dtype: torch.dtype | None, live: torch.Tensor | None = None):
    """P3P poses of the sampled triplets after the degeneracy tests: R (B, 4n, 3, 3), t (B, 4n, 3), ok (B, 4n);
    samples where ``live`` (B, n) is False are left out (not ok)."""
    B, n, _ = tri.shape
    u3 = gather_rows(p.u, tri)  # (B, n, 3, 2)
    X3 = gather_rows(p.X, tri)
    y3 = gather_rows(p.bearings, tri)
    v3 = gather_rows(valid, tri).all(-1)
    px3 = gather_rows(p.pixels.index, tri)
    distinct = (px3[..., 0] != px3[..., 1]) & (px3[..., 0] != px3[..., 2]) & (px3[..., 1] != px3[..., 2])
    d1, d2 = u3[..., 1, :] - u3[..., 0, :], u3[..., 2, :] - u3[..., 0, :]
    area2d = 0.5 * (d1[..., 0] * d2[..., 1] - d1[..., 1] * d2[..., 0]).abs()
    e1, e2 = X3[..., 1, :] - X3[..., 0, :], X3[..., 2, :] - X3[..., 0, :]
    cr = _cross(e1, e2).norm(dim=-1)
    noncollinear = cr > 1e-3 * e1.norm(dim=-1) * e2.norm(dim=-1) + 1e-9
    good = v3 & distinct & (area2d >= max(tau_t_px2, 1e-6)) & noncollinear
    good = (good if live is None else good & live).view(-1)
    # Only the samples that passed the tests go to P3P (about a quarter fail, mostly on the area).
    gi = good.nonzero().squeeze(1)
    sol = solve_p3p(y3.view(-1, 3, 3)[gi], X3.view(-1, 3, 3)[gi], compute_dtype=p3p_dtype)
    Rs = sol.R_m2c
    det = (_cross(Rs[..., 0, :], Rs[..., 1, :]) * Rs[..., 2, :]).sum(-1)
    R = torch.eye(3, dtype=Rs.dtype, device=Rs.device).repeat(B * n, 4, 1, 1)
    t = Rs.new_zeros(B * n, 4, 3)
    ok = torch.zeros(B * n, 4, dtype=torch.bool, device=Rs.device)
    R[gi], t[gi], ok[gi] = Rs, sol.t_m2c, sol.valid & (det > 0.95)
    return R.view(B, 4 * n, 3, 3), t.view(B, 4 * n, 3), ok.view(B, 4 * n)
