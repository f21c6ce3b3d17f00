"""Inference: correspondences from network outputs and the pose estimator (image -> poses, timed per stage)."""

from epos_lightning.inference.correspondences import (
    Correspondences,
    FittingProblems,
    establish_correspondences,
    group_problems,
)

__all__ = ["Correspondences", "FittingProblems", "establish_correspondences", "group_problems"]
