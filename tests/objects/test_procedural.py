"""The procedural set's symmetry annotations are right: every listed transformation maps the surface (and its
colours) onto itself, and rotations that are not symmetries do not."""

import numpy as np
import pytest
import trimesh
from scipy.spatial import cKDTree

from epos_lightning.objects.procedural import PROCEDURAL_NAMES, procedural_objects

MODELS = {m.name: m for m in procedural_objects()}


def _surface_deviation(model, R, t, tree, colors, samples):
    moved = samples[0] @ R.T + t
    dist, idx = tree.query(moved)
    color_err = np.abs(colors[idx].astype(int) - samples[1].astype(int)).max()
    return dist.max(), color_err


def _dense(model, n=150_000):
    pts, face = trimesh.sample.sample_surface(model.mesh, n, seed=0)
    cols = model.mesh.visual.vertex_colors[model.mesh.faces[face, 0], :3]
    return pts, cols


@pytest.mark.parametrize("name", PROCEDURAL_NAMES)
def test_symmetries_hold(name):
    model = MODELS[name]
    pts, cols = _dense(model)
    tree = cKDTree(pts)
    R, t = model.symmetry_transformations()
    check = np.unique(np.linspace(0, len(R) - 1, 12).astype(int))
    rng = np.random.default_rng(0)
    probe = rng.choice(len(pts), 4000, replace=False)
    for s in check:
        dist, cerr = _surface_deviation(model, R[s], t[s], tree, cols, (pts[probe], cols[probe]))
        assert dist < 0.02 * model.diameter, f"{name}: symmetry {s} moves the surface by {dist:.2f} mm"
        assert cerr == 0, f"{name}: symmetry {s} changes colours"


@pytest.mark.parametrize("name, axis, deg", [("lbracket", [0, 0, 1], 180), ("box", [0, 0, 1], 90),
                                             ("plus", [1, 0, 0], 180), ("mug", [0, 0, 1], 90),
                                             ("cube", [0, 0, 1], 90), ("cylinder", [1, 0, 0], 90)])
def test_non_symmetries_fail(name, axis, deg):
    model = MODELS[name]
    pts, cols = _dense(model, 60_000)
    tree = cKDTree(pts)
    R = trimesh.transformations.rotation_matrix(np.radians(deg), axis)[:3, :3]
    dist, idx = tree.query(pts[::20] @ R.T)
    color_changed = (cols[idx] != cols[::20]).any(axis=1).mean()
    assert dist.max() > 0.05 * model.diameter or color_changed > 0.05


def test_set_properties():
    assert len(MODELS) >= 6
    kinds = {name: (bool(m.symmetries_discrete), bool(m.symmetries_continuous)) for name, m in MODELS.items()}
    assert kinds["lbracket"] == (False, False) and kinds["box"] == (True, False)
    assert kinds["cylinder"] == (True, True) and kinds["bowl"] == (False, True) and kinds["mug"] == (False, False)
    for m in MODELS.values():
        assert 50 < m.diameter < 200  # millimetres
        assert np.allclose(m.mesh.bounds[0], -m.mesh.bounds[1])  # centred on the bounding box
        assert len(m.mesh.vertices) >= 256
    n_colours = {name: len(np.unique(m.mesh.visual.vertex_colors[:, :3], axis=0)) for name, m in MODELS.items()}
    assert n_colours["box"] == 1 and n_colours["cube"] == 6 and n_colours["mug"] == 2
