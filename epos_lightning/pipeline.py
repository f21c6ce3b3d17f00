"""The steps a measured run is made of, shared by ``scripts/demo.py``, ``scripts/ablate_fragments.py`` and
``scripts/lmo_synth.py``: the procedural BOP test set, training through ``epos fit`` (resumed, and reused when its
settings are the same), ``epos predict`` on a BOP test split with BOP19 scores of the CSV, the printed report, and
the error breakdown of a checkpoint (``scripts/error_breakdown.py``).

Written by hand: the glue. Training and prediction are Lightning's (through :func:`epos_lightning.cli.run_cli`),
scoring is :mod:`epos_lightning.eval`'s, the breakdown :mod:`epos_lightning.inference.breakdown`'s. Each step
records what it did in a ``state`` dictionary the caller keeps in ``OUT/demo_state.json``.
"""

from __future__ import annotations

import time
from pathlib import Path

import torch

from epos_lightning.bop import BopDataset, read_results_csv
from epos_lightning.bop.io import write_image
from epos_lightning.bop.results import result_filename
from epos_lightning.cli import run_cli
from epos_lightning.data.synthesize import DEMO_TEST_SET, ensure_bop_dataset
from epos_lightning.eval import evaluate_bop19
from epos_lightning.eval.bop19 import NOTE_VSD_NEEDS_DEPTH, Bop19Evaluator
from epos_lightning.inference.breakdown import (
    MIN_CORRECT,
    Breakdown,
    breakdown_rows,
    format_table,
    json_ready,
    load_weights,
)
from epos_lightning.lit.callbacks import BopResultsWriter, max_time_seconds
from epos_lightning.objects.procedural import procedural_objects
from epos_lightning.utils import settings_digest, write_json_atomic, write_text_atomic
from epos_lightning.vis import overlay_grid

#: The names of the results CSV (BOP's METHOD_DATASET-SPLIT.csv) and the test split.
METHOD, DATASET, SPLIT = "eposlightning", "procedural", "test"


