"""Callbacks beyond Lightning's own.

``SampleRecorder`` writes, for each rank, which training samples it saw and a checksum of its final weights
(``samples_rank{R}.json``): the evidence that a distributed run sharded the data and kept the replicas in sync.
``BopResultsWriter`` turns ``epos predict`` into a BOP19 results CSV and a PNG grid of pose overlays.
``TrainingSpeed`` logs training images per second over the whole run, data loading included and validation
excluded (Lightning's ``ThroughputMonitor`` reports windowed rates and takes a Python callable, which a YAML
config cannot give). ``LastCheckpoint`` writes ``last.ckpt`` at the run's final step: Lightning's
``ModelCheckpoint(save_last=True)`` writes it only where its top-k saves, at a validation that improved the
monitored value, so a run stopped by ``trainer.max_time`` between validations (or whose last validation did not
improve) left the weights of an earlier step there. ``CurveCheckpoints`` saves a learning curve's checkpoints
(``epos_lightning.experiments``) at chosen steps, with their training time, and a resume checkpoint every few
minutes.
"""

from __future__ import annotations

import os
import time
from pathlib import Path

import numpy as np
import torch
from lightning.pytorch import Callback
from lightning.pytorch.callbacks import BasePredictionWriter, Checkpoint, Timer

from epos_lightning.bop.results import PoseEstimate, result_filename, write_results_csv
from epos_lightning.utils import write_json_atomic


class SampleRecorder(Callback):
    """Record the (scene_id, im_id) of every training sample and the final weight checksum, per rank."""

    def __init__(self, out_dir: str):
        self.out_dir = Path(out_dir)
        self.samples: list[list[int]] = []

    def on_train_batch_start(self, trainer, pl_module, batch, batch_idx) -> None:
        self.samples += [[int(s), int(i)] for s, i in zip(batch["scene_id"].tolist(), batch["im_id"].tolist())]

    def on_train_end(self, trainer, pl_module) -> None:
        with torch.no_grad():
            checksum = float(sum(p.double().sum() for p in pl_module.parameters()))
        write_json_atomic(self.out_dir / f"samples_rank{trainer.global_rank}.json",
                          {"rank": trainer.global_rank, "world_size": trainer.world_size, "samples": self.samples,
                           "weights_checksum": checksum, "global_step": trainer.global_step})


class TrainingSpeed(Callback):
    """Training images per second (this rank), averaged since the start of fitting; validation time is left out.

    Logged as ``train/images_per_s`` every ``log_every_n_steps``; ``images``, ``seconds`` and ``images_per_s``
    hold the totals when fitting ends.
    """

    def __init__(self) -> None:
        self.images, self.seconds = 0, 0.0
        self._t0: float | None = None

    @property
    def images_per_s(self) -> float:
        return self.images / self.seconds if self.seconds > 0 else 0.0

    def _pause(self) -> None:
        if self._t0 is not None:
            self.seconds += time.perf_counter() - self._t0
            self._t0 = None

    def on_train_start(self, trainer, pl_module) -> None:
        self._t0 = time.perf_counter()

    def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx) -> None:
        self.images += int(batch["image"].shape[0])
        if trainer.global_step % max(trainer.log_every_n_steps, 1) == 0 and self._t0 is not None:
            elapsed = self.seconds + time.perf_counter() - self._t0
            pl_module.log("train/images_per_s", self.images / max(elapsed, 1e-9), on_step=True, on_epoch=False,
                          batch_size=1)

    def on_validation_start(self, trainer, pl_module) -> None:
        self._pause()

    def on_validation_end(self, trainer, pl_module) -> None:
        if trainer.state.fn == "fit":
            self._t0 = time.perf_counter()

    def on_train_end(self, trainer, pl_module) -> None:
        self._pause()


def trainer_timer(trainer) -> Timer | None:
    """The trainer's ``Timer`` (Lightning adds one for ``max_time``), None without one or without a trainer."""
    return next((c for c in trainer.callbacks if isinstance(c, Timer)), None) if trainer is not None else None


def train_seconds(trainer) -> float:
    """Training time so far by the trainer's ``Timer`` (validation excluded); NaN without one."""
    timer = trainer_timer(trainer)
    return float(timer.time_elapsed("train")) if timer is not None else float("nan")


def max_time_seconds(trainer) -> float | None:
    """The trainer's ``max_time`` in seconds (its ``Timer``'s duration), None without one."""
    timer = trainer_timer(trainer)
    remaining = timer.time_remaining("train") if timer is not None else None
    return None if remaining is None else remaining + timer.time_elapsed("train")


