import math
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from epos_lightning.fitting import FitOptions, compact_pixel_ids, fit_poses, pose_quality
from epos_lightning.fitting.kernels import first_largest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "geometry"))
from pnp_helpers import K_VGA, project, random_pose  # noqa: E402


def _rot_err_deg(Ra, Rb):
    c = (np.trace(Ra.T @ Rb) - 1) / 2
    return math.degrees(math.acos(min(1.0, max(-1.0, c))))


def make_problem(rng, n_inst=1, n_pix=300, outlier_frac=0.3, n_alt=2, noise_px=0.5, offset_px=0):
    """Correspondences of n_inst instances of a 100 mm box-like cloud: every pixel carries n_alt hypotheses, one
    of them correct (unless the pixel is an outlier). Returns numpy arrays and the GT poses."""
    uv, xyz, pix, conf, poses = [], [], [], [], []
    for i in range(n_inst):
        R, t = random_pose(rng)
        t[0] = -150 + 300 * i / max(n_inst - 1, 1) if n_inst > 1 else t[0]
        poses.append((R, t))
        X = rng.uniform(-50, 50, size=(n_pix, 3))
        u = project(R, t, X) + rng.normal(size=(n_pix, 2)) * noise_px
        for j in range(n_pix):
            pid = offset_px + i * 100000 + j
            bad = rng.random() < outlier_frac
            good_slot = -1 if bad else rng.integers(n_alt)
            for a in range(n_alt):
                uv.append(u[j])
                xyz.append(X[j] if a == good_slot else rng.uniform(-50, 50, size=3))
                pix.append(pid)
                conf.append(rng.uniform(0.3, 1.0))
    order = rng.permutation(len(uv))
    return (np.array(uv)[order], np.array(xyz)[order], np.array(pix)[order], np.array(conf)[order], poses)


def _batch(problems, dtype, device, pad_to=None):
    N = pad_to or max(len(p[0]) for p in problems)
    B = len(problems)
    u = torch.zeros(B, N, 2, dtype=dtype)
    X = torch.zeros(B, N, 3, dtype=dtype)
    c = torch.zeros(B, N, dtype=dtype)
    pix = torch.zeros(B, N, dtype=torch.long)
    v = torch.zeros(B, N, dtype=torch.bool)
    for i, p in enumerate(problems):
        n = len(p[0])
        u[i, :n], X[i, :n] = torch.tensor(p[0]), torch.tensor(p[1])
        pix[i, :n], c[i, :n], v[i, :n] = torch.tensor(p[2]), torch.tensor(p[3]), True
    K = torch.tensor(K_VGA, dtype=dtype).expand(B, 3, 3)
    return [x.to(device) for x in (u, X, c, pix, K)], v.to(device)


def test_quality_hand_made_case():
    # One problem, identity pose at 1 m: pixel 0 has an exact and a 3 px-off alternative (max -> 1.0), pixel 1
    # a 3 px error (1 - 9/36 = 0.75), pixel 2 only a 7 px error (0), pixel 3 an invalid correspondence.
    X = torch.zeros(1, 6, 3, dtype=torch.float64)
    X[0, :, 2] = 0.0
    u = torch.tensor([[[320.0, 240.0], [323.0, 240.0], [320.0, 243.0], [327.0, 240.0], [320.0, 240.0],
                       [320.0, 240.0]]], dtype=torch.float64)
    pix = torch.tensor([[0, 0, 1, 2, 3, 3]])
    valid = torch.tensor([[True, True, True, True, True, False]])
    # Pixel 3's valid correspondence (index 4) is exact too.
    R = torch.eye(3, dtype=torch.float64).view(1, 1, 3, 3)
    t = torch.tensor([0.0, 0.0, 1000.0], dtype=torch.float64).view(1, 1, 3)
    Xc = X @ R[0].transpose(-1, -2) + t[0].unsqueeze(-2)
    proj = Xc[..., :2] / Xc[..., 2:] * torch.tensor([K_VGA[0, 0], K_VGA[1, 1]]) + torch.tensor(K_VGA[:2, 2])
    e2 = (proj - u).pow(2).sum(-1).unsqueeze(1)
    pixels = compact_pixel_ids(pix, valid)
    assert pixels.num_pixels.tolist() == [4]
    q = pose_quality(e2, pixels, 6.0, valid)
    assert q.item() == pytest.approx((1.0 + 0.75 + 0.0 + 1.0) / 4)


