"""The test behind the symmetry detection (:mod:`epos_lightning.objects.symmetry`): does a rotation about a point map
a mesh's surface onto itself (every transformed sample point within a tolerance of the surface, by exact
point-to-triangle distances to the faces of its nearest dense samples, and of the same colour where the mesh has
several), and the surface quantities it needs (the exact second moment of the surface, per-corner colours).

Written by hand (no library has this test); trimesh samples and measures point-to-triangle distances, scipy's
KD-tree finds the nearest samples.
"""

from __future__ import annotations

import numpy as np
import trimesh
from scipy.spatial import cKDTree

#: Largest fraction of test points whose colour may differ (points on a colour border).
_COLOUR_OUTLIERS = 0.01
#: Largest colour difference (max over R, G, B, in [0, 1]) counted as the same colour.
_COLOUR_TOL = 0.12


def corner_colors(mesh: trimesh.Trimesh) -> np.ndarray | None:
    """(F, 3, 3) colours in [0, 1] of the three corners of every face (from vertex, face or texture colours), or
    None when the mesh has a single colour or none."""
    visual = mesh.visual
    if visual.kind == "texture":
        visual = visual.to_color()
    if visual.kind == "face":
        fc = np.asarray(visual.face_colors)[:, :3].astype(np.float64)
        corners = np.repeat(fc[:, None, :], 3, axis=1)
    elif visual.kind == "vertex" and len(visual.vertex_colors) == len(mesh.vertices):
        corners = np.asarray(visual.vertex_colors)[:, :3].astype(np.float64)[mesh.faces]
    else:
        return None
    if len(np.unique(corners.reshape(-1, 3), axis=0)) <= 1:
        return None
    return corners / 255.0


def surface_moments(mesh: trimesh.Trimesh) -> tuple[np.ndarray, np.ndarray]:
    """Area centroid c (3,) and covariance (3, 3) of the surface about c, exact over the triangles (mm, mm^2).

    Per triangle with corners a, b, c and area A: the integral of x x^T is A / 12 (a a^T + b b^T + c c^T + s s^T),
    s = a + b + c.
    """
    tri = np.asarray(mesh.triangles, dtype=np.float64)
    area = np.asarray(mesh.area_faces, dtype=np.float64)
    total = area.sum()
    centroid = (area[:, None] * tri.mean(1)).sum(0) / total
    tri = tri - centroid
    s = tri.sum(1)
    second = np.einsum("f,fki,fkj->ij", area, tri, tri) + np.einsum("f,fi,fj->ij", area, s, s)
    return centroid, second / (12.0 * total)


