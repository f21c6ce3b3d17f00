import cv2
import numpy as np
import pytest
import torch
from pnp_helpers import K_VGA, project, random_pose

from epos_lightning.geometry.lm import refine_pose_lm, reprojection_errors


def _batch(n_prob, n_pts, seed):
    rng = np.random.default_rng(seed)
    U, X, poses = [], [], []
    for _ in range(n_prob):
        R, t = random_pose(rng)
        Xw = rng.uniform(-50, 50, size=(n_pts, 3))
        U.append(project(R, t, Xw) + rng.normal(size=(n_pts, 2)))
        X.append(Xw)
        poses.append((R, t))
    return np.array(U), np.array(X), poses


def test_lm_matches_opencv_refine(device, dtype):
    U, X, poses = _batch(20, 50, seed=7)
    rng = np.random.default_rng(8)
    R0, t0 = [], []
    for R, t in poses:
        dR, _ = cv2.Rodrigues(rng.normal(size=3) * 0.03)
        R0.append(dR @ R)
        t0.append(t + rng.normal(size=3) * 5)
    R0, t0 = np.array(R0), np.array(t0)
    kw = dict(dtype=dtype, device=device)
    out = refine_pose_lm(torch.tensor(R0, **kw), torch.tensor(t0, **kw), torch.tensor(U, **kw), torch.tensor(X, **kw),
                         torch.tensor(K_VGA, **kw).expand(20, 3, 3), iterations=15)
    for i in range(20):
        rvec, _ = cv2.Rodrigues(R0[i])
        rvec, tvec = cv2.solvePnPRefineLM(X[i], U[i], K_VGA, None, rvec, t0[i].reshape(3, 1).copy())
        R_cv, _ = cv2.Rodrigues(rvec)
        tol_R, tol_t = (1e-6, 1e-3) if dtype == torch.float64 else (1e-4, 0.1)
        np.testing.assert_allclose(out.R_m2c[i].cpu().double().numpy(), R_cv, atol=tol_R)
        np.testing.assert_allclose(out.t_m2c[i].cpu().double().numpy(), tvec.ravel(), atol=tol_t)
        e_cv = np.sum((project(R_cv, tvec.ravel(), X[i]) - U[i]) ** 2)
        assert out.cost[i].item() <= e_cv * (1 + 1e-3) + 1e-3


def test_lm_weights_and_huber_ignore_outliers(dtype):
    """From a perturbed start (rotation and translation), the masked LM equals OpenCV's LM on the inliers alone;
    the Huber LM, which sees the 12 outliers (40 px off), lands close to it."""
    U, X, poses = _batch(4, 60, seed=9)
    U[:, :12] += 40.0
    w = np.ones(U.shape[:2])
    w[:, :12] = 0
    rng = np.random.default_rng(10)
    R0 = np.array([cv2.Rodrigues(rng.normal(size=3) * 0.03)[0] @ R for R, _ in poses])
    t0 = np.array([t + rng.normal(size=3) * 5 for _, t in poses])
    kw = dict(dtype=dtype)
    args = (torch.tensor(R0, **kw), torch.tensor(t0, **kw), torch.tensor(U, **kw), torch.tensor(X, **kw),
            torch.tensor(K_VGA, **kw).expand(4, 3, 3))
    masked = refine_pose_lm(*args, weights=torch.tensor(w, **kw), iterations=15)
    huber = refine_pose_lm(*args, huber_px=2.0, iterations=20)
    tol_R, tol_t = (1e-6, 1e-3) if dtype == torch.float64 else (1e-4, 0.1)
    for i in range(4):
        rvec, tvec = cv2.solvePnPRefineLM(X[i, 12:], U[i, 12:], K_VGA, None, cv2.Rodrigues(R0[i])[0],
                                          t0[i].reshape(3, 1).copy())
        R_cv, t_cv = cv2.Rodrigues(rvec)[0], tvec.ravel()
        np.testing.assert_allclose(masked.R_m2c[i].double().numpy(), R_cv, atol=tol_R)
        np.testing.assert_allclose(masked.t_m2c[i].double().numpy(), t_cv, atol=tol_t)
        assert np.abs(huber.R_m2c[i].double().numpy() - R_cv).max() < 0.03  # the outliers still pull a little
        assert np.linalg.norm(huber.t_m2c[i].double().numpy() - t_cv) < 0.02 * np.linalg.norm(t_cv)


