import numpy as np
import poselib
import pytest
import torch
from pnp_helpers import random_pose

from epos_lightning.geometry.p3p import solve_p3p


def _problems(n, seed):
    rng = np.random.default_rng(seed)
    Y, X, poses = [], [], []
    for _ in range(n):
        R, t = random_pose(rng)
        Xw = rng.normal(size=(3, 3)) * 50
        Xc = Xw @ R.T + t
        Y.append(Xc / np.linalg.norm(Xc, axis=1, keepdims=True))
        X.append(Xw)
        poses.append((R, t))
    return np.array(Y), np.array(X), poses


def test_p3p_finds_every_poselib_solution(device, dtype):
    Y, X, _ = _problems(300, seed=1)
    out = solve_p3p(torch.tensor(Y, dtype=dtype, device=device), torch.tensor(X, dtype=dtype, device=device))
    assert out.R_m2c.shape == (300, 4, 3, 3) and out.t_m2c.shape == (300, 4, 3) and out.valid.shape == (300, 4)
    tol_R, tol_t = (1e-6, 1e-4) if dtype == torch.float64 else (2e-3, 0.5)
    n_ref = 0
    for i in range(len(Y)):
        ok = out.valid[i].cpu()
        Rs = out.R_m2c[i].cpu().double().numpy()[ok.numpy()]
        ts = out.t_m2c[i].cpu().double().numpy()[ok.numpy()]
        ref = poselib.p3p(Y[i], X[i])
        assert len(Rs) == len(ref)  # no spurious or missing solutions
        for pose in ref:
            n_ref += 1
            d = [max(np.abs(Rs[k] - pose.R).max() / tol_R, np.abs(ts[k] - pose.t).max() / tol_t)
                 for k in range(len(Rs))]
            assert min(d) < 1.0
    assert n_ref > 300


def test_p3p_round_trip_contains_true_pose(dtype):
    Y, X, poses = _problems(200, seed=2)
    out = solve_p3p(torch.tensor(Y, dtype=dtype), torch.tensor(X, dtype=dtype))
    tol = 1e-7 if dtype == torch.float64 else 1e-3
    for i, (R, t) in enumerate(poses):
        ok = out.valid[i].numpy()
        Rs, ts = out.R_m2c[i].double().numpy()[ok], out.t_m2c[i].double().numpy()[ok]
        err = [np.abs(Rs[k] - R).max() + np.abs(ts[k] - t).max() / 700 for k in range(len(Rs))]
        assert min(err) < tol
        dets = np.linalg.det(Rs)
        np.testing.assert_allclose(dets, 1.0, atol=1e-4)


def test_p3p_degenerate_inputs_are_invalid_and_finite():
    Y, X, _ = _problems(4, seed=3)
    Y, X = torch.tensor(Y), torch.tensor(X)
    X[0, 2] = X[0, 0] + 0.5 * (X[0, 1] - X[0, 0])  # collinear
    X[1, 1] = X[1, 0]  # coincident
    Y[2, 0, 0] = float("nan")
    X[3, 1, 2] = float("inf")
    out = solve_p3p(Y, X)
    assert not out.valid.any()
    assert torch.isfinite(out.R_m2c).all() and torch.isfinite(out.t_m2c).all()


def test_p3p_rejects_wrong_shapes():
    with pytest.raises(ValueError, match="bearings"):
        solve_p3p(torch.zeros(5, 2, 3), torch.zeros(5, 2, 3))
    with pytest.raises(ValueError, match="points_3d"):
        solve_p3p(torch.zeros(5, 3, 3), torch.zeros(4, 3, 3))
