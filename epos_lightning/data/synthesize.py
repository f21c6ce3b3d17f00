"""Synthetic scenes rendered from meshes: the image of a random scene, and whole BOP-format datasets.

:func:`render_scene` draws a scene (poses, lighting, background) from a seed and renders its RGB image, depth and
instance map; :func:`write_bop_dataset` writes many such scenes in the BOP layout (rgb, depth with depth_scale,
mask, mask_visib, scene_camera/scene_gt/scene_gt_info and test_targets_bop19.json) so that our reader and the BOP
toolkit's readers load them alike. ``px_count_all`` and ``bbox_obj`` come from a render of the instance alone on a
canvas three times as large, as the toolkit's ``calc_gt_info`` does; visible masks come from the exact instance
map of the joint render (the toolkit's 15 mm depth test gives the same masks on noise-free renders).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from epos_lightning.bop import io
from epos_lightning.data.scenes import (
    OBJECT_SIZE,
    PhotoBackgrounds,
    check_placement,
    procedural_background,
    random_lighting,
    sample_instances,
)
from epos_lightning.objects.model import ObjectModel, save_models
from epos_lightning.render.gt_maps import render_alone_on_large_canvas
from epos_lightning.render.renderer import Instance, Renderer
from epos_lightning.utils import atomic_dir, read_json, settings_digest, write_json_atomic

#: BOP19 targets keep instances at least this visible.
MIN_VISIB_TARGET = 0.1

#: The demo's test set (``make demo``, ``scripts/learning_curve.py``): 20 images of 3 to 5 objects (repeats
#: allowed), mutual occlusion, 640x480, Kinect-like K, each object at distances where its diameter spans 20-40 % of
#: the image height (the procedural objects, about 100 mm across: 300-600 mm).
DEMO_TEST_SET = dict(num_scenes=4, images_per_scene=5, instances_per_image=(3, 5), width=640, height=480,
                     distance_mm=None, object_size=(0.2, 0.4), seed=20261212)


@dataclass
class SceneImage:
    """A rendered scene: rgb (H, W, 3) uint8 with background, depth_mm (H, W), instance (H, W) int (-1 = none)."""

    rgb: np.ndarray
    depth_mm: np.ndarray
    instance: np.ndarray
    instances: list[Instance]


def render_scene(renderer: Renderer, rng: np.random.Generator, K: np.ndarray, width: int, height: int,
                 num_instances: int, distance_mm: tuple[float, float] | None = (400.0, 1200.0),
                 repeat_objects: bool = False, backgrounds: PhotoBackgrounds | None = None,
                 diameters: list[float] | None = None, object_size: tuple[float, float] = OBJECT_SIZE) -> SceneImage:
    """Draw and render one random scene (poses as :func:`~epos_lightning.data.scenes.sample_instances` draws
    them, light, background: a photo crop from ``backgrounds``, else a procedural one)."""
    instances = sample_instances(rng, len(renderer.meshes), K, width, height, num_instances, distance_mm,
                                 repeat_objects=repeat_objects, diameters=diameters, object_size=object_size)
    out = renderer.render(K, instances, width, height, rgb=True, lighting=random_lighting(rng))
    bg = (procedural_background if backgrounds is None else backgrounds)(rng, height, width)
    rgb = np.where((out.instance >= 0)[..., None], out.rgb, bg)
    return SceneImage(rgb=rgb, depth_mm=out.depth_mm, instance=out.instance, instances=instances)


def _bbox(mask: np.ndarray, dx: int = 0, dy: int = 0) -> list[int]:
    ys, xs = np.nonzero(mask)
    if len(xs) == 0:
        return [-1, -1, -1, -1]
    return [int(xs.min()) - dx, int(ys.min()) - dy, int(xs.max() - xs.min() + 1), int(ys.max() - ys.min() + 1)]


def gt_info_and_masks(renderer: Renderer, K: np.ndarray, width: int, height: int, scene: SceneImage
                      ) -> tuple[list[dict], list[np.ndarray], list[np.ndarray]]:
    """BOP ``scene_gt_info`` records plus full and visible masks of every instance of a rendered scene."""
    infos, masks, masks_visib = [], [], []
    for k, inst in enumerate(scene.instances):
        alone = render_alone_on_large_canvas(renderer, K, inst, width, height)
        mask = alone[height:2 * height, width:2 * width]
        visib = scene.instance == k
        n_all = int(alone.sum())
        infos.append({"bbox_obj": _bbox(alone, width, height), "bbox_visib": _bbox(visib),
                      "px_count_all": n_all, "px_count_valid": int((mask & (scene.depth_mm > 0)).sum()),
                      "px_count_visib": int(visib.sum()),
                      "visib_fract": float(visib.sum() / n_all) if n_all else 0.0})
        masks.append(mask)
        masks_visib.append(visib)
    return infos, masks, masks_visib


def write_bop_dataset(out_dir: str | Path, models: list[ObjectModel], num_scenes: int = 2,
                      images_per_scene: int = 5, instances_per_image: tuple[int, int] = (3, 6),
                      width: int = 640, height: int = 480, K: np.ndarray | None = None,
                      distance_mm: tuple[float, float] | None = None, split: str = "test",
                      depth_scale: float = 0.1, seed: int = 0, repeat_objects: bool = True,
                      object_size: tuple[float, float] = OBJECT_SIZE) -> Path:
    """Render a BOP-format dataset of random multi-object scenes with mutual occlusion; returns ``out_dir``.

    The objects are at camera distances drawn from ``distance_mm``, or, when that is None, from the distances at
    which each object's diameter spans ``object_size`` of the image's shorter side
    (:func:`~epos_lightning.data.scenes.distance_range`).

    The arguments are checked before anything is rendered, and the dataset is written into a temporary folder
    that becomes ``out_dir`` when complete (an earlier dataset there is replaced then; a non-empty folder that is
    not a BOP dataset is refused). The object models go to ``models/`` and ``models_eval/``.
    """
    out_dir = Path(out_dir)
    for name, value in (("num_scenes", num_scenes), ("images_per_scene", images_per_scene), ("width", width),
                        ("height", height)):
        if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
            raise ValueError(f"{name}: expected a positive integer, got {value!r}")
    if not 1 <= instances_per_image[0] <= instances_per_image[1]:
        raise ValueError(f"instances_per_image: need 1 <= min <= max, got {instances_per_image}")
    check_placement(distance_mm, object_size)
    if not depth_scale > 0:
        raise ValueError(f"depth_scale: expected a positive number, got {depth_scale!r}")
    if not models:
        raise ValueError("models: no object models to render")
    if K is None:
        K = np.array([[572.4, 0.0, width / 2 - 0.5], [0.0, 573.6, height / 2 - 0.5], [0.0, 0.0, 1.0]])
    K = io.check_K(np.asarray(K, dtype=np.float64), "K")
    with atomic_dir(out_dir, replaceable=lambda p: (p / "camera.json").is_file()) as tmp:
        _write_scenes(tmp, models, num_scenes, images_per_scene, instances_per_image, width, height, K,
                      distance_mm, object_size, split, depth_scale, seed, repeat_objects)
    return out_dir


def _write_scenes(out_dir: Path, models, num_scenes, images_per_scene, instances_per_image, width, height, K,
                  distance_mm, object_size, split, depth_scale, seed, repeat_objects) -> None:
    save_models(out_dir / "models", models)
    save_models(out_dir / "models_eval", models)
    io.write_camera(out_dir / "camera.json", K, width, height, depth_scale)
    renderer = Renderer([m.mesh for m in models])
    obj_ids = [m.obj_id for m in models]
    diameters = [m.diameter for m in models]
    targets = []
    try:
        for scene_id in range(1, num_scenes + 1):
            sdir = out_dir / split / f"{scene_id:06d}"
            cams, gts, infos = {}, {}, {}
            for im_id in range(images_per_scene):
                rng = np.random.default_rng([seed, scene_id, im_id])
                n = int(rng.integers(instances_per_image[0], instances_per_image[1] + 1))
                scene = render_scene(renderer, rng, K, width, height, n, distance_mm, repeat_objects,
                                     diameters=diameters, object_size=object_size)
                info, masks, masks_visib = gt_info_and_masks(renderer, K, width, height, scene)
                io.write_image(sdir / "rgb" / f"{im_id:06d}.png", scene.rgb)
                io.write_depth(sdir / "depth" / f"{im_id:06d}.png", scene.depth_mm, depth_scale)
                for k, (m, mv) in enumerate(zip(masks, masks_visib)):
                    io.write_mask(sdir / "mask" / f"{im_id:06d}_{k:06d}.png", m)
                    io.write_mask(sdir / "mask_visib" / f"{im_id:06d}_{k:06d}.png", mv)
                cams[im_id] = {"cam_K": K, "depth_scale": depth_scale}
                gts[im_id] = [{"obj_id": obj_ids[i.obj_index], "cam_R_m2c": i.R_m2c, "cam_t_m2c": i.t_m2c}
                              for i in scene.instances]
                infos[im_id] = info
                counts: dict[int, int] = {}
                for g, inf in zip(gts[im_id], info):
                    if inf["visib_fract"] >= MIN_VISIB_TARGET:
                        counts[g["obj_id"]] = counts.get(g["obj_id"], 0) + 1
                targets += [{"scene_id": scene_id, "im_id": im_id, "obj_id": o, "inst_count": c}
                            for o, c in sorted(counts.items())]
            io.write_scene_camera(sdir / "scene_camera.json", cams)
            io.write_scene_gt(sdir / "scene_gt.json", gts)
            io.write_scene_gt_info(sdir / "scene_gt_info.json", infos)
        io.write_test_targets(out_dir / "test_targets_bop19.json", targets)
    finally:
        renderer.delete()


def ensure_bop_dataset(out_dir: str | Path, models: list[ObjectModel], force: bool = False, split: str = "test",
                       **settings) -> bool:
    """:func:`write_bop_dataset` unless ``out_dir`` holds one written with the same settings (a stamp file
    ``dataset_settings.json`` records them); returns whether it was (re)written."""
    out_dir = Path(out_dir)
    stamp = out_dir / "dataset_settings.json"
    digest = settings_digest(split, [m.obj_id for m in models], settings)
    if not force and stamp.is_file() and read_json(stamp).get("digest") == digest:
        return False
    stamp.unlink(missing_ok=True)
    write_bop_dataset(out_dir, models, split=split, **settings)
    write_json_atomic(stamp, {"digest": digest, "split": split, "settings": settings})
    return True
