"""Batched minimal absolute-pose solver (P3P) in the Lambda Twist formulation, on torch tensors.

Written by hand (kornia has no P3P). The three law-of-cosines equations ``|l_i y_i - l_j y_j|^2 = a_ij`` in the
unknown depths ``l`` are reduced to the intersection of two conics ``l^T D1 l = 0`` and ``l^T D2 l = 0`` (Persson
and Nordberg, "Lambda Twist", ECCV 2018). A degenerate member ``D0 = D1 + g D2`` of their pencil (a root of a
cubic) is a pair of planes through the origin; intersecting each plane with the second conic gives up to four
depth vectors, which a few Newton steps on the original equations polish. Unlike the paper we pick, among the
real roots of the cubic, the one whose ``D0`` is the most clearly indefinite (best-conditioned plane pair), and we
split ``D0`` with its null vector instead of an eigen-decomposition, so that everything stays closed-form and
batched. Every real solution with positive depths is returned with a validity mask; all outputs are finite.

The algebra is written on structures of arrays: every scalar of a sample (a coordinate, a matrix entry) is one
contiguous vector over the batch, so each step is one vectorised operation instead of a reduction or a strided
gather over trailing size-3 dimensions (on CPU much faster than the same algebra on (*, 3, 3) tensors; the
figures are in the README's fitter benchmark). What treats the three points or coordinates alike (unit bearings,
the degeneracy tests, the frames and the final pose) runs on the stacked (3, 3, n) tensors instead, one operation
for all nine components, which keeps the number of dispatched operations per call down (it dominates for the
small batches of the fitter's first chunks).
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


def _cross(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Cross product of (*, 3) tensors (element-wise: torch.linalg.cross is several times slower on CPU)."""
    a0, a1, a2 = a.unbind(-1)
    b0, b1, b2 = b.unbind(-1)
    return torch.stack([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0], -1)


# Structure-of-arrays helpers: a 3-vector is a tuple of three tensors of one shape, a symmetric 3x3 matrix the tuple
# (m00, m01, m02, m11, m12, m22).

def _vdot(a, b):
    return torch.addcmul(torch.addcmul(a[0] * b[0], a[1], b[1]), a[2], b[2])


def _vcross(a, b):
    return (a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0])


def _vnorm(a):
    return _vdot(a, a).sqrt()


def _vunit(a, tiny: float):
    inv = _vnorm(a).clamp_min(tiny).reciprocal()
    return tuple(c * inv for c in a)


def _vsub(a, b):
    return tuple(x - y for x, y in zip(a, b))


def _smul(M, v):
    m00, m01, m02, m11, m12, m22 = M
    return (m00 * v[0] + m01 * v[1] + m02 * v[2], m01 * v[0] + m11 * v[1] + m12 * v[2],
            m02 * v[0] + m12 * v[1] + m22 * v[2])


def _squad(v, M, w):
    """v^T M w for a symmetric M."""
    return _vdot(v, _smul(M, w))


def _sdet(M):
    m00, m01, m02, m11, m12, m22 = M
    return m00 * (m11 * m22 - m12 * m12) - m01 * (m01 * m22 - m12 * m02) + m02 * (m01 * m12 - m11 * m02)


def _strace_adj_prod(M, N):
    """trace(adj(M) N) for symmetric M and N (adj(M) is symmetric too)."""
    m00, m01, m02, m11, m12, m22 = M
    n00, n01, n02, n11, n12, n22 = N
    c00, c11, c22 = m11 * m22 - m12 * m12, m00 * m22 - m02 * m02, m00 * m11 - m01 * m01
    c01, c02, c12 = m02 * m12 - m01 * m22, m01 * m12 - m02 * m11, m01 * m02 - m00 * m12
    return c00 * n00 + c11 * n11 + c22 * n22 + 2 * (c01 * n01 + c02 * n02 + c12 * n12)


def _null_vector(D, tiny: float):
    """Unit null vector of (nearly) rank-2 symmetric matrices: the largest cross product of two rows."""
    m00, m01, m02, m11, m12, m22 = D
    r0, r1, r2 = (m00, m01, m02), (m01, m11, m12), (m02, m12, m22)
    best = _vcross(r0, r1)
    nbest = _vnorm(best)
    for cand in (_vcross(r0, r2), _vcross(r1, r2)):
        n = _vnorm(cand)
        take = n > nbest  # the first of equal norms wins, as argmax
        best = tuple(torch.where(take, c, b) for c, b in zip(cand, best))
        nbest = torch.maximum(n, nbest)
    return _vunit(best, tiny)