def test_reprojection_errors_hand_case():
    K = torch.tensor(K_VGA)
    R, t = torch.eye(3), torch.tensor([0.0, 0.0, 1000.0])
    X = torch.tensor([[0.0, 0.0, 0.0], [10.0, 0.0, 0.0], [0.0, 0.0, -2000.0]])
    u = torch.tensor([[320.0, 240.0], [320.0 + 5.724, 243.0], [0.0, 0.0]])
    e2 = reprojection_errors(R.double(), t.double(), u, X.double(), K)
    assert e2[0] == pytest.approx(0.0, abs=1e-9)
    assert e2[1] == pytest.approx(9.0, abs=1e-6)
    assert e2[2] == float("inf")  # behind the camera


def test_rodrigues_matches_kornia(dtype):
    from kornia.geometry.conversions import axis_angle_to_rotation_matrix

    from epos_lightning.geometry.lm import rodrigues

    w = torch.randn(50, 3, dtype=dtype, generator=torch.Generator().manual_seed(0))
    w[:5] *= 1e-8  # near zero
    torch.testing.assert_close(rodrigues(w), axis_angle_to_rotation_matrix(w), atol=1e-5, rtol=1e-5)


def test_lm_poses_stop_on_their_own():
    """Poses that converge early leave the batch: each result equals the pose refined alone."""
    U, X, poses = _batch(6, 40, seed=11)
    kw = dict(dtype=torch.float64)
    R0 = torch.tensor(np.array([p[0] for p in poses]), **kw)
    t0 = torch.tensor(np.array([p[1] for p in poses]), **kw)
    t0[:3] += torch.tensor([20.0, -10.0, 80.0], **kw)  # far: these need more iterations than the others
    K = torch.tensor(K_VGA, **kw).expand(6, 3, 3)
    Ut, Xt = torch.tensor(U, **kw), torch.tensor(X, **kw)
    batch = refine_pose_lm(R0, t0, Ut, Xt, K, iterations=30)
    for i in range(6):
        alone = refine_pose_lm(R0[i:i + 1], t0[i:i + 1], Ut[i:i + 1], Xt[i:i + 1], K[i:i + 1], iterations=30)
        torch.testing.assert_close(batch.R_m2c[i], alone.R_m2c[0], atol=1e-7, rtol=0)
        torch.testing.assert_close(batch.t_m2c[i], alone.t_m2c[0], atol=1e-4, rtol=0)
        rvec, _ = cv2.Rodrigues(R0[i].numpy())
        rvec, tvec = cv2.solvePnPRefineLM(X[i], U[i], K_VGA, None, rvec, t0[i].numpy().reshape(3, 1).copy())
        np.testing.assert_allclose(batch.t_m2c[i].numpy(), tvec.ravel(), atol=1e-3)


def test_lm_reselect_finds_the_inliers():
    """With inlier re-selection from a start pose, LM ends where OpenCV's LM on the true inliers alone ends."""
    U, X, poses = _batch(4, 80, seed=12)
    rng = np.random.default_rng(13)
    outlier = rng.random(U.shape[:2]) < 0.4
    U = np.where(outlier[..., None], U + rng.uniform(15, 60, size=U.shape) * rng.choice([-1, 1], size=U.shape), U)
    kw = dict(dtype=torch.float64)
    R0 = torch.tensor(np.array([p[0] for p in poses]), **kw)
    t0 = torch.tensor(np.array([p[1] for p in poses]), **kw) + torch.tensor([2.0, -2.0, 10.0], **kw)
    K = torch.tensor(K_VGA, **kw).expand(4, 3, 3)
    Ut, Xt = torch.tensor(U, **kw), torch.tensor(X, **kw)
    calls = []

    def inliers(e2, rows):
        calls.append(rows.clone())
        return (e2 < 8.0 ** 2).to(e2.dtype)

    out = refine_pose_lm(R0, t0, Ut, Xt, K, iterations=30, reselect=inliers)
    assert len(calls) >= 2 and calls[0].tolist() == [0, 1, 2, 3]
    for i in range(4):
        keep = ~outlier[i]
        rvec, _ = cv2.Rodrigues(R0[i].numpy())
        rvec, tvec = cv2.solvePnPRefineLM(X[i][keep], U[i][keep], K_VGA, None, rvec, t0[i].numpy().reshape(3, 1).copy())
        np.testing.assert_allclose(out.R_m2c[i].numpy(), cv2.Rodrigues(rvec)[0], atol=1e-6)
        np.testing.assert_allclose(out.t_m2c[i].numpy(), tvec.ravel(), atol=1e-3)
