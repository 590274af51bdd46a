"""The paper's scripted controller as a policy with Stable-Baselines3's ``predict``.

Dilation (PSM1): grasp point equidistant from the fixed points, gripper frame
from the circle, pre-grasp 5 mm along the normal, approach along -normal, close,
pull outward by 2/3 of the diameter at 25% of maximum speed.

Chamfer-tilt insertion with screw (PSM2): move outside the rim, move above it
while tilting the shunt, move down so part of it enters, straighten while PSM1
moves up and toward the centre, screw (counter-clockwise rotation about the
rim normal plus descent), then both release (the env retracts both arms).

Ablations: ``dilate=False`` (the paper's "No dilation": every step but the grasp
and dilation, so the screw stays) and ``screw=False`` ("Dilation only");
:func:`experiment_config` gives Table I's three by name.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import gymnasium as gym
import numpy as np

from avsi_gym.envs.observation import ObsView
from avsi_gym.motion import Phase, PhaseSequencer, Waypoint, dilation_phases
from avsi_gym.perception.grasp import GraspPlan
from avsi_gym.scene.spec import DEG, MM, ArmSpec, SceneSpec


@dataclass(frozen=True)
class ScriptedConfig:
    """Tuning of the scripted insertion (the paper hand-tuned its insertion point)."""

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
    ) -> None:
        self.config = config or ScriptedConfig()
        self.arms = arms
        scene = scene or SceneSpec()
        self.arm_specs: dict[str, ArmSpec] = {"psm1": scene.psm1, "psm2": scene.psm2}
        self.shunt = scene.shunt
        self.control_dt = control_dt
        self._sequencers: list[PhaseSequencer | None] = []

    @classmethod
    def for_env(cls, env: gym.Env, config: ScriptedConfig | None = None) -> "ScriptedPolicy":
        base = env.unwrapped
        return cls(config, base.active_arms, base.base_scene, base.control_dt)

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

    def _abort_phase(self) -> Phase:
        """No rim seen: grasp nothing, put the shunt down where it is (the env judges it a D)."""
        return Phase(
            "abort: rim not found",
            **{n: Waypoint(jaw=self.arm_specs[n].jaw_open) for n in ("psm1", "psm2")},
            dwell=0.2,
        )

    @staticmethod
    def _grasp_frame(view: ObsView) -> np.ndarray:
        z = view.rim_normal / np.linalg.norm(view.rim_normal)
        x = view.grasp_point - view.rim_centre
        x = x - (x @ z) * z
        x /= np.linalg.norm(x)
        return np.stack([x, np.cross(z, x), z], axis=1)

    def _insertion_phases(self, view: ObsView, dilating: bool) -> list[Phase]:
        cfg, sh = self.config, self.shunt
        R_rim = self._grasp_frame(view)
        x, n = R_rim[:, 0], R_rim[:, 2]
        c, r = view.rim_centre, float(view.rim_radius[0])
        r_s = 0.5 * float(view.shunt_od[0])
        lead = sh.length - sh.grip_offset
        R_tilt = R_rim @ _rot_y(cfg.tilt)

        def tip(leading_end_centre: np.ndarray, R: np.ndarray) -> np.ndarray:
            return leading_end_centre + R @ np.array([0.0, 0.0, lead])

        offset = cfg.entry_offset if dilating else 0.0
        outside = c - (r + r_s + 4 * MM) * x + 12 * MM * n
        above = c + offset * x + 6 * MM * n
        entered = c + offset * x - cfg.entry_depth * n
        seated = c - cfg.seat_depth * n
        jaw_open = self.arm_specs["psm2"].jaw_open
        phases = [
            Phase("outside_rim", psm2=Waypoint(tip(outside, R_rim), R_rim, tolerance=1 * MM)),
            Phase("above_tilted", psm2=Waypoint(tip(above, R_tilt), R_tilt, tolerance=0.5 * MM)),
            Phase("tilted_entry", psm2=Waypoint(tip(entered, R_tilt), R_tilt, speed=0.5)),
        ]
        relax = None
        if dilating:
            psm1_now = view.grasp_point + (2.0 / 3.0) * 2.0 * r * x
            relax = Waypoint(
                psm1_now - cfg.relax_fraction * (2.0 / 3.0) * 2.0 * r * x + cfg.relax_lift * n, speed=0.5, tolerance=1 * MM
            )
        phases.append(Phase("straighten", psm1=relax, psm2=Waypoint(tip(seated, R_rim), R_rim, speed=0.5)))
        if cfg.screw:
            for k in range(1, cfg.screw_steps + 1):
                f = k / cfg.screw_steps
                # Counter-clockwise seen from above the rim: positive about +n.
                R = R_rim @ _rot_z(f * cfg.screw_angle)
                depth = cfg.seat_depth + f * cfg.screw_descent
                phases.append(Phase(f"screw_{k}", psm2=Waypoint(tip(c - depth * n, R), R, speed=0.5, tolerance=0.5 * MM)))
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


__all__ = ["ScriptedConfig", "ScriptedPolicy"]
