"""It learns: EposModule overfits four rendered synthetic images on CPU (loss drops over 10x, object IoU > 0.9 in
eval mode on those images)."""

from functools import partial

import lightning as L
import pytest
import torch
from torch.utils.data import DataLoader

from epos_lightning.data.datasets import SyntheticScenes
from epos_lightning.lit.module import EposModule
from epos_lightning.model.metrics import pixel_metrics
from epos_lightning.objects import furthest_point_fragments
from epos_lightning.objects.procedural import procedural_objects

pytestmark = pytest.mark.render


class _Losses(L.Callback):
    def __init__(self):
        self.values = []

    def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx):
        self.values.append(float(outputs["loss"]))


def test_overfits_four_images():
    torch.manual_seed(0)
    models = procedural_objects()
    frags = [furthest_point_fragments(m.vertices, 8) for m in models]
    ds = SyntheticScenes(models, frags, num_samples=4, width=128, height=96, objects_per_image=(2, 3),
                         distance_mm=(200, 300), seed=0)
    loader = DataLoader([ds[i] for i in range(4)], batch_size=4)
    module = EposModule(num_objects=len(models), num_fragments=8, backbone="mobilenet_v3_large", freeze_bn=False,
                        optimizer=partial(torch.optim.Adam, lr=2e-3), poly_power=0.0, log_images_every_n_steps=0)
    losses = _Losses()
    trainer = L.Trainer(max_steps=150, accelerator="cpu", logger=False, enable_checkpointing=False,
                        enable_progress_bar=False, enable_model_summary=False, callbacks=[losses])
    trainer.fit(module, loader)
    first, last = losses.values[0], sum(losses.values[-5:]) / 5
    assert last < first / 10, (first, last)
    module.eval()
    batch = next(iter(loader))
    with torch.no_grad():
        out = module.net.forward_train(batch["image"], batch["obj_label"])
    metrics = pixel_metrics(out, batch["obj_label"], batch["frag_label"], batch["frag_coords"])
    assert metrics.obj_iou > 0.9, float(metrics.obj_iou)


def test_pose_validation_logs_bop_recalls(tmp_path):
    """Pose validation runs the whole inference on validation batches and logs the BOP19 recalls (an untrained
    network: the numbers are near zero, the plumbing is what is tested)."""
    from lightning.pytorch.loggers import TensorBoardLogger
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    from epos_lightning.data.datamodule import EposDataModule

    dm = EposDataModule(image_width=96, image_height=64, num_fragments=4, train_samples=2, val_samples=3,
                        batch_size=2, num_workers=0, fragment_cache_dir=str(tmp_path / "cache"),
                        objects_per_image=(1, 2), distance_mm=(250, 350))
    module = EposModule(num_objects=dm.num_objects, num_fragments=4, backbone="mobilenet_v3_large",
                        fragment_sizes=dm.fragment_sizes, fragment_centers=dm.fragment_centers,
                        pose_validation=True, pose_val_images=3, log_images_every_n_steps=0,
                        pose_max_correspondences=300, fit={"max_iterations": 50})
    logger = TensorBoardLogger(tmp_path, name="t", default_hp_metric=False)
    trainer = L.Trainer(max_steps=1, accelerator="cpu", logger=logger, enable_checkpointing=False,
                        enable_progress_bar=False, enable_model_summary=False, num_sanity_val_steps=0)
    trainer.fit(module, dm)
    scores = module.pose_validator.last_scores
    assert scores is not None and scores.num_images == 3
    assert set(scores.errors_computed) == {"vsd", "mssd", "mspd"}  # synthetic validation images carry depth
    assert 0.0 <= scores.ar <= 1.0
    tags = EventAccumulator(logger.log_dir, size_guidance={"images": 0}).Reload().Tags()
    for tag in ("val/ar", "val/ar_vsd", "val/ar_mssd", "val/ar_mspd", "val/seconds_per_image_fitting"):
        assert tag in tags["scalars"], tags["scalars"]
    assert "val/poses" in tags["images"]
