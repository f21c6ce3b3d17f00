"""Where the gap comes from: a trained EPOS model on a BOP test set, per object, from pixels to poses.

    python scripts/error_breakdown.py --ckpt CKPT --dataset DIR [--split test] [--config CONFIG] [--out DIR]
                                      [--device DEVICE] [--tau-r-px 4] [-- extra epos arguments]

The model and the data are built as ``epos predict`` builds them (the config, the extra arguments, then
``--data.val_source DIR --data.val_split SPLIT``); the checkpoint gives the weights. The images come at the
config's size with K scaled, and every number below is at that resolution. Per object, then over all objects,
the symmetric ones and the others:

  1. segmentation IoU of the argmax object label at stride 4 (cells with an ignore label excluded);
  2. fragment accuracy at the object's GT foreground, and on the cells where the object is predicted correctly;
  3. correspondences of the inference path (``establish_correspondences`` with the model's tau_a, tau_b):
     the share of BOP19 target instances with at least 6 (the estimator's minimum) and 20 correct ones, and the
     median over targets of the share of correct ones among the object's correspondences (see
     ``epos_lightning.eval.diagnostics`` for "correct": on the instance's visible cells, re-projected by its GT
     pose within tau_r px, symmetry-aware);
  4. BOP19 AR_MSSD, AR_MSPD (and AR_VSD, AR with depth) of the network's poses, scored as pose validation does;
  5. the same for poses fitted by the same estimator to GT-derived correspondences (``OracleNet``): what the
     fitter alone loses.

Writes ``error_breakdown.md`` (the table), ``error_breakdown.json`` (the table's numbers, the settings and both
BOP19 score sets) and ``error_breakdown_overlays.png`` (GT green, the network's estimates red, every image) to
``--out``. On the LM-O development subset, with a model trained with configs/paper.yaml and configs/lmo.yaml
(arguments after ``--`` follow the config, so a second ``-c`` composes):

    python scripts/error_breakdown.py --ckpt CKPT --dataset LMO_DEV --config configs/paper.yaml \\
        -- -c configs/lmo.yaml --data.objects LMO_DEV/models --data.use_masks_visib false
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import torch

from epos_lightning.bop.io import write_image
from epos_lightning.cli import run_cli
from epos_lightning.errors import run_command
from epos_lightning.eval.bop19 import NOTE_VSD_NEEDS_DEPTH, Bop19Evaluator
from epos_lightning.eval.breakdown import MIN_CORRECT, Breakdown, breakdown_rows, format_table, json_ready, load_weights
from epos_lightning.utils import split_extra_args, write_json_atomic, write_text_atomic
from epos_lightning.vis import overlay_grid

ROOT = Path(__file__).resolve().parents[1]


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    own, extra = split_extra_args(argv)
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--ckpt", type=Path, required=True, help="the trained model (a Lightning checkpoint)")
    p.add_argument("--dataset", type=Path, required=True, help="a BOP dataset folder")
    p.add_argument("--split", default="test")
    p.add_argument("--config", default=str(ROOT / "configs" / "demo.yaml"),
                   help="the config the model was trained with (default configs/demo.yaml)")
    p.add_argument("--out", type=Path, default=ROOT / "outputs" / "error_breakdown")
    p.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    p.add_argument("--tau-r-px", type=float, default=4.0,
                   help="a correspondence is correct within this re-projection error (px at input resolution)")
    a = p.parse_args(own)
    if not a.ckpt.is_file():
        p.error(f"--ckpt: {a.ckpt}: file not found")
    if not (a.dataset / a.split).is_dir():
        p.error(f"--dataset/--split: {a.dataset / a.split}: no such folder (a BOP dataset with a '{a.split}' split)")
    if not Path(a.config).is_file():
        p.error(f"--config: {a.config}: file not found")
    if not a.tau_r_px > 0:
        p.error(f"--tau-r-px: expected a positive threshold in px, got {a.tau_r_px}")
    try:
        device = torch.device(a.device)
    except RuntimeError as e:
        p.error(f"--device: {a.device!r}: {e}")
    sys.argv[1:] = []  # LightningCLI gets its arguments from us; it warns when the command line has others too
    dataset = str(a.dataset.resolve())
    cli = run_cli(["-c", a.config, *extra, "--trainer.logger=false", "--data.val_source", dataset,
                   "--data.val_split", a.split, "--data.predict_source", dataset], run=False)
    module, dm = cli.model, cli.datamodule
    step = load_weights(module, a.ckpt)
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
    acc = Breakdown(module, evaluator, dm.stride, a.tau_r_px)
    print(f"error breakdown of {a.ckpt} (step {step}) on {len(loader.dataset)} images of {a.dataset / a.split} "
          f"at {dm.image_width}x{dm.image_height}, {dm.num_objects} objects, {dm.num_fragments} fragments")
    t = time.perf_counter()
    try:
        for batch in loader:
            batch = {k: v.to(device) if isinstance(v, torch.Tensor) else v for k, v in batch.items()}
            acc.add(batch)
            print(f"  {acc.images}/{len(loader.dataset)} images, {time.perf_counter() - t:.1f} s", flush=True)
        if acc.pixels is None:
            raise ValueError(f"--dataset: {a.dataset / a.split}: no images")
        if not acc.instance_correct:
            raise ValueError(f"--dataset: {a.dataset / a.split}: no BOP19 target of the model's objects "
                             f"{dm.obj_ids} in any image")
        net, oracle = acc.scores(notes)
        rows = breakdown_rows(acc, net, oracle)
        table = format_table(rows, with_depth)
        out = a.out.resolve()
        overlays = out / "error_breakdown_overlays.png"
        write_image(overlays, overlay_grid(acc.panels, columns=4))
    finally:
        evaluator.close()
    hp = module.hparams
    header = (f"Error breakdown: {a.ckpt} (step {step}) on {a.dataset / a.split}, {acc.images} images at "
              f"{dm.image_width}x{dm.image_height}; tau_a {hp.tau_a}, tau_b {hp.tau_b}, tau_r {a.tau_r_px} px; "
              "percent; AR pooled over each row's targets; IoU of a group is the mean of its objects'")
    report = "\n".join([header, "", table, ""] + [f"note: {n}" for n in notes]) + "\n"
    write_text_atomic(out / "error_breakdown.md", report)
    write_json_atomic(out / "error_breakdown.json", json_ready({
        "checkpoint": str(a.ckpt), "global_step": step, "dataset": str(a.dataset), "split": a.split,
        "config": a.config, "extra_arguments": extra, "images": acc.images,
        "image_size": [dm.image_width, dm.image_height], "tau_a": hp.tau_a, "tau_b": hp.tau_b,
        "tau_r_px": a.tau_r_px, "min_correct": list(MIN_CORRECT), "rows": rows, "notes": notes,
        "network_scores": net.to_dict(), "oracle_scores": oracle.to_dict(), "overlays": str(overlays)}))
    print(report)
    print(f"wrote {out / 'error_breakdown.md'}, {out / 'error_breakdown.json'}, {overlays}")
    return 0


if __name__ == "__main__":
    sys.exit(run_command(main))
