"""What the network learns in a fixed training time: one lever at a time against the demo recipe.

    python scripts/efficiency_study.py --minutes 5 [--out outputs/study] [--config configs/demo.yaml]
                                       [--only NAME [NAME ...]] [--list] [--variant NAME='--arg value ...']

Every variant is ``--config`` plus a few ``epos fit`` arguments (:data:`VARIANTS`, or your own with ``--variant``),
trained for ``--minutes`` of training time with the learning rate decayed to 0 at that time (``decay_by_time``, so
a faster step gets more steps of the same schedule), then scored on the demo's test set (BOP19 AR and the error
breakdown's object IoU, fragment accuracy and median share of correct correspondences). Run it on an otherwise
quiet machine, one variant after the other; the results go to ``OUT/study.csv`` (a variant already there with the
same settings is not run again) and the table is printed at the end.
"""

from __future__ import annotations

import argparse
import shlex
import shutil
import sys
from pathlib import Path

from epos_lightning.data.synthesize import DEMO_TEST_SET, ensure_bop_dataset
from epos_lightning.errors import run_command
from epos_lightning.experiments import CURVE_COLUMNS, format_value, score_checkpoints, train_for
from epos_lightning.objects.procedural import procedural_objects
from epos_lightning.utils import read_csv, read_json, settings_digest, split_extra_args, write_csv_atomic

ROOT = Path(__file__).resolve().parents[1]
TEST_SET = DEMO_TEST_SET
#: Long enough never to end a run before its time does.
HORIZON_STEPS = 1_000_000

WINDOWS = ["--data.train_crop", "[160, 128]", "--data.crops_per_image", "4"]
#: The levers, each changed alone against the config (names say what changed).
VARIANTS: dict[str, list[str]] = {
    "baseline": [],
    "windows 160x128 x4, batch 8": [*WINDOWS, "--data.batch_size", "8"],
    "windows 160x128 x4, batch 16": [*WINDOWS, "--data.batch_size", "16"],
    "windows 160x128 x2, batch 8": ["--data.train_crop", "[160, 128]", "--data.crops_per_image", "2",
                                    "--data.batch_size", "8"],
    "windows, batch 8, lambda2 30": [*WINDOWS, "--data.batch_size", "8", "--model.lambda2", "30"],
    "windows, batch 8, lr 3e-3": [*WINDOWS, "--data.batch_size", "8", "--model.optimizer.lr", "0.003"],
    "windows, batch 8, frozen batch norm": [*WINDOWS, "--data.batch_size", "8", "--model.freeze_bn", "true"],
    "windows, batch 8, warm-up 100": [*WINDOWS, "--data.batch_size", "8", "--model.warmup_steps", "100"],
    "windows, batch 8, 1 worker": [*WINDOWS, "--data.batch_size", "8", "--data.num_workers", "1"],
    "lr 2e-3": ["--model.optimizer.lr", "0.002"],
    "lr 3e-3": ["--model.optimizer.lr", "0.003"],
    "one learning rate (the demo before 2026-12-25)": ["--model.head_lr_scale", "1"],
    "head lr x10": ["--model.head_lr_scale", "10"],
    "batch 8": ["--data.batch_size", "8"],
    "batch 2": ["--data.batch_size", "2"],
    "warm-up 100": ["--model.warmup_steps", "100"],
    "frozen batch norm": ["--model.freeze_bn", "true"],
    "SGD momentum 0.9, lr 1e-2": ["--model.optimizer", "torch.optim.SGD", "--model.optimizer.lr", "0.01",
                                  "--model.optimizer.momentum", "0.9"],
    "lambda2 30": ["--model.lambda2", "30"],
    "lambda1 3": ["--model.lambda1", "3"],
    "n = 128 fragments": ["--data.num_fragments", "128"],
    "n = 256 fragments": ["--data.num_fragments", "256"],
    "fewer objects, 3-6 per scene (the demo before 2026-12-21)": ["--data.objects_per_image", "[3, 6]"],
    "more objects, 10-14 per scene": ["--data.objects_per_image", "[10, 14]"],
    "objects closer, 30-60 % of the image height": ["--data.object_size", "[0.3, 0.6]"],
    "no augmentation": ["--data.augment", "false"],
    "frozen stages 2": ["--model.frozen_stages", "2"],
    "efficientnet_lite1": ["--model.backbone", "efficientnet_lite1"],
    "efficientnet_lite2": ["--model.backbone", "efficientnet_lite2"],
    "output stride 8": ["--model.output_stride", "8"],
    "output stride 16 (the demo before 2026-12-24)": ["--model.output_stride", "16"],
    "decoder 128": ["--model.decoder_channels", "128"],
    "rolled views: 2 per rendered scene": ["--data.views_per_scene", "2"],
    "input 256x192": ["--data.image_width", "256", "--data.image_height", "192"],
    "input 384x288": ["--data.image_width", "384", "--data.image_height", "288"],
    "mobilenet_v3_large (no pretrained weights)": ["--model.backbone", "mobilenet_v3_large",
                                                   "--model.backbone_weights", "null"],
}
COLUMNS = ["variant", "arguments", "minutes", "steps", *CURVE_COLUMNS[1:], "digest"]


