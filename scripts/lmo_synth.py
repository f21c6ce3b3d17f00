"""LM-O from its meshes alone, scored on the real images: train ``configs/lmo_synth.yaml``, estimate poses on the
real test images, score them by BOP19 (AR_MSSD, AR_MSPD: the images have no depth) and break the errors down.

    python scripts/lmo_synth.py [--preset cpu|gpu] --dataset DIR [--out DIR] [--scratch] [-- extra epos arguments]

Presets (the budgets of the issue; extra arguments after ``--`` override them):
  cpu  the config as it is: 320x240, n = 64, about 30 minutes of training on 2 cores (``trainer.max_time``);
  gpu  640x480, batch 8, 12 rendering workers, EGL rendering, about 8 minutes of training.
``--scratch`` trains the same network from random initialisation instead of the ImageNet weights (the
comparison the issue asks for). Steps are reused as in ``scripts/demo.py`` (``OUT/demo_state.json``).

Leaves in ``OUT``: TensorBoard logs, the checkpoint, ``results/`` (BOP19 CSV, per-image JSON, overlay grid of every
image with GT and estimates, scores JSON) and ``error_breakdown/`` (``scripts/error_breakdown.py``'s table).
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

from epos_lightning.errors import run_command
from epos_lightning.pipeline import error_breakdown, predict_and_score, report, train
from epos_lightning.utils import dataset_argument, read_json, split_extra_args, write_json_atomic

ROOT = Path(__file__).resolve().parents[1]

# The LM-O objects by obj_id (BOP names).
LMO_NAMES = {1: "ape", 5: "can", 6: "cat", 8: "driller", 9: "duck", 10: "eggbox", 11: "glue", 12: "holepuncher"}

PRESETS = {
    "cpu": [],
    "gpu": ["--trainer.accelerator", "gpu", "--trainer.max_time", "00:00:08:00", "--trainer.max_steps", "4000",
            "--data.train_samples", "32000", "--trainer.val_check_interval", "2000", "--data.image_width", "640",
            "--data.image_height", "480", "--data.batch_size", "8",
            "--data.num_workers", "12"],
}


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    own, extra = split_extra_args(argv)
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--preset", choices=sorted(PRESETS), default="cpu")
    p.add_argument("--dataset", default=None,
                   help="the BOP dataset to score on (its test split and models/); default $EPOS_LMO_DEV")
    p.add_argument("--config", default=str(ROOT / "configs" / "lmo_synth.yaml"))
    p.add_argument("--out", type=Path, default=None, help="default: outputs/lmo_synth_<preset>[_scratch]")
    p.add_argument("--scratch", action="store_true", help="no ImageNet weights: random initialisation")
    a = p.parse_args(own)
    sys.argv[1:] = []
    a.dataset = dataset_argument(a.dataset)
    if a.preset == "gpu":
        os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
    name = f"lmo_synth_{a.preset}" + ("_scratch" if a.scratch else "")
    out = (a.out or ROOT / "outputs" / name).resolve()
    out.mkdir(parents=True, exist_ok=True)
    args = [*PRESETS[a.preset], "--data.objects", str(a.dataset / "models"), "--data.val_source", str(a.dataset),
            *(["--model.backbone_weights", "null"] if a.scratch else []), *extra]
    state_path = out / "demo_state.json"
    state = read_json(state_path) if state_path.is_file() else {}
    trained = train(a.config, out, args, state)
    res = state.get("results")
    if not res or res.get("checkpoint") != trained["checkpoint"]:
        res = predict_and_score(a.config, out / "results", a.dataset, args, trained, dataset_name="lmo",
                                names=LMO_NAMES)
        state["results"] = res
        write_json_atomic(state_path, state)
    error_breakdown(Path(trained["checkpoint"]), a.dataset, a.config, args, out / "error_breakdown")
    print(report(state, out, title=f"LM-O from meshes ({name})"))
    return 0


if __name__ == "__main__":
    sys.exit(run_command(main))
