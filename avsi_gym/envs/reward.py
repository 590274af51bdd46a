"""Shaped rewards for learning on the AVSI envs (used by the residual-RL wrapper).

The registered envs keep the sparse reward (1 on the paper's success). Learning a
residual on top of the scripted controller needs a denser signal, so this module
reads the env's state after each step and returns four documented terms. It never
changes what success is: ``info["is_success"]`` stays the paper's test
(``avsi_gym.outcome``), and the success term only pays it out.

| term       | per step                                                        | default weight |
|------------|-----------------------------------------------------------------|----------------|
| `success`  | `w_success` once, on the step that terminates with the paper's success | 10.0    |
| `progress` | `w_progress * (phi(s') - phi(s))`, `phi` in [0, 1] (below)      | 5.0            |
| `strain`   | `-w_strain * min(1, max(0, max edge strain - strain_limit)) * control_dt` | 2.0 per s |
| `time`     | `-w_time * control_dt`                                          | 0.1 per s      |
| `slip`     | `-w_slip` once, on the step the rim slips out of PSM1's jaw      | 5.0            |

The progress potential ``phi`` depends on the task:

* dilation (``Dilation-v0``): the grasped rim point's outward pull over the env's
  success pull (90% of 2/3 of the rim diameter), while PSM1 holds it; 0 when the
  grasp is missed or slips, so a slip costs what the pull had earned.
* insertion (``Insertion-v0``): the depth of the shunt's leading-end centre below
  the rest rim plane along the vessel axis, over ``insert_depth`` (10 mm, about
  where the scripted screw ends), times a lateral gate ``1 - offset / r_rim`` that
  is 0 for a shunt beside the vessel (it is not going into the lumen there).
* full (``ShuntInsertion-v0``): the mean of the largest pull so far (over the same
  success pull) and the insertion depth above. The largest pull, not the current
  one, because the paper's insertion ends by releasing the rim.

Because the progress term is a difference of potentials it sums, over an
episode, to ``w_progress * (phi(end) - phi(start))``: it guides without changing
which behaviour is best (potential-based shaping, Ng et al. 1999, with gamma ~ 1).
The strain limit (1.2) lies above the 0.6-1.1 the scripted controller reaches
(README), so the baseline's own motion is not penalised; the cap at 1 excess keeps
single-vertex mesh artifacts (strains of 5-19, README) from swamping the signal.

The slip term is there because the first residual trained without it learned
to ease PSM1's pull until the rim slipped (a D): relaxing the rim lowers the
strain and the time penalties, and losing the grasp cost nothing beyond the
success it made less likely. A slip is the simulator's own event
(``sim.events.psm1_slipped``: the grasp force exceeded the jaw's holding force),
never the scripted release of the rim.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from avsi_gym.scene.builder import vessel_frame
from avsi_gym.scene.spec import MM


@dataclass(frozen=True)
class RewardWeights:
    """Weights and scales of the shaped reward (SI units)."""

    success: float = 10.0
    """Paid once, when the episode terminates with the paper's success."""
    progress: float = 5.0
    """Multiplies the change of the progress potential (in [0, 1])."""
    strain: float = 2.0
    """Per second, per unit of wall strain above ``strain_limit`` (capped at 1)."""
    time: float = 0.1
    """Per simulated second the agent is in control."""
    slip: float = 5.0
    """Paid once, when the rim slips out of PSM1's jaw (a grasp lost by force, not released)."""
    strain_limit: float = 1.2
    """Engineering strain of a wall edge above which tearing risk is penalised."""
    insert_depth: float = 10.0 * MM
    """Leading-end depth below the rim plane at which insertion progress is full, m."""


@dataclass(frozen=True)
class RewardTerms:
    """One step's shaped reward, term by term (``total`` is their sum)."""

    success: float
    progress: float
    strain: float
    time: float
    slip: float
    potential: float
    """The progress potential after the step (the next step's baseline)."""

    @property
    def total(self) -> float:
        return self.success + self.progress + self.strain + self.time + self.slip

    def as_dict(self) -> dict[str, float]:
        return {"success": self.success, "progress": self.progress, "strain": self.strain, "time": self.time,
                "slip": self.slip, "total": self.total, "potential": self.potential}  # fmt: skip


