"""BOP19 pose-error functions: MSSD and MSPD over the BOP symmetry transformations (batched in torch over many
estimate/GT pairs), and VSD with distance maps and visibility masks as the BOP toolkit defines them.

Written by hand because no installable library provides them: the BOP toolkit pins numpy < 2 and its own renderer
set-up, so it cannot be a dependency. The definitions follow the toolkit's ``pose_error.{mssd,mspd,vsd}``,
``visibility.py`` ("bop19" mode) and ``misc.depth_im_to_dist_im_fast``:

* MSSD = min over symmetries S of max over model vertices x of ``|(R_e x + t_e) - (R_g (R_s x + t_s) + t_g)|`` (mm);
  set to inf without computing when ``|t_e - t_g| >= diameter``, as ``eval_calc_errors.py`` does.
* MSPD = the same with the 2D projections under K (px, OpenCV pixel centres, no +-0.5).
* VSD: the object rendered alone in both poses with the project renderer at image size, depth turned into
  distance from the camera centre with integer pixel coordinates, visibility ``[(d_model - d_test <= delta) or
  d_test == 0] and d_model > 0`` on float32 distance maps, the estimate's mask extended by ``visib_gt and d_est >
  0``, step cost ``|d_gt - d_est| / diameter >= tau`` on the intersection, unmatched union pixels cost 1, an empty
  union and non-overlapping projected bounding spheres give 1.
"""

from __future__ import annotations

import numpy as np
import torch

from epos_lightning.eval.protocol import VSD_TAUS
from epos_lightning.geometry.camera import transform_points
from epos_lightning.utils import check_intrinsics, check_shape

#: BOP19 VSD visibility tolerance (mm) for every dataset except ITODD (5 mm).
VSD_DELTA_MM = 15.0

# Elements of one (pairs x symmetries x vertices x 3) block; bounds the memory of MSSD/MSPD to ~130 MB in float64.
_CHUNK_ELEMENTS = 1 << 24


def _check_pairs(R_est, t_est, R_gt, t_gt) -> int:
    n = check_shape(R_est, "R_est", "P 3 3")["P"]
    for x, name, shape in ((t_est, "t_est", "P 3"), (R_gt, "R_gt", "P 3 3"), (t_gt, "t_gt", "P 3")):
        if check_shape(x, name, shape)["P"] != n:
            raise ValueError(f"{name}: expected {n} pairs like R_est, got shape {tuple(x.shape)}")
    return n


def _check_model(points, sym_R, sym_t) -> None:
    check_shape(points, "points", "V 3")
    if points.shape[0] == 0:
        raise ValueError("points: the model has no vertices")
    s = check_shape(sym_R, "sym_R", "S 3 3")["S"]
    if check_shape(sym_t, "sym_t", "S 3")["S"] != s or s == 0:
        raise ValueError(f"sym_t: expected {s} (>= 1) translations like sym_R, got shape {tuple(sym_t.shape)}")


def _symmetric_points(points: torch.Tensor, sym_R: torch.Tensor, sym_t: torch.Tensor) -> torch.Tensor:
    """Model points moved by every symmetry: ``R_s x + t_s``, shape (S, V, 3)."""
    return transform_points(sym_R, sym_t, points.expand(sym_R.shape[0], -1, -1))


def _nan_to_inf(x: torch.Tensor) -> torch.Tensor:
    """NaN (an undefined error, e.g. a projection at z = 0) becomes inf, which matches no threshold."""
    return torch.where(torch.isnan(x), torch.full_like(x, float("inf")), x)