def test_compact_pixel_ids_per_problem():
    pix = torch.tensor([[70, 5, 70, 9], [3, 3, 3, 1000000]])
    valid = torch.tensor([[True, True, True, False], [True, True, True, True]])
    out = compact_pixel_ids(pix, valid)
    assert out.num_pixels.tolist() == [2, 2]
    idx = out.index.tolist()
    assert idx[0][0] == idx[0][2] != idx[0][1] and idx[0][3] == out.num_slots
    assert idx[1][0] == idx[1][1] == idx[1][2] != idx[1][3]


def test_single_instance_recovered(device, dtype):
    rng = np.random.default_rng(10)
    probs = [make_problem(rng, outlier_frac=f) for f in (0.1, 0.4, 0.6)]
    (u, X, c, pix, K), v = _batch(probs, dtype, device)
    res = fit_poses(u, X, c, pix, K, torch.ones(3, dtype=torch.long), v)
    assert res.R_m2c.shape == (3, 1, 3, 3) and res.t_m2c.shape == (3, 1, 3) and res.found.shape == (3, 1)
    assert res.found.all()
    for i, p in enumerate(probs):
        R, t = p[4][0]
        assert _rot_err_deg(res.R_m2c[i, 0].cpu().double().numpy(), R) < 1.0
        assert np.linalg.norm(res.t_m2c[i, 0].cpu().double().numpy() - t) < 10.0
        assert 0 < res.score[i, 0] <= 1 and res.num_inliers[i, 0] >= 100


def test_refined_pose_is_least_squares_on_the_true_inliers():
    """The final refinement re-selects its inliers: it ends at OpenCV's least-squares pose on the correspondences
    within the threshold of the true pose (one per pixel)."""
    import cv2

    rng = np.random.default_rng(21)
    probs = [make_problem(rng, outlier_frac=f, noise_px=1.0) for f in (0.2, 0.5)]
    (u, X, c, pix, K), v = _batch(probs, torch.float64, "cpu")
    res = fit_poses(u, X, c, pix, K, torch.ones(2, dtype=torch.long), v)
    assert res.found.all()
    for i, (uv, xyz, pid, _, poses) in enumerate(probs):
        R, t = poses[0]
        e = np.linalg.norm(project(R, t, xyz) - uv, axis=1)
        best = np.array([e[j] <= e[pid == pid[j]].min() for j in range(len(e))])
        inl = best & (e < 6.0)
        rvec, tvec = cv2.Rodrigues(R)[0], t.reshape(3, 1).copy()
        _, rvec, tvec = cv2.solvePnP(xyz[inl], uv[inl], K_VGA, None, rvec, tvec, useExtrinsicGuess=True,
                                     flags=cv2.SOLVEPNP_ITERATIVE)
        assert _rot_err_deg(res.R_m2c[i, 0].numpy(), cv2.Rodrigues(rvec)[0]) < 0.005
        assert np.linalg.norm(res.t_m2c[i, 0].numpy() - tvec.ravel()) < 0.05
        assert abs(int(res.num_inliers[i, 0]) - int(inl.sum())) <= 2


@pytest.mark.parametrize("lo", ["lsq", "graph"])
def test_local_optimisation_variants_recover_the_pose(lo):
    rng = np.random.default_rng(22)
    probs = [make_problem(rng, outlier_frac=f) for f in (0.2, 0.5)]
    (u, X, c, pix, K), v = _batch(probs, torch.float32, "cpu")
    res = fit_poses(u, X, c, pix, K, torch.ones(2, dtype=torch.long), v, local_optimization=lo)
    assert res.found.all()
    for i, p in enumerate(probs):
        R, t = p[4][0]
        assert _rot_err_deg(res.R_m2c[i, 0].double().numpy(), R) < 1.0
        assert np.linalg.norm(res.t_m2c[i, 0].double().numpy() - t) < 10.0