class SurfaceTest:
    """Largest distance (and colour mismatch) of a rotated surface sample to the untransformed surface.

    The distance of a point to its nearest dense sample is an upper bound of its distance to the surface, and that
    bound minus the sampling gap g (the largest distance of a surface point to its nearest dense sample, measured
    on a fresh sample, doubled for safety) a lower bound. Points whose bounds do not decide the test get the exact
    point-to-triangle distance, over the triangles that can be that close (by centroid distance and triangle size).
    """

    def __init__(self, mesh: trimesh.Trimesh, centre: np.ndarray, vc: np.ndarray | None, num_test: int,
                 num_dense: int, seed: int):
        """``vc``: (F, 3, 3) corner colours in [0, 1], or None to ignore colour."""
        self.centre = centre
        self.tri = np.asarray(mesh.triangles, dtype=np.float64)
        dense, dense_face = trimesh.sample.sample_surface(mesh, num_dense, seed=seed)
        self.tree = cKDTree(dense)
        self.dense_colors = None if vc is None else _colour_at(self.tri, vc, dense, dense_face)
        pts, faces = trimesh.sample.sample_surface(mesh, num_test, seed=seed + 1)
        self.points = np.asarray(pts, dtype=np.float64) - centre
        self.colors = None if vc is None else _colour_at(self.tri, vc, pts, faces)
        probe, _ = trimesh.sample.sample_surface(mesh, num_dense // 2, seed=seed + 2)
        self.gap = 2.0 * float(self.tree.query(probe)[0].max())
        centroids = self.tri.mean(1)
        self.radius = np.linalg.norm(self.tri - centroids[:, None], axis=2).max(1)  # centroid-to-corner
        self.centroid_tree = cKDTree(centroids)

    def _exact(self, x: np.ndarray, tol: float) -> np.ndarray:
        """Exact distance (mm) of each point to the surface, or a value above ``tol`` when it is farther."""
        out = np.full(len(x), np.inf)
        reach = float(self.radius.max()) + tol
        for i, cand in enumerate(self.centroid_tree.query_ball_point(x, reach)):
            cand = np.asarray(cand, dtype=np.int64)
            if len(cand) == 0:
                continue
            cand = cand[np.linalg.norm(self.tri[cand].mean(1) - x[i], axis=1) <= self.radius[cand] + tol]
            if len(cand):
                cp = trimesh.triangles.closest_point(self.tri[cand], np.repeat(x[i:i + 1], len(cand), axis=0))
                out[i] = float(np.linalg.norm(cp - x[i], axis=1).min())
        return out

    def distances(self, R: np.ndarray, tol: float, count: int | None = None
                  ) -> tuple[np.ndarray, np.ndarray | None, bool]:
        """Per test point: an upper bound of the distance (mm) of its image under R to the surface (exact where
        the bound is above ``tol``), the colour difference to the best matching of the 4 nearest surface samples
        (one sample alone may lie across a colour border), and whether the test already failed on the lower bound
        (then the distances are only the bounds)."""
        p = self.points if count is None else self.points[:count]
        x = p @ R.T + self.centre
        dk, idx = self.tree.query(x, k=4)
        d = dk[:, 0]
        if bool((d - self.gap > tol).any()):
            return d, None, True
        unsure = d > tol
        if unsure.any():
            d = d.copy()
            d[unsure] = self._exact(x[unsure], tol)
        if self.colors is None:
            return d, None, False
        ref = self.colors if count is None else self.colors[:count]
        return d, np.abs(self.dense_colors[idx] - ref[:, None]).max(2).min(1), False

    def exact_max(self, R: np.ndarray, count: int = 256) -> float:
        """Largest exact distance (mm) to the surface of the images of the first ``count`` test points."""
        x = self.points[:count] @ R.T + self.centre
        return float(self._exact(x, float(self.tree.query(x)[0].max())).max())

    def mean_nearest(self, R: np.ndarray, count: int) -> float:
        """Mean distance to the nearest dense sample: a smooth, cheap score for refining an axis."""
        x = self.points[:count] @ R.T + self.centre
        return float(self.tree.query(x, k=1)[0].mean())

    def passes(self, R: np.ndarray, tol: float) -> tuple[bool, float]:
        """Whether R is a symmetry (distance below ``tol`` everywhere, colours kept); and the largest distance."""
        worst = 0.0
        for count in (128, None):  # reject most candidates on a few points
            dist, cdiff, failed = self.distances(R, tol, count)
            worst = float(dist.max())
            if failed or worst > tol:
                return False, worst
            # The colour test is a share of outliers, decided on the whole sample only: on the first 128 points
            # two border points would already be 1.6 % (a coloured surface of revolution failed at random angles).
            if count is None and cdiff is not None and float((cdiff > _COLOUR_TOL).mean()) > _COLOUR_OUTLIERS:
                return False, worst
        return True, worst


def _colour_at(tri: np.ndarray, corner_colors: np.ndarray, points: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Colours (P, 3) of surface points, interpolated barycentrically from the corners of their faces."""
    bary = trimesh.triangles.points_to_barycentric(tri[faces], points)
    return np.einsum("pk,pkc->pc", np.clip(bary, 0.0, 1.0), corner_colors[faces])
