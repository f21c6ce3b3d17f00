"""GT maps at stride 4: re-projection to the cell centres, nearest-centre labels (scipy KD-tree as the oracle),
occlusion order and the visibility cut."""

import numpy as np
import pytest
import torch
import trimesh
from scipy.spatial import cKDTree

from epos_lightning.data.scenes import sample_instances
from epos_lightning.geometry.camera import (
    output_pixel_centers,
    project_points,
    scale_intrinsics_to_stride,
    transform_points,
)
from epos_lightning.objects import furthest_point_fragments
from epos_lightning.objects.procedural import procedural_objects
from epos_lightning.render import Instance, Renderer, gt_maps, render_gt_maps, visibility_fractions
from epos_lightning.render.gt_maps import render_alone_on_large_canvas

pytestmark = pytest.mark.render

K = np.array([[572.4, 0.0, 325.26], [0.0, 573.57, 242.05], [0.0, 0.0, 1.0]])
W, H, S = 640, 480, 4


@pytest.fixture(scope="module")
def scene():
    models = procedural_objects(["box", "cylinder", "mug"])
    renderer = Renderer([m.mesh for m in models])
    frags = [furthest_point_fragments(m.vertices, 32) for m in models]
    rot = trimesh.transformations.rotation_matrix
    instances = [
        Instance(0, rot(0.4, [1, 0.3, 0])[:3, :3], np.array([-60.0, 10.0, 700.0])),
        Instance(1, rot(1.1, [0.2, 1, 0.5])[:3, :3], np.array([-20.0, 0.0, 800.0])),  # partly behind the box
        Instance(2, rot(-0.7, [0, 0.4, 1])[:3, :3], np.array([90.0, -20.0, 650.0])),
    ]
    gt = render_gt_maps(renderer, K, instances, frags, W, H, stride=S)
    return models, frags, instances, gt