@pytest.mark.parametrize("sampler", ["uniform", "confidence_ordered"])
def test_two_instances_and_scores(sampler):
    rng = np.random.default_rng(11)
    p = make_problem(rng, n_inst=2, n_pix=250, outlier_frac=0.2)
    (u, X, c, pix, K), v = _batch([p], torch.float32, "cpu")
    res = fit_poses(u, X, c, pix, K, torch.tensor([3]), v, sampler=sampler)
    assert res.found.shape == (1, 3)
    assert res.found[0, :2].all()
    est = [(res.R_m2c[0, k].double().numpy(), res.t_m2c[0, k].double().numpy()) for k in range(2)]
    for _R, t in p[4]:
        d = min(np.linalg.norm(te - t) for _, te in est)
        assert d < 10.0
    # A third instance does not exist: if anything is returned for it, it must rank below the real ones.
    if res.found[0, 2]:
        assert res.score[0, 2] < res.score[0, :2].min()


def test_adaptive_termination_follows_the_inlier_share():
    """With ``confidence`` the search stops once RANSAC's count log(1 - c) / log(1 - w^3) is reached: after the first
    chunk (64 samples) at 90 % inliers (count ~4), never at ~10 % (count ~4600 > 400). tau_q = 1 is never reached,
    so without ``confidence`` both run all 400 samples."""
    rng = np.random.default_rng(13)
    probs = [make_problem(rng, outlier_frac=0.1, n_alt=1), make_problem(rng, outlier_frac=0.8, n_alt=2)]
    (u, X, c, pix, K), v = _batch(probs, torch.float64, "cpu")
    fixed = {"tau_q": 1.0, "extra_iterations": 0}
    plain = fit_poses(u, X, c, pix, K, torch.ones(2, dtype=torch.long), v, **fixed)
    adaptive = fit_poses(u, X, c, pix, K, torch.ones(2, dtype=torch.long), v, confidence=0.99, **fixed)
    assert plain.iterations[:, 0].tolist() == [400, 400]
    assert adaptive.iterations[:, 0].tolist() == [64, 400]
    assert adaptive.found[0, 0] and _rot_err_deg(adaptive.R_m2c[0, 0].numpy(), probs[0][4][0][0]) < 1.0
    with pytest.raises(ValueError, match="confidence"):
        fit_poses(u, X, c, pix, K, torch.ones(2, dtype=torch.long), v, confidence=1.0)


def test_extra_iterations_go_to_the_problems_with_few_inliers():
    """After max_iterations a problem goes on while RANSAC's count at ``extra_confidence`` for the inlier share w of
    its best pose is not met, up to ``extra_iterations`` more: not at 90 % inliers (count ~2), to about the count
    at w ~ 0.15 (0.7 outlier pixels, one correct alternative of two; count ~700), to the cap at w ~ 0.05."""
    rng = np.random.default_rng(13)
    probs = [make_problem(rng, outlier_frac=0.1, n_alt=1), make_problem(rng, outlier_frac=0.7, n_alt=2),
             make_problem(rng, outlier_frac=0.9, n_alt=2)]
    (u, X, c, pix, K), v = _batch(probs, torch.float64, "cpu")
    res = fit_poses(u, X, c, pix, K, torch.ones(3, dtype=torch.long), v, tau_q=1.0, extra_iterations=1200,
                    extra_confidence=0.9)
    it = res.iterations[:, 0].tolist()
    assert it[0] == 400 and it[2] == 1600, it
    # The count of the middle problem from its final pose (the fitter's threshold: 1.5 x 4 px); the search counts
    # with the share of its best hypothesis before the refinement, which is a little lower.
    R, t = res.R_m2c[1, 0], res.t_m2c[1, 0]
    x = X[1] @ R.T + t
    e = ((x[:, :2] / x[:, 2:] * torch.tensor([K_VGA[0, 0], K_VGA[1, 1]]) + torch.tensor(K_VGA[:2, 2]) - u[1])
         .norm(dim=1))
    w = float(((e < 6.0) & v[1]).sum() / v[1].sum())
    count = math.log(0.1) / math.log(1 - w ** 3)
    assert 400 < it[1] < 1600 and count <= it[1] < 1.6 * count, (it[1], count, w)
    assert res.found[1, 0] and _rot_err_deg(res.R_m2c[1, 0].numpy(), probs[1][4][0][0]) < 2.0
    with pytest.raises(ValueError, match="extra_iterations"):
        fit_poses(u, X, c, pix, K, torch.ones(3, dtype=torch.long), v, extra_iterations=-1)


