"""The renderer's conventions against independent projection (kornia) and analytic geometry:
silhouettes to 0.1 px, depth to 0.01 mm, instance ids and occlusion order."""

import numpy as np
import pytest
import torch
import trimesh

from epos_lightning.geometry.camera import project_points, transform_points
from epos_lightning.render import Instance, Lighting, Renderer

pytestmark = pytest.mark.render

K = np.array([[572.4, 0.0, 325.26], [0.0, 573.57, 242.05], [0.0, 0.0, 1.0]])
W, H = 160, 120
Ks = np.array([[300.0, 0.0, 79.3], [0.0, 310.0, 61.7], [0.0, 0.0, 1.0]])


def _random_rotation(rng) -> np.ndarray:
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    return trimesh.transformations.quaternion_matrix(q)[:3, :3]


def _two_sided_triangle(tri: np.ndarray) -> trimesh.Trimesh:
    return trimesh.Trimesh(tri, [[0, 1, 2], [0, 2, 1]], process=False)


def _cross2(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]


def _inside_and_edge_distance(uv_tri: np.ndarray, px: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """For pixel centres px (P, 2): inside the 2D triangle, and distance to its nearest edge (px)."""
    inside = np.ones(len(px), dtype=bool)
    sign = np.sign(_cross2(uv_tri[1] - uv_tri[0], uv_tri[2] - uv_tri[0]))
    dist = np.full(len(px), np.inf)
    for a, b in ((0, 1), (1, 2), (2, 0)):
        e = uv_tri[b] - uv_tri[a]
        c = _cross2(e, px - uv_tri[a]) * sign
        inside &= c > 0
        t = np.clip(((px - uv_tri[a]) @ e) / (e @ e), 0.0, 1.0)
        dist = np.minimum(dist, np.linalg.norm(px - (uv_tri[a] + t[:, None] * e), axis=1))
    return inside, dist


@pytest.fixture(scope="module")
def triangle_case():
    rng = np.random.default_rng(3)
    tri = 1.6 * np.array([[-60.0, -40.0, 0.0], [55.0, -30.0, 5.0], [-10.0, 50.0, -8.0]])
    renderer = Renderer([_two_sided_triangle(tri)])  # clipping planes from the instances
    cases = []
    for _ in range(4):
        R = _random_rotation(rng)
        R = R if (R @ [0, 0, 1])[2] < -0.3 else R @ np.diag([1.0, -1.0, -1.0])  # keep the face fairly frontal
        t = np.array([rng.uniform(-20, 20), rng.uniform(-20, 20), rng.uniform(450, 700)])
        out = renderer.render(Ks, [Instance(0, R, t)], W, H)
        cases.append((tri, R, t, out))
    return cases


def test_silhouette_matches_projection(triangle_case):
    vv, uu = np.mgrid[0:H, 0:W]
    px = np.stack([uu.ravel(), vv.ravel()], 1).astype(np.float64)
    for tri, R, t, out in triangle_case:
        cam = transform_points(torch.tensor(R), torch.tensor(t), torch.tensor(tri))
        uv = project_points(cam[None], torch.tensor(Ks)[None])[0].numpy()
        inside, dist = _inside_and_edge_distance(uv, px)
        rendered = (out.instance.ravel() == 0)
        far = dist > 0.1
        assert far.sum() > 1000
        np.testing.assert_array_equal(rendered[far], inside[far])
        # The test can fail: a half-pixel shift of the projection breaks it.
        shifted, dist_s = _inside_and_edge_distance(uv + 0.5, px)
        assert (rendered[dist_s > 0.1] != shifted[dist_s > 0.1]).sum() > 10


def test_depth_matches_plane_intersection(triangle_case):
    vv, uu = np.mgrid[0:H, 0:W]
    rays = np.stack([uu, vv, np.ones_like(uu)], -1).reshape(-1, 3).astype(np.float64) @ np.linalg.inv(Ks).T
    for tri, R, t, out in triangle_case:
        cam = tri @ R.T + t
        n = np.cross(cam[1] - cam[0], cam[2] - cam[0])
        z = (n @ cam[0]) / (rays @ n)  # ray (x, y, 1) * z hits the plane
        mask = out.instance.ravel() == 0
        assert mask.sum() > 1000
        np.testing.assert_allclose(out.depth_mm.ravel()[mask], z[mask], atol=0.01, rtol=0)
        assert (out.depth_mm.ravel()[~mask] == 0).all()


def test_occlusion_order_and_ids():
    box = trimesh.creation.box(extents=(60.0, 60.0, 60.0))
    renderer = Renderer([box, box])
    near = Instance(1, np.eye(3), np.array([10.0, 0.0, 500.0]))
    far = Instance(0, np.eye(3), np.array([-20.0, 0.0, 700.0]))
    out = renderer.render(Ks, [far, near], W, H, rgb=True, lighting=Lighting())
    ids = out.instance
    assert set(np.unique(ids)) == {-1, 0, 1}
    # Where both project, the nearer (instance 1) wins and its front face is at z = 470 mm.
    assert np.allclose(out.depth_mm[ids == 1], 470.0, atol=0.01)
    assert np.allclose(out.depth_mm[ids == 0], 670.0, atol=0.01)
    u_near = 79.3 + 300.0 * np.array([-20.0, 40.0]) / 470.0
    row = ids[61]
    cols = np.nonzero(row == 1)[0]
    assert abs(cols.min() - u_near[0]) < 1.0 and abs(cols.max() - u_near[1]) < 1.0
    assert out.rgb.shape == (H, W, 3) and out.rgb[ids >= 0].mean() > 20 and out.rgb[ids < 0].max() == 0


def test_bad_input_raises():
    renderer = Renderer([trimesh.creation.box()])
    with pytest.raises(ValueError, match="behind the camera"):
        renderer.render(Ks, [Instance(0, np.eye(3), np.array([0.0, 0.0, -5.0]))], W, H)
    with pytest.raises(ValueError, match="obj_index"):
        renderer.render(Ks, [Instance(3, np.eye(3), np.array([0.0, 0.0, 500.0]))], W, H)
    bad = Ks.copy()
    bad[0, 0] = 0.0
    with pytest.raises(ValueError, match="focal"):
        renderer.render(bad, [], W, H)


def test_renderer_pickles_without_context(tmp_path):
    import pickle

    renderer = Renderer([trimesh.creation.box(extents=(50, 50, 50))])
    renderer.render(Ks, [Instance(0, np.eye(3), np.array([0.0, 0.0, 400.0]))], W, H)
    clone = pickle.loads(pickle.dumps(renderer))
    out = clone.render(Ks, [Instance(0, np.eye(3), np.array([0.0, 0.0, 400.0]))], W, H)
    assert (out.instance == 0).sum() > 100


def test_a_renderer_collected_mid_render_does_not_break_another(monkeypatch):
    """Oracle: the same render with nothing collected. A renderer dropped without ``delete()`` is freed by Python's
    garbage collector whenever it runs, also in the middle of another renderer's frame; pyrender's own finaliser
    then makes the dropped GL context current and destroys it, leaving no context for the frame in flight (seen in
    CI as "Attempt to retrieve context when no valid context")."""
    import gc

    from epos_lightning.render.gl import import_pyrender

    box = trimesh.creation.box(extents=(50.0, 50.0, 50.0))
    inst = [Instance(0, np.eye(3), np.array([5.0, -3.0, 400.0]))]
    keep = Renderer([box])
    expected = keep.render(Ks, inst, W, H, rgb=True)

    dropped = Renderer([box])
    dropped.render(Ks, inst, W, H)
    gc.disable()  # so that nothing frees the dropped context before the frame below is in flight
    try:
        platform = dropped._contexts[(W, H)].renderer._platform
        dropped.owner = {"renderer": dropped}  # held in a cycle, as by a data module and its trainer
        del dropped
        primitive = import_pyrender().primitive.Primitive
        add_to_context = primitive._add_to_context

        def collect_then_add(self):  # a collection as the frame uploads its first mesh
            gc.collect()
            return add_to_context(self)

        monkeypatch.setattr(primitive, "_add_to_context", collect_then_add)
        fresh = Renderer([box])
        out = fresh.render(Ks, inst, W, H, rgb=True)
    finally:
        gc.enable()
    monkeypatch.undo()
    assert np.array_equal(out.instance, expected.instance) and np.array_equal(out.rgb, expected.rgb)
    fresh.render(Ks, inst, W, H)  # the dropped context is freed outside any frame
    assert platform._context is None


def test_meshes_stay_uploaded_across_frames_that_lack_them(monkeypatch):
    """A frame without some of the meshes does not free their GL buffers, and a later frame with them does not
    upload them again (pyrender's default does both, every frame); the oracle for what is drawn is a fresh
    renderer, whose first frame uploads everything."""
    from epos_lightning.render.gl import import_pyrender

    meshes = [trimesh.creation.box(extents=(50.0, 40.0, 30.0)), trimesh.creation.icosphere(radius=25.0),
              trimesh.creation.cylinder(radius=15.0, height=60.0)]
    scenes = [[Instance(0, np.eye(3), np.array([-30.0, 0.0, 450.0])), Instance(2, np.eye(3), np.array([40, 5, 500.0]))],
              [Instance(1, np.eye(3), np.array([0.0, 10.0, 420.0]))],
              [Instance(2, _random_rotation(np.random.default_rng(1)), np.array([10.0, 0.0, 480.0])),
               Instance(0, np.eye(3), np.array([-40.0, -20.0, 520.0]))]]
    primitive = import_pyrender().primitive.Primitive
    uploads, deletes = [], []  # the primitives themselves: held here, no id can be reused by a later one
    add, delete = primitive._add_to_context, primitive.delete
    monkeypatch.setattr(primitive, "_add_to_context", lambda self: uploads.append(self) or add(self))
    monkeypatch.setattr(primitive, "delete", lambda self: deletes.append(self) or delete(self))
    renderer = Renderer(meshes)
    for _ in range(2):
        for scene in scenes:
            out = renderer.render(Ks, scene, W, H, rgb=True)
            expected = Renderer(meshes).render(Ks, scene, W, H, rgb=True)
            assert np.array_equal(out.instance, expected.instance) and np.array_equal(out.rgb, expected.rgb)
            assert np.array_equal(out.depth_mm, expected.depth_mm)
    kept = {id(p) for m in renderer._contexts[(W, H)].meshes for p in m.primitives}
    assert sorted(id(u) for u in uploads if id(u) in kept) == sorted(kept)  # each uploaded once, in six frames
    assert not kept & {id(d) for d in deletes}
    renderer.delete()
    assert kept <= {id(d) for d in deletes}  # freed with the renderer
