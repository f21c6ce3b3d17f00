"""Batched, weighted EPnP (Lepetit, Moreno-Noguer, Fua, IJCV 2009) on torch tensors.

Written by hand (kornia offers only a DLT PnP). Each model point is written in barycentric coordinates of four
control points (weighted centroid plus the weighted principal axes); the camera-frame control points span the
null space of a 2N x 12 linear system whose rows are weighted per correspondence (weight 0 masks one out). The
one- and two-dimensional null-space solutions are scaled by the control-point distances, polished by Gauss-Newton
on the four null-space coefficients, turned into a pose by weighted Procrustes, and the one with the lower
weighted reprojection error is returned.
"""

from __future__ import annotations

from typing import NamedTuple

import torch

from epos_lightning.geometry.lm import check_correspondences, reprojection_errors

_PAIRS = ((0, 1), (0, 2), (0, 3), (1, 2), (1, 3), (2, 3))


class EPnPSolution(NamedTuple):
    """Result of :func:`solve_epnp`.

    Attributes:
        R_m2c: (*, 3, 3), t_m2c: (*, 3) pose (mm).
        valid: (*) bool, False where the weighted points were too few or degenerate (pose then identity/zero).
    """

    R_m2c: torch.Tensor
    t_m2c: torch.Tensor
    valid: torch.Tensor


def weighted_procrustes(src: torch.Tensor, dst: torch.Tensor, weights: torch.Tensor):
    """Rotation and translation minimising ``sum w |R src + t - dst|^2`` (proper rotation, det +1).

    Shape:
        - src: (*, N, 3), dst: (*, N, 3), weights: (*, N) -> R (*, 3, 3), t (*, 3)
    """
    ws = weights.sum(-1, keepdim=True).clamp_min(1e-12)
    cs = (weights.unsqueeze(-1) * src).sum(-2) / ws
    cd = (weights.unsqueeze(-1) * dst).sum(-2) / ws
    H = ((src - cs.unsqueeze(-2)) * weights.unsqueeze(-1)).transpose(-1, -2) @ (dst - cd.unsqueeze(-2))
    H = torch.nan_to_num(H)
    U, _, Vh = torch.linalg.svd(H)
    V = Vh.transpose(-1, -2)
    d = torch.det(V @ U.transpose(-1, -2))
    D = torch.diag_embed(torch.stack([torch.ones_like(d), torch.ones_like(d), torch.sign(d) + (d == 0)], -1))
    R = V @ D @ U.transpose(-1, -2)
    t = cd - (R @ cs.unsqueeze(-1)).squeeze(-1)
    return R, t


