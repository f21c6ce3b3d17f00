"""The EPOS hypothesis quality q and the per-pixel bookkeeping it needs, batched over problems and hypotheses.

Written by hand on torch (kornia has no equivalent). ``q = 1/|U| sum_u max_{c at u} max(0, 1 - e_c^2 / tau^2)``
(paper Sec. 3.3): every pixel counts once, through its best correspondence, so the alternative 3D hypotheses of a
pixel (symmetries, several fragments) neither add nor subtract support. The per-pixel maximum is a
``scatter_reduce`` over compact per-problem pixel indices built once by :func:`compact_pixel_ids`.
"""

from __future__ import annotations

from typing import NamedTuple

import torch


class PixelIndex(NamedTuple):
    """Compact per-problem pixel indices.

    Attributes:
        index: (B, N) int64 in [0, P); invalid correspondences point at the spare slot P.
        num_slots: P, the largest number of distinct pixels of a problem.
        num_pixels: (B,) number of distinct valid pixels of each problem (|U|).
    """

    index: torch.Tensor
    num_slots: int
    num_pixels: torch.Tensor


def compact_pixel_ids(pixel_ids: torch.Tensor, valid: torch.Tensor) -> PixelIndex:
    """Map arbitrary int64 pixel ids to 0..P_b-1 within each problem (valid correspondences only).

    Shape:
        - pixel_ids: (B, N) int64, valid: (B, N) bool -> index (B, N)
    """
    B, N = pixel_ids.shape
    device = pixel_ids.device
    if B == 0 or N == 0:
        return PixelIndex(torch.zeros(B, N, dtype=torch.long, device=device), 0,
                          torch.zeros(B, dtype=torch.long, device=device))
    pid = torch.where(valid, pixel_ids, torch.zeros_like(pixel_ids))
    lo = pid.min()
    span = int((pid - lo).max().item()) + 2
    b = torch.arange(B, device=device).unsqueeze(1).expand(B, N)
    # Invalid entries get the key span - 1 of their problem, beyond every real pixel.
    key = b * span + torch.where(valid, pid - lo, torch.full_like(pid, span - 1))
    uniq, inv = torch.unique(key, return_inverse=True)
    first = torch.searchsorted(uniq, torch.arange(B, device=device) * span)
    local = inv - first[b]
    num_pixels = torch.zeros(B, dtype=torch.long, device=device)
    is_pix = (uniq % span) != span - 1
    num_pixels.scatter_add_(0, uniq // span, is_pix.long())
    P = int(num_pixels.max().item()) if B else 0
    index = torch.where(valid, local, torch.full_like(local, P))
    return PixelIndex(index, P, num_pixels)


def pixel_max(values: torch.Tensor, index: torch.Tensor, num_slots: int) -> torch.Tensor:
    """Maximum of ``values`` over the correspondences of each pixel (0 for pixels without any).

    Shape:
        - values: (B, H, N) non-negative, index: (B, N) -> (B, H, num_slots)
    """
    B, H, N = values.shape
    out = torch.zeros(B, H, num_slots + 1, dtype=values.dtype, device=values.device)
    out.scatter_reduce_(2, index.unsqueeze(1).expand(B, H, N), values, reduce="amax", include_self=True)
    return out[..., :num_slots]


def pixel_min(values: torch.Tensor, index: torch.Tensor, num_slots: int) -> torch.Tensor:
    """Minimum of ``values`` over the correspondences of each pixel (+inf for pixels without any).

    Shape:
        - values: (B, H, N), index: (B, N) -> (B, H, num_slots + 1) (last slot: the invalid ones)
    """
    B, H, N = values.shape
    out = torch.full((B, H, num_slots + 1), float("inf"), dtype=values.dtype, device=values.device)
    out.scatter_reduce_(2, index.unsqueeze(1).expand(B, H, N), values, reduce="amin", include_self=True)
    return out


def soft_support(e2: torch.Tensor, tau_px: float) -> torch.Tensor:
    """Per-correspondence support ``max(0, 1 - e^2/tau^2)`` (0 for non-finite errors)."""
    # e2 = +inf (behind the camera) gives -inf, clamped to 0; callers never pass NaN.
    return (1.0 - e2 / (tau_px * tau_px)).clamp_min_(0)


def pose_quality(e2: torch.Tensor, pixels: PixelIndex, tau_px: float, valid: torch.Tensor,
                 num_pixels: torch.Tensor | None = None) -> torch.Tensor:
    """The paper's quality q of hypotheses from their squared reprojection errors.

    Args:
        e2: squared reprojection errors (px^2) per hypothesis and correspondence (+inf behind the camera).
        pixels: compact pixel ids of the problems.
        tau_px: the threshold tau of the soft support.
        valid: correspondences taking part (others contribute nothing).
        num_pixels: |U| per problem (default ``pixels.num_pixels``).

    Shape:
        - e2: (B, H, N), valid: (B, N), num_pixels: (B,) -> (B, H)
    """
    s = soft_support(e2, tau_px) * valid.unsqueeze(1)
    per_pixel = pixel_max(s, pixels.index, pixels.num_slots)
    n = pixels.num_pixels if num_pixels is None else num_pixels
    return per_pixel.sum(-1) / n.clamp_min(1).to(e2.dtype).unsqueeze(-1)
