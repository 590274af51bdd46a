"""The paper's scripted controller as a policy with Stable-Baselines3's ``predict``.

Two controllers share this code and differ in one choice, the frame of PSM2's insertion
(:attr:`ScriptedConfig.frame`):

- ``scripted`` (``frame="world"``): **the paper's controller**, the baseline of Table I.
  The entry point, the tilt, the downward moves and the screw are hand-tuned in the robot's
  fixed frame (z up from the table) relative to the perceived rim centre, as the paper's were.
- ``scripted-rim`` (``frame="rim"``): this project's improvement. The same moves are planned
  in the *fitted rim frame* (z along the perceived rim normal), so a tilted vessel tilts the
  whole insertion with it.

Tuned once at 0 deg, where the two frames agree, and left alone for 15 and 30 deg, as the paper
did. What each choice follows in the paper (section IV), sentence by sentence:

Dilation (PSM1), the same in both controllers:

- "estimate the locus of the vessel rim, plans a grasp on the rim": the grasp point is the point
  of the fitted circle equidistant from the two fixed points (``GraspPlan``, computed from the
  perceived rim).
- The gripper frame is z = the rim normal ``c_n``, x = unit(grasp - centre) (computed).
- The pre-grasp is 5 mm from the grasp point along ``c_n``, the approach is along ``-c_n``, and then
  the jaw closes (computed).
- "pull outward from the center by 2/3 of the fitted diameter at 25% of maximum velocity": along
  the gripper's x, the pull direction computed from the rim.

Chamfer tilt insertion (PSM2), the paper's steps 1-5 (figure "Chamfer tilt shunt insertion"):

- "moves toward a point slightly outside of the vessel phantom rim": the point is
  ``r + r_shunt + 4 mm`` from the perceived centre, on the side away from the dilating arm, and
  12 mm up. "Up" and "away" are world-frame directions (``world``; "away" is the pull direction
  projected onto the table). The paper leaves open how far outside and how high; the numbers are
  this project's, tuned at 0 deg.
- "It then proceeds to move above the vessel phantom, and it rotates the end effector such that the
  shunt is tilted with respect to the rim": the point is ``entry_offset`` toward the dilated side
  (the grasp point's side, also in "No dilation", which runs "all steps except for the vessel
  phantom grasping and dilation" with the same hand-tuned entry point) and 6 mm above the centre, with the shunt turned by ``tilt`` (30 deg) about the horizontal axis
  across the pull direction.
  - "Tilted with respect to the rim" is read as tilted from the shunt's straight pose, which the
    paper's robot holds fixed: the paper never re-orients the shunt by the perceived normal, and
    its 30 deg failures are "an orientation that is not fully seated within the vessel rim".
  - The paper leaves the tilt angle and the entry offset open ("manually tuned relative to the
    vessel phantom's center", Limitations).
- "The end effector moves downward, inserting part of the tilted shunt into the vessel phantom":
  straight down, world -z, to ``entry_depth`` below the centre's height.
- "Then, the end effector rotates such that the shunt is no longer tilted": back to the straight
  (vertical) shunt. The leading end goes to ``seat_depth`` below the centre, straight down.
- "the arm dilating the vessel moves upward and towards the center": PSM1 goes back
  ``relax_fraction`` of its pull along the pull direction and rises ``relax_lift`` along the rim
  normal, in the grasp frame its grasp and pull were planned in (computed from the rim; the same in
  both controllers). What the paper says it hand-tuned relative to the centre is PSM2's insertion;
  it does not say in which frame PSM1's "upward" is, nor how far. The numbers are this project's.

Screw motion:

- "a combination of counterclockwise rotation and downwards translation": ``screw_angle`` about the
  straight shunt's axis (world z), counter-clockwise seen from above, while descending
  ``screw_descent`` straight down, in ``screw_steps`` steps. Angle, descent and steps are left open
  by the paper.
- "Finally, both grippers release and return to starting positions": PSM2 opens, then PSM1 opens.
  The env retracts both arms and judges the trial.

In ``scripted-rim`` every "up", "down", "above", "outside" and the screw's axis of the insertion
above is the perceived rim normal instead of world z, and the straight shunt is aligned with it;
without dilation it aims at the centre (no entry offset), as this project's controller always has.

Ablations: ``dilate=False`` (the paper's "No dilation": every step but the grasp and dilation, so
the screw stays) and ``screw=False`` ("Dilation only"). :func:`experiment_config` gives Table I's
three by name.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import Any

import gymnasium as gym
import numpy as np

from avsi_gym.envs.observation import ObsView
from avsi_gym.motion import Phase, PhaseSequencer, Waypoint, dilation_phases
from avsi_gym.perception.grasp import GraspPlan
from avsi_gym.policy_context import PolicyContext, policy_context
from avsi_gym.scene.spec import DEG, MM, ArmSpec, SceneSpec

FRAMES = ("world", "rim")
"""The frames PSM2's insertion can be planned in: the robot's fixed frame (the paper's) or the fitted rim's."""
CONTROLLERS: dict[str, str] = {"scripted": "world", "scripted-rim": "rim"}
"""Policy names of the two scripted controllers -> their :attr:`ScriptedConfig.frame`."""
TRACKED_CONTROLLERS: dict[str, str] = {"scripted-tracked": "scripted"}
"""Policy names of scripted controllers that correct their insertion by the camera tool tracker's
``shunt_grasp`` -> the controller they are (an env with ``tool_tracking="network"`` provides it)."""
LEGACY_FRAME = "rim"
"""The frame of a residual whose metadata names none: every model trained before the paper's
controller existed corrects the rim-frame one."""


@dataclass(frozen=True)
class ScriptedConfig:
    """Tuning of the scripted insertion (the paper hand-tuned its insertion point)."""

    frame: str = "world"
    """Frame of PSM2's insertion moves, tilt and screw: ``"world"`` (the paper's controller,
    ``scripted``) or ``"rim"`` (the fitted rim frame, ``scripted-rim``); see the module docstring."""
    dilate: bool = True
    screw: bool = True
    tilt: float = 30.0 * DEG
    """Chamfer tilt of the shunt about the rim's y axis."""
    entry_offset: float = 3.0 * MM
    """Leading-end centre offset from the rim centre toward the dilated side at entry."""
    entry_depth: float = 3.0 * MM
    """Depth of the tilted leading-end centre below the rim plane after moving down."""
    seat_depth: float = 6.0 * MM
    """Depth of the straightened leading end below the rim plane."""
    screw_angle: float = 90.0 * DEG
    """Counter-clockwise turn about the rim normal during the screw."""
    screw_descent: float = 4.5 * MM
    screw_steps: int = 3
    relax_fraction: float = 0.35
    """PSM1 gives back this fraction of its pull while PSM2 straightens..."""
    relax_lift: float = 3.0 * MM
    """...and rises this much, releasing some tension (the paper's step 5)."""
    tracked: bool = False
    """Correct the insertion by where the context's ``shunt_grasp`` sensor finds the shunt in PSM2's
    jaw (the camera tool tracker's; in an env without it, the simulator's, privileged):
    ``scripted-tracked``, and a residual whose controller is tracked. Off: the shunt is taken to
    sit where it was placed."""

    def __post_init__(self) -> None:
        if self.frame not in FRAMES:
            raise ValueError(f"frame must be one of {FRAMES}, got {self.frame!r}")


