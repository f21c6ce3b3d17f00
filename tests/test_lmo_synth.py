"""scripts/lmo_synth.py on a tiny budget: trains from the LM-O meshes, predicts on the 20 real images, scores them
without depth (AR_MSSD and AR_MSPD only, VSD said to need depth) and writes the error breakdown."""

import json
import sys
from pathlib import Path

import pytest

pytestmark = pytest.mark.render


def test_lmo_synth_tiny_run(tmp_path, lmo_dev, monkeypatch, capsys, load_script):
    pytest.importorskip("timm")
    monkeypatch.setattr(sys, "argv", ["lmo_synth.py"])
    script = load_script("lmo_synth")
    out = tmp_path / "run"
    assert script.main(["--dataset", str(lmo_dev), "--out", str(out), "--",
                        "--data.image_width", "64", "--data.image_height", "48", "--data.num_fragments", "4",
                        "--trainer.max_steps", "2", "--data.train_samples", "4", "--data.batch_size", "2",
                        "--data.num_workers", "0", "--trainer.val_check_interval", "2",
                        "--model.pose_val_images", "2", "--model.fit.max_iterations", "20",
                        "--data.fragment_cache_dir", str(tmp_path / "cache")]) == 0
    printed = capsys.readouterr().out
    assert "eggbox (symmetric)" in printed and "glue (symmetric)" in printed and "driller" in printed
    state = json.loads((out / "demo_state.json").read_text())
    scores = state["results"]["scores"]
    assert scores["errors_computed"] == ["mssd", "mspd"] and scores["ar"] is None and scores["ar_vsd"] is None
    assert any("depth" in n for n in scores["notes"])
    assert scores["counts"]["images"] == 20
    assert Path(state["results"]["overlays"]).is_file()
    assert (out / "error_breakdown" / "error_breakdown.md").is_file()
