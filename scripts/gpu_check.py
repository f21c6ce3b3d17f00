"""The GPU check: one script, at most about 10 minutes on one GPU, one table at the end.

    python scripts/gpu_check.py [--out outputs/gpu_check] [--steps fitter,train,egl,lmo] [--train-minutes 2.5]
                                [--lmo-minutes 3] [--dataset DIR]

Steps (each a subprocess of a script of ``scripts/``, its output in ``OUT/<step>.log``):

  fitter  ``bench_fitting.py`` on the public PnP set: ours on CUDA against PoseLib on one CPU thread (throughput
          ratio = PoseLib's CPU seconds / our wall seconds, and both accuracies);
  train   ``efficiency_study.py``: the demo recipe at the paper's 640x480 on the GPU (EGL rendering, 12 workers) for
          ``--train-minutes``, then scored on the demo test set: training images/s and AR;
  egl     ``bench_data.py`` with ``PYOPENGL_PLATFORM=egl``: GT maps per image and samples/s;
  lmo     ``lmo_synth.py --preset gpu`` with ``--lmo-minutes`` of training: AR_MSSD / AR_MSPD on the real images.

Run it from the repository root on a machine with CUDA (it refuses to start without one) and copy the table into
the README with the card's name, which the table's first line gives.
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import re
import subprocess
import sys
import time
from pathlib import Path

from epos_lightning.errors import run_command
from epos_lightning.utils import dataset_argument

ROOT = Path(__file__).resolve().parents[1]
STEPS = ("fitter", "train", "egl", "lmo")


def run_step(name: str, cmd: list[str], out: Path, env: dict | None = None, timeout_s: float = 600) -> str:
    """Run one step, tee its output to ``OUT/<name>.log``; returns the output ('' when it failed)."""
    log = out / f"{name}.log"
    t = time.perf_counter()
    print(f"--- {name}: {' '.join(cmd)}", flush=True)
    try:
        r = subprocess.run(cmd, cwd=ROOT, env={**os.environ, **(env or {})}, capture_output=True, text=True,
                           timeout=timeout_s)
        text, ok = r.stdout + r.stderr, r.returncode == 0
    except subprocess.TimeoutExpired as e:
        text, ok = f"{e.stdout or ''}{e.stderr or ''}\ntimed out after {timeout_s:.0f} s", False
    log.write_text(text)
    print(f"    {'done' if ok else 'FAILED'} in {time.perf_counter() - t:.0f} s (log: {log})", flush=True)
    return text if ok else ""


def table_row(text: str, name: str) -> list[str] | None:
    """The cells of the Markdown table row whose first cell is ``name``."""
    for line in text.splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if cells and cells[0] == name:
            return cells
    return None


def fitter_figures(text: str) -> list[tuple[str, str]]:
    ours, poselib = table_row(text, "ours_default_cuda"), table_row(text, "poselib_400")
    if not ours or not poselib:
        return [("fitter on CUDA vs PoseLib on 1 CPU thread", "n/a (see fitter.log)")]
    ratio = float(poselib[7]) / float(ours[6])  # PoseLib CPU total s / our wall total s
    return [("fitter throughput, ours CUDA / PoseLib CPU (public set)", f"{ratio:.1f}x"),
            ("  AR_MSPD / AR_MSSD, ours CUDA", f"{ours[3]} / {ours[4]}"),
            ("  AR_MSPD / AR_MSSD, PoseLib", f"{poselib[3]} / {poselib[4]}")]


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--out", type=Path, default=ROOT / "outputs" / "gpu_check")
    p.add_argument("--steps", default=",".join(STEPS), help=f"comma list of {', '.join(STEPS)}")
    p.add_argument("--train-minutes", type=float, default=2.5)
    p.add_argument("--lmo-minutes", type=float, default=3.0)
    p.add_argument("--dataset", default=None,
                   help="the LM-O development subset (BOP layout) for the lmo step; default $EPOS_LMO_DEV")
    a = p.parse_args(argv)
    steps = [s.strip() for s in a.steps.split(",") if s.strip()]
    bad = [s for s in steps if s not in STEPS]
    if bad:
        p.error(f"--steps: unknown {bad} (known: {', '.join(STEPS)})")
    if "lmo" in steps:
        a.dataset = dataset_argument(a.dataset)
    import torch

    if not torch.cuda.is_available():
        print("error: gpu_check: no CUDA device is visible; run it on a machine with a GPU", file=sys.stderr)
        return 2
    out = a.out.resolve()
    out.mkdir(parents=True, exist_ok=True)
    py = sys.executable
    rows = [("device", torch.cuda.get_device_name(0))]
    egl = {"PYOPENGL_PLATFORM": "egl"}
    if "fitter" in steps:
        text = run_step("fitter", [py, "scripts/bench_fitting.py", "--methods", "ours,poselib", "--ours-variants",
                                   "default", "--repeat", "3", "--fresh", "0", "--threads", "1"], out, timeout_s=240)
        rows += fitter_figures(text)
    if "train" in steps:
        variant = ("demo recipe at 640x480 on the GPU=--trainer.accelerator gpu --data.image_width 640 "
                   "--data.image_height 480 --data.train_crop [320,256] --data.num_workers 12")
        text = run_step("train", [py, "scripts/efficiency_study.py", "--minutes", str(a.train_minutes), "--out",
                                  str(out / "train"), "--variant", variant, "--only",
                                  "demo recipe at 640x480 on the GPU"], out, env=egl,
                        timeout_s=60 * a.train_minutes + 240)
        study = out / "train" / "study.csv"
        if text and study.is_file():
            with open(study, newline="") as f:
                r = list(csv.DictReader(f))[-1]
            rows += [("training images/s (demo recipe, 640x480, windows 320x256)",
                      f"{int(r['images']) / (60 * a.train_minutes):.1f}"),
                     (f"  AR / AR_MSSD / AR_MSPD after {a.train_minutes:g} min ({r['steps']} steps)",
                      f"{r['ar']} / {r['ar_mssd']} / {r['ar_mspd']}"),
                     ("  object IoU / fragment accuracy", f"{r['obj_iou']} / {r['frag_acc']}")]
        else:
            rows.append(("training on the GPU", "n/a (see train.log)"))
    if "egl" in steps:
        text = run_step("egl", [py, "scripts/bench_data.py", "--images", "24"], out, env=egl, timeout_s=240)
        found = False
        for line in text.splitlines():
            m = re.match(r"\s*SyntheticScenes \|\s*(\d+) \|\s*(\d+) \|\s*([\d.]+)", line)
            if m:
                rows.append((f"EGL SyntheticScenes 640x480, {m[1]} object(s), {m[2]} worker(s), samples/s", m[3]))
                found = True
        if not found:
            rows.append(("EGL rendering", "n/a (see egl.log)"))
    if "lmo" in steps:
        lmo_out = out / "lmo"
        text = run_step("lmo", [py, "scripts/lmo_synth.py", "--preset", "gpu", "--dataset", str(a.dataset),
                                "--out", str(lmo_out), "--", "--trainer.max_time",
                                f"00:00:{int(a.lmo_minutes):02d}:{int(60 * (a.lmo_minutes % 1)):02d}"],
                        out, env=egl, timeout_s=60 * a.lmo_minutes + 300)
        state = lmo_out / "demo_state.json"
        if text and state.is_file():
            s = json.loads(state.read_text())
            sc, tr = s["results"]["scores"], s["train"]
            rows += [(f"LM-O GPU preset: {tr['steps']} steps, training images/s", f"{tr['images_per_s']:.1f}"),
                     ("  AR_MSSD / AR_MSPD on the 20 real images", f"{sc['ar_mssd']:.3f} / {sc['ar_mspd']:.3f}")]
        else:
            rows.append(("LM-O GPU preset", "n/a (see lmo.log)"))
    width = max(len(k) for k, _ in rows)
    print("\n" + "\n".join(f"{k:<{width}}  {v}" for k, v in rows))
    return 0


if __name__ == "__main__":
    sys.exit(run_command(main))
