"""The fitter's side of a trained network: AR against the hypothesis budget and the correspondence settings.

    python scripts/fitter_study.py --ckpt CKPT [--config configs/demo.yaml] [--out outputs/fitter_study]
                                   [--dataset DIR] [--only NAME [NAME ...]] [--seeds N] [--list]
                                   [-- extra epos arguments]

One checkpoint, scored on the demo's test set (or ``--dataset``) with each variant's inference settings
(:data:`VARIANTS`: the fitter's ``max_iterations``, adaptive termination, tau_a, tau_b, the cap on
correspondences per (image, object), confidence-ordered sampling), by BOP19 AR, AR_VSD, AR_MSSD, AR_MSPD and the
fitting seconds per image. The network's outputs are the same in every variant; only what is done with them
changes. ``--seeds N`` scores each variant with the fitter seeds 0..N-1 (``model.fit.seed``): on a test set of a
few dozen targets the sampler's luck alone moves AR by points, and only differences beyond that spread are the
setting's. Writes ``OUT/fitter_study.csv`` (one row per variant and seed) and prints the table (per variant: the
mean over the seeds, and AR's lowest and highest).
"""

from __future__ import annotations

import argparse
import shlex
import sys
from pathlib import Path

from epos_lightning.data.synthesize import DEMO_TEST_SET, ensure_bop_dataset
from epos_lightning.errors import run_command
from epos_lightning.experiments import format_value, score_checkpoints
from epos_lightning.objects.procedural import procedural_objects
from epos_lightning.utils import split_extra_args, write_csv_atomic

ROOT = Path(__file__).resolve().parents[1]
TEST_SET = DEMO_TEST_SET

#: The fitter's fixed budget (no adaptive extra iterations).
FIXED = ["--model.fit.extra_iterations", "0"]

#: Inference settings, each changed alone against the config's (names say what changed).
VARIANTS: dict[str, list[str]] = {
    "config": [],
    "400 iterations, fixed": ["--model.fit.max_iterations", "400", *FIXED],
    "1000 iterations, fixed": ["--model.fit.max_iterations", "1000", *FIXED],
    "1600 iterations, fixed": ["--model.fit.max_iterations", "1600", *FIXED],
    "4000 iterations, fixed": ["--model.fit.max_iterations", "4000", *FIXED],
    "400 + up to 3600 adaptive": ["--model.fit.max_iterations", "400", "--model.fit.extra_iterations", "3600"],
    "4000 iterations, RANSAC stop 0.99": ["--model.fit.max_iterations", "4000", "--model.fit.confidence", "0.99",
                                          *FIXED],
    "tau_a 0.05": ["--model.tau_a", "0.05"],
    "tau_a 0.2": ["--model.tau_a", "0.2"],
    "tau_b 0.3": ["--model.tau_b", "0.3"],
    "tau_b 0.7": ["--model.tau_b", "0.7"],
    "cap 1000 correspondences": ["--model.pose_max_correspondences", "1000"],
    "no cap": ["--model.pose_max_correspondences", "null"],
    "confidence-ordered sampling": ["--model.fit.sampler", "confidence_ordered"],
}
COLUMNS = ["variant", "arguments", "seed", "ar", "ar_vsd", "ar_mssd", "ar_mspd", "correct_share_median",
           "fit_s_per_image"]


def _mean(rows: list[dict], key: str) -> str:
    vals = [float(r[key]) for r in rows if r[key] != "n/a"]
    return format_value(sum(vals) / len(vals)) if vals else "n/a"


def summary_table(rows: list[dict]) -> str:
    """Markdown table of the rows' means per variant (in their order), with AR's lowest and highest over seeds."""
    scores = COLUMNS[3:]
    lines = ["| variant | seeds | " + " | ".join(scores) + " | ar lowest | ar highest |",
             "|---|" + "---:|" * (len(scores) + 3)]
    for name in dict.fromkeys(r["variant"] for r in rows):
        mine = [r for r in rows if r["variant"] == name]
        ars = [float(r["ar"]) for r in mine if r["ar"] != "n/a"]
        low, high = (format_value(min(ars)), format_value(max(ars))) if ars else ("n/a", "n/a")
        lines.append(f"| {name} | {len(mine)} | " + " | ".join(_mean(mine, k) for k in scores) + f" | {low} | {high} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    own, extra = split_extra_args(argv)
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--ckpt", type=Path, help="the trained model (a Lightning checkpoint)")
    p.add_argument("--config", default=str(ROOT / "configs" / "demo.yaml"))
    p.add_argument("--out", type=Path, default=ROOT / "outputs" / "fitter_study")
    p.add_argument("--dataset", type=Path, default=None,
                   help="a BOP dataset with a 'test' split (default: the demo's test set, written to OUT)")
    p.add_argument("--only", nargs="+", default=None, metavar="NAME", help="run these variants only")
    p.add_argument("--seeds", type=int, default=1, metavar="N",
                   help="score each variant with the fitter seeds 0..N-1 (overrides model.fit.seed; default 1)")
    p.add_argument("--list", action="store_true", help="print the variants and exit")
    a = p.parse_args(own)
    if a.list:
        for name, args in VARIANTS.items():
            print(f"{name}: {shlex.join(args)}")
        return 0
    if a.ckpt is None or not a.ckpt.is_file():
        p.error(f"--ckpt: {a.ckpt}: file not found")
    if not Path(a.config).is_file():
        p.error(f"--config: {a.config}: file not found")
    unknown = [n for n in a.only or [] if n not in VARIANTS]
    if unknown:
        p.error(f"--only: unknown variants {unknown} (see --list)")
    if a.seeds < 1:
        p.error(f"--seeds: expected >= 1, got {a.seeds}")
    if a.dataset is not None and not (a.dataset / "test").is_dir():
        p.error(f"--dataset: {a.dataset / 'test'}: no such folder (a BOP dataset with a 'test' split)")
    sys.argv[1:] = []  # LightningCLI gets its arguments from us
    out = a.out.resolve()
    out.mkdir(parents=True, exist_ok=True)
    dataset = a.dataset.resolve() if a.dataset is not None else out / "procedural_bop"
    if a.dataset is None:
        ensure_bop_dataset(dataset, procedural_objects(), **TEST_SET)
    rows = []
    for name in a.only or list(VARIANTS):
        for seed in range(a.seeds):
            args = [*extra, *VARIANTS[name], "--model.fit.seed", str(seed)]
            print(f"=== {name}, fitter seed {seed}: {shlex.join(VARIANTS[name]) or '(the config as it is)'}",
                  flush=True)
            r = score_checkpoints(a.config, args, dataset, [(0, a.ckpt, 0.0)])[0]
            rows.append({"variant": name, "arguments": shlex.join(VARIANTS[name]), "seed": str(seed),
                         **{k: format_value(r[k]) for k in COLUMNS[3:]}})
            write_csv_atomic(out / "fitter_study.csv", COLUMNS, rows)
    print(f"checkpoint {a.ckpt}, {dataset / 'test'}, fitter seeds 0..{a.seeds - 1}")
    print(summary_table(rows))
    print(f"wrote {out / 'fitter_study.csv'}")
    return 0


if __name__ == "__main__":
    sys.exit(run_command(main))
