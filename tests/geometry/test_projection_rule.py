"""Every reprojection in the package follows one rule: for points in front of the camera, the pinhole projection
``K (R x + t)`` with integer pixels at pixel centres (OpenCV's and the BOP toolkit's), +inf for points on or behind
the camera where an error is computed. The general API (kornia-based ``geometry.camera``), the LM's and the
fitter's component-major kernels, MSPD's folded projection and the network diagnostics' symmetric error are checked
against ``cv2.projectPoints``; the kernels that take a full K also against the toolkit's ``K @ X`` with skew, which
every entry point of the pipeline refuses (pyrender, kornia and OpenCV have no skew term)."""

import cv2
import numpy as np
import pytest
import torch

from epos_lightning.bop.io import read_camera, read_scene_camera
from epos_lightning.eval.pose_errors import _project_folded
from epos_lightning.fitting.kernels import squared_errors
from epos_lightning.geometry.camera import project_points, scale_intrinsics_to_stride, transform_points
from epos_lightning.geometry.lm import reprojection_errors
from epos_lightning.geometry.rotations import random_rotation
from epos_lightning.inference.diagnostics import symmetric_reprojection_error_px

K0 = np.array([[612.0, 0, 318.2], [0, 605.0, 241.7], [0, 0, 1]])
K_SKEW = np.array([[612.0, 3.5, 318.2], [0, 605.0, 241.7], [0, 0, 1]])


def _case(K, opencv: bool):
    rng = np.random.default_rng(3)
    H, N = 5, 300
    R = np.stack([random_rotation(rng) for _ in range(H)])
    t = np.concatenate([rng.uniform(-50, 50, (H, 2)), rng.uniform(300, 500, (H, 1))], 1)
    X = rng.uniform(-600, 600, (N, 3))  # up to 600 mm from the centre: some points behind the camera
    u = rng.uniform(0, 1, (N, 2)) * [640.0, 480.0]
    cam = X @ R.transpose(0, 2, 1) + t[:, None]  # (H, N, 3)
    front = cam[..., 2] > 0
    assert 0.05 < (~front).mean() < 0.5  # both sides are exercised
    if opencv:
        uv = np.stack([cv2.projectPoints(X, cv2.Rodrigues(R[h])[0], t[h], K, None)[0].reshape(-1, 2)
                       for h in range(H)])
    else:  # the BOP toolkit's misc.project_pts: the whole K, then the divide
        h = cam @ K.T
        uv = h[..., :2] / h[..., 2:]
    expect = np.where(front, ((uv - u) ** 2).sum(-1), np.inf)
    return [torch.as_tensor(a) for a in (R, t, X, u, K)] + [expect, front]


@pytest.fixture(scope="module", params=["opencv", "skew"])
def case(request):
    return _case(K0, True) if request.param == "opencv" else _case(K_SKEW, False)


def _check(e2, expect, front, rtol=1e-9):
    e2 = np.asarray(e2, dtype=np.float64)
    assert np.array_equal(np.isinf(e2), ~front)
    np.testing.assert_allclose(e2[front], expect[front], rtol=rtol, atol=1e-6)


def test_camera_projection_matches_opencv():
    R, t, X, u, K, expect, front = _case(K0, True)
    uv = project_points(transform_points(R, t, X.expand(len(R), -1, -1)), K.expand(len(R), 3, 3))
    e2 = ((uv - u) ** 2).sum(-1).numpy()
    np.testing.assert_allclose(e2[front], expect[front], rtol=1e-9, atol=1e-6)


def test_lm_reprojection_errors_follow_the_rule(case):
    R, t, X, u, K, expect, front = case
    H = len(R)
    _check(reprojection_errors(R, t, u.expand(H, -1, -1), X.expand(H, -1, -1), K.expand(H, 3, 3)), expect, front)


def test_fitter_kernel_follows_the_rule(case):
    R, t, X, u, K, expect, front = case
    _check(squared_errors(R[None], t[None], u[None], X[None], K[None])[0], expect, front)
    loose = squared_errors(R[None], t[None], u[None], X[None], K[None], mask_behind=False)[0].numpy()
    assert (loose[~front] > 1e6).all()  # unmasked, a point behind the camera still lands far outside the image


def test_mspd_projection_follows_the_rule(case):
    R, t, X, u, K, expect, front = case
    uv = _project_folded(K @ R, (K @ t[..., None])[..., 0], X)
    e2 = ((uv - u) ** 2).sum(-1).numpy()
    np.testing.assert_allclose(e2[front], expect[front], rtol=1e-9, atol=1e-6)  # MSPD projects all points (BOP)


def test_diagnostics_symmetric_error_follows_the_rule():
    R, t, X, u, K, expect, front = _case(K0, True)
    H, N = len(R), len(X)
    f64 = torch.float64
    err = symmetric_reprojection_error_px(u.repeat(H, 1), X.repeat(H, 1), R.repeat_interleave(N, 0),
                                          t.repeat_interleave(N, 0), K.expand(H * N, 3, 3),
                                          torch.eye(3, dtype=f64)[None], torch.zeros(1, 3, dtype=f64))
    _check(err.view(H, N) ** 2, expect, front, rtol=1e-7)


def test_skew_is_refused_where_intrinsics_enter(tmp_path):
    with pytest.raises(ValueError, match=r"K: expected no skew"):
        scale_intrinsics_to_stride(torch.as_tensor(K_SKEW), 4)
    with pytest.raises(ValueError, match=r"K: expected no skew"):
        symmetric_reprojection_error_px(torch.zeros(1, 2), torch.zeros(1, 3), torch.eye(3)[None], torch.ones(1, 3),
                                        torch.as_tensor(K_SKEW, dtype=torch.float32)[None], torch.eye(3)[None],
                                        torch.zeros(1, 3))
    (tmp_path / "scene_camera.json").write_text('{"0": {"cam_K": [600, 2, 320, 0, 600, 240, 0, 0, 1]}}')
    with pytest.raises(ValueError, match=r"scene_camera.json: image 0: field 'cam_K': expected no skew"):
        read_scene_camera(tmp_path / "scene_camera.json")
    (tmp_path / "camera.json").write_text('{"fx": 600, "fy": 600, "cx": 320, "cy": 240, "width": 640, "height": 480}')
    assert read_camera(tmp_path / "camera.json")["K"][0, 1] == 0  # BOP's camera.json cannot carry a skew
