"""Geometry shared by every stage: camera conventions, projection and PnP solvers (torch), rotations (numpy)."""

from epos_lightning.geometry.camera import (
    backproject_depth,
    output_pixel_centers,
    project_points,
    scale_intrinsics_to_stride,
    transform_points,
)
from epos_lightning.geometry.epnp import EPnPSolution, solve_epnp
from epos_lightning.geometry.lm import RefinedPose, refine_pose_lm, reprojection_errors, rodrigues
from epos_lightning.geometry.p3p import P3PSolutions, solve_p3p
from epos_lightning.geometry.rotations import random_rotation, rotation_about_axis

__all__ = [
    "EPnPSolution",
    "P3PSolutions",
    "RefinedPose",
    "backproject_depth",
    "output_pixel_centers",
    "project_points",
    "random_rotation",
    "refine_pose_lm",
    "reprojection_errors",
    "rodrigues",
    "rotation_about_axis",
    "scale_intrinsics_to_stride",
    "solve_epnp",
    "solve_p3p",
    "transform_points",
]
