"""BOP datasets: the writer's output round-trips through the reader, its GT maps agree with scene_gt by
re-projection, the real LM-O folder reads as it is, and malformed files raise errors naming file and field."""

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

from epos_lightning.bop import BopDataset, io
from epos_lightning.data.synthesize import write_bop_dataset
from epos_lightning.geometry.camera import output_pixel_centers, project_points, transform_points
from epos_lightning.objects import furthest_point_fragments
from epos_lightning.objects.procedural import procedural_objects
from epos_lightning.render import Instance, Renderer, render_gt_maps


@pytest.fixture(scope="module")
def written(tmp_path_factory):
    models = procedural_objects(["box", "cylinder", "mug", "cube"])
    root = write_bop_dataset(tmp_path_factory.mktemp("bop"), models, num_scenes=2, images_per_scene=2,
                             instances_per_image=(3, 4), width=320, height=240, distance_mm=(350, 700), seed=5)
    return models, root


@pytest.mark.render
def test_writer_round_trip(written):
    models, root = written
    ds = BopDataset(root, "test")
    assert ds.scene_ids == [1, 2] and len(ds.image_keys) == 4
    assert ds.obj_ids == [m.obj_id for m in models]
    assert ds.camera["width"] == 320 and ds.has_depth()
    for key in ds.image_keys:
        img, depth = ds.image(key), ds.depth(key)
        assert img.shape == (240, 320, 3) and depth.shape == (240, 320)
        gts, infos, masks = ds.gt(key), ds.gt_info(key), ds.masks_visib(key)
        assert len(gts) == len(infos) == len(masks) >= 3
        for _g, inf, m in zip(gts, infos, masks):
            assert inf["px_count_visib"] == m.sum()
            assert 0.0 <= inf["visib_fract"] <= 1.0
            assert inf["px_count_all"] >= inf["px_count_visib"]
        # Depth survives the 16-bit encoding to depth_scale (0.1 mm).
        mask_any = np.any(masks, axis=0)
        assert (depth[mask_any] > 0).all()
    counts = {}
    for t in ds.targets:
        counts[(t["scene_id"], t["im_id"])] = counts.get((t["scene_id"], t["im_id"]), 0) + t["inst_count"]
    for key in ds.image_keys:
        visible = sum(inf["visib_fract"] >= 0.1 for inf in ds.gt_info(key))
        assert counts.get((key.scene_id, key.im_id), 0) == visible
    loaded = ds.load_models()
    assert [len(m.mesh.faces) for m in loaded] == [len(m.mesh.faces) for m in models]
    assert loaded[1].symmetry_transformations()[0].shape == (630, 3, 3)


@pytest.mark.render
def test_gt_maps_consistent_with_scene_gt(written):
    models, root = written
    ds = BopDataset(root, "test")
    loaded = ds.load_models()
    renderer = Renderer([m.mesh for m in loaded])
    frags = [furthest_point_fragments(m.vertices, 16) for m in loaded]
    index = {m.obj_id: i for i, m in enumerate(loaded)}
    key = ds.image_keys[0]
    K = ds.K(key)
    insts = [Instance(index[g["obj_id"]], g["cam_R_m2c"], g["cam_t_m2c"]) for g in ds.gt(key)]
    gt = render_gt_maps(renderer, K, insts, frags, 320, 240, stride=4,
                        visib_fract=[i["visib_fract"] for i in ds.gt_info(key)], masks_visib=ds.masks_visib(key))
    centres = output_pixel_centers(60, 80, 4, dtype=torch.float64)
    n = 0
    for k, inst in enumerate(insts):
        sel = gt.instance == k
        if not sel.any():
            continue
        cam = transform_points(torch.tensor(inst.R_m2c), torch.tensor(inst.t_m2c), gt.model_points[sel].double())
        err = (project_points(cam[None], torch.tensor(K)[None])[0] - centres[sel]).norm(dim=-1)
        assert err.max() < 0.05
        n += int(sel.sum())
        # The depth written to disk agrees with the GT pose at the labelled cells (16-bit rounding: 0.05 mm).
        rows = (torch.nonzero(sel)[:, 0] * 4 + 2).numpy()
        cols = (torch.nonzero(sel)[:, 1] * 4 + 2).numpy()
        assert np.median(np.abs(ds.depth(key)[rows, cols] - cam[:, 2].numpy())) < 5.0
    assert n > 50


