"""Pose overlays and their grid: contours checked against a boundary computed here from the rendered masks, the
dimmed image elsewhere, the batch form's selection of GTs and estimates, and the tiling."""

from types import SimpleNamespace

import numpy as np
import pytest
import torch

from epos_lightning.objects.procedural import procedural_objects
from epos_lightning.render.renderer import Instance, Renderer
from epos_lightning.vis import EST_COLOR, GT_COLOR, batch_pose_overlay, draw_pose_overlay, overlay_grid

pytestmark = pytest.mark.render

W, H = 160, 120
K = np.array([[200.0, 0.0, 79.5], [0.0, 200.0, 59.5], [0.0, 0.0, 1.0]])


@pytest.fixture(scope="module")
def renderer():
    r = Renderer([m.mesh for m in procedural_objects(["box"])])
    yield r
    r.delete()


def _boundary(mask: np.ndarray) -> np.ndarray:
    """Mask pixels with one of their 8 neighbours outside the mask (the image border counts as inside)."""
    p = np.pad(mask, 1, constant_values=True)
    inner = np.ones_like(mask)
    for dy in (-1, 0, 1):
        for dx in (-1, 0, 1):
            inner &= p[1 + dy:1 + dy + H, 1 + dx:1 + dx + W]
    return mask & ~inner


def _mask(renderer, inst):
    return renderer.render(K, [inst], W, H).instance >= 0


def test_contours_of_gt_and_estimate_over_the_dimmed_image(renderer):
    gt = Instance(0, np.eye(3), np.array([0.0, 0.0, 700.0]))
    est = Instance(0, np.eye(3), np.array([25.0, 5.0, 700.0]))
    image = torch.full((3, H, W), 0.4)
    out = draw_pose_overlay(image, K, renderer, [est], [gt]).numpy()
    b_gt, b_est = _boundary(_mask(renderer, gt)), _boundary(_mask(renderer, est))
    assert b_gt.sum() > 50 and b_est.sum() > 50
    color = out.transpose(1, 2, 0)
    np.testing.assert_allclose(color[b_est], np.broadcast_to(EST_COLOR, (b_est.sum(), 3)), atol=1e-6)
    only_gt = b_gt & ~b_est  # the estimate is drawn last
    np.testing.assert_allclose(color[only_gt], np.broadcast_to(GT_COLOR, (only_gt.sum(), 3)), atol=1e-6)
    np.testing.assert_allclose(color[~(b_gt | b_est)], 0.3, atol=1e-6)
    assert torch.equal(image, torch.full((3, H, W), 0.4))  # the input is not modified


def test_an_instance_behind_the_camera_is_skipped(renderer):
    behind = Instance(0, np.eye(3), np.array([0.0, 0.0, -700.0]))
    out = draw_pose_overlay(torch.full((3, H, W), 0.4), K, renderer, [behind])
    assert torch.allclose(out, torch.full((3, H, W), 0.3))


def test_batch_overlay_draws_the_valid_gts_and_the_estimates_of_its_image(renderer):
    gt_t = torch.tensor([[[0.0, 0.0, 700.0], [-30.0, 0.0, 700.0]]], dtype=torch.float64)
    batch = {"image": torch.full((1, 3, H, W), 0.4), "K": torch.tensor(K)[None],
             "gt_obj": torch.tensor([[0, 0]]), "gt_valid": torch.tensor([[True, False]]),
             "gt_R": torch.eye(3, dtype=torch.float64).expand(1, 2, 3, 3), "gt_t": gt_t}
    est_t = torch.tensor([[25.0, 5.0, 700.0], [0.0, 30.0, 700.0]], dtype=torch.float64)
    estimates = SimpleNamespace(image=torch.tensor([0, 1]), obj=torch.tensor([0, 0]),
                                R_m2c=torch.eye(3, dtype=torch.float64).expand(2, 3, 3), t_m2c=est_t)
    out = batch_pose_overlay(renderer, batch, estimates, 0)
    direct = draw_pose_overlay(batch["image"][0], K, renderer, [Instance(0, np.eye(3), est_t[0].numpy())],
                               [Instance(0, np.eye(3), gt_t[0, 0].numpy())])
    assert torch.equal(out, direct)  # the invalid GT and the estimate of image 1 are not drawn


def test_overlay_grid_tiles_row_by_row():
    panels = [torch.full((3, 2, 3), k / 10) for k in range(5)]
    grid = overlay_grid(panels, columns=4)
    assert grid.shape == (4, 12, 3) and grid.dtype == np.uint8
    for k in range(8):
        r, c = divmod(k, 4)
        block = grid[2 * r:2 * r + 2, 3 * c:3 * c + 3]
        assert (block == (round(k / 10 * 255) if k < 5 else 0)).all(), k
    with pytest.raises(ValueError, match="panels"):
        overlay_grid([])
