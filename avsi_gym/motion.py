"""Motion primitives shared by the envs and the scripted controller.

A :class:`Waypoint` is where one arm should go (tip position and orientation in
the world frame, jaw angle) and how fast. :func:`arm_action` turns the arm's
measured pose and a waypoint into the normalised 7-element action the envs
accept, so scripted motion and learned policies speak the same language.
:class:`PhaseSequencer` steps through phases of waypoints for both arms.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from avsi_gym.perception.grasp import GraspPlan
from avsi_gym.scene.spec import DEG, MM, ArmSpec

ARM_ACTION_DIM = 7
"""Per arm: translation (3), rotation vector (3), jaw (1)."""


@dataclass(frozen=True)
class Waypoint:
    """A goal for one arm; ``None`` fields are held where they are."""

    position: np.ndarray | None = None  # T_world_tip translation, metres
    rotation: np.ndarray | None = None  # T_world_tip rotation, 3x3
    jaw: float | None = None  # radians
    speed: float = 1.0  # fraction of the arm's speed limits
    tolerance: float = 0.3 * MM
    angle_tolerance: float = 1.0 * DEG


def rotation_vector(R: np.ndarray) -> np.ndarray:
    """Axis * angle of a rotation matrix (robust near 0 and pi)."""
    cos = np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0)
    angle = float(np.arccos(cos))
    if angle < 1e-9:
        return np.zeros(3)
    axis = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    if angle > np.pi - 1e-4:  # the skew part vanishes: use the symmetric part
        axis = np.sqrt(np.clip((np.diag(R) + 1.0) / 2.0, 0.0, None))
        axis *= np.sign(np.where(R[np.argmax(axis)] >= 0, 1.0, -1.0))
    return axis / np.linalg.norm(axis) * angle


def jaw_to_action(jaw: float, spec: ArmSpec) -> float:
    """Jaw angle (rad) -> its action value in [-1, 1] (closed -> -1, open -> +1)."""
    return float(np.clip(2.0 * (jaw - spec.jaw_closed) / (spec.jaw_open - spec.jaw_closed) - 1.0, -1.0, 1.0))


def action_to_jaw(a: float, spec: ArmSpec) -> float:
    return spec.jaw_closed + 0.5 * (float(a) + 1.0) * (spec.jaw_open - spec.jaw_closed)


def arm_action(
    T_world_tip: np.ndarray, jaw_goal: float, wp: Waypoint, spec: ArmSpec, control_dt: float
) -> np.ndarray:
    """Normalised action moving the tip toward ``wp`` in a straight line at its speed."""
    action = np.zeros(ARM_ACTION_DIM)
    if wp.position is not None:
        delta = np.asarray(wp.position) - T_world_tip[:3, 3]
        full_step = spec.max_speed * control_dt
        limit = wp.speed * full_step
        dist = float(np.linalg.norm(delta))
        if dist > limit:
            delta *= limit / dist
        action[:3] = delta / full_step
    if wp.rotation is not None:
        w = rotation_vector(np.asarray(wp.rotation) @ T_world_tip[:3, :3].T)
        full_step = spec.max_angular_speed * control_dt
        limit = wp.speed * full_step
        angle = float(np.linalg.norm(w))
        if angle > limit:
            w *= limit / angle
        action[3:6] = w / full_step
    action[6] = jaw_to_action(wp.jaw if wp.jaw is not None else jaw_goal, spec)
    return action


def reached(T_world_tip: np.ndarray, jaw: float, wp: Waypoint) -> bool:
    if wp.position is not None and np.linalg.norm(np.asarray(wp.position) - T_world_tip[:3, 3]) > wp.tolerance:
        return False
    if wp.rotation is not None:
        if np.linalg.norm(rotation_vector(np.asarray(wp.rotation) @ T_world_tip[:3, :3].T)) > wp.angle_tolerance:
            return False
    # The jaw is commanded, not tracked here: jaw goals are met by dwelling.
    return True


TIMEOUT_SLACK = 1.5
"""A phase gives up after this multiple of its nominal duration (plus half a
second): like the dVRK's ``move_cp``, a motion blocked by contact ends when its
trajectory has had its time, instead of pushing forever."""


@dataclass(frozen=True)
class Phase:
    """Waypoints for both arms, done when both are reached and ``dwell`` has passed,
    or when ``timeout`` (default: derived from distance and speed) runs out."""

    name: str
    psm1: Waypoint | None = None
    psm2: Waypoint | None = None
    dwell: float = 0.0
    timeout: float | None = None


def nominal_duration(T_world_tip: np.ndarray, wp: Waypoint, spec: ArmSpec) -> float:
    """Seconds a straight, speed-limited move from ``T_world_tip`` to ``wp`` takes."""
    seconds = 0.0
    if wp.position is not None:
        dist = float(np.linalg.norm(np.asarray(wp.position) - T_world_tip[:3, 3]))
        seconds = max(seconds, dist / (wp.speed * spec.max_speed))
    if wp.rotation is not None:
        angle = float(np.linalg.norm(rotation_vector(np.asarray(wp.rotation) @ T_world_tip[:3, :3].T)))
        seconds = max(seconds, angle / (wp.speed * spec.max_angular_speed))
    return seconds


class PhaseSequencer:
    """Runs a list of phases; ``None`` waypoints hold that arm still."""

    def __init__(self, phases: list[Phase]) -> None:
        self.phases = phases
        self.index = 0
        self.phase_time = 0.0
        self.phase_timeout: float | None = None
        self.jaw_goal: dict[str, float | None] = {"psm1": None, "psm2": None}

    @property
    def done(self) -> bool:
        return self.index >= len(self.phases)

    @property
    def phase_name(self) -> str:
        return "done" if self.done else self.phases[self.index].name

    def step(
        self, poses: dict[str, np.ndarray], jaws: dict[str, float], specs: dict[str, ArmSpec], control_dt: float
    ) -> dict[str, np.ndarray]:
        """Actions for both arms this control step, advancing through phases."""
        actions = {}
        phase = self.phases[min(self.index, len(self.phases) - 1)] if self.phases else Phase("hold")
        for name in ("psm1", "psm2"):
            wp = getattr(phase, name) if not self.done else None
            if wp is not None and wp.jaw is not None:
                self.jaw_goal[name] = wp.jaw
            goal = self.jaw_goal[name] if self.jaw_goal[name] is not None else jaws[name]
            actions[name] = arm_action(poses[name], goal, wp or Waypoint(), specs[name], control_dt)
        if not self.done:
            if self.phase_timeout is None:
                self.phase_timeout = self._timeout(phase, poses, specs)
            self.phase_time += control_dt
            arrived = all(
                getattr(phase, n) is None or reached(poses[n], jaws[n], getattr(phase, n)) for n in ("psm1", "psm2")
            )
            if (arrived and self.phase_time >= phase.dwell) or self.phase_time >= self.phase_timeout:
                self.index += 1
                self.phase_time = 0.0
                self.phase_timeout = None
        return actions

    @staticmethod
    def _timeout(phase: Phase, poses: dict[str, np.ndarray], specs: dict[str, ArmSpec]) -> float:
        if phase.timeout is not None:
            return phase.timeout
        durations = [
            nominal_duration(poses[n], getattr(phase, n), specs[n]) for n in ("psm1", "psm2") if getattr(phase, n)
        ]
        return TIMEOUT_SLACK * max(durations, default=0.0) + 0.5 + phase.dwell


def dilation_phases(plan: GraspPlan, rim_diameter: float, spec: ArmSpec) -> list[Phase]:
    """The paper's dilation: pre-grasp 5 mm along the normal, approach along -normal,
    close the jaw, pull outward by 2/3 of the fitted diameter at 25% of maximum speed."""
    R = plan.R_world_grasp
    outward = R[:, 0]
    pull_target = plan.grasp_point + (2.0 / 3.0) * rim_diameter * outward
    return [
        Phase("pre_grasp", psm1=Waypoint(plan.pre_grasp_point, R, jaw=spec.jaw_open)),
        Phase("approach", psm1=Waypoint(plan.grasp_point, R, speed=0.5)),
        Phase("grasp", psm1=Waypoint(plan.grasp_point, R, jaw=spec.jaw_closed), dwell=0.4),
        Phase("dilate", psm1=Waypoint(pull_target, R, speed=0.25)),
    ]