def save_checkpoint_atomically(trainer, path: Path) -> None:
    """The trainer's full state (a resume point) in ``path``, written atomically: a killed run leaves the previous
    file intact. Every rank calls it (``trainer.save_checkpoint`` synchronises them); rank 0 writes."""
    tmp = path.with_name(path.name + ".tmp")
    trainer.save_checkpoint(tmp, weights_only=False)
    if trainer.is_global_zero:
        os.replace(tmp, path)


def is_last_step(trainer) -> bool:
    """Whether the step that just ended is the run's last: a callback (the ``Timer`` of ``max_time``, an early
    stop) asked to stop, ``max_steps`` is reached, or it ends the last epoch. Callbacks that run after those
    which stop a run see it; a ``Checkpoint`` subclass does (Lightning runs them last)."""
    epochs = trainer.max_epochs
    last_epoch = epochs is not None and epochs >= 0 and trainer.current_epoch + 1 >= epochs
    return bool(trainer.should_stop or 0 <= trainer.max_steps <= trainer.global_step
                or (last_epoch and trainer.is_last_batch))


class LastCheckpoint(Checkpoint):
    """``last.ckpt`` in ``dirpath`` (default: ``checkpoints`` in the trainer's log dir, where ``ModelCheckpoint``
    writes) at the end of the run's last training step, and after each validation while fitting (a resume point
    for an interrupted run). Written at the step, not once fitting has ended, so that resuming continues the
    interrupted epoch where it stopped; should fitting end without such a step, it is written then."""

    def __init__(self, dirpath: str | None = None, filename: str = "last.ckpt"):
        self.dirpath = Path(dirpath) if dirpath else None
        self.filename = filename
        self._saved_step: int | None = None

    @property
    def path(self) -> Path:
        return self.dirpath / self.filename

    def setup(self, trainer, pl_module, stage: str) -> None:
        if self.dirpath is None:
            self.dirpath = Path(trainer.log_dir or trainer.default_root_dir) / "checkpoints"

    def _save(self, trainer) -> None:
        if trainer.is_global_zero:
            self.dirpath.mkdir(parents=True, exist_ok=True)
        save_checkpoint_atomically(trainer, self.path)
        self._saved_step = trainer.global_step

    def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx) -> None:
        if is_last_step(trainer):
            self._save(trainer)

    def on_validation_end(self, trainer, pl_module) -> None:
        if trainer.state.fn == "fit" and not trainer.sanity_checking and self._saved_step != trainer.global_step:
            self._save(trainer)

    def on_train_end(self, trainer, pl_module) -> None:
        if self._saved_step != trainer.global_step:
            self._save(trainer)


class CurveCheckpoints(Callback):
    """Saves ``step_XXXXXXX.ckpt`` at the curve's steps (with its training time in ``step_XXXXXXX.json``), and
    ``resume.ckpt`` every ``save_minutes`` and when the sitting ends.

    The last resume checkpoint is written at the end of the sitting's last step, where the trainer's ``Timer`` (or
    ``stop_step``) has just asked to stop or ``max_steps`` is reached: a checkpoint written once training has ended
    would count the interrupted epoch as finished, and the next sitting would start a new epoch from its beginning,
    with scenes seen before instead of the epoch's unseen ones. So it must come after the ``Timer`` among the
    trainer's callbacks (it does when appended to a built trainer, as :func:`train_for` does)."""

    def __init__(self, dirpath: Path, steps: list[int], save_minutes: float, stop_step: int | None = None):
        self.dirpath, self.steps, self.save_seconds = Path(dirpath), set(steps), 60.0 * save_minutes
        self.stop_step = stop_step
        self._last_save = time.monotonic()

    def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx) -> None:
        step = trainer.global_step
        if step in self.steps:
            save_checkpoint_atomically(trainer, self.dirpath / f"step_{step:07d}.ckpt")
            write_json_atomic(self.dirpath / f"step_{step:07d}.json",
                              {"step": step, "train_seconds": train_seconds(trainer)})
        if self.stop_step is not None and step >= self.stop_step:
            trainer.should_stop = True
        if is_last_step(trainer) or time.monotonic() - self._last_save > self.save_seconds:
            self.resume_checkpoint(trainer)

    def resume_checkpoint(self, trainer) -> None:
        save_checkpoint_atomically(trainer, self.dirpath / "resume.ckpt")
        write_json_atomic(self.dirpath / "resume.json",
                          {"step": trainer.global_step, "train_seconds": train_seconds(trainer)})
        self._last_save = time.monotonic()


