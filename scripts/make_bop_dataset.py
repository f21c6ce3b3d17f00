"""Render a BOP-format dataset of random multi-object scenes from a set of meshes (the procedural set by default).

    python scripts/make_bop_dataset.py --out outputs/procedural_bop --scenes 2 --images 10
    python scripts/make_bop_dataset.py --out my_bop --models path/to/models   # a BOP models/ folder
"""

from __future__ import annotations

import argparse
import sys
import time

from epos_lightning.data.scenes import OBJECT_SIZE
from epos_lightning.data.synthesize import write_bop_dataset
from epos_lightning.errors import run_command
from epos_lightning.objects.model import load_models
from epos_lightning.objects.procedural import procedural_objects


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", required=True, help="output dataset folder")
    p.add_argument("--models", default=None, help="BOP models folder (obj_XXXXXX.ply + models_info.json); "
                                                  "default: the procedural object set")
    p.add_argument("--scenes", type=int, default=2)
    p.add_argument("--images", type=int, default=10, help="images per scene")
    p.add_argument("--min-instances", type=int, default=3)
    p.add_argument("--max-instances", type=int, default=6)
    p.add_argument("--width", type=int, default=640)
    p.add_argument("--height", type=int, default=480)
    p.add_argument("--min-distance", type=float, default=None,
                   help="mm (with --max-distance; default: the distances that --object-size gives each object)")
    p.add_argument("--max-distance", type=float, default=None, help="mm")
    p.add_argument("--object-size", type=float, nargs=2, default=list(OBJECT_SIZE), metavar=("MIN", "MAX"),
                   help="without distances: each object's diameter spans MIN..MAX of the shorter image side "
                        "(default %(default)s)")
    p.add_argument("--split", default="test")
    p.add_argument("--seed", type=int, default=0)
    a = p.parse_args(argv)
    if (a.min_distance is None) != (a.max_distance is None):
        p.error("--min-distance and --max-distance: give both or neither")
    distance = None if a.min_distance is None else (a.min_distance, a.max_distance)
    models = load_models(a.models) if a.models else procedural_objects()
    t0 = time.perf_counter()
    out = write_bop_dataset(a.out, models, num_scenes=a.scenes, images_per_scene=a.images,
                            instances_per_image=(a.min_instances, a.max_instances), width=a.width, height=a.height,
                            distance_mm=distance, object_size=tuple(a.object_size), split=a.split, seed=a.seed)
    n = a.scenes * a.images
    print(f"wrote {n} images of {len(models)} objects to {out} in {time.perf_counter() - t0:.1f} s")


if __name__ == "__main__":
    sys.exit(run_command(main))
