"""Datasets and the DataModule: determinism, sample contract, GT round trip from the returned poses, the BOP
resize rule (stride 4 on the half-size image equals stride 8 on the original), LM-O loading, workers, augmentation."""

from types import SimpleNamespace

import numpy as np
import pytest
import torch

from epos_lightning.data.augment import PhotometricAugmentation
from epos_lightning.data.datamodule import EposDataModule
from epos_lightning.data.datasets import BopScenes, SyntheticScenes
from epos_lightning.data.scenes import distance_range, sample_instances
from epos_lightning.objects import furthest_point_fragments
from epos_lightning.objects.model import ObjectModel
from epos_lightning.objects.procedural import procedural_objects
from epos_lightning.render import Instance, render_gt_maps

pytestmark = pytest.mark.render


@pytest.fixture(scope="module")
def objects():
    models = procedural_objects()
    return models, [furthest_point_fragments(m.vertices, 16) for m in models]


def _scaled(models, s: float):
    """The objects scaled by ``s`` (meshes copied; diameters recomputed)."""
    return [ObjectModel(m.obj_id, m.mesh.copy().apply_scale(s), name=m.name) for m in models]


def test_distance_range_is_where_the_diameter_spans_the_object_size():
    K = np.array([[500.0, 0.0, 319.5], [0.0, 480.0, 239.5], [0.0, 0.0, 1.0]])
    near, far = distance_range(100.0, K, 640, 480, (0.2, 0.5))  # the height is the shorter side: fy
    assert np.isclose(480.0 * 100.0 / near, 0.5 * 480) and np.isclose(480.0 * 100.0 / far, 0.2 * 480)
    near_t, _ = distance_range(100.0, K, 480, 640, (0.2, 0.5))  # portrait: the width is the shorter side: fx
    assert np.isclose(500.0 * 100.0 / near_t, 0.5 * 480)
    rng = np.random.default_rng(0)
    insts = sample_instances(rng, 2, K, 640, 480, 400, None, diameters=[10.0, 1000.0], object_size=(0.2, 0.5))
    for obj, d in ((0, 10.0), (1, 1000.0)):
        share = np.array([480.0 * d / i.t_m2c[2] / 480 for i in insts if i.obj_index == obj])
        assert len(share) > 100 and share.min() >= 0.2 - 1e-9 and share.max() <= 0.5 + 1e-9
        assert share.min() < 0.22 and share.max() > 0.47  # the whole range is drawn
    with pytest.raises(ValueError, match="diameters"):
        sample_instances(rng, 2, K, 640, 480, 3, None, diameters=[10.0])
    with pytest.raises(ValueError, match="object_size"):
        distance_range(100.0, K, 640, 480, (0.5, 0.2))
    with pytest.raises(ValueError, match="data.object_size"):
        EposDataModule(object_size=(0.0, 0.5))
    with pytest.raises(ValueError, match="data.distance_mm"):
        EposDataModule(distance_mm=(600.0, 300.0))


def test_synthetic_scenes_follow_the_objects_size(objects):
    """Without distance_mm, objects scaled by 1/20 or 20 are placed 1/20 or 20 times as far, which gives the same
    image (a round trip through the placement, the renderer's clipping planes and the GT maps); the fixed distances
    of before lost them (far too small, or cut by the far plane)."""
    models, frags = objects
    common = dict(num_samples=2, width=160, height=120, objects_per_image=(3, 4), seed=3)
    ref = SyntheticScenes(models, frags, **common)[1]
    assert (ref["obj_label"] > 0).float().mean() > 0.1
    for s in (0.05, 20.0):
        small_or_large = SyntheticScenes(_scaled(models, s), [type(f)(f.centers * s, f.sizes * s) for f in frags],
                                         **common)[1]
        same = (small_or_large["obj_label"] == ref["obj_label"]).float().mean()
        assert same > 0.995, s
        both = (ref["obj_label"] > 0) & (small_or_large["obj_label"] == ref["obj_label"])
        frag_same = (small_or_large["frag_label"][both] == ref["frag_label"][both]).float().mean()
        assert frag_same > 0.99, s
        # fragment coordinates are relative to the fragment's size, so they do not scale
        assert (small_or_large["frag_coords"][both] - ref["frag_coords"][both]).abs().median() < 1e-3
        assert torch.allclose(small_or_large["gt_t"] / s, ref["gt_t"], rtol=1e-5)


