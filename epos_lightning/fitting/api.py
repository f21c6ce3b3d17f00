"""Batched multi-instance PnP-RANSAC of EPOS (paper Sec. 3.3) on torch tensors: :func:`fit_poses`.

Written by hand on torch: no library has a batched PnP-RANSAC over many-to-many correspondences (kornia offers
only a DLT PnP, and none of this uses kornia); P3P, EPnP and the LM are this package's ``geometry/``. Many problems
(one object in one image each) are solved at once, each by the same steps as the authors' GC-RANSAC/Progressive-X
set-up in their published code, arranged for batches:

* hypotheses (:mod:`.sampling`): triplets drawn uniformly or from a growing confidence-ordered top fraction,
  rejected when they repeat a pixel, when their 2D triangle is smaller than ``tau_t_px2`` or their 3D points are
  collinear; P3P gives up to four poses each, poses with points behind the camera or det(R) < 0 are dropped;
* verification (:mod:`.instances`): every hypothesis of a chunk is first scored on a fixed random subset of the
  correspondences, the best few per problem then get the paper's quality q (:mod:`.quality`) on all of them
  (per-pixel maximum of the soft support with the truncated threshold ``truncation * tau_r_px``, 6 px by default
  as in the authors' code);
* optional local optimisation of the best-so-far hypothesis after each chunk (:mod:`.refine`): least squares (LM)
  on its per-pixel inliers, or with spatially coherent inlier selection (:mod:`.graph_lo`); kept only when q
  improves; off by default because the benchmark showed no gain;
* early stop per problem once q >= ``tau_q`` (checked after every chunk; ``tau_q / k`` while k instances of the
  problem are still to be found, as one pose explains only its own instance's pixels); a problem that used its
  ``tau_i`` iterations goes on, up to ``extra_iterations`` more, while RANSAC's count for the inlier share of its
  best pose says it may still miss an all-inlier sample (the hard problems get the hypotheses, the easy ones do not
  pay);
* final EPnP + LM refinement of the best hypothesis: one LM whose inliers are re-selected before every
  iteration, among the candidates near the start pose; an instance is accepted with at least ``min_inliers``
  inlier pixels;
* several instances: after each accepted instance the *whole pixels* it explains are removed and the search
  repeats; then a PEARL-like step assigns every pixel to the instance that explains it best, and refits.

The per-instance ``score`` is the quality q of the final pose over all pixels of the problem, so it ranks a
well-supported instance above a poorly supported one.

Every problem draws its samples from its own random stream (:mod:`.streams`, keyed by its 2D points and the
seed), and its chunks end at iteration counts of its own, so a problem's result does not depend on which problems
share its batch (up to floating-point rounding): validating with another batch size gives the same poses.

On CPU the scoring of many hypotheses against many correspondences runs in cache-sized blocks of problems
(:mod:`.kernels`), and everything runs under ``torch.inference_mode`` (the result holds ordinary tensors) with
mixed-precision autocast off. Every setting and its default is a field of :class:`~epos_lightning.fitting.FitOptions`.
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import torch

from epos_lightning.fitting.instances import reassign_and_refit, search_instance
from epos_lightning.fitting.kernels import Problems, count_inlier_pixels, inlier_weights, squared_errors
from epos_lightning.fitting.options import FitOptions
from epos_lightning.fitting.quality import compact_pixel_ids, pose_quality
from epos_lightning.fitting.sampling import subset_problems
from epos_lightning.fitting.streams import SUBSET_COUNTERS, problem_keys, uniforms
from epos_lightning.utils import check_shape, full_precision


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


def _in_inference_mode(fn):
    """Run ``fn`` under ``torch.inference_mode`` (less dispatch overhead per op on CPU) and in full precision (a
    mixed-precision autocast of the caller does not reach the geometry), and return its tensors as ordinary ones
    (clones), which callers may modify in place."""
    @functools.wraps(fn)
    def run(*args, **kwargs):
        with torch.inference_mode(), full_precision():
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
    options: FitOptions | None = None,
    **overrides,
) -> PoseFitResult:
    """Estimate up to ``max_instances[b]`` poses of one object from each problem's 2D-3D correspondences.

    Args:
        points_2d: pixel coordinates (OpenCV centres) of the correspondences.
        points_3d: model coordinates (mm).
        confidences: confidence s of each correspondence (orders the confidence-ordered sampler).
        pixel_ids: int64 id of the pixel each correspondence comes from; alternatives at one pixel share it.
        K: intrinsics of each problem's image.
        max_instances: number of instances to fit per problem (0 allowed).
        valid: which of the N (padded) correspondences are real; non-finite ones are dropped anyway.
        options: the settings (:class:`~epos_lightning.fitting.FitOptions`; default: its defaults).
        overrides: settings that replace those of ``options``, by name (e.g. ``max_iterations=1000``).

    Returns:
        :class:`PoseFitResult`.

    Shape:
        - points_2d: (B, N, 2), points_3d: (B, N, 3), confidences: (B, N), pixel_ids: (B, N) int64,
          K: (B, 3, 3), max_instances: (B,) int, valid: (B, N) bool
        - output: R_m2c (B, I, 3, 3), t_m2c (B, I, 3), score/found/num_inliers (B, I)

    Example:
        >>> import torch
        >>> g = torch.Generator().manual_seed(0)
        >>> X = torch.rand(1, 200, 3, generator=g) * 100 - 50             # model points (mm)
        >>> K = torch.tensor([[[500.0, 0, 320], [0, 500, 240], [0, 0, 1]]])
        >>> Xc = X + torch.tensor([0.0, 0, 600])                            # identity rotation, 600 mm away
        >>> uv = (Xc[..., :2] / Xc[..., 2:]) * 500 + torch.tensor([320.0, 240])
        >>> res = fit_poses(uv, X, torch.ones(1, 200), torch.arange(200)[None], K, torch.tensor([1]))
        >>> bool(res.found[0, 0]), round(float(res.t_m2c[0, 0, 2]))
        (True, 600)
    """
    opts = (options or FitOptions()).replace(**overrides) if overrides else (options or FitOptions())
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

    device, dtype = points_2d.device, points_2d.dtype
    max_inst = max_instances.to(device=device, dtype=torch.long).clamp_min(0)
    I = max(int(max_inst.max().item()) if B else 1, 1)
    tau = opts.tau

    R_out = torch.eye(3, dtype=dtype, device=device).repeat(B, I, 1, 1)
    t_out = torch.zeros(B, I, 3, dtype=dtype, device=device)
    score = torch.zeros(B, I, dtype=dtype, device=device)
    found = torch.zeros(B, I, dtype=torch.bool, device=device)
    n_in = torch.zeros(B, I, dtype=torch.long, device=device)
    n_in_c = torch.zeros(B, I, dtype=torch.long, device=device)
    iters = torch.zeros(B, I, dtype=torch.long, device=device)
    if B == 0 or N == 0:
        return PoseFitResult(R_m2c=R_out, t_m2c=t_out, score=score, found=found, num_inliers=n_in,
                             num_inlier_correspondences=n_in_c, iterations=iters)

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

    Kinv = torch.linalg.inv(Ks)
    rays = torch.cat([u, torch.ones_like(u[..., :1])], -1) @ Kinv.transpose(-1, -2)
    bearings = rays / rays.norm(dim=-1, keepdim=True)

    # Each problem draws from its own stream (keyed by its points and the seed): its result does not depend on
    # the batch it is fitted in. The subset keys stay in float64, where ties between them are out of reach.
    keys = problem_keys(u, ok, opts.seed)
    M = min(opts.presample_size, N)
    rkey = uniforms(keys, SUBSET_COUNTERS + torch.arange(N, device=device).unsqueeze(0))
    subset = torch.where(ok, rkey, rkey + 2.0).topk(M, dim=1, largest=False).indices
    probs = Problems(u=u, X=X, bearings=bearings, K=Ks, order=torch.empty(0), pixels=pixels, subset=subset,
                     rkey=rkey, key=keys)

    active_valid = ok.clone()
    stopped = torch.zeros(B, dtype=torch.bool, device=device)  # no acceptable instance left to find
    for k in range(I):
        todo = (max_inst > k) & (active_valid.sum(1) >= 4) & ~stopped
        if not todo.any():
            break
        idx = todo.nonzero().squeeze(1)
        sub = subset_problems(probs, idx, conf if opts.sampler == "confidence_ordered" else None, active_valid)
        state = search_instance(sub, active_valid[idx], opts, instances_left=max_inst[idx] - k)
        e2 = squared_errors(state.R.unsqueeze(1), state.t.unsqueeze(1), sub.u, sub.X, sub.K)
        w = inlier_weights(e2, sub.pixels, active_valid[idx], tau)[:, 0]
        npx = count_inlier_pixels(w.unsqueeze(1), sub.pixels)[:, 0]
        acc = npx >= opts.min_inliers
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

    if opts.reassign and I > 1:
        tau_refit = tau if opts.refine_tau_px is None else opts.refine_tau_px
        reassign_and_refit(probs, ok, R_out, t_out, found, tau=tau_refit, rounds=opts.reassign_rounds,
                           min_inliers=opts.min_inliers, rtol=opts.refine_rtol)

    # Final scores and inlier counts over all pixels of the problem.
    e2 = squared_errors(R_out, t_out, u, X, Ks)
    q = pose_quality(e2, pixels, tau, ok)
    w = inlier_weights(e2, pixels, ok, tau)
    n_in = count_inlier_pixels(w, pixels)
    n_in_c = ((e2 < tau * tau) & ok.unsqueeze(1)).sum(-1)
    found &= n_in >= opts.min_inliers
    zero = torch.zeros_like(q)
    score = torch.where(found, q, zero)
    R_out = torch.where(found[..., None, None], R_out, torch.eye(3, dtype=dtype, device=device))
    t_out = torch.where(found[..., None], t_out, torch.zeros_like(t_out))
    n_in = torch.where(found, n_in, torch.zeros_like(n_in))
    n_in_c = torch.where(found, n_in_c, torch.zeros_like(n_in_c))
    return PoseFitResult(R_m2c=R_out, t_m2c=t_out, score=score, found=found, num_inliers=n_in,
                         num_inlier_correspondences=n_in_c, iterations=iters)
