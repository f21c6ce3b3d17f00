"""A learning curve that can be extended: one training run, scored at roughly doubling step counts.

    python scripts/learning_curve.py --config configs/demo.yaml --budget-minutes 120 [--resume] [--out DIR]
                                     [--dataset DIR] [--first-step 125] [--horizon-steps 64000] [--until-step N]
                                     [-- extra `epos fit` arguments]

Trains ``--config`` (plus the extra arguments) for ``--budget-minutes`` of training time and saves a checkpoint at
steps ``first_step * 2^k``; then scores every new checkpoint on the test set (default: the demo's, written to
``OUT/procedural_bop`` as ``make demo`` writes it; ``--dataset`` takes any BOP dataset of the config's objects):
BOP19 AR, AR_VSD, AR_MSSD, AR_MSPD, object IoU, fragment accuracy and the median share of correct correspondences
per target (``epos_lightning.inference.breakdown``), against training images seen and training minutes. Writes
``OUT/learning_curve.csv`` and ``OUT/learning_curve.png`` (AR and the pixel metrics against images seen, log x).

``--resume`` continues the run in ``OUT`` from its newest checkpoint (the same config and arguments, else it is
refused) for another ``--budget-minutes``, so a curve grows across sittings; the training clock, the optimiser and
the data stream go on where they stopped. A checkpoint is also written every ``--save-minutes`` and at the end, so
an interrupted sitting loses at most that much. ``--until-step N`` ends the sitting at step N if the budget lasts
that long (e.g. at the next point of the curve, whatever the machine's speed that day).

The learning rate follows the config's schedule over ``--horizon-steps`` (not over the budget, which changes from
sitting to sitting): with the default horizon it stays near its peak, so each point is a snapshot of a run that
goes on, not the annealed end of a run of that length. Validation inside the run is off; the curve is the
validation.
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

from epos_lightning.bop import BopDataset
from epos_lightning.data.synthesize import DEMO_TEST_SET, ensure_bop_dataset
from epos_lightning.errors import run_command
from epos_lightning.experiments import CURVE_COLUMNS as COLUMNS
from epos_lightning.experiments import curve_steps, format_value, score_checkpoints, train_for
from epos_lightning.objects.procedural import procedural_objects
from epos_lightning.utils import (
    read_csv,
    read_json,
    settings_digest,
    split_extra_args,
    write_csv_atomic,
    write_json_atomic,
)

ROOT = Path(__file__).resolve().parents[1]
TEST_SET = DEMO_TEST_SET


def read_rows(path: Path) -> list[dict]:
    return [{k: (int(v) if k in ("step", "images") else (float(v) if v not in ("", "n/a") else None))
             for k, v in r.items()} for r in read_csv(path)]


def write_rows(path: Path, rows: list[dict]) -> None:
    write_csv_atomic(path, COLUMNS, [{k: "" if r[k] is None else (r[k] if isinstance(r[k], int) else f"{r[k]:.5f}")
                                      for k in COLUMNS} for r in sorted(rows, key=lambda r: r["step"])])


def plot(rows: list[dict], path: Path, title: str) -> None:
    """AR (left) and the pixel metrics (right) against training images seen, log x; written atomically."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = sorted(rows, key=lambda r: r["step"])
    x = [r["images"] for r in rows]
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.2))
    for ax, keys, label in ((axes[0], ("ar", "ar_vsd", "ar_mssd", "ar_mspd"), "BOP19 average recall"),
                            (axes[1], ("obj_iou", "frag_acc", "correct_share_median"), "pixel metrics")):
        for k in keys:
            ys = [float("nan") if r[k] is None else 100.0 * r[k] for r in rows]
            ax.plot(x, ys, marker="o", label=k, linewidth=2.0 if k == "ar" else 1.2)
        ax.set_xscale("log")
        ax.set_xlabel("training images seen")
        ax.set_ylabel(f"{label} (%)")
        ax.grid(True, which="both", alpha=0.3)
        ax.legend()
    top = axes[0].secondary_xaxis("top", functions=(lambda v: v, lambda v: v))
    ticks = []  # from the last point back, those at least a factor 1.3 apart (closer labels overlap)
    for v, r in sorted(zip(x, rows), key=lambda t: -t[0]):
        if not ticks or ticks[-1][0] >= 1.3 * v:
            ticks.append((v, f"{r['train_minutes']:.0f}"))
    top.set_ticks([v for v, _ in ticks], labels=[t for _, t in ticks], fontsize=7)
    top.set_xlabel("training minutes")
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    tmp = path.with_name(path.stem + ".tmp.png")
    fig.savefig(tmp, dpi=110)
    plt.close(fig)
    os.replace(tmp, path)


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    own, extra = split_extra_args(argv)
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--config", default=str(ROOT / "configs" / "demo.yaml"))
    p.add_argument("--budget-minutes", type=float, required=True, help="training time of this sitting")
    p.add_argument("--resume", action="store_true", help="continue the run in --out")
    p.add_argument("--out", type=Path, default=ROOT / "outputs" / "learning_curve")
    p.add_argument("--dataset", type=Path, default=None,
                   help="a BOP dataset with a 'test' split (default: the demo's test set, written to OUT)")
    p.add_argument("--first-step", type=int, default=125, help="the first point; then every doubling")
    p.add_argument("--horizon-steps", type=int, default=64000, help="length of the learning-rate schedule")
    p.add_argument("--save-minutes", type=float, default=10.0, help="a resume checkpoint at least this often")
    p.add_argument("--until-step", type=int, default=None, metavar="N",
                   help="end this sitting at step N at the latest (the budget still bounds it)")
    a = p.parse_args(own)
    if not a.budget_minutes >= 0:
        p.error(f"--budget-minutes: expected minutes >= 0, got {a.budget_minutes}")
    if a.first_step < 1 or a.horizon_steps < a.first_step:
        p.error(f"--first-step/--horizon-steps: need 1 <= first ({a.first_step}) <= horizon ({a.horizon_steps})")
    if a.until_step is not None and not 1 <= a.until_step <= a.horizon_steps:
        p.error(f"--until-step: expected a step in 1..{a.horizon_steps} (the horizon), got {a.until_step}")
    if not Path(a.config).is_file():
        p.error(f"--config: {a.config}: file not found")
    if a.dataset is not None and not (a.dataset / "test").is_dir():
        p.error(f"--dataset: {a.dataset / 'test'}: no such folder (a BOP dataset with a 'test' split)")
    sys.argv[1:] = []  # LightningCLI gets its arguments from us
    out = a.out.resolve()
    state_path = out / "curve_state.json"
    digest = settings_digest(Path(a.config).read_text(), extra, a.first_step, a.horizon_steps)
    state = read_json(state_path) if state_path.is_file() else None
    ckpt_dir = out / "checkpoints"
    resume, resumed_step, trained_s = None, 0, 0.0
    if state is not None:
        if not a.resume:
            p.error(f"--out: {out} holds a learning curve already; --resume extends it, or choose another --out")
        if state["digest"] != digest:
            p.error(f"--resume: the run in {out} was made with other settings (config {state['config']}, "
                    f"arguments {state['extra']}, first step {state['first_step']}, horizon {state['horizon']})")
        found = {j.with_suffix(".ckpt"): read_json(j) for j in ckpt_dir.glob("*.json")
                 if j.with_suffix(".ckpt").is_file()}
        if found:
            resume = max(found, key=lambda c: (found[c]["step"], c))  # a tie: the step_ checkpoint, as before
            resumed_step, trained_s = found[resume]["step"], found[resume]["train_seconds"]
    elif a.resume:
        p.error(f"--resume: no learning curve in {out} to extend")
    out.mkdir(parents=True, exist_ok=True)
    write_json_atomic(state_path, {"digest": digest, "config": a.config, "extra": extra,
                                   "first_step": a.first_step, "horizon": a.horizon_steps})
    dataset = a.dataset.resolve() if a.dataset is not None else out / "procedural_bop"
    if a.dataset is None and ensure_bop_dataset(dataset, procedural_objects(), **TEST_SET):
        print(f"wrote the demo's test set to {dataset}")
    BopDataset(dataset, "test")  # refuses a broken dataset before any training

    steps = curve_steps(a.first_step, a.horizon_steps)
    if a.until_step is not None and a.until_step <= resumed_step:
        p.error(f"--until-step: the run in {out} is at step {resumed_step} already")
    if a.budget_minutes > 0:
        train_for(a.config, out, extra, 60.0 * a.budget_minutes, a.horizon_steps, steps, resume, trained_s,
                  a.save_minutes, stop_step=a.until_step)
    csv_path = out / "learning_curve.csv"
    rows = read_rows(csv_path)
    done = {r["step"] for r in rows}
    todo = []
    for j in sorted(ckpt_dir.glob("*.json")):
        info = read_json(j)
        if info["step"] not in done and j.with_suffix(".ckpt").is_file() and (
                j.stem.startswith("step_") or info["step"] not in steps):
            todo.append((info["step"], j.with_suffix(".ckpt"), info["train_seconds"]))
            done.add(info["step"])
    print(f"scoring {len(todo)} checkpoint(s) on {dataset / 'test'}")
    rows += score_checkpoints(a.config, extra, dataset, sorted(todo))
    if not rows:
        print("no checkpoint to score yet")
        return 0
    write_rows(csv_path, rows)
    title = f"{Path(a.config).name} {' '.join(extra)}".strip() + f", learning rate over {a.horizon_steps} steps"
    plot(rows, out / "learning_curve.png", title)
    print(f"wrote {csv_path} and {out / 'learning_curve.png'}")
    for r in sorted(rows, key=lambda r: r["step"]):
        print("  " + ", ".join(f"{k} {r[k] if isinstance(r[k], int) else format_value(r[k])}" for k in COLUMNS))
    return 0


if __name__ == "__main__":
    sys.exit(run_command(main))
