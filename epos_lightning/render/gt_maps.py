"""Per-pixel ground truth EPOS trains on (paper "Network Training"), rendered at the output stride.

For every output cell the renderer point-samples depth and the instance id at the cell centre (the stride rule of
``geometry.camera``: K scaled with :func:`scale_intrinsics_to_stride`). Model coordinates come from that float
depth, never from 8-bit colour renders: ``x_m = R^T (depth * K_s^-1 [j, i, 1] - t)``. From them: the object label
(0 = background, object index + 1), the fragment label (nearest fragment centre) and the fragment coordinates
``(x_m - g) / h``. Instances below ``min_visib_fract`` visibility become background, as in the authors' code.
Visibility fractions follow the BOP definition: visible pixels over the pixels of the instance rendered alone on a
canvas three times as large, so truncation counts as invisibility.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from epos_lightning.geometry.camera import backproject_depth, cell_center, scale_intrinsics_to_stride
from epos_lightning.objects.fragments import Fragments, nearest_fragment
from epos_lightning.render.renderer import Instance, Renderer


@dataclass
class GTMaps:
    """Ground-truth maps at the output stride (h = H // stride, w = W // stride).

    Attributes:
        obj_label: (h, w) int64, 0 = background, k + 1 = object index k.
        frag_label: (h, w) int64, fragment index of the GT object (0 on background).
        frag_coords: (h, w, 3) float32, fragment coordinates (x - g) / h (0 on background).
        instance: (h, w) int64, index into the instance list (-1 on background or dropped instances).
        model_points: (h, w, 3) float32 model-frame surface points in mm (0 on background).
        visib_fract: (I,) float32 visibility fraction of each instance.
    """

    obj_label: torch.Tensor
    frag_label: torch.Tensor
    frag_coords: torch.Tensor
    instance: torch.Tensor
    model_points: torch.Tensor
    visib_fract: torch.Tensor


def _projected_boxes(renderer: Renderer, K: np.ndarray, instances: list[Instance]) -> np.ndarray:
    """(I, 4) image rectangles [u0, v0, u1, v1] that contain each instance's projection (its 3D box corners)."""
    boxes = np.zeros((len(instances), 4))
    for k, inst in enumerate(instances):
        lo, hi = renderer.meshes[inst.obj_index].bounds
        corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
        cam = corners @ np.asarray(inst.R_m2c).reshape(3, 3).T + np.asarray(inst.t_m2c).reshape(3)
        if (cam[:, 2] <= 1e-6).any():
            boxes[k] = (-np.inf, -np.inf, np.inf, np.inf)
            continue
        uv = (cam @ K.T)[:, :2] / cam[:, 2:3]
        boxes[k] = (*uv.min(0), *uv.max(0))
    return boxes


def render_on_large_canvas(renderer: Renderer, K: np.ndarray, instances: list[Instance], width: int,
                           height: int) -> np.ndarray:
    """(3H, 3W) int instance map (index into ``instances``, -1 = none) of the instances rendered on a canvas three
    times the image size, the image in its middle (BOP's ``calc_gt_info``: truncated parts count)."""
    K_big = np.array(K, dtype=np.float64)
    K_big[0, 2] += width
    K_big[1, 2] += height
    return renderer.render(K_big, instances, 3 * width, 3 * height).instance


def render_alone_on_large_canvas(renderer: Renderer, K: np.ndarray, inst: Instance, width: int,
                                 height: int) -> np.ndarray:
    """(3H, 3W) bool silhouette of one instance rendered alone on the large canvas (:func:`render_on_large_canvas`)."""
    return render_on_large_canvas(renderer, K, [inst], width, height) >= 0


def _boxes_overlap(box: np.ndarray, others: np.ndarray) -> np.ndarray:
    """(N,) bool: which of the (N, 4) rectangles touch or overlap ``box``."""
    return ((others[:, 0] <= box[2]) & (others[:, 2] >= box[0]) & (others[:, 1] <= box[3])
            & (others[:, 3] >= box[1]))


def _disjoint_groups(boxes: np.ndarray, indices: list[int]) -> list[list[int]]:
    """Split ``indices`` into groups whose boxes, grown by a pixel (against rounding in the rasteriser), are
    pairwise disjoint (first fit, in order)."""
    grown = boxes + np.array([-1.0, -1.0, 1.0, 1.0])
    groups: list[list[int]] = []
    for k in indices:
        for g in groups:
            if not _boxes_overlap(grown[k], grown[g]).any():
                g.append(k)
                break
        else:
            groups.append([k])
    return groups


def visibility_fractions(renderer: Renderer, K: np.ndarray, instances: list[Instance], width: int, height: int,
                         instance_map: np.ndarray) -> np.ndarray:
    """BOP-style visibility of each instance: visible pixels in ``instance_map`` (the joint render at this K and
    size) over its pixels when rendered alone on a 3x larger canvas (so truncated parts count).

    Every pixel an instance covers lies in the image rectangle of its projected 3D box. So an instance whose box
    lies inside the image and overlaps no other instance's box can be neither occluded nor truncated: its fraction
    is 1 without a render. The others are rendered "alone" several at a time, in groups whose boxes are pairwise
    disjoint: no pixel of one can be covered by another, so each instance's count is the one it has alone.
    """
    K = np.asarray(K, dtype=np.float64)
    boxes = _projected_boxes(renderer, K, instances)
    visible = np.bincount(instance_map[instance_map >= 0].ravel(), minlength=len(instances))
    fr = np.zeros(len(instances), dtype=np.float32)
    rest = []
    for k in range(len(instances)):
        b = boxes[k]
        overlaps = _boxes_overlap(b, np.delete(boxes, k, axis=0)).any()
        inside = b[0] >= 0.5 and b[1] >= 0.5 and b[2] <= width - 1.5 and b[3] <= height - 1.5
        if inside and not overlaps:
            fr[k] = 1.0 if visible[k] > 0 else 0.0
        else:
            rest.append(k)
    for group in _disjoint_groups(boxes, rest):
        ids = render_on_large_canvas(renderer, K, [instances[k] for k in group], width, height)
        n_all = np.bincount(ids[ids >= 0].ravel(), minlength=len(group))
        for j, k in enumerate(group):
            fr[k] = visible[k] / n_all[j] if n_all[j] > 0 else 0.0
    return fr


def render_gt_maps(renderer: Renderer, K: np.ndarray | torch.Tensor, instances: list[Instance],
                   fragments: list[Fragments], image_width: int, image_height: int, stride: int = 4,
                   min_visib_fract: float = 0.1, visib_fract: np.ndarray | None = None,
                   masks_visib: list[np.ndarray] | None = None) -> GTMaps:
    """Render the GT object/fragment/coordinate maps of one image at the output stride.

    Args:
        renderer: renders the objects by contiguous index (same order as ``fragments``).
        K: (3, 3) intrinsics of the input image.
        instances: the GT instances of the image.
        fragments: fragments of every object, indexed by object index.
        image_width, image_height: input image size in px; the output is (H // stride, W // stride).
        min_visib_fract: instances less visible than this become background.
        visib_fract: (I,) known visibility fractions (e.g. from scene_gt_info); computed by rendering if None.
        masks_visib: optional (H, W) bool visible masks per instance (BOP mask_visib), sampled at the cell centres
            and intersected with the render.
    """
    K = np.asarray(K, dtype=np.float64)
    h, w = image_height // stride, image_width // stride
    Ks = scale_intrinsics_to_stride(torch.as_tensor(K), stride).numpy()
    out = renderer.render(Ks, instances, w, h)
    inst_map = out.instance.astype(np.int64)
    if masks_visib is not None:
        if len(masks_visib) != len(instances):
            raise ValueError(f"masks_visib: expected {len(instances)} masks, got {len(masks_visib)}")
        # Nearest input pixel to each cell centre s*i + (s-1)/2 (rounding half up).
        rows = np.floor(cell_center(np.arange(h), stride) + 0.5).astype(np.int64).clip(0, image_height - 1)
        cols = np.floor(cell_center(np.arange(w), stride) + 0.5).astype(np.int64).clip(0, image_width - 1)
        keep = np.zeros_like(inst_map, dtype=bool)
        for k, m in enumerate(masks_visib):
            m = np.asarray(m, dtype=bool)
            if m.shape != (image_height, image_width):
                raise ValueError(f"masks_visib[{k}]: expected shape {(image_height, image_width)}, got {m.shape}")
            keep |= (inst_map == k) & m[rows][:, cols]
        inst_map = np.where(keep, inst_map, -1)
    if visib_fract is None:
        visib_fract = visibility_fractions(renderer, Ks, instances, w, h, out.instance)
    visib_fract = np.asarray(visib_fract, dtype=np.float32).reshape(-1)
    if visib_fract.shape[0] != len(instances):
        raise ValueError(f"visib_fract: expected {len(instances)} values, got {visib_fract.shape[0]}")
    dropped = np.nonzero(visib_fract < min_visib_fract)[0]
    if len(dropped):
        inst_map = np.where(np.isin(inst_map, dropped), -1, inst_map)

    instance = torch.from_numpy(inst_map)
    depth = torch.from_numpy(out.depth_mm)
    obj_label = torch.zeros(h, w, dtype=torch.int64)
    frag_label = torch.zeros(h, w, dtype=torch.int64)
    frag_coords = torch.zeros(h, w, 3, dtype=torch.float32)
    model_points = torch.zeros(h, w, 3, dtype=torch.float32)
    if (instance >= 0).any():
        pts_cam = backproject_depth(depth.double(), torch.as_tensor(Ks))
        for k in torch.unique(instance[instance >= 0]).tolist():
            sel = instance == k
            inst = instances[k]
            R = torch.as_tensor(np.asarray(inst.R_m2c, dtype=np.float64).reshape(3, 3))
            t = torch.as_tensor(np.asarray(inst.t_m2c, dtype=np.float64).reshape(3))
            x_m = ((pts_cam[sel] - t) @ R).float()  # R^T (x - t), row vectors
            frags = fragments[inst.obj_index]
            j = nearest_fragment(x_m, frags.centers)
            obj_label[sel] = inst.obj_index + 1
            frag_label[sel] = j
            frag_coords[sel] = (x_m - frags.centers[j]) / frags.sizes[j, None]
            model_points[sel] = x_m
    return GTMaps(obj_label=obj_label, frag_label=frag_label, frag_coords=frag_coords, instance=instance,
                  model_points=model_points, visib_fract=torch.from_numpy(visib_fract))
