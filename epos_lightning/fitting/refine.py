"""Refinement of the fitter's poses: least squares (LM) on the inliers of a pose, with the inliers re-selected
before every iteration, optionally from an EPnP start and with spatially coherent inliers (:mod:`.graph_lo`).

Written by hand on torch; EPnP and the LM are this package's ``geometry/``.
"""

from __future__ import annotations

import torch

from epos_lightning.fitting.graph_lo import coherent_inliers
from epos_lightning.fitting.kernels import (
    Problems,
    dense_rows,
    gather_inliers,
    gather_rows,
    index_problems,
    inlier_weights,
    pixels_of,
    squared_errors,
)
from epos_lightning.fitting.quality import PixelIndex, pose_quality
from epos_lightning.geometry.epnp import solve_epnp
from epos_lightning.geometry.lm import refine_pose_lm


def lm_on_inliers(R: torch.Tensor, t: torch.Tensor, u: torch.Tensor, X: torch.Tensor, K: torch.Tensor,
                  w: torch.Tensor, iterations: int, rtol: float | None = None):
    """LM on the correspondences with w > 0 only (see :func:`gather_inliers`); ``rtol`` as in
    :func:`~epos_lightning.geometry.lm.refine_pose_lm`.

    Shape: R (B, 3, 3), t (B, 3), u (B, N, 2), X (B, N, 3), K (B, 3, 3), w (B, N)
    """
    ug, Xg, wg = gather_inliers(u, X, w)
    lm = refine_pose_lm(R, t, ug, Xg, K, weights=wg, iterations=iterations, rtol=rtol)
    return lm.R_m2c, lm.t_m2c


def refine(p: Problems, valid: torch.Tensor, R: torch.Tensor, t: torch.Tensor, q: torch.Tensor, tau: float,
           iterations: int, use_epnp: bool, graph_weight: float | None, tau_d: float, accept_ratio: float, *,
           min_inliers: int, max_points: int | None = None, tau_select: float | None = None, reach: float = 2.0,
           rtol: float | None = None):
    """LM from (R, t) (B poses) with the inliers re-selected before every iteration; keeps a result only if
    q >= accept_ratio * q.

    The inliers are re-selected among the candidates within ``reach`` times the threshold of the start pose
    (gathered once), so that an iteration costs in their number instead of the padded N. ``rtol``: the LM's
    convergence tolerance (:func:`~epos_lightning.geometry.lm.refine_pose_lm`).
    """
    tau_s = tau if tau_select is None else tau_select
    e2 = squared_errors(R.unsqueeze(1), t.unsqueeze(1), p.u, p.X, p.K)
    w = inlier_weights(e2, p.pixels, valid, tau_s)[:, 0]
    if graph_weight is not None:
        w = coherent_inliers(p, valid, e2[:, 0], w, tau, tau_d, graph_weight)
    R0, t0 = R, t
    if use_epnp:
        ug, Xg, wg = gather_inliers(p.u, p.X, w, max_points, p.rkey)
        ep = solve_epnp(ug, Xg, p.K, weights=wg)
        e2e = squared_errors(ep.R_m2c.unsqueeze(1), ep.t_m2c.unsqueeze(1), p.u, p.X, p.K)
        qe = pose_quality(e2e, p.pixels, tau, valid)[:, 0]
        take = ep.valid & (w.sum(1) >= min_inliers) & (qe > q)
        R0 = torch.where(take[:, None, None], ep.R_m2c, R)
        t0 = torch.where(take[:, None], ep.t_m2c, t)
        e2 = torch.where(take[:, None, None], e2e, e2)
    idx, m = dense_rows(valid & (e2[:, 0] < (reach * tau_s) ** 2), max_points, p.rkey)
    cand_pixels = PixelIndex(index=torch.where(m, torch.gather(p.pixels.index, 1, idx), p.pixels.num_slots),
                             num_slots=p.pixels.num_slots, num_pixels=p.pixels.num_pixels)
    cand = Problems(u=gather_rows(p.u, idx), X=gather_rows(p.X, idx), bearings=None, K=p.K, order=None,
                    pixels=cand_pixels, subset=None, rkey=None)

    def select(e2c, rows):
        every = len(rows) == len(m)
        cm = m if every else m[rows]
        wc = inlier_weights(e2c.unsqueeze(1), cand.pixels if every else pixels_of(cand, rows), cm, tau_s)[:, 0]
        if graph_weight is not None:
            wc = coherent_inliers(cand if every else index_problems(cand, rows), cm, e2c, wc, tau, tau_d,
                                   graph_weight)
        return wc * (wc.sum(1, keepdim=True) >= min_inliers)

    lm = refine_pose_lm(R0, t0, cand.u, cand.X, p.K, iterations=iterations, reselect=select, rtol=rtol)
    fine = torch.isfinite(lm.R_m2c).all(-1).all(-1) & torch.isfinite(lm.t_m2c).all(-1)
    Rc = torch.where(fine[:, None, None], lm.R_m2c, R0)
    tc = torch.where(fine[:, None], lm.t_m2c, t0)
    e2 = squared_errors(Rc.unsqueeze(1), tc.unsqueeze(1), p.u, p.X, p.K)
    qc = pose_quality(e2, p.pixels, tau, valid)[:, 0]
    take = qc >= accept_ratio * q
    return (torch.where(take[:, None, None], Rc, R), torch.where(take[:, None], tc, t), torch.where(take, qc, q))
