"""A circle in 3D: centre ``c_p``, unit normal ``c_n``, radius ``r`` (the paper's rim state)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Circle:
    centre: np.ndarray  # (3,), metres, world frame
    normal: np.ndarray  # (3,), unit
    radius: float  # metres

    def point_at(self, direction: np.ndarray) -> np.ndarray:
        """The point of the circle in the (in-plane part of the) given direction."""
        d = direction - (direction @ self.normal) * self.normal
        return self.centre + self.radius * d / np.linalg.norm(d)


def fit_circle_lsq(points: np.ndarray, toward: np.ndarray | None = None) -> Circle:
    """Least-squares circle through 3D points: plane by SVD, then an algebraic
    (Kasa) circle fit in that plane. ``toward`` orients the normal (e.g. the camera).
    """
    points = np.asarray(points, dtype=float)
    if points.ndim != 2 or points.shape[1] != 3 or len(points) < 3:
        raise ValueError(f"need an (N>=3, 3) array of points, got shape {points.shape}")
    mean = points.mean(axis=0)
    _, _, vt = np.linalg.svd(points - mean, full_matrices=False)
    e1, e2, normal = vt[0], vt[1], vt[2]
    if toward is not None and (np.asarray(toward) - mean) @ normal < 0:
        normal, e2 = -normal, -e2
    uv = np.stack([(points - mean) @ e1, (points - mean) @ e2], axis=1)
    # x^2 + y^2 = 2 a x + 2 b y + k  is linear in (a, b, k).
    A = np.column_stack([2 * uv, np.ones(len(uv))])
    (a, b, k), *_ = np.linalg.lstsq(A, (uv**2).sum(axis=1), rcond=None)
    radius = float(np.sqrt(max(k + a * a + b * b, 0.0)))
    return Circle(mean + a * e1 + b * e2, normal, radius)
