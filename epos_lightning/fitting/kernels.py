"""The batched building blocks of the fitter: the problems' tensors, reprojection errors, per-pixel inliers, row
gathering and the cache-sized blocks of the large evaluations.

Written by hand on torch (no library has these batched, many-to-many forms).
"""

from __future__ import annotations

from typing import NamedTuple

import torch

from epos_lightning.fitting.quality import PixelIndex, pixel_max, pixel_min


class Problems(NamedTuple):
    """A batch of problems as the fitter's steps read them (a step's subset may leave unread fields None)."""

    u: torch.Tensor  # (B, N, 2) px
    X: torch.Tensor  # (B, N, 3) mm
    bearings: torch.Tensor  # (B, N, 3)
    K: torch.Tensor  # (B, 3, 3)
    order: torch.Tensor  # (B, N) correspondence indices by decreasing confidence, valid first
    pixels: PixelIndex
    subset: torch.Tensor  # (B, M) correspondence indices for the pre-scoring
    rkey: torch.Tensor  # (B, N) float64 fixed random keys in [0, 1) that pick LM subsets deterministically
    key: torch.Tensor | None = None  # (B,) int64 the problem's random stream (``streams``)


def gather_rows(x: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """Gather rows ``idx`` (B, ...) of per-problem tensors x (B, N, ...)."""
    B = x.shape[0]
    flat = idx.reshape(B, -1)
    out = torch.gather(x, 1, flat.view(B, -1, *([1] * (x.dim() - 2))).expand(B, flat.shape[1], *x.shape[2:]))
    return out.view(*idx.shape, *x.shape[2:])


def squared_errors(R: torch.Tensor, t: torch.Tensor, u: torch.Tensor, X: torch.Tensor, K: torch.Tensor,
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
    # for the element-wise steps below (faster on CPU than the point-major layout).
    P = torch.baddbmm(Kt, KR, X.transpose(1, 2)).view(B, H, 3, N)
    z = P[:, :, 2]
    iz = z.clamp_min(1e-6).reciprocal_()
    du = torch.addcmul(-u[..., 0].unsqueeze(1), P[:, :, 0], iz)
    dv = torch.addcmul(-u[..., 1].unsqueeze(1), P[:, :, 1], iz)
    e2 = du.mul_(du).addcmul_(dv, dv)
    # Inputs are sanitised and poses finite, so e2 is finite wherever the point is in front of the camera.
    return e2.masked_fill_(z <= 1e-6, float("inf")) if mask_behind else e2


def inlier_weights(e2: torch.Tensor, pixels: PixelIndex, valid: torch.Tensor, tau_px: float) -> torch.Tensor:
    """1 for the best correspondence of each pixel when it lies within ``tau_px``, else 0.

    Shape: e2 (B, H, N), valid (B, N) -> (B, H, N)
    """
    e2v = torch.where(valid.unsqueeze(1), e2, torch.full_like(e2, float("inf")))
    best = pixel_min(e2v, pixels.index, pixels.num_slots)
    best_c = torch.gather(best, 2, pixels.index.unsqueeze(1).expand_as(e2v))
    return ((e2v <= best_c) & (e2v < tau_px * tau_px)).to(e2.dtype)


def count_inlier_pixels(w: torch.Tensor, pixels: PixelIndex) -> torch.Tensor:
    """Pixels with an inlier among their correspondences (0/1 weights ``w``, (B, H, N)) -> (B, H) int64."""
    return pixel_max(w, pixels.index, pixels.num_slots).sum(-1).round().long()


# Element budget of one block of the large (problems, hypotheses, correspondences) evaluations on CPU: blocks of
# 256 KB per float32 intermediate stay in the L2 cache, which made the scoring about 2x faster than one pass over
# the whole batch (2^15 to 2^18 measured alike). On GPU one launch over the whole batch is best.
CPU_BLOCK_ELEMENTS = 1 << 16


def in_blocks(fn, n: int, per_row: int, device: torch.device) -> torch.Tensor:
    """``fn(rows)`` on slices of the n rows (problems) of about ``CPU_BLOCK_ELEMENTS`` elements, concatenated."""
    step = n if device.type != "cpu" else max(1, CPU_BLOCK_ELEMENTS // max(per_row, 1))
    if step >= n:
        return fn(slice(None))
    return torch.cat([fn(slice(i, i + step)) for i in range(0, n, step)])


def first_largest(x: torch.Tensor, k: int) -> torch.Tensor:
    """Indices of the k largest entries of each row of x, ties going to the lower index, in index order: the same
    choice whatever else the batch holds (a plain topk breaks ties as its kernel happens to).

    Shape: x (B, n), 1 <= k <= n -> (B, k) int64
    """
    kth = x.topk(k, dim=1).values[:, -1:]
    above = x > kth
    tied = x == kth
    take = above | (tied & (tied.cumsum(1) <= k - above.sum(1, keepdim=True)))
    return take.nonzero()[:, 1].view(x.shape[0], k)


def pixels_of(p: Problems, rows) -> PixelIndex:
    return PixelIndex(index=p.pixels.index[rows], num_slots=p.pixels.num_slots, num_pixels=p.pixels.num_pixels[rows])


def index_problems(p: Problems, idx: torch.Tensor) -> Problems:
    """The problems ``idx`` (fields set to None, which a caller does not read, stay None)."""
    return Problems(*(None if f is None else pixels_of(p, idx) if isinstance(f, PixelIndex) else
                       f if f.numel() == 0 else f[idx] for f in p))


def dense_rows(m: torch.Tensor, max_points: int | None = None, rkey: torch.Tensor | None = None):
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


def gather_inliers(u: torch.Tensor, X: torch.Tensor, w: torch.Tensor, max_points: int | None = None,
                   rkey: torch.Tensor | None = None):
    """The correspondences with w > 0 gathered densely (see :func:`dense_rows`); padding gets weight 0.

    Shape: u (B, N, 2), X (B, N, 3), w (B, N), rkey (B, N) -> (B, n, 2), (B, n, 3), (B, n)
    """
    idx, m = dense_rows(w > 0, max_points, rkey)
    return gather_rows(u, idx), gather_rows(X, idx), torch.gather(w, 1, idx) * m
