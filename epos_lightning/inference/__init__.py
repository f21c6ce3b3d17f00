"""Inference: correspondences from network outputs and the pose estimator (image -> poses, timed per stage)."""

from epos_lightning.inference.correspondences import (
    Correspondences,
    FittingProblems,
    establish_correspondences,
    group_problems,
)
from epos_lightning.inference.estimator import PoseEstimates, PoseEstimator, StageTimes, batch_targets

__all__ = ["Correspondences", "FittingProblems", "PoseEstimates", "PoseEstimator", "StageTimes",
           "batch_targets", "establish_correspondences", "group_problems"]
