"""Data throughput: GT maps per image, samples/s of SyntheticScenes and BopScenes, and pyrender's floor.

For 1 and 5 objects per image at 640x480 it prints
  * the pyrender depth-only render of the scene at 640x480 (the floor any renderer-based GT pays),
  * our GT maps (render_gt_maps at stride 4): total ms, of which rendering, and the rest "on top of rendering",
  * samples/s of both datasets with 1 and 2 DataLoader workers (after worker start-up),
  * a training sample of the demo (320x240, 6-10 objects) with our renderer, which keeps each mesh uploaded to GL,
    against pyrender's own per-frame upload (the GL buffers of the meshes a frame lacks freed, uploaded again
    when a later frame has them): ms per sample and the ratio, in one process, the two alternating.

    python scripts/bench_data.py [--images 24] [--width 640 --height 480] [--uploads-only]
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


def upload_comparison(models, frags, reps: int, rounds: int = 3) -> tuple[float, float]:
    """ms per demo training sample (SyntheticScenes.scene): meshes kept uploaded (ours), pyrender's upload."""
    import pyrender

    kw = dict(num_samples=10**6, width=320, height=240, objects_per_image=(6, 10), object_size=(0.2, 0.5))
    ours, theirs = SyntheticScenes(models, frags, **kw), SyntheticScenes(models, frags, **kw)
    inner = type(ours.renderer._context(320, 240).renderer._renderer)
    kept = inner.__dict__["_update_context"], inner.__dict__["delete"]
    default = pyrender.renderer.Renderer._update_context, pyrender.renderer.Renderer.delete

    def use(methods):
        inner._update_context, inner.delete = methods

    times = {True: [], False: []}
    try:
        for r in range(rounds + 1):  # round 0 warms both up
            for keep, ds in ((True, ours), (False, theirs)):
                use(kept if keep else default)
                t0 = time.perf_counter()
                for k in range(r * reps, (r + 1) * reps):
                    ds.scene(k)
                if r:
                    times[keep].append((time.perf_counter() - t0) / reps)
    finally:
        use(kept)
    return float(np.median(times[True])) * 1e3, float(np.median(times[False])) * 1e3


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--images", type=int, default=24, help="images per measurement")
    p.add_argument("--width", type=int, default=640)
    p.add_argument("--height", type=int, default=480)
    p.add_argument("--fragments", type=int, default=64)
    p.add_argument("--uploads-only", action="store_true", help="only the comparison of mesh uploads")
    a = p.parse_args(argv)
    torch.set_num_threads(1)
    models = procedural_objects()
    frags = [load_or_compute_fragments(m.vertices, a.fragments) for m in models]
    ours, theirs = upload_comparison(models, frags, a.images)
    print(f"demo training sample (320x240, 6-10 objects, {a.fragments} fragments, 1 core), median of 3 rounds of "
          f"{a.images}: meshes kept uploaded {ours:.1f} ms, pyrender's per-frame upload {theirs:.1f} ms: "
          f"ours / pyrender's {ours / theirs:.2f}")
    if a.uploads_only:
        return
    print()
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