def test_synthetic_is_deterministic_and_follows_the_contract(objects):
    models, frags = objects
    a = SyntheticScenes(models, frags, num_samples=4, width=160, height=120, objects_per_image=(3, 4),
                        distance_mm=(300, 600), seed=1)
    b = SyntheticScenes(models, frags, num_samples=4, width=160, height=120, objects_per_image=(3, 4),
                        distance_mm=(300, 600), seed=1)
    c = SyntheticScenes(models, frags, num_samples=4, width=160, height=120, objects_per_image=(3, 4),
                        distance_mm=(300, 600), seed=2)
    s, t, u = a[2], b[2], c[2]
    for k in s:
        assert torch.equal(s[k], t[k]), k
    assert not torch.equal(s["image"], u["image"])
    assert s["image"].shape == (3, 120, 160) and s["image"].dtype == torch.float32
    assert 0.0 <= s["image"].min() and s["image"].max() <= 1.0
    assert s["obj_label"].shape == (30, 40) and s["frag_coords"].shape == (30, 40, 3)
    assert s["gt_obj"].shape == (16,) and 3 <= s["gt_valid"].sum() <= 4
    assert set(s["obj_label"].unique().tolist()) <= set(range(len(models) + 1))
    fg = s["obj_label"] > 0
    assert fg.any() and (s["frag_label"][fg] < 16).all()


def test_labels_round_trip_from_returned_poses(objects):
    models, frags = objects
    ds = SyntheticScenes(models, frags, num_samples=3, width=160, height=120, objects_per_image=(4, 5),
                         distance_mm=(300, 600), seed=3)
    s = ds[1]
    n = int(s["gt_valid"].sum())
    insts = [Instance(int(s["gt_obj"][k]), s["gt_R"][k].double().numpy(), s["gt_t"][k].double().numpy())
             for k in range(n)]
    gt = render_gt_maps(ds.renderer, s["K"].double().numpy(), insts, frags, 160, 120, 4,
                        visib_fract=s["gt_visib"][:n].numpy())
    assert (gt.obj_label == s["obj_label"]).float().mean() > 0.99  # float32 poses may flip boundary cells


def test_bop_resize_rule_on_lmo(lmo_dev):
    from epos_lightning.bop import BopDataset

    bop = BopDataset(lmo_dev, "test")
    models = bop.load_models()
    frags = [furthest_point_fragments(m.vertices, 8) for m in models]
    full = BopScenes(str(lmo_dev), models, frags, width=640, height=480, stride=8)
    half = BopScenes(str(lmo_dev), models, frags, width=320, height=240, stride=4)
    a, b = full[3], half[3]
    assert b["image"].shape == (3, 240, 320)
    torch.testing.assert_close(b["K"][:2, :2], a["K"][:2, :2] / 2)
    agree = (a["obj_label"] == b["obj_label"]).float().mean()
    assert agree > 0.995, f"stride-8 labels of the original and stride-4 labels of the half image agree on {agree}"
    assert (a["obj_label"] > 0).sum() > 100
    assert set(a["gt_obj"][a["gt_valid"]].tolist()) <= set(range(8))


