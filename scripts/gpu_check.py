"""The GPU check: one script, at most about 10 minutes on one GPU, one table at the end.

    python scripts/gpu_check.py [--out outputs/gpu_check] [--steps fitter,train,render,lmo] [--train-minutes 2]
                                [--lmo-minutes 2] [--total-minutes 9.5] [--dataset DIR] [--device cuda|cpu]

Steps (each a subprocess of a script of ``scripts/``, its output in ``OUT/<step>.log``):

  fitter  ``bench_fitting.py`` on the public PnP set: ours on CUDA against PoseLib on one CPU thread (throughput
          ratio = PoseLib's CPU seconds / our wall seconds, and both accuracies);
  train   ``efficiency_study.py``: the demo recipe at the paper's 640x480 on the GPU (EGL rendering, 12 workers) for
          ``--train-minutes``, then scored on the demo test set: training images/s and AR;
  render  ``bench_data.py`` with ``PYOPENGL_PLATFORM=egl``: GT maps per image and samples/s;
  lmo     ``lmo_synth.py --preset gpu`` with ``--lmo-minutes`` of training: AR_MSSD / AR_MSPD on the real images.

Run it from the repository root on a machine with CUDA (it refuses to start without one) and copy the table into
the README with the card's name, which the table's first line gives. A step gets at most what is left of
``--total-minutes`` (one that cannot start in time says so), and the table so far is written to
``OUT/gpu_check.txt`` after every step, so a check stopped from outside keeps its figures. ``--device cpu`` runs
the same steps without a GPU (ours on the CPU, the rendering platform of ``PYOPENGL_PLATFORM``, the LM-O CPU
preset): a check of this script on any machine, with CPU figures.
"""

from __future__ import annotations

import argparse
import os
import re
import subprocess
import sys
import time
from pathlib import Path

from epos_lightning.errors import run_command
from epos_lightning.utils import dataset_argument, max_time_string, read_csv, read_json, write_text_atomic

ROOT = Path(__file__).resolve().parents[1]
STEPS = ("fitter", "train", "render", "lmo")


class Check:
    """The steps of one check: a shared deadline, and the table so far in ``OUT/gpu_check.txt`` after every step
    (so that a check stopped from outside still leaves the figures it has)."""

    def __init__(self, out: Path, total_minutes: float, first_row: tuple[str, str]):
        self.out, self.deadline, self.rows = out, time.monotonic() + 60.0 * total_minutes, [first_row]

    def run(self, name: str, cmd: list[str], env: dict | None = None, timeout_s: float = 600) -> str:
        """Run one step (at most ``timeout_s`` and what is left of the deadline), its output written to
        ``OUT/<name>.log``; returns the output ('' when it failed, timed out or was not started)."""
        left = self.deadline - time.monotonic() - 10.0  # the table's own seconds
        if left < 30.0:
            print(f"--- {name}: not started, {max(left, 0):.0f} s left of --total-minutes", flush=True)
            return ""
        timeout_s = min(timeout_s, left)
        log = self.out / f"{name}.log"
        t = time.perf_counter()
        print(f"--- {name} (at most {timeout_s:.0f} s): {' '.join(cmd)}", flush=True)
        try:
            r = subprocess.run(cmd, cwd=ROOT, env={**os.environ, **(env or {})}, capture_output=True, text=True,
                               timeout=timeout_s)
            text, ok = r.stdout + r.stderr, r.returncode == 0
        except subprocess.TimeoutExpired as e:
            text, ok = f"{_text(e.stdout)}{_text(e.stderr)}\ntimed out after {timeout_s:.0f} s", False
        write_text_atomic(log, text)
        print(f"    {'done' if ok else 'FAILED'} in {time.perf_counter() - t:.0f} s (log: {log})", flush=True)
        return text if ok else ""

    def add(self, rows: list[tuple[str, str]]) -> None:
        self.rows += rows
        write_text_atomic(self.out / "gpu_check.txt", self.table() + "\n")

    def table(self) -> str:
        width = max(len(k) for k, _ in self.rows)
        return "\n".join(f"{k:<{width}}  {v}" for k, v in self.rows)


