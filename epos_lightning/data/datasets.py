"""Training and validation samples with ground-truth maps rendered on the fly.

``SyntheticScenes``: k random objects in random poses in front of the camera (mutual occlusion, random lighting,
procedural backgrounds), a pure function of (seed, index), either whole frames or training windows cut from them
(``crop``; written by hand, with :class:`TrainingOrder`, since torch's samplers shuffle single indices and a
window must come from the scene its neighbours came from, and cannot start a pass mid-epoch). ``BopScenes``: images
and GT poses of a BOP split, the GT maps rendered from the poses (optionally intersected with BOP ``mask_visib``),
images resized to the configured size with K adjusted. Both return the same sample dict (batch-first after collation):

    image (3, H, W) float32 in [0, 1]; K (3, 3) float32 (input resolution)
    obj_label (h, w) int64 (0 = background, k + 1 = object index k); frag_label (h, w) int64
    frag_coords (h, w, 3) float32; gt_obj (I,) int64 (-1 = padding); gt_R (I, 3, 3); gt_t (I, 3) mm
    gt_valid (I,) bool; gt_visib (I,) float32; scene_id, im_id int64
    depth_mm (H, W) float32 test depth (0 = missing) and has_depth bool, for VSD in pose validation
    target_counts (m,) int64: instances to look for per object (BOP: the dataset's test_targets_bop19.json when
        present, else the GT instances with visib_fract >= 0.1, the rule that file follows)

``ImageFolder`` serves images without GT (a folder plus a camera file) with user-given targets, for prediction.

with h = H // stride, w = W // stride and I = ``max_instances``. The renderer lives in the dataset but opens its
GL context lazily in whichever process (DataLoader worker) renders first.
"""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch.utils.data import Dataset, Sampler

from epos_lightning.bop import io
from epos_lightning.bop.dataset import BopDataset, ImageKey
from epos_lightning.data.scenes import OBJECT_SIZE, PhotoBackgrounds, check_placement
from epos_lightning.data.synthesize import render_scene
from epos_lightning.objects.fragments import Fragments
from epos_lightning.objects.model import ObjectModel
from epos_lightning.render.gt_maps import render_gt_maps
from epos_lightning.render.renderer import Instance, Renderer


def default_intrinsics(width: int, height: int, focal_px: float | None = None) -> np.ndarray:
    """A pinhole K with the principal point at the image centre; the default focal length keeps the field of view
    of the LM-O/T-LESS Kinect-like cameras (572 px at 640 px width)."""
    f = 572.4 * width / 640.0 if focal_px is None else float(focal_px)
    return np.array([[f, 0.0, width / 2.0 - 0.5], [0.0, f, height / 2.0 - 0.5], [0.0, 0.0, 1.0]])


def _pose_tensors(instances: list[Instance], max_instances: int) -> dict[str, torch.Tensor]:
    """GT poses of a sample padded to ``max_instances``: gt_obj (-1 = padding), gt_R, gt_t, gt_valid."""
    I = max_instances
    gt_obj = torch.full((I,), -1, dtype=torch.int64)
    gt_R = torch.eye(3).repeat(I, 1, 1)
    gt_t = torch.zeros(I, 3)
    for k, inst in enumerate(instances):
        gt_obj[k] = inst.obj_index
        gt_R[k] = torch.as_tensor(np.asarray(inst.R_m2c, dtype=np.float32))
        gt_t[k] = torch.as_tensor(np.asarray(inst.t_m2c, dtype=np.float32))
    return {"gt_obj": gt_obj, "gt_R": gt_R, "gt_t": gt_t, "gt_valid": gt_obj >= 0}


