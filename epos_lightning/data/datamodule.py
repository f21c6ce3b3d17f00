"""``EposDataModule``: objects, fragments and the train/val datasets behind one LightningDataModule.

The objects are the procedural set or a BOP ``models`` folder; their fragments are computed once and cached on
disk. Training data is synthetic (rendered on the fly) or a BOP split; validation likewise. Photometric
augmentation runs on the batch's device after transfer (``on_after_batch_transfer``), during training only. The
object and fragment counts are exposed as properties for LightningCLI ``link_arguments``.

This and ``lit/`` are the only places outside ``cli.py`` that import lightning.
"""

from __future__ import annotations

import hashlib
import warnings
from functools import cached_property
from pathlib import Path

import lightning as L
import numpy as np
import torch
from torch.utils.data import DataLoader

from epos_lightning.data.augment import PhotometricAugmentation
from epos_lightning.data.datasets import BopScenes, ImageFolder, SyntheticScenes, TrainingOrder
from epos_lightning.data.scenes import OBJECT_SIZE, PhotoBackgrounds, check_placement
from epos_lightning.model.deeplab import LABEL_STRIDE
from epos_lightning.objects.fragments import Fragments, load_or_compute_fragments
from epos_lightning.objects.model import ObjectModel, load_models
from epos_lightning.objects.prepare import fragment_cache_of, models_dir_of
from epos_lightning.objects.procedural import procedural_objects