def controller_config(name: str) -> ScriptedConfig:
    """The default tuning of scripted controller ``name`` (:data:`CONTROLLERS`)."""
    if name not in CONTROLLERS:
        raise ValueError(f"unknown scripted controller {name!r}; they are {', '.join(CONTROLLERS)}")
    return ScriptedConfig(frame=CONTROLLERS[name])


def controller_name(config_or_frame: ScriptedConfig | str) -> str:
    """The policy name (``scripted`` or ``scripted-rim``) of a config's frame, or of a frame."""
    frame = config_or_frame.frame if isinstance(config_or_frame, ScriptedConfig) else config_or_frame
    return next(name for name, f in CONTROLLERS.items() if f == frame)


EXPERIMENTS: dict[str, tuple[bool, bool]] = {
    "no_dilation": (False, True),
    "dilation_only": (True, False),
    "dilation_screw": (True, True),
}
"""Table I's experiments -> the controller's (dilate, screw). The paper's "No dilation"
runs "all steps except for the vessel phantom grasping and dilation", the screw included;
"Dilation only" releases after straightening."""


def experiment_config(experiment: str, base: ScriptedConfig | None = None) -> ScriptedConfig:
    """``base`` (default tuning if None) with the ablation of Table I's ``experiment``."""
    if experiment not in EXPERIMENTS:
        raise ValueError(f"unknown experiment {experiment!r}; Table I's are {', '.join(EXPERIMENTS)}")
    dilate, screw = EXPERIMENTS[experiment]
    return replace(base or ScriptedConfig(), dilate=dilate, screw=screw)