class _GTDataset(Dataset):
    def __init__(self, models: list[ObjectModel], fragments: list[Fragments], width: int, height: int,
                 stride: int, max_instances: int, min_visib_fract: float):
        if len(models) != len(fragments):
            raise ValueError(f"fragments: expected one entry per model ({len(models)}), got {len(fragments)}")
        if width % stride or height % stride:
            raise ValueError(f"image size {width}x{height} must be divisible by the stride {stride}")
        self.models = models
        self.fragments = fragments
        self.width, self.height, self.stride = int(width), int(height), int(stride)
        self.max_instances = int(max_instances)
        self.min_visib_fract = float(min_visib_fract)
        self.renderer = Renderer([m.mesh for m in models])

    def _sample(self, rgb: np.ndarray, K: np.ndarray, instances: list[Instance], visib_fract=None, masks=None,
                scene_id: int = -1, im_id: int = -1, depth_mm: np.ndarray | None = None,
                target_counts: dict[int, int] | None = None) -> dict[str, torch.Tensor]:
        if len(instances) > self.max_instances:
            raise ValueError(f"max_instances: image (scene {scene_id}, im {im_id}) has {len(instances)} instances, "
                             f"more than max_instances={self.max_instances}")
        gt = render_gt_maps(self.renderer, K, instances, self.fragments, self.width, self.height, self.stride,
                            self.min_visib_fract, visib_fract, masks)
        n, I = len(instances), self.max_instances
        gt_visib = torch.zeros(I)
        gt_visib[:n] = gt.visib_fract
        counts = torch.zeros(len(self.models), dtype=torch.int64)
        if target_counts is not None:
            for k, c in target_counts.items():
                counts[k] = c
        else:
            for k, inst in enumerate(instances):
                if gt.visib_fract[k] >= 0.1:
                    counts[inst.obj_index] += 1
        return {
            "image": torch.from_numpy(np.array(rgb, dtype=np.uint8)).permute(2, 0, 1).float().div_(255.0),
            "K": torch.as_tensor(K, dtype=torch.float32),
            "obj_label": gt.obj_label, "frag_label": gt.frag_label, "frag_coords": gt.frag_coords,
            **_pose_tensors(instances, I), "gt_visib": gt_visib,
            "scene_id": torch.tensor(scene_id), "im_id": torch.tensor(im_id),
            "depth_mm": torch.zeros(self.height, self.width) if depth_mm is None else torch.from_numpy(
                np.array(depth_mm, dtype=np.float32)),
            "has_depth": torch.tensor(depth_mm is not None), "target_counts": counts,
        }


