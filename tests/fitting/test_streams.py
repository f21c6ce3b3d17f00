import numpy as np
import torch
from scipy import stats

from epos_lightning.fitting.streams import MASK32, hash32, problem_keys, uniforms


def test_hash32_is_a_bijection_of_32_bit_values():
    """Distinct inputs give distinct outputs in [0, 2^32) (checked on 2^20 of them, high bits set too), and only
    the low 32 bits of the input count."""
    x = torch.arange(1 << 20, dtype=torch.long) * 4093 + (0xFFF00000 - (1 << 19) * 4093)
    h = hash32(x)
    assert int(h.min()) >= 0 and int(h.max()) <= MASK32
    assert len(torch.unique(h)) == len(x)
    assert torch.equal(hash32(x + (5 << 32)), h)


def test_draws_are_uniform_and_independent():
    """Each stream is uniform on [0, 1) (chi-square over 100 bins against scipy's 0.1 % quantile), a draw does not
    predict the next one, and streams of other keys are uncorrelated with it (|rho| < 4.5 / sqrt(n))."""
    n = 60_000
    keys = torch.tensor([0, 1, 2, 12345, MASK32, 7 << 20])
    r = uniforms(keys, torch.arange(n).view(1, n))
    assert r.dtype == torch.float64 and r.shape == (len(keys), n)
    assert float(r.min()) >= 0.0 and float(r.max()) < 1.0
    limit = stats.chi2.ppf(0.999, 99)
    bound = 4.5 / np.sqrt(n)
    for row in r.numpy():
        counts = np.histogram(row, bins=100, range=(0.0, 1.0))[0]
        assert stats.chisquare(counts).statistic < limit
        assert abs(np.corrcoef(row[:-1], row[1:])[0, 1]) < bound
    c = np.corrcoef(r.numpy())
    assert np.abs(c[np.triu_indices(len(keys), 1)]).max() < bound


def test_problem_keys_follow_the_points_and_the_seed_only():
    """The key of a problem does not change with the order of its correspondences or with the padding, and changes
    with the seed and with its points."""
    g = torch.Generator().manual_seed(0)
    u = torch.rand(1, 300, 2, generator=g, dtype=torch.float64) * 600
    valid = torch.ones(1, 300, dtype=torch.bool)
    k = problem_keys(u, valid, seed=0)
    perm = torch.randperm(300, generator=g)
    padded = torch.cat([u[:, perm], torch.full((1, 50, 2), 99.0, dtype=torch.float64)], 1)
    pad_valid = torch.cat([valid, torch.zeros(1, 50, dtype=torch.bool)], 1)
    assert torch.equal(problem_keys(padded, pad_valid, seed=0), k)
    assert not torch.equal(problem_keys(u, valid, seed=1), k)
    moved = u.clone()
    moved[0, 7, 0] += 0.5
    assert not torch.equal(problem_keys(moved, valid, seed=0), k)
    two = problem_keys(torch.cat([u, moved]), torch.ones(2, 300, dtype=torch.bool), seed=0)
    assert two.shape == (2,) and torch.equal(two[:1], k)

