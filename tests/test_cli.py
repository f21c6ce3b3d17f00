"""The ``epos`` LightningCLI on tiny settings: fit writes TensorBoard scalars and images and checkpoints, resumes
from its checkpoint, links object/fragment counts from the data, rejects bad settings; 2-process DDP on CPU."""

import json
import subprocess
import sys
import warnings
from pathlib import Path

import pytest
import torch
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

from epos_lightning.cli import run_cli

pytestmark = pytest.mark.render
ROOT = Path(__file__).resolve().parents[1]
DEMO = str(ROOT / "configs" / "demo.yaml")


def tiny(tmp_path, *extra):
    return ["-c", DEMO, "--data.image_width", "64", "--data.image_height", "48", "--data.num_fragments", "4",
            "--data.batch_size", "2", "--data.num_workers", "0", "--data.val_samples", "2",
            "--data.fragment_cache_dir", str(tmp_path / "cache"), "--trainer.limit_val_batches", "1",
            "--trainer.val_check_interval", "2", "--trainer.log_every_n_steps", "1",
            "--model.log_images_every_n_steps", "1",
            "--trainer.logger.init_args.save_dir", str(tmp_path / "logs"), *extra]


@pytest.fixture(autouse=True)
def _no_pytest_argv(monkeypatch):
    monkeypatch.setattr(sys, "argv", ["epos"])


def test_fit_logs_checkpoints_and_resumes(tmp_path):
    cli = run_cli(["fit", *tiny(tmp_path, "--trainer.max_steps", "2")])
    assert cli.model.hparams.num_objects == 7 and cli.model.hparams.num_fragments == 4
    assert torch.equal(cli.model.fragment_sizes_mm, cli.datamodule.fragment_sizes)
    log_dir = Path(cli.trainer.log_dir)
    events = EventAccumulator(str(log_dir), size_guidance={"images": 0}).Reload()
    scalars = set(events.Tags()["scalars"])
    for tag in ("train/loss", "train/loss_obj", "train/loss_frag", "train/loss_coord", "train/obj_iou",
                "train/frag_acc", "train/lr", "val/loss"):
        assert tag in scalars, (tag, scalars)
    assert any(t.startswith("train/") for t in events.Tags()["images"])
    assert (log_dir / "hparams.yaml").is_file()
    assert any(b"_hparams_/session_start_info" in f.read_bytes() for f in log_dir.glob("events.out.tfevents.*"))
    last = log_dir / "checkpoints" / "last.ckpt"
    assert last.is_file() and (log_dir / "config.yaml").is_file()
    resumed = run_cli(["fit", *tiny(tmp_path, "--trainer.max_steps", "3"), "--ckpt_path", str(last)])
    assert resumed.trainer.global_step == 3
    for sub in ("validate", "test"):
        done = run_cli([sub, *tiny(tmp_path), "--ckpt_path", str(last)])
        assert f"{'val' if sub == 'validate' else 'test'}/loss" in done.trainer.callback_metrics


def test_a_checkpoint_gives_the_network_and_the_arguments_the_rest(tmp_path):
    """``--ckpt_path``: the network's layout comes from the checkpoint (LightningCLI would take every model setting
    from it), the inference settings from the arguments."""
    cli = run_cli(["fit", *tiny(tmp_path, "--trainer.max_steps", "1", "--model.output_stride", "32",
                               "--model.decoder_channels", "32")])
    last = Path(cli.trainer.log_dir) / "checkpoints" / "last.ckpt"
    done = run_cli(["validate", *tiny(tmp_path, "--model.tau_a", "0.3", "--model.fit.max_iterations", "77",
                                      "--model.pose_validation", "false"), "--ckpt_path", str(last)])
    hp = done.model.hparams
    assert (hp.output_stride, hp.decoder_channels) == (32, 32)
    assert hp.tau_a == 0.3 and done.model.fit_settings.max_iterations == 77 and not hp.pose_validation
    assert "val/loss" in done.trainer.callback_metrics


