"""Pose-level validation of :class:`~epos_lightning.lit.EposModule`: the whole inference (correspondences, fitting)
on the first validation images of an epoch, their BOP19 error records gathered from all ranks, the average recalls
and the time per image logged, pose overlays written to TensorBoard. Written by hand (the glue between the
estimator, the evaluator and Lightning's logging); the module owns one and calls it from its hooks.
"""

from __future__ import annotations

import torch
from lightning.pytorch.loggers import TensorBoardLogger

from epos_lightning.inference import PoseEstimator, batch_targets
from epos_lightning.vis import batch_pose_overlay


class PoseValidation:
    """Accumulates the pose records of up to ``max_images`` images per epoch and rank.

    Attributes:
        last_scores: the ``eval.Bop19Scores`` of the last epoch that had records (None before).
    """

    def __init__(self, max_images: int):
        self.max_images = int(max_images)
        self.last_scores = None
        self._evaluator = None
        self._records: list = []
        self._images = 0
        self._times: list[list[float]] = []

    def _evaluator_for(self, module, batch: dict[str, torch.Tensor]):
        if self._evaluator is None:
            from epos_lightning.eval import Bop19Evaluator

            m = module.hparams.num_objects
            models = getattr(getattr(module.trainer, "datamodule", None), "models", None)
            if models is None or len(models) != m:
                raise ValueError("model.pose_validation: needs a DataModule with the object models (`models`, one "
                                 f"per object: {m}), such as EposDataModule")
            errors = ("vsd", "mssd", "mspd") if bool(batch["has_depth"].all()) else ("mssd", "mspd")
            self._evaluator = Bop19Evaluator(models, im_width=int(batch["image"].shape[-1]), error_types=errors)
        return self._evaluator

    def step(self, module, batch: dict[str, torch.Tensor], batch_idx: int, stage: str) -> None:
        """Estimate and record the poses of the batch's images while the epoch's quota lasts."""
        take = min(batch["image"].shape[0], self.max_images - self._images)
        if take <= 0:
            return
        evaluator = self._evaluator_for(module, batch)
        targets = batch_targets(batch)[:take]
        est = PoseEstimator.for_module(module)(batch["image"][:take], batch["K"][:take], targets)
        self._records.extend(evaluator.batch_records(batch, est, targets))
        self._images += take
        self._times.append([est.times.network / take, est.times.correspondences / take, est.times.fitting / take,
                            take])
        logger = module.logger
        if batch_idx == 0 and module.trainer.is_global_zero and isinstance(logger, TensorBoardLogger):
            panels = [batch_pose_overlay(evaluator.renderer, batch, est, b) for b in range(min(take, 4))]
            logger.experiment.add_images(f"{stage}/poses", torch.stack(panels), module.global_step)

    def epoch_end(self, module, stage: str) -> None:
        """Gather the records of all ranks, score them by the BOP19 procedure, log the average recalls and the
        seconds per image of each stage, and start the next epoch empty."""
        from epos_lightning.eval import gather_records, score_records

        records = gather_records(self._records)
        if records:
            scores = score_records(records)
            self.last_scores = scores
            for name in ("ar", "ar_vsd", "ar_mssd", "ar_mspd"):
                value = getattr(scores, name)
                if value is not None:
                    module.log(f"{stage}/{name}", float(value), rank_zero_only=True)
            if self._times:
                t = torch.tensor(self._times, dtype=torch.float64)
                w = t[:, 3] / t[:, 3].sum()
                for i, part in enumerate(("network", "correspondences", "fitting")):
                    module.log(f"{stage}/seconds_per_image_{part}", float((t[:, i] * w).sum()), rank_zero_only=True)
        self._records, self._images, self._times = [], 0, []
