"""Furthest point sampling fragments: an independent numpy FPS as the oracle, the size rule, n = 1, the cache."""


import numpy as np
import pytest
import torch
import trimesh

from epos_lightning.objects import furthest_point_fragments, load_or_compute_fragments, nearest_fragment
from epos_lightning.objects.fragments import MIN_FRAGMENT_SIZE_MM


def _reference_fps(v: np.ndarray, n: int) -> np.ndarray:
    chosen = [np.zeros(3)]
    for _ in range(n):
        d = np.min([np.linalg.norm(v - c, axis=1) for c in chosen], axis=0)
        chosen.append(v[int(np.argmax(d))])
    return np.array(chosen[1:])


def test_fps_matches_reference():
    rng = np.random.default_rng(1)
    v = rng.normal(size=(3000, 3)) * [50, 30, 10]
    frags = furthest_point_fragments(v, 24)
    np.testing.assert_allclose(frags.centers.numpy(), _reference_fps(v, 24), rtol=0, atol=1e-4)


def test_sizes_are_longest_bbox_side_of_voronoi_cells():
    rng = np.random.default_rng(2)
    v = rng.uniform(-40, 40, size=(2000, 3))
    frags = furthest_point_fragments(v, 16)
    c = frags.centers.numpy().astype(np.float64)
    label = np.argmin(((v[:, None] - c[None]) ** 2).sum(-1), axis=1)
    for j in range(16):
        cell = v[label == j]
        expect = max((cell.max(0) - cell.min(0)).max(), MIN_FRAGMENT_SIZE_MM)
        assert abs(frags.sizes[j].item() - expect) < 1e-3


def test_single_fragment_is_the_origin():
    box = trimesh.creation.box(extents=(100, 40, 2))
    frags = furthest_point_fragments(box.vertices, 1)
    assert frags.centers.tolist() == [[0.0, 0.0, 0.0]]
    assert frags.sizes.tolist() == [100.0]


def test_tiny_fragments_get_minimum_size():
    v = np.array([[0, 0, 1.0], [0, 0, -1.0], [0, 1.0, 0], [50.0, 0, 0]])
    frags = furthest_point_fragments(v, 4)
    assert (frags.sizes == MIN_FRAGMENT_SIZE_MM).all()


def test_bad_arguments():
    with pytest.raises(ValueError, match="only 8 vertices"):
        furthest_point_fragments(trimesh.creation.box().vertices, 64)
    with pytest.raises(ValueError, match="num_fragments"):
        furthest_point_fragments(trimesh.creation.box().vertices, 0)
    with pytest.raises(ValueError, match="vertices"):
        furthest_point_fragments(np.zeros((10, 2)), 2)


def test_nearest_fragment_ties_and_oracle():
    centers = torch.tensor([[0.0, 0, 0], [2.0, 0, 0], [0, 5.0, 0]])
    pts = torch.tensor([[1.0, 0, 0], [1.9, 0, 0], [0, 4.0, 0]])
    assert nearest_fragment(pts, centers).tolist() == [0, 1, 2]  # the tie goes to the first centre
    rng = np.random.default_rng(3)
    p = torch.tensor(rng.normal(size=(5000, 3)) * 40, dtype=torch.float32)
    c = torch.tensor(rng.normal(size=(64, 3)) * 40, dtype=torch.float32)
    ref = torch.cdist(p.double(), c.double()).argmin(1)
    assert (nearest_fragment(p, c) == ref).float().mean() > 0.9995


def test_64_fragments_of_100k_vertices_are_furthest_point_samples():
    """The greedy furthest-point property on a large mesh: no two centres are closer than the covering radius
    (the largest distance of a vertex to its nearest centre). Its speed is bench_data.py's business."""
    v = trimesh.creation.icosphere(subdivisions=7, radius=80).vertices[:100_000]
    frags = furthest_point_fragments(v, 64)
    assert frags.num_fragments == 64
    c = frags.centers.double()
    covering = torch.cdist(torch.as_tensor(v, dtype=torch.float64), c).min(1).values.max()
    pairwise = torch.cdist(c, c) + torch.eye(64, dtype=torch.float64) * 1e9
    assert pairwise.min() >= covering - 1e-6


def test_cache_hit_and_invalidation(tmp_path):
    v = trimesh.creation.icosphere(subdivisions=3, radius=30).vertices
    a = load_or_compute_fragments(v, 16, cache_dir=tmp_path)
    files = list(tmp_path.iterdir())
    assert len(files) == 1
    b = load_or_compute_fragments(v, 16, cache_dir=tmp_path)
    torch.testing.assert_close(a.centers, b.centers)
    moved = v + [5.0, 0, 0]
    c = load_or_compute_fragments(moved, 16, cache_dir=tmp_path)
    assert len(list(tmp_path.iterdir())) == 2
    assert not torch.allclose(a.centers, c.centers)
    files[0].write_bytes(b"corrupt")
    d = load_or_compute_fragments(v, 16, cache_dir=tmp_path)
    torch.testing.assert_close(a.centers, d.centers)
