"""The ``epos`` command: LightningCLI for ``fit | validate | test | predict`` with the EPOS model and data.

The object count, fragment count and the fragments themselves (centres and sizes) are linked from the DataModule
to the model, so they are set once (``data.*``) and cannot disagree. Checkpoints, TensorBoard logging, progress
bars and learning-rate monitoring come from the config files in ``configs/``.

    epos fit -c configs/demo.yaml
    epos fit -c configs/demo.yaml --ckpt_path outputs/demo/lightning/version_0/checkpoints/last.ckpt
    epos fit -c configs/lmo.yaml --data.train_source /data/bop/lmo --trainer.devices 4 --trainer.strategy ddp
    epos doctor     # checks the rendering set-up
    epos objects prepare meshes/ --out my_objects --units m    # your own meshes -> models, symmetries, fragments
"""

from __future__ import annotations


from lightning.pytorch.cli import LightningArgumentParser, LightningCLI

from epos_lightning.data.datamodule import EposDataModule
from epos_lightning.lit.module import EposModule


def _steps_or_none(max_steps: int) -> int | None:
    return None if max_steps is None or max_steps < 1 else int(max_steps)


class EposCLI(LightningCLI):
    """LightningCLI with the DataModule -> model links EPOS needs."""

    def add_arguments_to_parser(self, parser: LightningArgumentParser) -> None:
        parser.link_arguments("data.num_fragments", "model.num_fragments")
        parser.link_arguments("trainer.max_steps", "model.max_steps", compute_fn=_steps_or_none)
        parser.link_arguments("data.num_objects", "model.num_objects", apply_on="instantiate")
        parser.link_arguments("data.fragment_sizes", "model.fragment_sizes", apply_on="instantiate")
        parser.link_arguments("data.fragment_centers", "model.fragment_centers", apply_on="instantiate")


def run_cli(args: list[str] | None = None, run: bool = True) -> EposCLI:
    """Build (and by default run) the CLI; ``args`` replaces ``sys.argv[1:]`` for in-process use and tests."""
    return EposCLI(EposModule, EposDataModule, save_config_kwargs={"overwrite": True}, args=args, run=run)


def main(args: list[str] | None = None) -> None:
    """Entry point of the ``epos`` console script: ``epos doctor``, ``epos objects prepare`` or the LightningCLI
    subcommands."""
    import sys

    argv = sys.argv[1:] if args is None else args
    if argv[:1] == ["doctor"]:
        from epos_lightning.doctor import run_doctor

        sys.exit(run_doctor())
    if argv[:1] == ["objects"]:
        from epos_lightning.objects.prepare import main as objects_main

        sys.exit(objects_main(argv[1:]))
    run_cli(args)


if __name__ == "__main__":
    main()