class BopResultsWriter(BasePredictionWriter):
    """Writes the poses of ``epos predict`` as a BOP19 results CSV (``<method>_<dataset>-<split>.csv``, one time per
    image: network + correspondences + fitting, the batch's time shared equally) and a PNG grid of pose overlays.

    Args:
        out_dir: output folder.
        method: method name (no ``_`` or ``-``); dataset, split: the BOP dataset name and split for the file name.
        overlays: how many images get an overlay panel in ``<name>_overlays.png`` (0: none).
        per_image_json: also write ``poses/<scene>_<im>.json`` for every image, also those without estimates:
            the image file, the time and per estimate obj_id, score, R_m2c (3x3) and t_m2c_mm (3,).

    The CSV is written also when nothing was found (the header alone, which the BOP toolkit accepts). A rerun into
    the same folder replaces this writer's files there: the per-image JSONs and the overlay grid that the new run
    did not write are removed once its own are in place; other files in the folder are left alone.
    """

    def __init__(self, out_dir: str = "outputs/predict", method: str = "eposlightning", dataset: str = "dataset",
                 split: str = "test", overlays: int = 16, per_image_json: bool = True):
        super().__init__(write_interval="batch")
        self.out_dir = Path(out_dir)
        self.filename = result_filename(method, dataset, split)
        self.overlays = overlays
        self.per_image_json = per_image_json
        self.estimates: list[PoseEstimate] = []
        self.images: dict[tuple[int, int], tuple[float, Path | None]] = {}  # (scene, im) -> (time s, image file)
        self.panels: list = []
        self._renderer = None

    def write_on_batch_end(self, trainer, pl_module, prediction, batch_indices, batch, batch_idx, dataloader_idx):
        from epos_lightning.vis import batch_pose_overlay

        dm = trainer.datamodule
        obj_ids = dm.obj_ids
        B = batch["image"].shape[0]
        per_image = prediction.times.total / max(B, 1)
        image_file = getattr(_predict_dataset(trainer, dataloader_idx), "image_file", None)
        for b in range(B):
            key = (int(batch["scene_id"][b]), int(batch["im_id"][b]))
            self.images[key] = (per_image, image_file(*key) if image_file is not None else None)
        for e in range(len(prediction.score)):
            b = int(prediction.image[e])
            self.estimates.append(PoseEstimate(int(batch["scene_id"][b]), int(batch["im_id"][b]),
                                               obj_ids[int(prediction.obj[e])], float(prediction.score[e]),
                                               prediction.R_m2c[e].double().numpy(),
                                               prediction.t_m2c[e].double().numpy(), per_image))
        for b in range(B):
            if len(self.panels) >= self.overlays:
                break
            if self._renderer is None:
                from epos_lightning.render.renderer import Renderer

                self._renderer = Renderer([m.mesh for m in dm.models])
            self.panels.append(batch_pose_overlay(self._renderer, batch, prediction, b))

    def on_predict_end(self, trainer, pl_module) -> None:
        from epos_lightning.bop.io import write_image
        from epos_lightning.vis import overlay_grid

        self.out_dir.mkdir(parents=True, exist_ok=True)
        path = self.out_dir / self.filename
        write_results_csv(path, self.estimates)  # the header alone when nothing was found
        overlays = self.out_dir / (path.stem + "_overlays.png")
        if self.panels:
            write_image(overlays, overlay_grid(self.panels))
        per_image: dict[tuple[int, int], list[PoseEstimate]] = {key: [] for key in self.images}
        for e in self.estimates:
            per_image.setdefault((e.scene_id, e.im_id), []).append(e)
        written = set()
        if self.per_image_json:
            for (s, i), ests in sorted(per_image.items()):
                time_s, image = self.images.get((s, i), (ests[0].time if ests else 0.0, None))
                poses = [{"obj_id": e.obj_id, "score": e.score, "R_m2c": np.asarray(e.R_m2c).tolist(),
                          "t_m2c_mm": np.asarray(e.t_m2c).tolist()} for e in ests]
                file = self.out_dir / "poses" / f"{s:06d}_{i:06d}.json"
                written.add(file)
                write_json_atomic(file,
                                  {"scene_id": s, "im_id": i, "image": None if image is None else image.name,
                                   "image_path": None if image is None else str(image), "time_s": time_s,
                                   "poses": poses})
        # A previous run into the same folder: its files of this writer that this run did not rewrite go, after
        # the new ones are in place (an interrupted run leaves the previous results whole).
        stale = [p for p in (self.out_dir / "poses").glob("[0-9]*_[0-9]*.json") if p not in written]
        stale += [overlays] if overlays.is_file() and not self.panels else []
        for p in stale:
            p.unlink()
        print(f"wrote {len(self.estimates)} estimates of {len(per_image)} images to {path}"
              + (f" and per-image poses to {self.out_dir / 'poses'}" if self.per_image_json else ""))


def _predict_dataset(trainer, dataloader_idx: int):
    """The dataset behind the current predict dataloader (None when Lightning does not expose it)."""
    loaders = getattr(trainer, "predict_dataloaders", None)
    if isinstance(loaders, (list, tuple)):
        loaders = loaders[dataloader_idx] if dataloader_idx < len(loaders) else None
    return getattr(loaders, "dataset", None)
