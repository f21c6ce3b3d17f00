"""The fitter's benchmark problems (:mod:`epos_lightning.fitting.benchmark`): the generator's difficulty levels, the
scoring against exact and perturbed answers, and the fitter on the easy levels."""

import numpy as np
import pytest

from epos_lightning.fitting.benchmark import LEVELS, ProblemSet, by_level, evaluate, fit_problems, generate_problems

K = np.array([[572.4, 0.0, 320.0], [0.0, 573.6, 240.0], [0.0, 0.0, 1.0]])


def _box_base() -> ProblemSet:
    """A 120 x 80 x 40 mm box: 500 surface samples; its symmetry: the half turn about z."""
    rng = np.random.default_rng(0)
    half = np.array([60.0, 40.0, 20.0])
    pts = rng.uniform(-1, 1, size=(500, 3)) * half
    face = rng.integers(3, size=500)
    pts[np.arange(500), face] = np.sign(rng.uniform(-1, 1, 500)) * half[face]
    half_turn = np.diag([-1.0, -1.0, 1.0, 1.0])
    return ProblemSet("box", K, [pts], [np.stack([np.eye(4), half_turn])], np.array([2 * np.linalg.norm(half)]),
                      np.zeros(0, np.int32), np.zeros(0, "<U10"), [])


@pytest.fixture(scope="module")
def problems() -> ProblemSet:
    return generate_problems(_box_base(), 40, seed=3)


def _reprojection_errors(ps: ProblemSet, p: int, S: np.ndarray) -> np.ndarray:
    """Per correspondence of problem p, the smallest error (px) under the GT poses R S, t of its instances."""
    c = ps.corr[p]
    errors = []
    for R, t in zip(*ps.gt[p]):
        x = (c["xyz"] @ S[:3, :3].T + S[:3, 3]) @ R.T + t
        uv = x[:, :2] / x[:, 2:] * [K[0, 0], K[1, 1]] + K[:2, 2]
        errors.append(np.linalg.norm(uv - c["uv"], axis=1))
    return np.min(errors, axis=0)


def test_generator_is_deterministic_and_follows_its_levels(problems):
    again = generate_problems(_box_base(), 40, seed=3)
    assert all(np.array_equal(a["uv"], b["uv"]) for a, b in zip(problems.corr, again.corr))
    assert set(problems.prob_level.tolist()) <= set(LEVELS)
    half_turn = problems.obj_syms[0][1]
    for p, level in enumerate(problems.prob_level):
        (f_lo, f_hi), (i_lo, i_hi), _ = LEVELS[level]
        c = problems.corr[p]
        assert i_lo <= len(problems.gt[p][0]) <= i_hi
        outliers = np.mean(c["kind"] == 2)
        assert f_lo - 0.02 <= outliers <= f_hi + 0.02, (level, outliers)
        # The correct ones re-project near their pixel under the GT pose, the symmetric alternatives under the GT
        # pose composed with the half turn (noise: at most 2 px and 2 mm).
        assert np.median(_reprojection_errors(problems, p, np.eye(4))[c["kind"] == 0]) < 4
        if (c["kind"] == 1).any():
            assert np.median(_reprojection_errors(problems, p, half_turn)[c["kind"] == 1]) < 4
        assert 0.6 * (1 - outliers) <= problems.within_tau[p] <= 1 - outliers + 0.02, (level, problems.within_tau[p])
    assert np.mean([(c["kind"] == 1).any() for c in problems.corr]) > 0.9


def test_scores_of_exact_empty_and_shifted_answers(problems):
    exact = [[(R, t, 1.0) for R, t in zip(*gt)] for gt in problems.gt]
    assert evaluate(problems, exact) == {"mspd10": 1.0, "mssd01": 1.0, "ar_mspd": 1.0, "ar_mssd": 1.0}
    assert evaluate(problems, [[] for _ in problems.gt])["ar_mssd"] == 0.0
    # Shifted by 0.12 of the diameter along the optical axis: MSSD = 0.12 d passes 8 of the 10 thresholds
    # (0.15 ... 0.5 d; 0.05 and 0.1 d fail), so AR_MSSD = 0.8 and the success rate at 0.1 d is 0.
    d = problems.obj_diam[0]
    shifted = [[(R, t + [0, 0, 0.12 * d], 1.0) for R, t in zip(*gt)] for gt in problems.gt]
    s = evaluate(problems, shifted)
    assert s["ar_mssd"] == pytest.approx(0.8) and s["mssd01"] == 0.0
    # Each GT is matched once: a duplicate of every answer adds nothing.
    doubled = [e + e for e in exact]
    assert evaluate(problems, doubled)["ar_mspd"] == 1.0


def test_fitter_solves_the_easy_and_mid_levels(problems):
    levels = by_level(problems, fit_problems(problems))
    for level in ("L0_easy", "L1_mid"):
        if level in levels:
            assert levels[level]["mspd10"] >= 0.9, (level, levels[level])