def _text(b) -> str:
    return b.decode(errors="replace") if isinstance(b, bytes) else (b or "")


def table_row(text: str, name: str) -> list[str] | None:
    """The cells of the first Markdown table row whose first cell is ``name``."""
    for line in text.splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if cells and cells[0] == name:
            return cells
    return None


def fitter_figures(text: str, device: str) -> list[tuple[str, str]]:
    """From ``bench_fitting.py``'s table (method, MSPD<10px, MSSD<0.1d, AR_MSPD, AR_MSSD, time med, wall total s,
    CPU total s, ...): PoseLib's CPU seconds over ours (wall seconds on CUDA, CPU seconds on the CPU)."""
    ours, poselib = table_row(text, f"ours_default_{device}"), table_row(text, "poselib_400")
    if not ours or not poselib:
        return [(f"fitter on {device} vs PoseLib on 1 CPU thread", "n/a (see fitter.log)")]
    ratio = float(poselib[7]) / float(ours[6] if device == "cuda" else ours[7])
    return [(f"fitter throughput, ours {device} / PoseLib CPU (public set)", f"{ratio:.1f}x"),
            (f"  AR_MSPD / AR_MSSD, ours {device}", f"{ours[3]} / {ours[4]}"),
            ("  AR_MSPD / AR_MSSD, PoseLib", f"{poselib[3]} / {poselib[4]}")]


def train_figures(text: str, study: Path, minutes: float) -> list[tuple[str, str]]:
    """From ``efficiency_study.py``'s ``study.csv``: training images/s and the scores of its last row."""
    rows = read_csv(study) if text else []
    if not rows:
        return [("training", "n/a (see train.log)")]
    r = rows[-1]
    return [("training images/s (demo recipe, 640x480, windows 320x256)", f"{int(r['images']) / (60 * minutes):.1f}"),
            (f"  AR / AR_MSSD / AR_MSPD after {minutes:g} min ({r['steps']} steps)",
             f"{r['ar']} / {r['ar_mssd']} / {r['ar_mspd']}"),
            ("  object IoU / fragment accuracy", f"{r['obj_iou']} / {r['frag_acc']}")]


def render_figures(text: str, platform: str) -> list[tuple[str, str]]:
    """From ``bench_data.py``'s samples/s table: the ``SyntheticScenes`` rows."""
    rows = [(f"{platform} SyntheticScenes 640x480, {m[1]} object(s), {m[2]} worker(s), samples/s", m[3])
            for m in (re.match(r"\s*SyntheticScenes \|\s*(\d+) \|\s*(\d+) \|\s*([\d.]+)", line)
                      for line in text.splitlines()) if m]
    return rows or [(f"{platform} rendering", "n/a (see render.log)")]


