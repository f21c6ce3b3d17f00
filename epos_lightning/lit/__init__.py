"""Lightning wrappers of the EPOS library: ``EposModule`` (network, loss, optimisation, logging) and the image
panels it writes to TensorBoard. With ``cli.py`` this is the only place that imports ``lightning``."""

from epos_lightning.lit.module import EposModule

__all__ = ["EposModule"]
