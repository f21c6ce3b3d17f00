"""Reader of a BOP scenewise dataset folder: camera, models, scenes of a split and the BOP19 test targets.

Layout (bop_toolkit ``docs/bop_datasets_format.md``)::

    DATASET/camera.json  test_targets_bop19.json  models/  models_eval/
    DATASET/SPLIT/SCENE_ID/scene_camera.json scene_gt.json scene_gt_info.json rgb|gray/ depth/ mask/ mask_visib/

Only what exists is required: a split without depth or masks (such as real test images) is read without
complaint, and the accessors say plainly when something asked for is not there.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cache, cached_property
from pathlib import Path

import numpy as np

from epos_lightning.bop import io
from epos_lightning.bop.io import read_models_info
from epos_lightning.objects.model import ObjectModel, load_models

_IMAGE_DIRS = ("rgb", "gray")
_IMAGE_EXTS = (".png", ".jpg", ".jpeg", ".tif", ".tiff")


@dataclass(frozen=True)
class ImageKey:
    scene_id: int
    im_id: int


class BopDataset:
    """A BOP dataset split.

    Args:
        root: the dataset folder.
        split: split folder name, e.g. ``"test"``, ``"train_pbr"``, ``"test_primesense"``.
        models_dir: model folder used for rendering ground truth (default ``models``).
        eval_models_dir: model folder used for evaluation (default ``models_eval``, falling back to ``models``).
    """

    def __init__(self, root: str | Path, split: str = "test", models_dir: str = "models",
                 eval_models_dir: str = "models_eval"):
        self.root = Path(root)
        self.split = split
        if not self.root.is_dir():
            raise FileNotFoundError(f"{self.root}: BOP dataset folder not found")
        self.split_dir = self.root / split
        if not self.split_dir.is_dir():
            raise FileNotFoundError(f"{self.split_dir}: split folder not found")
        self.models_dir = self.root / models_dir
        eval_dir = self.root / eval_models_dir
        self.eval_models_dir = eval_dir if eval_dir.is_dir() else self.models_dir
        self.scene_ids = sorted(int(p.name) for p in self.split_dir.iterdir() if p.is_dir() and p.name.isdigit())
        if not self.scene_ids:
            raise ValueError(f"{self.split_dir}: no scene folders (NNNNNN) found")

    def scene_dir(self, scene_id: int) -> Path:
        return self.split_dir / f"{scene_id:06d}"

    @cached_property
    def camera(self) -> dict | None:
        """``camera.json`` (fx, fy, cx, cy, width, height, K), or None when the dataset has none."""
        p = self.root / "camera.json"
        return io.read_camera(p) if p.is_file() else None

    @cached_property
    def models_info(self) -> dict[int, dict]:
        """``models_info.json`` of the evaluation models (diameters and symmetries)."""
        return read_models_info(self.eval_models_dir / "models_info.json")

    @cached_property
    def obj_ids(self) -> list[int]:
        return sorted(self.models_info)

    def load_models(self, obj_ids: list[int] | None = None, evaluation: bool = False) -> list[ObjectModel]:
        return load_models(self.eval_models_dir if evaluation else self.models_dir, obj_ids)

    @cache  # noqa: B019 (a dataset lives as long as its process; the scene files are read once)
    def scene_camera(self, scene_id: int) -> dict[int, dict]:
        return io.read_scene_camera(self.scene_dir(scene_id) / "scene_camera.json")

    @cache  # noqa: B019 (a dataset lives as long as its process; the scene files are read once)
    def scene_gt(self, scene_id: int) -> dict[int, list[dict]]:
        p = self.scene_dir(scene_id) / "scene_gt.json"
        return io.read_scene_gt(p) if p.is_file() else {}

    @cache  # noqa: B019 (a dataset lives as long as its process; the scene files are read once)
    def scene_gt_info(self, scene_id: int) -> dict[int, list[dict]]:
        p = self.scene_dir(scene_id) / "scene_gt_info.json"
        return io.read_scene_gt_info(p) if p.is_file() else {}

    @cached_property
    def image_keys(self) -> list[ImageKey]:
        """All images of the split with a camera entry, sorted by (scene_id, im_id)."""
        return [ImageKey(s, i) for s in self.scene_ids for i in sorted(self.scene_camera(s))]

    @cached_property
    def targets(self) -> list[dict] | None:
        """BOP19 test targets (``test_targets_bop19.json``), or None when the dataset has none."""
        p = self.root / "test_targets_bop19.json"
        return io.read_test_targets(p) if p.is_file() else None

    def check_targets(self, targets: list[dict], where: str = "targets") -> None:
        """Refuse targets naming an image not in the split or an object without an evaluation model: the one
        rule of ``epos predict`` and ``scripts/eval_bop.py``."""
        known_images = {(k.scene_id, k.im_id) for k in self.image_keys}
        known_objs = set(self.obj_ids)
        for i, t in enumerate(targets):
            key = (int(t["scene_id"]), int(t["im_id"]))
            if key not in known_images:
                raise ValueError(f"{where}[{i}]: scene {key[0]} image {key[1]} is not in {self.split_dir}")
            if int(t["obj_id"]) not in known_objs:
                raise ValueError(f"{where}[{i}]: obj_id {t['obj_id']} has no evaluation model in "
                                 f"{self.eval_models_dir} (known: {sorted(known_objs)})")

    def K(self, key: ImageKey) -> np.ndarray:
        cams = self.scene_camera(key.scene_id)
        if key.im_id not in cams:
            raise KeyError(f"{self.scene_dir(key.scene_id) / 'scene_camera.json'}: no image {key.im_id}")
        return cams[key.im_id]["cam_K"]

    def gt(self, key: ImageKey) -> list[dict]:
        """GT instances of an image (empty when the split has no scene_gt.json)."""
        gts = self.scene_gt(key.scene_id)
        if gts and key.im_id not in gts:
            raise KeyError(f"{self.scene_dir(key.scene_id) / 'scene_gt.json'}: no image {key.im_id}")
        return gts.get(key.im_id, [])

    def gt_info(self, key: ImageKey) -> list[dict] | None:
        infos = self.scene_gt_info(key.scene_id)
        if not infos:
            return None
        if key.im_id not in infos:
            raise KeyError(f"{self.scene_dir(key.scene_id) / 'scene_gt_info.json'}: no image {key.im_id}")
        if len(infos[key.im_id]) != len(self.gt(key)):
            raise ValueError(f"{self.scene_dir(key.scene_id) / 'scene_gt_info.json'}: image {key.im_id} has "
                             f"{len(infos[key.im_id])} entries but scene_gt.json has {len(self.gt(key))}")
        return infos[key.im_id]

    def image_path(self, key: ImageKey) -> Path:
        d = self.scene_dir(key.scene_id)
        for sub in _IMAGE_DIRS:
            for ext in _IMAGE_EXTS:
                p = d / sub / f"{key.im_id:06d}{ext}"
                if p.is_file():
                    return p
        raise FileNotFoundError(f"{d}: no image {key.im_id:06d} in rgb/ or gray/")

    def image(self, key: ImageKey) -> np.ndarray:
        """(H, W, 3) uint8 image."""
        return io.read_image(self.image_path(key))

    def has_depth(self, key: ImageKey | None = None) -> bool:
        key = key or self.image_keys[0]
        return (self.scene_dir(key.scene_id) / "depth" / f"{key.im_id:06d}.png").is_file()

    def depth(self, key: ImageKey) -> np.ndarray:
        """(H, W) float32 depth in mm."""
        p = self.scene_dir(key.scene_id) / "depth" / f"{key.im_id:06d}.png"
        if not p.is_file():
            raise FileNotFoundError(f"{p}: this split has no depth for image {key.im_id}")
        depth = io.read_depth(p, self.scene_camera(key.scene_id)[key.im_id]["depth_scale"])
        try:
            image = self.image_path(key)
            w, h = io.read_image_size(image)
        except FileNotFoundError:  # a split without colour images: the camera's size
            image, cam = self.root / "camera.json", self.camera
            w, h = (cam["width"], cam["height"]) if cam else (depth.shape[1], depth.shape[0])
        if depth.shape != (h, w):
            raise ValueError(f"{p}: the depth image is {depth.shape[1]}x{depth.shape[0]} px but {image} is "
                             f"{w}x{h} px (VSD needs depth at the image's size)")
        return depth

    def has_masks_visib(self, key: ImageKey) -> bool:
        return (self.scene_dir(key.scene_id) / "mask_visib" / f"{key.im_id:06d}_000000.png").is_file()

    def masks_visib(self, key: ImageKey) -> list[np.ndarray]:
        """Visible masks of the GT instances, in scene_gt order, each (H, W) bool."""
        d = self.scene_dir(key.scene_id) / "mask_visib"
        return [io.read_mask(d / f"{key.im_id:06d}_{k:06d}.png") for k in range(len(self.gt(key)))]
