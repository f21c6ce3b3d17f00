"""Random scenes: object poses in front of the camera, lighting and backgrounds.

Shared by the on-the-fly training data (:mod:`epos_lightning.data.datasets`) and the BOP dataset writer
(:mod:`epos_lightning.data.synthesize`). Everything is drawn from a numpy ``Generator`` so a scene is a pure
function of its seed. The default backgrounds are procedural (no photo sets are available offline): a colour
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


def sample_instances(rng: np.random.Generator, num_objects: int, K: np.ndarray, width: int, height: int,
                     num_instances: int, distance_mm: tuple[float, float] = (400.0, 1200.0),
                     margin: float = 0.05, repeat_objects: bool = False) -> list[Instance]:
    """Random instances whose origins project inside the image (with a relative ``margin``) at depths drawn from
    ``distance_mm``; objects are distinct unless ``repeat_objects`` (or more instances than objects are asked)."""
    if num_objects < 1:
        raise ValueError("num_objects: need at least one object")
    if not 0 < distance_mm[0] <= distance_mm[1]:
        raise ValueError(f"distance_mm: need 0 < min <= max, got {distance_mm}")
    replace = repeat_objects or num_instances > num_objects
    objs = rng.choice(num_objects, size=num_instances, replace=replace)
    Kinv = np.linalg.inv(np.asarray(K, dtype=np.float64))
    out = []
    for obj in objs:
        z = rng.uniform(*distance_mm)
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
