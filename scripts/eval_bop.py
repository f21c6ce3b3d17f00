"""Score a BOP19 results CSV on a BOP dataset split the way the BOP Challenge 2019 does, and write the scores JSON.

The results file is validated as the BOP checker does (seven fields per line, integers and finite numbers, known
obj_ids, one time per image; errors name the line), evaluated with :func:`epos_lightning.eval.evaluate_bop19`
(VSD, MSSD, MSPD when the test images have depth, MSSD and MSPD otherwise), printed with a per-object table, and
written atomically as ``R_scores.json`` beside ``R.csv``.

Usage::

    python scripts/eval_bop.py --results R.csv --dataset DIR [--split test] [--targets FILE]
"""

from __future__ import annotations

import argparse
import re
import sys
from pathlib import Path

from epos_lightning.bop import BopDataset, read_results_csv
from epos_lightning.bop.io import read_test_targets
from epos_lightning.errors import run_command
from epos_lightning.eval import average_time_per_image, evaluate_bop19
from epos_lightning.utils import write_json_atomic


def scores_path(results: Path) -> Path:
    """``R_scores.json`` beside ``R.csv``."""
    return results.with_name(results.stem + "_scores.json")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--results", required=True, type=Path, help="BOP19 results CSV")
    parser.add_argument("--dataset", required=True, type=Path, help="BOP dataset folder")
    parser.add_argument("--split", default="test", help="split folder (default: test)")
    parser.add_argument("--targets", type=Path, default=None,
                        help="targets JSON (default: DATASET/test_targets_bop19.json)")
    args = parser.parse_args(argv)
    try:
        dataset = BopDataset(args.dataset, args.split)
        estimates = read_results_csv(args.results, known_obj_ids=set(dataset.obj_ids))
        targets = read_test_targets(args.targets) if args.targets is not None else None
        scores = evaluate_bop19(dataset, estimates, targets=targets)
    except (ValueError, FileNotFoundError, KeyError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    if not re.fullmatch(r"[^_]+_[^_-]+-[^_-]+(-[^_-]+)?(_[^_]+)?", args.results.stem):
        print(f"warning: {args.results.name}: the BOP toolkit expects results named METHOD_DATASET-SPLIT.csv "
              f"(no '_' in METHOD); scored anyway", file=sys.stderr)
    out = scores.to_dict()
    out["average_time_per_image"] = average_time_per_image(estimates)
    out["results"] = str(args.results)
    out["dataset"] = str(args.dataset)
    out["split"] = args.split
    path = scores_path(args.results)
    write_json_atomic(path, out)
    print(scores.format_table())
    print(f"scores written to {path}")
    return 0


if __name__ == "__main__":
    sys.exit(run_command(main))
