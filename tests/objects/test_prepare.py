"""``epos objects prepare``: units, re-centring, obj_id order, merged scenes, colours, symmetries, the fragment cache
that training reuses, and the refusals (no faces, holes, unreadable, empty folder, bad units), each naming the file.
Expected values are analytic (box diagonals, the hole area of an open prism) or come from the source meshes."""

import json
import math

import numpy as np
import pytest
import trimesh

from epos_lightning.bop.io import read_models_info
from epos_lightning.cli import main
from epos_lightning.objects import fragments as fragments_module
from epos_lightning.objects.model import load_models
from epos_lightning.objects.prepare import hole_fraction, models_dir_of, prepare_objects
from epos_lightning.objects.procedural import procedural_objects


def _run(*args) -> int:
    with pytest.raises(SystemExit) as e:
        main(["objects", "prepare", *map(str, args)])
    return e.value.code


def _meshes(folder):
    """A metre OBJ (L-bracket, off-centre), a centimetre STL (plain box), a mm PLY (six-coloured cube) and a GLB scene
    of two geometries (a box and a sphere beside it)."""
    folder.mkdir()
    lb, cube = procedural_objects(["lbracket", "cube"])
    m = lb.mesh.copy()
    m.apply_translation((10.0, -20.0, 30.0))
    m.apply_scale(0.001)
    m.export(folder / "b_bracket.obj")
    trimesh.creation.box(extents=(8.0, 6.0, 4.0)).export(folder / "c_box.stl")
    cube.mesh.export(folder / "a_cube.ply")
    box = trimesh.creation.box(extents=(40.0, 40.0, 40.0))
    ball = trimesh.creation.icosphere(subdivisions=3, radius=20.0)
    ball.apply_translation((60.0, 0.0, 0.0))
    trimesh.Scene([box, ball]).export(folder / "d_scene.glb")
    return lb, cube


