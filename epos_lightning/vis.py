"""Pose overlays: the silhouette contours of estimated (red) and GT (green) poses drawn over an image, and a PNG grid
of several overlays. Contours come from rendered instance masks (the project renderer), so they show exactly what
the pose predicts, occlusion between instances included."""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F

from epos_lightning.render.renderer import Instance, Renderer

GT_COLOR = (0.1, 0.95, 0.2)
EST_COLOR = (1.0, 0.15, 0.1)


def _contour(mask: torch.Tensor, width: int = 1) -> torch.Tensor:
    """Boundary pixels of a (H, W) bool mask."""
    m = mask[None, None].float()
    k = 2 * width + 1
    eroded = -F.max_pool2d(-m, k, stride=1, padding=width)
    return (m - eroded)[0, 0] > 0


def draw_pose_overlay(image: torch.Tensor, K: np.ndarray, renderer: Renderer, estimates: list[Instance],
                      gts: list[Instance] = ()) -> torch.Tensor:
    """Contours of each GT (green) and estimated (red) instance over a (3, H, W) image in [0, 1]."""
    H, W = image.shape[-2:]
    out = image.detach().float().cpu().clone() * 0.75
    for insts, color in ((list(gts), GT_COLOR), (list(estimates), EST_COLOR)):
        for inst in insts:
            if float(np.asarray(inst.t_m2c).reshape(3)[2]) <= 0:
                continue
            mask = torch.from_numpy(renderer.render(K, [inst], W, H).instance >= 0)
            edge = _contour(mask, 1)
            out[:, edge] = torch.tensor(color)[:, None]
    return out


def batch_pose_overlay(renderer: Renderer, batch: dict[str, torch.Tensor], estimates, b: int) -> torch.Tensor:
    """(3, H, W) image ``b`` of a batch (the DataModules' batch dict) with the contours of its GT (green) and
    estimated (red) poses; ``estimates``: the ``inference.PoseEstimates`` of the batch."""
    valid = batch["gt_valid"][b].cpu()
    gts = [Instance(int(k), R.double().numpy(), t.double().numpy()) for k, R, t in
           zip(batch["gt_obj"][b][valid].tolist(), batch["gt_R"][b][valid].cpu(), batch["gt_t"][b][valid].cpu())]
    sel = (estimates.image == b).nonzero().flatten().tolist()
    ests = [Instance(int(estimates.obj[e]), estimates.R_m2c[e].double().numpy(), estimates.t_m2c[e].double().numpy())
            for e in sel]
    return draw_pose_overlay(batch["image"][b], batch["K"][b].double().cpu().numpy(), renderer, ests, gts)


def overlay_grid(panels: list[torch.Tensor], columns: int = 4) -> np.ndarray:
    """Tile (3, H, W) panels into one (rows*H, columns*W, 3) uint8 image."""
    if not panels:
        raise ValueError("panels: nothing to tile")
    H, W = panels[0].shape[-2:]
    rows = (len(panels) + columns - 1) // columns
    grid = torch.zeros(3, rows * H, columns * W)
    for n, p in enumerate(panels):
        r, c = divmod(n, columns)
        grid[:, r * H:(r + 1) * H, c * W:(c + 1) * W] = p
    return (grid.clamp(0, 1).permute(1, 2, 0).numpy() * 255).round().astype(np.uint8)