def test_bop_bad_size_names_the_file(lmo_dev):
    from epos_lightning.bop import BopDataset

    models = BopDataset(lmo_dev, "test").load_models()
    frags = [furthest_point_fragments(m.vertices, 4) for m in models]
    ds = BopScenes(str(lmo_dev), models, frags, width=320, height=320, stride=4)
    with pytest.raises(ValueError, match=r"000002/rgb/\d+\.png: image 640x480 cannot be resized"):
        ds[0]
    few = BopScenes(str(lmo_dev), models, frags, width=320, height=240, stride=4, max_instances=2)
    with pytest.raises(ValueError, match="max_instances"):
        few[0]


def test_augmentation_changes_only_the_image():
    torch.manual_seed(0)
    images = torch.rand(4, 3, 32, 48)
    aug = PhotometricAugmentation()
    out = aug(images)
    assert out.shape == images.shape and 0 <= out.min() and out.max() <= 1
    assert (out - images).abs().mean() > 0.01
    torch.manual_seed(5)
    x = aug(images)
    torch.manual_seed(5)
    y = aug(images)
    assert torch.equal(x, y)
    with pytest.raises(ValueError, match="images"):
        aug(torch.rand(3, 32, 32))


def test_datamodule_links_and_loaders(tmp_path):
    dm = EposDataModule(image_width=160, image_height=120, num_fragments=8, train_samples=6, val_samples=2,
                        batch_size=3, num_workers=0, fragment_cache_dir=str(tmp_path))
    assert dm.num_objects == 7 and dm.num_fragments == 8 and dm.obj_ids == list(range(1, 8))
    assert dm.fragment_centers.shape == (7, 8, 3) and dm.fragment_sizes.shape == (7, 8)
    batch = next(iter(dm.train_dataloader()))
    assert batch["image"].shape == (3, 3, 120, 160) and batch["obj_label"].shape == (3, 30, 40)
    assert len(dm.val_dataloader()) == 1
    dm.trainer = SimpleNamespace(training=False)
    assert torch.equal(dm.on_after_batch_transfer(batch, 0)["image"], batch["image"])
    dm.trainer = SimpleNamespace(training=True)
    aug = dm.on_after_batch_transfer(batch, 0)
    assert not torch.equal(aug["image"], batch["image"]) and torch.equal(aug["obj_label"], batch["obj_label"])
    with pytest.raises(ValueError, match="object_ids"):
        _ = EposDataModule(object_ids=[99]).models


def test_spawned_workers_after_the_parent_rendered(tmp_path):
    dm = EposDataModule(image_width=160, image_height=120, num_fragments=8, train_samples=8, batch_size=2,
                        num_workers=2, fragment_cache_dir=str(tmp_path), val_source=None)
    dm.setup("fit")
    dm.train_set[0]  # a GL context now exists in this process
    batches = list(dm.train_dataloader())
    assert len(batches) == 4 and all(b["image"].shape == (2, 3, 120, 160) for b in batches)


def test_bop_targets_come_from_the_targets_file(lmo_dev):
    from epos_lightning.bop import BopDataset

    bop = BopDataset(lmo_dev, "test")
    models = bop.load_models()
    frags = [furthest_point_fragments(m.vertices, 4) for m in models]
    ds = BopScenes(str(lmo_dev), models, frags, width=320, height=240, stride=4)
    s = ds[0]
    key = ds.keys[0]
    expected = {t["obj_id"]: t["inst_count"] for t in bop.targets
                if (t["scene_id"], t["im_id"]) == (key.scene_id, key.im_id)}
    got = {models[k].obj_id: int(c) for k, c in enumerate(s["target_counts"].tolist()) if c > 0}
    assert got == expected and expected


