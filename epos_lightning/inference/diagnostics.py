"""Diagnostics of the EPOS network on images with GT: where a gap in pose accuracy comes from.

Three levels below the BOP19 pose scores, each per object so that symmetric objects can be told apart:

* pixels (:func:`pixel_counts`): segmentation IoU of the argmax object label against the GT label at the output
  stride, and fragment accuracy (argmax fragment of the GT object against the GT fragment) at the GT foreground,
  also restricted to the cells whose object is predicted correctly. The fragment accuracy is not symmetry-aware:
  on a symmetric object a fragment of a symmetric counterpart is as good for the fitter but counts as wrong here;
* correspondences (:func:`check_correspondences`): a correspondence of the inference path is correct when its 2D
  point lies on a visible cell of a GT instance of its object and its 3D point, mapped by that instance's GT pose,
  re-projects within ``tau_r_px`` of the 2D point, the minimum over the object's symmetry transformations (so a
  point predicted on a symmetric counterpart counts as correct). Which instance a cell shows is read from the GT
  maps themselves (:func:`instance_map_from_gt`), so several instances of one object are told apart;
* one backbone pass serves both the correspondences and the fragment accuracy (:func:`network_outputs`), and
  ``inference.oracle.FixedOutputNet`` hands that pass to ``inference.PoseEstimator`` in place of the network.

Pure torch; no lightning.
"""

from __future__ import annotations

from dataclasses import dataclass, fields
from typing import NamedTuple

import torch

from epos_lightning.geometry.camera import output_pixel_centers, project_points, transform_points
from epos_lightning.inference.correspondences import Correspondences
from epos_lightning.model.metrics import object_iou_counts
from epos_lightning.model.outputs import EposSparseOutput, confident_index, foreground_index
from epos_lightning.utils import check_intrinsics, check_shape

# Elements of one (correspondences x symmetries x 3) block of the symmetric re-projection; bounds its memory.
_CHUNK_ELEMENTS = 1 << 22


# ------------------------------------------------------------------------------------------- one network pass


class NetworkOutputs(NamedTuple):
    """Two sparse outputs of one backbone pass (they share ``obj_logits``).

    Attributes:
        infer: rows at every (pixel, object) with object probability above tau_a: what ``forward_infer`` returns.
        gt: rows at the GT foreground pixels with their GT object: what ``forward_train`` returns.
    """

    infer: EposSparseOutput
    gt: EposSparseOutput


@torch.no_grad()
def network_outputs(net: torch.nn.Module, images: torch.Tensor, obj_label: torch.Tensor,
                    tau_a: float = 0.1) -> NetworkOutputs:
    """The inference-path and the GT-foreground outputs of an ``EposNet`` from one pass, in eval mode.

    Shape:
        - images: (B, 3, H, W) RGB in [0, 1]; obj_label: (B, H / stride, W / stride) int64 GT object labels
    """
    check_shape(images, "images", "B 3 H W")
    was_training = net.training
    net.eval()
    try:
        feats = net.features(images)
        B, _, h, w = feats.shape
        check_shape(obj_label, "obj_label", f"{B} {h} {w}")
        obj_logits = net.obj_head(feats)
        infer = net.sparse_heads(feats, confident_index(obj_logits, tau_a), obj_logits)
        gt = net.sparse_heads(feats, foreground_index(obj_label.to(feats.device), net.num_objects), obj_logits)
    finally:
        net.train(was_training)
    return NetworkOutputs(infer=infer, gt=gt)


# ------------------------------------------------------------------------------------------------------ pixels


@dataclass
class PixelCounts:
    """Per-object cell counts at the output stride, each (m,) int64; ``a + b`` sums two batches.

    Attributes:
        inter, union: cells labelled object k in both / either of the GT and the argmax prediction (cells with an
            ignore label excluded).
        fg: GT foreground cells of object k; frag_correct: those whose argmax fragment of object k is the GT one.
        fg_obj_ok: GT foreground cells of object k predicted as k; frag_correct_obj_ok: those with the GT fragment.
    """

    inter: torch.Tensor
    union: torch.Tensor
    fg: torch.Tensor
    frag_correct: torch.Tensor
    fg_obj_ok: torch.Tensor
    frag_correct_obj_ok: torch.Tensor

    def __add__(self, other: PixelCounts) -> PixelCounts:
        return PixelCounts(**{f.name: getattr(self, f.name) + getattr(other, f.name) for f in fields(self)})

    @staticmethod
    def _ratio(num: torch.Tensor, den: torch.Tensor) -> torch.Tensor:
        return torch.where(den > 0, num.double() / den.clamp(min=1).double(), torch.full_like(num, float("nan"),
                                                                                            dtype=torch.float64))

    def iou(self) -> torch.Tensor:
        """(m,) float64 IoU per object, NaN for an object neither in the GT nor predicted."""
        return self._ratio(self.inter, self.union)

    def frag_acc(self) -> torch.Tensor:
        """(m,) float64 fragment accuracy per object, NaN without GT foreground."""
        return self._ratio(self.frag_correct, self.fg)

    def frag_acc_obj_ok(self) -> torch.Tensor:
        """(m,) float64 fragment accuracy on the cells whose object is predicted correctly, NaN where none is."""
        return self._ratio(self.frag_correct_obj_ok, self.fg_obj_ok)


