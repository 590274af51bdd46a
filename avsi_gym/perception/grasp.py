"""The paper's grasp plan: a rim point equidistant from the two fixed points,
a gripper frame from the circle, and a pre-grasp 5 mm along the normal."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from avsi_gym.perception.circle import Circle

PRE_GRASP_DISTANCE = 5e-3
"""The paper's 5 mm stand-off along the circle normal before approaching the rim."""


@dataclass(frozen=True)
class GraspPlan:
    grasp_point: np.ndarray  # g, world frame
    R_world_grasp: np.ndarray  # z = c_n, x = unit(g - c_p), y = z x x
    pre_grasp_point: np.ndarray  # g + 5 mm * c_n


def plan_grasp(circle: Circle, fixed_points: np.ndarray) -> GraspPlan:
    """Grasp the middle of the long arc between the two fixed (held) points.

    Both points of the circle equidistant from the fixed points lie on the line
    through the centre and the fixed points' midpoint; the one opposite that
    midpoint is on the long (240 deg) arc, where pulling opens the rim.
    """
    fixed_points = np.asarray(fixed_points, dtype=float)
    if fixed_points.shape != (2, 3):
        raise ValueError(f"fixed_points must be (2, 3), got {fixed_points.shape}")
    midpoint = fixed_points.mean(axis=0)
    g = circle.point_at(circle.centre - midpoint)
    z = circle.normal
    x = (g - circle.centre) / np.linalg.norm(g - circle.centre)
    y = np.cross(z, x)
    return GraspPlan(g, np.stack([x, y, z], axis=1), g + PRE_GRASP_DISTANCE * z)
