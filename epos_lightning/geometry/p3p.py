"""Batched minimal absolute-pose solver (P3P) in the Lambda Twist formulation, on torch tensors.

Written by hand (kornia has no P3P). The three law-of-cosines equations ``|l_i y_i - l_j y_j|^2 = a_ij`` in the
unknown depths ``l`` are reduced to the intersection of two conics ``l^T D1 l = 0`` and ``l^T D2 l = 0`` (Persson
and Nordberg, "Lambda Twist", ECCV 2018). A degenerate member ``D0 = D1 + g D2`` of their pencil (a root of a
cubic) is a pair of planes through the origin; intersecting each plane with the second conic gives up to four
depth vectors, which a few Newton steps on the original equations polish. Unlike the paper we pick, among the
real roots of the cubic, the one whose ``D0`` is the most clearly indefinite (best-conditioned plane pair), and we
split ``D0`` with its null vector instead of an eigen-decomposition, so that everything stays closed-form and
batched. Every real solution with positive depths is returned with a validity mask; all outputs are finite.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import torch

from epos_lightning.utils import check_shape


class P3PSolutions(NamedTuple):
    """Up to four poses per minimal sample.

    Attributes:
        R_m2c: (*, 4, 3, 3) rotations (identity where invalid).
        t_m2c: (*, 4, 3) translations in the units of the 3D points (zero where invalid).
        valid: (*, 4) bool, True for a real solution with all three points in front of the camera.
    """

    R_m2c: torch.Tensor
    t_m2c: torch.Tensor
    valid: torch.Tensor


def _dot(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    # Explicit sums: reductions over a trailing size-3 dimension are slow on CPU.
    return a[..., 0] * b[..., 0] + a[..., 1] * b[..., 1] + a[..., 2] * b[..., 2]


def _cross(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    # Elementwise form: torch.linalg.cross is several times slower on large batches of 3-vectors on CPU.
    a0, a1, a2 = a.unbind(-1)
    b0, b1, b2 = b.unbind(-1)
    return torch.stack([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0], -1)


def _det3(M: torch.Tensor) -> torch.Tensor:
    return (M[..., 0, 0] * (M[..., 1, 1] * M[..., 2, 2] - M[..., 1, 2] * M[..., 2, 1])
            - M[..., 0, 1] * (M[..., 1, 0] * M[..., 2, 2] - M[..., 1, 2] * M[..., 2, 0])
            + M[..., 0, 2] * (M[..., 1, 0] * M[..., 2, 1] - M[..., 1, 1] * M[..., 2, 0]))


def _adj3(M: torch.Tensor) -> torch.Tensor:
    """Adjugate (transposed cofactor matrix) of (*, 3, 3) matrices."""
    r0, r1, r2 = M[..., 0, :], M[..., 1, :], M[..., 2, :]
    # Columns of the adjugate are the cross products of row pairs.
    return torch.stack([_cross(r1, r2), _cross(r2, r0), _cross(r0, r1)], dim=-1)


def _norm(a: torch.Tensor) -> torch.Tensor:
    return _dot(a, a).sqrt()


def _matvec(M: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
    return M[..., :, 0] * w[..., 0:1] + M[..., :, 1] * w[..., 1:2] + M[..., :, 2] * w[..., 2:3]


def _quad_form(v: torch.Tensor, M: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
    return _dot(v, _matvec(M, w))


def _homogeneous_quadratic(a: torch.Tensor, b: torch.Tensor, c: torch.Tensor):
    """Real directions (x, y) solving ``a x^2 + 2 b x y + c y^2 = 0`` without dividing by a small coefficient.

    Returns two direction pairs and a mask saying whether they are real.
    """
    disc = b * b - a * c
    # Near-tangent intersections lose their (double) root to rounding; accept a slightly negative discriminant
    # and let the Newton polish and the final positivity tests decide.
    tol = 16 * torch.finfo(a.dtype).eps * (b * b + (a * c).abs())
    real = disc >= -tol
    s = torch.sqrt(disc.clamp_min(0))
    use_a = a.abs() >= c.abs()
    x1 = torch.where(use_a, -b + s, c)
    y1 = torch.where(use_a, a, -b + s)
    x2 = torch.where(use_a, -b - s, c)
    y2 = torch.where(use_a, a, -b - s)
    return (x1, y1), (x2, y2), real


def _cubic_real_roots(p3, p2, p1, p0):
    """All three candidate roots of ``p3 x^3 + p2 x^2 + p1 x + p0`` (assumes |p3| >= |p0| > 0 or p3 != 0) and which
    are real. Trigonometric form for three real roots, Cardano for one."""
    tiny = torch.finfo(p3.dtype).tiny
    safe = torch.where(p3.abs() > tiny, p3, torch.ones_like(p3))
    a, b, c = p2 / safe, p1 / safe, p0 / safe
    p = b - a * a / 3
    q = 2 * a ** 3 / 27 - a * b / 3 + c
    disc = (q / 2) ** 2 + (p / 3) ** 3
    one = disc > 0
    # One real root (Cardano).
    sd = torch.sqrt(disc.clamp_min(0))
    u = torch.sign(-q / 2 + sd) * (-q / 2 + sd).abs().pow(1.0 / 3)
    v = torch.sign(-q / 2 - sd) * (-q / 2 - sd).abs().pow(1.0 / 3)
    y_one = u + v
    # Three real roots (trigonometric); p <= 0 here.
    pn = torch.where(one, -torch.ones_like(p), p.clamp_max(-tiny))
    m = 2 * torch.sqrt(-pn / 3)
    arg = (3 * q / (pn * m)).clamp(-1, 1)
    th = torch.acos(arg) / 3
    ys = [m * torch.cos(th - 2 * math.pi * k / 3) for k in range(3)]
    roots = torch.stack([torch.where(one, y_one, ys[0]), ys[1], ys[2]], dim=-1) - (a / 3).unsqueeze(-1)
    real = torch.stack([torch.ones_like(one), ~one, ~one], dim=-1)
    # Newton polish on the monic cubic.
    for _ in range(2):
        f = ((roots + a.unsqueeze(-1)) * roots + b.unsqueeze(-1)) * roots + c.unsqueeze(-1)
        df = (3 * roots + 2 * a.unsqueeze(-1)) * roots + b.unsqueeze(-1)
        step = torch.where(df.abs() > tiny, f / torch.where(df.abs() > tiny, df, torch.ones_like(df)),
                           torch.zeros_like(df))
        roots = roots - step
    return roots, real


def _null_vector(D: torch.Tensor) -> torch.Tensor:
    """Unit null vector of (nearly) rank-2 symmetric (*, 3, 3) matrices: the largest cross product of two rows."""
    r0, r1, r2 = D[..., 0, :], D[..., 1, :], D[..., 2, :]
    cands = torch.stack([_cross(r0, r1), _cross(r0, r2), _cross(r1, r2)], -2)
    n = _norm(cands)
    idx = n.argmax(-1, keepdim=True)
    z = torch.gather(cands, -2, idx.unsqueeze(-1).expand(*idx.shape, 3)).squeeze(-2)
    return z / _norm(z).unsqueeze(-1).clamp_min(torch.finfo(D.dtype).tiny)


def _orthonormal_complement(z: torch.Tensor):
    eye = torch.eye(3, dtype=z.dtype, device=z.device)
    e = eye[z.abs().argmin(-1)]
    p = _cross(z, e)
    p = p / _norm(p).unsqueeze(-1).clamp_min(torch.finfo(z.dtype).tiny)
    return p, _cross(z, p)


def _frame(d1: torch.Tensor, d2: torch.Tensor) -> torch.Tensor:
    """Right-handed orthonormal frame (columns) from two non-parallel vectors."""
    tiny = torch.finfo(d1.dtype).tiny
    e1 = d1 / _norm(d1).unsqueeze(-1).clamp_min(tiny)
    e3 = _cross(d1, d2)
    e3 = e3 / _norm(e3).unsqueeze(-1).clamp_min(tiny)
    return torch.stack([e1, _cross(e3, e1), e3], dim=-1)


def solve_p3p(bearings: torch.Tensor, points_3d: torch.Tensor, newton_steps: int = 3,
              compute_dtype: torch.dtype | None = torch.float64) -> P3PSolutions:
    """All poses mapping three model points onto three camera rays.

    Args:
        bearings: unit (or any positive-length) viewing rays ``K^-1 [u, v, 1]`` of the three image points.
        points_3d: the three model points (any unit; mm in this project).
        newton_steps: Gauss-Newton polish steps on the depths.
        compute_dtype: precision of the internal algebra (None: that of the input). Double precision by default:
            in single precision about 2% of the solutions (near-tangent conic intersections) are lost.

    Returns:
        :class:`P3PSolutions` with ``x_cam = R_m2c @ x + t_m2c``.

    Shape:
        - bearings: (*, 3, 3) one ray per row, points_3d: (*, 3, 3) one point per row
        - output: R_m2c (*, 4, 3, 3), t_m2c (*, 4, 3), valid (*, 4)
    """
    check_shape(bearings, "bearings", "* 3 3")
    check_shape(points_3d, "points_3d", "* 3 3")
    if bearings.shape != points_3d.shape:
        raise ValueError(f"bearings and points_3d: expected equal shapes, got {tuple(bearings.shape)} and "
                         f"{tuple(points_3d.shape)}")
    if points_3d.dtype != bearings.dtype:
        raise ValueError(f"points_3d: expected dtype {bearings.dtype}, got {points_3d.dtype}")
    out_dtype = bearings.dtype
    # The cubic and the plane split are ill-conditioned in single precision (whole solution pairs get lost), so
    # by default the solver works in double precision.
    if compute_dtype is not None:
        bearings, points_3d = bearings.to(compute_dtype), points_3d.to(compute_dtype)
    dtype, device = bearings.dtype, bearings.device
    tiny = torch.finfo(dtype).tiny
    eps = torch.finfo(dtype).eps
    batch = bearings.shape[:-2]

    finite = torch.isfinite(bearings).all(-1).all(-1) & torch.isfinite(points_3d).all(-1).all(-1)
    y = torch.where(finite[..., None, None], bearings, torch.eye(3, dtype=dtype, device=device))
    x = torch.where(finite[..., None, None], points_3d, torch.eye(3, dtype=dtype, device=device))
    y = y / _norm(y).unsqueeze(-1).clamp_min(tiny)
    area = _norm(_cross(x[..., 1, :] - x[..., 0, :], x[..., 2, :] - x[..., 0, :]))
    size = (x - x.mean(-2, keepdim=True)).pow(2).flatten(-2).sum(-1)
    ray_sep = torch.stack([_norm(_cross(y[..., i, :], y[..., j, :])) for i, j in ((0, 1), (0, 2), (1, 2))], -1)
    nondegenerate = finite & (area > 1e3 * eps * size) & (size > 0) & (ray_sep.amin(-1) > 1e-9)
    # Degenerate samples (collinear or coincident points, repeated rays, padding) would drive the algebra into
    # denormal numbers, which are ~10x slower on CPU; solve a well-posed stand-in instead and mark it invalid.
    x_ref = torch.tensor([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]], dtype=dtype, device=device)
    y_ref = x_ref + torch.tensor([0.1, 0.2, 3.0], dtype=dtype, device=device)
    y_ref = y_ref / _norm(y_ref).unsqueeze(-1)
    x = torch.where(nondegenerate[..., None, None], x, x_ref)
    y = torch.where(nondegenerate[..., None, None], y, y_ref)
    y1, y2, y3 = y[..., 0, :], y[..., 1, :], y[..., 2, :]
    x1, x2, x3 = x[..., 0, :], x[..., 1, :], x[..., 2, :]

    a12 = _dot(x1 - x2, x1 - x2)
    a13 = _dot(x1 - x3, x1 - x3)
    a23 = _dot(x2 - x3, x2 - x3)
    scale = ((a12 + a13 + a23) / 3).clamp_min(tiny)
    a12, a13, a23 = a12 / scale, a13 / scale, a23 / scale
    b12, b13, b23 = -_dot(y1, y2), -_dot(y1, y3), -_dot(y2, y3)  # half of the paper's b_ij

    zero, one = torch.zeros_like(b12), torch.ones_like(b12)

    def sym(m00, m01, m02, m11, m12, m22):
        return torch.stack([torch.stack([m00, m01, m02], -1), torch.stack([m01, m11, m12], -1),
                            torch.stack([m02, m12, m22], -1)], -2)

    M12 = sym(one, b12, zero, one, zero, zero)
    M13 = sym(one, zero, b13, zero, zero, one)
    M23 = sym(zero, zero, zero, one, b23, one)
    D1 = a23[..., None, None] * M12 - a12[..., None, None] * M23
    D2 = a23[..., None, None] * M13 - a13[..., None, None] * M23

    det1, det2 = _det3(D1), _det3(D2)
    # Parameterise the pencil so that the cubic's leading coefficient is the larger determinant.
    swap = det1.abs() > det2.abs()
    A = torch.where(swap[..., None, None], D2, D1)
    B = torch.where(swap[..., None, None], D1, D2)
    p3 = torch.where(swap, det1, det2)
    p0 = torch.where(swap, det2, det1)
    p2 = (_adj3(B) * A.transpose(-1, -2)).flatten(-2).sum(-1)
    p1 = (_adj3(A) * B.transpose(-1, -2)).flatten(-2).sum(-1)
    roots, real = _cubic_real_roots(p3, p2, p1, p0)
    # Both conics singular: A itself is a degenerate member.
    both_singular = p3.abs() <= 1e-12 * (p2.abs() + p1.abs() + tiny)
    roots = torch.where(both_singular.unsqueeze(-1), torch.zeros_like(roots), roots)

    # Pick the real root whose degenerate conic is the best-conditioned plane pair.
    D0s = A.unsqueeze(-3) + roots[..., None, None] * B.unsqueeze(-3)  # (*, 3, 3, 3)
    z = _null_vector(D0s)
    p, q = _orthonormal_complement(z)
    ga, gb, gc = _quad_form(p, D0s, p), _quad_form(p, D0s, q), _quad_form(q, D0s, q)
    merit = (gb * gb - ga * gc) / (ga * ga + 2 * gb * gb + gc * gc + tiny)
    merit = torch.where(real & torch.isfinite(merit), merit, torch.full_like(merit, -2.0))
    best = merit.argmax(-1, keepdim=True)

    def pick(v):
        return torch.gather(v, -1, best).squeeze(-1) if v.dim() == best.dim() else \
            torch.gather(v, -2, best.unsqueeze(-1).expand(*best.shape, v.shape[-1])).squeeze(-2)

    z, p, q = pick(z), pick(p), pick(q)
    ga, gb, gc = pick(ga), pick(gb), pick(gc)
    plane_ok = pick(merit) >= 0

    (l1a, l1b), (l2a, l2b), _ = _homogeneous_quadratic(ga, gb, gc)
    lams, oks = [], []
    for la, lb in ((l1a, l1b), (l2a, l2b)):
        u = la.unsqueeze(-1) * p + lb.unsqueeze(-1) * q
        u = u / _norm(u).unsqueeze(-1).clamp_min(tiny)
        qa, qb, qc = _quad_form(u, B, u), _quad_form(u, B, z), _quad_form(z, B, z)
        (r1a, r1b), (r2a, r2b), real2 = _homogeneous_quadratic(qa, qb, qc)
        for ra, rb in ((r1a, r1b), (r2a, r2b)):
            v = ra.unsqueeze(-1) * u + rb.unsqueeze(-1) * z
            form = _quad_form(v, M12, v) + _quad_form(v, M13, v) + _quad_form(v, M23, v)
            k = torch.sqrt(((a12 + a13 + a23) / form.clamp_min(tiny)).clamp_min(0))
            lam = v * (k * torch.sign(v[..., 0] + v[..., 1] + v[..., 2])).unsqueeze(-1)
            lams.append(lam)
            oks.append(real2 & plane_ok & (form > tiny))
    lam = torch.stack(lams, -2)  # (*, 4, 3)
    ok = torch.stack(oks, -1)

    # Gauss-Newton polish of the depths on the three original equations.
    bb = torch.stack([b12, b13, b23], -1).unsqueeze(-2)
    aa = torch.stack([a12, a13, a23], -1).unsqueeze(-2)
    for _ in range(newton_steps):
        l1, l2, l3 = lam[..., 0], lam[..., 1], lam[..., 2]
        F = torch.stack([l1 * l1 + l2 * l2 + 2 * bb[..., 0] * l1 * l2,
                         l1 * l1 + l3 * l3 + 2 * bb[..., 1] * l1 * l3,
                         l2 * l2 + l3 * l3 + 2 * bb[..., 2] * l2 * l3], -1) - aa
        z0 = torch.zeros_like(l1)
        J = torch.stack([
            torch.stack([2 * (l1 + bb[..., 0] * l2), 2 * (l2 + bb[..., 0] * l1), z0], -1),
            torch.stack([2 * (l1 + bb[..., 1] * l3), z0, 2 * (l3 + bb[..., 1] * l1)], -1),
            torch.stack([z0, 2 * (l2 + bb[..., 2] * l3), 2 * (l3 + bb[..., 2] * l2)], -1)], -2)
        det = _det3(J)
        good = det.abs() > 1e-10 * (J.abs().amax((-1, -2)) ** 3 + tiny)
        step = _matvec(_adj3(J), F) / torch.where(good, det, torch.ones_like(det)).unsqueeze(-1)
        lam = torch.where(good.unsqueeze(-1) & torch.isfinite(step).all(-1, keepdim=True), lam - step, lam)

    lam = lam * torch.sqrt(scale)[..., None, None]
    ok = ok & (lam > 0).all(-1) & torch.isfinite(lam).all(-1) & nondegenerate.unsqueeze(-1)

    # Pose from the three camera-frame points: align two orthonormal frames, then the centroids.
    Pc = lam.unsqueeze(-1) * y.unsqueeze(-3)  # (*, 4, 3 points, 3)
    Fw = _frame(x2 - x1, x3 - x1).unsqueeze(-3)
    Fc = _frame(Pc[..., 1, :] - Pc[..., 0, :], Pc[..., 2, :] - Pc[..., 0, :])
    R = (Fc[..., :, 0:1] * Fw[..., :, 0].unsqueeze(-2) + Fc[..., :, 1:2] * Fw[..., :, 1].unsqueeze(-2)
         + Fc[..., :, 2:3] * Fw[..., :, 2].unsqueeze(-2))  # Fc @ Fw^T
    t = (Pc[..., 0, :] + Pc[..., 1, :] + Pc[..., 2, :]) / 3 - _matvec(R, ((x1 + x2 + x3) / 3).unsqueeze(-2))
    ok = ok & torch.isfinite(R).all(-1).all(-1) & torch.isfinite(t).all(-1)
    eye = torch.eye(3, dtype=dtype, device=device).expand(*batch, 4, 3, 3)
    R = torch.where(ok[..., None, None], R, eye)
    t = torch.where(ok.unsqueeze(-1), t, torch.zeros_like(t))
    return P3PSolutions(R.to(out_dtype), t.to(out_dtype), ok)
