"""Bad input, as a user meets it: each command run as a subprocess prints one line ``error: ...`` naming the input,
exits 2, shows no traceback (``--debug`` shows it) and leaves nothing half-written. One case or more per family:
meshes, BOP files, results files, configs and CLI settings, checkpoints, photos and camera files, output folders."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from epos_lightning.bop import BopDataset, PoseEstimate, write_results_csv
from epos_lightning.cli import loose_targets

pytestmark = pytest.mark.render
ROOT = Path(__file__).resolve().parents[1]
EPOS = [sys.executable, "-c", "from epos_lightning.cli import main; main()"]
DEMO = str(ROOT / "configs" / "demo.yaml")


def refused(args: list[str], *named: str, debug: bool = False) -> str:
    """Run a command that must refuse its input; returns the error line after checking the contract."""
    env = dict(os.environ, PYOPENGL_PLATFORM=os.environ.get("PYOPENGL_PLATFORM", "osmesa"))
    env.pop("EPOS_DEBUG", None)
    done = subprocess.run(args + (["--debug"] if debug else []), cwd=ROOT, env=env, capture_output=True, text=True,
                          timeout=300)
    err = done.stderr
    assert done.returncode == (1 if debug else 2), (done.returncode, err[-2000:])
    if debug:
        assert "Traceback" in err
        return err
    assert "Traceback" not in err, err[-2000:]
    errors = [line for line in err.splitlines() if line.startswith("error: ")]
    assert len(errors) == 1, err[-2000:]
    for name in named:
        assert name in errors[0], (name, errors[0])
    return errors[0]


def script(name: str) -> list[str]:
    return [sys.executable, str(ROOT / "scripts" / name)]


@pytest.fixture(scope="module")
def bop(tmp_path_factory) -> Path:
    from epos_lightning.data.synthesize import write_bop_dataset
    from epos_lightning.objects.procedural import procedural_objects

    return write_bop_dataset(tmp_path_factory.mktemp("bop") / "tiny", procedural_objects()[:2], num_scenes=1,
                             images_per_scene=1, instances_per_image=(2, 2), width=64, height=48,
                             distance_mm=(500.0, 600.0))


def _gt_csv(dataset: Path, path: Path, R=None) -> Path:
    ds = BopDataset(dataset)
    k = ds.image_keys[0]
    write_results_csv(path, [PoseEstimate(k.scene_id, k.im_id, g["obj_id"], 1.0, g["cam_R_m2c"] if R is None else R,
                                          g["cam_t_m2c"], 0.1) for g in ds.gt(k)])
    return path


def test_meshes(tmp_path):
    meshes = tmp_path / "meshes"
    meshes.mkdir()
    (meshes / "part.stl").write_bytes(b"solid \xff\xfe not a mesh \x00\x01" * 8)  # neither binary nor ASCII STL
    line = refused([*EPOS, "objects", "prepare", str(meshes), "--out", str(tmp_path / "objs")], "part.stl",
                   "not a STL file")
    assert "charset" not in line and not (tmp_path / "objs").exists()


def test_bop_files_depth_of_another_size(bop, tmp_path):
    import shutil

    copy = tmp_path / "bop"
    shutil.copytree(bop, copy)
    depth = next((copy / "test").glob("*/depth/*.png"))
    Image.fromarray(np.zeros((24, 32), np.uint16)).save(depth)
    results = _gt_csv(copy, tmp_path / "gt_tiny-test.csv")
    refused([*script("eval_bop.py"), "--results", str(results), "--dataset", str(copy)], str(depth), "32x24",
            "64x48")
    assert not (tmp_path / "gt_tiny-test_scores.json").exists()


def test_results_files(bop, tmp_path):
    reflected = _gt_csv(bop, tmp_path / "refl_tiny-test.csv", R=np.diag([1.0, 1.0, -1.0]))
    refused([*script("eval_bop.py"), "--results", str(reflected), "--dataset", str(bop)], "refl_tiny-test.csv",
            "line 2", "not a proper rotation")
    assert not (tmp_path / "refl_tiny-test_scores.json").exists()


def test_header_only_results_score_zero(bop, tmp_path):
    from epos_lightning.bop import read_results_csv
    from epos_lightning.eval import evaluate_bop19

    empty = tmp_path / "none_tiny-test.csv"
    write_results_csv(empty, [])
    scores = evaluate_bop19(BopDataset(bop), read_results_csv(empty))
    assert scores.num_targets > 0 and scores.ar == 0.0


def test_configs_and_cli_settings(tmp_path):
    refused([*EPOS, "fit", "-c", str(tmp_path / "nope.yaml")], "nope.yaml")
    refused([*EPOS, "fit", "-c", DEMO, "--model.backbone", "resnet7"], "backbone", "resnet7")


def test_checkpoints(tmp_path):
    truncated = tmp_path / "last.ckpt"
    truncated.write_bytes(b"PK\x03\x04" + b"\x00" * 1000)
    args = [*EPOS, "validate", "-c", DEMO, "--ckpt_path", str(truncated)]
    refused(args, "ckpt_path", str(truncated), "truncated")
    refused(args, debug=True)  # the traceback on request


def test_photos_and_camera_files(tmp_path):
    photos = tmp_path / "photos"
    photos.mkdir()
    Image.fromarray(np.zeros((48, 64, 3), np.uint8)).save(photos / "a.png")
    base = [*EPOS, "predict", "-c", DEMO, "--data.predict_source", str(photos)]
    refused(base, "data.predict_source", "folder of images", "--data.predict_camera")
    refused([*base, "--data.predict_camera", str(tmp_path / "camera.json"), "--data.predict_targets", "{1:1}"],
            "data.predict_camera", "camera.json")


def test_output_folders(tmp_path):
    a_file = tmp_path / "results"
    a_file.write_text("mine")
    refused([*EPOS, "predict", "-c", DEMO, "--data.predict_source", str(tmp_path),
             "--trainer.callbacks+=epos_lightning.lit.callbacks.BopResultsWriter",
             f"--trainer.callbacks.out_dir={a_file}"], "out_dir", str(a_file), "is a file")
    assert a_file.read_text() == "mine"
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "notes.txt").write_text("keep")
    mk = script("make_bop_dataset.py")
    refused([*mk, "--out", str(mine), "--scenes", "1", "--images", "1", "--width", "64", "--height", "48"],
            str(mine), "not an empty folder")
    assert [p.name for p in mine.iterdir()] == ["notes.txt"]
    for bad, named in ((["--scenes", "-1"], "num_scenes"), (["--min-distance", "900", "--max-distance", "400"],
                                                           "distance_mm")):
        refused([*mk, "--out", str(tmp_path / "new"), *bad], named)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["mine", "results"]  # no partial folders left


def test_targets_written_without_spaces_are_accepted():
    assert loose_targets(["--data.predict_targets", "{4:1,5 :2}", "--x", "{4:1}"]) == \
        ["--data.predict_targets", "{4: 1,5: 2}", "--x", "{4:1}"]
    assert loose_targets(["--data.predict_targets={4:1}"]) == ["--data.predict_targets={4: 1}"]