def test_deterministic_for_seed():
    rng = np.random.default_rng(12)
    (u, X, c, pix, K), v = _batch([make_problem(rng, outlier_frac=0.7)], torch.float32, "cpu")
    a = fit_poses(u, X, c, pix, K, torch.tensor([1]), v, seed=3)
    b = fit_poses(u, X, c, pix, K, torch.tensor([1]), v, seed=3)
    assert torch.equal(a.R_m2c, b.R_m2c) and torch.equal(a.t_m2c, b.t_m2c) and torch.equal(a.score, b.score)


def test_a_problem_gives_the_same_result_in_any_batch():
    """Alone, in a batch with others, in the reverse order with more padding: each problem's poses, scores and
    iterations are the same (its own random stream, chunk ends of its own). Problems of 2-90 % outliers and one or
    two instances, so that the adaptive budget ends at different counts."""
    rng = np.random.default_rng(41)
    probs = [make_problem(rng, n_inst=1 + i % 2, n_pix=80 + 40 * i, outlier_frac=f)
             for i, f in enumerate([0.02, 0.6, 0.8, 0.9, 0.7])]
    mi = torch.tensor([1 + i % 2 for i in range(len(probs))])
    opts = {"extra_iterations": 1200}
    (u, X, c, pix, K), v = _batch(probs, torch.float64, "cpu")
    together = fit_poses(u, X, c, pix, K, mi, v, **opts)
    rev = list(reversed(range(len(probs))))
    (u, X, c, pix, K), v = _batch([probs[i] for i in rev], torch.float64, "cpu", pad_to=1200)
    reverse = fit_poses(u, X, c, pix, K, mi[rev], v, **opts)
    assert len(set(together.iterations[:, 0].tolist())) >= 3, together.iterations  # the budget ends differ
    for i, p in enumerate(probs):
        (u, X, c, pix, K), v = _batch([p], torch.float64, "cpu")
        alone = fit_poses(u, X, c, pix, K, mi[i:i + 1], v, **opts)
        k = int(mi[i])  # a batch has as many instance slots as its largest count
        for other, row in ((together, i), (reverse, rev.index(i))):
            assert torch.equal(other.found[row, :k], alone.found[0])
            assert torch.equal(other.iterations[row, :k], alone.iterations[0])
            assert torch.equal(other.num_inliers[row, :k], alone.num_inliers[0])
            torch.testing.assert_close(other.R_m2c[row, :k], alone.R_m2c[0], atol=1e-7, rtol=0)
            torch.testing.assert_close(other.t_m2c[row, :k], alone.t_m2c[0], atol=1e-5, rtol=0)


def test_first_largest_breaks_ties_by_the_lower_index():
    """Against numpy's stable sort: the k largest of rows full of ties (and of distinct values), in index order."""
    rng = np.random.default_rng(3)
    for x in (rng.integers(0, 4, size=(6, 40)).astype(np.float32), rng.random((6, 40)).astype(np.float32),
              rng.integers(0, 2, size=(6, 40)).astype(np.uint8)):
        for k in (1, 7, 40):
            want = np.sort(np.argsort(-x.astype(np.float64), axis=1, kind="stable")[:, :k], axis=1)
            assert np.array_equal(first_largest(torch.from_numpy(x), k).numpy(), want)


def test_cache_blocks_do_not_change_results(monkeypatch):
    """Scoring in cache-sized blocks of problems (CPU) gives exactly what one pass over the batch gives."""
    from epos_lightning.fitting import kernels

    rng = np.random.default_rng(21)
    probs = [make_problem(rng, n_inst=1 + i % 2, n_pix=150, outlier_frac=0.4) for i in range(5)]
    (u, X, c, pix, K), v = _batch(probs, torch.float32, "cpu")
    mi = torch.tensor([1, 2, 1, 2, 1])
    whole = fit_poses(u, X, c, pix, K, mi, v)
    monkeypatch.setattr(kernels, "CPU_BLOCK_ELEMENTS", 1)  # every problem its own block
    blocked = fit_poses(u, X, c, pix, K, mi, v)
    for a, b in zip(whole, blocked):
        assert torch.equal(a, b)
    assert whole.found[:, 0].all()


def test_results_are_ordinary_tensors():
    """fit_poses computes under inference mode but hands back tensors a caller may modify and use in autograd."""
    rng = np.random.default_rng(22)
    (u, X, c, pix, K), v = _batch([make_problem(rng)], torch.float32, "cpu")
    res = fit_poses(u, X, c, pix, K, torch.tensor([1]), v)
    assert not any(x.is_inference() for x in res)
    res.t_m2c[0, 0, 2] += 1.0
    (torch.ones(3, requires_grad=True) * res.t_m2c[0, 0]).sum().backward()


