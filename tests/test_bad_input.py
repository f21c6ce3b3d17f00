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
from epos_lightning.errors import run_command

pytestmark = pytest.mark.render
ROOT = Path(__file__).resolve().parents[1]
DEMO = str(ROOT / "configs" / "demo.yaml")


def check_error(code: int, err: str, named: tuple[str, ...]) -> str:
    """The contract: exit 2, no traceback, one line ``error: ...`` naming each of ``named``; returns the line."""
    assert code == 2, (code, err[-2000:])
    assert "Traceback" not in err, err[-2000:]
    errors = [line for line in err.splitlines() if line.startswith("error: ")]
    assert len(errors) == 1, err[-2000:]
    for name in named:
        assert name in errors[0], (name, errors[0])
    return errors[0]


@pytest.fixture
def refused(capsys, monkeypatch, load_script):
    """``refused(["epos", ...] or ["eval_bop", ...], *named)``: run the command in this process, as its console
    entry point does (``run_command``), and check the contract."""
    monkeypatch.delenv("EPOS_DEBUG", raising=False)
    monkeypatch.setattr(sys, "argv", ["epos"])

    def run(argv: list[str], *named: str) -> str:
        from epos_lightning.cli import dispatch

        main = dispatch if argv[0] == "epos" else load_script(argv[0]).main
        capsys.readouterr()
        code = run_command(main, argv[1:])
        return check_error(code, capsys.readouterr().err, named)

    return run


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


def test_meshes(refused, tmp_path):
    meshes = tmp_path / "meshes"
    meshes.mkdir()
    (meshes / "part.stl").write_bytes(b"solid \xff\xfe not a mesh \x00\x01" * 8)  # neither binary nor ASCII STL
    line = refused(["epos", "objects", "prepare", str(meshes), "--out", str(tmp_path / "objs")], "part.stl",
                   "not a STL file")
    assert "charset" not in line and not (tmp_path / "objs").exists()


def test_bop_files_depth_of_another_size(refused, bop, tmp_path):
    import shutil

    copy = tmp_path / "bop"
    shutil.copytree(bop, copy)
    depth = next((copy / "test").glob("*/depth/*.png"))
    Image.fromarray(np.zeros((24, 32), np.uint16)).save(depth)
    results = _gt_csv(copy, tmp_path / "gt_tiny-test.csv")
    refused(["eval_bop", "--results", str(results), "--dataset", str(copy)], str(depth), "32x24",
            "64x48")
    assert not (tmp_path / "gt_tiny-test_scores.json").exists()


def test_results_files(refused, bop, tmp_path):
    reflected = _gt_csv(bop, tmp_path / "refl_tiny-test.csv", R=np.diag([1.0, 1.0, -1.0]))
    refused(["eval_bop", "--results", str(reflected), "--dataset", str(bop)], "refl_tiny-test.csv",
            "line 2", "not a proper rotation")
    assert not (tmp_path / "refl_tiny-test_scores.json").exists()


def test_header_only_results_score_zero(bop, tmp_path):
    from epos_lightning.bop import read_results_csv
    from epos_lightning.eval import evaluate_bop19

    empty = tmp_path / "none_tiny-test.csv"
    write_results_csv(empty, [])
    scores = evaluate_bop19(BopDataset(bop), read_results_csv(empty))
    assert scores.num_targets > 0 and scores.ar == 0.0


def test_configs_and_cli_settings(refused, tmp_path):
    refused(["epos", "fit", "-c", str(tmp_path / "nope.yaml")], "nope.yaml")
    refused(["epos", "fit", "-c", DEMO, "--model.backbone", "resnet7"], "backbone", "resnet7")


def test_checkpoints_from_the_console_entry_point(tmp_path, monkeypatch):
    """A subprocess, as a user runs it: a truncated checkpoint is named before Lightning reads it. With --debug
    (in this process) the error propagates, for its traceback."""
    from epos_lightning.cli import dispatch

    truncated = tmp_path / "last.ckpt"
    truncated.write_bytes(b"PK\x03\x04" + b"\x00" * 1000)
    args = ["validate", "-c", DEMO, "--ckpt_path", str(truncated)]
    env = {k: v for k, v in os.environ.items() if k != "EPOS_DEBUG"}
    done = subprocess.run([sys.executable, "-m", "epos_lightning.cli", *args], cwd=ROOT, env=env,
                          capture_output=True, text=True, timeout=300)
    check_error(done.returncode, done.stderr, ("ckpt_path", str(truncated), "truncated"))
    monkeypatch.setattr(sys, "argv", ["epos"])
    with pytest.raises(ValueError, match="truncated"):
        run_command(dispatch, [*args, "--debug"])
    monkeypatch.setenv("EPOS_DEBUG", "1")
    with pytest.raises(ValueError, match="truncated"):
        run_command(dispatch, args)


