"""Surface fragments (paper Sec. 3.1): furthest point sampling of fragment centres and fragment sizes.

As the authors' code settles it: FPS over the mesh *vertices* with Euclidean distance, starting from the model
origin, which is then dropped; ties go to the first vertex; the size h of a fragment is the longest side of the
axis-aligned box of the vertices nearest to its centre, at least 5 mm; n = 1 is one fragment centred at the origin.
Vectorised in torch (no library has FPS on meshes with this start rule); results are cached on disk per
(vertex array, n), so editing the mesh invalidates the cache.
"""

from __future__ import annotations

import hashlib
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from epos_lightning.utils import atomic_path, check_shape

#: Smallest fragment size (mm), as in the authors' code.
MIN_FRAGMENT_SIZE_MM = 5.0
_CACHE_VERSION = 1


@dataclass
class Fragments:
    """Fragment centres g (n, 3) mm and sizes h (n,) mm of one object."""

    centers: torch.Tensor
    sizes: torch.Tensor

    @property
    def num_fragments(self) -> int:
        return int(self.centers.shape[0])


def nearest_fragment(points: torch.Tensor, centers: torch.Tensor, chunk: int = 65536) -> torch.Tensor:
    """Index of the nearest fragment centre of each point (Euclidean, ties to the lowest index).

    Shape:
        - points: (P, 3), centers: (n, 3) -> (P,) int64
    """
    check_shape(points, "points", "P 3")
    check_shape(centers, "centers", "n 3")
    centers = centers.to(points)
    out = torch.empty(points.shape[0], dtype=torch.int64, device=points.device)
    c2 = (centers * centers).sum(-1)
    for i in range(0, points.shape[0], chunk):
        p = points[i:i + chunk]
        # Squared distances via the expansion are fast but can reorder near-ties; recompute exactly on the
        # two best candidates to keep the first-index tie rule of argmin over exact distances.
        d2 = c2[None, :] - 2.0 * p @ centers.T
        if centers.shape[0] > 1:
            cand = d2.topk(2, dim=1, largest=False).indices
            exact = ((p[:, None, :] - centers[cand]) ** 2).sum(-1)
            pick = torch.where(exact[:, 1] < exact[:, 0], 1, 0)
            pick = torch.where((exact[:, 1] == exact[:, 0]) & (cand[:, 1] < cand[:, 0]), 1, pick)
            out[i:i + chunk] = cand.gather(1, pick[:, None])[:, 0]
        else:
            out[i:i + chunk] = 0
    return out


def furthest_point_fragments(vertices: torch.Tensor | np.ndarray, num_fragments: int) -> Fragments:
    """Fragment an object by furthest point sampling over its vertices (see the module docstring).

    Shape:
        - vertices: (V, 3) mm -> Fragments(centers (n, 3), sizes (n,)), float32
    """
    v = torch.as_tensor(np.asarray(vertices), dtype=torch.float64)
    check_shape(v, "vertices", "V 3")
    if not isinstance(num_fragments, int) or num_fragments < 1:
        raise ValueError(f"num_fragments: expected a positive integer, got {num_fragments!r}")
    if v.shape[0] < num_fragments:
        raise ValueError(f"num_fragments: the mesh has only {v.shape[0]} vertices, fewer than {num_fragments}")
    if num_fragments == 1:
        centers = torch.zeros(1, 3, dtype=torch.float64)
    else:
        min_d2 = (v * v).sum(-1)  # distance to the starting point, the model origin
        idx = torch.empty(num_fragments, dtype=torch.int64)
        for k in range(num_fragments):
            i = int(torch.argmax(min_d2))  # first maximal index on ties
            idx[k] = i
            min_d2 = torch.minimum(min_d2, ((v - v[i]) ** 2).sum(-1))
        centers = v[idx]
    label = nearest_fragment(v, centers)
    n = num_fragments
    big = torch.finfo(torch.float64).max
    lo = torch.full((n, 3), big, dtype=torch.float64).scatter_reduce(0, label[:, None].expand(-1, 3), v, "amin")
    hi = torch.full((n, 3), -big, dtype=torch.float64).scatter_reduce(0, label[:, None].expand(-1, 3), v, "amax")
    extent = (hi - lo).amax(-1)
    extent = torch.where(torch.bincount(label, minlength=n) > 0, extent, torch.zeros_like(extent))
    sizes = extent.clamp_min(MIN_FRAGMENT_SIZE_MM)
    return Fragments(centers=centers.float(), sizes=sizes.float())


def vertices_digest(vertices: np.ndarray) -> str:
    """SHA-1 of the float32 vertex array: the cache key that changes whenever the mesh geometry does."""
    arr = np.ascontiguousarray(np.asarray(vertices, dtype=np.float32))
    return hashlib.sha1(arr.tobytes() + str(arr.shape).encode()).hexdigest()


def default_cache_dir() -> Path:
    """``$EPOS_CACHE_DIR/fragments`` or ``~/.cache/epos_lightning/fragments``."""
    root = os.environ.get("EPOS_CACHE_DIR") or Path.home() / ".cache" / "epos_lightning"
    return Path(root) / "fragments"


def load_or_compute_fragments(vertices: np.ndarray, num_fragments: int,
                              cache_dir: str | Path | None = None) -> Fragments:
    """Fragments of a mesh, read from the on-disk cache when the same vertices and n were fragmented before.

    The cache file is named by the vertex digest and n, and stores the digest again; a file whose content does
    not match (edited or corrupt) is recomputed and overwritten atomically.
    """
    cache_dir = Path(cache_dir) if cache_dir is not None else default_cache_dir()
    digest = vertices_digest(vertices)
    path = cache_dir / f"{digest[:20]}_n{num_fragments}_v{_CACHE_VERSION}.npz"
    if path.is_file():
        try:
            with np.load(path) as z:
                if str(z["digest"]) == digest and int(z["num_fragments"]) == num_fragments:
                    return Fragments(torch.from_numpy(z["centers"]), torch.from_numpy(z["sizes"]))
        except Exception:
            pass  # unreadable cache: recompute below
    frags = furthest_point_fragments(vertices, num_fragments)
    try:
        with atomic_path(path) as tmp:
            with open(tmp, "wb") as f:
                np.savez(f, centers=frags.centers.numpy(), sizes=frags.sizes.numpy(), digest=np.array(digest),
                         num_fragments=np.array(num_fragments))
    except OSError:
        pass  # a read-only cache location only costs recomputation
    return frags