def test_mixed_precision_autocast_does_not_reach_the_fitter():
    """Under a caller's bfloat16 autocast (Lightning's ``bf16-mixed`` validation) the fitter computes exactly as
    without it: its matrix products would otherwise run in 16 bits."""
    rng = np.random.default_rng(23)
    (u, X, c, pix, K), v = _batch([make_problem(rng, outlier_frac=0.5), make_problem(rng, n_inst=2)], torch.float32,
                                  "cpu")
    mi = torch.tensor([1, 2])
    plain = fit_poses(u, X, c, pix, K, mi, v)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        assert (K @ K).dtype == torch.bfloat16  # autocast is on here
        mixed = fit_poses(u, X, c, pix, K, mi, v)
    for a, b in zip(plain, mixed):
        assert a.dtype == b.dtype and torch.equal(a, b)
    assert plain.found.sum() == 3


def test_valid_first_order_is_a_stable_partition():
    """The uniform sampler draws ranks among the valid correspondences: the order lists them first, in index order."""
    from epos_lightning.fitting.kernels import Problems
    from epos_lightning.fitting.sampling import subset_problems

    rng = np.random.default_rng(23)
    (u, X, c, pix, K), v = _batch([make_problem(rng, n_pix=20, n_alt=2)] * 3, torch.float32, "cpu")  # N = 40
    valid = torch.rand(3, 40, generator=torch.Generator().manual_seed(0)) > 0.5
    p = Problems(u, X, X, K, torch.empty(0), compact_pixel_ids(pix, v), torch.zeros(3, 4, dtype=torch.long),
                         torch.zeros(3, 40))
    order = subset_problems(p, torch.arange(3), None, valid).order
    for b in range(3):
        assert torch.equal(order[b], torch.cat([valid[b].nonzero()[:, 0], (~valid[b]).nonzero()[:, 0]]))


def _degenerate_batch(rng, dtype):
    """Problems that must give found=False (and no NaN, no exception)."""
    probs = []
    p = make_problem(rng, n_pix=3, outlier_frac=0.0, n_alt=1)  # < 4 correspondences
    probs.append(p)
    p = make_problem(rng, n_pix=50, outlier_frac=0.0, n_alt=1)
    p[1][:] = np.linspace(0, 1, 50)[:, None] * np.array([[10.0, 20.0, 30.0]])  # collinear 3D points
    probs.append(p)
    p = make_problem(rng, n_pix=50, outlier_frac=0.0, n_alt=1)
    p[1][:] = 5.0  # coincident
    probs.append(p)
    p = make_problem(rng, n_pix=50, outlier_frac=0.0, n_alt=1)
    p[0][:, 0] = np.nan  # NaN 2D
    probs.append(p)
    p = make_problem(rng, n_pix=50, outlier_frac=0.0, n_alt=1)
    p[1][::2] = np.inf
    p[1][1::2, 0] = np.nan  # non-finite 3D everywhere
    probs.append(p)
    p = make_problem(rng, n_pix=50, outlier_frac=1.0, n_alt=1)
    p[0][:] = rng.uniform(0, 640, size=p[0].shape)  # pure noise: no pose explains 6 pixels
    p[1][:] = rng.uniform(-50, 50, size=p[1].shape)
    probs.append(p)
    p = make_problem(rng, n_pix=50, outlier_frac=0.0, n_alt=1)
    p[2][:] = 7  # all from one pixel: only one pixel can ever be an inlier
    probs.append(p)
    return probs


def test_degenerate_inputs_give_not_found(device, dtype):
    rng = np.random.default_rng(13)
    probs = _degenerate_batch(rng, dtype)
    (u, X, c, pix, K), v = _batch(probs, dtype, device)
    res = fit_poses(u, X, c, pix, K, torch.ones(len(probs), dtype=torch.long), v)
    assert not res.found.any()
    for x in (res.R_m2c, res.t_m2c, res.score):
        assert torch.isfinite(x).all()