def lmo_figures(text: str, state: Path, preset: str) -> list[tuple[str, str]]:
    """From ``lmo_synth.py``'s ``demo_state.json``: steps, training images/s, AR_MSSD and AR_MSPD."""
    if not text or not state.is_file():
        return [(f"LM-O {preset} preset", "n/a (see lmo.log)")]
    s = read_json(state)
    sc, tr = s["results"]["scores"], s["train"]
    return [(f"LM-O {preset} preset: {tr['steps']} steps, training images/s", f"{tr['images_per_s']:.1f}"),
            ("  AR_MSSD / AR_MSPD on the 20 real images", f"{sc['ar_mssd']:.3f} / {sc['ar_mspd']:.3f}")]


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--out", type=Path, default=ROOT / "outputs" / "gpu_check")
    p.add_argument("--steps", default=",".join(STEPS), help=f"comma list of {', '.join(STEPS)}")
    p.add_argument("--train-minutes", type=float, default=2.0)
    p.add_argument("--lmo-minutes", type=float, default=2.0)
    p.add_argument("--total-minutes", type=float, default=9.5,
                   help="the whole check's limit: a step gets at most what is left of it")
    p.add_argument("--device", choices=("cuda", "cpu"), default="cuda",
                   help="cpu: the same steps without a GPU (the LM-O CPU preset, the platform of "
                        "PYOPENGL_PLATFORM): a check of this script, not of a GPU")
    p.add_argument("--dataset", default=None,
                   help="the LM-O development subset (BOP layout) for the lmo step; default $EPOS_LMO_DEV")
    a = p.parse_args(argv)
    steps = [s.strip() for s in a.steps.split(",") if s.strip()]
    bad = [s for s in steps if s not in STEPS]
    if bad:
        p.error(f"--steps: unknown {bad} (known: {', '.join(STEPS)})")
    for flag in ("train_minutes", "lmo_minutes", "total_minutes"):
        if not getattr(a, flag) > 0:
            p.error(f"--{flag.replace('_', '-')}: expected minutes > 0, got {getattr(a, flag)}")
    if "lmo" in steps:
        a.dataset = dataset_argument(a.dataset)
    import torch

    gpu = a.device == "cuda"
    if gpu and not torch.cuda.is_available():
        print("error: gpu_check: no CUDA device is visible; run it on a machine with a GPU (--device cpu checks "
              "the script itself on the CPU)", file=sys.stderr)
        return 2
    out = a.out.resolve()
    out.mkdir(parents=True, exist_ok=True)
    py = sys.executable
    platform = "egl" if gpu else os.environ.get("PYOPENGL_PLATFORM", "osmesa")
    gl = {"PYOPENGL_PLATFORM": platform}
    check = Check(out, a.total_minutes, ("device", torch.cuda.get_device_name(0) if gpu else "CPU (--device cpu)"))
    if "fitter" in steps:
        text = check.run("fitter", [py, "scripts/bench_fitting.py", "--methods", "ours,poselib", "--ours-variants",
                                    "default", "--repeat", "3", "--fresh", "0", "--threads", "1"], timeout_s=240)
        check.add(fitter_figures(text, a.device))
    if "train" in steps:  # on 2 CPU cores, scoring a barely trained network at 640x480 takes minutes
        name = f"demo recipe at 640x480 on the {'GPU' if gpu else 'CPU'}"
        variant = (f"{name}=--trainer.accelerator {'gpu' if gpu else 'cpu'} --data.image_width 640 "
                   f"--data.image_height 480 --data.train_crop [320,256] --data.num_workers {12 if gpu else 2}")
        text = check.run("train", [py, "scripts/efficiency_study.py", "--minutes", str(a.train_minutes), "--out",
                                   str(out / "train"), "--variant", variant, "--only", name], env=gl,
                         timeout_s=60 * a.train_minutes + (240 if gpu else 900))
        check.add(train_figures(text, out / "train" / "study.csv", a.train_minutes))
    if "render" in steps:
        text = check.run("render", [py, "scripts/bench_data.py", "--images", "24"], env=gl, timeout_s=240)
        check.add(render_figures(text, platform))
    if "lmo" in steps:
        preset = "gpu" if gpu else "cpu"
        text = check.run("lmo", [py, "scripts/lmo_synth.py", "--preset", preset, "--dataset", str(a.dataset),
                                 "--out", str(out / "lmo"), "--",
                                 "--trainer.max_time", max_time_string(60 * a.lmo_minutes)],
                         env=gl, timeout_s=60 * a.lmo_minutes + 300)
        check.add(lmo_figures(text, out / "lmo" / "demo_state.json", preset))
    print("\n" + check.table())
    print(f"(also in {out / 'gpu_check.txt'})")
    return 0


if __name__ == "__main__":
    sys.exit(run_command(main))
