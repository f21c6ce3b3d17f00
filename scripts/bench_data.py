"""Data throughput: GT maps per image, samples/s of SyntheticScenes and BopScenes, and pyrender's floor.

For 1 and 5 objects per image at 640x480 it prints
  * the pyrender depth-only render of the scene at 640x480 (the floor any renderer-based GT pays),
  * our GT maps (render_gt_maps at stride 4): total ms, of which rendering, and the rest "on top of rendering",
  * samples/s of both datasets with 1 and 2 DataLoader workers (after worker start-up).

    python scripts/bench_data.py [--images 24] [--width 640 --height 480]
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time

import numpy as np
import torch
from torch.utils.data import DataLoader

from epos_lightning.data.datasets import BopScenes, SyntheticScenes, default_intrinsics
from epos_lightning.data.scenes import sample_instances
from epos_lightning.data.synthesize import write_bop_dataset
from epos_lightning.errors import run_command
from epos_lightning.objects.fragments import load_or_compute_fragments
from epos_lightning.objects.procedural import procedural_objects
from epos_lightning.render.gt_maps import render_gt_maps
from epos_lightning.render.renderer import Renderer


class TimedRenderer(Renderer):
    """A renderer that adds up the time spent inside pyrender."""

    seconds = 0.0

    def render(self, *args, **kwargs):
        t0 = time.perf_counter()
        try:
            return super().render(*args, **kwargs)
        finally:
            self.seconds += time.perf_counter() - t0


def gt_timing(models, frags, n_obj: int, width: int, height: int, reps: int) -> tuple[float, float, float]:
    renderer = TimedRenderer([m.mesh for m in models])
    K = default_intrinsics(width, height)
    rng = np.random.default_rng(0)
    scenes = [sample_instances(rng, len(models), K, width, height, n_obj, (400, 900)) for _ in range(reps)]
    pr = renderer._context(width, height)  # warm-up of both sizes
    renderer.render(K, scenes[0], width, height)
    render_gt_maps(renderer, K, scenes[0], frags, width, height)
    t0 = time.perf_counter()
    for s in scenes:
        renderer.render(K, s, width, height)  # the pyrender floor: one full-resolution render of the scene
    floor = (time.perf_counter() - t0) / reps
    renderer.seconds = 0.0
    t0 = time.perf_counter()
    for s in scenes:
        render_gt_maps(renderer, K, s, frags, width, height)
    total = (time.perf_counter() - t0) / reps
    del pr
    return floor * 1e3, total * 1e3, renderer.seconds / reps * 1e3


def throughput(ds, workers: int, n: int) -> float:
    dl = DataLoader(ds, batch_size=1, num_workers=workers, multiprocessing_context="spawn" if workers else None)
    it = iter(dl)
    next(it)  # start-up and warm-up are not counted
    t0 = time.perf_counter()
    count = 0
    for _ in it:
        count += 1
        if count >= n:
            break
    return count / (time.perf_counter() - t0)


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--images", type=int, default=24, help="images per measurement")
    p.add_argument("--width", type=int, default=640)
    p.add_argument("--height", type=int, default=480)
    p.add_argument("--fragments", type=int, default=64)
    a = p.parse_args(argv)
    torch.set_num_threads(1)
    models = procedural_objects()
    frags = [load_or_compute_fragments(m.vertices, a.fragments) for m in models]
    W, H = a.width, a.height
    print(f"GT maps at stride 4 for {W}x{H} images, {a.fragments} fragments, 1 core (torch threads = 1)")
    print(f"{'objects':>7} | {'pyrender depth 640x480 (floor)':>30} | {'GT maps total':>13} | "
          f"{'of which render':>15} | {'on top of rendering':>19}")
    for n_obj in (1, 5):
        floor, total, render = gt_timing(models, frags, n_obj, W, H, a.images)
        print(f"{n_obj:>7} | {floor:>27.1f} ms | {total:>10.1f} ms | {render:>12.1f} ms | {total - render:>16.1f} ms")
    print()
    print(f"samples/s (batch 1, {a.images} samples after start-up)")
    print(f"{'dataset':>16} | {'objects':>7} | {'workers':>7} | {'samples/s':>9} | {'ms/sample':>9}")
    with tempfile.TemporaryDirectory() as tmp:
        for n_obj in (1, 5):
            root = write_bop_dataset(f"{tmp}/bop{n_obj}", models, num_scenes=1, images_per_scene=a.images + 1,
                                     instances_per_image=(n_obj, n_obj), width=W, height=H,
                                     distance_mm=(400, 900), seed=1)
            sets = {"SyntheticScenes": SyntheticScenes(models, frags, num_samples=4 * a.images, width=W, height=H,
                                                       objects_per_image=(n_obj, n_obj), distance_mm=(400, 900)),
                    "BopScenes": BopScenes(str(root), models, frags, width=W, height=H)}
            for name, ds in sets.items():
                for workers in (1, 2):
                    r = throughput(ds, workers, a.images)
                    print(f"{name:>16} | {n_obj:>7} | {workers:>7} | {r:>9.1f} | {1e3 / r:>9.1f}")


if __name__ == "__main__":
    sys.exit(run_command(main))
