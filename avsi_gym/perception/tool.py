"""Where the tools are, as the camera sees them: the arms' calibration errors, measured.

The paper trusts PSM2's kinematics for where the shunt is. A cable-driven arm is off by
about a millimetre even after calibration (``NoiseSpec.calibration_sigma``), and in this
simulator that error is behind most of the failures that remain at 14 mm (README,
"Residual RL"). This module measures it the way a vision-guided robot would, by
render-and-compare: the camera's depth points of the shunt are compared with the points
the same camera would see of the shunt's model placed where PSM2 reports it, and the
model is moved until the two clouds' centroids agree. PSM1's error is measured the same way by
its jaw (fingers and wrist block), in the camera's view at the episode's start, before it grasps.
Everything is in the world frame.

The tools' pixels come from the renderer's segmentation: on a real robot a shunt and jaw detector
(trained as the paper's rim network was) would give them, and clear PVC gives a structured-
light camera far worse depth than this simulator's independent per-pixel noise. So the
estimate here is close to exact; treat any gain built on it as an upper bound of what a
real tool tracker would give.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import mujoco
import numpy as np

from avsi_gym.camera import camera_extrinsics, camera_intrinsics, depth_and_segmentation
from avsi_gym.perception.deproject import cam_to_world, deproject

TOOL_CAMERA = "tool_cam"
"""The crop of the paper's camera around the shunt at PSM2's start (``scene.builder.crop_camera_pose``)."""
JAW_CAMERA = "jaw_cam"
"""The crop of the paper's camera around PSM1's jaw at its start."""
MIN_SHUNT_POINTS = 200
"""Fewer points of the tool (the shunt, or PSM1's jaw) than this with a depth: it is not seen well
enough to measure."""
REFINE_ITERATIONS = 3
"""Render-and-compare rounds: the first removes nearly all of the error, the others the
change of the visible surface with the offset."""


@dataclass(frozen=True)
class ToolOffsetEstimate:
    """An arm's calibration error as the camera measures it (PSM2's by its shunt, PSM1's by its jaw)."""

    offset: np.ndarray
    """``p_seen - p_believed`` of the tool, world frame, m (0 when not found)."""
    n_points: int
    """The tool's pixels with a depth in the camera's frame."""
    found: bool
    expected: np.ndarray | None = None
    """The calibration error to expect given ``offset`` from a tracker that errs
    (:func:`shrink_toward_prior`), world, m; None: ``offset`` itself (a tracker taken as exact)."""

    @property
    def best_estimate(self) -> np.ndarray:
        """What to correct by: ``expected`` where the tracker errs, else the measurement."""
        return self.offset if self.expected is None else self.expected


SHUNT_GEOM = "shunt_wall"
_WITHOUT_FLEXES = mujoco.MjvOption()
_WITHOUT_FLEXES.flexgroup[:] = 0


@dataclass(frozen=True)
class ToolView:
    """One depth capture of a camera and the pixels where it sees the tool measured."""

    depth: np.ndarray  # (H, W) float32, metres along the optical axis
    pixels: np.ndarray  # (H, W) bool: the shunt's, or the jaw's
    K: np.ndarray
    T_world_cam: np.ndarray  # OpenCV axes

    def cloud(self, depth: np.ndarray | None = None) -> np.ndarray:
        """World points (N, 3) of the tool's pixels that have a depth (in ``depth``, default this view's)."""
        depth = self.depth if depth is None else depth
        return cam_to_world(deproject(self.pixels, depth, self.K), self.T_world_cam)


def shunt_geoms(model: mujoco.MjModel) -> np.ndarray:
    """The geom ids of the shunt (what :data:`TOOL_CAMERA` measures PSM2 by)."""
    return np.array([model.geom(SHUNT_GEOM).id])


def jaw_geoms(model: mujoco.MjModel, arm: str = "psm1") -> np.ndarray:
    """The geom ids of ``arm``'s jaw: its two fingers and the wrist block they hinge on (what
    :data:`JAW_CAMERA` measures PSM1 by). The shaft is left out: the crop cuts it, so its
    visible part would move less than the arm does."""
    fingers = np.flatnonzero(np.isin(model.geom_bodyid, [model.body(f"{arm}_finger_{side}").id for side in "ab"]))
    return np.union1d(fingers, [model.geom(f"{arm}_wrist").id])


def render_tool(renderer: mujoco.Renderer, model: mujoco.MjModel, data: mujoco.MjData, camera: str,
                geoms: np.ndarray) -> ToolView:  # fmt: skip
    """Depth and the pixels of ``geoms`` (ids) in ``camera`` (two render passes, no colour).

    The vessel (a flex) is left out: it is far from the shunt and from PSM1's jaw at their
    starts, and building its thousands of triangles for the scene would take most of the time."""
    renderer.update_scene(data, camera=camera, scene_option=_WITHOUT_FLEXES)
    depth, seg = depth_and_segmentation(renderer)
    pixels = (seg[..., 1] == int(mujoco.mjtObj.mjOBJ_GEOM)) & np.isin(seg[..., 0], geoms)
    h, w = depth.shape
    return ToolView(depth, pixels, camera_intrinsics(model, camera, w, h), camera_extrinsics(data, camera))


def estimate_tool_offset(
    seen: np.ndarray,
    expected_at: Callable[[np.ndarray], np.ndarray],
    iterations: int = REFINE_ITERATIONS,
    min_points: int = MIN_SHUNT_POINTS,
) -> ToolOffsetEstimate:
    """Render-and-compare: the shift of the shunt's model that makes the centroid of the
    points it shows the camera (``expected_at(shift)``, world, m) that of ``seen``.

    A shift of the shunt moves its visible surface with it, so one round gets the offset
    but for the part of the surface the shift hides or uncovers; each round renders the
    model at the estimate so far.
    """
    seen = np.asarray(seen, dtype=np.float64)
    offset = np.zeros(3)
    if len(seen) < min_points:
        return ToolOffsetEstimate(offset, len(seen), False)
    for _ in range(iterations):
        expected = np.asarray(expected_at(offset), dtype=np.float64)
        if len(expected) < min_points:
            return ToolOffsetEstimate(np.zeros(3), len(seen), False)
        offset = offset + seen.mean(axis=0) - expected.mean(axis=0)
    return ToolOffsetEstimate(offset, len(seen), True)


def shrink_toward_prior(offset: np.ndarray, prior_sigma: float, error_sigma: float) -> np.ndarray:
    """The expected calibration error given a measurement ``offset`` that errs by ``error_sigma``
    per axis, for an error drawn with ``prior_sigma`` per axis (both zero-mean Gaussian, m): the
    measurement times ``prior_sigma**2 / (prior_sigma**2 + error_sigma**2)``. Correcting by all of a
    noisy measurement adds its error; by this share, the error left is the smallest it can be.
    With ``prior_sigma`` 0 there is no error to correct: 0."""
    if not (prior_sigma >= 0.0 and error_sigma >= 0.0):
        raise ValueError(f"need prior_sigma >= 0 and error_sigma >= 0, got {prior_sigma!r} and {error_sigma!r}")
    if prior_sigma == 0.0:
        return np.zeros_like(np.asarray(offset, dtype=np.float64))
    return np.asarray(offset, dtype=np.float64) * (prior_sigma**2 / (prior_sigma**2 + error_sigma**2))
