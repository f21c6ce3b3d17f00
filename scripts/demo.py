"""The demo on the embedded default (the procedural objects), CPU only and offline.

What it does today, step by step, with timings:
  1. builds the seven procedural objects (mm, BOP symmetry annotations) and their 64 surface fragments (cached);
  2. writes a small BOP-format test set rendered from them (outputs/demo/procedural_bop; reused when present);
  3. renders a batch of synthetic training scenes with GT maps on the fly through EposDataModule, and reads one
     image of the BOP set back through BopScenes;
  4. saves a PNG grid per sample: input | object labels | fragment labels | fragment coordinates (RGB = xyz).

    python scripts/demo.py [--out outputs/demo] [--force]
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from epos_lightning.bop import BopDataset
from epos_lightning.bop.io import write_image
from epos_lightning.data.datamodule import EposDataModule
from epos_lightning.data.datasets import BopScenes
from epos_lightning.data.synthesize import write_bop_dataset
from epos_lightning.lit.panels import colorize_labels


def panel(sample: dict, num_objects: int, num_fragments: int) -> np.ndarray:
    """input | object labels | fragment labels | fragment coordinates, side by side, at input resolution."""
    img = sample["image"]
    H, W = img.shape[-2:]

    def up(x):
        return F.interpolate(x[None].float(), size=(H, W), mode="nearest")[0]

    fg = (sample["obj_label"] > 0)[None]
    obj = up(colorize_labels(sample["obj_label"], num_objects + 1))
    frag_id = torch.where(sample["obj_label"] > 0, sample["frag_label"] + 1, 0)
    frag = up(colorize_labels(frag_id, num_fragments + 1))
    coords = up(((sample["frag_coords"].permute(2, 0, 1) + 1) / 2).clamp(0, 1) * fg)
    grid = torch.cat([img, obj, frag, coords], dim=2)
    return (grid.permute(1, 2, 0).numpy() * 255).round().astype(np.uint8)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", default="outputs/demo")
    p.add_argument("--force", action="store_true", help="rebuild the BOP test set even if it exists")
    p.add_argument("--width", type=int, default=320)
    p.add_argument("--height", type=int, default=240)
    p.add_argument("--samples", type=int, default=4)
    a = p.parse_args()
    out = Path(a.out)
    torch.set_num_threads(2)
    t0 = time.perf_counter()

    dm = EposDataModule(image_width=a.width, image_height=a.height, num_fragments=64, train_samples=a.samples,
                        batch_size=a.samples, num_workers=0, objects_per_image=(3, 6), distance_mm=(300, 700),
                        val_source=None, augment=False)
    t = time.perf_counter()
    models, frags = dm.models, dm.fragments
    print(f"[1] {len(models)} procedural objects ({', '.join(m.name for m in models)}), {dm.num_fragments} fragments "
          f"each: {time.perf_counter() - t:.2f} s")

    bop_root = out / "procedural_bop"
    t = time.perf_counter()
    if a.force or not (bop_root / "test_targets_bop19.json").is_file():
        write_bop_dataset(bop_root, models, num_scenes=2, images_per_scene=5, instances_per_image=(3, 6),
                          width=640, height=480, distance_mm=(400, 900), seed=0)
        print(f"[2] wrote a BOP test set of 10 images to {bop_root}: {time.perf_counter() - t:.2f} s")
    else:
        print(f"[2] reusing the BOP test set in {bop_root} (--force rebuilds it)")
    ds = BopDataset(bop_root, "test")
    print(f"    {len(ds.image_keys)} images, {len(ds.targets)} BOP19 targets, objects {ds.obj_ids}")

    t = time.perf_counter()
    batch = next(iter(dm.train_dataloader()))
    dt = time.perf_counter() - t
    print(f"[3] synthetic batch of {a.samples} scenes at {a.width}x{a.height} with GT maps at stride {dm.stride}: "
          f"{dt:.2f} s ({1e3 * dt / a.samples:.0f} ms per image, renderer start-up included)")
    bop_scenes = BopScenes(str(bop_root), models, frags, width=a.width, height=a.height)
    t = time.perf_counter()
    bop_sample = bop_scenes[0]
    print(f"    one BOP test image resized to {a.width}x{a.height} with GT maps: {time.perf_counter() - t:.2f} s")

    samples = [{k: v[i] for k, v in batch.items()} for i in range(a.samples)] + [bop_sample]
    names = [f"synthetic_{i}" for i in range(a.samples)] + ["bop_test_000000"]
    for s, name in zip(samples, names):
        path = out / f"gt_maps_{name}.png"
        write_image(path, panel(s, dm.num_objects, dm.num_fragments))
        fg = s["obj_label"] > 0
        pairs = torch.unique(s["obj_label"][fg] * dm.num_fragments + s["frag_label"][fg])
        print(f"[4] {path}: {int(s['gt_valid'].sum())} instances, {int(fg.sum())} foreground cells, "
              f"{len(pairs)} distinct (object, fragment) labels")
    print(f"done in {time.perf_counter() - t0:.1f} s. Panels: input | object labels | fragment labels | "
          f"fragment coordinates.")


if __name__ == "__main__":
    main()
