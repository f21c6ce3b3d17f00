"""Callbacks beyond Lightning's own.

``SampleRecorder`` writes, for each rank, which training samples it saw and a checksum of its final weights
(``samples_rank{R}.json``): the evidence that a distributed run sharded the data and kept the replicas in sync.
"""

from __future__ import annotations

from pathlib import Path

import torch
from lightning.pytorch import Callback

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


__all__ = ["SampleRecorder"]