def test_reads_lmo_dev_as_it_is(lmo_dev):
    ds = BopDataset(lmo_dev, "test")
    assert ds.obj_ids == [1, 5, 6, 8, 9, 10, 11, 12]
    assert len(ds.image_keys) == 20 and not ds.has_depth()
    key = ds.image_keys[0]
    assert ds.image(key).shape == (480, 640, 3)
    assert len(ds.gt(key)) == len(ds.gt_info(key)) > 0
    assert ds.models_info[10]["symmetries_discrete"] and ds.targets
    with pytest.raises(FileNotFoundError, match="no depth"):
        ds.depth(key)


def _copy_scene(tmp_path, written) -> Path:
    _, root = written
    dst = tmp_path / "ds"
    shutil.copytree(root, dst)
    return dst


@pytest.mark.parametrize("file, edit, match", [
    ("scene_gt.json", lambda d: d["0"][0].pop("cam_R_m2c"), "image 0, gt 0: field 'cam_R_m2c' is missing"),
    ("scene_gt.json", lambda d: d["0"][0].update(cam_t_m2c=[0, 0, -100]), "behind the camera"),
    ("scene_gt.json", lambda d: d["0"][0].update(cam_R_m2c=[1, 0, 0, 0, 1, 0, 0, 0, -1]), "proper rotation"),
    ("scene_camera.json", lambda d: d["0"].update(cam_K=[0, 0, 160, 0, 500, 120, 0, 0, 1]), "focal lengths"),
    ("scene_camera.json", lambda d: d["0"].update(cam_K=[1, 2, 3]), "list of 9 numbers"),
    ("scene_gt_info.json", lambda d: d["0"][0].pop("visib_fract"), "field 'visib_fract' is missing"),
])
def test_malformed_files_name_file_and_field(tmp_path, written, file, edit, match):
    root = _copy_scene(tmp_path, written)
    p = root / "test" / "000001" / file
    d = json.loads(p.read_text())
    edit(d)
    p.write_text(json.dumps(d))
    ds = BopDataset(root, "test")
    with pytest.raises(ValueError, match=match) as e:
        key = ds.image_keys[0]
        ds.K(key), ds.gt(key), ds.gt_info(key)
    assert file in str(e.value)


def test_missing_and_broken_files(tmp_path, written):
    root = _copy_scene(tmp_path, written)
    (root / "test" / "000001" / "scene_gt.json").write_text("{broken")
    ds = BopDataset(root, "test")
    with pytest.raises(ValueError, match="scene_gt.json: malformed JSON"):
        ds.gt(ds.image_keys[0])
    img = root / "test" / "000001" / "rgb" / "000000.png"
    img.write_bytes(b"not a png")
    with pytest.raises(ValueError, match="000000.png: cannot read image"):
        ds.image(ds.image_keys[0])
    (root / "test" / "000001" / "rgb" / "000001.png").unlink()
    with pytest.raises(FileNotFoundError, match="no image 000001"):
        ds.image(ds.image_keys[1])
    with pytest.raises(FileNotFoundError, match="split folder"):
        BopDataset(root, "val")
    (root / "camera.json").write_text('{"fx": 1}')
    with pytest.raises(ValueError, match="camera.json: field 'fy' is missing"):
        _ = BopDataset(root, "test").camera
    (root / "test_targets_bop19.json").write_text('[{"scene_id": 1, "im_id": 0, "obj_id": 1}]')
    with pytest.raises(ValueError, match="target 0: field 'inst_count' is missing"):
        _ = BopDataset(root, "test").targets


def test_atomic_writers_leave_nothing_on_failure(tmp_path):
    with pytest.raises(ValueError, match="does not fit 16 bits"):
        io.write_depth(tmp_path / "d.png", np.full((4, 4), 1e7), 0.1)
    with pytest.raises(ValueError, match="extension"):
        io.write_image(tmp_path / "x.bmp", np.zeros((2, 2, 3), np.uint8))
    assert list(tmp_path.iterdir()) == []
