"""``scripts/learning_curve.py`` on a tiny budget: checkpoints at doubling steps, one CSV row and one plot point each,
later sittings (``--resume``) continue the same run where it stopped (``--until-step`` ends one at a given step),
with the scenes the run has not seen, and mismatched settings are refused;
``scripts/efficiency_study.py`` trains and scores its variants and skips those measured already;
``scripts/fitter_study.py`` scores a checkpoint per variant and fitter seed."""

import csv
import json
import sys

import pytest
from PIL import Image
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

from epos_lightning.utils import read_csv

pytestmark = pytest.mark.render

SMALL_TEST_SET = dict(num_scenes=1, images_per_scene=2, width=160, height=120, distance_mm=(250.0, 400.0))


def tiny(tmp_path):
    return ["--", "--data.image_width", "64", "--data.image_height", "48", "--data.num_fragments", "4",
            "--data.batch_size", "2", "--data.num_workers", "0", "--model.fit.max_iterations", "30",
            "--data.fragment_cache_dir", str(tmp_path / "cache"), "--trainer.log_every_n_steps", "1",
            "--trainer.callbacks", "[]"]


def test_learning_curve_grows_across_sittings(tmp_path, monkeypatch, load_script):
    lc = load_script("learning_curve")
    monkeypatch.setattr(lc, "TEST_SET", dict(lc.TEST_SET, **SMALL_TEST_SET))
    monkeypatch.setattr(sys, "argv", ["learning_curve.py"])
    out, rec = tmp_path / "curve", tmp_path / "samples"
    common = ["--out", str(out), "--first-step", "1", "--horizon-steps", "32"]
    extra = [*tiny(tmp_path), "--trainer.callbacks+=epos_lightning.lit.callbacks.SampleRecorder",
             f"--trainer.callbacks.out_dir={rec}"]
    seen = []  # the training scenes of every sitting, in order

    def record_sitting():
        seen.extend(i for _, i in json.loads((rec / "samples_rank0.json").read_text())["samples"])

    # A budget of a few milliseconds (the trainer's clock counts whole seconds): the first sitting stops early.
    assert lc.main([*common, "--budget-minutes", "0.0001", *extra]) == 0
    record_sitting()
    first = lc.read_rows(out / "learning_curve.csv")
    stopped = json.loads((out / "checkpoints" / "resume.json").read_text())["step"]
    assert 1 <= stopped < 32
    assert [r["step"] for r in first] == sorted({s for s in (1, 2, 4, 8, 16) if s <= stopped} | {stopped})
    with pytest.raises(SystemExit):  # the run exists: extending it needs --resume
        lc.main([*common, "--budget-minutes", "1", *extra])
    with pytest.raises(SystemExit):  # other settings are another run
        lc.main([*common, "--budget-minutes", "1", "--resume", *extra, "--model.optimizer.lr", "0.1"])
    # --until-step ends the second sitting, the horizon the third; the budget is only a bound, wide for a loaded
    # machine
    with pytest.raises(SystemExit):  # a step the run has passed already
        lc.main([*common, "--budget-minutes", "5", "--resume", "--until-step", str(stopped), *extra])
    mid = stopped + 1
    assert lc.main([*common, "--budget-minutes", "5", "--resume", "--until-step", str(mid), *extra]) == 0
    record_sitting()
    assert json.loads((out / "checkpoints" / "resume.json").read_text())["step"] == mid
    assert mid in [r["step"] for r in lc.read_rows(out / "learning_curve.csv")]
    assert lc.main([*common, "--budget-minutes", "5", "--resume", *extra]) == 0
    record_sitting()

    with open(out / "learning_curve.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    steps = [int(r["step"]) for r in rows]
    assert set(steps) >= {1, 2, 4, 8, 16, 32} and steps == sorted(set(steps)) and steps[-1] == 32
    # Oracle: the run is one epoch of 32 steps x 2 scenes, so across the sittings (stopped by the clock, then by
    # --until-step) each scene is seen once.
    assert sorted(seen) == list(range(64))
    minutes = [float(r["train_minutes"]) for r in rows]
    assert minutes == sorted(minutes) and minutes[0] > 0  # one clock across the sittings
    for r in rows:
        assert int(r["images"]) == 2 * int(r["step"])
        for k in ("ar", "ar_vsd", "ar_mssd", "ar_mspd", "obj_iou", "frag_acc", "correct_share_median"):
            assert 0.0 <= float(r[k]) <= 1.0, k
    with Image.open(out / "learning_curve.png") as im:
        assert im.width > 500 and im.height > 300
    # Each later sitting started from the step where the one before stopped, not from scratch.
    versions = sorted((out / "lightning").iterdir())
    assert len(versions) == 3
    for version, start in zip(versions[1:], (stopped, mid)):
        events = EventAccumulator(str(version)).Reload()
        assert min(e.step for e in events.Scalars("train/loss")) >= start


def test_efficiency_study_runs_and_skips_measured_variants(tmp_path, monkeypatch, capsys, load_script):
    study = load_script("efficiency_study")
    monkeypatch.setattr(study, "TEST_SET", dict(study.TEST_SET, **SMALL_TEST_SET))
    monkeypatch.setattr(sys, "argv", ["efficiency_study.py"])
    out = tmp_path / "study"
    args = ["--out", str(out), "--minutes", "0.05", "--variant", "crop=--data.train_crop [32,32]",
            "--only", "baseline", "crop", *tiny(tmp_path)]
    assert study.main(args) == 0
    rows = read_csv(out / "study.csv")
    assert [r["variant"] for r in rows] == ["baseline", "crop"] and all(int(r["steps"]) >= 1 for r in rows)
    assert rows[1]["arguments"].startswith("--data.train_crop")
    capsys.readouterr()
    assert study.main(args) == 0
    assert capsys.readouterr().out.count("measured already") == 2
    with pytest.raises(SystemExit):
        study.main(["--out", str(out), "--only", "nonexistent"])


def test_fitter_study_scores_each_variant_per_seed(tmp_path, monkeypatch, capsys, load_script):
    from epos_lightning.experiments import train_for

    study = load_script("fitter_study")
    monkeypatch.setattr(study, "TEST_SET", dict(study.TEST_SET, **SMALL_TEST_SET))
    monkeypatch.setattr(sys, "argv", ["fitter_study.py"])
    extra = tiny(tmp_path)[1:]
    ckpt = train_for(str(study.ROOT / "configs" / "demo.yaml"), tmp_path / "run", extra, 3.0, 1000)
    out = tmp_path / "fit"
    only = ["config", "400 iterations, fixed"]
    assert study.main(["--ckpt", str(ckpt), "--out", str(out), "--seeds", "2", "--only", *only, "--", *extra]) == 0
    printed = capsys.readouterr().out
    with open(out / "fitter_study.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert [(r["variant"], r["seed"]) for r in rows] == [(v, s) for v in only for s in ("0", "1")]
    for r in rows:
        assert 0.0 <= float(r["ar"]) <= 1.0 and float(r["fit_s_per_image"]) > 0
    # The summary line of a variant: the mean over its seeds, and its lowest and highest AR.
    ars = [float(r["ar"]) for r in rows if r["variant"] == "config"]
    line = next(ln for ln in printed.splitlines() if ln.startswith("| config |"))
    cells = [c.strip() for c in line.strip("|").split("|")]
    assert cells[1] == "2" and float(cells[2]) == pytest.approx(sum(ars) / 2, abs=1e-4)
    assert (float(cells[-2]), float(cells[-1])) == (min(ars), max(ars))
    # A seed is a fixed sampler: scoring seed 0 again gives the same poses and scores.
    again = tmp_path / "again"
    assert study.main(["--ckpt", str(ckpt), "--out", str(again), "--only", "config", "--", *extra]) == 0
    with open(again / "fitter_study.csv", newline="") as f:
        (row,) = list(csv.DictReader(f))
    keys = ("ar", "ar_mssd", "ar_mspd", "correct_share_median")
    assert [row[k] for k in keys] == [rows[0][k] for k in keys]
    with pytest.raises(SystemExit):
        study.main(["--ckpt", str(ckpt), "--seeds", "0"])