def test_checkpoint_of_another_object_set_is_refused(refused, tmp_path, monkeypatch):
    """Same object and fragment counts, other objects: the object-set digest in the checkpoint differs; and the
    same objects with another output stride."""
    from epos_lightning.cli import run_cli
    from epos_lightning.inference.breakdown import load_weights

    monkeypatch.setattr(sys, "argv", ["epos"])
    tiny = ["-c", DEMO, "--data.image_width", "32", "--data.image_height", "32", "--data.num_fragments", "4",
            "--data.batch_size", "2", "--data.num_workers", "0", "--data.val_samples", "2",
            "--data.fragment_cache_dir", str(tmp_path / "cache"), "--trainer.limit_val_batches", "1",
            "--trainer.val_check_interval", "1", "--model.pose_validation", "false",
            "--trainer.logger.init_args.save_dir", str(tmp_path / "logs")]
    cli = run_cli(["fit", *tiny, "--data.object_ids", "[1, 2]", "--trainer.max_steps", "1"])
    ckpt = Path(cli.trainer.log_dir) / "checkpoints" / "last.ckpt"
    refused(["epos", "validate", *tiny, "--data.object_ids", "[3, 4]", "--ckpt_path", str(ckpt)],
            "object_set_digest", "different object set")
    # The scripts that score a checkpoint (fitter_study, error_breakdown, the learning curve) build the model from
    # the config and their arguments, then load the weights: the output stride changes no weight's shape, so only
    # the saved setting tells a checkpoint of another stride. (`epos validate/predict --ckpt_path` take the
    # network's layout from the checkpoint itself: tests/test_cli.py.)
    same = [*tiny, "--data.object_ids", "[1, 2]"]
    assert load_weights(run_cli(same, run=False).model, ckpt) == 1
    with pytest.raises(ValueError, match=r"model\.output_stride is 32 in the checkpoint but 16 in this model"):
        load_weights(run_cli([*same, "--model.output_stride", "16"], run=False).model, ckpt)


def test_photos_and_camera_files(refused, tmp_path):
    photos = tmp_path / "photos"
    photos.mkdir()
    Image.fromarray(np.zeros((48, 64, 3), np.uint8)).save(photos / "a.png")
    base = ["epos", "predict", "-c", DEMO, "--data.predict_source", str(photos)]
    refused(base, "data.predict_source", "folder of images", "--data.predict_camera")
    refused([*base, "--data.predict_camera", str(tmp_path / "camera.json"), "--data.predict_targets", "{1:1}"],
            "data.predict_camera", "camera.json")


def test_output_folders(refused, tmp_path):
    a_file = tmp_path / "results"
    a_file.write_text("mine")
    refused(["epos", "predict", "-c", DEMO, "--data.predict_source", str(tmp_path),
             "--trainer.callbacks+=epos_lightning.lit.callbacks.BopResultsWriter",
             f"--trainer.callbacks.out_dir={a_file}"], "out_dir", str(a_file), "is a file")
    assert a_file.read_text() == "mine"
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "notes.txt").write_text("keep")
    mk = ["make_bop_dataset"]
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


def test_prediction_that_finds_nothing_writes_the_header_and_replaces_a_previous_run(tmp_path):
    from epos_lightning.bop import read_results_csv
    from epos_lightning.lit.callbacks import BopResultsWriter

    out = tmp_path / "predict"
    (out / "poses").mkdir(parents=True)
    stale = [out / "poses" / "000001_000007.json", out / "eposlightning_tiny-test_overlays.png"]
    for p in stale:
        p.write_text("from the previous run")
    (out / "mine.txt").write_text("keep")
    writer = BopResultsWriter(str(out), dataset="tiny", overlays=0)
    writer.images = {(1, 0): (0.25, None)}  # one image predicted, nothing found in it
    writer.on_predict_end(None, None)
    assert read_results_csv(out / "eposlightning_tiny-test.csv") == []
    assert sorted(p.name for p in (out / "poses").iterdir()) == ["000001_000000.json"]
    assert not any(p.exists() for p in stale) and (out / "mine.txt").read_text() == "keep"
