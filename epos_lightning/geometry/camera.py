"""Camera conventions of the whole project, written once.

Convention (OpenCV/BOP):
    * ``x_cam = R_m2c @ x_model + t_m2c``; the camera looks along +Z with y down; millimetres.
    * Pixel coordinates: integer pixel (u, v) is the *centre* of that pixel.
    * An output cell (i, j) of a stride-s map has its centre at input pixel (s*j + (s-1)/2, s*i + (s-1)/2).
      :func:`scale_intrinsics_to_stride` builds the K under which that cell centre is the integer pixel (j, i),
      so rendering at output resolution with the scaled K point-samples exactly these centres, and
      :func:`output_pixel_centers` gives the same centres as input-resolution 2D points.

Projection and back-projection use kornia; only the stride rule is ours.
"""

from __future__ import annotations

import torch
from kornia.geometry.camera import project_points as _kornia_project
from kornia.geometry.depth import depth_to_3d_v2

from epos_lightning.utils import check_intrinsics, check_shape


def transform_points(R_m2c: torch.Tensor, t_m2c: torch.Tensor, points: torch.Tensor) -> torch.Tensor:
    """Map model-frame points to the camera frame: ``R @ x + t``.

    Shape:
        - R_m2c: (*, 3, 3), t_m2c: (*, 3), points: (*, N, 3) -> (*, N, 3)
    """
    check_shape(R_m2c, "R_m2c", "* 3 3")
    check_shape(t_m2c, "t_m2c", "* 3")
    check_shape(points, "points", "* N 3")
    return points @ R_m2c.transpose(-1, -2) + t_m2c.unsqueeze(-2)


def project_points(points_cam: torch.Tensor, K: torch.Tensor) -> torch.Tensor:
    """Project camera-frame points (mm) to pixels with the OpenCV pixel-centre convention.

    Shape:
        - points_cam: (*, N, 3), K: (*, 3, 3) -> (*, N, 2)
    """
    check_shape(points_cam, "points_cam", "* N 3")
    check_shape(K, "K", "* 3 3")
    return _kornia_project(points_cam, K.unsqueeze(-3))


def cell_center(index, stride: int):
    """Input-resolution coordinate of output cell ``index`` at ``stride``: ``s * index + (s - 1) / 2`` (the one place
    of the rule; works on ints, numpy arrays and tensors)."""
    return index * stride + (stride - 1) / 2.0


def scale_intrinsics_to_stride(K: torch.Tensor, stride: int) -> torch.Tensor:
    """Intrinsics of the stride-``stride`` output grid (see the module docstring for the rule).

    An input pixel u maps to output coordinate (u - (s-1)/2) / s, so fx' = fx/s and cx' = (cx - (s-1)/2)/s.

    Shape:
        - K: (*, 3, 3) -> (*, 3, 3)
    """
    check_intrinsics(K)
    if not isinstance(stride, int) or stride < 1:
        raise ValueError(f"stride: expected a positive integer, got {stride!r}")
    off = cell_center(0, stride)
    Ks = K.clone()
    Ks[..., 0, 0] = K[..., 0, 0] / stride
    Ks[..., 0, 1] = K[..., 0, 1] / stride
    Ks[..., 1, 1] = K[..., 1, 1] / stride
    Ks[..., 0, 2] = (K[..., 0, 2] - off) / stride
    Ks[..., 1, 2] = (K[..., 1, 2] - off) / stride
    return Ks


def output_pixel_centers(height: int, width: int, stride: int, dtype=torch.float32, device=None) -> torch.Tensor:
    """Input-resolution coordinates (u, v) of the centres of an output grid of ``height`` x ``width`` cells.

    Shape:
        - output: (height, width, 2)
    """
    v = cell_center(torch.arange(height, dtype=dtype, device=device), stride)
    u = cell_center(torch.arange(width, dtype=dtype, device=device), stride)
    vv, uu = torch.meshgrid(v, u, indexing="ij")
    return torch.stack([uu, vv], dim=-1)


def backproject_depth(depth_mm: torch.Tensor, K: torch.Tensor) -> torch.Tensor:
    """Camera-frame 3D point at every pixel centre of a depth map (z = depth, OpenCV pixel centres).

    Shape:
        - depth_mm: (H, W), K: (3, 3) -> (H, W, 3)
    """
    check_shape(depth_mm, "depth_mm", "H W")
    check_intrinsics(K)
    return depth_to_3d_v2(depth_mm, K.unsqueeze(0))[0]
