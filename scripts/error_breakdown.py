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
     ``epos_lightning.inference.diagnostics`` for "correct": on the instance's visible cells, re-projected by its GT
     pose within tau_r px, symmetry-aware);
  4. BOP19 AR_MSSD, AR_MSPD (and AR_VSD, AR with depth) of the network's poses, scored as pose validation does;
  5. the same for poses fitted by the same estimator to GT-derived correspondences (``oracle_net``): what the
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
from pathlib import Path

import torch

from epos_lightning.errors import run_command
from epos_lightning.pipeline import error_breakdown
from epos_lightning.utils import split_extra_args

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
    error_breakdown(a.ckpt, a.dataset, a.config, extra, a.out, split=a.split, device=device, tau_r_px=a.tau_r_px)
    return 0


if __name__ == "__main__":
    sys.exit(run_command(main))