def _orthonormal_complement(z, tiny: float):
    """Two unit vectors completing z to an orthonormal basis: p = z x e (e the axis of z's smallest component)."""
    a0, a1, a2 = (c.abs() for c in z)
    k0 = (a0 <= a1) & (a0 <= a2)
    k1 = ~k0 & (a1 <= a2)
    zero = torch.zeros_like(z[0])
    # z x e0 = (0, z2, -z1), z x e1 = (-z2, 0, z0), z x e2 = (z1, -z0, 0)
    p = (torch.where(k0, zero, torch.where(k1, -z[2], z[1])),
         torch.where(k0, z[2], torch.where(k1, zero, -z[0])),
         torch.where(k0, -z[1], torch.where(k1, z[0], zero)))
    p = _vunit(p, tiny)
    return p, _vcross(z, p)


def _norm(v: torch.Tensor, dim: int, keepdim: bool = True) -> torch.Tensor:
    """Euclidean norm along a short leading dimension (``vector_norm`` reduces a strided dimension slowly on CPU)."""
    return v.square().sum(dim, keepdim=keepdim).sqrt()


def _stacked_frame(points: torch.Tensor, tiny: float) -> torch.Tensor:
    """Right-handed orthonormal frames of point triples, e1 along p2 - p1, e3 normal to the triangle.

    Shape:
        - points: (3 points, 3 coordinates, *) -> (3 axes, 3 coordinates, *)
    """
    d = points[1:] - points[:1]
    e1 = d[0] / _norm(d[0], 0).clamp_min(tiny)
    e3 = torch.linalg.cross(d[0], d[1], dim=0)
    e3 = e3 / _norm(e3, 0).clamp_min(tiny)
    return torch.stack([e1, torch.linalg.cross(e3, e1, dim=0), e3])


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

    Example:
        Three points 500 mm in front of the camera, seen at the identity rotation: one of the solutions is it.

        >>> import torch
        >>> X = torch.tensor([[0.0, 0, 0], [100, 0, 0], [0, 100, 0]], dtype=torch.float64)
        >>> rays = X + torch.tensor([0.0, 0, 500])
        >>> sol = solve_p3p(rays / rays.norm(dim=-1, keepdim=True), X)
        >>> err = (sol.t_m2c - torch.tensor([0.0, 0, 500])).norm(dim=-1)
        >>> bool((sol.valid & (err < 1e-6)).any())
        True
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
    yb, xb = bearings.reshape(-1, 3, 3), points_3d.reshape(-1, 3, 3)

    # A sum is finite only if every term is (inf - inf is NaN): one test per sample instead of two reductions.
    finite = torch.isfinite(yb.sum((-2, -1)) + xb.sum((-2, -1)))
    # (3 points, 3 coordinates, n samples): every scalar is a contiguous vector over the samples. What treats the
    # three points or coordinates alike is one operation on the stacked tensor.
    eye = torch.eye(3, dtype=dtype, device=device).unsqueeze(-1)
    yT = torch.where(finite, yb.permute(1, 2, 0), eye).contiguous()
    xT = torch.where(finite, xb.permute(1, 2, 0), eye).contiguous()
    yT = yT / _norm(yT, 1).clamp_min(tiny)
    edges = xT[1:] - xT[:1]
    area = _norm(torch.linalg.cross(edges[0], edges[1], dim=0), 0, keepdim=False)
    size = (xT - xT.mean(0, keepdim=True)).square().sum((0, 1))
    pairs = torch.linalg.cross(yT[[0, 0, 1]], yT[[1, 2, 2]], dim=1)
    ray_sep = _norm(pairs, 1, keepdim=False).amin(0)
    nondegenerate = finite & (area > 1e3 * eps * size) & (size > 0) & (ray_sep > 1e-9)
    # Degenerate samples (collinear or coincident points, repeated rays, padding) would drive the algebra into
    # denormal numbers, which are very slow on CPU; solve a well-posed stand-in instead and mark it invalid.
    x_ref = torch.tensor([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]], dtype=dtype, device=device)
    y_ref = x_ref + torch.tensor([0.1, 0.2, 3.0], dtype=dtype, device=device)
    y_ref = y_ref / _norm(y_ref, 1)
    xT = torch.where(nondegenerate, xT, x_ref.unsqueeze(-1))
    yT = torch.where(nondegenerate, yT, y_ref.unsqueeze(-1))
    x = [tuple(v.unbind(0)) for v in xT.unbind(0)]
    y = [tuple(v.unbind(0)) for v in yT.unbind(0)]
    x1, x2, x3 = x
    y1, y2, y3 = y

    d12, d13, d23 = _vsub(x1, x2), _vsub(x1, x3), _vsub(x2, x3)
    a12, a13, a23 = _vdot(d12, d12), _vdot(d13, d13), _vdot(d23, d23)
    scale = ((a12 + a13 + a23) / 3).clamp_min(tiny)
    a12, a13, a23 = a12 / scale, a13 / scale, a23 / scale
    b12, b13, b23 = -_vdot(y1, y2), -_vdot(y1, y3), -_vdot(y2, y3)  # half of the paper's b_ij

    # D1 = a23 M12 - a12 M23 and D2 = a23 M13 - a13 M23 with M12 = [[1, b12, 0], [b12, 1, 0], [0, 0, 0]],
    # M13 = [[1, 0, b13], [0, 0, 0], [b13, 0, 1]], M23 = [[0, 0, 0], [0, 1, b23], [0, b23, 1]].
    zero = torch.zeros_like(a12)
    D1 = (a23, a23 * b12, zero, a23 - a12, -a12 * b23, -a12)
    D2 = (a23, zero, a23 * b13, -a13, -a13 * b23, a23 - a13)
    det1, det2 = _sdet(D1), _sdet(D2)
    # Parameterise the pencil so that the cubic's leading coefficient is the larger determinant.
    swap = det1.abs() > det2.abs()
    A = tuple(torch.where(swap, e2, e1) for e1, e2 in zip(D1, D2))
    B = tuple(torch.where(swap, e1, e2) for e1, e2 in zip(D1, D2))
    p3 = torch.where(swap, det1, det2)
    p0 = torch.where(swap, det2, det1)
    p2 = _strace_adj_prod(B, A)
    p1 = _strace_adj_prod(A, B)
    roots, real = _cubic_real_roots(p3, p2, p1, p0)  # (n, 3)
    # Both conics singular: A itself is a degenerate member.
    both_singular = p3.abs() <= 1e-12 * (p2.abs() + p1.abs() + tiny)
    roots = torch.where(both_singular.unsqueeze(-1), torch.zeros_like(roots), roots)

    # Pick the real root whose degenerate conic is the best-conditioned plane pair (entries of shape (n, 3)).
    D0 = tuple(torch.addcmul(a.unsqueeze(-1), roots, b.unsqueeze(-1)) for a, b in zip(A, B))
    z = _null_vector(D0, tiny)
    p, q = _orthonormal_complement(z, tiny)
    ga, gb, gc = _squad(p, D0, p), _squad(p, D0, q), _squad(q, D0, q)
    merit = (gb * gb - ga * gc) / (ga * ga + 2 * gb * gb + gc * gc + tiny)
    merit = torch.where(real & torch.isfinite(merit), merit, torch.full_like(merit, -2.0))
    best = merit.argmax(-1, keepdim=True)

    def pick(v):
        return torch.gather(v, -1, best).squeeze(-1)

    z, p, q = (tuple(pick(c) for c in v) for v in (z, p, q))
    ga, gb, gc = pick(ga), pick(gb), pick(gc)
    plane_ok = pick(merit) >= 0

    # Each plane of D0 (direction l) cut with the conic B: two directions per plane, four depth vectors in all,
    # ordered (plane 1, cut 1), (plane 1, cut 2), (plane 2, cut 1), (plane 2, cut 2).
    (l1a, l1b), (l2a, l2b), _ = _homogeneous_quadratic(ga, gb, gc)
    la, lb = torch.stack([l1a, l2a], -1), torch.stack([l1b, l2b], -1)  # (n, 2)
    u = _vunit(tuple(torch.addcmul(la * pc.unsqueeze(-1), lb, qc.unsqueeze(-1)) for pc, qc in zip(p, q)), tiny)
    z2 = tuple(c.unsqueeze(-1) for c in z)
    B2 = tuple(c.unsqueeze(-1) for c in B)
    qa, qb, qc = _squad(u, B2, u), _squad(u, B2, z2), _squad(z2, B2, z2)
    (r1a, r1b), (r2a, r2b), real2 = _homogeneous_quadratic(qa, qb, qc)  # (n, 2)
    ra = torch.stack([r1a, r2a], -1).flatten(-2)  # (n, 4)
    rb = torch.stack([r1b, r2b], -1).flatten(-2)
    ok = torch.stack([real2, real2], -1).flatten(-2) & plane_ok.unsqueeze(-1)
    u4 = tuple(c.unsqueeze(-1).expand(-1, 2, 2).flatten(-2) for c in u)
    v = tuple(torch.addcmul(ra * uc, rb, zc) for uc, zc in zip(u4, z2))
    # v^T (M12 + M13 + M23) v, the sum being [[2, b12, b13], [b12, 2, b23], [b13, b23, 2]].
    c12, c13, c23 = b12.unsqueeze(-1), b13.unsqueeze(-1), b23.unsqueeze(-1)
    form = 2 * (_vdot(v, v) + c12 * v[0] * v[1] + c13 * v[0] * v[2] + c23 * v[1] * v[2])
    k = ((a12 + a13 + a23).unsqueeze(-1) / form.clamp_min(tiny)).clamp_min(0).sqrt()
    k = k * torch.sign(v[0] + v[1] + v[2])
    l1, l2, l3 = (c * k for c in v)
    ok = ok & (form > tiny)

    # Gauss-Newton polish of the depths on the three original equations F = 0, with half their Jacobian
    # [[g12, h12, 0], [g13, 0, h13], [0, g23, h23]], g_ij = l_i + c_ij l_j and h_ij = l_j + c_ij l_i, for which
    # F_ij = l_i g_ij + l_j h_ij - a_ij; the step is adj(J/2) F / (2 det(J/2)).
    s12, s13, s23 = a12.unsqueeze(-1), a13.unsqueeze(-1), a23.unsqueeze(-1)
    for _ in range(newton_steps):
        g12, h12 = torch.addcmul(l1, c12, l2), torch.addcmul(l2, c12, l1)
        g13, h13 = torch.addcmul(l1, c13, l3), torch.addcmul(l3, c13, l1)
        g23, h23 = torch.addcmul(l2, c23, l3), torch.addcmul(l3, c23, l2)
        F1 = torch.addcmul(l1 * g12, l2, h12).sub_(s12)
        F2 = torch.addcmul(l1 * g13, l3, h13).sub_(s13)
        F3 = torch.addcmul(l2 * g23, l3, h23).sub_(s23)
        m1, m2, m3 = h13 * g23, h12 * h23, h12 * h13
        det = -torch.addcmul(g12 * m1, g13, m2)
        jmax = torch.stack([g12, h12, g13, h13, g23, h23]).abs().amax(0)
        good = det.abs() > 1e-10 * (jmax ** 3 + tiny)
        ninv = torch.where(good, det, torch.ones_like(det)).reciprocal().mul_(-0.5)
        d1 = torch.addcmul(m1 * F1, m2, F2).addcmul_(m3, F3, value=-1).mul_(ninv)
        d2 = torch.addcmul(g13 * h23 * F1, g12 * h23, F2, value=-1).addcmul_(g12 * h13, F3).mul_(ninv)
        d3 = torch.addcmul(g12 * g23 * F2, h12 * g13, F3).addcmul_(g13 * g23, F1, value=-1).mul_(ninv)
        upd = good & torch.isfinite(d1 + d2 + d3)
        l1, l2, l3 = torch.where(upd, l1 - d1, l1), torch.where(upd, l2 - d2, l2), torch.where(upd, l3 - d3, l3)

    lam = torch.stack([l1, l2, l3]) * scale.sqrt().unsqueeze(-1)  # (3 points, n, 4)
    ok = ok & nondegenerate.unsqueeze(-1) & ((lam > 0) & torch.isfinite(lam)).all(0)

    # Pose from the three camera-frame points: align two orthonormal frames, then the centroids.
    Pc = lam.unsqueeze(1) * yT.unsqueeze(-1)  # (3 points, 3 coordinates, n, 4)
    Fw = _stacked_frame(xT.unsqueeze(-1), tiny)  # (3 axes, 3 coordinates, n, 1)
    Fc = _stacked_frame(Pc, tiny)
    # R = Fc Fw^T = sum_k Fc_k Fw_k^T: (3, 3, n, 4)
    R = torch.addcmul(torch.addcmul(Fc[0].unsqueeze(1) * Fw[0].unsqueeze(0), Fc[1].unsqueeze(1), Fw[1].unsqueeze(0)),
                      Fc[2].unsqueeze(1), Fw[2].unsqueeze(0))
    t = Pc.mean(0) - (R * xT.mean(0).unsqueeze(-1)).sum(1)  # (3, n, 4)
    R = R.permute(2, 3, 0, 1).reshape(-1, 4, 3, 3)
    t = t.permute(1, 2, 0).contiguous()
    ok = ok & torch.isfinite(R.view(*ok.shape, 9).sum(-1) + t.sum(-1))
    R = torch.where(ok[..., None, None], R, torch.eye(3, dtype=dtype, device=device))
    t = torch.where(ok.unsqueeze(-1), t, torch.zeros_like(t))
    return P3PSolutions(R.view(*batch, 4, 3, 3).to(out_dtype), t.view(*batch, 4, 3).to(out_dtype),
                        ok.view(*batch, 4))