@torch.no_grad()
def pixel_counts(output: EposSparseOutput, obj_label: torch.Tensor, frag_label: torch.Tensor) -> PixelCounts:
    """Segmentation and fragment counts of a GT-foreground output (``forward_train``, ``network_outputs(...).gt``).

    Cells whose GT label is outside 0..m (the loss's ignore label 255, or -1) count in no IoU.

    Shape:
        - output.obj_logits: (B, m+1, h, w); output.index: (P, 4) = ``foreground_index(obj_label, m)``;
          output.frag_logits: (P, n)
        - obj_label, frag_label: (B, h, w) int64
    """
    s = check_shape(output.obj_logits, "output.obj_logits", "B C h w")
    B, m, h, w = s["B"], s["C"] - 1, s["h"], s["w"]
    check_shape(obj_label, "obj_label", f"{B} {h} {w}")
    check_shape(frag_label, "frag_label", f"{B} {h} {w}")
    obj_label, frag_label = obj_label.to(output.index.device), frag_label.to(output.index.device)
    if not torch.equal(output.index, foreground_index(obj_label, m)):
        raise ValueError("output: expected rows at the GT foreground pixels with their GT object "
                         "(foreground_index(obj_label)), as forward_train or network_outputs(...).gt give them")
    pred = output.obj_logits.argmax(dim=1)
    inter, union = object_iou_counts(pred, obj_label, m)
    b, k, i, j = output.index.unbind(1)
    frag_ok = output.frag_logits.argmax(dim=1) == frag_label[b, i, j]
    obj_ok = pred[b, i, j] == k + 1

    def per_object(mask: torch.Tensor) -> torch.Tensor:
        return torch.bincount(k[mask], minlength=m)

    return PixelCounts(inter=inter, union=union, fg=torch.bincount(k, minlength=m), frag_correct=per_object(frag_ok),
                       fg_obj_ok=per_object(obj_ok), frag_correct_obj_ok=per_object(frag_ok & obj_ok))


# ---------------------------------------------------------------------------------------------- correspondences


