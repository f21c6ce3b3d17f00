"""The stride pixel-centre rule (a stride-s cell (i, j) is centred on input pixel (s j + (s-1)/2, s i + (s-1)/2);
``geometry/camera.py``), against an analytic case and a kornia round trip."""

import torch

from epos_lightning.geometry import (
    backproject_depth,
    output_pixel_centers,
    project_points,
    scale_intrinsics_to_stride,
)


def test_stride_rule_round_trip(dtype):
    K = torch.tensor([[572.4, 0.0, 325.3], [0.0, 573.6, 242.0], [0.0, 0.0, 1.0]], dtype=dtype)
    for s in (1, 2, 4, 8):
        Ks = scale_intrinsics_to_stride(K, s)
        h, w = 480 // s, 640 // s
        depth = torch.rand(h, w, dtype=dtype) * 1000 + 300
        pts = backproject_depth(depth, Ks)
        uv = project_points(pts.reshape(1, -1, 3), K[None]).reshape(h, w, 2)
        torch.testing.assert_close(uv, output_pixel_centers(h, w, s, dtype=dtype), atol=1e-3, rtol=0)


def test_stride_centres_analytic():
    # Stride 4: cell (0, 0) covers input pixels 0..3, centre 1.5; cell (2, 1) centre u = 4 + 1.5, v = 8 + 1.5.
    c = output_pixel_centers(3, 2, 4)
    assert c[0, 0].tolist() == [1.5, 1.5]
    assert c[2, 1].tolist() == [5.5, 9.5]
    K = torch.tensor([[400.0, 0.0, 1.5], [0.0, 400.0, 1.5], [0.0, 0.0, 1.0]])
    Ks = scale_intrinsics_to_stride(K, 4)
    assert Ks[0, 2].item() == 0.0 and Ks[1, 2].item() == 0.0 and Ks[0, 0].item() == 100.0


def test_bad_intrinsics_raise():
    import pytest

    K = torch.tensor([[-1.0, 0.0, 1.0], [0.0, 400.0, 1.0], [0.0, 0.0, 1.0]])
    with pytest.raises(ValueError, match="focal"):
        scale_intrinsics_to_stride(K, 4)
    with pytest.raises(ValueError, match="stride"):
        scale_intrinsics_to_stride(torch.eye(3), 0)
