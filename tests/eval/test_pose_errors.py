"""BOP19 pose errors on analytic cases and against a brute-force numpy oracle written from the definitions."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from epos_lightning.eval.pose_errors import (
    VSD_TAUS,
    depth_to_distance,
    mspd,
    mssd,
    spheres_overlap,
    visibility_mask,
    vsd_from_distances,
    vsd_image,
)
from epos_lightning.objects.model import ObjectModel, symmetry_transformations
from epos_lightning.objects.procedural import procedural_objects

K_NP = np.array([[500.0, 0.0, 159.5], [0.0, 520.0, 119.5], [0.0, 0.0, 1.0]])


def _rot(axis, deg):
    a = np.asarray(axis, dtype=np.float64)
    a = a / np.linalg.norm(a)
    th = math.radians(deg)
    Kx = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + math.sin(th) * Kx + (1 - math.cos(th)) * Kx @ Kx


@pytest.fixture(scope="module")
def objects() -> dict[str, ObjectModel]:
    return {m.name: m for m in procedural_objects(["box", "cylinder", "lbracket"])}


def _syms(model, dtype=torch.float64):
    R, t = symmetry_transformations(model.info())
    return torch.as_tensor(R, dtype=dtype), torch.as_tensor(t, dtype=dtype)


def _t(x, dtype=torch.float64):
    return torch.as_tensor(np.asarray(x), dtype=dtype)


def _known_symmetries(name: str) -> list[np.ndarray]:
    """The symmetry rotations of three procedural objects written down from their shapes, not from the package:
    the L-bracket has none, the box (distinct sides, centred, axis-aligned) the three flips about its axes, the
    cylinder (axis z through the origin) every rotation about z, sampled as BOP does (ceil(pi / 0.01) = 315 steps),
    each also composed with the flip about x."""
    if name == "lbracket":
        return [np.eye(3)]
    if name == "box":
        return [np.eye(3), np.diag([1.0, -1.0, -1.0]), np.diag([-1.0, 1.0, -1.0]), np.diag([-1.0, -1.0, 1.0])]
    about_z = [_rot([0, 0, 1], 360.0 * k / 315) for k in range(315)]
    return about_z + [R @ np.diag([1.0, -1.0, -1.0]) for R in about_z]


def _oracle(model, R_e, t_e, R_g, t_g, K=None):
    """MSSD (K None) or MSPD straight from the definition: loops over the hand-written symmetries, all vertices."""
    X = model.vertices
    best = np.inf
    pe = X @ R_e.T + t_e
    for R_s in _known_symmetries(model.name):
        pg = (X @ R_s.T) @ R_g.T + t_g
        if K is None:
            e = np.linalg.norm(pe - pg, axis=1).max()
        else:
            qe = pe @ K.T
            qg = pg @ K.T
            e = np.linalg.norm(qe[:, :2] / qe[:, 2:] - qg[:, :2] / qg[:, 2:], axis=1).max()
        best = min(best, e)
    return best


def test_mssd_of_pure_translation_is_the_offset(objects, dtype):
    R = _rot([0.3, -0.5, 0.8], 40.0)
    t = np.array([20.0, -10.0, 800.0])
    for name in ("box", "lbracket"):
        m = objects[name]
        sR, st = _syms(m, dtype)
        offsets = np.array([[3.0, 0, 0], [0, -7.5, 0], [4.0, 4.0, -2.0], [0, 0, 0]])
        n = len(offsets)
        out = mssd(_t(np.repeat(R[None], n, 0), dtype), _t(t + offsets, dtype), _t(np.repeat(R[None], n, 0), dtype),
                   _t(np.repeat(t[None], n, 0), dtype), _t(m.vertices, dtype), sR, st, diameter=m.diameter)
        assert out.dtype == dtype
        tol = 1e-9 if dtype == torch.float64 else 1e-3
        np.testing.assert_allclose(out.numpy(), np.linalg.norm(offsets, axis=1), atol=tol)


def test_mssd_is_inf_beyond_the_diameter(objects):
    m = objects["lbracket"]
    R = np.eye(3)[None].repeat(2, 0)
    t_gt = np.array([[0.0, 0, 700], [0.0, 0, 700]])
    t_est = t_gt + np.array([[m.diameter, 0, 0], [m.diameter - 1e-6, 0, 0]])
    sR, st = _syms(m)
    out = mssd(_t(R), _t(t_est), _t(R), _t(t_gt), _t(m.vertices), sR, st, diameter=m.diameter).numpy()
    assert out[0] == np.inf
    assert out[1] == pytest.approx(m.diameter - 1e-6, abs=1e-6)


def test_mspd_of_a_known_shift(objects):
    """A box seen face-on (R = I), moved sideways by dx: the nearest face (z = t_z - 20 mm) moves fx * dx / z px."""
    m = objects["box"]  # 80 x 60 x 40 mm
    t = np.array([0.0, 0.0, 600.0])
    R = np.eye(3)[None]
    for dx, dy in ((6.0, 0.0), (0.0, -4.0)):
        expected = math.hypot(K_NP[0, 0] * dx, K_NP[1, 1] * dy) / (600.0 - 20.0)
        for sR, st in (_syms(m), (torch.eye(3)[None].double(), torch.zeros(1, 3).double())):
            out = mspd(_t(R), _t(t + [dx, dy, 0.0])[None], _t(R), _t(t)[None], _t(K_NP), _t(m.vertices), sR, st)
            assert out.item() == pytest.approx(expected, rel=1e-12)


@pytest.mark.parametrize("name", ["box", "cylinder"])
def test_symmetric_poses_give_zero_error(objects, name):
    m = objects[name]
    sR, st = _syms(m)
    R_gt = _rot([0.2, 0.9, -0.3], 70.0)
    t_gt = np.array([-30.0, 25.0, 900.0])
    if name == "box":
        flips = [s.reshape(4, 4)[:3, :3] for s in m.symmetries_discrete]
    else:  # the cylinder's axis (z) at a step of the 315-step discretisation, and upside down
        flips = [_rot([0, 0, 1], 360.0 * 37 / 315), _rot([1, 0, 0], 180.0)]
    R_est = np.stack([R_gt @ f for f in flips])
    n = len(flips)
    args = (_t(R_est), _t(np.repeat(t_gt[None], n, 0)), _t(np.repeat(R_gt[None], n, 0)),
            _t(np.repeat(t_gt[None], n, 0)))
    np.testing.assert_allclose(mssd(*args, _t(m.vertices), sR, st, diameter=m.diameter).numpy(), 0.0, atol=1e-9)
    np.testing.assert_allclose(mspd(*args[:4], _t(K_NP), _t(m.vertices), sR, st).numpy(), 0.0, atol=1e-9)
    # Between two discretisation steps the error is at most about 0.01 x diameter (BOP's design).
    if name == "cylinder":
        R_half = (R_gt @ _rot([0, 0, 1], 360.0 * 37.5 / 315))[None]
        e = mssd(_t(R_half), _t(t_gt[None]), _t(R_gt[None]), _t(t_gt[None]), _t(m.vertices), sR, st).item()
        assert 0 < e <= 0.01 * m.diameter


def test_mssd_mspd_match_a_brute_force_oracle(objects):
    """Random poses near and far from the GT, objects with 1, 4 and 630 symmetries (MSPD's pruning, MSSD's hull)."""
    from epos_lightning.objects.model import hull_vertices as _hull_vertices

    rng = np.random.default_rng(3)
    for name in ("lbracket", "box", "cylinder"):
        m = objects[name]
        sR, st = _syms(m)
        R_gt = _rot(rng.normal(size=3), 50.0)
        t_gt = np.array([10.0, -20.0, 700.0])
        R_est = np.stack([R_gt @ _rot(rng.normal(size=3), a) for a in (2.0, 15.0, 90.0)])
        t_est = t_gt + rng.normal(scale=10.0, size=(3, 3))
        R_g = np.repeat(R_gt[None], 3, 0)
        t_g = np.repeat(t_gt[None], 3, 0)
        got_mssd = mssd(_t(R_est), _t(t_est), _t(R_g), _t(t_g), _t(_hull_vertices(m.vertices)), sR, st).numpy()
        got_mspd = mspd(_t(R_est), _t(t_est), _t(R_g), _t(t_g), _t(K_NP), _t(m.vertices), sR, st).numpy()
        for i in range(3):
            assert got_mssd[i] == pytest.approx(_oracle(m, R_est[i], t_est[i], R_gt, t_gt), rel=1e-9)
            assert got_mspd[i] == pytest.approx(_oracle(m, R_est[i], t_est[i], R_gt, t_gt, K_NP), rel=1e-9)


def test_bad_shapes_name_the_argument(objects):
    m = objects["box"]
    sR, st = _syms(m)
    R = torch.eye(3, dtype=torch.float64)[None]
    t = torch.tensor([[0.0, 0, 500]], dtype=torch.float64)
    with pytest.raises(ValueError, match="t_gt"):
        mssd(R, t, R, t[:, :2], _t(m.vertices), sR, st)
    with pytest.raises(ValueError, match="K"):
        mspd(R, t, R, t, torch.eye(3, dtype=torch.float64) * 0, _t(m.vertices), sR, st)
    with pytest.raises(ValueError, match="sym_t"):
        mssd(R, t, R, t, _t(m.vertices), sR, st[:1])


# ------------------------------------------------------------------------------------------------------- VSD


def test_distance_map_uses_integer_pixel_coordinates():
    depth = np.full((240, 320), 1000.0, dtype=np.float32)
    dist = depth_to_distance(depth, K_NP)
    assert dist[119, 159] == pytest.approx(1000.0 * math.sqrt((0.5 / 500) ** 2 + (0.5 / 520) ** 2 + 1))
    assert dist[0, 0] == pytest.approx(1000.0 * math.sqrt((159.5 / 500) ** 2 + (119.5 / 520) ** 2 + 1))
    assert (depth_to_distance(np.zeros((4, 5)), K_NP) == 0).all()


def test_visibility_mask_bop19_rules():
    d_test = np.array([[1000.0, 1000.0, 0.0, 1000.0]])
    d_model = np.array([[1015.0, 1015.5, 1200.0, 0.0]])
    # within delta: visible; beyond: occluded; missing test depth: visible; no model: never.
    assert visibility_mask(d_test, d_model, 15.0).tolist() == [[True, False, True, False]]


def _block(h, w, rows, cols, value):
    a = np.zeros((h, w))
    a[rows, cols] = value
    return a


def test_vsd_analytic_depth_offset_and_step_cost():
    """Same silhouette, estimate d mm farther: error 1 where d >= tau * diameter, else 0."""
    diameter = 100.0
    gt = _block(20, 20, slice(5, 15), slice(5, 15), 1000.0)
    for d in (0.0, 7.0, 12.0, 30.0):
        est = np.where(gt > 0, gt + d, 0.0)
        e = vsd_from_distances(est, gt, gt, diameter)
        np.testing.assert_array_equal(e, [1.0 if d >= tau * diameter else 0.0 for tau in VSD_TAUS])
    # exactly at tau * diameter the step cost counts (>=), as the toolkit's
    est = np.where(gt > 0, gt + 10.0, 0.0)
    assert vsd_from_distances(est, gt, gt, diameter, taus=(0.1,))[0] == 1.0


def test_vsd_analytic_partial_overlap_occlusion_and_missing_depth():
    diameter = 100.0
    gt = _block(20, 30, slice(5, 15), slice(5, 15), 1000.0)  # 10 x 10
    est = _block(20, 30, slice(5, 15), slice(8, 18), 1000.0)  # shifted by 3 columns
    # test depth: the GT alone; est pixels outside the GT see background (0 depth = missing -> visible)
    e = vsd_from_distances(est, gt, gt, diameter)
    np.testing.assert_allclose(e, (130 - 70) / 130)  # union 130, intersection 70
    # an occluder 100 mm in front of the left 5 columns of the GT: those pixels are visible for neither
    test = gt.copy()
    test[5:15, 5:10] = 900.0
    e = vsd_from_distances(est, gt, test, diameter)
    # visib_gt: cols 10..14 (50 px); visib_est: cols 10..17 (80) -> union 80, inter 50
    np.testing.assert_allclose(e, (80 - 50) / 80)
    # no test depth at all: every rendered pixel is visible
    e = vsd_from_distances(est, gt, np.zeros_like(gt), diameter)
    np.testing.assert_allclose(e, (130 - 70) / 130)
    # empty union: error 1
    np.testing.assert_array_equal(vsd_from_distances(np.zeros_like(gt), np.zeros_like(gt), gt, diameter), 1.0)


def test_vsd_estimate_mask_includes_visible_gt_pixels():
    """Estimate 20 mm behind the GT (more than delta): its own test fails, but visib_gt and d_est > 0 keep it."""
    gt = _block(10, 10, slice(2, 8), slice(2, 8), 1000.0)
    est = np.where(gt > 0, gt + 20.0, 0.0)
    e = vsd_from_distances(est, gt, gt, 100.0, taus=(0.1, 0.3))
    np.testing.assert_array_equal(e, [1.0, 0.0])


def test_spheres_overlap():
    assert spheres_overlap(50.0, [0, 0, 1000], [90, 0, 1000])
    assert not spheres_overlap(50.0, [0, 0, 1000], [100, 0, 1000])
    assert not spheres_overlap(50.0, [0, 0, 0], [0, 0, 1000])


@pytest.mark.render
def test_vsd_rendered_gt_is_zero_and_far_is_one(objects):
    from epos_lightning.render.renderer import Instance, Renderer

    m = objects["lbracket"]
    renderer = Renderer([m.mesh])
    try:
        R = _rot([1.0, 0.4, 0.2], 35.0)
        t = np.array([10.0, -5.0, 600.0])
        depth = renderer.render(K_NP, [Instance(0, R, t)], 320, 240).depth_mm
        est_R = np.stack([R, R, R])
        est_t = np.stack([t, t + [500.0, 0, 0], t + [0.0, 0, -700.0]])  # GT, far aside, behind the camera
        e = vsd_image(renderer, 0, m.diameter, est_R, est_t, R[None], t[None], depth, K_NP)
        assert e.shape == (3, 1, len(VSD_TAUS))
        np.testing.assert_array_equal(e[0, 0], 0.0)
        np.testing.assert_array_equal(e[1:, 0], 1.0)
        # 6 mm towards the camera: dists ~6 mm, above tau * diameter = 4.7 mm only for the first tau
        e = vsd_image(renderer, 0, m.diameter, R[None], (t + [0, 0, -6.0])[None], R[None], t[None], depth, K_NP)
        assert e[0, 0, 0] > 0.5 and (e[0, 0, 1:] < 0.1).all()
    finally:
        renderer.delete()


def test_mssd_mspd_on_device_match_cpu(objects, device):
    if device.type == "cpu":
        pytest.skip("compares a GPU with the CPU; no GPU here")
    m = objects["cylinder"]
    rng = np.random.default_rng(5)
    R_gt = np.stack([_rot(rng.normal(size=3), 30.0) for _ in range(4)])
    R_est = np.stack([r @ _rot(rng.normal(size=3), 10.0) for r in R_gt])
    t_gt = np.array([[0.0, 0, 800]] * 4)
    t_est = t_gt + rng.normal(scale=5.0, size=(4, 3))
    sR, st = _syms(m)

    from epos_lightning.objects.model import hull_vertices as _hull_vertices

    def run(dev):
        a = [_t(x).to(dev) for x in (R_est, t_est, R_gt, t_gt)]
        pts, sr, s_t = _t(m.vertices).to(dev), sR.to(dev), st.to(dev)
        hull = _t(_hull_vertices(m.vertices)).to(dev)
        return (mssd(*a, hull, sr, s_t).cpu().numpy(), mspd(*a, _t(K_NP).to(dev), pts, sr, s_t).cpu().numpy())

    for got, ref in zip(run(device), run(torch.device("cpu"))):
        np.testing.assert_allclose(got, ref, rtol=1e-9)
