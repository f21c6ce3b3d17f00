"""The fragment ablation on a tiny budget: every n trains (the config's own n reuses the demo's model), each
network is scored with and without regression, and the table and JSON hold one row per (n, regression)."""

import json
import sys
from pathlib import Path

import pytest
import yaml

CONFIG_N = yaml.safe_load((Path(__file__).resolve().parents[1] / "configs" / "demo.yaml").read_text())["data"][
    "num_fragments"]

pytestmark = pytest.mark.render


def test_ablation_reuses_the_demo_model_and_writes_the_table(tmp_path, monkeypatch, capsys, load_script):
    demo = load_script("demo")
    ablate = load_script("ablate_fragments")
    small = dict(demo.TEST_SET, num_scenes=1, images_per_scene=2, width=160, height=120, distance_mm=(250.0, 400.0))
    monkeypatch.setattr(demo, "TEST_SET", small)
    monkeypatch.setattr(ablate, "TEST_SET", small)
    monkeypatch.setattr(sys, "argv", ["ablate_fragments.py"])
    tiny = ["--", "--data.image_width", "64", "--data.image_height", "48", "--trainer.max_steps", "2",
            "--data.train_samples", "4", "--data.batch_size", "2", "--data.val_samples", "2",
            "--data.num_workers", "0", "--trainer.val_check_interval", "2", "--model.fit.max_iterations", "30",
            "--model.pose_val_images", "2", "--data.fragment_cache_dir", str(tmp_path / "cache")]
    assert demo.main(["--out", str(tmp_path / "demo"), *tiny]) == 0
    demo_ckpt = json.loads((tmp_path / "demo" / "demo_state.json").read_text())["train"]["checkpoint"]
    capsys.readouterr()

    out = tmp_path / "ablation"
    assert ablate.main(["--out", str(out), "--demo-out", str(tmp_path / "demo"), "--fragments", "1", str(CONFIG_N),
                        *tiny]) == 0
    printed = capsys.readouterr().out
    rows = json.loads((out / "ablation.json").read_text())["rows"]
    assert [(r["n"], r["regression"]) for r in rows] == [(1, True), (1, False), (CONFIG_N, True), (CONFIG_N, False)]
    assert all(r["steps"] == 2 for r in rows)  # the same budget for every n
    own = json.loads((out / f"n{CONFIG_N}" / "demo_state.json").read_text())
    assert own["train"]["checkpoint"] == demo_ckpt  # the config's own n: the demo's model, not trained again
    n1 = json.loads((out / "n1" / "demo_state.json").read_text())
    assert n1["train"]["checkpoint"] != demo_ckpt and "n1" in n1["train"]["checkpoint"]
    table = (out / "ablation.md").read_text()
    assert table.strip() in printed and table.count("\n") == 2 + len(rows)
