"""The training callbacks on a toy module: TrainingSpeed counts every training image and leaves validation time
out; SampleRecorder writes the samples seen and the weights' checksum."""

import json
import time

import torch
from lightning.pytorch import LightningModule, Trainer
from torch.utils.data import DataLoader, Dataset

from epos_lightning.lit.callbacks import SampleRecorder, TrainingSpeed

VAL_SLEEP_S = 0.3


class _Images(Dataset):
    def __len__(self):
        return 12

    def __getitem__(self, i):
        return {"image": torch.full((3, 4, 4), float(i)), "scene_id": torch.tensor(1), "im_id": torch.tensor(i)}


class _Toy(LightningModule):
    def __init__(self):
        super().__init__()
        self.w = torch.nn.Parameter(torch.ones(1))

    def training_step(self, batch, batch_idx):
        return (self.w * batch["image"].mean()) ** 2

    def validation_step(self, batch, batch_idx):
        time.sleep(VAL_SLEEP_S)

    def configure_optimizers(self):
        return torch.optim.SGD(self.parameters(), lr=1e-3)


def _fit(callbacks, tmp_path):
    loader = DataLoader(_Images(), batch_size=3)
    trainer = Trainer(max_epochs=1, callbacks=callbacks, logger=False, enable_checkpointing=False,
                      enable_progress_bar=False, enable_model_summary=False, num_sanity_val_steps=1,
                      limit_val_batches=2, log_every_n_steps=1, default_root_dir=tmp_path)
    module = _Toy()
    t0 = time.perf_counter()
    trainer.fit(module, loader, DataLoader(_Images(), batch_size=3))
    return module, time.perf_counter() - t0


def test_training_speed_counts_images_and_leaves_validation_out(tmp_path):
    speed = TrainingSpeed()
    _, wall = _fit([speed], tmp_path)
    assert speed.images == 12
    # The sanity check and the epoch's validation sleep 3 x 0.3 s; none of it is training time.
    assert wall > 3 * VAL_SLEEP_S and 0 < speed.seconds < wall - 3 * VAL_SLEEP_S
    assert speed.images_per_s == speed.images / speed.seconds


def test_sample_recorder_writes_samples_and_checksum(tmp_path):
    module, _ = _fit([SampleRecorder(str(tmp_path / "rec"))], tmp_path)
    data = json.loads((tmp_path / "rec" / "samples_rank0.json").read_text())
    assert data["samples"] == [[1, i] for i in range(12)] and data["global_step"] == 4
    assert data["rank"] == 0 and data["world_size"] == 1
    assert abs(data["weights_checksum"] - float(module.w.detach().double().sum())) < 1e-12