def run_variant(name: str, args: list[str], config: str, out: Path, minutes: float, dataset: Path) -> dict:
    run_dir = out / name.replace(" ", "_").replace(",", "")
    shutil.rmtree(run_dir, ignore_errors=True)  # a run cut short earlier starts again
    ckpt = train_for(config, run_dir, args, 60.0 * minutes, HORIZON_STEPS, decay_by_time=True)
    info = read_json(ckpt.with_suffix(".json"))
    row = score_checkpoints(config, args, dataset, [(info["step"], ckpt, info["train_seconds"])])[0]
    return {"variant": name, "arguments": shlex.join(args), "minutes": f"{minutes:g}", "steps": info["step"],
            **{k: row[k] if isinstance(row[k], int) else format_value(row[k]) for k in CURVE_COLUMNS[1:]}}


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    own, extra = split_extra_args(argv)
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--minutes", type=float, default=5.0, help="training time of each variant")
    p.add_argument("--out", type=Path, default=ROOT / "outputs" / "study")
    p.add_argument("--config", default=str(ROOT / "configs" / "demo.yaml"))
    p.add_argument("--only", nargs="+", default=None, metavar="NAME", help="run these variants only")
    p.add_argument("--variant", action="append", default=[], metavar="NAME=ARGS",
                   help="an extra variant: a name and its epos fit arguments")
    p.add_argument("--list", action="store_true", help="print the variants and exit")
    a = p.parse_args(own)
    variants = dict(VARIANTS)
    for v in a.variant:
        name, sep, args = v.partition("=")
        if not sep or not name.strip():
            p.error(f"--variant: expected NAME='--arg value ...', got {v!r}")
        variants[name.strip()] = shlex.split(args)
    if a.list:
        for name, args in variants.items():
            print(f"{name}: {shlex.join(args)}")
        return 0
    if not a.minutes > 0:
        p.error(f"--minutes: expected a positive training time, got {a.minutes}")
    if not Path(a.config).is_file():
        p.error(f"--config: {a.config}: file not found")
    unknown = [n for n in a.only or [] if n not in variants]
    if unknown:
        p.error(f"--only: unknown variants {unknown} (see --list)")
    sys.argv[1:] = []  # LightningCLI gets its arguments from us
    out = a.out.resolve()
    out.mkdir(parents=True, exist_ok=True)
    dataset = out / "procedural_bop"
    ensure_bop_dataset(dataset, procedural_objects(), **TEST_SET)
    table_path = out / "study.csv"
    rows = read_csv(table_path)
    config_text = Path(a.config).read_text()
    for name in a.only or list(variants):
        args = [*variants[name], *extra]
        digest = settings_digest(config_text, args, a.minutes, TEST_SET)
        if any(r["variant"] == name and r["digest"] == digest for r in rows):
            print(f"{name}: measured already")
            continue
        print(f"=== {name}: {shlex.join(args) or '(the config as it is)'}, {a.minutes:g} min", flush=True)
        row = run_variant(name, args, a.config, out, a.minutes, dataset) | {"digest": digest}
        rows = [r for r in rows if r["variant"] != name] + [row]
        write_csv_atomic(table_path, COLUMNS, rows)
    keys = ["steps", "images", "ar", "ar_vsd", "ar_mssd", "ar_mspd", "obj_iou", "frag_acc", "correct_share_median"]
    print("| variant | " + " | ".join(keys) + " |\n|---|" + "---:|" * len(keys))
    for r in rows:
        print(f"| {r['variant']} | " + " | ".join(str(r[k]) for k in keys) + " |")
    print(f"wrote {table_path}")
    return 0


if __name__ == "__main__":
    sys.exit(run_command(main))
