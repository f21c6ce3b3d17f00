"""Random scenes: object poses in front of the camera, lighting and backgrounds.

Shared by the on-the-fly training data (:mod:`epos_lightning.data.datasets`) and the BOP dataset writer
(:mod:`epos_lightning.data.synthesize`). Everything is drawn from a numpy ``Generator`` so a scene is a pure
function of its seed. Unless camera distances are given, each instance's distance follows from its object's
diameter and the camera: it is drawn so that the diameter spans a chosen share of the image's shorter side
(:func:`distance_range`), so objects of any size appear at the sizes a network of fixed receptive field sees.
The default backgrounds are procedural (no photo sets are available offline): a colour
gradient, low-frequency colour noise, random rectangles and disks, and fine grain, blended at random strengths.
:class:`PhotoBackgrounds` uses a folder of the user's own photos instead: a random crop of a random photo (the
output's aspect ratio, 40-100 % of the largest such crop, randomly mirrored), resized with antialiasing.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from epos_lightning.geometry.rotations import random_rotation
from epos_lightning.render.renderer import Instance, Lighting


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v)


#: The default apparent size of a synthetic instance: its object's diameter over the image's shorter side.
OBJECT_SIZE = (0.2, 0.5)


def check_placement(distance_mm: tuple[float, float] | None, object_size: tuple[float, float],
                    prefix: str = "") -> None:
    """Raise ValueError unless ``distance_mm`` is None or finite 0 < min <= max, and ``object_size`` is
    0 < min <= max (shares of the image's shorter side); ``prefix`` goes before the argument names."""
    if distance_mm is not None and not (len(distance_mm) == 2 and 0 < distance_mm[0] <= distance_mm[1] < np.inf):
        raise ValueError(f"{prefix}distance_mm: need None or [min, max] with 0 < min <= max (mm), got {distance_mm}")
    if not (len(object_size) == 2 and 0 < object_size[0] <= object_size[1] < np.inf):
        raise ValueError(f"{prefix}object_size: need [min, max] with 0 < min <= max (diameter over the shorter "
                         f"image side), got {object_size}")


def distance_range(diameter_mm: float, K: np.ndarray, width: int, height: int,
                   object_size: tuple[float, float] = OBJECT_SIZE) -> tuple[float, float]:
    """The camera distances (mm) at which an object of ``diameter_mm`` spans ``object_size[1]`` (nearest) to
    ``object_size[0]`` (farthest) of the image's shorter side, with the focal length along that side."""
    check_placement(None, object_size)
    if not 0 < diameter_mm < np.inf:
        raise ValueError(f"diameter_mm: expected a positive finite diameter, got {diameter_mm!r}")
    f = float(K[1, 1] if height <= width else K[0, 0])
    side = float(min(width, height))
    return f * diameter_mm / (object_size[1] * side), f * diameter_mm / (object_size[0] * side)


def sample_instances(rng: np.random.Generator, num_objects: int, K: np.ndarray, width: int, height: int,
                     num_instances: int, distance_mm: tuple[float, float] | None = (400.0, 1200.0),
                     margin: float = 0.05, repeat_objects: bool = False, diameters: list[float] | None = None,
                     object_size: tuple[float, float] = OBJECT_SIZE) -> list[Instance]:
    """Random instances whose origins project inside the image (with a relative ``margin``) at depths drawn
    uniformly from ``distance_mm``, or, when that is None, from each object's :func:`distance_range` (its
    ``diameters`` and ``object_size``); objects are distinct unless ``repeat_objects`` (or more instances than
    objects are asked)."""
    if num_objects < 1:
        raise ValueError("num_objects: need at least one object")
    check_placement(distance_mm, object_size)
    if distance_mm is None:
        if diameters is None or len(diameters) != num_objects:
            raise ValueError(f"diameters: need one per object ({num_objects}) when distance_mm is None, got "
                             f"{None if diameters is None else len(diameters)}")
        ranges = [distance_range(d, K, width, height, object_size) for d in diameters]
    else:
        ranges = [tuple(distance_mm)] * num_objects
    replace = repeat_objects or num_instances > num_objects
    objs = rng.choice(num_objects, size=num_instances, replace=replace)
    Kinv = np.linalg.inv(np.asarray(K, dtype=np.float64))
    out = []
    for obj in objs:
        z = rng.uniform(*ranges[obj])
        u = rng.uniform(margin * width, (1 - margin) * width)
        v = rng.uniform(margin * height, (1 - margin) * height)
        t = z * (Kinv @ np.array([u, v, 1.0]))
        out.append(Instance(int(obj), random_rotation(rng), t))
    return out


def random_lighting(rng: np.random.Generator) -> Lighting:
    """A directional light from the camera's hemisphere, random intensity, ambient level and tint."""
    d = _unit(rng.normal(size=3))
    d[2] = abs(d[2]) + 0.2  # light from the camera side
    tint = 1.0 - 0.25 * rng.random(3)
    return Lighting(direction=tuple(d), intensity=float(rng.uniform(1.5, 5.0)), ambient=float(rng.uniform(0.15, 0.6)),
                    color=tuple(tint / tint.max()))


def procedural_background(rng: np.random.Generator, height: int, width: int) -> np.ndarray:
    """A random (H, W, 3) uint8 background: gradient + smooth colour noise + shapes, built at half resolution and
    upsampled, plus full-resolution grain."""
    gen = torch.Generator().manual_seed(int(rng.integers(2**62)))
    h, w = max(2, height // 2), max(2, width // 2)
    yy = torch.linspace(0, 1, h)[:, None].expand(h, w)
    xx = torch.linspace(0, 1, w)[None, :].expand(h, w)
    c0, c1 = torch.rand(3, generator=gen), torch.rand(3, generator=gen)
    a = float(rng.uniform(0, 2 * np.pi))
    ramp = np.cos(a) * xx + np.sin(a) * yy
    ramp = (ramp - ramp.min()) / (ramp.max() - ramp.min() + 1e-9)
    img = c0[:, None, None] * (1 - ramp) + c1[:, None, None] * ramp
    for cells in (4, 16):
        noise = torch.rand(1, 3, cells, max(2, cells * w // h), generator=gen)
        noise = F.interpolate(noise, size=(h, w), mode="bilinear", align_corners=False)[0]
        img = img + float(rng.uniform(0.1, 0.5)) * (noise - 0.5)
    py, px = yy * (h - 1), xx * (w - 1)
    for _ in range(int(rng.integers(0, 12))):
        col = torch.rand(3, 1, 1, generator=gen)
        cy, cx = rng.uniform(0, h), rng.uniform(0, w)
        ry, rx = rng.uniform(0.02, 0.3) * h, rng.uniform(0.02, 0.3) * w
        if rng.random() < 0.5:
            m = ((py - cy).abs() < ry) & ((px - cx).abs() < rx)
        else:
            m = ((py - cy) / ry) ** 2 + ((px - cx) / rx) ** 2 < 1
        img = torch.where(m, 0.3 * img + 0.7 * col, img)
    img = F.interpolate(img[None], size=(height, width), mode="bilinear", align_corners=False)[0]
    img = img + float(rng.uniform(0.0, 0.08)) * torch.randn(3, height, width, generator=gen)
    return (img.clamp(0, 1).permute(1, 2, 0) * 255).round().to(torch.uint8).numpy()


#: File types :class:`PhotoBackgrounds` reads.
PHOTO_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".webp")


class PhotoBackgrounds:
    """Backgrounds cut from a folder of photos (not recursive); picklable, so DataLoader workers can use it.

    Files whose header Pillow cannot read are skipped with a warning at construction.

    Raises:
        FileNotFoundError / ValueError: naming the folder, when it is missing or has no readable image.
    """

    def __init__(self, folder: str | Path, min_crop: float = 0.4):
        import warnings

        from PIL import Image

        self.folder = Path(folder)
        if not self.folder.is_dir():
            raise FileNotFoundError(f"{self.folder}: backgrounds folder not found")
        if not 0.0 < min_crop <= 1.0:
            raise ValueError(f"min_crop: expected a fraction in (0, 1], got {min_crop}")
        self.min_crop = float(min_crop)
        candidates = sorted(p for p in self.folder.iterdir() if p.is_file() and p.suffix.lower() in PHOTO_SUFFIXES)
        self.files, bad = [], []
        for p in candidates:
            try:
                with Image.open(p) as im:  # reads the header only
                    ok = im.width >= 2 and im.height >= 2
            except Exception:
                ok = False
            (self.files if ok else bad).append(p)
        if not self.files:
            found = f"{len(candidates)} unreadable image file(s)" if candidates else "no image files"
            raise ValueError(f"{self.folder}: no readable background images ({found}; expected "
                             f"{', '.join(PHOTO_SUFFIXES)})")
        if bad:
            warnings.warn(f"{self.folder}: skipping {len(bad)} unreadable image(s), e.g. {bad[0].name}",
                          stacklevel=2)

    def __len__(self) -> int:
        return len(self.files)

    def __call__(self, rng: np.random.Generator, height: int, width: int) -> np.ndarray:
        """A random (H, W, 3) uint8 background."""
        from PIL import Image

        path = self.files[int(rng.integers(len(self.files)))]
        try:
            with Image.open(path) as im:
                photo = np.array(im.convert("RGB"))
        except Exception as e:
            raise ValueError(f"{path}: cannot read the background image ({type(e).__name__}: {e})") from e
        h0, w0 = photo.shape[:2]
        # The largest crop with the output's aspect ratio, scaled down at random.
        ch, cw = (h0, h0 * width / height) if h0 * width / height <= w0 else (w0 * height / width, w0)
        s = rng.uniform(self.min_crop, 1.0)
        ch, cw = max(1, int(round(ch * s))), max(1, int(round(cw * s)))
        y0 = int(rng.integers(0, h0 - ch + 1))
        x0 = int(rng.integers(0, w0 - cw + 1))
        crop = torch.from_numpy(np.ascontiguousarray(photo[y0:y0 + ch, x0:x0 + cw])).permute(2, 0, 1)[None].float()
        out = F.interpolate(crop, size=(height, width), mode="bilinear", antialias=True, align_corners=False)[0]
        if rng.random() < 0.5:
            out = out.flip(-1)
        return out.round().clamp(0, 255).to(torch.uint8).permute(1, 2, 0).numpy()
