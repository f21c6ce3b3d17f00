"""The "your own objects" walk-through end to end, on tiny settings: meshes in metres -> ``epos objects prepare`` ->
``epos fit -c configs/own_objects.yaml`` with background photos -> rendered test photos + camera.json -> ``epos
predict`` -> BOP19 CSV, per-image pose JSON (R, t in mm, score) and overlays. Diameters are checked against their
analytic values (box diagonals of the L-bracket and of the cylinder's axial section)."""

import json
import math
import sys
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from epos_lightning.cli import main, run_cli

pytestmark = pytest.mark.render
ROOT = Path(__file__).resolve().parents[1]
CONFIG = str(ROOT / "configs" / "own_objects.yaml")


@pytest.fixture(autouse=True)
def _no_pytest_argv(monkeypatch):
    monkeypatch.setattr(sys, "argv", ["epos"])


def tiny(tmp_path, objs, photos):
    return ["-c", CONFIG, "--data.objects", str(objs), "--data.backgrounds_dir", str(photos),
            "--data.image_width", "64", "--data.image_height", "48", "--data.num_fragments", "4",
            "--data.distance_mm", "[250.0, 350.0]", "--data.batch_size", "2", "--data.num_workers", "0",
            "--data.val_samples", "2", "--trainer.limit_val_batches", "1", "--trainer.val_check_interval", "2",
            "--trainer.log_every_n_steps", "1", "--trainer.accelerator", "cpu",
            "--trainer.logger.init_args.save_dir", str(tmp_path / "logs")]


def test_from_meshes_to_poses_of_my_photos(tmp_path, capsys):
    from epos_lightning.bop import io, read_results_csv
    from epos_lightning.bop.io import read_models_info
    from epos_lightning.data.datasets import default_intrinsics
    from epos_lightning.data.scenes import PhotoBackgrounds
    from epos_lightning.data.synthesize import render_scene
    from epos_lightning.objects.model import load_models
    from epos_lightning.objects.procedural import procedural_objects
    from epos_lightning.render.renderer import Renderer

    # 1. Two meshes as OBJ files in metres.
    meshes = tmp_path / "meshes"
    meshes.mkdir()
    for m in procedural_objects(["lbracket", "cylinder"]):
        mesh = m.mesh.copy()
        mesh.apply_scale(0.001)
        mesh.export(meshes / f"{m.name}.obj")

    # 2. epos objects prepare.
    objs = tmp_path / "my_objects"
    with pytest.raises(SystemExit) as done:
        main(["objects", "prepare", str(meshes), "--out", str(objs), "--units", "m", "--num-fragments", "4",
              "--accept-symmetries"])
    assert done.value.code == 0
    text = capsys.readouterr().out
    assert "cylinder.obj -> obj_id 1" in text and "lbracket.obj -> obj_id 2" in text
    info = read_models_info(objs / "models" / "models_info.json")
    assert info[1]["diameter"] == pytest.approx(math.hypot(60.0, 90.0), rel=1e-6)  # 96-gon: opposite vertices
    assert info[2]["diameter"] == pytest.approx(math.sqrt(70.0**2 + 50.0**2 + 40.0**2), rel=1e-6)
    assert info[1]["symmetries_continuous"][0]["axis"] == [0.0, 0.0, 1.0]
    assert "symmetries_discrete" not in info[2] and "symmetries_continuous" not in info[2]

    # Background photos (random colour blobs).
    photos = tmp_path / "photos"
    photos.mkdir()
    rng = np.random.default_rng(0)
    for k in range(2):
        small = rng.integers(0, 256, size=(6, 8, 3), dtype=np.uint8)
        Image.fromarray(small).resize((160, 120), Image.BILINEAR).save(photos / f"room{k}.jpg")

    # 3. A few training steps from the meshes alone.
    cli = run_cli(["fit", *tiny(tmp_path, objs, photos), "--trainer.max_steps", "2"])
    assert cli.model.hparams.num_objects == 2 and cli.trainer.global_step == 2
    ckpt = Path(cli.trainer.log_dir) / "checkpoints" / "last.ckpt"
    assert ckpt.is_file()

    # 4. "My photos": two rendered images of the objects with a camera file.
    shots = tmp_path / "shots"
    K = default_intrinsics(128, 96)
    io.write_camera(shots / "camera.json", K, 128, 96)
    renderer = Renderer([m.mesh for m in load_models(objs / "models")])
    backgrounds = PhotoBackgrounds(photos)
    for k in range(2):
        scene = render_scene(renderer, np.random.default_rng(10 + k), K, 128, 96, 2, (250.0, 350.0),
                             backgrounds=backgrounds)
        io.write_image(shots / f"IMG_{k:04d}.png", scene.rgb)
    renderer.delete()

    # 5. epos predict on the folder.
    out = tmp_path / "predictions"
    run_cli(["predict", *tiny(tmp_path, objs, photos), "--ckpt_path", str(ckpt),
             "--data.predict_source", str(shots), "--data.predict_camera", str(shots / "camera.json"),
             "--data.predict_targets", "{1: 1, 2: 1}", "--model.fit.max_iterations", "30",
             "--trainer.callbacks+=epos_lightning.lit.callbacks.BopResultsWriter",
             f"--trainer.callbacks.out_dir={out}"])
    csv = out / "eposlightning_dataset-test.csv"
    ests = read_results_csv(csv, known_obj_ids={1, 2})
    assert {e.im_id for e in ests} <= {0, 1}
    assert (out / "eposlightning_dataset-test_overlays.png").is_file()
    records = [json.loads(p.read_text()) for p in sorted((out / "poses").glob("*.json"))]
    assert [r["image"] for r in records] == ["IMG_0000.png", "IMG_0001.png"]  # one per photo, named
    assert sum(len(r["poses"]) for r in records) == len(ests)
    for r in records:
        for p in r["poses"]:
            R, t = np.asarray(p["R_m2c"]), np.asarray(p["t_m2c_mm"])
            assert R.shape == (3, 3) and np.allclose(R @ R.T, np.eye(3), atol=1e-4)
            assert t.shape == (3,) and np.isfinite(t).all() and 0.0 <= p["score"] and p["obj_id"] in (1, 2)
