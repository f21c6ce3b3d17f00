import cv2
import numpy as np
import pytest
import torch
from pnp_helpers import K_VGA, project, random_pose

from epos_lightning.geometry.epnp import solve_epnp


def _batch(n_prob, n_pts, noise, seed):
    rng = np.random.default_rng(seed)
    U, X, poses = [], [], []
    for _ in range(n_prob):
        R, t = random_pose(rng)
        Xw = rng.uniform(-50, 50, size=(n_pts, 3))
        U.append(project(R, t, Xw) + rng.normal(size=(n_pts, 2)) * noise)
        X.append(Xw)
        poses.append((R, t))
    return np.array(U), np.array(X), poses


def _t(a, dtype, device):
    return torch.tensor(a, dtype=dtype, device=device)


@pytest.mark.parametrize("noise", [0.0, 1.0])
def test_epnp_matches_opencv(device, dtype, noise):
    U, X, poses = _batch(20, 60, noise, seed=4)
    K = _t(K_VGA, dtype, device).expand(len(U), 3, 3)
    out = solve_epnp(_t(U, dtype, device), _t(X, dtype, device), K)
    assert out.valid.all()
    for i in range(len(U)):
        _, rvec, tvec = cv2.solvePnP(X[i], U[i], K_VGA, None, flags=cv2.SOLVEPNP_EPNP)
        R_cv, _ = cv2.Rodrigues(rvec)
        R, t = out.R_m2c[i].cpu().double().numpy(), out.t_m2c[i].cpu().double().numpy()
        if noise == 0.0:
            tol = 1e-8 if dtype == torch.float64 else 1e-3
            np.testing.assert_allclose(R, R_cv, atol=tol)
            np.testing.assert_allclose(t, tvec.ravel(), atol=tol * 1e3)
        else:
            # Same method, different null-space bookkeeping: both land near the truth and near each other.
            np.testing.assert_allclose(R, R_cv, atol=0.03)
            np.testing.assert_allclose(t, tvec.ravel(), atol=15.0)


def test_epnp_weights_mask_outliers(dtype):
    U, X, poses = _batch(5, 40, 0.0, seed=5)
    U[:, :10] += 80.0  # gross outliers
    w = np.ones(U.shape[:2])
    w[:, :10] = 0.0
    out = solve_epnp(_t(U, dtype, "cpu"), _t(X, dtype, "cpu"), _t(K_VGA, dtype, "cpu").expand(5, 3, 3),
                     weights=_t(w, dtype, "cpu"))
    for i, (R, t) in enumerate(poses):
        np.testing.assert_allclose(out.R_m2c[i].double().numpy(), R, atol=1e-3)
        np.testing.assert_allclose(out.t_m2c[i].double().numpy(), t, atol=1.0)


def test_epnp_degenerate_is_invalid_not_nan():
    U, X, _ = _batch(3, 10, 0.0, seed=6)
    X[0] = X[0, :1]  # all coincident
    X[1] = np.linspace(0, 1, 10)[:, None] * np.array([1.0, 2.0, 3.0])  # collinear
    U[2, 3, 0] = np.nan
    w = np.ones((3, 10))
    w[2] = 0.0
    w[2, :3] = 1.0  # only three usable
    out = solve_epnp(torch.tensor(U), torch.tensor(X), torch.tensor(K_VGA).expand(3, 3, 3), weights=torch.tensor(w))
    assert not out.valid.any()
    assert torch.isfinite(out.R_m2c).all() and torch.isfinite(out.t_m2c).all()


def test_epnp_singular_gauss_newton_gives_a_pose_not_an_error():
    """Four correspondences in single precision whose Gauss-Newton system is singular (found by the fitter's
    10,000-problem robustness run): a finite rotation, no exception."""
    u = [[334.0932312011719, 238.60671997070312], [330.93682861328125, 228.02276611328125],
         [330.6607666015625, 233.20065307617188], [388.038330078125, 220.79232788085938]]
    X = [[20.532470703125, 15.004242897033691, -7.180733680725098],
         [24.609500885009766, 38.530418395996094, -16.42196273803711],
         [4.034112453460693, -0.0703769326210022, -14.310694694519043],
         [-25.37203598022461, -5.127969264984131, 43.49702072143555]]
    K = torch.tensor([[572.4, 0.0, 320.0], [0.0, 573.6, 240.0], [0.0, 0.0, 1.0]])[None]
    out = solve_epnp(torch.tensor([u]), torch.tensor([X]), K)
    assert torch.isfinite(out.R_m2c).all() and torch.isfinite(out.t_m2c).all()
    assert torch.allclose(out.R_m2c[0] @ out.R_m2c[0].T, torch.eye(3), atol=1e-4)


def test_epnp_shape_errors():
    with pytest.raises(ValueError, match="points_3d"):
        solve_epnp(torch.zeros(2, 5, 2), torch.zeros(2, 6, 3), torch.eye(3).expand(2, 3, 3))
