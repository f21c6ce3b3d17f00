"""The demo on the embedded default (the seven procedural objects), CPU only and offline, end to end.

    python scripts/demo.py [--out outputs/demo] [--config configs/demo.yaml] [--retrain] [--rebuild-test-set]
                           [--reevaluate] [-- extra `epos fit` arguments, e.g. --trainer.max_steps 50]

  1. writes a BOP-format test set rendered from the procedural objects (``OUT/procedural_bop``);
  2. trains ``configs/demo.yaml`` on synthetic scenes rendered on the fly (``epos fit``, progress bar with ETA,
     TensorBoard logs in ``OUT/lightning``), a fixed number of steps capped by ``trainer.max_time``;
  3. estimates the poses of the test set's BOP19 targets with the last checkpoint (``epos predict``: BOP19 CSV,
     one JSON per image, a PNG grid of overlays in ``OUT/results``);
  4. scores the CSV by the BOP19 protocol (VSD, MSSD, MSPD; AR) and prints the table: overall and per object,
     training images/s, and seconds per image of the network, the correspondences and the fitting.

Every step reuses what an earlier run left (``OUT/demo_state.json`` records what was done with which settings);
the flags redo a step and everything after it. The extra arguments after ``--`` go to ``epos fit`` and
``epos predict`` and are part of the settings a finished training is matched against.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import torch

from epos_lightning.bop import BopDataset, read_results_csv
from epos_lightning.bop.results import result_filename
from epos_lightning.cli import run_cli
from epos_lightning.data.synthesize import DEMO_TEST_SET, ensure_bop_dataset
from epos_lightning.errors import run_command
from epos_lightning.eval import evaluate_bop19
from epos_lightning.lit.callbacks import BopResultsWriter
from epos_lightning.objects.procedural import procedural_objects
from epos_lightning.utils import read_json, settings_digest, split_extra_args, write_json_atomic

ROOT = Path(__file__).resolve().parents[1]
METHOD, DATASET, SPLIT = "eposlightning", "procedural", "test"
TEST_SET = DEMO_TEST_SET

def make_test_set(root: Path, force: bool) -> bool:
    """Write the test set unless one with the same settings exists; returns whether it was (re)written."""
    t = time.perf_counter()
    if not ensure_bop_dataset(root, procedural_objects(), force, SPLIT, **TEST_SET):
        print(f"[1/4] reusing the BOP test set in {root} (--rebuild-test-set writes it again)")
        return False
    ds = BopDataset(root, SPLIT)
    print(f"[1/4] wrote a BOP test set to {root}: {len(ds.image_keys)} images, {len(ds.targets)} targets, "
          f"{time.perf_counter() - t:.1f} s")
    return True


def train(config: str, out: Path, extra: list[str], state: dict) -> dict:
    """``epos fit`` with the demo config (the CLI built with ``run=False``, then ``trainer.fit``); resumes an
    interrupted run with the same settings from its last checkpoint."""
    digest = settings_digest(Path(config).read_text(), extra)
    done = state.get("train", {})
    if done.get("digest") == digest and Path(done.get("checkpoint", "")).is_file():
        print(f"[2/4] reusing the trained model {done['checkpoint']} (--retrain trains again)")
        return done
    partial = state.get("partial", {})
    resume = partial.get("checkpoint") if partial.get("digest") == digest else None
    resume = resume if resume and Path(resume).is_file() else None
    args = ["-c", config, "--trainer.logger.init_args.save_dir", str(out), *extra]
    cli = run_cli(args, run=False)
    log_dir = Path(cli.trainer.log_dir)
    last = log_dir / "checkpoints" / "last.ckpt"
    state["partial"] = {"digest": digest, "checkpoint": str(last)}
    write_json_atomic(out / "demo_state.json", state)
    steps, batch = cli.trainer.max_steps, cli.datamodule.batch_size
    print(f"[2/4] training {cli.model.hparams.backbone} for {steps} steps of {batch} images "
          f"({cli.datamodule.image_width}x{cli.datamodule.image_height}, {cli.datamodule.num_objects} objects, "
          f"{cli.datamodule.num_fragments} fragments each)" + (f", resuming {resume}" if resume else ""))
    print(f"      TensorBoard: tensorboard --logdir {out / 'lightning'}")
    t = time.perf_counter()
    cli.trainer.fit(cli.model, datamodule=cli.datamodule, ckpt_path=resume)
    speed = next((c for c in cli.trainer.callbacks if type(c).__name__ == "TrainingSpeed"), None)
    done = {"digest": digest, "checkpoint": str(last), "log_dir": str(log_dir), "steps": cli.trainer.global_step,
            "seconds": time.perf_counter() - t, "images_per_s": speed.images_per_s if speed else None,
            "train_images": speed.images if speed else None, "train_seconds": speed.seconds if speed else None,
            "stopped_early": cli.trainer.global_step < steps}
    if done["stopped_early"]:
        print(f"      trainer.max_time reached: stopped after {done['steps']} of {steps} steps")
    state.pop("partial", None)
    state["train"] = done
    state.pop("results", None)
    write_json_atomic(out / "demo_state.json", state)
    return done


def object_names(dataset: BopDataset, names: dict[int, str] | None = None) -> dict[int, str]:
    """Row labels of the scores table: the object's name when given, "(symmetric)" when it has symmetries."""
    names = names or {}
    out = {}
    for m in dataset.load_models():
        label = names.get(m.obj_id, "")
        out[m.obj_id] = (label + " (symmetric)" if len(m.symmetry_transformations()[0]) > 1 else label).strip()
    return out