def _chunks(num_pairs: int, num_syms: int, num_points: int):
    step = max(1, _CHUNK_ELEMENTS // max(1, num_syms * num_points * 3))
    for i in range(0, num_pairs, step):
        yield slice(i, min(num_pairs, i + step))


def mssd(R_est: torch.Tensor, t_est: torch.Tensor, R_gt: torch.Tensor, t_gt: torch.Tensor, points: torch.Tensor,
         sym_R: torch.Tensor, sym_t: torch.Tensor, diameter: float | None = None) -> torch.Tensor:
    """Maximum Symmetry-aware Surface Distance (mm) of P estimate/GT pairs of one object.

    Args:
        R_est, t_est, R_gt, t_gt: model-to-camera poses of the pairs (t in mm).
        points: all vertices of the evaluation model (mm, model frame).
        sym_R, sym_t: the object's symmetry transformations, identity included
            (:func:`epos_lightning.objects.model.symmetry_transformations`).
        diameter: when given, pairs with ``|t_est - t_gt| >= diameter`` get inf without being computed, as the
            BOP toolkit's ``eval_calc_errors.py`` does (no threshold of BOP19 can accept them).

    Shape:
        - R_est, R_gt: (P, 3, 3); t_est, t_gt: (P, 3); points: (V, 3); sym_R: (S, 3, 3); sym_t: (S, 3)
        - output: (P,)

    Example:
        A square plate with a half-turn symmetry about z: the estimate turned by 180 degrees has error 0, one
        shifted by 3 mm has error 3.

        >>> import torch
        >>> pts = torch.tensor([[-50.0, -50, 0], [50, -50, 0], [50, 50, 0], [-50, 50, 0]])
        >>> half = torch.diag(torch.tensor([-1.0, -1, 1]))
        >>> sym_R, sym_t = torch.stack([torch.eye(3), half]), torch.zeros(2, 3)
        >>> R_gt, t_gt = torch.eye(3)[None], torch.tensor([[0.0, 0, 500]])
        >>> mssd(half[None], t_gt, R_gt, t_gt, pts, sym_R, sym_t).tolist()
        [0.0]
        >>> mssd(R_gt, t_gt + torch.tensor([3.0, 0, 0]), R_gt, t_gt, pts, sym_R, sym_t).tolist()
        [3.0]
    """
    n = _check_pairs(R_est, t_est, R_gt, t_gt)
    _check_model(points, sym_R, sym_t)
    pts_s = _symmetric_points(points, sym_R, sym_t)  # (S, V, 3)
    out = torch.empty(n, dtype=points.dtype, device=points.device)
    for sl in _chunks(n, pts_s.shape[0], pts_s.shape[1]):
        est = transform_points(R_est[sl], t_est[sl], points.expand(R_est[sl].shape[0], -1, -1))  # (p, V, 3)
        gt = transform_points(R_gt[sl, None], t_gt[sl, None], pts_s.unsqueeze(0))  # (p, S, V, 3)
        d = torch.linalg.vector_norm(gt - est.unsqueeze(1), dim=-1)  # (p, S, V)
        out[sl] = d.amax(dim=-1).amin(dim=-1)
    if diameter is not None:
        far = torch.linalg.vector_norm(t_est - t_gt, dim=-1) >= diameter
        out = torch.where(far, torch.full_like(out, float("inf")), out)
    return _nan_to_inf(out)


def _project_folded(M: torch.Tensor, m: torch.Tensor, points: torch.Tensor) -> torch.Tensor:
    """Pixels of model points under the projection ``K [R | t]`` folded into ``M = K R``, ``m = K t``.

    One matrix product per point instead of a transform followed by a projection (MSPD projects up to ~10^7 points
    per pair); the result equals ``project_points(transform_points(R, t, x), K)``, pixel centres at integers.
    """
    h = points @ M.transpose(-1, -2) + m.unsqueeze(-2)
    return h[..., :2] / h[..., 2:]


#: Vertices used for the lower bounds that let MSPD skip symmetries (any subset gives a valid bound).
_BOUND_POINTS = 256


def mspd(R_est: torch.Tensor, t_est: torch.Tensor, R_gt: torch.Tensor, t_gt: torch.Tensor, K: torch.Tensor,
         points: torch.Tensor, sym_R: torch.Tensor, sym_t: torch.Tensor) -> torch.Tensor:
    """Maximum Symmetry-aware Projection Distance (px, at the image's own resolution) of P pairs of one object.

    BOP19 scores it multiplied by 640 / image width; that normalisation happens at scoring time. A pair whose
    projection is undefined (a point at z = 0) gets inf.

    The value is exact; for objects with many symmetries it is found without evaluating every one: the maximum
    over a subset of the vertices bounds each symmetry's error from below, symmetries are evaluated in the order of
    their bounds, and the search stops once the best exact error is at most the next bound.

    Shape:
        - R_est, R_gt: (P, 3, 3); t_est, t_gt: (P, 3); K: (3, 3) or (P, 3, 3); points: (V, 3);
          sym_R: (S, 3, 3); sym_t: (S, 3)
        - output: (P,)

    Example:
        At 500 mm and f = 500 px, 1 mm sideways is 1 px; the half-turn of a symmetric plate is no error.

        >>> import torch
        >>> pts = torch.tensor([[-50.0, -50, 0], [50, -50, 0], [50, 50, 0], [-50, 50, 0]])
        >>> half = torch.diag(torch.tensor([-1.0, -1, 1]))
        >>> sym_R, sym_t = torch.stack([torch.eye(3), half]), torch.zeros(2, 3)
        >>> K = torch.tensor([[500.0, 0, 320], [0, 500, 240], [0, 0, 1]])
        >>> R_gt, t_gt = torch.eye(3)[None], torch.tensor([[0.0, 0, 500]])
        >>> R_est = torch.stack([half, torch.eye(3)])
        >>> t_est = torch.tensor([[0.0, 0, 500], [2.0, 0, 500]])
        >>> mspd(R_est, t_est, R_gt.expand(2, 3, 3), t_gt.expand(2, 3), K, pts, sym_R, sym_t).tolist()
        [0.0, 2.0]
    """
    n = _check_pairs(R_est, t_est, R_gt, t_gt)
    _check_model(points, sym_R, sym_t)
    check_intrinsics(K, "K")
    if K.dim() == 2:
        K = K.expand(n, 3, 3)
    elif K.shape[0] != n:
        raise ValueError(f"K: expected (3, 3) or ({n}, 3, 3), got {tuple(K.shape)}")
    K = K.to(points.dtype)
    num_s, num_v = sym_R.shape[0], points.shape[0]
    M_est, m_est = K @ R_est, (K @ t_est.unsqueeze(-1)).squeeze(-1)  # (P, 3, 3), (P, 3)
    KR_gt, m_gt = K @ R_gt, (K @ t_gt.unsqueeze(-1)).squeeze(-1)
    # The GT posed by symmetry s projects with M = K R_gt R_s and m = K R_gt t_s + K t_gt.
    M_gt = KR_gt.unsqueeze(1) @ sym_R  # (P, S, 3, 3)
    m_gt = (KR_gt.unsqueeze(1) @ sym_t.unsqueeze(-1)).squeeze(-1) + m_gt.unsqueeze(1)  # (P, S, 3)
    out = torch.empty(n, dtype=points.dtype, device=points.device)
    if num_s <= 8 or num_v <= 2 * _BOUND_POINTS:
        for sl in _chunks(n, num_s, num_v):
            est = _project_folded(M_est[sl], m_est[sl], points)  # (p, V, 2)
            gt = _project_folded(M_gt[sl], m_gt[sl], points)  # (p, S, V, 2)
            out[sl] = torch.linalg.vector_norm(gt - est.unsqueeze(1), dim=-1).amax(-1).amin(-1)
        return _nan_to_inf(out)
    sub = points[torch.linspace(0, num_v - 1, _BOUND_POINTS, device=points.device).round().long()]
    max_block = max(1, _CHUNK_ELEMENTS // (num_v * 3))
    for i in range(n):
        est = _project_folded(M_est[i], m_est[i], points)  # (V, 2)
        gt_sub = _project_folded(M_gt[i], m_gt[i], sub)  # (S, b, 2)
        est_sub = _project_folded(M_est[i], m_est[i], sub)
        bound = _nan_to_inf(torch.linalg.vector_norm(gt_sub - est_sub, dim=-1).amax(-1))
        order = torch.argsort(bound)
        bounds_sorted = bound[order].tolist()
        best, j, block = float("inf"), 0, 4
        while j < num_s and bounds_sorted[j] < best:
            idx = order[j:j + block]
            gt = _project_folded(M_gt[i, idx], m_gt[i, idx], points)  # (b, V, 2)
            err = _nan_to_inf(torch.linalg.vector_norm(gt - est, dim=-1).amax(-1))
            best = min(best, float(err.min()))
            j, block = j + block, min(2 * block, max_block)
        out[i] = best
    return out


# ----------------------------------------------------------------------------------------------------------- VSD


def depth_to_distance(depth_mm: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Distance (mm) from the camera centre of each pixel's 3D point, from a depth map (Z in mm; 0 = none).

    ``dist(u, v) = d * sqrt(((u - cx) / fx)^2 + ((v - cy) / fy)^2 + 1)`` with integer pixel indices (u, v), as the
    toolkit's ``misc.depth_im_to_dist_im_fast``. K's skew is ignored there as well.

    Shape:
        - depth_mm: (H, W); K: (3, 3) -> (H, W) float64
    """
    depth = np.asarray(depth_mm)
    if depth.ndim != 2:
        raise ValueError(f"depth_mm: expected an (H, W) map, got shape {depth.shape}")
    K = np.asarray(K, dtype=np.float64)
    h, w = depth.shape
    xs = (np.arange(w, dtype=np.float64) - K[0, 2]) / K[0, 0]
    ys = (np.arange(h, dtype=np.float64) - K[1, 2]) / K[1, 1]
    return depth.astype(np.float64) * np.sqrt(xs[None, :] ** 2 + ys[:, None] ** 2 + 1.0)


def visibility_mask(dist_test: np.ndarray, dist_model: np.ndarray, delta_mm: float) -> np.ndarray:
    """Pixels where a rendered model is visible in the test image, BOP19 mode (missing test depth = visible).

    ``[(d_model - d_test <= delta) or (d_test == 0)] and (d_model > 0)`` on float32 distance maps.

    Shape:
        - dist_test, dist_model: (H, W) -> (H, W) bool
    """
    d_test = np.asarray(dist_test, dtype=np.float32)
    d_model = np.asarray(dist_model, dtype=np.float32)
    if d_test.shape != d_model.shape:
        raise ValueError(f"dist_model: expected the shape of dist_test {d_test.shape}, got {d_model.shape}")
    return (((d_model - d_test) <= np.float32(delta_mm)) | (d_test == 0)) & (d_model > 0)


def vsd_from_distances(dist_est: np.ndarray, dist_gt: np.ndarray, dist_test: np.ndarray, diameter: float,
                       delta_mm: float = VSD_DELTA_MM, taus: tuple[float, ...] = VSD_TAUS) -> np.ndarray:
    """VSD for each tau from the distance maps of the estimate, the GT (each rendered alone) and the test image.

    Args:
        diameter: object diameter (mm); the tolerances are ``tau * diameter``.
        delta_mm: visibility tolerance (15 mm in BOP19, 5 mm for ITODD).

    Shape:
        - dist_est, dist_gt, dist_test: (H, W) -> (T,) float64 with T = len(taus)
    """
    if not diameter > 0:
        raise ValueError(f"diameter: expected a positive number (mm), got {diameter!r}")
    visib_gt = visibility_mask(dist_test, dist_gt, delta_mm)
    visib_est = visibility_mask(dist_test, dist_est, delta_mm) | (visib_gt & (np.asarray(dist_est) > 0))
    inter = visib_gt & visib_est
    union_count = int((visib_gt | visib_est).sum())
    if union_count == 0:
        return np.ones(len(taus))
    outside = union_count - int(inter.sum())
    dists = np.abs(np.asarray(dist_gt, dtype=np.float64)[inter] - np.asarray(dist_est, dtype=np.float64)[inter])
    dists /= float(diameter)
    return np.array([(int((dists >= tau).sum()) + outside) / float(union_count) for tau in taus])


def spheres_overlap(radius_mm: float, t_a: np.ndarray, t_b: np.ndarray) -> bool:
    """Whether the projections of two spheres of ``radius_mm`` centred at ``t_a``, ``t_b`` (camera frame) overlap.

    Compared on the normalised image plane as the toolkit's ``misc.overlapping_sphere_projections``; a centre at or
    behind the camera (z <= 0) counts as no overlap.
    """
    t_a = np.asarray(t_a, dtype=np.float64).reshape(3)
    t_b = np.asarray(t_b, dtype=np.float64).reshape(3)
    if t_a[2] <= 0 or t_b[2] <= 0:
        return False
    dist = np.linalg.norm(t_a[:2] / t_a[2] - t_b[:2] / t_b[2])
    return bool(dist < radius_mm / t_a[2] + radius_mm / t_b[2])


def render_depth(renderer, obj_index: int, R_m2c: np.ndarray, t_m2c: np.ndarray, K: np.ndarray,
                 width: int, height: int) -> np.ndarray:
    """Depth (mm, 0 = background) of one object rendered alone at image size; empty when its centre is behind the
    camera (the project renderer refuses such poses, and nothing of the object would be in front of it anyway)."""
    from epos_lightning.render.renderer import Instance

    t = np.asarray(t_m2c, dtype=np.float64).reshape(3)
    if t[2] <= 0:
        return np.zeros((height, width), dtype=np.float32)
    return renderer.render(K, [Instance(obj_index, np.asarray(R_m2c, dtype=np.float64).reshape(3, 3), t)],
                           width, height).depth_mm


def vsd_image(renderer, obj_index: int, diameter: float, est_R: np.ndarray, est_t: np.ndarray, gt_R: np.ndarray,
              gt_t: np.ndarray, depth_test_mm: np.ndarray, K: np.ndarray, delta_mm: float = VSD_DELTA_MM,
              taus: tuple[float, ...] = VSD_TAUS) -> np.ndarray:
    """VSD of every (estimate, GT) pair of one object in one image, rendering each pose once.

    Pairs whose projected bounding spheres (radius diameter / 2) do not overlap get 1 without rendering, as in the
    toolkit's ``eval_calc_errors.py``.

    Shape:
        - est_R: (E, 3, 3), est_t: (E, 3), gt_R: (G, 3, 3), gt_t: (G, 3) mm; depth_test_mm: (H, W); K: (3, 3)
        - output: (E, G, T) float64
    """
    depth_test = np.asarray(depth_test_mm)
    if depth_test.ndim != 2:
        raise ValueError(f"depth_test_mm: expected an (H, W) map, got shape {depth_test.shape}")
    K = np.asarray(K, dtype=np.float64)
    h, w = depth_test.shape
    est_R = np.asarray(est_R, dtype=np.float64).reshape(-1, 3, 3)
    est_t = np.asarray(est_t, dtype=np.float64).reshape(-1, 3)
    gt_R = np.asarray(gt_R, dtype=np.float64).reshape(-1, 3, 3)
    gt_t = np.asarray(gt_t, dtype=np.float64).reshape(-1, 3)
    out = np.ones((len(est_t), len(gt_t), len(taus)))
    overlap = np.array([[spheres_overlap(0.5 * diameter, te, tg) for tg in gt_t] for te in est_t], dtype=bool)
    if not overlap.any():
        return out
    dist_test = depth_to_distance(depth_test, K)
    dist_gt: dict[int, np.ndarray] = {}
    for e in range(len(est_t)):
        if not overlap[e].any():
            continue
        dist_est = depth_to_distance(render_depth(renderer, obj_index, est_R[e], est_t[e], K, w, h), K)
        for g in np.nonzero(overlap[e])[0]:
            if g not in dist_gt:
                dist_gt[g] = depth_to_distance(render_depth(renderer, obj_index, gt_R[g], gt_t[g], K, w, h), K)
            out[e, g] = vsd_from_distances(dist_est, dist_gt[g], dist_test, diameter, delta_mm, taus)
    return out