def test_bad_intrinsics_zero_instances_and_empty():
    rng = np.random.default_rng(14)
    (u, X, c, pix, K), v = _batch([make_problem(rng), make_problem(rng)], torch.float64, "cpu")
    K = K.clone()
    K[0, 0, 0] = float("nan")
    res = fit_poses(u, X, c, pix, K, torch.tensor([1, 0]), v)
    assert not res.found.any() and torch.isfinite(res.R_m2c).all()
    empty = fit_poses(torch.zeros(0, 0, 2), torch.zeros(0, 0, 3), torch.zeros(0, 0),
                      torch.zeros(0, 0, dtype=torch.long), torch.eye(3).expand(0, 3, 3),
                      torch.zeros(0, dtype=torch.long))
    assert empty.found.shape == (0, 1)


def test_shape_and_argument_errors():
    u, X, c = torch.zeros(2, 5, 2), torch.zeros(2, 5, 3), torch.zeros(2, 5)
    pix, K, mi = torch.zeros(2, 5, dtype=torch.long), torch.eye(3).expand(2, 3, 3), torch.ones(2, dtype=torch.long)
    with pytest.raises(ValueError, match="points_3d"):
        fit_poses(u, torch.zeros(2, 4, 3), c, pix, K, mi)
    with pytest.raises(ValueError, match="pixel_ids"):
        fit_poses(u, X, c, pix.float(), K, mi)
    with pytest.raises(ValueError, match="max_instances"):
        fit_poses(u, X, c, pix, K, torch.ones(3, dtype=torch.long))
    with pytest.raises(ValueError, match="sampler"):
        fit_poses(u, X, c, pix, K, mi, sampler="lo-ransac")
    with pytest.raises(TypeError, match="unknown max_iteration "):
        fit_poses(u, X, c, pix, K, mi, max_iteration=10)


def test_options_object_and_keywords_agree():
    """A FitOptions, the same settings by keyword, and keywords on top of a FitOptions give one result."""
    rng = np.random.default_rng(5)
    (u, X, c, pix, K), v = _batch([make_problem(rng, outlier_frac=0.5)], torch.float64, "cpu")
    mi = torch.tensor([1])
    a = fit_poses(u, X, c, pix, K, mi, v, options=FitOptions(max_iterations=128, seed=2))
    b = fit_poses(u, X, c, pix, K, mi, v, max_iterations=128, seed=2)
    d = fit_poses(u, X, c, pix, K, mi, v, options=FitOptions(max_iterations=128, seed=7), seed=2)
    for x, y, z in zip(a, b, d):
        assert torch.equal(x, y) and torch.equal(x, z)
    assert FitOptions().replace(seed=2) == FitOptions(seed=2) and FitOptions().tau == 6.0


def test_min_inliers_decides_acceptance():
    """An instance with 12 clean pixels is found with min_inliers 6 and 12, not with 13 (its inliers are 12)."""
    rng = np.random.default_rng(8)
    (u, X, c, pix, K), v = _batch([make_problem(rng, n_pix=12, outlier_frac=0.0, n_alt=1, noise_px=0.1)],
                                  torch.float64, "cpu")
    for m, expected in ((6, True), (12, True), (13, False)):
        res = fit_poses(u, X, c, pix, K, torch.tensor([1]), v, min_inliers=m, tau_t_px2=1.0)
        assert bool(res.found[0, 0]) is expected, m
        if expected:
            assert int(res.num_inliers[0, 0]) == 12


def _random_and_degenerate(n, seed):
    """A mix of normal, hard and degenerate problems for the robustness runs, and per problem whether it is
    plainly solvable (at least 20 pixels, at most half of them outliers, no NaN injected, noise <= 2 px)."""
    rng = np.random.default_rng(seed)
    probs, solvable = [], []
    for i in range(n):
        kind = i % 4
        if kind == 3:
            probs.extend(_degenerate_batch(rng, torch.float32)[rng.integers(7):][:1])
            solvable.append(False)
        else:
            n_pix, out, noise = int(rng.integers(4, 60)), float(rng.uniform(0, 0.9)), float(rng.uniform(0, 3))
            p = make_problem(rng, n_inst=1 + (kind == 2), n_pix=n_pix, outlier_frac=out,
                             n_alt=int(rng.integers(1, 3)), noise_px=noise)
            nan = rng.random() < 0.2
            if nan:
                p[0][rng.integers(len(p[0]))] = np.nan
            probs.append(p)
            solvable.append(n_pix >= 20 and out <= 0.5 and noise <= 2.0 and not nan)
    return probs, solvable