def test_model_points_reproject_to_cell_centres(scene):
    models, frags, instances, gt = scene
    centres = output_pixel_centers(H // S, W // S, S, dtype=torch.float64)
    assert gt.obj_label.shape == (H // S, W // S)
    for k, inst in enumerate(instances):
        sel = gt.instance == k
        assert sel.sum() > 50
        cam = transform_points(torch.tensor(inst.R_m2c), torch.tensor(inst.t_m2c), gt.model_points[sel].double())
        uv = project_points(cam[None], torch.tensor(K)[None])[0]
        err = (uv - centres[sel]).norm(dim=-1)
        assert err.max() < 0.05, f"instance {k}: max re-projection error {err.max():.4f} px"


def test_labels_are_nearest_centres(scene):
    models, frags, instances, gt = scene
    for k, inst in enumerate(instances):
        sel = gt.instance == k
        pts = gt.model_points[sel].numpy()
        _, nn = cKDTree(frags[inst.obj_index].centers.numpy()).query(pts)
        labels = gt.frag_label[sel].numpy()
        agree = (labels == nn).mean()
        assert agree > 0.999  # exact ties may resolve either way
        c = frags[inst.obj_index].centers[gt.frag_label[sel]]
        h = frags[inst.obj_index].sizes[gt.frag_label[sel], None]
        torch.testing.assert_close(gt.frag_coords[sel], (gt.model_points[sel] - c) / h)
        assert (gt.obj_label[sel] == inst.obj_index + 1).all()
    assert (gt.obj_label[gt.instance < 0] == 0).all()


def test_model_points_on_box_surface(scene):
    models, frags, instances, gt = scene
    p = gt.model_points[gt.instance == 0].abs().numpy()
    half = np.array([40.0, 30.0, 20.0])
    # Every point lies on one of the faces: its largest normalised coordinate is 1.
    dist = np.min(np.abs(p - half), axis=1)
    assert dist.max() < 0.05


def test_occlusion_order(scene):
    models, frags, instances, gt = scene
    renderer = Renderer([m.mesh for m in models])
    alone = render_gt_maps(renderer, K, [instances[1]], frags, W, H, stride=S, min_visib_fract=0.0)
    covered = (alone.instance == 0) & (gt.instance == 0)
    assert covered.sum() > 20  # the box hides part of the cylinder
    # In the joint render the cylinder keeps only its unoccluded pixels, and the visibility fraction drops.
    assert ((gt.instance == 1) <= (alone.instance == 0)).all()
    assert gt.visib_fract[1] < alone.visib_fract[0]


def test_low_visibility_becomes_background(scene):
    models, frags, instances, gt = scene
    renderer = Renderer([m.mesh for m in models])
    cut = render_gt_maps(renderer, K, instances, frags, W, H, stride=S, visib_fract=np.array([1.0, 0.05, 1.0]))
    assert not (cut.instance == 1).any()
    assert (cut.obj_label[gt.instance == 1] == 0).all()


def test_masks_visib_restrict_labels(scene):
    models, frags, instances, gt = scene
    renderer = Renderer([m.mesh for m in models])
    masks = [np.zeros((H, W), bool) for _ in instances]
    masks[0][:, : W // 2] = True
    masks[1][:] = True
    masks[2][:] = True
    out = render_gt_maps(renderer, K, instances, frags, W, H, stride=S, masks_visib=masks,
                         visib_fract=np.ones(3))
    cols = torch.nonzero(out.instance == 0)[:, 1]
    assert len(cols) > 0 and (cols * S + 1.5 < W // 2).all()


def test_visibility_shortcut_equals_rendering():
    models = procedural_objects(["box", "bowl"])
    renderer = Renderer([m.mesh for m in models])
    frags = [furthest_point_fragments(m.vertices, 8) for m in models]
    # Far apart and inside the image: the shortcut applies and must agree with the explicit alone-render.
    insts = [Instance(0, np.eye(3), np.array([-150.0, 0.0, 800.0])), Instance(1, np.eye(3), np.array([150.0, 0, 800]))]
    gt = render_gt_maps(renderer, K, insts, frags, W, H, stride=S)
    assert gt.visib_fract.tolist() == [1.0, 1.0]

    Ks = scale_intrinsics_to_stride(torch.tensor(K), S).numpy()
    Kb = Ks.copy()
    Kb[:2, 2] += [W // S, H // S]
    for k, inst in enumerate(insts):
        alone = (renderer.render(Kb, [inst], 3 * W // S, 3 * H // S).instance >= 0).sum()
        assert (gt.instance == k).sum() == alone


def test_grouped_visibility_renders_equal_one_render_per_instance(monkeypatch):
    """Crowded, truncated scenes (the demo's training scenes): the fractions from the grouped renders equal those
    from rendering every instance alone, with less than half the renders that one per instance needs."""
    models = procedural_objects()
    renderer = Renderer([m.mesh for m in models])
    K_in = np.array([[286.2, 0.0, 159.5], [0.0, 286.8, 119.5], [0.0, 0.0, 1.0]])  # 320x240
    w, h = 320 // S, 240 // S
    Ks = scale_intrinsics_to_stride(torch.tensor(K_in), S).numpy()
    rng = np.random.default_rng(7)
    calls = {"grouped": 0, "single": 0}
    partial = 0
    original = renderer.render

    def fractions(insts, joint, mode):
        def counting(*args, **kwargs):
            calls[mode] += 1
            return original(*args, **kwargs)

        with monkeypatch.context() as m:
            m.setattr(renderer, "render", counting)
            if mode == "single":
                m.setattr(gt_maps, "_disjoint_groups", lambda boxes, indices: [[k] for k in indices])
            return visibility_fractions(renderer, Ks, insts, w, h, joint)

    for _ in range(6):
        insts = sample_instances(rng, len(models), K_in, 320, 240, 10, diameters=[m.diameter for m in models],
                                 repeat_objects=True, object_size=(0.2, 0.5))
        joint = renderer.render(Ks, insts, w, h).instance
        fr = fractions(insts, joint, "grouped")
        np.testing.assert_array_equal(fr, fractions(insts, joint, "single"))
        visible = np.bincount(joint[joint >= 0].ravel(), minlength=len(insts))
        for k, inst in enumerate(insts):
            n_all = render_alone_on_large_canvas(renderer, Ks, inst, w, h).sum()
            assert fr[k] == np.float32(visible[k] / n_all if n_all else 0.0), k
        partial += int((fr < 1).sum())
    assert partial >= 5  # occluded or truncated instances were there to be rendered
    assert calls["grouped"] < calls["single"] / 2, calls
