"""Batched multi-instance PnP-RANSAC of EPOS (paper Sec. 3.3) on torch tensors: the public :func:`fit_poses`.

Written by hand on torch: no library has a batched PnP-RANSAC over many-to-many correspondences (kornia offers
only a DLT PnP, and none of this uses kornia); P3P, EPnP and the LM are this package's ``geometry/``. Many problems
(one object in one image each) are solved at once, each by the same steps as the authors' GC-RANSAC/Progressive-X
set-up in their published code, arranged for batches:

* hypotheses: triplets sampled PROSAC-style (confidence order, blending to uniform) or uniformly, rejected when
  they repeat a pixel, when their 2D triangle is smaller than ``tau_t_px2`` or their 3D points are collinear;
  P3P gives up to four poses each, poses with points behind the camera or det(R) < 0 are dropped;
* verification: every hypothesis of a chunk is first scored on a fixed random subset of the correspondences, the
  best few per problem then get the paper's quality q on all of them (per-pixel maximum of the soft support
  with the truncated threshold ``truncation * tau_r_px``, 6 px by default as in the authors' code);
* optional local optimisation of the best-so-far hypothesis after each chunk: least squares (LM) on its
  per-pixel inliers, or with spatially coherent inlier selection (a batched mean-field stand-in for GC-RANSAC's
  graph cut on the 5D neighbourhood graph ``[u, v, 0.1 x, 0.1 y, 0.1 z]``, radius ``tau_d``); kept only when q
  improves; off by default because the benchmark showed no gain;
* early stop per problem once q >= ``tau_q`` (checked after every chunk); a problem that used its ``tau_i``
  iterations goes on, up to ``extra_iterations`` more, while RANSAC's count for the inlier share of its best pose
  says it may still miss an all-inlier sample (the hard problems get the hypotheses, the easy ones do not pay);
* final EPnP + LM refinement of the best hypothesis: one LM whose inliers are re-selected before every
  iteration, among the candidates near the start pose; an instance is accepted with at least ``min_inliers``
  inlier pixels;
* several instances: after each accepted instance the *whole pixels* it explains are removed and the search
  repeats; then a PEARL-like step assigns every pixel to the instance that explains it best, and refits.

The per-instance ``score`` is the quality q of the final pose over all pixels of the problem, so it ranks a
well-supported instance above a poorly supported one.

On CPU the scoring of many hypotheses against many correspondences runs in cache-sized blocks of problems, and
everything runs under ``torch.inference_mode`` (the result holds ordinary tensors).
"""

from __future__ import annotations

import functools
import math
from typing import Literal, NamedTuple

import torch

from epos_lightning.fitting.quality import PixelIndex, compact_pixel_ids, pixel_min, pose_quality, soft_support
from epos_lightning.geometry.epnp import solve_epnp
from epos_lightning.geometry.lm import refine_pose_lm
from epos_lightning.geometry.p3p import _cross, solve_p3p
from epos_lightning.utils import check_shape


class PoseFitResult(NamedTuple):
    """Poses of up to I instances per problem (I = max(max_instances), at least 1).

    Attributes:
        R_m2c: (B, I, 3, 3) rotations, model to camera (identity where not found).
        t_m2c: (B, I, 3) translations in mm (zero where not found).
        score: (B, I) quality q of the pose over all pixels of the problem, in [0, 1] (0 where not found).
        found: (B, I) bool.
        num_inliers: (B, I) int64 inlier pixels (each pixel counted once, through its best correspondence).
        num_inlier_correspondences: (B, I) int64 correspondences within the inlier threshold.
        iterations: (B, I) int64 hypothesis-generation iterations spent on each instance.
    """

    R_m2c: torch.Tensor
    t_m2c: torch.Tensor
    score: torch.Tensor
    found: torch.Tensor
    num_inliers: torch.Tensor
    num_inlier_correspondences: torch.Tensor
    iterations: torch.Tensor


class _Problems(NamedTuple):
    u: torch.Tensor  # (B, N, 2) px
    X: torch.Tensor  # (B, N, 3) mm
    bearings: torch.Tensor  # (B, N, 3)
    K: torch.Tensor  # (B, 3, 3)
    order: torch.Tensor  # (B, N) correspondence indices by decreasing confidence, valid first
    pixels: PixelIndex
    subset: torch.Tensor  # (B, M) correspondence indices for the pre-scoring
    rkey: torch.Tensor  # (B, N) fixed random keys in [0, 1) that pick LM subsets deterministically


