"""Random PnP problems shared by the geometry and fitting tests (numpy, float64, independent of the code under
test)."""

from __future__ import annotations

import numpy as np

from epos_lightning.geometry.rotations import random_rotation

K_VGA = np.array([[572.4, 0.0, 320.0], [0.0, 573.6, 240.0], [0.0, 0.0, 1.0]])


def random_pose(rng: np.random.Generator, depth: float = 700.0):
    R = random_rotation(rng)
    t = np.array([rng.normal() * 40, rng.normal() * 40, depth + rng.normal() * 100])
    return R, t


def project(R: np.ndarray, t: np.ndarray, X: np.ndarray, K: np.ndarray = K_VGA) -> np.ndarray:
    Xc = X @ R.T + t
    return Xc[:, :2] / Xc[:, 2:] * [K[0, 0], K[1, 1]] + K[:2, 2]
