"""The fitter's random numbers, one stream per problem: counter-based draws keyed by the problem's own
correspondences and the seed, so that a problem's hypotheses do not depend on the other problems of its batch,
their order, or the padding (a torch generator is one sequential stream per call, shared by the whole batch).

A draw is ``hash(key ^ hash(counter)) / 2^32``, with the counter the draw's index in the problem's sequence
(iteration and triplet slot, or correspondence). The hash is a 32-bit integer mix of xor-shifts and two
multiplications by odd constants (a bijection of the 32-bit values), computed in int64 with the constants below
2^31, so that no product overflows; tests check the draws for uniformity and independence.

Written by hand on torch (neither torch nor kornia has counter-based random numbers).
"""

from __future__ import annotations

import torch

MASK32 = 0xFFFFFFFF
#: Counters of the pre-scoring subset keys (one per correspondence) are offset by this, those of the triplets
#: (3 per iteration) are below it: two disjoint ranges of one problem's stream.
SUBSET_COUNTERS = 1 << 31


def hash32(x: torch.Tensor) -> torch.Tensor:
    """A bijective mix of the low 32 bits of int64 ``x``; values in [0, 2^32)."""
    x = x & MASK32
    x = x ^ (x >> 16)
    x = (x * 0x21F0AAAD) & MASK32
    x = x ^ (x >> 15)
    x = (x * 0x735A2D97) & MASK32
    return x ^ (x >> 15)


def problem_keys(u: torch.Tensor, valid: torch.Tensor, seed: int) -> torch.Tensor:
    """(B,) int64 stream keys from each problem's valid 2D points (at 1/16 px; the sum over them does not depend
    on their order or the padding), their count and ``seed``.

    Shape: u (B, N, 2) px, valid (B, N) bool -> (B,)
    """
    q = (u * 16).round().long() & 0xFFFF
    cells = hash32((q[..., 0] << 16) | q[..., 1])
    total = torch.where(valid, cells, torch.zeros_like(cells)).sum(1) & MASK32
    s = hash32(torch.tensor(int(seed), dtype=torch.long, device=u.device))
    return hash32(total ^ hash32(valid.sum(1) ^ s))


def uniforms(keys: torch.Tensor, counters: torch.Tensor) -> torch.Tensor:
    """float64 draws in [0, 1) of the streams ``keys`` (B,) at int64 ``counters`` (B, ...) or (1, ...)."""
    k = keys.view(-1, *([1] * (counters.dim() - 1)))
    return hash32(k ^ hash32(counters)).to(torch.float64) * (1.0 / 2 ** 32)