def fit_recording_samples(tmp_path, name, *extra, ckpt=None):
    """A tiny fit that records its training samples: ([epoch, index], ...), the trainer and its ``last.ckpt``."""
    rec = tmp_path / name
    args = ["fit", *tiny(tmp_path, "--trainer.callbacks+=epos_lightning.lit.callbacks.SampleRecorder",
                         f"--trainer.callbacks.out_dir={rec}", *extra), *(["--ckpt_path", str(ckpt)] if ckpt else [])]
    cli = run_cli(args)
    samples = json.loads((rec / "samples_rank0.json").read_text())["samples"]
    return samples, cli.trainer, Path(cli.trainer.log_dir) / "checkpoints" / "last.ckpt"


def test_a_resumed_fit_goes_on_with_the_samples_it_had_not_seen(tmp_path):
    """Oracle: the uninterrupted run. Stopped mid-epoch (in epochs 0 and 1 of 3 steps) and resumed, a run trains on
    the samples the uninterrupted one trains on next, not on the epoch's first ones again."""
    def fit(name, max_steps, ckpt=None):
        samples, _, last = fit_recording_samples(tmp_path, name, "--trainer.max_steps", str(max_steps),
                                                 "--data.train_samples", "6", ckpt=ckpt)
        return samples, last

    whole, _ = fit("whole", 5)
    assert sorted(i for _, i in whole[:6]) == list(range(6)) and whole[6:] != whole[:4]  # epochs 0 and 1
    first, ckpt = fit("first", 2)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        second, ckpt = fit("second", 4, ckpt)
    assert not [w for w in caught if "not resumable" in str(w.message)]  # Lightning's warning does not apply
    third, _ = fit("third", 5, ckpt)
    assert first == whole[:4] and second == whole[4:8] and third == whole[8:10]


def test_a_fit_stopped_by_max_time_resumes_with_the_samples_it_had_not_seen(tmp_path):
    """The demo's case: ``trainer.max_time`` ends the run mid-epoch, between validations. Its ``last.ckpt`` must
    resume within the epoch: no sample of the epoch twice (the property of one pass over the data), and the resumed
    run does not start on the epoch's first samples again."""
    def fit(name, *extra, ckpt=None):
        samples, trainer, last = fit_recording_samples(tmp_path, name, "--data.train_samples", "2000",
                                                       "--trainer.val_check_interval", "1000", *extra, ckpt=ckpt)
        return [i for _, i in samples], trainer, last

    first, trainer, last = fit("first", "--trainer.max_steps", "900", "--trainer.max_time", "00:00:00:02")
    steps = trainer.global_step  # an epoch is 1000 steps: both runs stay within it
    assert 0 < steps < 897, "max_time should stop this run well before max_steps; the test needs that"
    assert torch.load(last, weights_only=False)["global_step"] == steps
    # The Timer's elapsed time is restored with the run, so the resumed fit gets a larger max_time.
    second, trainer, _ = fit("second", "--trainer.max_steps", str(steps + 3), "--trainer.max_time", "00:01:00:00",
                             ckpt=last)
    assert trainer.global_step == steps + 3 and len(second) == 6
    assert len(set(first + second)) == len(first) + len(second), "a sample of the epoch was seen twice"


def test_bad_settings_name_the_setting(tmp_path):
    """run_cli raises (the ``epos`` entry point prints the one line; tests/test_bad_input.py)."""
    import argparse

    with pytest.raises(argparse.ArgumentError) as e:
        run_cli([*tiny(tmp_path), "--model.backbone", "resnet7"], run=False)
    assert "backbone" in str(e.value) and "resnet7" in str(e.value)
    with pytest.raises(argparse.ArgumentError, match="num_objects"):
        run_cli([*tiny(tmp_path), "--model.num_objects", "3"], run=False)  # linked: set through data
    with pytest.raises(ValueError, match="object_ids"):
        run_cli([*tiny(tmp_path), "--data.object_ids", "[42]"], run=False)