def solve_epnp(points_2d: torch.Tensor, points_3d: torch.Tensor, K: torch.Tensor,
               weights: torch.Tensor | None = None, gauss_newton_steps: int = 5) -> EPnPSolution:
    """Pose from n >= 4 weighted 2D-3D correspondences by EPnP.

    Args:
        points_2d: pixels (OpenCV centres); points_3d: model points (mm); K: intrinsics.
        weights: non-negative weight per correspondence, 0 excludes it. Default all ones.
        gauss_newton_steps: Gauss-Newton iterations on the null-space coefficients.

    Shape:
        - points_2d: (*, N, 2), points_3d: (*, N, 3), K: (*, 3, 3), weights: (*, N)
        - output: R_m2c (*, 3, 3), t_m2c (*, 3), valid (*)

    Example:
        >>> import torch
        >>> X = torch.rand(20, 3, generator=torch.Generator().manual_seed(0), dtype=torch.float64) * 100 - 50
        >>> K = torch.tensor([[500.0, 0, 320], [0, 500, 240], [0, 0, 1]], dtype=torch.float64)
        >>> Xc = X + torch.tensor([10.0, -20, 600])  # identity rotation
        >>> sol = solve_epnp(Xc[:, :2] / Xc[:, 2:] * 500 + torch.tensor([320.0, 240]), X, K)
        >>> [round(v, 3) for v in sol.t_m2c.tolist()], bool(torch.allclose(sol.R_m2c, torch.eye(3, dtype=X.dtype)))
        ([10.0, -20.0, 600.0], True)
    """
    weights = check_correspondences(points_2d, points_3d, K, weights)
    dtype, device = points_3d.dtype, points_3d.device
    finite = torch.isfinite(points_2d).all(-1) & torch.isfinite(points_3d).all(-1) & torch.isfinite(weights)
    w = torch.where(finite, weights.clamp_min(0), torch.zeros_like(weights))
    p2 = torch.where(finite.unsqueeze(-1), points_2d, torch.zeros_like(points_2d))
    X = torch.where(finite.unsqueeze(-1), points_3d, torch.zeros_like(points_3d))
    ws = w.sum(-1).clamp_min(1e-12)

    # Control points: weighted centroid and principal axes (floored so planar sets stay invertible).
    c0 = (w.unsqueeze(-1) * X).sum(-2) / ws.unsqueeze(-1)
    Xc = X - c0.unsqueeze(-2)
    cov = (Xc * w.unsqueeze(-1)).transpose(-1, -2) @ Xc / ws[..., None, None]
    evals, evecs = torch.linalg.eigh(cov)
    sd = evals.clamp_min(0).sqrt()
    sd = torch.maximum(sd, 1e-2 * sd[..., -1:].clamp_min(1e-12))
    axes = evecs * sd.unsqueeze(-2)  # columns: control offsets
    ctrl = torch.cat([c0.unsqueeze(-2), c0.unsqueeze(-2) + axes.transpose(-1, -2)], -2)  # (*, 4, 3)
    b = Xc @ torch.linalg.inv(axes).transpose(-1, -2)  # (*, N, 3)
    alphas = torch.cat([1 - b.sum(-1, keepdim=True), b], -1)  # (*, N, 4)

    # Normalised image coordinates.
    fx, fy = K[..., 0, 0, None], K[..., 1, 1, None]
    yn = (p2[..., 1] - K[..., 1, 2, None]) / fy
    xn = (p2[..., 0] - K[..., 0, 2, None] - K[..., 0, 1, None] * yn) / fx
    zero = torch.zeros_like(alphas)
    row_u = torch.stack([alphas, zero, -alphas * xn.unsqueeze(-1)], -1).flatten(-2)  # (*, N, 12)
    row_v = torch.stack([zero, alphas, -alphas * yn.unsqueeze(-1)], -1).flatten(-2)
    MtM = (row_u * w.unsqueeze(-1)).transpose(-1, -2) @ row_u + (row_v * w.unsqueeze(-1)).transpose(-1, -2) @ row_v
    MtM = torch.nan_to_num(MtM)
    _, V = torch.linalg.eigh(MtM)
    null = V[..., :, :4].transpose(-1, -2).reshape(*V.shape[:-2], 4, 4, 3)  # (*, k, ctrl, xyz)

    dw = torch.stack([ctrl[..., a, :] - ctrl[..., b_, :] for a, b_ in _PAIRS], -2)  # (*, 6, 3)
    rho = dw.pow(2).sum(-1)  # (*, 6)
    dv = torch.stack([null[..., a, :] - null[..., b_, :] for a, b_ in _PAIRS], -2)  # (*, k, 6, 3)

    def to_pose(beta):
        cc = (beta[..., :, None, None] * null).sum(-3)  # (*, 4, 3)
        pc = alphas @ cc
        sign = torch.where((pc[..., 2] * w).sum(-1) < 0, -1.0, 1.0).to(dtype)
        pc = pc * sign[..., None, None]
        return weighted_procrustes(X, pc, w)

    def gauss_newton(beta):
        for _ in range(gauss_newton_steps):
            d = (beta[..., :, None, None] * dv).sum(-3)  # (*, 6, 3)
            f = d.pow(2).sum(-1) - rho
            J = 2 * (d.unsqueeze(-3) * dv).sum(-1).transpose(-1, -2)  # (*, 6, 4)
            H = J.transpose(-1, -2) @ J + 1e-12 * torch.eye(4, dtype=dtype, device=device)
            # A singular system (degenerate or, in single precision, nearly so) keeps its beta: no step.
            step, info = torch.linalg.solve_ex(H, J.transpose(-1, -2) @ f.unsqueeze(-1))
            step = torch.where((info == 0).unsqueeze(-1), torch.nan_to_num(step.squeeze(-1)), 0.0)
            beta = beta - step
        return beta

    # N = 1: c = b1 v1, scale by the distances.
    d1 = dv[..., 0, :, :].norm(dim=-1)
    b1 = (d1 * rho.sqrt()).sum(-1) / d1.pow(2).sum(-1).clamp_min(1e-30)
    beta1 = torch.stack([b1, torch.zeros_like(b1), torch.zeros_like(b1), torch.zeros_like(b1)], -1)
    # N = 2: linear in (b11, b12, b22) from the six distance equations.
    v1, v2 = dv[..., 0, :, :], dv[..., 1, :, :]
    L = torch.stack([(v1 * v1).sum(-1), 2 * (v1 * v2).sum(-1), (v2 * v2).sum(-1)], -1)  # (*, 6, 3)
    sol = torch.linalg.lstsq(L, rho.unsqueeze(-1)).solution.squeeze(-1) if L.device.type == "cpu" else \
        torch.linalg.pinv(L) @ rho.unsqueeze(-1)
    sol = torch.nan_to_num(sol.reshape(*L.shape[:-2], 3))
    bb1 = sol[..., 0].clamp_min(0).sqrt()
    bb2 = torch.where(bb1 > 0, sol[..., 1] / bb1.clamp_min(1e-30), torch.zeros_like(bb1))
    beta2 = torch.stack([bb1, bb2, torch.zeros_like(bb1), torch.zeros_like(bb1)], -1)

    best_R = best_t = None
    best_err = None
    for beta in (beta1, beta2):
        R, t = to_pose(gauss_newton(beta))
        e2 = reprojection_errors(R, t, p2, X, K)
        err = (w * torch.nan_to_num(e2, nan=1e30, posinf=1e30)).sum(-1)
        if best_err is None:
            best_R, best_t, best_err = R, t, err
        else:
            take = err < best_err
            best_R = torch.where(take[..., None, None], R, best_R)
            best_t = torch.where(take[..., None], t, best_t)
            best_err = torch.where(take, err, best_err)

    valid = ((w > 0).sum(-1) >= 4) & torch.isfinite(best_R).all(-1).all(-1) & torch.isfinite(best_t).all(-1)
    valid = valid & (evals[..., -1] > 0) & (evals[..., -2] > 1e-8 * evals[..., -1])
    eye = torch.eye(3, dtype=dtype, device=device).expand_as(best_R)
    R = torch.where(valid[..., None, None], best_R, eye)
    t = torch.where(valid[..., None], best_t, torch.zeros_like(best_t))
    return EPnPSolution(R, t, valid)
