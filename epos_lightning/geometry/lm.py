"""Batched Levenberg-Marquardt refinement of the reprojection error over SO(3) x R^3, on torch tensors.

Written by hand (kornia has no PnP refinement; its ``axis_angle_to_rotation_matrix`` is the reference the tests
hold our small Rodrigues map to, which is written out here because it runs once per LM iteration and the
dispatch cost of its many small ops dominated on CPU). Each pose of a batch is
refined on its own weighted correspondences (weight 0 masks a correspondence out), with a left-multiplied
rotation increment ``R <- exp([w]x) R``, ``t <- t + dt``, the damping adapted per pose (a step is kept only when it
lowers that pose's cost), optionally with Huber weights re-computed at every iteration (IRLS) or with the weights
re-selected from the current errors by the caller (the inlier re-selection of the RANSAC refinement, one loop
instead of rounds of selection and LM). Each pose stops on its own and the batch shrinks to the poses still moving.
The loop works on component-major points (B, 3, N), so every coordinate is a contiguous row for the element-wise
steps (faster on CPU than (B, N, 3); the figures are in the README's fitter benchmark).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import NamedTuple

import torch

from epos_lightning.utils import check_shape


class RefinedPose(NamedTuple):
    """Result of :func:`refine_pose_lm`.

    Attributes:
        R_m2c: (*, 3, 3) refined rotations.
        t_m2c: (*, 3) refined translations.
        cost: (*) final weighted sum of squared reprojection errors (px^2).
    """

    R_m2c: torch.Tensor
    t_m2c: torch.Tensor
    cost: torch.Tensor


def check_correspondences(points_2d: torch.Tensor, points_3d: torch.Tensor, K: torch.Tensor,
                          weights: torch.Tensor | None) -> torch.Tensor:
    """Check the shapes of batched 2D-3D correspondences; returns the weights (all ones when None).

    Shape:
        - points_2d: (*, N, 2), points_3d: (*, N, 3), K: (*, 3, 3), weights: (*, N) or None
    """
    check_shape(points_2d, "points_2d", "* N 2")
    check_shape(points_3d, "points_3d", "* N 3")
    check_shape(K, "K", "* 3 3")
    if points_2d.shape[:-1] != points_3d.shape[:-1]:
        raise ValueError(f"points_2d and points_3d: expected matching (*, N), got {tuple(points_2d.shape)} and "
                         f"{tuple(points_3d.shape)}")
    if weights is None:
        weights = torch.ones(points_2d.shape[:-1], dtype=points_2d.dtype, device=points_2d.device)
    check_shape(weights, "weights", "* N")
    return weights


def rodrigues(w: torch.Tensor) -> torch.Tensor:
    """Rotation matrices ``exp([w]x)`` of axis-angle vectors (radians).

    ``R = I + a [w]x + b [w]x^2`` with ``a = sin(th)/th`` and ``b = (1 - cos th)/th^2 = sinc(th/2)^2 / 2``, both
    through ``torch.sinc``, which is exact at zero: no Taylor branch and no masking, so few ops per call.

    Shape:
        - w: (*, 3) -> (*, 3, 3)
    """
    th = w.norm(dim=-1, keepdim=True).unsqueeze(-1)
    a = torch.sinc(th * (1 / math.pi))
    h = torch.sinc(th * (0.5 / math.pi))
    x, y, z = w.unbind(-1)
    zero = torch.zeros_like(x)
    W = torch.stack([zero, -z, y, z, zero, -x, -y, x, zero], -1).view(*w.shape[:-1], 3, 3)
    eye = torch.eye(3, dtype=w.dtype, device=w.device)
    return torch.addcmul(torch.addcmul(eye, a, W), h * h * 0.5, W @ W)


def _residuals(R, t, p3T, pu, pv, K):
    """Reprojection residuals in the component-major layout: points p3T (*, 3, N), pixels pu, pv (*, N).

    Returns the residual rows ru, rv (*, N), the camera points P (*, 3, N) and 1/z (*, N) (z floored at 1e-9 in
    magnitude).
    """
    P = R @ p3T + t.unsqueeze(-1)
    z = P[..., 2, :]
    iz = torch.where(z.abs() > 1e-9, z, torch.full_like(z, 1e-9)).reciprocal()
    fx, fy, s = K[..., 0, 0, None], K[..., 1, 1, None], K[..., 0, 1, None]
    ru = (fx * P[..., 0, :] + s * P[..., 1, :]) * iz + K[..., 0, 2, None] - pu
    rv = fy * P[..., 1, :] * iz + K[..., 1, 2, None] - pv
    return ru, rv, P, iz


def _component_major(points_2d, points_3d):
    """(*, 3, N) points and contiguous u, v rows (*, N) of point-major inputs."""
    return points_3d.transpose(-1, -2).contiguous(), points_2d[..., 0].contiguous(), points_2d[..., 1].contiguous()


def reprojection_errors(R_m2c: torch.Tensor, t_m2c: torch.Tensor, points_2d: torch.Tensor, points_3d: torch.Tensor,
                        K: torch.Tensor) -> torch.Tensor:
    """Squared reprojection errors (px^2) of model points under poses; points behind the camera get +inf.

    Shape:
        - R_m2c: (*, 3, 3), t_m2c: (*, 3), points_2d: (*, N, 2), points_3d: (*, N, 3), K: (*, 3, 3) -> (*, N)
    """
    ru, rv, P, _ = _residuals(R_m2c, t_m2c, *_component_major(points_2d, points_3d), K)
    e2 = ru * ru + rv * rv
    return torch.where(P[..., 2, :] > 0, e2, torch.full_like(e2, float("inf")))


def refine_pose_lm(R_m2c: torch.Tensor, t_m2c: torch.Tensor, points_2d: torch.Tensor, points_3d: torch.Tensor,
                   K: torch.Tensor, weights: torch.Tensor | None = None, iterations: int = 10,
                   huber_px: float | None = None, damping: float = 1e-3,
                   reselect: Callable[[torch.Tensor, torch.Tensor], torch.Tensor] | None = None,
                   rtol: float | None = None) -> RefinedPose:
    """Minimise ``sum_i w_i rho(|proj(R x_i + t) - u_i|)`` per pose by Levenberg-Marquardt.

    A pose has converged once an accepted step lowers its cost by less than a relative ``rtol`` or two steps in a
    row fail (and, with ``reselect``, its weights no longer change). Whenever at most half of the
    batch is still moving, the converged poses leave it, so that a few slow poses do not keep the whole batch
    iterating; the loop ends when none moves.

    Args:
        R_m2c, t_m2c: initial poses (model to camera, mm).
        points_2d: pixels (OpenCV centres); points_3d: model points (mm).
        K: intrinsics per pose.
        weights: non-negative weights per correspondence; 0 excludes it. Default all ones.
        iterations: at most this many LM iterations (each one linear solve per pose).
        huber_px: if given, Huber loss with this scale (IRLS); otherwise plain least squares.
        damping: initial LM damping, relative to each diagonal entry of the normal equations.
        reselect: if given, ``reselect(e2, rows)`` maps the squared reprojection errors (b, N) at the current
            poses (+inf behind the camera) of the poses ``rows`` (b,) (indices into the flattened batch) to their
            new weights, before the first iteration and after every one: the correspondences refined follow the
            pose (inlier re-selection). ``weights`` is then unused.
        rtol: relative cost decrease below which a step ends a pose's iterations (default ``8 eps`` of the dtype,
            1e-9 at least: convergence to the working precision).

    Shape:
        - R_m2c: (*, 3, 3), t_m2c: (*, 3), points_2d: (*, N, 2), points_3d: (*, N, 3), K: (*, 3, 3),
          weights: (*, N)
        - output: R_m2c (*, 3, 3), t_m2c (*, 3), cost (*)
    """
    check_shape(R_m2c, "R_m2c", "* 3 3")
    check_shape(t_m2c, "t_m2c", "* 3")
    weights = check_correspondences(points_2d, points_3d, K, weights)
    dtype, device = R_m2c.dtype, R_m2c.device
    lead = torch.broadcast_shapes(R_m2c.shape[:-2], t_m2c.shape[:-1], points_2d.shape[:-2], K.shape[:-2],
                                  weights.shape[:-1])
    N = points_2d.shape[-2]

    def flat(x, *tail):
        return x.expand(*lead, *tail).reshape(-1, *tail)

    R, t, K = flat(R_m2c, 3, 3).clone(), flat(t_m2c, 3).clone(), flat(K, 3, 3)
    w0 = flat(torch.where(torch.isfinite(weights), weights, torch.zeros_like(weights)).clamp_min(0), N)
    # Component-major layout: points (B, 3, N), pixels u and v (B, N), so each coordinate is a contiguous row.
    p3T, pu, pv = _component_major(flat(torch.nan_to_num(points_2d), N, 2), flat(torch.nan_to_num(points_3d), N, 3))
    B = R.shape[0]
    rtol = max(1e-9, 8 * torch.finfo(dtype).eps) if rtol is None else float(rtol)
    R_out, t_out = R.clone(), t.clone()
    rows = torch.arange(B, device=device)  # the poses still iterating, as indices into the flattened batch

    # The squared residuals e2 (B, N) of the current poses are kept with ru, rv: the weights, the cost and the
    # re-selection all read them.
    def select(e2, P, rows):
        w = reselect(torch.where(P[:, 2] > 0, e2, torch.full_like(e2, float("inf"))), rows)
        return torch.where(torch.isfinite(w), w, torch.zeros_like(w)).clamp_min(0)

    def robust_weights(w0, e2):
        if huber_px is None:
            return w0
        n = e2.sqrt()
        return w0 * torch.where(n <= huber_px, torch.ones_like(n), huber_px / n.clamp_min(1e-12))

    def cost_of(w0, e2):
        if huber_px is None:
            return (w0 * e2).sum(-1)
        n = e2.sqrt()
        rho = torch.where(n <= huber_px, e2, 2 * huber_px * n - huber_px ** 2)
        return (w0 * rho).sum(-1)

    ru, rv, P, iz = _residuals(R, t, p3T, pu, pv, K)
    e2 = ru * ru + rv * rv
    if reselect is not None:
        w0 = select(e2, P, rows)
    cost = cost_of(w0, e2)
    cost_out = cost.clone()
    lam = torch.full_like(cost, damping)
    failed = torch.zeros_like(cost, dtype=torch.bool)
    fx, fy, s = K[:, 0, 0, None], K[:, 1, 1, None], K[:, 0, 1, None]
    for _ in range(iterations):
        w = robust_weights(w0, e2)
        x, y = P[:, 0], P[:, 1]
        # Rows a (for u) and b (for v) of d(u, v)/dP for the pinhole model, P = R x + t the camera point; with
        # q = R x, dP/dw = -[q]x, so the rotation part of a row c is q x c, the translation part is c itself.
        a0, a1, a2 = fx * iz, s * iz, -(fx * x + s * y) * iz * iz
        b1, b2 = fy * iz, -fy * y * iz * iz
        q = P - t.unsqueeze(-1)
        q0, q1, q2 = q[:, 0], q[:, 1], q[:, 2]
        Ju = torch.stack([q1 * a2 - q2 * a1, q2 * a0 - q0 * a2, q0 * a1 - q1 * a0, a0, a1, a2], -2)  # (B, 6, N)
        Jv = torch.stack([q1 * b2 - q2 * b1, -q0 * b2, q0 * b1, torch.zeros_like(b1), b1, b2], -2)
        Juw, Jvw = Ju * w.unsqueeze(-2), Jv * w.unsqueeze(-2)
        H = Juw @ Ju.transpose(-1, -2) + Jvw @ Jv.transpose(-1, -2)
        g = (Juw @ ru.unsqueeze(-1) + Jvw @ rv.unsqueeze(-1)).squeeze(-1)
        diag = torch.diagonal(H, dim1=-2, dim2=-1)
        # Marquardt's scaling (damping proportional to each diagonal entry): rotation and translation entries of
        # H differ by orders of magnitude, so an isotropic damping would stall the translation.
        Hd = H + torch.diag_embed(lam.unsqueeze(-1) * diag + 1e-9 * diag.amax(-1, keepdim=True) + 1e-12)
        # A singular system (possible in single precision) gives no step for that pose instead of an error.
        delta, info = torch.linalg.solve_ex(Hd, -g.unsqueeze(-1))
        delta = torch.nan_to_num(delta.squeeze(-1), nan=0.0, posinf=0.0, neginf=0.0)
        delta = torch.where((info == 0).unsqueeze(-1), delta, 0.0)
        Rn = rodrigues(delta[:, :3]) @ R
        tn = t + delta[:, 3:]
        run, rvn, Pn, izn = _residuals(Rn, tn, p3T, pu, pv, K)
        e2n = run * run + rvn * rvn
        cn = cost_of(w0, e2n)
        better = (cn < cost) & torch.isfinite(cn)
        going = (better & (cost - cn > rtol * cost)) | (~better & ~failed)
        failed = ~better
        R = torch.where(better[:, None, None], Rn, R)
        t = torch.where(better[:, None], tn, t)
        lam = torch.where(better, lam * 0.3, lam * 10).clamp(1e-9, 1e9)
        cost = torch.where(better, cn, cost)
        b = better.unsqueeze(-1)
        ru, rv, iz, e2 = (torch.where(b, xn, x) for xn, x in ((run, ru), (rvn, rv), (izn, iz), (e2n, e2)))
        P = torch.where(b.unsqueeze(-1), Pn, P)
        if reselect is not None:
            w1 = select(e2, P, rows)
            changed = (w1 != w0).any(-1)
            going |= changed
            failed &= ~changed
            w0 = w1
            cost = torch.where(changed, cost_of(w0, e2), cost)
        n_going = int(going.sum())
        if n_going == 0:
            break
        if 2 * n_going <= len(rows):
            # Most poses are done: carry on with the others only.
            R_out[rows], t_out[rows], cost_out[rows] = R, t, cost
            k = going.nonzero().squeeze(1)
            rows, R, t, K, fx, fy, s, p3T, pu, pv, w0, lam, cost, failed, ru, rv, e2, P, iz = (
                x[k] for x in (rows, R, t, K, fx, fy, s, p3T, pu, pv, w0, lam, cost, failed, ru, rv, e2, P, iz))
    R_out[rows], t_out[rows], cost_out[rows] = R, t, cost
    return RefinedPose(R_out.view(*lead, 3, 3), t_out.view(*lead, 3), cost_out.view(lead))