def experiment_of(config: ScriptedConfig) -> str | None:
    """The Table I experiment whose ablation ``config`` runs (None: dilate=False, screw=False, none of them)."""
    return next((name for name, flags in EXPERIMENTS.items() if flags == (config.dilate, config.screw)), None)


def episode_starts(batch: np.ndarray, episode_start=None) -> np.ndarray:
    """Which observations of ``batch`` (rows) start an episode: ``episode_start`` where
    given (SB3's per-env flags), else those whose elapsed time is zero."""
    if episode_start is not None:
        return np.asarray(episode_start, dtype=bool).ravel()[: len(batch)]
    return np.array([float(ObsView(o).time_fraction[0]) == 0.0 for o in batch])


def _frame(z: np.ndarray, toward: np.ndarray) -> np.ndarray:
    """Rotation whose z is ``z`` (normalised) and whose x is ``toward`` made orthogonal to it."""
    z = z / np.linalg.norm(z)
    x = toward - (toward @ z) * z
    x /= np.linalg.norm(x)
    return np.stack([x, np.cross(z, x), z], axis=1)


def _rot_y(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def _rot_z(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


class ScriptedPolicy:
    """The paper's controller; ``predict`` matches SB3's signature.

    It keeps one phase sequencer per environment of a batch and starts a new
    plan when ``episode_start`` says so (or, without it, when an observation's
    elapsed time is zero).
    """

    def __init__(
        self,
        config: ScriptedConfig | None = None,
        arms: tuple[str, ...] = ("psm1", "psm2"),
        scene: SceneSpec | None = None,
        control_dt: float = 0.04,
        shunt_grasp: Callable[[], Any] | None = None,
    ) -> None:
        """``shunt_grasp``: a reader of where the shunt sits in PSM2's jaw (the context's
        ``shunt_grasp`` sensor: a ``ShuntGraspEstimate``), read when each episode is planned; the
        insertion then moves PSM2's tip so that the shunt, held there, follows the plan. Without
        it the shunt is taken to sit where it was placed, as the paper's controller does. It
        serves one env: a batch of observations with it is refused."""
        self.config = config or ScriptedConfig()
        self.arms = arms
        scene = scene or SceneSpec()
        self.arm_specs: dict[str, ArmSpec] = {"psm1": scene.psm1, "psm2": scene.psm2}
        self.shunt = scene.shunt
        self.control_dt = control_dt
        self.shunt_grasp = shunt_grasp
        self._sequencers: list[PhaseSequencer | None] = []

    @classmethod
    def for_env(cls, env: PolicyContext | gym.Env, config: ScriptedConfig | None = None) -> ScriptedPolicy:
        """The controller for a context (``avsi_gym.policy_context``), or for an env's own: its
        driven arms, the scene it plans with and its control period. A ``config.tracked`` one
        corrects the insertion by where the context's ``shunt_grasp`` sensor finds the shunt in
        PSM2's jaw: the camera tool tracker's (an env with ``tool_tracking="network"``, a dVRK
        run's), or in an env with the default ``tool_tracking="renderer"`` the simulator's own
        placement, privileged (then :attr:`privileged_sensors` says so). ValueError if the context
        has no ``shunt_grasp``."""
        context = policy_context(env)
        config = config or ScriptedConfig()
        reader = None
        if config.tracked:
            if "shunt_grasp" not in context.sensors:
                raise ValueError(f"the tracked controller reads the shunt's placement in PSM2's jaw (shunt_grasp), which "
                                 f"{context.provider} does not provide (the camera tool tracker measures it: an env's "
                                 f"tool_tracking='network', a dVRK run's DvrkToolTracker)")  # fmt: skip
            reader = context.sensors["shunt_grasp"]
        return cls(config, context.arms, context.scene, context.control_dt, reader)

    @property
    def privileged_sensors(self) -> tuple[str, ...]:
        """The privileged sensors it reads: none, or the simulator's own ``shunt_grasp`` when a
        tracked controller is built for an env without the camera tool tracker."""
        return ("shunt_grasp",) if getattr(self.shunt_grasp, "privileged", False) else ()

    # ------------------------------------------------------------------- plan
    def plan(self, obs: np.ndarray) -> PhaseSequencer:
        view = ObsView(np.asarray(obs, dtype=float))
        if float(view.rim_found[0]) < 0.5:
            return PhaseSequencer([self._abort_phase()])
        phases: list[Phase] = []
        dilated_already = view.stage_name == "insertion"  # Insertion-v0 dilates during reset
        if self.config.dilate and not dilated_already:
            plan = GraspPlan(view.grasp_point.copy(), self._grasp_frame(view), view.grasp_point + 5 * MM * view.rim_normal)
            phases += dilation_phases(plan, 2.0 * float(view.rim_radius[0]), self.arm_specs["psm1"])
        if "psm2" in self.arms:
            phases += self._insertion_phases(view, dilating=self.config.dilate)
        return PhaseSequencer(phases)

    def _tip_to_shunt(self) -> np.ndarray:
        """The shunt's pose in PSM2's tip frame (4x4): where the tool tracker found it, or where it was placed."""
        if self.shunt_grasp is None:
            return np.eye(4)
        estimate = self.shunt_grasp()
        return estimate.grasp.T_tip_shunt if estimate.found else np.eye(4)

    def _abort_phase(self) -> Phase:
        """No rim seen: grasp nothing, put the shunt down where it is (the env judges it a D)."""
        return Phase(
            "abort: rim not found",
            **{n: Waypoint(jaw=self.arm_specs[n].jaw_open) for n in ("psm1", "psm2")},
            dwell=0.2,
        )

    @staticmethod
    def _grasp_frame(view: ObsView) -> np.ndarray:
        return _frame(view.rim_normal, view.grasp_point - view.rim_centre)

    def _insertion_frame(self, view: ObsView) -> np.ndarray:
        """x toward the dilated side, z the insertion's "up" (the straight shunt's axis):
        the world's vertical (the paper's fixed frame) or the perceived rim normal."""
        if self.config.frame == "rim":
            return self._grasp_frame(view)
        return _frame(np.array([0.0, 0.0, 1.0]), view.grasp_point - view.rim_centre)

    def _insertion_phases(self, view: ObsView, dilating: bool) -> list[Phase]:
        cfg, sh = self.config, self.shunt
        R_rim = self._insertion_frame(view)
        x, n = R_rim[:, 0], R_rim[:, 2]
        c, r = view.rim_centre, float(view.rim_radius[0])
        r_s = 0.5 * float(view.shunt_od[0])
        lead = sh.length - sh.grip_offset
        R_tilt = R_rim @ _rot_y(cfg.tilt)
        T_tip_shunt = self._tip_to_shunt()

        def tip(leading_end_centre: np.ndarray, R: np.ndarray) -> np.ndarray:
            """PSM2's tip position that puts the shunt's leading end at ``leading_end_centre`` with
            the shunt's axis along ``R``'s z (R: the shunt's orientation, world)."""
            shunt_origin = leading_end_centre + R @ np.array([0.0, 0.0, lead])
            return shunt_origin - tip_rotation(R) @ T_tip_shunt[:3, 3]

        def tip_rotation(R: np.ndarray) -> np.ndarray:
            return R @ T_tip_shunt[:3, :3].T

        # The paper's No dilation runs "all steps except for the vessel phantom grasping and
        # dilation": its hand-tuned entry point keeps its offset. The rim-frame controller aims at
        # the centre when nothing was dilated, as it always has.
        offset = cfg.entry_offset if dilating or cfg.frame == "world" else 0.0
        outside = c - (r + r_s + 4 * MM) * x + 12 * MM * n
        above = c + offset * x + 6 * MM * n
        entered = c + offset * x - cfg.entry_depth * n
        seated = c - cfg.seat_depth * n
        jaw_open = self.arm_specs["psm2"].jaw_open
        phases = [
            Phase("outside_rim", psm2=Waypoint(tip(outside, R_rim), tip_rotation(R_rim), tolerance=1 * MM)),
            Phase("above_tilted", psm2=Waypoint(tip(above, R_tilt), tip_rotation(R_tilt), tolerance=0.5 * MM)),
            Phase("tilted_entry", psm2=Waypoint(tip(entered, R_tilt), tip_rotation(R_tilt), speed=0.5)),
        ]
        relax = None
        if dilating:
            # PSM1 moves in its grasp frame (computed from the rim) in both controllers: back along
            # its pull and "upward" along the rim normal, the frame its grasp and pull were planned in.
            R_grasp = self._grasp_frame(view)
            x_pull, n_rim = R_grasp[:, 0], R_grasp[:, 2]
            psm1_now = view.grasp_point + (2.0 / 3.0) * 2.0 * r * x_pull
            relax = Waypoint(
                psm1_now - cfg.relax_fraction * (2.0 / 3.0) * 2.0 * r * x_pull + cfg.relax_lift * n_rim, speed=0.5, tolerance=1 * MM
            )
        phases.append(Phase("straighten", psm1=relax, psm2=Waypoint(tip(seated, R_rim), tip_rotation(R_rim), speed=0.5)))
        if cfg.screw:
            for k in range(1, cfg.screw_steps + 1):
                f = k / cfg.screw_steps
                # Counter-clockwise seen from above the rim: positive about +n.
                R = R_rim @ _rot_z(f * cfg.screw_angle)
                depth = cfg.seat_depth + f * cfg.screw_descent
                phases.append(Phase(f"screw_{k}", psm2=Waypoint(tip(c - depth * n, R), tip_rotation(R), speed=0.5, tolerance=0.5 * MM)))
        phases.append(Phase("release_shunt", psm2=Waypoint(jaw=jaw_open), dwell=0.3))
        if dilating:
            phases.append(Phase("release_rim", psm1=Waypoint(jaw=self.arm_specs["psm1"].jaw_open), dwell=0.3))
        return phases

    # ---------------------------------------------------------------- predict
    def predict(
        self,
        observation: np.ndarray,
        state=None,
        episode_start: np.ndarray | None = None,
        deterministic: bool = True,
    ) -> tuple[np.ndarray, None]:
        obs = np.asarray(observation, dtype=float)
        single = obs.ndim == 1
        batch = obs[None] if single else obs
        if self.shunt_grasp is not None and len(batch) > 1:
            raise ValueError(f"this controller reads one env's shunt_grasp sensor and cannot drive a batch of {len(batch)}; "
                             "build one controller per env (ScriptedPolicy.for_env)")  # fmt: skip
        if len(self._sequencers) != len(batch):
            self._sequencers = [None] * len(batch)
        starting = episode_starts(batch, episode_start)
        actions = [self._act(i, o, bool(starting[i])) for i, o in enumerate(batch)]
        out = np.stack(actions).astype(np.float32)
        return (out[0] if single else out), None

    def _act(self, i: int, obs: np.ndarray, starting: bool) -> np.ndarray:
        view = ObsView(obs)
        if starting or self._sequencers[i] is None:
            self._sequencers[i] = self.plan(obs)
        poses = {n: view.pose(n) for n in ("psm1", "psm2")}
        jaws = {n: view.jaw(n) for n in ("psm1", "psm2")}
        actions = self._sequencers[i].step(poses, jaws, self.arm_specs, self.control_dt)
        return np.concatenate([actions[n] for n in self.arms])

    def reset(self) -> None:
        self._sequencers = []


__all__ = ["CONTROLLERS", "ScriptedConfig", "ScriptedPolicy", "controller_config", "controller_name"]
