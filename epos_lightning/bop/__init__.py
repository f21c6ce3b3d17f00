"""BOP formats: dataset reader and writers, BOP19 results CSV, the file formats (``bop.io``, ``models_info.json``
included).

The names are imported on first use (PEP 562), so that ``objects.model`` can read ``models_info`` through
``bop.io`` while ``bop.dataset`` builds on ``objects.model``.
"""

from importlib import import_module

_HOMES = {"BopDataset": "dataset", "ImageKey": "dataset", "PoseEstimate": "results", "read_results_csv": "results",
          "result_filename": "results", "write_results_csv": "results"}

__all__ = sorted(_HOMES)


def __getattr__(name: str):
    if name in _HOMES:
        return getattr(import_module(f"epos_lightning.bop.{_HOMES[name]}"), name)
    raise AttributeError(f"module 'epos_lightning.bop' has no attribute {name!r}")