def test_crop_windows_are_slices_of_the_whole_scene(objects, monkeypatch):
    """A training window is the slice of the whole scene's sample at a stride-aligned offset, with K shifted; the
    oracle for its labels is the renderer itself, run on the window with that K. One render serves the windows of
    a scene, and they are more foreground than the scene."""
    models, frags = objects
    kw = dict(num_samples=12, width=160, height=120, objects_per_image=(2, 4), distance_mm=(300, 600), seed=5)
    whole = SyntheticScenes(models, frags, **kw)
    ds = SyntheticScenes(models, frags, crop=(64, 48), crops_per_image=3, **kw)
    renders = []
    scene = ds.scene
    monkeypatch.setattr(ds, "scene", lambda k: renders.append(k) or scene(k))
    fg_window, fg_whole = [], []
    for index in range(12):
        w, s = ds[index], whole[index // 3]
        assert w["image"].shape == (3, 48, 64) and w["obj_label"].shape == (12, 16)
        x0, y0 = (s["K"][:2, 2] - w["K"][:2, 2]).tolist()
        assert x0 % 4 == 0 and y0 % 4 == 0 and 0 <= x0 <= 160 - 64 and 0 <= y0 <= 120 - 48
        x0, y0 = int(x0), int(y0)
        assert torch.equal(w["image"], s["image"][:, y0:y0 + 48, x0:x0 + 64])
        assert torch.equal(w["obj_label"], s["obj_label"][y0 // 4:y0 // 4 + 12, x0 // 4:x0 // 4 + 16])
        assert torch.equal(w["gt_R"], s["gt_R"]) and torch.equal(w["gt_t"], s["gt_t"])
        n = int(s["gt_valid"].sum())
        insts = [Instance(int(s["gt_obj"][k]), s["gt_R"][k].double().numpy(), s["gt_t"][k].double().numpy())
                 for k in range(n)]
        direct = render_gt_maps(ds.renderer, w["K"].double().numpy(), insts, frags, 64, 48, 4,
                                visib_fract=s["gt_visib"][:n].numpy())
        assert (direct.obj_label == w["obj_label"]).float().mean() > 0.99  # float32 poses may flip boundary cells
        assert (direct.frag_label == w["frag_label"])[direct.obj_label > 0].float().mean() > 0.99
        fg_window.append(float((w["obj_label"] > 0).float().mean()))
        fg_whole.append(float((s["obj_label"] > 0).float().mean()))
    assert renders == [0, 1, 2, 3]  # one render per scene
    assert np.mean(fg_window) > 1.5 * np.mean(fg_whole)
    with pytest.raises(ValueError, match="crop"):
        SyntheticScenes(models, frags, width=160, height=120, crop=(200, 48))
    with pytest.raises(ValueError, match="crop"):
        SyntheticScenes(models, frags, width=160, height=120, crop=(62, 48))


def test_rolled_view_is_the_renderers_view_from_the_rolled_camera(objects, monkeypatch):
    """views_per_scene 2: the second view of a scene is what the renderer gives for the camera rolled by 180
    degrees (the returned poses and K, rendered directly), from the first view's render; with windows, the rolled
    view's windows come after the scene's."""
    models, frags = objects
    kw = dict(num_samples=8, width=160, height=120, objects_per_image=(3, 5), distance_mm=(300, 600), seed=7)
    ds = SyntheticScenes(models, frags, views_per_scene=2, **kw)
    renders = []
    scene = ds.scene
    monkeypatch.setattr(ds, "scene", lambda k: renders.append(k) or scene(k))
    for k in range(2):
        a, b = ds[2 * k], ds[2 * k + 1]
        assert torch.equal(b["image"], a["image"].flip(1, 2))
        assert torch.allclose(b["K"][:2, 2], torch.tensor([159.0, 119.0]) - a["K"][:2, 2])
        n = int(b["gt_valid"].sum())
        insts = [Instance(int(b["gt_obj"][i]), b["gt_R"][i].double().numpy(), b["gt_t"][i].double().numpy())
                 for i in range(n)]
        direct = render_gt_maps(ds.renderer, b["K"].double().numpy(), insts, frags, 160, 120, 4,
                                visib_fract=b["gt_visib"][:n].numpy())
        fg = direct.obj_label > 0
        assert fg.float().mean() > 0.05
        assert (direct.obj_label == b["obj_label"]).float().mean() > 0.99  # float32 poses may flip boundary cells
        same = (direct.frag_label == b["frag_label"]) & fg & (b["obj_label"] == direct.obj_label)
        assert same.sum() > 0.98 * fg.sum()
        assert torch.allclose(direct.frag_coords[same], b["frag_coords"][same], atol=1e-3)
        depth = ds.renderer.render(b["K"].double().numpy(), insts, 160, 120).depth_mm
        on = (depth > 0) & (b["depth_mm"].numpy() > 0)
        assert on.mean() > 0.05 and np.abs(depth[on] - b["depth_mm"].numpy()[on]).max() < 0.05
        assert torch.equal(b["gt_R"][n:], a["gt_R"][n:])  # padding untouched
    assert renders == [0, 1]  # one render serves both views
    win = SyntheticScenes(models, frags, views_per_scene=2, crop=(64, 48), crops_per_image=2, **kw)
    assert win.group == 4 and len({tuple(win[i]["gt_t"][0].tolist()) for i in range(4)}) == 2
    assert torch.equal(win[2]["gt_t"][0], -win[0]["gt_t"][0] * torch.tensor([1.0, 1.0, -1.0]))
    with pytest.raises(ValueError, match="views_per_scene"):
        SyntheticScenes(models, frags, views_per_scene=3, **kw)
    with pytest.raises(ValueError, match="views_per_scene"):
        EposDataModule(train_source="/data/bop/lmo", views_per_scene=2)


def test_training_order_keeps_windows_together_and_resumes_mid_epoch():
    from epos_lightning.data.datasets import TrainingOrder

    sampler = TrainingOrder(10, 3, seed=1)
    first, second = list(sampler), list(sampler)
    for order in (first, second):
        assert sorted(order) == list(range(10))
        starts = [k for k in order if k % 3 == 0]
        for k in starts:  # each group's indices follow each other
            i = order.index(k)
            assert order[i:i + min(3, 10 - k)] == list(range(k, min(k + 3, 10)))
    assert first != second  # a new order every epoch
    sampler.set_epoch(0)
    assert list(sampler) == first  # the order is the seed's and the epoch's
    sampler.start_at(1, 4)
    assert len(sampler) == 10 and list(sampler) == second[4:]  # the rest of epoch 1, then epoch 2 whole
    assert list(sampler) == TrainingOrder(10, 3, seed=1).order(2)
    assert sorted(TrainingOrder(7, seed=3)) == list(range(7))  # single samples: a permutation
    with pytest.raises(ValueError, match="skip"):
        sampler.start_at(0, 11)


def test_datamodule_train_crop(tmp_path):
    dm = EposDataModule(image_width=160, image_height=120, num_fragments=8, train_samples=4, val_samples=2,
                        batch_size=2, num_workers=0, fragment_cache_dir=str(tmp_path), train_crop=[64, 48],
                        crops_per_image=2)
    assert next(iter(dm.train_dataloader()))["image"].shape == (2, 3, 48, 64)
    assert next(iter(dm.val_dataloader()))["image"].shape == (2, 3, 120, 160)  # validation sees whole frames
    assert EposDataModule(image_width=160, image_height=120, train_crop=[64, 480]).train_crop == (64, 120)
    whole = EposDataModule(image_width=160, image_height=120, train_crop=[320, 240], crops_per_image=4)
    assert whole.train_crop is None and whole.crops_per_image == 1  # windows as large as the frame are the frame
    for bad in (dict(train_crop=[64, 46]), dict(train_crop=[0, 48]), dict(crops_per_image=2),
                dict(train_crop=[64, 48], train_source="/data/bop/lmo")):
        with pytest.raises(ValueError, match="train_crop|crops_per_image"):
            EposDataModule(image_width=160, image_height=120, **bad)
