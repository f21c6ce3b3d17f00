"""Training runs measured on a test set: the steps shared by ``scripts/learning_curve.py`` and
``scripts/efficiency_study.py``.

:func:`train_for` trains a config for a given training time (``epos fit`` through the CLI, checkpoints at chosen
steps, a resume checkpoint every few minutes and at the end); :func:`score_checkpoints` scores checkpoints on a BOP
test set by BOP19 AR and the error breakdown's pixel metrics. Written by hand: the glue; training is Lightning's,
scoring is ``eval``'s.
"""

from __future__ import annotations

import math
import time
from pathlib import Path

from epos_lightning.cli import run_cli
from epos_lightning.eval.bop19 import NOTE_VSD_NEEDS_DEPTH, Bop19Evaluator
from epos_lightning.inference.breakdown import Breakdown, breakdown_rows, load_weights
from epos_lightning.lit.callbacks import CurveCheckpoints
from epos_lightning.utils import max_time_string

#: The columns of a scored checkpoint.
CURVE_COLUMNS = ["step", "images", "train_minutes", "ar", "ar_vsd", "ar_mssd", "ar_mspd", "obj_iou", "frag_acc",
                 "correct_share_median", "fit_s_per_image"]


def curve_steps(first: int, horizon: int) -> list[int]:
    """``first * 2^k`` up to ``horizon``."""
    steps, s = [], first
    while s <= horizon:
        steps.append(s)
        s *= 2
    return steps


def train_for(config: str, out: Path, extra: list[str], budget_s: float, horizon: int, steps: list[int] = (),
              resume: Path | None = None, trained_s: float = 0.0, save_minutes: float = 10.0,
              decay_by_time: bool = False, stop_step: int | None = None) -> Path:
    """``epos fit`` of ``config`` + ``extra`` until ``trained_s + budget_s`` seconds of training time (the trainer's
    ``max_time``, restored from ``resume``), ``horizon`` steps or ``stop_step``, without validation; checkpoints in
    ``out/checkpoints`` (:class:`CurveCheckpoints`). The learning-rate schedule runs over ``horizon`` steps, or
    with ``decay_by_time`` ends at the time budget when that comes first. Returns the final checkpoint."""
    ckpt_dir = out / "checkpoints"
    ckpt_dir.mkdir(parents=True, exist_ok=True)
    args = ["-c", config, "--trainer.logger.init_args.save_dir", str(out), "--trainer.max_steps", str(horizon),
            "--trainer.max_time", max_time_string(trained_s + budget_s), "--trainer.limit_val_batches", "0",
            "--model.decay_by_time", str(decay_by_time).lower(), *extra]
    cli = run_cli(args, run=False)
    dm = cli.datamodule
    dm.train_samples = horizon * dm.batch_size * cli.trainer.world_size  # one epoch: no scene is seen twice
    cli.trainer.callbacks.append(CurveCheckpoints(ckpt_dir, steps, save_minutes, stop_step))
    print(f"training {cli.model.hparams.backbone} for {budget_s / 60:.1f} min of training time"
          + (f", resuming {resume}" if resume else "") + f"; TensorBoard: tensorboard --logdir {out}")
    cli.trainer.fit(cli.model, datamodule=dm, ckpt_path=str(resume) if resume else None)
    return ckpt_dir / "resume.ckpt"


def score_checkpoints(config: str, extra: list[str], dataset: Path, ckpts: list[tuple[int, Path, float]]
                      ) -> list[dict]:
    """Scores of each (step, checkpoint, training seconds) on the BOP dataset's test split, one row of
    :data:`CURVE_COLUMNS` each: BOP19 ARs and, over all targets, the breakdown's IoU, fragment accuracy and median
    share of correct correspondences (``epos_lightning.inference.breakdown``)."""
    if not ckpts:
        return []
    cli = run_cli(["-c", config, *extra, "--trainer.logger=false", "--data.val_source", str(dataset),
                   "--data.val_split", "test", "--data.predict_source", str(dataset)], run=False)
    module, dm = cli.model, cli.datamodule
    loader = dm.predict_dataloader()
    bop = loader.dataset.bop
    with_depth = all(bop.has_depth(k) for k in loader.dataset.keys)
    evaluator = Bop19Evaluator(dm.models, im_width=dm.image_width,
                               error_types=("vsd", "mssd", "mspd") if with_depth else ("mssd", "mspd"))
    notes = [] if with_depth else [NOTE_VSD_NEEDS_DEPTH]
    rows = []
    try:
        for step, path, seconds in ckpts:
            t = time.perf_counter()
            load_weights(module, path)
            module.eval()
            acc = Breakdown(module, evaluator, dm.stride, 4.0, oracle=False, overlays=False)
            for batch in loader:
                acc.add(batch)
            net, _ = acc.scores(notes)
            everything = next(r for r in breakdown_rows(acc, net, None) if r["label"] == "all")
            scores = net.to_dict()
            row = {"step": step, "images": step * dm.batch_size, "train_minutes": seconds / 60.0,
                   "ar": scores.get("ar"), "ar_vsd": scores.get("ar_vsd"), "ar_mssd": scores.get("ar_mssd"),
                   "ar_mspd": scores.get("ar_mspd"), "obj_iou": everything["iou"],
                   "frag_acc": everything["frag_acc"], "correct_share_median": everything["correct_share_median"],
                   "fit_s_per_image": acc.seconds["fitting"] / max(acc.images, 1)}
            rows.append(row)
            print(f"  step {step}: " + ", ".join(f"{k} {format_value(row[k])}" for k in CURVE_COLUMNS[2:])
                  + f" ({time.perf_counter() - t:.0f} s)", flush=True)
    finally:
        evaluator.close()
    return rows


def format_value(v) -> str:
    """A score with 4 decimals, or n/a."""
    return "n/a" if v is None or (isinstance(v, float) and math.isnan(v)) else f"{v:.4f}"