@pytest.mark.ddp
def test_ddp_two_processes_on_cpu(tmp_path):
    rec = tmp_path / "rec"
    cmd = [sys.executable, "-m", "epos_lightning.cli", "fit",
           *tiny(tmp_path, "--trainer.max_steps", "3", "--trainer.strategy", "ddp", "--trainer.devices", "2",
                 "--data.val_source", "null", "--data.train_samples", "12", "--trainer.limit_val_batches", "0",
                 "--trainer.callbacks+=epos_lightning.lit.callbacks.SampleRecorder",
                 f"--trainer.callbacks.out_dir={rec}")]
    res = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr[-3000:]
    ranks = [json.loads((rec / f"samples_rank{r}.json").read_text()) for r in (0, 1)]
    assert all(r["world_size"] == 2 and r["global_step"] == 3 for r in ranks)
    seen = [{tuple(s) for s in r["samples"]} for r in ranks]
    assert seen[0] and seen[1] and not (seen[0] & seen[1]), seen  # each rank its own shard
    assert ranks[0]["weights_checksum"] == pytest.approx(ranks[1]["weights_checksum"], rel=1e-9)


@pytest.mark.parametrize("name", ["lmo", "tless", "ycbv"])
def test_paper_configs_build(tmp_path, lmo_dev, name):
    cli = run_cli(["-c", str(ROOT / "configs" / "paper.yaml"), "-c", str(ROOT / "configs" / f"{name}.yaml"),
                   "--data.objects", str(lmo_dev / "models"),
                   "--data.fragment_cache_dir", str(tmp_path), "--data.object_ids", "[1, 5, 8]",
                   "--trainer.logger.init_args.save_dir", str(tmp_path / "logs")], run=False)
    hp = cli.model.hparams
    assert hp.backbone == "resnet101" and hp.num_fragments == 64 and hp.num_objects == 3
    assert hp.optimizer["class_path"] == "torch.optim.SGD" and hp.optimizer["init_args"]["lr"] == 1e-4
    assert hp.optimizer["init_args"]["momentum"] == 0.9 and hp.freeze_bn
    opt = cli.model.configure_optimizers()["optimizer"]
    assert isinstance(opt, torch.optim.SGD) and opt.defaults["lr"] == 1e-4 and opt.defaults["momentum"] == 0.9
    assert cli.datamodule.image_width == 640 and cli.model.hparams.max_steps == 200000


def test_lmo_synth_config_trains_on_meshes_and_validates_on_the_real_images(tmp_path, lmo_dev):
    pytest.importorskip("timm")
    cli = run_cli(["-c", str(ROOT / "configs" / "lmo_synth.yaml"), "--data.objects", str(lmo_dev / "models"),
                   "--data.val_source", str(lmo_dev), "--data.fragment_cache_dir", str(tmp_path),
                   "--data.num_workers", "0", "--trainer.logger.init_args.save_dir", str(tmp_path / "logs")],
                  run=False)
    dm, hp = cli.datamodule, cli.model.hparams
    assert hp.backbone == "efficientnet_lite0" and hp.backbone_weights == "imagenet" and hp.pose_validation
    assert dm.obj_ids == [1, 5, 6, 8, 9, 10, 11, 12] and hp.num_objects == 8
    assert tuple(dm.distance_mm) == (346.0, 1500.0)
    dm.setup("fit")
    batch = next(iter(dm.val_dataloader()))  # the real images: no depth, no masks, read as they are
    assert batch["image"].shape[-2:] == (240, 320) and not bool(batch["has_depth"].any())
    assert int(batch["gt_valid"].sum()) > 0 and int((batch["obj_label"] > 0).sum()) > 0


