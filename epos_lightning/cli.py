"""The ``epos`` command: LightningCLI for ``fit | validate | test | predict`` with the EPOS model and data.

The object count, fragment count and the fragments themselves (centres and sizes) are linked from the DataModule
to the model, so they are set once (``data.*``) and cannot disagree. Checkpoints, TensorBoard logging, progress
bars and learning-rate monitoring come from the config files in ``configs/``. What can be checked before any work
is checked (the checkpoint file, output folders, the prediction inputs), and a user's mistake is one line
``error: ...`` with exit code 2 (``epos_lightning.errors``; ``--debug`` shows the traceback).

    epos fit -c configs/demo.yaml
    epos fit -c configs/demo.yaml --ckpt_path outputs/demo/lightning/version_0/checkpoints/last.ckpt
    epos fit -c configs/paper.yaml -c configs/lmo.yaml --data.train_source /data/bop/lmo --trainer.devices 4 \
        --trainer.strategy ddp
    epos doctor     # checks the rendering set-up
    epos objects prepare meshes/ --out my_objects --units m    # your own meshes -> models, symmetries, fragments
"""

from __future__ import annotations

import re
import sys
import zipfile
from pathlib import Path

from lightning.pytorch.cli import LightningArgumentParser, LightningCLI

from epos_lightning.data.datamodule import EposDataModule
from epos_lightning.errors import run_command
from epos_lightning.lit.module import NETWORK_LAYOUT, EposModule

SUBCOMMANDS = ("fit", "validate", "test", "predict")


def _steps_or_none(max_steps: int) -> int | None:
    return None if max_steps is None or max_steps < 1 else int(max_steps)


def check_checkpoint_file(path: str | None, where: str = "ckpt_path") -> None:
    """Refuse a missing, truncated or non-checkpoint file before anything is built (``last``/``best`` pass)."""
    if path is None or path in ("last", "best", "hpc", "registry"):
        return
    file = Path(path)
    if not file.is_file():
        raise FileNotFoundError(f"{where}: {file}: checkpoint not found")
    if not zipfile.is_zipfile(file):  # torch.save writes a zip archive; a truncated one has no central directory
        raise ValueError(f"{where}: {file}: not a readable checkpoint (truncated or not written by torch.save)")


def loose_targets(argv: list[str]) -> list[str]:
    """``--data.predict_targets "{4:1}"`` as YAML reads it (``{4: 1}``): a space after each ``obj_id:``."""
    out, follows = [], False
    for a in argv:
        if follows or a.startswith("--data.predict_targets="):
            a = re.sub(r"(\d)\s*:\s*(?=\d)", r"\1: ", a)
        follows = a == "--data.predict_targets"
        out.append(a)
    return out


class EposCLI(LightningCLI):
    """LightningCLI with the DataModule -> model links EPOS needs, and the settings checked before any work."""

    def add_arguments_to_parser(self, parser: LightningArgumentParser) -> None:
        parser.link_arguments("data.num_fragments", "model.num_fragments")
        parser.link_arguments("trainer.max_steps", "model.max_steps", compute_fn=_steps_or_none)
        parser.link_arguments("data.num_objects", "model.num_objects", apply_on="instantiate")
        parser.link_arguments("data.fragment_sizes", "model.fragment_sizes", apply_on="instantiate")
        parser.link_arguments("data.fragment_centers", "model.fragment_centers", apply_on="instantiate")
        parser.link_arguments("data.object_set_digest", "model.object_set_digest", apply_on="instantiate")

    def parse_arguments(self, parser: LightningArgumentParser, args) -> None:
        super().parse_arguments(parser, args)
        sub = self.config.get("subcommand")
        if sub:  # Lightning reads the checkpoint's hyper-parameters next: a broken file fails here, named
            check_checkpoint_file(self.config[sub].get("ckpt_path"))
            self._model_arguments = self.config[sub].model.clone()

    def _model_settings_from_arguments(self, config) -> None:
        """With ``--ckpt_path``, Lightning replaces every model setting by the checkpoint's: keep only the network's
        layout from it (``NETWORK_LAYOUT``) and give the rest (thresholds, fitter, losses) back to the config and
        arguments, so ``epos predict --ckpt_path C --model.fit.max_iterations 1600`` fits with 1600."""
        given = getattr(self, "_model_arguments", None)
        if given is None or not config.get("ckpt_path"):
            return
        for key, value in vars(given).items():
            if key not in NETWORK_LAYOUT:
                config.model[key] = value

    def before_instantiate_classes(self) -> None:
        config = self.config[self.subcommand] if self.subcommand else self.config
        self._model_settings_from_arguments(config)
        for i, cb in enumerate(config.trainer.get("callbacks") or []):
            out_dir = (cb.get("init_args") or {}).get("out_dir") if hasattr(cb, "get") else None
            if out_dir is not None and Path(out_dir).exists() and not Path(out_dir).is_dir():
                raise NotADirectoryError(f"trainer.callbacks[{i}].out_dir: {out_dir} is a file, not a folder")

    def before_predict(self) -> None:
        self.datamodule.check_predict_settings()


def run_cli(args: list[str] | None = None, run: bool = True) -> EposCLI:
    """Build (and by default run) the CLI; ``args`` replaces ``sys.argv[1:]`` for in-process use and tests. A bad
    setting raises (``argparse.ArgumentError``, ``ValueError``, ...) instead of printing the usage and exiting."""
    quiet = {"exit_on_error": False}
    return EposCLI(EposModule, EposDataModule, save_config_kwargs={"overwrite": True},
                   parser_kwargs={**quiet, **{sub: dict(quiet) for sub in SUBCOMMANDS}},
                   args=None if args is None else loose_targets(args), run=run)


def dispatch(argv: list[str]) -> int:
    """``epos doctor``, ``epos objects ...`` or the LightningCLI subcommands; returns the exit code."""
    if argv[:1] == ["doctor"]:
        from epos_lightning.doctor import run_doctor

        return run_doctor()
    if argv[:1] == ["objects"]:
        from epos_lightning.objects.prepare import main as objects_main

        return objects_main(argv[1:])
    run_cli(argv)
    return 0


def main(args: list[str] | None = None) -> None:
    """Entry point of the ``epos`` console script: a user's mistake prints one line ``error: ...`` and exits 2
    (``--debug`` or ``EPOS_DEBUG=1``: the traceback)."""
    sys.exit(run_command(dispatch, args))


if __name__ == "__main__":
    main()