@pytest.mark.filterwarnings("ignore:.*looks like it is in metres")
def test_prepare_writes_bop_models_in_mm(tmp_path, capsys):
    lb, cube = _meshes(tmp_path / "meshes")
    out = tmp_path / "objs"
    # Units are per call: the metre OBJ alone first.
    only_m = tmp_path / "m"
    only_m.mkdir()
    (only_m / "bracket.obj").write_bytes((tmp_path / "meshes" / "b_bracket.obj").read_bytes())
    assert _run(only_m, "--out", tmp_path / "objs_m", "--units", "m", "--num-fragments", "8") == 0
    text = capsys.readouterr().out
    assert "bracket.obj -> obj_id 1" in text
    # The bracket's own bounding-box centre was at (10, -20, 30) mm after the shift we applied.
    centre = (lb.mesh.bounds[0] + lb.mesh.bounds[1]) / 2 + np.array([10.0, -20.0, 30.0])
    assert f"moved by ({-centre[0]:+.3f}, {-centre[1]:+.3f}, {-centre[2]:+.3f}) mm" in text
    info = read_models_info(tmp_path / "objs_m" / "models" / "models_info.json")
    assert info[1]["diameter"] == pytest.approx(lb.diameter, rel=1e-6)
    assert [info[1][f"size_{a}"] for a in "xyz"] == pytest.approx([70.0, 50.0, 40.0], abs=1e-6)
    assert [info[1][f"min_{a}"] for a in "xyz"] == pytest.approx([-35.0, -25.0, -20.0], abs=1e-6)

    # Now all four files in mm.
    assert _run(tmp_path / "meshes", "--out", out, "--num-fragments", "8") == 0
    text = capsys.readouterr().out
    for i, name in enumerate(["a_cube.ply", "b_bracket.obj", "c_box.stl", "d_scene.glb"], start=1):
        assert f"{name} -> obj_id {i} (obj_{i:06d}.ply)" in text
    objects = json.loads((out / "objects.json").read_text())
    assert [objects[str(i)]["name"] for i in range(1, 5)] == ["a_cube", "b_bracket", "c_box", "d_scene"]
    assert objects["2"]["source"].endswith("b_bracket.obj") and objects["2"]["units"] == "mm"
    info = read_models_info(out / "models" / "models_info.json")
    assert info[1]["diameter"] == pytest.approx(50.0 * math.sqrt(3.0), rel=1e-6)
    assert info[2]["diameter"] == pytest.approx(lb.diameter / 1000.0, rel=1e-6)  # metres read as mm: tiny
    assert "warning: the object is 0.0949 mm across with --units mm (metres? use --units m)" in text
    assert info[3]["diameter"] == pytest.approx(math.sqrt(8.0**2 + 6.0**2 + 4.0**2), rel=1e-6)
    # The scene is one object: box and sphere together span 100 mm in x, centred.
    assert info[4]["size_x"] == pytest.approx(100.0, abs=0.01) and info[4]["min_x"] == pytest.approx(-50.0, abs=0.01)
    assert not any("symmetries_discrete" in r or "symmetries_continuous" in r for r in info.values())
    models = load_models(models_dir_of(out))
    colours = np.unique(np.asarray(models[0].mesh.visual.vertex_colors)[:, :3], axis=0)
    assert len(colours) == 6  # the cube's six face colours survived
    assert len(models[2].vertices) > 8  # the 8-vertex box was subdivided for the fragments
    assert np.abs(models[2].mesh.edges_unique_length).max() <= info[3]["diameter"] / 16 + 1e-9
    # Suggested symmetries were printed, not written: the plain box has its three flips, the coloured cube none.
    box_part = text.split("c_box.stl -> ")[1].split("d_scene.glb -> ")[0]
    assert box_part.count("discrete: 180.0 deg") == 3
    cube_part = text.split("a_cube.ply -> ")[1].split("b_bracket.obj -> ")[0]
    assert "none" in cube_part
    assert "--accept-symmetries" in text

    # The fragments are cached in OBJ_DIR, where the DataModule finds them without recomputing.
    from epos_lightning.data.datamodule import EposDataModule

    assert len(list((out / "fragments").glob("*.npz"))) == 4
    original = fragments_module.furthest_point_fragments
    fragments_module.furthest_point_fragments = lambda *a, **k: pytest.fail("fragments were recomputed")
    try:
        dm = EposDataModule(objects=str(out), num_fragments=8)
        assert dm.obj_ids == [1, 2, 3, 4] and dm.fragment_centers.shape == (4, 8, 3)
    finally:
        fragments_module.furthest_point_fragments = original

    # With --accept-symmetries they are written in the BOP format, and a rerun with fewer meshes drops stale files.
    (tmp_path / "meshes" / "d_scene.glb").unlink()
    assert _run(tmp_path / "meshes", "--out", out, "--num-fragments", "8", "--accept-symmetries") == 0
    info = read_models_info(out / "models" / "models_info.json")
    assert sorted(info) == [1, 2, 3] and not (out / "models" / "obj_000004.ply").exists()
    flips = sorted(tuple(np.diag(np.reshape(s, (4, 4)))) for s in info[3]["symmetries_discrete"])
    assert flips == [(-1.0, -1.0, 1.0, 1.0), (-1.0, 1.0, -1.0, 1.0), (1.0, -1.0, -1.0, 1.0)]
    assert "symmetries_discrete" not in info[1] and "symmetries_discrete" not in info[2]


def test_hole_fraction_of_an_open_prism_is_analytic():
    r, h, n = 30.0, 90.0, 64
    cyl = trimesh.creation.cylinder(radius=r, height=h, sections=n)
    side = np.abs(cyl.face_normals[:, 2]) < 0.5
    tube = trimesh.Trimesh(cyl.vertices, cyl.faces[side], process=False)
    # Two n-gon openings (area n/2 r^2 sin(2 pi / n) each) over the side area n * 2 r sin(pi / n) * h.
    assert hole_fraction(tube) == pytest.approx(r * math.cos(math.pi / n) / h, rel=1e-9)
    assert hole_fraction(cyl) == 0.0
    # The procedural mug's handle ends are open but hidden inside the wall: far below the 1 % limit.
    assert 0.0 < hole_fraction(procedural_objects(["mug"])[0].mesh) < 0.01


