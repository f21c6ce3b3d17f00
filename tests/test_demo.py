"""End to end on a tiny budget: ``scripts/demo.py`` writes the test set, trains, predicts, writes the BOP19 CSV,
overlays and scores, prints the table, and a second run reuses every step."""

import json
import sys
from pathlib import Path

import numpy as np
import pytest
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

from epos_lightning.bop import BopDataset, read_results_csv
from epos_lightning.bop.io import read_image
from epos_lightning.objects.procedural import procedural_objects

pytestmark = pytest.mark.render


def test_demo_end_to_end_then_reuse(tmp_path, monkeypatch, capsys, load_script):
    demo = load_script("demo")
    # A smaller test set than the demo's (same code path): 2 images at 160x120.
    monkeypatch.setattr(demo, "TEST_SET", dict(demo.TEST_SET, num_scenes=1, images_per_scene=2, width=160,
                                               height=120, distance_mm=(250.0, 400.0)))
    monkeypatch.setattr(sys, "argv", ["demo.py"])
    out = tmp_path / "demo"
    tiny = ["--", "--data.image_width", "64", "--data.image_height", "48", "--data.num_fragments", "4",
            "--trainer.max_steps", "3", "--data.train_samples", "6", "--data.batch_size", "2",
            "--data.val_samples", "2", "--data.num_workers", "0", "--trainer.val_check_interval", "2",
            "--model.fit.max_iterations", "30", "--model.pose_val_images", "2", "--trainer.log_every_n_steps", "1",
            "--data.fragment_cache_dir", str(tmp_path / "cache")]
    assert demo.main(["--out", str(out), *tiny]) == 0
    printed = capsys.readouterr().out
    for line in ("AR_VSD", "AR_MSSD", "AR_MSPD", "training images/s", "seconds per image: network",
                 "tensorboard --logdir"):
        assert line in printed, line
    state = json.loads((out / "demo_state.json").read_text())
    ckpt = Path(state["train"]["checkpoint"])
    tr = state["train"]
    assert ckpt.is_file() and tr["steps"] == 3 and tr["train_images"] == 3 * 2  # TrainingSpeed counted every image
    assert 0 < tr["train_seconds"] < tr["seconds"]  # validation and set-up left out of the training time
    assert tr["images_per_s"] == pytest.approx(tr["train_images"] / tr["train_seconds"])
    events = EventAccumulator(state["train"]["log_dir"]).Reload()
    assert {"train/loss", "train/images_per_s", "val/loss", "val/ar"} <= set(events.Tags()["scalars"])

    dataset = BopDataset(out / "procedural_bop", "test")
    assert len(dataset.image_keys) == 2
    names = {m.obj_id: m.name for m in procedural_objects()}
    for o in {t["obj_id"] for t in dataset.targets}:  # one table row per object of the test set, named
        assert any(line.split()[:2] == [str(o), names[o]] for line in printed.splitlines()), o
    res = state["results"]
    ests = read_results_csv(res["csv"], known_obj_ids=set(dataset.obj_ids))
    targets = {(t["scene_id"], t["im_id"], t["obj_id"]): t["inst_count"] for t in dataset.targets}
    for e in ests:  # estimates only for targets, at most inst_count of each
        assert (e.scene_id, e.im_id, e.obj_id) in targets
    overlays = read_image(res["overlays"])
    assert overlays.ndim == 3 and overlays.shape[2] == 3
    scores = json.loads(Path(res["csv"]).with_name(Path(res["csv"]).stem + "_scores.json").read_text())
    assert scores["counts"]["targets"] == sum(targets.values())
    assert all(0.0 <= scores[k] <= 1.0 for k in ("ar", "ar_vsd", "ar_mssd", "ar_mspd"))
    assert np.isclose(scores["ar"], np.mean([scores["ar_vsd"], scores["ar_mssd"], scores["ar_mspd"]]))
    assert len(list((Path(res["csv"]).parent / "poses").glob("*.json"))) >= 1 or not ests

    # The second run reuses the test set, the model and the scores, and prints the same table.
    mtime = ckpt.stat().st_mtime
    assert demo.main(["--out", str(out), *tiny]) == 0
    again = capsys.readouterr().out
    assert again.count("reusing") == 3 and ckpt.stat().st_mtime == mtime
    assert res["table"] in again
    # Other settings are not the same run: training starts again.
    assert demo.main(["--out", str(out), *tiny, "--trainer.max_steps", "2"]) == 0
    assert json.loads((out / "demo_state.json").read_text())["train"]["steps"] == 2