def make_test_set(root: Path, force: bool, test_set: dict | None = None) -> bool:
    """Write the procedural test set (``test_set``: :func:`ensure_bop_dataset` settings, default the demo's) unless
    one with the same settings exists; returns whether it was (re)written."""
    t = time.perf_counter()
    if not ensure_bop_dataset(root, procedural_objects(), force, SPLIT, **(test_set or DEMO_TEST_SET)):
        print(f"[1/4] reusing the BOP test set in {root} (--rebuild-test-set writes it again)")
        return False
    ds = BopDataset(root, SPLIT)
    instances = sum(t["inst_count"] for t in ds.targets)
    print(f"[1/4] wrote a BOP test set to {root}: {len(ds.image_keys)} images, {instances} target instances, "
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
    budget_s = max_time_seconds(cli.trainer)
    by_time = cli.model.hparams.decay_by_time and budget_s is not None
    budget = (f"for {budget_s / 60:.1f} min (trainer.max_time; the learning rate decays to 0 there), at most "
              f"{steps} steps" if by_time else f"for {steps} steps")
    print(f"[2/4] training {cli.model.hparams.backbone} {budget} of {batch} images "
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
        print(f"      trainer.max_time reached after {done['steps']} of at most {steps} steps"
              + (", the learning rate decayed to 0" if by_time else ""))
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
    """The printed summary of a trained and scored run: the scores table, training speed, time per image, files."""
    tr, res = state["train"], state["results"]
    sp = res["seconds_per_image"]
    speed = f"{tr['images_per_s']:.2f}" if tr.get("images_per_s") else "n/a"
    trained = f"{title}: {tr['steps']} training steps in {tr['seconds'] / 60:.1f} min, {speed} training images/s"
    times = (f"seconds per image: network {sp['network']:.3f}, correspondences {sp['correspondences']:.3f}, "
             f"fitting {sp['fitting']:.3f} (total {sum(sp.values()):.3f})")
    lines = ["", "=" * 78, trained, "-" * 78, res["table"], "-" * 78, times, "-" * 78,
             f"BOP19 results CSV: {res['csv']}", f"pose overlays:     {res['overlays']}",
             f"checkpoint:        {tr['checkpoint']}", f"TensorBoard:       tensorboard --logdir {out / 'lightning'}",
             "=" * 78]
    return "\n".join(lines)


def error_breakdown(ckpt: Path, dataset_dir: Path, config: str, extra: list[str], out_dir: Path,
                    split: str = "test", device: torch.device | str = "cpu", tau_r_px: float = 4.0) -> dict:
    """Where the poses of a checkpoint go wrong on a BOP split: per object and over all, the BOP19 scores of the
    network and of the same fitter on GT-derived correspondences, object IoU, fragment accuracy and the share of
    correct correspondences (within ``tau_r_px`` of the GT pose or a symmetric equivalent). The model and the data
    are built as ``epos predict`` builds them (``config``, then ``extra``). Writes ``error_breakdown.md``,
    ``error_breakdown.json`` and ``error_breakdown_overlays.png`` to ``out_dir``, prints the table and returns the
    JSON record."""
    device = torch.device(device)
    dataset = str(Path(dataset_dir).resolve())
    cli = run_cli(["-c", config, *extra, "--trainer.logger=false", "--data.val_source", dataset,
                   "--data.val_split", split, "--data.predict_source", dataset], run=False)
    module, dm = cli.model, cli.datamodule
    step = load_weights(module, ckpt)
    module.to(device).eval()
    loader = dm.predict_dataloader()
    bop = getattr(loader.dataset, "bop", None)
    if bop is None:
        raise ValueError("--dataset: the images need BOP ground truth; data.predict_camera (an image folder) "
                         "was given among the extra arguments")
    with_depth = all(bop.has_depth(k) for k in loader.dataset.keys)
    evaluator = Bop19Evaluator(dm.models, im_width=dm.image_width,
                               error_types=("vsd", "mssd", "mspd") if with_depth else ("mssd", "mspd"))
    notes = [] if with_depth else [NOTE_VSD_NEEDS_DEPTH]
    acc = Breakdown(module, evaluator, dm.stride, tau_r_px)
    print(f"error breakdown of {ckpt} (step {step}) on {len(loader.dataset)} images of {Path(dataset_dir) / split} "
          f"at {dm.image_width}x{dm.image_height}, {dm.num_objects} objects, {dm.num_fragments} fragments")
    t = time.perf_counter()
    try:
        for batch in loader:
            batch = {k: v.to(device) if isinstance(v, torch.Tensor) else v for k, v in batch.items()}
            acc.add(batch)
            print(f"  {acc.images}/{len(loader.dataset)} images, {time.perf_counter() - t:.1f} s", flush=True)
        if acc.pixels is None:
            raise ValueError(f"--dataset: {Path(dataset_dir) / split}: no images")
        if not acc.instance_correct:
            raise ValueError(f"--dataset: {Path(dataset_dir) / split}: no BOP19 target of the model's objects "
                             f"{dm.obj_ids} in any image")
        net, oracle = acc.scores(notes)
        rows = breakdown_rows(acc, net, oracle)
        table = format_table(rows, with_depth)
        out = Path(out_dir).resolve()
        overlays = out / "error_breakdown_overlays.png"
        write_image(overlays, overlay_grid(acc.panels, columns=4))
    finally:
        evaluator.close()
    hp = module.hparams
    header = (f"Error breakdown: {ckpt} (step {step}) on {Path(dataset_dir) / split}, {acc.images} images at "
              f"{dm.image_width}x{dm.image_height}; tau_a {hp.tau_a}, tau_b {hp.tau_b}, tau_r {tau_r_px} px; "
              "percent; AR pooled over each row's targets; IoU of a group is the mean of its objects'")
    report = "\n".join([header, "", table, ""] + [f"note: {n}" for n in notes]) + "\n"
    write_text_atomic(out / "error_breakdown.md", report)
    record = json_ready({
        "checkpoint": str(ckpt), "global_step": step, "dataset": str(dataset_dir), "split": split,
        "config": config, "extra_arguments": extra, "images": acc.images,
        "image_size": [dm.image_width, dm.image_height], "tau_a": hp.tau_a, "tau_b": hp.tau_b,
        "tau_r_px": tau_r_px, "min_correct": list(MIN_CORRECT), "rows": rows, "notes": notes,
        "network_scores": net.to_dict(), "oracle_scores": oracle.to_dict(), "overlays": str(overlays)})
    write_json_atomic(out / "error_breakdown.json", record)
    print(report)
    print(f"wrote {out / 'error_breakdown.md'}, {out / 'error_breakdown.json'}, {overlays}")
    return record
