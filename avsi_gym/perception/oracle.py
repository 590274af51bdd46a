"""Oracle perception: the true rim, seen through the documented depth noise.

The learned pipeline (segmentation, deprojection, RANSAC) replaces this in a
later release; the oracle keeps the part of its error that comes from the
camera: every rim point the camera would see is displaced along its viewing
ray by structured-light depth noise, then a circle is fitted to the points.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from avsi_gym.perception.circle import Circle, fit_circle_lsq
from avsi_gym.perception.grasp import GraspPlan, plan_grasp
from avsi_gym.scene.spec import NoiseSpec

POINTS_PER_SEGMENT = 4
"""Rim points per mesh segment: a segmentation mask yields many pixels per mm."""


@dataclass(frozen=True)
class RimEstimate:
    """What the rim state estimation yields, all in the world frame."""

    found: bool
    circle: Circle
    grasp: GraspPlan
    fixed_points: np.ndarray  # (2, 3)


def depth_sigma(noise: NoiseSpec, range_m: np.ndarray) -> np.ndarray:
    """Per-point depth noise, growing with the square of the range."""
    return noise.depth_sigma * noise.depth_sigma_range_coeff * (range_m / 0.5) ** 2


def observe_points(points: np.ndarray, p_world_cam: np.ndarray, noise: NoiseSpec, rng: np.random.Generator) -> np.ndarray:
    """World points as the camera measures them: each moved along its ray by depth noise."""
    points = np.asarray(points, dtype=float)
    if not noise.enabled:
        return points
    rays = points - p_world_cam
    ranges = np.linalg.norm(rays, axis=1)
    offsets = rng.normal(size=len(points)) * depth_sigma(noise, ranges)
    return points + rays / ranges[:, None] * offsets[:, None]


class OraclePerception:
    """Circle fit to the true rim, every point perturbed along its camera ray."""

    def __init__(self, noise: NoiseSpec, p_world_cam: np.ndarray) -> None:
        self.noise = noise
        self.p_world_cam = np.asarray(p_world_cam, dtype=float)

    def _observe(self, points: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        return observe_points(points, self.p_world_cam, self.noise, rng)

    def estimate(self, rim_ring: np.ndarray, holder_points: np.ndarray, rng: np.random.Generator) -> RimEstimate:
        """Estimate the rim from the rim ring's vertices (closed loop, (n, 3))."""
        nxt = np.roll(rim_ring, -1, axis=0)
        s = (np.arange(POINTS_PER_SEGMENT) / POINTS_PER_SEGMENT)[None, :, None]
        dense = (rim_ring[:, None, :] * (1 - s) + nxt[:, None, :] * s).reshape(-1, 3)
        circle = fit_circle_lsq(self._observe(dense, rng), toward=self.p_world_cam)
        fixed = self._observe(np.asarray(holder_points, dtype=float), rng)
        return RimEstimate(True, circle, plan_grasp(circle, fixed), fixed)