def _take(x: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """Gather rows ``idx`` (B, ...) of per-problem tensors x (B, N, ...)."""
    B = x.shape[0]
    flat = idx.reshape(B, -1)
    out = torch.gather(x, 1, flat.view(B, -1, *([1] * (x.dim() - 2))).expand(B, flat.shape[1], *x.shape[2:]))
    return out.view(*idx.shape, *x.shape[2:])


def _errors(R: torch.Tensor, t: torch.Tensor, u: torch.Tensor, X: torch.Tensor, K: torch.Tensor,
            mask_behind: bool = True) -> torch.Tensor:
    """Squared reprojection errors of H poses per problem, +inf behind the camera.

    With ``mask_behind=False`` points behind the camera are not marked: with z floored at 1e-6 mm they project far
    outside any image (cheaper where only the soft support is wanted, which is 0 there either way).

    Shape: R (B, H, 3, 3), t (B, H, 3), u (B, N, 2), X (B, N, 3), K (B, 3, 3) -> (B, H, N)
    """
    B, H = R.shape[:2]
    N = X.shape[1]
    KR = (K.unsqueeze(1) @ R).reshape(B, H * 3, 3)
    Kt = (K.unsqueeze(1) @ t.unsqueeze(-1)).reshape(B, H * 3, 1)
    # One (3H, 3) x (3, N) product per problem; the (B, H, 3, N) layout keeps each coordinate row contiguous in N
    # for the element-wise steps below (2-3x faster on CPU than the point-major layout).
    P = torch.baddbmm(Kt, KR, X.transpose(1, 2)).view(B, H, 3, N)
    z = P[:, :, 2]
    iz = z.clamp_min(1e-6).reciprocal_()
    du = torch.addcmul(-u[..., 0].unsqueeze(1), P[:, :, 0], iz)
    dv = torch.addcmul(-u[..., 1].unsqueeze(1), P[:, :, 1], iz)
    e2 = du.mul_(du).addcmul_(dv, dv)
    # Inputs are sanitised and poses finite, so e2 is finite wherever the point is in front of the camera.
    return e2.masked_fill_(z <= 1e-6, float("inf")) if mask_behind else e2


def _inlier_weights(e2: torch.Tensor, pixels: PixelIndex, valid: torch.Tensor, tau_px: float) -> torch.Tensor:
    """1 for the best correspondence of each pixel when it lies within ``tau_px``, else 0.

    Shape: e2 (B, H, N), valid (B, N) -> (B, H, N)
    """
    e2v = torch.where(valid.unsqueeze(1), e2, torch.full_like(e2, float("inf")))
    best = pixel_min(e2v, pixels.index, pixels.num_slots)
    best_c = torch.gather(best, 2, pixels.index.unsqueeze(1).expand_as(e2v))
    return ((e2v <= best_c) & (e2v < tau_px * tau_px)).to(e2.dtype)


def _count_inlier_pixels(w: torch.Tensor, pixels: PixelIndex) -> torch.Tensor:
    B, H, N = w.shape
    out = torch.zeros(B, H, pixels.num_slots + 1, dtype=w.dtype, device=w.device)
    out.scatter_reduce_(2, pixels.index.unsqueeze(1).expand(B, H, N), w, reduce="amax", include_self=True)
    return out[..., :-1].sum(-1).round().long()


def _neighbour_lists(u: torch.Tensor, X: torch.Tensor, valid: torch.Tensor, candidates: torch.Tensor, radius: float,
                     k: int):
    """Up to ``k`` neighbours within ``radius`` of each candidate correspondence in the 5D descriptor space
    ``[u, v, 0.1 x, 0.1 y, 0.1 z]``.

    Shape: u (B, N, 2), X (B, N, 3), valid (B, N), candidates (B, C) indices -> idx (B, C, k), mask (B, C, k)
    """
    Xc = torch.cat([_take(u, candidates), 0.1 * _take(X, candidates)], -1)  # (B, C, 5)
    vc = _take(valid, candidates)
    d = torch.cdist(Xc, Xc)
    d = torch.where(vc.unsqueeze(1) & vc.unsqueeze(2), d, torch.full_like(d, float("inf")))
    d.diagonal(dim1=1, dim2=2).fill_(float("inf"))
    kk = min(k, d.shape[-1])
    dist, nb = d.topk(kk, dim=-1, largest=False)
    return nb, dist < radius


class _SearchState(NamedTuple):
    R: torch.Tensor
    t: torch.Tensor
    q: torch.Tensor
    iterations: torch.Tensor


def _in_inference_mode(fn):
    """Run ``fn`` under ``torch.inference_mode`` (about 5% less dispatch overhead per op on CPU) and return its
    tensors as ordinary ones (clones), which callers may modify in place."""
    @functools.wraps(fn)
    def run(*args, **kwargs):
        with torch.inference_mode():
            out = fn(*args, **kwargs)
        return type(out)(*(x.clone() for x in out))
    return run


@_in_inference_mode
def fit_poses(
    points_2d: torch.Tensor,
    points_3d: torch.Tensor,
    confidences: torch.Tensor,
    pixel_ids: torch.Tensor,
    K: torch.Tensor,
    max_instances: torch.Tensor,
    valid: torch.Tensor | None = None,
    *,
    tau_r_px: float = 4.0,
    truncation: float = 1.5,
    max_iterations: int = 400,
    tau_q: float = 0.5,
    min_iterations: int = 0,
    confidence: float | None = None,
    extra_iterations: int = 1200,
    extra_confidence: float = 0.9,
    tau_t_px2: float = 100.0,
    tau_d: float = 20.0,
    min_inliers: int = 6,
    sampler: Literal["prosac", "uniform"] = "uniform",
    prosac_start_fraction: float = 0.1,
    prosac_blend_fraction: float = 0.5,
    chunk_iterations: int = 64,
    presample_size: int = 128,
    candidates_per_chunk: int = 8,
    local_optimization: Literal["none", "lsq", "graph"] = "none",
    lo_iterations: int = 10,
    lo_max_points: int = 256,
    spatial_coherence_weight: float = 0.1,
    refine_iterations: int = 20,
    refine_tau_px: float | None = None,
    refine_max_points: int | None = None,
    reassign: bool = True,
    reassign_rounds: int = 2,
    p3p_dtype: torch.dtype | None = None,
    seed: int = 0,
) -> PoseFitResult:
    """Estimate up to ``max_instances[b]`` poses of one object from each problem's 2D-3D correspondences.

    Args:
        points_2d: pixel coordinates (OpenCV centres) of the correspondences.
        points_3d: model coordinates (mm).
        confidences: confidence s of each correspondence (orders PROSAC sampling).
        pixel_ids: int64 id of the pixel each correspondence comes from; alternatives at one pixel share it.
        K: intrinsics of each problem's image.
        max_instances: number of instances to fit per problem (0 allowed).
        valid: which of the N (padded) correspondences are real; non-finite ones are dropped anyway.
        tau_r_px: inlier-outlier threshold tau_r (px).
        truncation: the effective threshold is ``truncation * tau_r_px`` (6 px by default, as GC-RANSAC's
            truncated threshold in the authors' code); it is the tau of the quality q and the inlier test.
        max_iterations: tau_i, sampled triplets per instance (degenerate samples count) before the adaptive
            extra iterations below.
        tau_q: early stop once the best hypothesis has q >= tau_q (q over the still unexplained pixels).
        min_iterations: the early stop is not tested before this many iterations.
        confidence: if given (e.g. 0.99), also stop a problem adaptively as RANSAC does, once its iterations reach
            ``log(1 - confidence) / log(1 - w^3)``, w the share of valid correspondences within the threshold of
            the best pose so far (checked after every chunk). ``None`` (the authors' setting, GC-RANSAC with
            confidence 1): only ``tau_q`` and ``max_iterations`` end the search. 0.99 made no difference on
            ``scripts/bench_fitting.py``: the quality stop already ends the easy problems after the first chunk.
        extra_iterations: an adaptive budget for hard problems: a problem that reaches ``max_iterations`` goes on
            by up to this many iterations while its count ``log(1 - extra_confidence) / log(1 - w^3)`` is not met
            (w as for ``confidence``): a problem whose best pose explains few correspondences keeps sampling. 0:
            the paper's fixed budget. A batched fitter makes these cheap; it is what closes the gap to PoseLib
            on the hardest problems (the fixed 400 miss the all-inlier triplet of a few percent of them).
        extra_confidence: the confidence of that count.
        tau_t_px2: minimum 2D triangle area of a sample (px^2).
        tau_d: radius of the 5D neighbourhood graph ([u, v] px and 0.1 * xyz mm) of the spatial-coherence LO.
        min_inliers: minimum inlier pixels of an accepted instance.
        sampler: ``"prosac"`` (confidence order blending to uniform) or ``"uniform"`` (default: PROSAC gave no
            consistent gain on the benchmark, as for the peers).
        prosac_start_fraction: PROSAC draws first from this top fraction of the correspondences ...
        prosac_blend_fraction: ... growing linearly to all of them after this fraction of the iterations.
        chunk_iterations: iterations of the first batched step; each next step doubles (early stop and LO are
            checked between steps).
        presample_size: correspondences of the pre-scoring subset.
        candidates_per_chunk: hypotheses per problem and chunk that get the full quality.
        local_optimization: ``"none"``, ``"lsq"`` (LM on the inliers) or ``"graph"`` (LM on spatially coherent
            inliers) after each chunk. Off by default: with the final refinement below, neither variant helped on
            ``scripts/bench_fitting.py`` (they lift the q of wrong hypotheses over tau_q, which then stop the
            search early), and ``"graph"`` costs ~15x the run time.
        lo_iterations: LM iterations of one local optimisation (inliers re-selected before each).
        lo_max_points: at most this many candidates (a fixed random choice) enter a local optimisation.
        spatial_coherence_weight: weight of the neighbourhood term of the ``"graph"`` inlier selection.
        refine_iterations: LM iterations of the final refinement, the inliers re-selected before each (among the
            correspondences within twice the threshold of the start pose); each pose stops on its own once
            neither its inliers nor its cost change. Most take 5-8.
        refine_tau_px: inlier threshold of the final refinement (default: the effective threshold).
        refine_max_points: at most this many of its candidates (fixed random choice) enter the final refinement.
        reassign: PEARL-like re-assignment of pixels to instances and refit when several were found.
        reassign_rounds: re-assignment + LM (3 iterations) rounds.
        p3p_dtype: precision of the P3P algebra (None: that of the inputs; the few near-tangent solutions that
            single precision loses made no difference on the benchmark; see :func:`solve_p3p`).
        seed: seed of the sampler; results are deterministic for a seed.

    Returns:
        :class:`PoseFitResult`.

    Shape:
        - points_2d: (B, N, 2), points_3d: (B, N, 3), confidences: (B, N), pixel_ids: (B, N) int64,
          K: (B, 3, 3), max_instances: (B,) int, valid: (B, N) bool
        - output: R_m2c (B, I, 3, 3), t_m2c (B, I, 3), score/found/num_inliers (B, I)
    """
    sizes = check_shape(points_2d, "points_2d", "B N 2")
    B, N = sizes["B"], sizes["N"]
    check_shape(points_3d, "points_3d", f"{B} {N} 3")
    check_shape(confidences, "confidences", f"{B} {N}")
    check_shape(pixel_ids, "pixel_ids", f"{B} {N}")
    check_shape(K, "K", f"{B} 3 3")
    if not isinstance(max_instances, torch.Tensor):
        max_instances = torch.as_tensor(max_instances)
    check_shape(max_instances, "max_instances", f"{B}")
    if valid is None:
        valid = torch.ones(B, N, dtype=torch.bool, device=points_2d.device)
    check_shape(valid, "valid", f"{B} {N}")
    if not points_2d.is_floating_point() or points_3d.dtype != points_2d.dtype:
        raise ValueError(f"points_3d: expected the floating dtype of points_2d ({points_2d.dtype}), got "
                         f"{points_3d.dtype}")
    if pixel_ids.dtype not in (torch.int64, torch.int32):
        raise ValueError(f"pixel_ids: expected an integer tensor, got {pixel_ids.dtype}")
    if max_iterations < 1 or chunk_iterations < 1:
        raise ValueError(f"max_iterations/chunk_iterations: expected >= 1, got {max_iterations}/{chunk_iterations}")
    if sampler not in ("prosac", "uniform"):
        raise ValueError(f"sampler: expected 'prosac' or 'uniform', got {sampler!r}")
    if local_optimization not in ("none", "lsq", "graph"):
        raise ValueError(f"local_optimization: expected 'none', 'lsq' or 'graph', got {local_optimization!r}")
    if confidence is not None and not 0 < confidence < 1:
        raise ValueError(f"confidence: expected None or a value in (0, 1), got {confidence!r}")
    if extra_iterations < 0 or not 0 < extra_confidence < 1:
        raise ValueError(f"extra_iterations/extra_confidence: expected >= 0 and a value in (0, 1), got "
                         f"{extra_iterations}/{extra_confidence!r}")
    if tau_r_px <= 0 or truncation <= 0:
        raise ValueError(f"tau_r_px/truncation: expected > 0, got {tau_r_px}/{truncation}")

    device, dtype = points_2d.device, points_2d.dtype
    max_inst = max_instances.to(device=device, dtype=torch.long).clamp_min(0)
    I = max(int(max_inst.max().item()) if B else 1, 1)
    tau = float(tau_r_px * truncation)

    R_out = torch.eye(3, dtype=dtype, device=device).repeat(B, I, 1, 1)
    t_out = torch.zeros(B, I, 3, dtype=dtype, device=device)
    score = torch.zeros(B, I, dtype=dtype, device=device)
    found = torch.zeros(B, I, dtype=torch.bool, device=device)
    n_in = torch.zeros(B, I, dtype=torch.long, device=device)
    n_in_c = torch.zeros(B, I, dtype=torch.long, device=device)
    iters = torch.zeros(B, I, dtype=torch.long, device=device)
    if B == 0 or N == 0:
        return PoseFitResult(R_out, t_out, score, found, n_in, n_in_c, iters)

    # Sanitise: non-finite data and bad intrinsics make correspondences (or whole problems) invalid.
    K_ok = torch.isfinite(K).all(-1).all(-1) & (K[:, 0, 0] > 0) & (K[:, 1, 1] > 0) & \
        (K[:, 2, 0] == 0) & (K[:, 2, 1] == 0) & (K[:, 2, 2] == 1)
    Ks = torch.where(K_ok[:, None, None], K, torch.eye(3, dtype=dtype, device=device))
    ok = valid.to(device).bool() & torch.isfinite(points_2d).all(-1) & torch.isfinite(points_3d).all(-1) & \
        K_ok.unsqueeze(1)
    conf = torch.where(torch.isfinite(confidences), confidences.to(dtype), torch.zeros_like(points_2d[..., 0]))
    u = torch.where(ok.unsqueeze(-1), points_2d, torch.zeros_like(points_2d))
    X = torch.where(ok.unsqueeze(-1), points_3d, torch.zeros_like(points_3d))
    pix = pixel_ids.to(device=device, dtype=torch.long)
    pixels = compact_pixel_ids(pix, ok)

    gen = torch.Generator(device="cpu").manual_seed(int(seed))
    Kinv = torch.linalg.inv(Ks)
    rays = torch.cat([u, torch.ones_like(u[..., :1])], -1) @ Kinv.transpose(-1, -2)
    bearings = rays / rays.norm(dim=-1, keepdim=True)

    M = min(presample_size, N)
    subset_keys = torch.rand(B, N, generator=gen).to(device) + (~ok).to(dtype) * 2
    subset = subset_keys.topk(M, dim=1, largest=False).indices
    probs = _Problems(u, X, bearings, Ks, torch.empty(0), pixels, subset, subset_keys % 1.0)

    active_valid = ok.clone()
    stopped = torch.zeros(B, dtype=torch.bool, device=device)  # no acceptable instance left to find
    for k in range(I):
        todo = (max_inst > k) & (active_valid.sum(1) >= 4) & ~stopped
        if not todo.any():
            break
        idx = todo.nonzero().squeeze(1)
        sub = _subset_problems(probs, idx, conf if sampler == "prosac" else None, active_valid)
        state = _search_instance(sub, active_valid[idx], tau=tau, tau_q=tau_q,
                                        min_iterations=min_iterations, confidence=confidence,
                                        extra_iterations=extra_iterations, extra_confidence=extra_confidence,
                                        tau_t_px2=tau_t_px2,
                                        tau_d=tau_d, max_iterations=max_iterations, sampler=sampler,
                                        prosac_start_fraction=prosac_start_fraction,
                                        prosac_blend_fraction=prosac_blend_fraction,
                                        chunk_iterations=chunk_iterations,
                                        candidates_per_chunk=candidates_per_chunk,
                                        local_optimization=local_optimization, lo_iterations=lo_iterations,
                                        spatial_coherence_weight=spatial_coherence_weight,
                                        refine_iterations=refine_iterations,
                                        lo_max_points=lo_max_points, refine_tau_px=refine_tau_px,
                                        refine_max_points=refine_max_points, p3p_dtype=p3p_dtype, gen=gen)
        e2 = _errors(state.R.unsqueeze(1), state.t.unsqueeze(1), sub.u, sub.X, sub.K)
        w = _inlier_weights(e2, sub.pixels, active_valid[idx], tau)[:, 0]
        npx = _count_inlier_pixels(w.unsqueeze(1), sub.pixels)[:, 0]
        acc = npx >= min_inliers
        acc &= torch.isfinite(state.R).all(-1).all(-1) & torch.isfinite(state.t).all(-1) & (state.q > 0)
        R_out[idx, k] = torch.where(acc[:, None, None], state.R, R_out[idx, k])
        t_out[idx, k] = torch.where(acc[:, None], state.t, t_out[idx, k])
        found[idx, k] = acc
        stopped[idx] = ~acc
        iters[idx, k] = state.iterations
        # Remove the whole pixels this instance explains (also its symmetric alternatives there).
        px_expl = torch.zeros(len(idx), pixels.num_slots + 1, dtype=torch.long, device=device)
        px_expl.scatter_reduce_(1, pixels.index[idx], ((w > 0) & acc.unsqueeze(1)).long(), reduce="amax",
                                include_self=True)
        explained = torch.gather(px_expl, 1, pixels.index[idx]) > 0
        active_valid[idx] = active_valid[idx] & ~explained

    if reassign and I > 1:
        _reassign_and_refit(probs, ok, R_out, t_out, found, tau=tau if refine_tau_px is None else refine_tau_px,
                            rounds=reassign_rounds)

    # Final scores and inlier counts over all pixels of the problem.
    e2 = _errors(R_out, t_out, u, X, Ks)
    q = pose_quality(e2, pixels, tau, ok)
    w = _inlier_weights(e2, pixels, ok, tau)
    n_in = _count_inlier_pixels(w, pixels)
    n_in_c = ((e2 < tau * tau) & ok.unsqueeze(1)).sum(-1)
    found &= n_in >= min_inliers
    zero = torch.zeros_like(q)
    score = torch.where(found, q, zero)
    R_out = torch.where(found[..., None, None], R_out, torch.eye(3, dtype=dtype, device=device))
    t_out = torch.where(found[..., None], t_out, torch.zeros_like(t_out))
    n_in = torch.where(found, n_in, torch.zeros_like(n_in))
    n_in_c = torch.where(found, n_in_c, torch.zeros_like(n_in_c))
    return PoseFitResult(R_out, t_out, score, found, n_in, n_in_c, iters)


def _subset_problems(p: _Problems, idx: torch.Tensor, conf: torch.Tensor | None, valid: torch.Tensor) -> _Problems:
    """The problems ``idx`` with their still valid correspondences ordered first, by decreasing confidence when
    ``conf`` is given (PROSAC), else in index order (a stable partition, cheaper than a sort)."""
    v = valid[idx]
    if conf is not None:
        c = torch.where(v, conf[idx], torch.full_like(conf[idx], -float("inf")))
        order = c.argsort(dim=1, descending=True, stable=True)
    else:
        rank = torch.where(v, v.cumsum(1) - 1, v.sum(1, keepdim=True) + (~v).cumsum(1) - 1)
        order = torch.empty_like(rank).scatter_(1, rank, torch.arange(v.shape[1], device=v.device).expand_as(rank))
    pixels = _pixels_of(p, idx)
    # |U| of the remaining pixels: early stop and hypothesis comparison look at what is left to explain.
    cnt = torch.zeros(len(idx), p.pixels.num_slots + 1, dtype=torch.long, device=v.device)
    cnt.scatter_reduce_(1, pixels.index, v.long(), reduce="amax", include_self=True)
    pixels = pixels._replace(num_pixels=cnt[:, :-1].sum(1))
    sub = p if len(idx) == len(p.u) else _index_problems(p._replace(pixels=None), idx)  # all: no copies
    return sub._replace(order=order, pixels=pixels)


def _sample_triplets(p: _Problems, valid: torch.Tensor, start_iter: int, n: int, max_iterations: int,
                     sampler: str, f0: float, blend: float, gen: torch.Generator) -> torch.Tensor:
    """(B, n, 3) correspondence indices; PROSAC draws ranks from a growing top set of the confidence order."""
    B = valid.shape[0]
    nvalid = valid.sum(1).to(torch.float64)  # (B,)
    it = torch.arange(start_iter, start_iter + n, dtype=torch.float64)
    if sampler == "prosac":
        frac = (f0 + (1 - f0) * it / max(blend * max_iterations, 1.0)).clamp(max=1.0)
        pool = torch.maximum(nvalid.cpu().unsqueeze(1) * frac.unsqueeze(0),
                             torch.minimum(nvalid.cpu(), torch.tensor(8.0)).unsqueeze(1))
    else:
        pool = nvalid.cpu().unsqueeze(1).expand(B, n)
    r = torch.rand(B, n, 3, generator=gen, dtype=torch.float64)
    ranks = (r * pool.unsqueeze(-1)).floor().long().clamp_min(0)
    ranks = torch.minimum(ranks, (nvalid.cpu().long() - 1).clamp_min(0)[:, None, None]).to(valid.device)
    return torch.gather(p.order, 1, ranks.view(B, -1)).view(B, n, 3)


def _hypotheses(p: _Problems, valid: torch.Tensor, tri: torch.Tensor, tau_t_px2: float,
                p3p_dtype: torch.dtype | None):
    """P3P poses of the sampled triplets after the degeneracy tests: R (B, 4n, 3, 3), t (B, 4n, 3), ok (B, 4n)."""
    B, n, _ = tri.shape
    u3 = _take(p.u, tri)  # (B, n, 3, 2)
    X3 = _take(p.X, tri)
    y3 = _take(p.bearings, tri)
    v3 = _take(valid, tri).all(-1)
    px3 = _take(p.pixels.index, tri)
    distinct = (px3[..., 0] != px3[..., 1]) & (px3[..., 0] != px3[..., 2]) & (px3[..., 1] != px3[..., 2])
    d1, d2 = u3[..., 1, :] - u3[..., 0, :], u3[..., 2, :] - u3[..., 0, :]
    area2d = 0.5 * (d1[..., 0] * d2[..., 1] - d1[..., 1] * d2[..., 0]).abs()
    e1, e2 = X3[..., 1, :] - X3[..., 0, :], X3[..., 2, :] - X3[..., 0, :]
    cr = _cross(e1, e2).norm(dim=-1)
    noncollinear = cr > 1e-3 * e1.norm(dim=-1) * e2.norm(dim=-1) + 1e-9
    good = (v3 & distinct & (area2d >= max(tau_t_px2, 1e-6)) & noncollinear).view(-1)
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


def _dense_rows(m: torch.Tensor, max_points: int | None = None, rkey: torch.Tensor | None = None):
    """Positions of the True entries of each row of ``m`` packed to the front (at most ``max_points``, picked by
    the fixed random keys ``rkey``), so that the cost of a solver follows their count instead of the padded N.

    Shape: m (B, N) bool, rkey (B, N) -> idx (B, n) int64 (0 in the padding), mask (B, n) bool
    """
    B, N = m.shape
    n = max(int(m.sum(1).max().item()) if m.numel() else 0, 1)
    if max_points is not None and n > max_points:
        keys, idx = torch.where(m, rkey, rkey + 2.0).topk(max_points, dim=1, largest=False)
        return idx, keys < 2.0
    # All of them: each goes to its rank among the selected ones (the others to a spare slot), cheaper than topk.
    pos = torch.where(m, m.cumsum(1) - 1, n)
    src = torch.arange(N, device=m.device).expand(B, N)
    idx = torch.zeros(B, n + 1, dtype=torch.long, device=m.device).scatter_(1, pos, src)[:, :n]
    return idx, torch.arange(n, device=m.device) < m.sum(1, keepdim=True)


def _gather_inliers(u: torch.Tensor, X: torch.Tensor, w: torch.Tensor, max_points: int | None = None,
                    rkey: torch.Tensor | None = None):
    """The correspondences with w > 0 gathered densely (see :func:`_dense_rows`); padding gets weight 0.

    Shape: u (B, N, 2), X (B, N, 3), w (B, N), rkey (B, N) -> (B, n, 2), (B, n, 3), (B, n)
    """
    idx, m = _dense_rows(w > 0, max_points, rkey)
    return _take(u, idx), _take(X, idx), torch.gather(w, 1, idx) * m


def _lm_on_inliers(R: torch.Tensor, t: torch.Tensor, u: torch.Tensor, X: torch.Tensor, K: torch.Tensor,
                   w: torch.Tensor, iterations: int):
    """LM on the correspondences with w > 0 only (see :func:`_gather_inliers`).

    Shape: R (B, 3, 3), t (B, 3), u (B, N, 2), X (B, N, 3), K (B, 3, 3), w (B, N)
    """
    ug, Xg, wg = _gather_inliers(u, X, w)
    lm = refine_pose_lm(R, t, ug, Xg, K, weights=wg, iterations=iterations)
    return lm.R_m2c, lm.t_m2c


def _refine(p: _Problems, valid: torch.Tensor, R: torch.Tensor, t: torch.Tensor, q: torch.Tensor, tau: float,
            iterations: int, use_epnp: bool, graph_weight: float | None, tau_d: float, accept_ratio: float,
            max_points: int | None = None, tau_select: float | None = None, reach: float = 2.0):
    """LM from (R, t) (B poses) with the inliers re-selected before every iteration; keeps a result only if
    q >= accept_ratio * q.

    The inliers are re-selected among the candidates within ``reach`` times the threshold of the start pose
    (gathered once), so that an iteration costs in their number instead of the padded N.
    """
    tau_s = tau if tau_select is None else tau_select
    e2 = _errors(R.unsqueeze(1), t.unsqueeze(1), p.u, p.X, p.K)
    w = _inlier_weights(e2, p.pixels, valid, tau_s)[:, 0]
    if graph_weight is not None:
        w = _coherent_inliers(p, valid, e2[:, 0], w, tau, tau_d, graph_weight)
    R0, t0 = R, t
    if use_epnp:
        ug, Xg, wg = _gather_inliers(p.u, p.X, w, max_points, p.rkey)
        ep = solve_epnp(ug, Xg, p.K, weights=wg)
        e2e = _errors(ep.R_m2c.unsqueeze(1), ep.t_m2c.unsqueeze(1), p.u, p.X, p.K)
        qe = pose_quality(e2e, p.pixels, tau, valid)[:, 0]
        take = ep.valid & (w.sum(1) >= 6) & (qe > q)
        R0 = torch.where(take[:, None, None], ep.R_m2c, R)
        t0 = torch.where(take[:, None], ep.t_m2c, t)
        e2 = torch.where(take[:, None, None], e2e, e2)
    idx, m = _dense_rows(valid & (e2[:, 0] < (reach * tau_s) ** 2), max_points, p.rkey)
    cand = _Problems(_take(p.u, idx), _take(p.X, idx), None, p.K, None,
                     PixelIndex(torch.where(m, torch.gather(p.pixels.index, 1, idx), p.pixels.num_slots),
                                p.pixels.num_slots, p.pixels.num_pixels), None, None)

    def select(e2c, rows):
        every = len(rows) == len(m)
        cm = m if every else m[rows]
        wc = _inlier_weights(e2c.unsqueeze(1), cand.pixels if every else _pixels_of(cand, rows), cm, tau_s)[:, 0]
        if graph_weight is not None:
            wc = _coherent_inliers(cand if every else _index_problems(cand, rows), cm, e2c, wc, tau, tau_d,
                                   graph_weight)
        return wc * (wc.sum(1, keepdim=True) >= 6)

    lm = refine_pose_lm(R0, t0, cand.u, cand.X, p.K, iterations=iterations, reselect=select)
    fine = torch.isfinite(lm.R_m2c).all(-1).all(-1) & torch.isfinite(lm.t_m2c).all(-1)
    Rc = torch.where(fine[:, None, None], lm.R_m2c, R0)
    tc = torch.where(fine[:, None], lm.t_m2c, t0)
    e2 = _errors(Rc.unsqueeze(1), tc.unsqueeze(1), p.u, p.X, p.K)
    qc = pose_quality(e2, p.pixels, tau, valid)[:, 0]
    take = qc >= accept_ratio * q
    return (torch.where(take[:, None, None], Rc, R), torch.where(take[:, None], tc, t), torch.where(take, qc, q))


def _coherent_inliers(p: _Problems, valid: torch.Tensor, e2: torch.Tensor, w: torch.Tensor, tau: float,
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
    nb, nm = _neighbour_lists(p.u, p.X, valid & (s > 0), cand, tau_d, k)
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


def _search_instance(p: _Problems, valid: torch.Tensor, *, tau: float, tau_q: float, min_iterations: int,
                     confidence: float | None, extra_iterations: int, extra_confidence: float,
                     tau_t_px2: float,
                     tau_d: float, max_iterations: int, sampler: str, prosac_start_fraction: float,
                     prosac_blend_fraction: float, chunk_iterations: int, candidates_per_chunk: int,
                     local_optimization: str, lo_iterations: int, spatial_coherence_weight: float,
                     refine_iterations: int, lo_max_points: int,
                     refine_tau_px: float | None, refine_max_points: int | None,
                     p3p_dtype: torch.dtype | None, gen: torch.Generator):
    B = valid.shape[0]
    device, dtype = p.u.device, p.u.dtype
    R_best = torch.eye(3, dtype=dtype, device=device).repeat(B, 1, 1)
    t_best = torch.zeros(B, 3, dtype=dtype, device=device)
    q_best = torch.zeros(B, dtype=dtype, device=device)
    iters = torch.zeros(B, dtype=torch.long, device=device)
    running = torch.ones(B, dtype=torch.bool, device=device)
    w_best = torch.zeros(B, dtype=dtype, device=device)  # inlier share of the best pose (adaptive termination)
    n_valid = valid.sum(1).clamp_min(1).to(dtype)
    graph_w = spatial_coherence_weight if local_optimization == "graph" else None
    start = 0
    chunk = chunk_iterations
    adaptive = confidence is not None or extra_iterations > 0
    while start < max_iterations + extra_iterations and running.any():
        # Chunks double in size: easy problems stop after the first, hard ones pay few batched steps. The extra
        # iterations of the adaptive budget start after exactly max_iterations, in chunks that end where the
        # running problem nearest to its count reaches it (at least chunk_iterations).
        if start < max_iterations:
            n = min(chunk, max_iterations - start)
        else:
            short = int(math.ceil(float(need_extra[running].min()))) - start
            n = min(chunk, max(short, chunk_iterations), max_iterations + extra_iterations - start)
        chunk *= 2
        # Random numbers are drawn for every problem, running or not, so a problem's samples do not depend on
        # which other problems stopped early.
        tri_all = _sample_triplets(p, valid, start, n, max_iterations, sampler, prosac_start_fraction,
                                   prosac_blend_fraction, gen)
        ridx = running.nonzero().squeeze(1)
        everyone = bool(running.all())
        sp = p if everyone else _index_problems(p, ridx)
        sv = valid if everyone else valid[ridx]
        R, t, ok = _hypotheses(sp, sv, tri_all if everyone else tri_all[ridx], tau_t_px2, p3p_dtype)
        # Drop the invalid slots (degenerate samples, missing P3P roots) before scoring.
        nh = max(int(ok.sum(1).max().item()), 1)
        keep = ok.to(dtype).topk(nh, dim=1, sorted=False).indices
        R, t, ok = _take(R, keep), _take(t, keep), torch.gather(ok, 1, keep)
        # Pre-score on the fixed subset (plain soft-support sum), then the full quality for the best few.
        # Errors in units of tau (pixels and K's first two rows scaled once), so that the support is 1 - e2.
        # Subset entries no longer valid are moved far off the image, where their support is 0.
        us = torch.where(torch.gather(sv, 1, sp.subset).unsqueeze(-1), _take(sp.u, sp.subset) / tau, 1e9)
        Xs = _take(sp.X, sp.subset)
        Kt = sp.K * torch.tensor([[1 / tau], [1 / tau], [1.0]], dtype=dtype, device=device)
        pre = _in_blocks(lambda b: (1 - _errors(R[b], t[b], us[b], Xs[b], Kt[b], False)).clamp_min_(0).sum(-1),
                         R.shape[0], R.shape[1] * Xs.shape[1], device)
        pre = torch.where(ok, pre, torch.full_like(pre, -1.0))
        c = min(candidates_per_chunk, pre.shape[1])
        top = pre.topk(c, dim=1).indices
        Rc = _take(R, top)
        tc = _take(t, top)
        okc = torch.gather(ok, 1, top)
        qc = _in_blocks(lambda b: pose_quality(_errors(Rc[b], tc[b], sp.u[b], sp.X[b], sp.K[b]), _pixels_of(sp, b),
                                               tau, sv[b]), Rc.shape[0], c * sp.u.shape[1], device)
        qc = torch.where(okc, qc, torch.full_like(qc, -1.0))
        qmax, am = qc.max(1)
        rows = torch.arange(len(ridx), device=device)
        Rn, tn = Rc[rows, am], tc[rows, am]
        improved = qmax > q_best[ridx]
        if adaptive:
            e2 = _errors(Rn.unsqueeze(1), tn.unsqueeze(1), sp.u, sp.X, sp.K)[:, 0]
            share = ((e2 < tau * tau) & sv).sum(1).to(dtype) / n_valid[ridx]
            w_best[ridx] = torch.where(improved, share, w_best[ridx])
        Rr = torch.where(improved[:, None, None], Rn, R_best[ridx])
        tr = torch.where(improved[:, None], tn, t_best[ridx])
        qr = torch.where(improved, qmax, q_best[ridx])
        if local_optimization != "none" and improved.any():
            li = improved.nonzero().squeeze(1)
            lp = _index_problems(sp, li)
            Rl, tl, ql = _refine(lp, sv[li], Rr[li], tr[li], qr[li], tau, lo_iterations, False, graph_w,
                                 tau_d, 1.0 + 1e-9, max_points=lo_max_points)
            Rr[li], tr[li], qr[li] = Rl, tl, ql
        R_best[ridx], t_best[ridx], q_best[ridx] = Rr, tr, qr
        iters[ridx] += n
        start += n
        done = q_best >= tau_q
        # RANSAC's iteration count for a sample of three: log(1 - confidence) / log(1 - w^3).
        log_miss = torch.log((1 - w_best.clamp(0, 1) ** 3).clamp(1e-12, 1 - 1e-12))
        if confidence is not None:
            done |= start >= math.log(1 - confidence) / log_miss
        need_extra = math.log(1 - extra_confidence) / log_miss
        if start >= max_iterations:
            done |= start >= need_extra
        running = running & (~done | (start < min_iterations))

    # Final EPnP + LM refinement of the best hypothesis on its inliers.
    has = q_best > 0
    if has.any():
        hi = has.nonzero().squeeze(1)
        hp = _index_problems(p, hi)
        Rf, tf, qf = _refine(hp, valid[hi], R_best[hi], t_best[hi], q_best[hi], tau, refine_iterations,
                             True, graph_w, tau_d, 0.9, max_points=refine_max_points, tau_select=refine_tau_px)
        R_best[hi], t_best[hi], q_best[hi] = Rf, tf, qf
    return _SearchState(R_best, t_best, q_best, iters)


# Element budget of one block of the large (problems, hypotheses, correspondences) evaluations on CPU: blocks of
# 256 KB per float32 intermediate stay in the L2 cache, which made the scoring about 2x faster than one pass over
# the whole batch (2^15 to 2^18 measured alike). On GPU one launch over the whole batch is best.
_CPU_BLOCK_ELEMENTS = 1 << 16


def _in_blocks(fn, n: int, per_row: int, device: torch.device) -> torch.Tensor:
    """``fn(rows)`` on slices of the n rows (problems) of about ``_CPU_BLOCK_ELEMENTS`` elements, concatenated."""
    step = n if device.type != "cpu" else max(1, _CPU_BLOCK_ELEMENTS // max(per_row, 1))
    if step >= n:
        return fn(slice(None))
    return torch.cat([fn(slice(i, i + step)) for i in range(0, n, step)])


def _pixels_of(p: _Problems, rows) -> PixelIndex:
    return PixelIndex(p.pixels.index[rows], p.pixels.num_slots, p.pixels.num_pixels[rows])


def _index_problems(p: _Problems, idx: torch.Tensor) -> _Problems:
    """The problems ``idx`` (fields set to None, which a caller does not read, stay None)."""
    return _Problems(*(None if f is None else _pixels_of(p, idx) if isinstance(f, PixelIndex) else
                       f if f.numel() == 0 else f[idx] for f in p))


def _reassign_and_refit(p: _Problems, valid: torch.Tensor, R: torch.Tensor, t: torch.Tensor, found: torch.Tensor,
                        tau: float, rounds: int, iterations: int = 3) -> None:
    """PEARL-like step: every pixel goes to the found instance that explains it best; each instance is refit by
    LM on its own pixels. Modifies R and t in place."""
    multi = found.sum(1) >= 2
    if not multi.any():
        return
    idx = multi.nonzero().squeeze(1)
    u, X, K, v = p.u[idx], p.X[idx], p.K[idx], valid[idx]
    pixels = _pixels_of(p, idx)
    Rs, ts, fs = R[idx], t[idx], found[idx]
    I = Rs.shape[1]
    pi, ii = fs.nonzero(as_tuple=True)  # the found instances: problem (row of idx) and slot
    uf, Xf, Kf = u[pi], X[pi], K[pi]
    inf = torch.full_like(u[..., 0], float("inf")).unsqueeze(1)
    for _ in range(rounds):
        e2 = torch.where(fs.unsqueeze(-1) & v.unsqueeze(1), _errors(Rs, ts, u, X, K), inf)
        # Error of each pixel under each instance, the owner of every pixel, and each instance's inliers among the
        # correspondences at its own pixels (the best one per pixel, within the threshold).
        best_pix = pixel_min(e2, pixels.index, pixels.num_slots)  # (b, I, P+1)
        owner = best_pix.argmin(1)  # (b, P+1)
        mine = torch.gather(owner, 1, pixels.index).unsqueeze(1) == torch.arange(I, device=u.device).view(1, I, 1)
        best_c = torch.gather(best_pix, 2, pixels.index.unsqueeze(1).expand_as(e2))
        w = ((e2 <= best_c) & (e2 < tau * tau) & mine).to(e2.dtype)[pi, ii]  # (found, N)
        Rn, tn = _lm_on_inliers(Rs[pi, ii], ts[pi, ii], uf, Xf, Kf, w, iterations)
        fine = (w.sum(-1) >= 6) & torch.isfinite(Rn).all(-1).all(-1) & torch.isfinite(tn).all(-1)
        Rs[pi, ii] = torch.where(fine[:, None, None], Rn, Rs[pi, ii])
        ts[pi, ii] = torch.where(fine[:, None], tn, ts[pi, ii])
    R[idx], t[idx] = Rs, ts