class SyntheticScenes(_GTDataset):
    """``num_samples`` random scenes of the given objects, deterministic per (seed, index).

    Args:
        objects_per_image: (min, max) number of instances per image.
        distance_mm: (min, max) camera distance of the object origins; None: each object at the distances where its
            diameter spans ``object_size`` (min, max) of the image's shorter side
            (:func:`~epos_lightning.data.scenes.distance_range`).
        focal_px: focal length; default: 572.4 px scaled to the width.
        backgrounds: photos behind the objects (:class:`PhotoBackgrounds`); None for procedural backgrounds.
        crop: (width, height) of training windows: each scene is rendered whole (``width`` x ``height``) and
            ``crops_per_image`` windows are cut from it, each centred (with a jitter of a quarter of its size) on a
            random foreground cell, at offsets that are multiples of the stride, with K shifted to the window. The
            objects keep their size in pixels, so a network trained on windows (fully convolutional) runs on whole
            frames; more of each window is foreground, and one render serves several windows. Samples
            ``k * crops_per_image .. + crops_per_image - 1`` are the windows of scene ``k`` (the last rendered
            scene is kept, so keep them together: :class:`TrainingOrder`). None: whole frames.
        views_per_scene: 1, or 2 for a second view of each rendered scene: the camera rolled by 180 degrees about
            its optical axis (:func:`roll_180`), an exact view of the same scene at the cost of flipping arrays, in
            which every object has another pose relative to the camera (in-distribution, as the object rotations
            are uniform). Samples ``k * g .. + g - 1`` (``g = crops_per_image * views_per_scene``) come from scene
            ``k``: first the windows of the scene as rendered, then those of the rolled view.
    """

    def __init__(self, models: list[ObjectModel], fragments: list[Fragments], num_samples: int = 1000,
                 width: int = 640, height: int = 480, stride: int = 4, objects_per_image: tuple[int, int] = (1, 5),
                 distance_mm: tuple[float, float] | None = None, focal_px: float | None = None, seed: int = 0,
                 max_instances: int = 16, min_visib_fract: float = 0.1, repeat_objects: bool = False,
                 backgrounds: PhotoBackgrounds | None = None, crop: tuple[int, int] | None = None,
                 crops_per_image: int = 1, object_size: tuple[float, float] = OBJECT_SIZE,
                 views_per_scene: int = 1):
        super().__init__(models, fragments, width, height, stride, max_instances, min_visib_fract)
        if crop is not None:
            crop = (int(crop[0]), int(crop[1]))
            if not (0 < crop[0] <= width and 0 < crop[1] <= height) or crop[0] % stride or crop[1] % stride:
                raise ValueError(f"crop: expected a window within the image size {width}x{height} whose sides are "
                                 f"multiples of the stride {stride}, got {crop[0]}x{crop[1]}")
        if crops_per_image < 1:
            raise ValueError(f"crops_per_image: expected a positive integer, got {crops_per_image}")
        if views_per_scene not in (1, 2):
            raise ValueError(f"views_per_scene: expected 1 or 2 (the scene and its 180-degree roll), got "
                             f"{views_per_scene}")
        self.crop, self.crops_per_image = crop, int(crops_per_image) if crop is not None else 1
        self.views_per_scene = int(views_per_scene)
        self._scene: tuple[int, dict] | None = None  # the last rendered scene (index, sample) of this process
        if not 1 <= objects_per_image[0] <= objects_per_image[1] <= max_instances:
            raise ValueError(f"objects_per_image: need 1 <= min <= max <= max_instances, got {objects_per_image}")
        self.num_samples = int(num_samples)
        self.objects_per_image = objects_per_image
        check_placement(distance_mm, object_size)
        self.distance_mm, self.object_size = distance_mm, tuple(object_size)
        self.diameters = [float(m.diameter) for m in models]
        self.K = default_intrinsics(width, height, focal_px)  # of the whole frame
        self.seed = int(seed)
        self.repeat_objects = repeat_objects
        self.backgrounds = backgrounds

    def __len__(self) -> int:
        return self.num_samples

    def __getitem__(self, index: int) -> dict[str, torch.Tensor]:
        if not 0 <= index < self.num_samples:
            raise IndexError(index)
        if self.group == 1:
            return self.scene(index)
        k, j = divmod(index, self.group)
        if self._scene is None or self._scene[0] != k:
            self._scene = (k, self.scene(k))
        sample = self._scene[1] if j < self.crops_per_image else roll_180(self._scene[1])
        return sample if self.crop is None else self.window(sample, np.random.default_rng([self.seed, k, j, 1]))

    @property
    def group(self) -> int:
        """How many consecutive samples come from one rendered scene (keep them together: :class:`TrainingOrder`)."""
        return self.crops_per_image * self.views_per_scene

    def scene(self, k: int) -> dict[str, torch.Tensor]:
        """The whole rendered scene ``k``."""
        rng = np.random.default_rng([self.seed, k])
        n = int(rng.integers(self.objects_per_image[0], self.objects_per_image[1] + 1))
        scene = render_scene(self.renderer, rng, self.K, self.width, self.height, n, self.distance_mm,
                             self.repeat_objects, self.backgrounds, self.diameters, self.object_size)
        return self._sample(scene.rgb, self.K, scene.instances, im_id=k, depth_mm=scene.depth_mm)

    def window(self, sample: dict[str, torch.Tensor], rng: np.random.Generator) -> dict[str, torch.Tensor]:
        """A ``crop`` window of a whole-scene sample around a random foreground cell (see ``crop``)."""
        (cw, ch), s = self.crop, self.stride
        fg = (sample["obj_label"] > 0).nonzero().numpy()
        if len(fg):
            i, j = fg[rng.integers(len(fg))]
            u, v = s * j + (s - 1) / 2.0, s * i + (s - 1) / 2.0
        else:
            u, v = rng.uniform(0, self.width), rng.uniform(0, self.height)
        u, v = u + rng.uniform(-0.25, 0.25) * cw, v + rng.uniform(-0.25, 0.25) * ch
        c0 = int(np.clip(np.round((u - cw / 2) / s), 0, (self.width - cw) // s))
        r0 = int(np.clip(np.round((v - ch / 2) / s), 0, (self.height - ch) // s))
        x0, y0, cells = s * c0, s * r0, (slice(r0, r0 + ch // s), slice(c0, c0 + cw // s))
        out = dict(sample)
        out["image"] = sample["image"][:, y0:y0 + ch, x0:x0 + cw].clone()
        out["depth_mm"] = sample["depth_mm"][y0:y0 + ch, x0:x0 + cw].clone()
        for key in ("obj_label", "frag_label", "frag_coords"):
            out[key] = sample[key][cells].clone()
        out["K"] = sample["K"].clone()
        out["K"][0, 2] -= x0
        out["K"][1, 2] -= y0
        return out


def roll_180(sample: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """The sample as seen by its camera rolled by 180 degrees about the optical axis: exact, not resampled.

    The roll maps pixel (u, v) to (W - 1 - u, H - 1 - v) when the principal point moves to (W - 1 - cx, H - 1 - cy),
    so the image, depth and the GT maps at the stride are flipped in both axes (cell centres map onto cell centres
    as the sides are multiples of the stride), the fragment labels and coordinates keep their values (they live on
    the models), and each pose becomes ``diag(-1, -1, 1) (R, t)``. Visibility is unchanged (the frame maps onto
    itself); the depth values too."""
    out = dict(sample)
    out["image"] = sample["image"].flip(1, 2)
    for key in ("depth_mm", "obj_label", "frag_label", "frag_coords"):
        out[key] = sample[key].flip(0, 1)
    H, W = sample["image"].shape[1:]
    K = sample["K"].clone()
    K[0, 2], K[1, 2] = W - 1 - K[0, 2], H - 1 - K[1, 2]
    out["K"] = K
    roll = torch.tensor([-1.0, -1.0, 1.0])
    valid = sample["gt_valid"]
    out["gt_R"], out["gt_t"] = sample["gt_R"].clone(), sample["gt_t"].clone()
    out["gt_R"][valid] = roll[:, None] * sample["gt_R"][valid]
    out["gt_t"][valid] = roll * sample["gt_t"][valid]
    return out


class TrainingOrder(Sampler[int]):
    """The order of the training samples: a shuffle that is a function of (seed, epoch), with whole groups of
    ``group`` consecutive indices kept together (the windows of one scene of :class:`SyntheticScenes`, so that one
    render serves a group).

    Lightning sets the epoch (``set_epoch``); each pass also moves on to the next epoch by itself, for use outside
    Lightning. :meth:`start_at` makes the next pass begin ``skip`` samples into an epoch's order: that is how a
    training resumed from a mid-epoch checkpoint goes on with the samples it had not seen
    (:meth:`EposDataModule.train_dataloader`) instead of the epoch's first ones again. The length stays the epoch's,
    as Lightning counts the epoch's batches from its checkpoint on.
    """

    def __init__(self, num_samples: int, group: int = 1, seed: int = 0):
        self.num_samples, self.group, self.seed = int(num_samples), max(1, int(group)), int(seed)
        self.epoch, self._skip = 0, 0

    def __len__(self) -> int:
        return self.num_samples

    def set_epoch(self, epoch: int) -> None:
        self.epoch = int(epoch)

    def start_at(self, epoch: int, skip: int) -> None:
        """The next pass is epoch ``epoch`` without its first ``skip`` samples."""
        if not 0 <= skip <= self.num_samples:
            raise ValueError(f"skip: expected 0..{self.num_samples} samples, got {skip}")
        self.epoch, self._skip = int(epoch), int(skip)

    def order(self, epoch: int) -> list[int]:
        """Every index once, in epoch ``epoch``'s order."""
        g = torch.Generator().manual_seed(self.seed + epoch)
        groups = torch.randperm(-(-self.num_samples // self.group), generator=g).tolist()
        return [i for k in groups for i in range(k * self.group, min((k + 1) * self.group, self.num_samples))]

    def __iter__(self):
        order = self.order(self.epoch)[self._skip:]
        self.epoch, self._skip = self.epoch + 1, 0
        return iter(order)


def resize_image_and_K(rgb: np.ndarray, K: np.ndarray, width: int, height: int, where: str
                       ) -> tuple[np.ndarray, np.ndarray, float]:
    """Resize an (h, w, 3) uint8 image to ``width`` x ``height`` (same aspect ratio) and adjust K under the
    pixel-centre rule (u' + 0.5 = s (u + 0.5)); returns the image, K and the scale."""
    h0, w0 = rgb.shape[:2]
    if (w0, h0) == (width, height):
        return rgb, K, 1.0
    s = height / h0
    if round(w0 * s) != width:
        raise ValueError(f"{where}: image {w0}x{h0} cannot be resized to {width}x{height} without changing its "
                         f"aspect ratio")
    img = torch.from_numpy(np.array(rgb)).permute(2, 0, 1)[None].float()
    img = F.interpolate(img, size=(height, width), mode="bilinear", antialias=True, align_corners=False)
    K = np.array(K, dtype=np.float64)
    K[:2, :2] *= s
    K[:2, 2] = (K[:2, 2] + 0.5) * s - 0.5
    return img[0].permute(1, 2, 0).round().clamp(0, 255).to(torch.uint8).numpy(), K, s


class ImageFolder(Dataset):
    """Images of a folder (png/jpg, sorted by name) with one camera file, for prediction without GT.

    Args:
        folder: the images; camera: JSON with fx, fy, cx, cy, width, height (the BOP ``camera.json`` layout).
        num_objects: m; targets: {object index: instances to look for in every image}.
        width, height: network input size (images are resized to it, K adjusted).
    """

    def __init__(self, folder: str, camera: str, num_objects: int, targets: dict[int, int], width: int = 640,
                 height: int = 480, max_instances: int = 16):
        self.folder = Path(folder)
        if not self.folder.is_dir():
            raise FileNotFoundError(f"{self.folder}: image folder not found")
        self.files = sorted(p for p in self.folder.iterdir() if p.suffix.lower() in (".png", ".jpg", ".jpeg"))
        if not self.files:
            raise ValueError(f"{self.folder}: no .png or .jpg images")
        self.camera = io.read_camera(camera)
        self.width, self.height, self.max_instances = width, height, max_instances
        self.counts = torch.zeros(num_objects, dtype=torch.int64)
        for k, c in targets.items():
            if not 0 <= k < num_objects:
                raise ValueError(f"targets: object index {k} is not in 0..{num_objects - 1}")
            self.counts[k] = int(c)

    def __len__(self) -> int:
        return len(self.files)

    def image_file(self, scene_id: int, im_id: int) -> Path:
        """The image file of sample ``im_id`` (``scene_id`` is always 0), for the per-image outputs of prediction."""
        return self.files[im_id]

    def __getitem__(self, index: int) -> dict[str, torch.Tensor]:
        path = self.files[index]
        rgb = io.read_image(path)
        cam = self.camera
        if rgb.shape[:2] != (cam["height"], cam["width"]):
            raise ValueError(f"{path}: image is {rgb.shape[1]}x{rgb.shape[0]} but the camera file says "
                             f"{cam['width']}x{cam['height']}")
        rgb, K, _ = resize_image_and_K(rgb, cam["K"], self.width, self.height, str(path))
        I = self.max_instances
        return {"image": torch.from_numpy(np.array(rgb)).permute(2, 0, 1).float().div_(255.0),
                "K": torch.as_tensor(K, dtype=torch.float32), **_pose_tensors([], I), "gt_visib": torch.zeros(I),
                "scene_id": torch.tensor(0), "im_id": torch.tensor(index), "target_counts": self.counts.clone()}


class BopScenes(_GTDataset):
    """Images and GT of a BOP split, GT maps rendered on the fly.

    Instances of objects outside ``models`` are not rendered (their pixels are background unless they occlude,
    which only ``use_masks_visib`` can tell). Images are resized to ``width`` x ``height`` (same aspect ratio),
    with K adjusted under the pixel-centre rule.
    """

    def __init__(self, root: str, models: list[ObjectModel], fragments: list[Fragments], split: str = "test",
                 width: int = 640, height: int = 480, stride: int = 4, use_masks_visib: bool = False,
                 max_instances: int = 32, min_visib_fract: float = 0.1, image_keys: list | None = None):
        super().__init__(models, fragments, width, height, stride, max_instances, min_visib_fract)
        self.bop = BopDataset(root, split)
        self.keys = list(image_keys) if image_keys is not None else self.bop.image_keys
        self.index_of = {m.obj_id: i for i, m in enumerate(models)}
        self.use_masks_visib = use_masks_visib
        # The dataset's own BOP19 targets, when it has them, decide what to look for in each image.
        self.targets: dict[tuple[int, int], dict[int, int]] | None = None
        if self.bop.targets is not None:
            if (self.bop.eval_models_dir / "models_info.json").is_file():  # the rule scripts/eval_bop.py applies
                self.bop.check_targets(self.bop.targets, f"{self.bop.root / 'test_targets_bop19.json'}: targets")
            self.targets = {}
            skipped = sorted({t["obj_id"] for t in self.bop.targets} - set(self.index_of))
            if skipped:
                warnings.warn(f"{self.bop.root / 'test_targets_bop19.json'}: targets of obj_ids {skipped} are "
                              f"skipped: they are not in the object set ({sorted(self.index_of)})", stacklevel=2)
            for t in self.bop.targets:
                if t["obj_id"] in self.index_of:
                    per_image = self.targets.setdefault((t["scene_id"], t["im_id"]), {})
                    per_image[self.index_of[t["obj_id"]]] = t["inst_count"]

    def __len__(self) -> int:
        return len(self.keys)

    def image_file(self, scene_id: int, im_id: int) -> Path:
        """The image file of (scene_id, im_id), for the per-image outputs of prediction."""
        return self.bop.image_path(ImageKey(scene_id, im_id))

    def __getitem__(self, index: int) -> dict[str, torch.Tensor]:
        key = self.keys[index]
        rgb, K = self.bop.image(key), self.bop.K(key).copy()
        gts, infos = self.bop.gt(key), self.bop.gt_info(key)
        masks = self.bop.masks_visib(key) if self.use_masks_visib else None
        depth = self.bop.depth(key) if self.bop.has_depth(key) else None
        keep = [k for k, g in enumerate(gts) if g["obj_id"] in self.index_of]
        instances = [Instance(self.index_of[gts[k]["obj_id"]], gts[k]["cam_R_m2c"], gts[k]["cam_t_m2c"])
                     for k in keep]
        visib = None if infos is None else [infos[k]["visib_fract"] for k in keep]
        rgb, K, scale = resize_image_and_K(rgb, K, self.width, self.height, str(self.bop.image_path(key)))
        if scale != 1.0:
            if masks is not None:
                masks = [F.interpolate(torch.from_numpy(m)[None, None].float(), size=(self.height, self.width),
                                       mode="nearest")[0, 0].bool().numpy() for m in masks]
            if depth is not None:
                depth = F.interpolate(torch.from_numpy(depth)[None, None], size=(self.height, self.width),
                                      mode="nearest")[0, 0].numpy()
        if masks is not None:
            masks = [masks[k] for k in keep]
        targets = None if self.targets is None else self.targets.get((key.scene_id, key.im_id), {})
        return self._sample(rgb, K, instances, visib, masks, key.scene_id, key.im_id, depth, targets)