def dilation_progress(env, largest: bool = False) -> float:
    """Outward pull of the grasped rim point over the env's success pull, in [0, 1].

    ``largest``: the largest pull held so far (monotonic) instead of the current one.
    """
    sim = env.sim
    # The Dilation env succeeds at 90% of its 2/3-diameter target (AVSIEnv._check_terminated).
    goal = 0.9 * env._dilation_target()
    pull = sim.events.max_pull if largest else (sim.grasped_pull() if sim.psm1_holding else 0.0)
    return float(np.clip(pull / goal, 0.0, 1.0))


def insertion_progress(env, weights: RewardWeights = RewardWeights()) -> float:
    """Depth of the shunt's leading end into the lumen over ``insert_depth``, gated
    by how far it is off the vessel axis; in [0, 1]."""
    scene = env.scene
    R_vessel, rim_centre = vessel_frame(scene)
    axis = R_vessel[:, 2]  # out of the vessel, toward the camera
    T = env.sim.shunt_pose()
    # The shunt frame sits at the grip point with z toward the trailing end.
    lead = T[:3, 3] - (scene.shunt.length - scene.shunt.grip_offset) * T[:3, 2]
    rel = lead - rim_centre
    depth = -float(rel @ axis)
    lateral = float(np.linalg.norm(rel + depth * axis))
    gate = float(np.clip(1.0 - lateral / (0.5 * scene.vessel.rim_inner_diameter), 0.0, 1.0))
    return float(np.clip(depth / weights.insert_depth, 0.0, 1.0)) * gate


def progress_potential(env, weights: RewardWeights = RewardWeights()) -> float:
    """The task's progress potential ``phi`` in [0, 1] (see the module docstring)."""
    if env.task == "dilation":
        return dilation_progress(env)
    if env.task == "insertion":
        return insertion_progress(env, weights)
    return 0.5 * (dilation_progress(env, largest=True) + insertion_progress(env, weights))


def strain_excess(env, weights: RewardWeights = RewardWeights()) -> float:
    """How far the most strained wall edge is above ``strain_limit`` now, capped at 1."""
    # The simulator measures it after every step (for the peak strain): no second pass here.
    return float(np.clip(env.sim.strain - weights.strain_limit, 0.0, 1.0))


class ShapedReward:
    """The shaped reward of one episode: keeps the previous potential and whether
    the rim had already slipped, so each step's terms are differences.

    Call :meth:`reset` after the env's ``reset`` and :meth:`step` after each of its
    steps, with ``env`` the unwrapped AVSIEnv.
    """

    def __init__(self, weights: RewardWeights = RewardWeights()) -> None:
        self.weights = weights
        self.potential = 0.0
        self.slipped = False

    def reset(self, env) -> None:
        self.potential = progress_potential(env, self.weights)
        self.slipped = bool(env.sim.events.psm1_slipped)

    def step(self, env, info: dict, terminated: bool) -> RewardTerms:
        w = self.weights
        if info.get("sim_unstable"):
            # A diverged state has no meaningful pose or strain: no progress, no penalty
            # beyond the lost success (the episode is truncated).
            return RewardTerms(0.0, 0.0, 0.0, 0.0, 0.0, self.potential)
        potential = progress_potential(env, w)
        slipped_now = bool(env.sim.events.psm1_slipped) and not self.slipped
        dt = env.control_dt  # the agent's time; the env's retract-and-settle is not its doing
        terms = RewardTerms(
            success=w.success if terminated and info.get("is_success") else 0.0,
            progress=w.progress * (potential - self.potential),
            strain=-w.strain * strain_excess(env, w) * dt,
            time=-w.time * dt,
            slip=-w.slip if slipped_now else 0.0,
            potential=potential,
        )
        self.potential, self.slipped = potential, self.slipped or slipped_now
        return terms


__all__ = [
    "RewardTerms",
    "RewardWeights",
    "dilation_progress",
    "insertion_progress",
    "ShapedReward",
    "progress_potential",
    "strain_excess",
]