def _robustness(n, seed, dtype, chunk=250):
    """Runs the mix; checks every output is finite and proper; returns (found estimates, share of the GT
    instances of the solvable problems recovered within 5 degrees and 5 % of their distance)."""
    probs, solvable = _random_and_degenerate(n, seed)
    n_found, hit, total = 0, 0, 0
    for s in range(0, len(probs), chunk):
        part = probs[s:s + chunk]
        (u, X, c, pix, K), v = _batch(part, dtype, "cpu")
        mi = torch.tensor([len(p[4]) for p in part])
        res = fit_poses(u, X, c, pix, K, mi, v, max_iterations=100, seed=s)
        for x in (res.R_m2c, res.t_m2c, res.score):
            assert torch.isfinite(x).all()
        f = res.found
        dets = torch.linalg.det(res.R_m2c[f].double())
        assert torch.allclose(dets, torch.ones_like(dets), atol=1e-3)
        assert (res.t_m2c[f][:, 2] > 0).all()
        n_found += int(f.sum())
        for b, p in enumerate(part):
            if not solvable[s + b]:
                continue
            ests = [(res.R_m2c[b, k].double().numpy(), res.t_m2c[b, k].double().numpy()) for k in range(f.shape[1])
                    if f[b, k]]
            for R, t in p[4]:
                total += 1
                hit += any(np.degrees(np.arccos(np.clip((np.trace(R.T @ Re) - 1) / 2, -1, 1))) < 5.0
                           and np.linalg.norm(te - t) < 0.05 * np.linalg.norm(t) for Re, te in ests)
    return n_found, hit / max(total, 1)


def test_robustness_few_hundred(dtype):
    n_found, recovered = _robustness(300, seed=15, dtype=dtype)
    assert n_found > 100 and recovered > 0.85, recovered  # 0.91 measured (100 iterations, w down to ~0.25)


@pytest.mark.slow
def test_robustness_ten_thousand():
    _, recovered = _robustness(10000, seed=16, dtype=torch.float32)
    assert recovered > 0.85, recovered


def test_reassignment_refits_each_instance_on_its_own_pixels():
    """Two found instances, one of them 1.5 mm and 0.3 degrees off: the re-assignment gives every pixel to the pose
    that explains it and refits each on its own, so the off one lands on its GT (noise-free: within 0.05 mm) and
    the exact one stays; with min_inliers above the pixel count no refit is accepted and nothing moves."""
    from epos_lightning.fitting.instances import reassign_and_refit
    from epos_lightning.fitting.kernels import Problems
    from epos_lightning.geometry.rotations import rotation_about_axis

    rng = np.random.default_rng(31)
    u, X, pix, c, poses = make_problem(rng, n_inst=2, n_pix=150, outlier_frac=0.0, n_alt=1, noise_px=0.0)
    (ut, Xt, _, pixt, K), v = _batch([(u, X, pix, c)], torch.float64, "cpu")
    p = Problems(u=ut, X=Xt, bearings=None, K=K, order=None, pixels=compact_pixel_ids(pixt, v), subset=None,
                 rkey=None)
    R_gt = torch.tensor(np.stack([poses[0][0], poses[1][0]]))[None]
    t_gt = torch.tensor(np.stack([poses[0][1], poses[1][1]]))[None]
    off = torch.tensor(rotation_about_axis(np.radians(0.3), np.array([0.0, 1.0, 0.0])))
    R0, t0 = R_gt.clone(), t_gt.clone()
    R0[0, 0], t0[0, 0] = off @ R0[0, 0], t0[0, 0] + torch.tensor([1.5, 0.0, 0.0])
    found = torch.ones(1, 2, dtype=torch.bool)

    R, t = R0.clone(), t0.clone()
    reassign_and_refit(p, v, R, t, found, tau=6.0, rounds=2, min_inliers=6)
    assert (t[0, 0] - t_gt[0, 0]).norm() < 0.05 and _rot_err_deg(R[0, 0].numpy(), poses[0][0]) < 0.01
    assert (t[0, 1] - t_gt[0, 1]).norm() < 1e-6
    R, t = R0.clone(), t0.clone()
    reassign_and_refit(p, v, R, t, found, tau=6.0, rounds=2, min_inliers=10**6)
    assert torch.equal(R, R0) and torch.equal(t, t0)


