"""BOP formats: dataset reader and writers, BOP19 results CSV."""

from epos_lightning.bop.dataset import BopDataset, ImageKey
from epos_lightning.bop.results import PoseEstimate, read_results_csv, result_filename, write_results_csv

__all__ = ["BopDataset", "ImageKey", "PoseEstimate", "read_results_csv", "result_filename", "write_results_csv"]
