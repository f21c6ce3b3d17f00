"""Data throughput: GT maps per image, samples/s of SyntheticScenes and BopScenes, and pyrender's floor.

For 1 and 5 objects per image at 640x480 it prints
  * the pyrender depth-only render of the scene at 640x480 (the floor any renderer-based GT pays),
  * our GT maps (render_gt_maps at stride 4): total ms, of which rendering, and the rest "on top of rendering",
  * samples/s of both datasets with 1 and 2 DataLoader workers (after worker start-up),
  * a training sample of the demo (320x240, 6-10 objects) with our renderer, which keeps each mesh uploaded to GL,
    against pyrender's own per-frame upload (the GL buffers of the meshes a frame lacks freed, uploaded again
    when a later frame has them), and with the visibility renders grouped (instances with disjoint boxes rendered
    "alone" together) against one render per instance: ms per sample and the ratio, in one process, the two
    alternating.

    python scripts/bench_data.py [--images 24] [--width 640 --height 480] [--uploads-only | --visibility-only]
"""

from __future__ import annotations

import argparse
import contextlib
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
from epos_lightning.render import gt_maps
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


def demo_sample_ms(variants: dict, reps: int, models, frags, rounds: int = 3) -> dict[str, float]:
    """ms per demo training sample (``SyntheticScenes.scene``, 320x240, 6-10 objects) under each variant: a name and
    a context manager factory that sets it up for the variant's dataset. One dataset per variant, the variants
    alternating: the median of ``rounds`` rounds of ``reps`` samples after a round of warm-up."""
    kw = dict(num_samples=10**6, width=320, height=240, objects_per_image=(6, 10), object_size=(0.2, 0.5))
    sets = {name: SyntheticScenes(models, frags, **kw) for name in variants}
    times: dict[str, list[float]] = {name: [] for name in variants}
    for r in range(rounds + 1):
        for name, use in variants.items():
            with use(sets[name]):
                t0 = time.perf_counter()
                for k in range(r * reps, (r + 1) * reps):
                    sets[name].scene(k)
                if r:
                    times[name].append((time.perf_counter() - t0) / reps)
    return {name: float(np.median(t)) * 1e3 for name, t in times.items()}


@contextlib.contextmanager
def pyrender_uploads(ds: SyntheticScenes):
    """pyrender's own per-frame upload (the GL buffers of the meshes a frame lacks freed, uploaded again later)
    instead of our renderer's kept meshes."""
    import pyrender

    inner = type(ds.renderer._context(ds.width, ds.height).renderer._renderer)
    kept = inner.__dict__["_update_context"], inner.__dict__["delete"]
    inner._update_context, inner.delete = pyrender.renderer.Renderer._update_context, pyrender.renderer.Renderer.delete
    try:
        yield
    finally:
        inner._update_context, inner.delete = kept


@contextlib.contextmanager
def one_visibility_render_per_instance(ds: SyntheticScenes):
    """Every instance that needs its alone-render gets a render of its own, instead of the grouped renders of
    instances with disjoint boxes."""
    grouped = gt_maps._disjoint_groups
    gt_maps._disjoint_groups = lambda boxes, indices: [[k] for k in indices]
    try:
        yield
    finally:
        gt_maps._disjoint_groups = grouped


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--images", type=int, default=24, help="images per measurement")
    p.add_argument("--width", type=int, default=640)
    p.add_argument("--height", type=int, default=480)
    p.add_argument("--fragments", type=int, default=64)
    p.add_argument("--uploads-only", action="store_true", help="only the comparison of mesh uploads")
    p.add_argument("--visibility-only", action="store_true", help="only the comparison of the visibility renders")
    a = p.parse_args(argv)
    torch.set_num_threads(1)
    models = procedural_objects()
    frags = [load_or_compute_fragments(m.vertices, a.fragments) for m in models]
    head = f"demo training sample (320x240, 6-10 objects, {a.fragments} fragments, 1 core), median of 3 rounds of " \
           f"{a.images}"
    if not a.visibility_only:
        ms = demo_sample_ms({"ours": contextlib.nullcontext, "pyrender": pyrender_uploads}, a.images, models, frags)
        print(f"{head}: meshes kept uploaded {ms['ours']:.1f} ms, pyrender's per-frame upload {ms['pyrender']:.1f} "
              f"ms: ours / pyrender's {ms['ours'] / ms['pyrender']:.2f}")
    if not a.uploads_only:
        ms = demo_sample_ms({"grouped": contextlib.nullcontext, "single": one_visibility_render_per_instance},
                            a.images, models, frags)
        print(f"{head}: visibility renders grouped {ms['grouped']:.1f} ms, one per instance {ms['single']:.1f} ms: "
              f"grouped / one per instance {ms['grouped'] / ms['single']:.2f}")
    if a.uploads_only or a.visibility_only:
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