def test_quality_early_stop_ends_after_the_first_chunk():
    """A clean problem reaches q >= tau_q = 0.5 in the first chunk (64 samples); with tau_q = 1 (unreachable with
    noise) it uses the whole fixed budget; min_iterations holds the stop back."""
    rng = np.random.default_rng(17)
    (u, X, c, pix, K), v = _batch([make_problem(rng, outlier_frac=0.0, n_alt=1, noise_px=0.5)], torch.float64, "cpu")
    mi = torch.tensor([1])
    it = {kw: int(fit_poses(u, X, c, pix, K, mi, v, extra_iterations=0, **dict(kw)).iterations[0, 0])
          for kw in ((("tau_q", 0.5),), (("tau_q", 1.0),), (("tau_q", 0.5), ("min_iterations", 150)))}
    assert list(it.values()) == [64, 400, 192], it


def test_split_by_instances_stops_each_search_at_its_share():
    """Two clean instances of equal size: one pose explains about half of the pixels (q ~ 0.45 < tau_q = 0.5), so
    with the paper's rule the first search runs its whole budget; with ``split_by_instances`` it stops at
    q >= tau_q / 2 after the first chunk (64 samples). The second search, with one instance left, stops in its first
    chunk either way. Both find both instances."""
    rng = np.random.default_rng(19)
    p = make_problem(rng, n_inst=2, n_pix=200, outlier_frac=0.0, n_alt=1, noise_px=0.5)
    (u, X, c, pix, K), v = _batch([p], torch.float64, "cpu")
    runs = {split: fit_poses(u, X, c, pix, K, torch.tensor([2]), v, extra_iterations=0, split_by_instances=split)
            for split in (False, True)}
    assert runs[False].iterations[0].tolist() == [400, 64]
    assert runs[True].iterations[0].tolist() == [64, 64]
    for res in runs.values():
        assert res.found[0].all()
        for _R, t in p[4]:
            assert min(np.linalg.norm(res.t_m2c[0, k].numpy() - t) for k in range(2)) < 5.0


def test_split_by_instances_counts_any_instance_left():
    """With k instances left, the extra iterations follow the count of a sample all-inlier for any of them,
    log(1 - c) / log(1 - k w^3): a 3-instance problem (w ~ 0.15: count ~700 for one instance, ~230 for any of
    three) stops its first search earlier with the
    split than without, and every instance is still found near its ground truth."""
    rng = np.random.default_rng(23)
    p = make_problem(rng, n_inst=3, n_pix=200, outlier_frac=0.1, n_alt=2, noise_px=0.5)
    (u, X, c, pix, K), v = _batch([p], torch.float64, "cpu")
    runs = {split: fit_poses(u, X, c, pix, K, torch.tensor([3]), v, tau_q=1.0, split_by_instances=split)
            for split in (False, True)}
    assert runs[True].iterations[0, 0] < runs[False].iterations[0, 0], {s: r.iterations for s, r in runs.items()}
    res = runs[True]
    assert res.found[0].all()
    for _R, t in p[4]:
        assert min(np.linalg.norm(res.t_m2c[0, k].numpy() - t) for k in range(3)) < 10.0


def test_refine_rtol_ends_the_lm_without_moving_the_pose():
    """The final LM's tolerance: 1e-5 (default) and the LM's own float precision give the same pose to far below a
    pixel on a noisy problem (the refinement ends where further steps change nothing visible)."""
    rng = np.random.default_rng(29)
    (u, X, c, pix, K), v = _batch([make_problem(rng, outlier_frac=0.4, n_alt=2, noise_px=1.0)], torch.float32, "cpu")
    mi = torch.tensor([1])
    loose = fit_poses(u, X, c, pix, K, mi, v)
    tight = fit_poses(u, X, c, pix, K, mi, v, refine_rtol=0.0)
    Xs = X[0, :50].double()
    proj = [(x := Xs @ r.R_m2c[0, 0].double().T + r.t_m2c[0, 0].double())[:, :2] / x[:, 2:] * 572.4
            for r in (loose, tight)]
    assert float((proj[0] - proj[1]).norm(dim=1).max()) < 0.05
    with pytest.raises(ValueError, match="refine_rtol"):
        FitOptions(refine_rtol=1.0)