def symmetric_reprojection_error_px(points_2d: torch.Tensor, points_3d: torch.Tensor, R_m2c: torch.Tensor,
                                    t_m2c: torch.Tensor, K: torch.Tensor, sym_R: torch.Tensor,
                                    sym_t: torch.Tensor) -> torch.Tensor:
    """``min_s |pi(K (R (R_s x + t_s) + t)) - u|`` (px) of 2D-3D correspondences of one object under given poses.

    Args:
        points_2d: u, px; points_3d: x, mm in the model frame.
        R_m2c, t_m2c: the pose each correspondence is checked against (t in mm); K: its intrinsics.
        sym_R, sym_t: the object's symmetry transformations, identity included
            (``ObjectModel.symmetry_transformations()``).

    A projection behind the camera (z <= 0) gives inf.

    Shape:
        - points_2d: (C, 2), points_3d: (C, 3), R_m2c: (C, 3, 3), t_m2c: (C, 3), K: (C, 3, 3)
        - sym_R: (S, 3, 3), sym_t: (S, 3) -> (C,)
    """
    C = check_shape(points_2d, "points_2d", "C 2")["C"]
    check_shape(points_3d, "points_3d", f"{C} 3")
    check_shape(R_m2c, "R_m2c", f"{C} 3 3")
    check_shape(t_m2c, "t_m2c", f"{C} 3")
    check_shape(K, "K", f"{C} 3 3")
    S = check_shape(sym_R, "sym_R", "S 3 3")["S"]
    check_shape(sym_t, "sym_t", f"{S} 3")
    if S == 0:
        raise ValueError("sym_R: expected at least the identity, got no transformation")
    if C:
        check_intrinsics(K)
    dt, dev = points_3d.dtype, points_3d.device
    sym_R, sym_t = sym_R.to(dev, dt), sym_t.to(dev, dt)
    out = torch.empty(C, dtype=dt, device=dev)
    step = max(1, _CHUNK_ELEMENTS // (3 * S))
    for lo in range(0, C, step):
        sl = slice(lo, min(C, lo + step))
        c = sl.stop - sl.start
        x_sym = transform_points(sym_R, sym_t, points_3d[sl].expand(S, c, 3)).transpose(0, 1)  # (c, S, 3)
        cam = transform_points(R_m2c[sl].to(dt), t_m2c[sl].to(dt), x_sym)
        uv = project_points(cam, K[sl].to(dt))
        err = (uv - points_2d[sl].to(dt)[:, None]).norm(dim=-1)
        err = torch.where((cam[..., 2] > 0) & torch.isfinite(err), err, torch.full_like(err, float("inf")))
        out[sl] = err.amin(dim=1)
    return out


@torch.no_grad()
def instance_map_from_gt(obj_label: torch.Tensor, frag_label: torch.Tensor, frag_coords: torch.Tensor,
                         fragment_centers: torch.Tensor, fragment_sizes: torch.Tensor, gt_obj: torch.Tensor,
                         gt_R: torch.Tensor, gt_t: torch.Tensor, gt_valid: torch.Tensor, K: torch.Tensor,
                         stride: int = 4, tol_px: float = 1.0) -> torch.Tensor:
    """Which GT instance each output cell shows, read from the GT maps.

    The model point of a foreground cell, ``x = g + h * r`` from its GT fragment and coordinates, was
    back-projected from that cell's centre under its instance's pose, so it re-projects onto the centre under that
    pose (and, but for a coincidence, under no other): the cell goes to the instance of its GT object whose pose
    re-projects x nearest the centre, if within ``tol_px`` (not 0: BOP rotations are orthonormal only to ~1e-3,
    e.g. LM-O obj 8, which the GT maps invert by transposing; that leaves up to ~0.1 px).

    Args:
        obj_label, frag_label, frag_coords: GT maps (0 = background, k + 1 = object index k).
        fragment_centers: g in mm; fragment_sizes: h in mm.
        gt_obj, gt_R, gt_t, gt_valid: GT instances (object index, model-to-camera pose in mm, slot in use).
        K: intrinsics at input resolution; stride: output stride.

    Shape:
        - obj_label, frag_label: (B, h, w); frag_coords: (B, h, w, 3); fragment_centers: (m, n, 3);
          fragment_sizes: (m, n); gt_obj: (B, I); gt_R: (B, I, 3, 3); gt_t: (B, I, 3); gt_valid: (B, I);
          K: (B, 3, 3)
        - output: (B, h, w) int64 instance slot, -1 on background and where no instance fits
    """
    s = check_shape(obj_label, "obj_label", "B h w")
    B, h, w = s["B"], s["h"], s["w"]
    check_shape(frag_label, "frag_label", f"{B} {h} {w}")
    check_shape(frag_coords, "frag_coords", f"{B} {h} {w} 3")
    m = check_shape(fragment_centers, "fragment_centers", "m n 3")["m"]
    check_shape(fragment_sizes, "fragment_sizes", f"{m} {fragment_centers.shape[1]}")
    I = check_shape(gt_obj, "gt_obj", f"{B} I")["I"]
    check_shape(gt_R, "gt_R", f"{B} {I} 3 3")
    check_shape(gt_t, "gt_t", f"{B} {I} 3")
    check_shape(gt_valid, "gt_valid", f"{B} {I}")
    check_shape(K, "K", f"{B} 3 3")
    dev = obj_label.device
    out = torch.full((B, h, w), -1, dtype=torch.int64, device=dev)
    fg = (obj_label >= 1) & (obj_label <= m)
    if not bool(fg.any()) or I == 0:
        return out
    b, i, j = fg.nonzero(as_tuple=True)
    k = obj_label[b, i, j] - 1
    f = frag_label[b, i, j]
    dt = torch.float64
    x = fragment_centers.to(dev, dt)[k, f] + fragment_sizes.to(dev, dt)[k, f, None] * frag_coords[b, i, j].to(dt)
    centre = output_pixel_centers(h, w, stride, dtype=dt, device=dev)[i, j]  # (P, 2)
    # Every cell against every instance slot of its image: (P, I, 3) camera points.
    cam = transform_points(gt_R[b].to(dev, dt), gt_t[b].to(dev, dt), x[:, None, None].expand(-1, I, 1, 3))
    uv = project_points(cam, K[b].to(dev, dt)[:, None].expand(-1, I, 3, 3))[:, :, 0]
    cam = cam[:, :, 0]
    err = (uv - centre[:, None]).norm(dim=-1)
    usable = gt_valid[b].to(dev) & (gt_obj[b].to(dev) == k[:, None]) & (cam[..., 2] > 0) & torch.isfinite(err)
    err = torch.where(usable, err, torch.full_like(err, float("inf")))
    best, slot = err.min(dim=1)
    out[b, i, j] = torch.where(best <= tol_px, slot, torch.full_like(slot, -1))
    return out


@dataclass
class CorrespondenceCheck:
    """Correct correspondences of a batch, per correspondence, per GT instance and per (image, object).

    Attributes:
        instance: (C,) int64 GT slot of the cell the correspondence lies on, -1 when that cell shows no GT
            instance of the correspondence's object.
        error_px: (C,) symmetric re-projection error under that instance's GT pose (inf where instance is -1).
        correct: (C,) bool, ``error_px < tau_r_px``.
        correct_per_instance: (B, I) int64 correct correspondences of each GT instance.
        on_instance: (B, I) int64 correspondences of the instance's object lying on its cells.
        per_object_total: (B, m) int64 all correspondences of each (image, object).
        per_object_correct: (B, m) int64 the correct ones among them.
    """

    instance: torch.Tensor
    error_px: torch.Tensor
    correct: torch.Tensor
    correct_per_instance: torch.Tensor
    on_instance: torch.Tensor
    per_object_total: torch.Tensor
    per_object_correct: torch.Tensor


@torch.no_grad()
def check_correspondences(corr: Correspondences, instance_map: torch.Tensor, gt_obj: torch.Tensor,
                          gt_R: torch.Tensor, gt_t: torch.Tensor, K: torch.Tensor,
                          symmetries: list[tuple[torch.Tensor, torch.Tensor]], tau_r_px: float = 4.0
                          ) -> CorrespondenceCheck:
    """Which correspondences are correct for the GT instance on whose cell their 2D point lies.

    Correct: the cell (``corr.pixel_id`` on the output grid) shows a GT instance of the correspondence's object,
    and :func:`symmetric_reprojection_error_px` of the correspondence under that instance's pose is below
    ``tau_r_px`` (px at input resolution, the resolution of ``corr.points_2d`` and ``K``).

    Args:
        corr: correspondences of the batch (``inference.establish_correspondences``).
        instance_map: GT instance slot of every output cell, -1 for none (:func:`instance_map_from_gt`).
        gt_obj, gt_R, gt_t: GT instances (object index, model-to-camera pose, t in mm).
        K: intrinsics at input resolution.
        symmetries: per object index, its (sym_R (S, 3, 3), sym_t (S, 3)) in mm, identity included.

    Shape:
        - instance_map: (B, h, w) int64; gt_obj: (B, I); gt_R: (B, I, 3, 3); gt_t: (B, I, 3); K: (B, 3, 3)
    """
    B = check_shape(instance_map, "instance_map", "B h w")["B"]
    I = check_shape(gt_obj, "gt_obj", f"{B} I")["I"]
    check_shape(gt_R, "gt_R", f"{B} {I} 3 3")
    check_shape(gt_t, "gt_t", f"{B} {I} 3")
    check_shape(K, "K", f"{B} 3 3")
    if not tau_r_px > 0:
        raise ValueError(f"tau_r_px: expected a positive threshold in px, got {tau_r_px!r}")
    m = len(symmetries)
    C = len(corr)
    if C and (int(corr.obj.max()) >= m or int(corr.batch.max()) >= B):
        raise ValueError(f"symmetries: expected one entry per object ({int(corr.obj.max()) + 1} or more) and corr "
                         f"of {B} images; got {m} entries, images up to {int(corr.batch.max())}")
    dev = corr.points_3d.device
    instance_map, gt_obj = instance_map.to(dev), gt_obj.to(dev)
    flat = instance_map.reshape(B, -1)
    slot = flat[corr.batch, corr.pixel_id]
    slot = torch.where((slot >= 0) & (gt_obj[corr.batch, slot.clamp(min=0)] == corr.obj), slot,
                       torch.full_like(slot, -1))
    error = torch.full((C,), float("inf"), dtype=corr.points_3d.dtype, device=dev)
    for k in torch.unique(corr.obj[slot >= 0]).tolist():
        rows = ((corr.obj == k) & (slot >= 0)).nonzero().flatten()
        bb, g = corr.batch[rows], slot[rows]
        sym_R, sym_t = symmetries[k]
        error[rows] = symmetric_reprojection_error_px(
            corr.points_2d[rows], corr.points_3d[rows], gt_R.to(dev)[bb, g], gt_t.to(dev)[bb, g], K.to(dev)[bb],
            torch.as_tensor(sym_R), torch.as_tensor(sym_t))
    correct = error < tau_r_px
    on = slot >= 0

    def count(index: torch.Tensor, mask: torch.Tensor, size: int) -> torch.Tensor:
        return torch.bincount(index[mask], minlength=size)

    inst_index = corr.batch * I + slot.clamp(min=0)
    obj_index = corr.batch * m + corr.obj
    return CorrespondenceCheck(
        instance=slot, error_px=error, correct=correct,
        correct_per_instance=count(inst_index, correct, B * I).view(B, I),
        on_instance=count(inst_index, on, B * I).view(B, I),
        per_object_total=count(obj_index, torch.ones_like(on), B * m).view(B, m),
        per_object_correct=count(obj_index, correct, B * m).view(B, m))