class EposDataModule(L.LightningDataModule):
    """Data for EPOS training and validation.

    Args:
        objects: ``"procedural"``, a BOP models folder (``obj_XXXXXX.ply`` + ``models_info.json``), a folder
            written by ``epos objects prepare`` (its ``models/``), or None for the ``models`` folder of
            ``train_source`` when that is a BOP dataset.
        object_ids: BOP obj_ids to use (default: all in the folder).
        num_fragments: fragments per object (the paper: 64).
        image_width, image_height: input size in px (BOP images are resized to it; multiples of the network's
            output stride, ``model.deeplab.LABEL_STRIDE`` = 4, at which the GT maps are rendered).
        train_source: ``"synthetic"`` or a BOP dataset folder; train_split: its split.
        val_source: ``"synthetic"``, a BOP dataset folder, or None for no validation; val_split: its split.
        train_samples: synthetic images per epoch; val_samples: synthetic validation images (or a cap on BOP ones).
        objects_per_image: (min, max) instances per synthetic scene.
        distance_mm: (min, max) camera distances of the synthetic instances (mm), e.g. those of the images the
            network is for; None (default): each object at the distances where its diameter spans ``object_size``
            (min, max) of the image's shorter side, so the scenes follow from the objects and the camera.
        train_crop: [width, height] of the synthetic training images: windows around the objects of scenes rendered
            at image_width x image_height, ``crops_per_image`` per scene (see ``SyntheticScenes``); validation and
            prediction see whole frames. A side longer than the frame's is the frame's; None: whole frames.
        views_per_scene: 2 trains on each synthetic scene twice, as rendered and with the camera rolled by 180
            degrees (exact, almost free; see ``SyntheticScenes``), so a rendered scene serves two training images
            (for where rendering limits the training; on 2 CPU cores it did not pay at 20 minutes: README).
        augment: photometric augmentation of training batches (kornia), with its strengths below.
        use_masks_visib: intersect BOP GT maps with mask_visib (when the split has it).
        fragment_cache_dir: where fragments are cached (default: the ``fragments/`` folder of a prepared objects
            folder, else ``~/.cache/epos_lightning/fragments``).
        backgrounds_dir: a folder of photos behind the synthetic scenes (random crops, resized); None for the
            procedural backgrounds.
        predict_source: what ``epos predict`` runs on: a BOP dataset folder (split ``val_split``) or a folder of
            images; default ``val_source``. predict_camera: the camera JSON (fx, fy, cx, cy, width, height) of an
            image folder. predict_targets: {obj_id: instances} to look for in every image of an image folder.
    """

    def __init__(self, objects: str | None = "procedural", object_ids: list[int] | None = None, num_fragments: int = 64,
                 image_width: int = 640, image_height: int = 480,
                 train_source: str = "synthetic", train_split: str = "train_pbr",
                 val_source: str | None = "synthetic", val_split: str = "test",
                 train_samples: int = 1000, val_samples: int = 20, objects_per_image: tuple[int, int] = (1, 5),
                 distance_mm: tuple[float, float] | None = None, object_size: tuple[float, float] = OBJECT_SIZE,
                 batch_size: int = 4, num_workers: int = 2,
                 persistent_workers: bool = True, augment: bool = True, brightness: float = 0.3,
                 contrast: float = 0.3, saturation: float = 0.3, hue: float = 0.05, noise_std: float = 0.03,
                 max_blur_sigma: float = 1.5, use_masks_visib: bool = False, max_instances: int = 16,
                 min_visib_fract: float = 0.1, seed: int = 0, fragment_cache_dir: str | None = None,
                 predict_source: str | None = None, predict_camera: str | None = None,
                 predict_targets: dict[int, int] | None = None, backgrounds_dir: str | None = None,
                 train_crop: tuple[int, int] | None = None, crops_per_image: int = 1, views_per_scene: int = 1):
        super().__init__()
        if num_fragments < 1:
            raise ValueError(f"num_fragments: expected a positive integer, got {num_fragments}")
        if batch_size < 1:
            raise ValueError(f"batch_size: expected a positive integer, got {batch_size}")
        if crops_per_image < 1 or (crops_per_image > 1 and train_crop is None):
            raise ValueError(f"crops_per_image: expected 1, or a positive integer with train_crop, got "
                             f"{crops_per_image}")
        if views_per_scene not in (1, 2) or (views_per_scene == 2 and train_source != "synthetic"):
            raise ValueError(f"views_per_scene: expected 1, or 2 with synthetic training scenes (the scene and its "
                             f"180-degree roll), got {views_per_scene} (train_source {train_source!r})")
        if train_crop is not None:
            if train_source != "synthetic":
                raise ValueError(f"train_crop: windows are drawn from synthetic scenes only, but train_source is "
                                 f"{train_source!r}")
            train_crop = tuple(int(v) for v in train_crop)
            if len(train_crop) != 2 or min(train_crop) < 1 or train_crop[0] % LABEL_STRIDE or \
                    train_crop[1] % LABEL_STRIDE:
                raise ValueError(f"train_crop: expected [width, height], positive multiples of the stride "
                                 f"{LABEL_STRIDE}, got {list(train_crop)}")
            train_crop = (min(train_crop[0], image_width), min(train_crop[1], image_height))
            if train_crop == (image_width, image_height):  # windows as large as the frame are the frame
                train_crop, crops_per_image = None, 1
        self.save_hyperparameters()
        self.objects = objects
        self.object_ids = object_ids
        self.num_fragments_ = int(num_fragments)
        self.image_width, self.image_height = image_width, image_height
        self.train_source, self.train_split = train_source, train_split
        self.val_source, self.val_split = val_source, val_split
        self.train_samples, self.val_samples = train_samples, val_samples
        distance_mm = None if distance_mm is None else tuple(float(v) for v in distance_mm)
        object_size = tuple(float(v) for v in object_size)
        check_placement(distance_mm, object_size, "data.")
        self.objects_per_image, self.distance_mm, self.object_size = tuple(objects_per_image), distance_mm, object_size
        self.batch_size, self.num_workers = batch_size, num_workers
        self.persistent_workers = persistent_workers and num_workers > 0
        self.use_masks_visib, self.max_instances = use_masks_visib, max_instances
        self.min_visib_fract, self.seed = min_visib_fract, seed
        self.fragment_cache_dir = fragment_cache_dir
        self.backgrounds_dir = backgrounds_dir
        self.train_crop, self.crops_per_image = train_crop, int(crops_per_image)
        self.views_per_scene = int(views_per_scene)
        # Checked now, not at the first rendered sample: a bad folder fails before the model is built.
        self.backgrounds = PhotoBackgrounds(backgrounds_dir) if backgrounds_dir is not None else None
        self.predict_source, self.predict_camera = predict_source, predict_camera
        self.predict_targets = predict_targets
        self.augmentation = PhotometricAugmentation(brightness, contrast, saturation, hue,
                                                    (0.1, max(max_blur_sigma, 0.1)), 0.5, noise_std, 0.5) \
            if augment else None
        self.train_set = self.val_set = None

    # ----- objects and fragments (available before setup, for argument linking) -----
    @cached_property
    def models(self) -> list[ObjectModel]:
        if self.objects is None:
            if self.train_source == "synthetic":
                raise ValueError("data.objects: give 'procedural', a folder written by `epos objects prepare` or a "
                                 "BOP models folder (objects default to the models of train_source only when that "
                                 "is a BOP dataset)")
            return load_models(f"{self.train_source}/models", self.object_ids)
        if self.objects == "procedural":
            models = procedural_objects()
            if self.object_ids is not None:
                known = {m.obj_id for m in models}
                bad = sorted(set(self.object_ids) - known)
                if bad:
                    raise ValueError(f"object_ids: {bad} are not procedural objects (known: {sorted(known)})")
                models = [m for m in models if m.obj_id in self.object_ids]
            return models
        try:
            models_dir = models_dir_of(self.objects)
        except FileNotFoundError as e:
            raise FileNotFoundError(f"data.objects: {e}") from None
        return load_models(models_dir, self.object_ids)

    @cached_property
    def fragments(self) -> list[Fragments]:
        cache = self.fragment_cache_dir
        if cache is None and self.objects not in (None, "procedural"):
            cache = fragment_cache_of(self.objects)  # the one `epos objects prepare` filled
        return [load_or_compute_fragments(m.vertices, self.num_fragments_, cache) for m in self.models]

    @property
    def num_objects(self) -> int:
        return len(self.models)

    @property
    def num_fragments(self) -> int:
        return self.num_fragments_

    @property
    def obj_ids(self) -> list[int]:
        return [m.obj_id for m in self.models]

    @property
    def stride(self) -> int:
        """The stride of the GT maps: the network's output stride (not a setting: the network has one)."""
        return LABEL_STRIDE

    @cached_property
    def object_set_digest(self) -> str:
        """A digest of the object set (obj_ids, meshes, fragment centres), stored in checkpoints so that one trained
        on other objects is refused even when the object and fragment counts agree."""
        h = hashlib.sha256()
        for m, f in zip(self.models, self.fragments):
            h.update(str(m.obj_id).encode())
            for a in (np.asarray(m.mesh.vertices), np.asarray(m.mesh.faces), f.centers.double().numpy()):
                h.update((np.round(np.asarray(a, dtype=np.float64), 3) + 0.0).tobytes())  # + 0.0: no -0.0
        return h.hexdigest()[:16]

    @property
    def fragment_centers(self) -> torch.Tensor:
        """(m, n, 3) fragment centres in mm."""
        return torch.stack([f.centers for f in self.fragments])

    @property
    def fragment_sizes(self) -> torch.Tensor:
        """(m, n) fragment sizes in mm."""
        return torch.stack([f.sizes for f in self.fragments])

    # ----- datasets -----
    def _dataset(self, source: str, split: str, samples: int, seed: int, crop: tuple[int, int] | None = None,
                 crops_per_image: int = 1, views_per_scene: int = 1):
        common = dict(width=self.image_width, height=self.image_height, stride=self.stride,
                      max_instances=self.max_instances, min_visib_fract=self.min_visib_fract)
        if source == "synthetic":
            return SyntheticScenes(self.models, self.fragments, num_samples=samples,
                                   objects_per_image=self.objects_per_image, distance_mm=self.distance_mm,
                                   object_size=self.object_size,
                                   seed=seed, backgrounds=self.backgrounds, crop=crop,
                                   crops_per_image=crops_per_image, views_per_scene=views_per_scene, **common)
        ds = BopScenes(source, self.models, self.fragments, split=split, use_masks_visib=self.use_masks_visib,
                       **common)
        if samples and samples < len(ds):
            ds.keys = ds.keys[:samples]
        return ds

    def setup(self, stage: str | None = None) -> None:
        if stage in (None, "fit") and self.train_set is None:
            self.train_set = self._dataset(self.train_source, self.train_split, self.train_samples, self.seed,
                                           self.train_crop, self.crops_per_image, self.views_per_scene)
        if stage in (None, "fit", "validate", "test") and self.val_set is None and self.val_source is not None:
            # A different seed stream keeps synthetic validation scenes apart from training scenes.
            self.val_set = self._dataset(self.val_source, self.val_split, self.val_samples, self.seed + 10_000)

    def _loader(self, ds, shuffle: bool) -> DataLoader:
        # Workers are spawned, not forked: a process that already holds a GL context (the main process renders
        # pose overlays) makes forked workers hang when they open their own.
        sampler, drop_last = None, shuffle and len(ds) >= self.batch_size
        if shuffle:  # a seeded order, resumable mid-epoch; the samples of one rendered scene stay together
            sampler, shuffle = TrainingOrder(len(ds), getattr(ds, "group", 1), self.seed), False
        return DataLoader(ds, batch_size=self.batch_size, shuffle=shuffle, sampler=sampler,
                          num_workers=self.num_workers, drop_last=drop_last,
                          persistent_workers=self.persistent_workers, pin_memory=torch.cuda.is_available(),
                          multiprocessing_context="spawn" if self.num_workers > 0 else None)

    def train_dataloader(self) -> DataLoader:
        """The training loader. Resumed from a mid-epoch checkpoint (``epos fit --ckpt_path``), it goes on with the
        epoch's samples that were not seen before it (Lightning restarts a loader at its first batch and only warns
        that it "is not resumable"): the order is a function of the seed and the epoch, and the steps done tell
        where in it the run stopped. With several processes (DDP) a resumed run starts its epoch over, as Lightning
        does: its sampler wrapper shares the whole of an epoch's order among the ranks."""
        if self.train_set is None:
            self.setup("fit")
        loader = self._loader(self.train_set, shuffle=True)
        trainer = self.trainer
        if trainer is not None and trainer.world_size == 1:  # _loader's sampler is a TrainingOrder
            batches_per_epoch = len(loader.sampler) // self.batch_size
            done = trainer.global_step * trainer.accumulate_grad_batches - trainer.current_epoch * batches_per_epoch
            if 0 < done < batches_per_epoch:
                loader.sampler.start_at(trainer.current_epoch, done * self.batch_size)
                # Lightning warns next that the loader "is not resumable" (it does not know this sampler): it is
                warnings.filterwarnings("ignore", message="You're resuming from a checkpoint that ended before")
        return loader

    def val_dataloader(self) -> DataLoader | list:
        if self.val_set is None:
            self.setup("validate")
        return [] if self.val_set is None else self._loader(self.val_set, shuffle=False)

    def test_dataloader(self) -> DataLoader | list:
        """``epos test`` evaluates on the validation source."""
        return self.val_dataloader()

    def check_predict_settings(self) -> str:
        """Validate what ``epos predict`` will run on before anything is loaded; returns the source folder."""
        source = self.predict_source or self.val_source
        if source is None or source == "synthetic":
            raise ValueError("data.predict_source: give a BOP dataset folder or a folder of images")
        folder = Path(source)
        if not folder.is_dir():
            raise FileNotFoundError(f"data.predict_source: {folder} is not a folder")
        if self.predict_camera is None:
            if not (folder / self.val_split).is_dir() and any(
                    p.suffix.lower() in (".png", ".jpg", ".jpeg") for p in folder.iterdir()):
                raise ValueError(f"data.predict_source: {folder} is a folder of images, not a BOP dataset (no "
                                 f"'{self.val_split}' split folder); give its camera with --data.predict_camera "
                                 "camera.json and the objects with --data.predict_targets '{obj_id: instances}'")
            return source
        if not Path(self.predict_camera).is_file():
            raise FileNotFoundError(f"data.predict_camera: {self.predict_camera}: camera file not found")
        if not self.predict_targets:
            raise ValueError("data.predict_targets: an image folder needs the objects to look for, "
                             "e.g. {1: 1, 5: 2} (obj_id: instances)")
        unknown = sorted(set(self.predict_targets) - set(self.obj_ids))
        if unknown:
            raise ValueError(f"data.predict_targets: unknown obj_ids {unknown} (known: {self.obj_ids})")
        bad = {o: c for o, c in self.predict_targets.items() if c < 1}
        if bad:
            raise ValueError(f"data.predict_targets: instance counts must be at least 1, got {bad}")
        return source

    def predict_dataloader(self) -> DataLoader:
        """The images ``epos predict`` estimates poses of, in order (see ``predict_source``)."""
        source = self.check_predict_settings()
        if self.predict_camera is not None:
            index = {o: i for i, o in enumerate(self.obj_ids)}
            ds = ImageFolder(source, self.predict_camera, self.num_objects,
                             {index[o]: c for o, c in self.predict_targets.items()}, self.image_width,
                             self.image_height, self.max_instances)
        else:
            ds = self._dataset(source, self.val_split, 0, self.seed)
        return self._loader(ds, shuffle=False)

    def on_after_batch_transfer(self, batch: dict, dataloader_idx: int) -> dict:
        trainer = getattr(self, "trainer", None)
        if self.augmentation is not None and trainer is not None and trainer.training:
            batch = dict(batch)
            batch["image"] = self.augmentation(batch["image"])
        return batch
