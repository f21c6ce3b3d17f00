"""Photo backgrounds behind synthetic scenes: the photo shows exactly where no object is (checked against a render of
the returned poses), a full-size crop is the photo itself (or its mirror), crops follow the seed, and a folder
without readable images is refused by name."""

import numpy as np
import pytest
import torch
from PIL import Image

from epos_lightning.data.datamodule import EposDataModule
from epos_lightning.data.datasets import SyntheticScenes
from epos_lightning.data.scenes import PhotoBackgrounds
from epos_lightning.objects import furthest_point_fragments
from epos_lightning.objects.procedural import procedural_objects
from epos_lightning.render import Instance

COLOUR = (13, 201, 77)


def _photo(path, array):
    Image.fromarray(np.asarray(array, dtype=np.uint8)).save(path)


@pytest.mark.render
def test_the_photo_shows_where_there_is_no_object(tmp_path):
    _photo(tmp_path / "wall.png", np.broadcast_to(np.array(COLOUR, dtype=np.uint8), (90, 200, 3)))
    models = procedural_objects(["lbracket", "cylinder"])
    frags = [furthest_point_fragments(m.vertices, 4) for m in models]
    ds = SyntheticScenes(models, frags, num_samples=2, width=96, height=72, objects_per_image=(1, 2),
                         distance_mm=(250, 400), seed=5, backgrounds=PhotoBackgrounds(tmp_path))
    s = ds[0]
    n = int(s["gt_valid"].sum())
    insts = [Instance(int(s["gt_obj"][k]), s["gt_R"][k].double().numpy(), s["gt_t"][k].double().numpy())
             for k in range(n)]
    out = ds.renderer.render(s["K"].double().numpy(), insts, 96, 72)
    background = out.instance < 0
    assert background.any() and (~background).any()
    rgb = (s["image"] * 255).round().to(torch.uint8).permute(1, 2, 0).numpy()
    is_photo = (rgb == np.array(COLOUR)).all(-1)
    # float32 poses may move a silhouette pixel; everything else must agree exactly
    assert (is_photo == background).mean() > 0.995
    again = SyntheticScenes(models, frags, num_samples=2, width=96, height=72, objects_per_image=(1, 2),
                            distance_mm=(250, 400), seed=5, backgrounds=PhotoBackgrounds(tmp_path))[0]
    assert torch.equal(again["image"], s["image"])


def test_crops_are_of_the_photo_and_follow_the_seed(tmp_path):
    rng = np.random.default_rng(0)
    photo = rng.integers(0, 256, size=(48, 64, 3), dtype=np.uint8)
    _photo(tmp_path / "a.png", photo)
    full = PhotoBackgrounds(tmp_path, min_crop=1.0)
    for seed in range(4):  # same aspect ratio and size: the crop is the photo, mirrored or not
        bg = full(np.random.default_rng(seed), 48, 64)
        assert np.array_equal(bg, photo) or np.array_equal(bg, photo[:, ::-1])
    # A horizontal ramp: every crop keeps the ramp (monotonic along x, constant along y).
    ramp = np.broadcast_to(np.linspace(0, 255, 400).round().astype(np.uint8)[None, :, None], (300, 400, 3))
    _photo(tmp_path / "a.png", ramp)
    bgs = PhotoBackgrounds(tmp_path)
    crops = [bgs(np.random.default_rng(seed), 30, 40) for seed in range(6)]
    for c in crops:
        row = c[15, :, 0].astype(int)
        assert (np.diff(row) >= 0).all() or (np.diff(row) <= 0).all()
        assert (c[:, :, 0] == c[:1, :, 0]).all()
    assert np.array_equal(bgs(np.random.default_rng(3), 30, 40), crops[3])
    assert len({c.tobytes() for c in crops}) > 1


def test_a_folder_without_readable_images_is_refused(tmp_path):
    (tmp_path / "notes.txt").write_text("no photos here")
    (tmp_path / "broken.jpg").write_bytes(b"not a jpeg")
    with pytest.raises(ValueError, match=f"{tmp_path}: no readable background images \\(1 unreadable"):
        PhotoBackgrounds(tmp_path)
    with pytest.raises(FileNotFoundError, match="missing: backgrounds folder not found"):
        PhotoBackgrounds(tmp_path / "missing")
    with pytest.raises(ValueError, match="no readable background images"):
        EposDataModule(objects="procedural", backgrounds_dir=str(tmp_path))
    _photo(tmp_path / "ok.png", np.zeros((8, 8, 3)))
    with pytest.warns(UserWarning, match="skipping 1 unreadable image"):
        assert len(PhotoBackgrounds(tmp_path)) == 1
