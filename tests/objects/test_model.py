"""Object models: mesh loading and unit warnings, models_info round trip and validation, BOP symmetry sets."""

import json
import math
import warnings

import numpy as np
import pytest
import trimesh

from epos_lightning.bop.io import read_models_info, write_models_info
from epos_lightning.objects import (
    ObjectModel,
    load_mesh,
    load_models,
    save_models,
    symmetry_transformations,
)
from epos_lightning.objects.model import mesh_diameter


def test_symmetry_set_sizes_and_identity():
    flip = [1, 0, 0, 0, 0, -1, 0, 0, 0, 0, -1, 0, 0, 0, 0, 1]
    R, t = symmetry_transformations({"diameter": 1.0})
    assert R.shape == (1, 3, 3) and np.allclose(R[0], np.eye(3))
    R, t = symmetry_transformations({"symmetries_discrete": [flip] * 3})
    assert R.shape == (4, 3, 3)
    cont = {"symmetries_continuous": [{"axis": [0, 0, 1], "offset": [0, 0, 0]}]}
    R, t = symmetry_transformations(cont)
    assert R.shape == (315, 3, 3)  # ceil(pi / 0.01)
    assert np.allclose(R[0], np.eye(3))
    assert math.isclose(np.degrees(np.arccos(R[1, 0, 0])), 360 / 315, rel_tol=1e-9)
    R, t = symmetry_transformations({**cont, "symmetries_discrete": [flip]})
    assert R.shape == (630, 3, 3)
    assert np.allclose(np.einsum("sij,skj->sik", R, R), np.eye(3), atol=1e-12)


def test_continuous_symmetry_offset_keeps_axis_points_fixed():
    info = {"symmetries_continuous": [{"axis": [0, 1, 0], "offset": [10.0, 0.0, -5.0]}]}
    R, t = symmetry_transformations(info)
    p = np.array([10.0, 37.0, -5.0])  # on the axis
    assert np.allclose(np.einsum("sij,j->si", R, p) + t, p)


def test_models_info_round_trip(tmp_path):
    models = [ObjectModel(1, trimesh.creation.box(extents=(10, 20, 30)),
                          symmetries_discrete=[np.diag([1.0, -1, -1, 1])]),
              ObjectModel(2, trimesh.creation.cylinder(radius=5, height=8),
                          symmetries_continuous=[{"axis": [0, 0, 1], "offset": [0, 0, 0]}])]
    write_models_info(tmp_path / "models_info.json", {m.obj_id: m.info() for m in models})
    infos = read_models_info(tmp_path / "models_info.json")
    assert set(infos) == {1, 2}
    assert math.isclose(infos[1]["diameter"], math.sqrt(10**2 + 20**2 + 30**2))
    assert infos[1]["size_z"] == 30.0 and infos[1]["min_x"] == -5.0
    assert infos[1]["symmetries_discrete"][0] == [1.0, 0, 0, 0, 0, -1, 0, 0, 0, 0, -1, 0, 0, 0, 0, 1]
    assert infos[2]["symmetries_continuous"] == [{"axis": [0.0, 0.0, 1.0], "offset": [0.0, 0.0, 0.0]}]
    raw = json.loads((tmp_path / "models_info.json").read_text())
    assert list(raw) == ["1", "2"]


def test_save_and_load_models(tmp_path):
    box = trimesh.creation.box(extents=(40, 20, 10))
    save_models(tmp_path, [ObjectModel(7, box, symmetries_discrete=[np.diag([-1.0, -1, 1, 1])])])
    (m,) = load_models(tmp_path)
    assert m.obj_id == 7 and len(m.mesh.faces) == 12
    assert np.allclose(m.symmetry_transformations()[0][1], np.diag([-1.0, -1, 1]))
    with pytest.raises(ValueError, match="obj_id 3 is absent"):
        load_models(tmp_path, [3])


def test_diameter_is_exact():
    rng = np.random.default_rng(0)
    pts = rng.normal(size=(400, 3)) * [30, 10, 5]
    brute = max(np.linalg.norm(a - b) for a in pts for b in pts)
    assert math.isclose(mesh_diameter(pts), brute, rel_tol=1e-12)


def test_unit_warnings(tmp_path):
    small = trimesh.creation.box(extents=(0.05, 0.05, 0.05))  # metres
    small.export(tmp_path / "small.ply")
    with pytest.warns(UserWarning, match="metres"):
        load_mesh(tmp_path / "small.ply")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        m = load_mesh(tmp_path / "small.ply", units="m")
    assert np.allclose(m.extents, 50.0)
    huge = trimesh.creation.box(extents=(20000, 10, 10))
    huge.export(tmp_path / "huge.ply")
    with pytest.warns(UserWarning, match="over 10 m"):
        load_mesh(tmp_path / "huge.ply")


def test_bad_meshes_name_the_file(tmp_path):
    with pytest.raises(FileNotFoundError, match="nope.ply"):
        load_mesh(tmp_path / "nope.ply")
    (tmp_path / "junk.ply").write_bytes(b"ply\nformat ascii 1.0\nelement vertex 3\nbroken")
    with pytest.raises(ValueError, match="junk.ply"):
        load_mesh(tmp_path / "junk.ply")
    pts = trimesh.PointCloud(np.random.default_rng(0).normal(size=(10, 3)) * 50)
    pts.export(tmp_path / "cloud.ply")
    with pytest.raises(ValueError, match="cloud.ply.*(no faces|no mesh)"):
        load_mesh(tmp_path / "cloud.ply")
    with pytest.raises(ValueError, match="units"):
        load_mesh(tmp_path / "cloud.ply", units="inch")


@pytest.mark.parametrize("bad, match", [
    ("{not json", "malformed JSON"),
    ('{"1": {"min_x": 0}}', "obj_id 1: field 'diameter' is missing"),
    ('{"1": {"diameter": -3}}', "'diameter': expected a positive"),
    ('{"x": {"diameter": 3}}', "not an integer obj_id"),
    ('{"1": {"diameter": 3, "symmetries_discrete": [[1, 0, 0]]}}', "symmetries_discrete\\[0\\] must be 16"),
    ('{"1": {"diameter": 3, "symmetries_discrete": [[1,0,0,0, 0,1,0,0, 0,0,-1,0, 0,0,0,1]]}}', "not a proper"),
    ('{"1": {"diameter": 3, "symmetries_continuous": [{"axis": [0, 0, 1]}]}}', "needs 'axis' and 'offset'"),
    ('{"1": {"diameter": 3, "symmetries_continuous": [{"axis": [0, 0, 0], "offset": [0, 0, 0]}]}}', "zero"),
])
def test_bad_models_info(tmp_path, bad, match):
    p = tmp_path / "models_info.json"
    p.write_text(bad)
    with pytest.raises(ValueError, match=match) as e:
        read_models_info(p)
    assert "models_info.json" in str(e.value)