def predict_and_score(config: str, results: Path, bop_root: Path, extra: list[str], trained: dict,
                      dataset_name: str = DATASET, names: dict[int, str] | None = None) -> dict:
    """``epos predict`` on the test set (CSV, per-image JSON, overlays in ``results``), then BOP19 scores of the
    CSV; also the mean correspondences and fitting iterations per (image, object) estimate."""
    args = ["-c", config, *extra, "--trainer.logger=false", f"--trainer.default_root_dir={results}",
            "--data.val_source", str(bop_root),
            "--data.val_split", SPLIT, "--trainer.callbacks+=epos_lightning.lit.callbacks.BopResultsWriter",
            f"--trainer.callbacks.out_dir={results}", f"--trainer.callbacks.method={METHOD}",
            f"--trainer.callbacks.dataset={dataset_name}", f"--trainer.callbacks.split={SPLIT}",
            "--trainer.callbacks.overlays=20"]
    csv = results / result_filename(METHOD, dataset_name, SPLIT)
    csv.unlink(missing_ok=True)  # the writer writes no file without estimates; an old one must not be scored
    cli = run_cli(args, run=False)
    print(f"[3/4] estimating poses on {bop_root / SPLIT} with {trained['checkpoint']}")
    predictions = cli.trainer.predict(cli.model, datamodule=cli.datamodule, ckpt_path=trained["checkpoint"],
                                      return_predictions=True)
    n = len(next(c for c in cli.trainer.callbacks if isinstance(c, BopResultsWriter)).images)
    per_image = {part: sum(getattr(p.times, part) for p in predictions) / max(n, 1)
                 for part in ("network", "correspondences", "fitting")}
    found = [p for p in predictions if len(p.score)]
    correspondences = float(torch.cat([p.num_correspondences for p in found]).float().mean()) if found else 0.0
    iterations = float(torch.cat([p.iterations for p in found]).float().mean()) if found else 0.0
    dataset = BopDataset(bop_root, SPLIT)
    t = time.perf_counter()
    if csv.is_file():
        estimates = read_results_csv(csv, known_obj_ids=set(dataset.obj_ids))
    else:
        print(f"      no pose was found on any image, so there is no {csv.name}; every target counts as missed")
        estimates = []
    scores = evaluate_bop19(dataset, estimates)
    print(f"[4/4] BOP19 evaluation of {csv.name}: {time.perf_counter() - t:.1f} s")
    record = {"checkpoint": trained["checkpoint"], "csv": str(csv),
              "overlays": str(csv.with_name(csv.stem + "_overlays.png")),
              "seconds_per_image": per_image, "correspondences_per_estimate": correspondences,
              "iterations_per_estimate": iterations, "scores": scores.to_dict(),
              "table": scores.format_table(object_names(dataset, names))}
    write_json_atomic(results / f"{csv.stem}_scores.json", record["scores"])
    return record


def report(state: dict, out: Path, title: str = "EPOS demo") -> str:
    tr, res = state["train"], state["results"]
    sp = res["seconds_per_image"]
    speed = f"{tr['images_per_s']:.2f}" if tr.get("images_per_s") else "n/a"
    lines = ["", "=" * 78, f"{title}: {tr['steps']} training steps in {tr['seconds'] / 60:.1f} min, "
             f"{speed} training images/s", "-" * 78, res["table"], "-" * 78,
             f"seconds per image: network {sp['network']:.3f}, correspondences {sp['correspondences']:.3f}, "
             f"fitting {sp['fitting']:.3f} (total {sum(sp.values()):.3f})", "-" * 78,
             f"BOP19 results CSV: {res['csv']}", f"pose overlays:     {res['overlays']}",
             f"checkpoint:        {tr['checkpoint']}", f"TensorBoard:       tensorboard --logdir {out / 'lightning'}",
             "=" * 78]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    own, extra = split_extra_args(argv)
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--out", type=Path, default=ROOT / "outputs" / "demo")
    p.add_argument("--config", default=str(ROOT / "configs" / "demo.yaml"))
    p.add_argument("--rebuild-test-set", action="store_true", help="write the test set again (then re-score)")
    p.add_argument("--retrain", action="store_true", help="train again (then predict and score again)")
    p.add_argument("--reevaluate", action="store_true", help="predict and score again")
    a = p.parse_args(own)
    sys.argv[1:] = []  # LightningCLI gets its arguments from us; it warns when the command line has others too
    out = a.out.resolve()
    out.mkdir(parents=True, exist_ok=True)
    state_path = out / "demo_state.json"
    state = read_json(state_path) if state_path.is_file() else {}
    bop_root = out / "procedural_bop"
    if make_test_set(bop_root, a.rebuild_test_set):
        state.pop("results", None)
    if a.retrain:
        state.pop("train", None)
        state.pop("partial", None)
    trained = train(a.config, out, extra, state)
    res = state.get("results")
    if a.reevaluate or not res or res.get("checkpoint") != trained["checkpoint"] or not Path(res["csv"]).is_file():
        state["results"] = predict_and_score(a.config, out / "results", bop_root, extra, trained,
                                             names={m.obj_id: m.name for m in procedural_objects()})
        write_json_atomic(state_path, state)
    else:
        print("[3/4] [4/4] reusing the scores of this checkpoint (--reevaluate predicts and scores again)")
    print(report(state, out))
    return 0


if __name__ == "__main__":
    sys.exit(run_command(main))
