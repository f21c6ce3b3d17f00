"""The training callbacks on a toy module: TrainingSpeed counts every training image and leaves validation time
out; SampleRecorder writes the samples seen and the weights' checksum; LastCheckpoint holds the run's final step
(oracle: the trainer's step and the module's weights when fitting ends) and resumes mid-epoch."""

import json
import time

import torch
from lightning.pytorch import LightningModule, Trainer
from lightning.pytorch.callbacks import ModelCheckpoint
from torch.utils.data import DataLoader, Dataset

from epos_lightning.lit.callbacks import LastCheckpoint, SampleRecorder, TrainingSpeed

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


class _Worse(_Toy):
    """Trains ``step_s`` per step; its validation loss rises, so ModelCheckpoint's top-k keeps the first one."""

    def __init__(self, step_s=0.0):
        super().__init__()
        self.step_s, self.seen = step_s, []

    def training_step(self, batch, batch_idx):
        time.sleep(self.step_s)
        self.seen += batch["im_id"].tolist()
        return super().training_step(batch, batch_idx)

    def validation_step(self, batch, batch_idx):
        self.log("val/loss", float(self.global_step), batch_size=1)


def _last_run(tmp_path, module, ckpt_path=None, **trainer_args):
    trainer = Trainer(callbacks=[ModelCheckpoint(monitor="val/loss", save_top_k=1, save_last=False),
                                 LastCheckpoint()], logger=False, enable_progress_bar=False,
                      enable_model_summary=False, num_sanity_val_steps=0, default_root_dir=tmp_path,
                      **trainer_args)
    trainer.fit(module, DataLoader(_Images(), batch_size=1), DataLoader(_Images(), batch_size=3),
                ckpt_path=ckpt_path)
    return trainer, torch.load(tmp_path / "checkpoints" / "last.ckpt", map_location="cpu", weights_only=False)


def test_last_checkpoint_holds_the_final_step_when_max_time_stops_the_run(tmp_path):
    # 12 steps of 0.15 s (1.8 s), validation every 5, max_time 1 s: the Timer stops the run mid-epoch, most likely
    # between validations, where ModelCheckpoint(save_last=True) would have kept step 5 (its only top-1 save).
    module = _Worse(step_s=0.15)
    trainer, ckpt = _last_run(tmp_path, module, max_epochs=1, max_time={"seconds": 1}, val_check_interval=5)
    assert 0 < trainer.global_step < 12  # stopped by the clock
    assert ckpt["global_step"] == trainer.global_step
    assert torch.equal(ckpt["state_dict"]["w"], module.w.detach())  # the final weights, not the last validation's
    # Resumed, the run finishes its epoch: the steps it had left (a checkpoint that counted the epoch as done would
    # train none; a plain DataLoader starts its order again, the data module's TrainingOrder resumes it).
    again = _Worse()
    _last_run(tmp_path / "again", again, max_epochs=1, val_check_interval=5, ckpt_path=tmp_path / "checkpoints"
              / "last.ckpt")
    assert len(again.seen) == 12 - trainer.global_step


def test_last_checkpoint_holds_the_final_step_when_the_epochs_end(tmp_path):
    module = _Worse()
    trainer, ckpt = _last_run(tmp_path, module, max_epochs=2, val_check_interval=5)
    assert trainer.global_step == 24 and ckpt["global_step"] == 24
    assert torch.equal(ckpt["state_dict"]["w"], module.w.detach())
