"""The search for one instance per problem (hypotheses in doubling chunks, pre-scoring, the quality q, early
stops, the adaptive budget, the final refinement) and the PEARL-like re-assignment of pixels between the instances
found.

Written by hand on torch.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import torch

from epos_lightning.fitting.kernels import (
    Problems,
    dense_rows,
    first_largest,
    gather_rows,
    in_blocks,
    index_problems,
    pixels_of,
    squared_errors,
)
from epos_lightning.fitting.options import FitOptions
from epos_lightning.fitting.quality import pixel_min, pose_quality
from epos_lightning.fitting.refine import lm_on_inliers, refine
from epos_lightning.fitting.sampling import hypotheses, sample_triplets


class SearchState(NamedTuple):
    R: torch.Tensor
    t: torch.Tensor
    q: torch.Tensor
    iterations: torch.Tensor


def search_instance(p: Problems, valid: torch.Tensor, opts: FitOptions,
                    instances_left: torch.Tensor | None = None) -> SearchState:
    """The best pose of one instance per problem, refined (see :func:`~epos_lightning.fitting.fit_poses`).

    ``instances_left`` (B,): how many instances each problem still has to find, this one included (default 1);
    it divides ``tau_q`` and multiplies the all-inlier probability of the counts when ``opts.split_by_instances``.
    """
    tau = opts.tau
    B = valid.shape[0]
    device, dtype = p.u.device, p.u.dtype
    R_best = torch.eye(3, dtype=dtype, device=device).repeat(B, 1, 1)
    t_best = torch.zeros(B, 3, dtype=dtype, device=device)
    q_best = torch.zeros(B, dtype=dtype, device=device)
    iters = torch.zeros(B, dtype=torch.long, device=device)
    running = torch.ones(B, dtype=torch.bool, device=device)
    w_best = torch.zeros(B, dtype=dtype, device=device)  # inlier share of the best pose (adaptive termination)
    n_valid = valid.sum(1).clamp_min(1).to(dtype)
    k = torch.ones(B, dtype=dtype, device=device)
    if opts.split_by_instances and instances_left is not None:
        k = instances_left.to(device=device, dtype=dtype).clamp_min(1)
    tau_q = opts.tau_q / k
    graph_w = opts.spatial_coherence_weight if opts.local_optimization == "graph" else None
    chunk = opts.chunk_iterations
    adaptive = opts.confidence is not None or opts.extra_iterations > 0
    end = opts.max_iterations + opts.extra_iterations
    need_extra = torch.full((B,), math.inf, dtype=dtype, device=device)  # RANSAC's count of each problem
    while running.any():
        # Chunks double in size: easy problems stop after the first, hard ones pay few batched steps. The extra
        # iterations of the adaptive budget start after exactly max_iterations, each problem's chunk ending where
        # it reaches its own count (at least chunk_iterations, at most the doubled chunk): its draws and stops do
        # not depend on the other problems of the batch. (All running problems share the same count of
        # iterations until max_iterations.)
        ridx = running.nonzero().squeeze(1)
        pos = iters[ridx]
        if int(pos[0]) < opts.max_iterations:
            n_r = torch.full_like(pos, min(chunk, opts.max_iterations - int(pos[0])))
        else:
            short = need_extra[ridx].clamp(max=end).ceil().long() - pos
            n_r = torch.minimum(short.clamp(min=opts.chunk_iterations, max=chunk), end - pos)
        n = int(n_r.max())
        chunk *= 2
        everyone = bool(running.all())
        sp = p if everyone else index_problems(p, ridx)
        sv = valid if everyone else valid[ridx]
        live = torch.arange(n, device=device) < n_r.unsqueeze(1)
        R, t, ok = hypotheses(sp, sv, sample_triplets(sp, sv, pos, n, opts), opts.tau_t_px2, opts.p3p_torch_dtype,
                              live)
        # Drop the invalid slots (degenerate samples, missing P3P roots) before scoring. The hypotheses kept, and
        # the candidates below, stay in the order drawn, so that ties go the same way in any batch.
        keep, ok = dense_rows(ok)
        R, t = gather_rows(R, keep), gather_rows(t, keep)
        # Pre-score on the fixed subset (plain soft-support sum), then the full quality for the best few.
        # Errors in units of tau (pixels and K's first two rows scaled once), so that the support is 1 - e2.
        # Subset entries no longer valid are moved far off the image, where their support is 0.
        us = torch.where(torch.gather(sv, 1, sp.subset).unsqueeze(-1), gather_rows(sp.u, sp.subset) / tau, 1e9)
        Xs = gather_rows(sp.X, sp.subset)
        Kt = sp.K * torch.tensor([[1 / tau], [1 / tau], [1.0]], dtype=dtype, device=device)
        # (The lambdas run at once, inside in_blocks: the loop variables they read are the current ones.)
        pre = in_blocks(lambda b: (1 - squared_errors(R[b], t[b], us[b], Xs[b], Kt[b], False)).clamp_min_(0).sum(-1),  # noqa: B023
                        R.shape[0], R.shape[1] * Xs.shape[1], device)
        pre = torch.where(ok, pre, torch.full_like(pre, -1.0))
        c = min(opts.candidates_per_chunk, pre.shape[1])
        top = first_largest(pre, c)
        Rc = gather_rows(R, top)
        tc = gather_rows(t, top)
        okc = torch.gather(ok, 1, top)
        qc = in_blocks(lambda b: pose_quality(squared_errors(Rc[b], tc[b], sp.u[b], sp.X[b], sp.K[b]),  # noqa: B023
                                              pixels_of(sp, b), tau, sv[b]),  # noqa: B023
                       Rc.shape[0], c * sp.u.shape[1], device)
        qc = torch.where(okc, qc, torch.full_like(qc, -1.0))
        qmax, am = qc.max(1)
        rows = torch.arange(len(ridx), device=device)
        Rn, tn = Rc[rows, am], tc[rows, am]
        improved = qmax > q_best[ridx]
        if adaptive:
            e2 = squared_errors(Rn.unsqueeze(1), tn.unsqueeze(1), sp.u, sp.X, sp.K)[:, 0]
            share = ((e2 < tau * tau) & sv).sum(1).to(dtype) / n_valid[ridx]
            w_best[ridx] = torch.where(improved, share, w_best[ridx])
        Rr = torch.where(improved[:, None, None], Rn, R_best[ridx])
        tr = torch.where(improved[:, None], tn, t_best[ridx])
        qr = torch.where(improved, qmax, q_best[ridx])
        if opts.local_optimization != "none" and improved.any():
            li = improved.nonzero().squeeze(1)
            lp = index_problems(sp, li)
            Rl, tl, ql = refine(lp, sv[li], Rr[li], tr[li], qr[li], tau, opts.lo_iterations, False, graph_w,
                                opts.tau_d, 1.0 + 1e-9, min_inliers=opts.min_inliers,
                                max_points=opts.lo_max_points, rtol=opts.refine_rtol)
            Rr[li], tr[li], qr[li] = Rl, tl, ql
        R_best[ridx], t_best[ridx], q_best[ridx] = Rr, tr, qr
        iters[ridx] += n_r
        done = q_best >= tau_q
        # RANSAC's iteration count for a sample of three: log(1 - confidence) / log(1 - w^3), here with the
        # probability k w^3 that a sample is all-inlier for one of the k instances left.
        log_miss = torch.log((1 - k * w_best.clamp(0, 1) ** 3).clamp(1e-12, 1 - 1e-12))
        if opts.confidence is not None:
            done |= iters >= math.log(1 - opts.confidence) / log_miss
        need_extra = math.log(1 - opts.extra_confidence) / log_miss
        done |= (iters >= opts.max_iterations) & (iters >= need_extra)
        running = running & (~done | (iters < opts.min_iterations)) & (iters < end)

    # Final EPnP + LM refinement of the best hypothesis on its inliers.
    has = q_best > 0
    if has.any():
        hi = has.nonzero().squeeze(1)
        hp = index_problems(p, hi)
        Rf, tf, qf = refine(hp, valid[hi], R_best[hi], t_best[hi], q_best[hi], tau, opts.refine_iterations,
                            True, graph_w, opts.tau_d, 0.9, min_inliers=opts.min_inliers,
                            max_points=opts.refine_max_points, tau_select=opts.refine_tau_px, rtol=opts.refine_rtol)
        R_best[hi], t_best[hi], q_best[hi] = Rf, tf, qf
    return SearchState(R=R_best, t=t_best, q=q_best, iterations=iters)


def reassign_and_refit(p: Problems, valid: torch.Tensor, R: torch.Tensor, t: torch.Tensor, found: torch.Tensor,
                       tau: float, rounds: int, min_inliers: int, iterations: int = 3,
                       rtol: float | None = None) -> None:
    """PEARL-like step: every pixel goes to the found instance that explains it best; each instance is refit by
    LM on its own pixels. Modifies R and t in place."""
    multi = found.sum(1) >= 2
    if not multi.any():
        return
    idx = multi.nonzero().squeeze(1)
    u, X, K, v = p.u[idx], p.X[idx], p.K[idx], valid[idx]
    pixels = pixels_of(p, idx)
    Rs, ts, fs = R[idx], t[idx], found[idx]
    I = Rs.shape[1]
    pi, ii = fs.nonzero(as_tuple=True)  # the found instances: problem (row of idx) and slot
    uf, Xf, Kf = u[pi], X[pi], K[pi]
    inf = torch.full_like(u[..., 0], float("inf")).unsqueeze(1)
    for _ in range(rounds):
        e2 = torch.where(fs.unsqueeze(-1) & v.unsqueeze(1), squared_errors(Rs, ts, u, X, K), inf)
        # Error of each pixel under each instance, the owner of every pixel, and each instance's inliers among the
        # correspondences at its own pixels (the best one per pixel, within the threshold).
        best_pix = pixel_min(e2, pixels.index, pixels.num_slots)  # (b, I, P+1)
        owner = best_pix.argmin(1)  # (b, P+1)
        mine = torch.gather(owner, 1, pixels.index).unsqueeze(1) == torch.arange(I, device=u.device).view(1, I, 1)
        best_c = torch.gather(best_pix, 2, pixels.index.unsqueeze(1).expand_as(e2))
        w = ((e2 <= best_c) & (e2 < tau * tau) & mine).to(e2.dtype)[pi, ii]  # (found, N)
        Rn, tn = lm_on_inliers(Rs[pi, ii], ts[pi, ii], uf, Xf, Kf, w, iterations, rtol)
        fine = (w.sum(-1) >= min_inliers) & torch.isfinite(Rn).all(-1).all(-1) & torch.isfinite(tn).all(-1)
        Rs[pi, ii] = torch.where(fine[:, None, None], Rn, Rs[pi, ii])
        ts[pi, ii] = torch.where(fine[:, None], tn, ts[pi, ii])
    R[idx], t[idx] = Rs, ts
