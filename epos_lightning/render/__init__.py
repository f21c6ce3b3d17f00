"""Rendering: the pyrender headless renderer (OpenCV conventions) and ground-truth maps at the output stride."""

from epos_lightning.render.gt_maps import GTMaps, render_gt_maps, visibility_fractions
from epos_lightning.render.renderer import Instance, Lighting, Renderer, RenderOutput

__all__ = ["GTMaps", "Instance", "Lighting", "RenderOutput", "Renderer", "render_gt_maps", "visibility_fractions"]
