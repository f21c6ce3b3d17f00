"""Pure-torch geometry shared by every stage: camera conventions, projection, rotations and PnP solvers."""

from epos_lightning.geometry.camera import (
    backproject_depth,
    output_pixel_centers,
    project_points,
    scale_intrinsics_to_stride,
    transform_points,
)

__all__ = [
    "backproject_depth",
    "output_pixel_centers",
    "project_points",
    "scale_intrinsics_to_stride",
    "transform_points",
]