def test_refusals_name_the_file_and_the_reason(tmp_path, capsys):
    def refused(files: dict, *extra) -> str:
        folder = tmp_path / f"case{len(list(tmp_path.iterdir()))}"
        folder.mkdir()
        for name, write in files.items():
            write(folder / name)
        assert _run(folder, "--out", tmp_path / "never", *extra) != 0
        return capsys.readouterr().err

    cyl = trimesh.creation.cylinder(radius=30.0, height=90.0, sections=64)
    tube = trimesh.Trimesh(cyl.vertices, cyl.faces[np.abs(cyl.face_normals[:, 2]) < 0.5])
    good = trimesh.creation.box(extents=(50.0, 40.0, 30.0))
    err = refused({"tube.stl": tube.export, "good.stl": good.export})
    assert "tube.stl: the mesh is not closed" in err and "33.3 %" in err and "good.stl" not in err
    err = refused({"cloud.ply": trimesh.PointCloud(np.random.default_rng(0).random((50, 3))).export})
    assert "cloud.ply: the file has no faces" in err
    err = refused({"junk.obj": lambda p: p.write_bytes(b"\x00\x01 not a mesh at all \xff" * 10)})
    assert "junk.obj" in err
    sheet = trimesh.Trimesh([[0, 0, 0], [10, 0, 0], [0, 10, 0], [10, 10, 0]], [[0, 1, 2], [1, 3, 2]])
    err = refused({"sheet.ply": sheet.export})
    assert "sheet.ply: the mesh is flat" in err
    err = refused({"readme.txt": lambda p: p.write_text("hello")})
    assert "no mesh files" in err and "readme.txt" in err
    err = refused({})
    assert "the folder is empty" in err
    err = refused({"text.stl": lambda p: p.write_bytes(b"solid \xff\xfe not a mesh \x00\x01" * 8)})
    assert "text.stl: not a STL file that can be read" in err and "charset" not in err
    assert _run(tmp_path / "nowhere", "--out", tmp_path / "never") == 2
    assert "nowhere: mesh folder not found" in capsys.readouterr().err
    err = refused({"good.stl": good.export}, "--units", "inch")
    assert "--units" in err and "inch" in err
    err = refused({"good.stl": good.export}, "--num-fragments", "100000")
    assert "good.stl" in err and "fewer than --num-fragments 100000" in err
    assert not (tmp_path / "never").exists()  # nothing written when a file is refused
    with pytest.raises(ValueError, match="--symmetry-tolerance"):
        prepare_objects(tmp_path / "case0", tmp_path / "never", symmetry_tolerance=2.0)


def test_textures_become_vertex_colours(tmp_path):
    from PIL import Image

    folder = tmp_path / "tex"
    folder.mkdir()
    ball = trimesh.creation.uv_sphere(radius=30.0, count=[16, 16])
    # Texture: left half red, right half blue; u follows the longitude, so the sphere's two halves get the colours.
    texture = np.zeros((8, 8, 3), dtype=np.uint8)
    texture[:, :4] = (230, 20, 20)
    texture[:, 4:] = (20, 20, 230)
    lon = np.arctan2(ball.vertices[:, 1], ball.vertices[:, 0])
    uv = np.stack([np.where(lon >= 0, 0.25, 0.75), np.full(len(lon), 0.5)], axis=1)
    ball.visual = trimesh.visual.TextureVisuals(uv=uv, image=Image.fromarray(texture))
    ball.export(folder / "ball.glb")
    prepare_objects(folder, tmp_path / "out", num_fragments=8, log=lambda *_: None)
    (model,) = load_models(tmp_path / "out" / "models")
    colours = np.asarray(model.mesh.visual.vertex_colors)[:, :3].astype(int)
    red = (colours[:, 0] > 200) & (colours[:, 2] < 50)
    blue = (colours[:, 2] > 200) & (colours[:, 0] < 50)
    assert red.mean() > 0.3 and blue.mean() > 0.3
    y = model.vertices[:, 1]
    assert (y[red] >= -1e-6).mean() > 0.9 and (y[blue] <= 1e-6).mean() > 0.9