def test_predict_writes_bop_csv_and_overlays_then_eval(tmp_path):
    from epos_lightning.bop import read_results_csv
    from epos_lightning.data.synthesize import write_bop_dataset
    from epos_lightning.objects.procedural import procedural_objects

    bop = write_bop_dataset(tmp_path / "bop", procedural_objects(), num_scenes=1, images_per_scene=3,
                            instances_per_image=(2, 3), width=64, height=48, distance_mm=(200, 300), seed=2)
    cli = run_cli(["fit", *tiny(tmp_path, "--trainer.max_steps", "1")])
    ckpt = Path(cli.trainer.log_dir) / "checkpoints" / "last.ckpt"
    out = tmp_path / "pred"
    run_cli(["predict", *tiny(tmp_path), "--data.val_source", str(bop), "--ckpt_path", str(ckpt),
             "--model.fit.max_iterations", "50",
             "--trainer.callbacks+=epos_lightning.lit.callbacks.BopResultsWriter",
             f"--trainer.callbacks.out_dir={out}", "--trainer.callbacks.dataset=procedural"])
    csv = out / "eposlightning_procedural-test.csv"
    assert (out / "eposlightning_procedural-test_overlays.png").is_file()
    assert csv.is_file()  # an untrained network still yields poses (poor ones) from its many correspondences
    ests = read_results_csv(csv, known_obj_ids=set(range(1, 8)))
    assert {e.im_id for e in ests} <= {0, 1, 2}
    res = subprocess.run([sys.executable, str(ROOT / "scripts" / "eval_bop.py"), "--results", str(csv),
                          "--dataset", str(bop)], capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr[-2000:]
    scores = json.loads((out / "eposlightning_procedural-test_scores.json").read_text())
    assert 0.0 <= scores["ar"] <= 1.0


def test_predict_on_an_image_folder(tmp_path):
    from epos_lightning.bop import io
    from epos_lightning.data.synthesize import write_bop_dataset
    from epos_lightning.objects.procedural import procedural_objects

    bop = write_bop_dataset(tmp_path / "bop", procedural_objects(), num_scenes=1, images_per_scene=2,
                            instances_per_image=(2, 2), width=128, height=96, distance_mm=(200, 300), seed=3)
    folder = tmp_path / "photos"
    folder.mkdir()
    for p in (bop / "test" / "000001" / "rgb").iterdir():
        (folder / p.name).write_bytes(p.read_bytes())
    cli = run_cli(["fit", *tiny(tmp_path, "--trainer.max_steps", "1")])
    ckpt = Path(cli.trainer.log_dir) / "checkpoints" / "last.ckpt"
    out = tmp_path / "pred"
    def args(camera, targets):
        return ["predict", *tiny(tmp_path), "--data.predict_source", str(folder), "--ckpt_path", str(ckpt),
                "--data.predict_camera", str(camera), "--data.predict_targets", targets,
                "--model.fit.max_iterations", "30",
                "--trainer.callbacks+=epos_lightning.lit.callbacks.BopResultsWriter",
                f"--trainer.callbacks.out_dir={out}"]

    run_cli(args(bop / "camera.json", "{2: 1, 5: 1}"))
    poses = sorted((out / "poses").glob("*.json"))
    assert len(poses) == 2
    rec = json.loads(poses[0].read_text())
    assert {p["obj_id"] for p in rec["poses"]} <= {2, 5} and len(rec["poses"][0]["R_m2c"]) == 3
    assert (out / "eposlightning_dataset-test_overlays.png").is_file()
    with pytest.raises(ValueError, match="unknown obj_ids \\[42\\]"):
        run_cli(args(bop / "camera.json", "{42: 1}"))
    io.write_camera(tmp_path / "cam.json", io.read_camera(bop / "camera.json")["K"], 640, 480)
    with pytest.raises(ValueError, match="000000.png: image is 128x96 but the camera file says 640x480"):
        run_cli(args(tmp_path / "cam.json", "{2: 1}"))
