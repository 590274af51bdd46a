"""Hand-written residuals: demonstrations a learning agent can start from.

A demonstration maps the residual observation
(:func:`policies.residual.residual_observation`) to a residual action, with the
``predict`` of an SB3 model, so ``avsi-eval`` can run one and ``avsi-train`` can
learn from one: its ``demo_policy`` setting runs a share of the warm-up episodes
with it (into the replay buffer) and, with ``bc_steps``, pre-trains the actor to
imitate it before SAC or TD3 learns on (see ``train/residual.py``).

    from policies.demonstrations import make_demonstration
    demo = make_demonstration("slack_while_straightening", env.get_wrapper_attr("residual_config")())
    action, _ = demo.predict(obs)

The rules (:data:`DEMONSTRATIONS`):

| name | arm, action | acts while | why |
|---|---|---|---|
| ``slack_while_straightening`` | PSM1 world x, -1 | PSM2 straightens the shunt | 14 mm rims slip out of PSM1's jaw then |
| ``slack_for_wide_shunts`` | PSM1 world x, -1 | as above, with shunts over 11 mm only | the same slips, without touching 8 mm rims, which are not at risk |
| ``slack_for_wide_screw`` | PSM1 world x, -1 | as above, when the controller's plan (observed) has the screw | the slips come with the screw; without one the slack only moves failures |
| ``slack_back_off_and_seat`` | as above; and PSM2 world x, -1, up to 3 mm; PSM2 world z, -1, up to 2 mm | as above; x while PSM1's load is over 4.5 N, z while PSM2 screws | PSM2's unseen calibration error: a shunt in too far toward PSM1 drags the rim (the load shows it), one too high is caught at the rim |
| ``slack_and_tool_offset`` | as ``slack_for_wide_screw``; and PSM2 world x, y, z, its path moved by minus the measured tool offset | the insertion (the offset: any shunt, any plan) | PSM2's calibration error, measured by the camera (``observe_tool_offset``) |
| ``slack_and_arm_offsets`` | as ``slack_and_tool_offset``, on the whole task; and PSM1 world x, y, z, its path moved by minus its measured error | PSM1: from the start (x: the dilation only) | PSM1's calibration error moves its grasp (``observe_jaw_offset``) |
| ``seat_deeper_while_screwing`` | PSM2 translation, along the rim's inward normal, up to 4 mm | PSM2 screws a shunt under 11 mm | the released 8 mm shunt tumbled in a 30 deg lumen (a simulator fault, since fixed) |

Each rule also names the residual it was measured on (its ``MEASURED_ON``), so
``avsi-eval table1 --policy demo:slack_while_straightening`` runs it on Table I
like a trained model (``policies.loading``).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
from gymnasium import spaces

from avsi_gym.envs.observation import OBS_DIM, OBS_LAYOUT, STAGES
from avsi_gym.motion import ARM_ACTION_DIM
from avsi_gym.scene.spec import DEG
from policies.residual import (
    FEATURE_SCALE,
    FORCE_SCALE,
    N_JAW_OFFSET,
    N_OFFSET_AXES,
    N_TOOL_OFFSET,
    PATH_OFFSET_LIMIT,
    PLAN_FIELDS,
    jaw_offset_index,
    plan_index,
    residual_observation_space,
    tool_offset_index,
)

PSM1_X = 0
"""Action index of PSM1's world-x translation (the rim arm's pull axis)."""
INSERTION_STAGE = OBS_LAYOUT["stage"][0] + STAGES.index("insertion")
"""Observation index of the one-hot stage entry for the insertion."""


class PathRule:
    """A rule on an accumulating insertion (or full-task) residual: what both rules share."""

    NAME = ""
    """The rule's name in :data:`DEMONSTRATIONS` (and after ``demo:``)."""
    MEASURED_ON: dict[str, Any] = {}
    """The residual settings the rule runs on in ``avsi-eval``: those its README measurements used."""

    def __init__(self, action_dims: Sequence[int]) -> None:
        self.n_action = len(action_dims)
        self.action_space = spaces.Box(-1.0, 1.0, shape=(self.n_action,), dtype=np.float32)
        self.observation_space: spaces.Box | None = None  # known once the residual is (from_residual_config)
        self.observe_forces = self.observe_plan = self.observe_tool_offset = self.observe_jaw_offset = False

    @classmethod
    def from_residual_config(cls, config: dict[str, Any], **kwargs: Any):
        """The rule for a residual env of this ``ResidualWrapper.residual_config()``."""
        if config.get("task") not in ("insertion", "full") or not config.get("accumulate"):
            raise ValueError(f"{cls.NAME} needs an insertion or full-task residual with accumulate=True "
                             f"(got task {config.get('task')!r}, accumulate={config.get('accumulate')})")  # fmt: skip
        rule = cls(config["action_dims"], **kwargs)
        rule.observe_forces, rule.observe_plan = bool(config.get("observe_forces")), bool(config.get("observe_plan"))
        rule.observe_tool_offset = bool(config.get("observe_tool_offset"))
        rule.observe_jaw_offset = bool(config.get("observe_jaw_offset"))
        rule.observation_space = residual_observation_space(
            2 * ARM_ACTION_DIM, rule.observe_forces, True, rule.observe_plan, rule.observe_tool_offset,
            rule.observe_jaw_offset,
        )
        return rule

    def predict(self, observation: np.ndarray, state: Any = None, episode_start: Any = None,
                deterministic: bool = True) -> tuple[np.ndarray, Any]:  # fmt: skip
        """The residual for one observation or a batch (rows); SB3's signature."""
        action = self.actions(np.array(observation, dtype=np.float64, ndmin=2))
        return (action[0] if np.ndim(observation) == 1 else action), state

    def actions(self, obs: np.ndarray) -> np.ndarray:
        """The residual actions (rows, float32) for a batch of residual observations."""
        raise NotImplementedError


class SlackWhileStraightening(PathRule):
    """Give the rim more slack while PSM2 straightens the shunt in the lumen.

    Why: at 14 mm the rim slips out of PSM1's jaw in the insertion's "straighten"
    phase, when PSM1's load peaks at 5-7 N against the jaw's 7 N. The scripted
    controller already eases PSM1 back along world -x then (its ``relax_fraction``,
    0.35 of the pull); easing it further (0.55) removes most of those slips
    (``docs/scripted-variants/relax055.json``). This rule does the same as a
    residual: ``push`` on PSM1's x while the scripted PSM1 x command (in the
    observation) is below ``threshold``, in the insertion stage, and 0 otherwise.

    It needs an accumulating residual (``accumulate=True``) on PSM1's x: a per-step
    residual is steered back out by the controller, so the push would move the
    rim arm by a fraction of a millimetre.
    """

    NAME = "slack_while_straightening"
    MEASURED_ON: dict[str, Any] = {
        "task": "insertion",
        "alpha": [0.15] + [0.0] * (2 * ARM_ACTION_DIM - 1),  # PSM1 x: up to 3.75 mm/s more
        "action_dims": [PSM1_X],
        "accumulate": True,
        "observe_forces": False,
    }
    """The residual settings (``ResidualWrapper.residual_config()`` keys) the rule runs on in
    ``avsi-eval``: those its measurements in the README were made with."""

    def __init__(self, action_dims: Sequence[int], push: float = -1.0, threshold: float = -0.05) -> None:
        dims = [int(d) for d in action_dims]
        if PSM1_X not in dims:
            raise ValueError(f"slack_while_straightening drives PSM1's x (action {PSM1_X}); the residual acts on {dims}")
        if not -1.0 <= push <= 1.0:
            raise ValueError(f"push must lie in [-1, 1], got {push}")
        super().__init__(dims)
        self.index = dims.index(PSM1_X)
        self.push, self.threshold = float(push), float(threshold)

    def actions(self, obs: np.ndarray) -> np.ndarray:
        straightening = (obs[:, INSERTION_STAGE] > 0.5) & (obs[:, OBS_DIM + PSM1_X] < self.threshold)
        action = np.zeros((len(obs), self.n_action), dtype=np.float32)
        action[:, self.index] = np.where(straightening, self.push, 0.0)
        return action


class SlackForWideShunts(SlackWhileStraightening):
    """:class:`SlackWhileStraightening` for wide shunts only.

    Why: the slack helps where the rim slips, and only there.

    - Traced at 0 deg / 14 mm, the rim slips out of PSM1's jaw at the end of the straighten
      or early in the screw, when PSM2's jammed shunt drags it and PSM1's load climbs
      through 5-7 N to the jaw's hold (7 N).
    - With an 8 mm shunt, PSM1's load in the straighten stays under about 4.1 N (4.7 N in
      one dilation-only trial of 40; 4.2-6.8 N at 14 mm), and easing it there only perturbs
      trials that succeed.

    So the rule pushes (``push`` on PSM1's x, in the insertion stage) while the scripted
    controller eases PSM1 (its x command below ``threshold``), as the plain rule does, and
    only for a shunt wider than ``min_shunt_od`` metres. For narrower shunts it adds exactly
    nothing. More slack is not better: the plain rule at twice the rate (``alpha`` 0.3) made
    36 rims of 100 slip instead of 6 (README, "Residual RL").

    The shunt's size gates it, not PSM1's load, though the load is what puts a rim at risk:
    rules on load thresholds (ease from 4.2 N, or whenever over 5.5 N) did as well or a
    little better on dev seeds, but SAC's actor, cloned from 18 episodes, imitated them
    badly (it pushed at 3.5-4.2 N, where they do not); a size it reads as 0.8 or 1.4 cm it
    imitates.
    """

    NAME = "slack_for_wide_shunts"
    MEASURED_ON: dict[str, Any] = {**SlackWhileStraightening.MEASURED_ON, "observe_forces": True}
    """As the plain slack rule's, with the grip forces observed (as the shipped model's were)."""

    def __init__(self, action_dims: Sequence[int], push: float = -1.0, threshold: float = -0.05,
                 min_shunt_od: float = 11.0e-3) -> None:  # fmt: skip
        super().__init__(action_dims, push, threshold)
        if not min_shunt_od > 0.0:
            raise ValueError(f"min_shunt_od must be positive (m), got {min_shunt_od}")
        self.min_shunt_od = float(min_shunt_od)

    def wide(self, obs: np.ndarray) -> np.ndarray:
        """Which observations (rows) have a shunt wider than ``min_shunt_od``."""
        return obs[:, OBS_LAYOUT["shunt_od"][0]] * FEATURE_SCALE > self.min_shunt_od

    def actions(self, obs: np.ndarray) -> np.ndarray:
        action = super().actions(obs)
        action[~self.wide(obs)] = 0.0
        return action


class SlackForWideScrew(SlackForWideShunts):
    """:class:`SlackForWideShunts` only when the controller will screw the shunt.

    Why: the slack is there for the screw. The rim slips when PSM2 turns a jammed wide shunt
    and drags it, and the eased rim lets the screw seat it. Without a screw (Table I's
    "Dilation only") the slack changed which 14 mm trials failed, not how many: with
    ``residual_v2``, the clone of ``slack_for_wide_shunts``, 6 trials gained and 9 lost of 200
    (README, "Residual RL"), D down from 11 to 6, S up from 172 to 180. A residual cannot tell the
    two experiments apart from the scene (the straighten is the same), so this rule needs
    the controller's plan in its observation (``observe_plan``) and pushes only when the
    plan has the screw.
    """

    NAME = "slack_for_wide_screw"
    MEASURED_ON: dict[str, Any] = {**SlackForWideShunts.MEASURED_ON, "observe_plan": True}
    """As ``slack_for_wide_shunts``'s, with the controller's plan observed."""

    @classmethod
    def from_residual_config(cls, config: dict[str, Any], **kwargs: Any):
        rule = super().from_residual_config(config, **kwargs)
        if not rule.observe_plan:
            raise ValueError(f"{cls.NAME} needs a residual that observes the controller's plan (observe_plan=True)")
        rule.screw_index = plan_index(2 * ARM_ACTION_DIM, rule.observe_forces) + PLAN_FIELDS.index("screw")
        return rule

    def actions(self, obs: np.ndarray) -> np.ndarray:
        action = super().actions(obs)
        action[obs[:, self.screw_index] < 0.5] = 0.0
        return action


PSM2_TRANSLATION = (ARM_ACTION_DIM, ARM_ACTION_DIM + 1, ARM_ACTION_DIM + 2)
"""Action indices of PSM2's world-frame translation (the shunt arm)."""
PSM2_X, PSM2_Z = ARM_ACTION_DIM, ARM_ACTION_DIM + 2
"""Action indices of PSM2's world x and z translation."""
PSM1_LOAD = OBS_DIM + 2 * ARM_ACTION_DIM
"""Residual observation index of PSM1's grip load (with ``observe_forces``: after the 14-wide scripted action)."""
PSM2_ROTATION = slice(OBS_DIM + ARM_ACTION_DIM + 3, OBS_DIM + ARM_ACTION_DIM + 6)
"""Residual observation entries of the scripted PSM2 rotation command (world frame)."""
SCREW_RATE = 0.05
"""A scripted PSM2 rotation command about the fitted rim normal over this is the screw."""
UPRIGHT_TILT = 7.5 * DEG
""":class:`SlackBackOffAndSeat` moves PSM2 only where the fitted rim normal is this close to world
+z (Table I's 0 deg vessels, not its 15 and 30 deg ones)."""


class SlackBackOffAndSeat(SlackForWideScrew):
    """:class:`SlackForWideScrew`; and at upright vessels PSM2 backs a dragging shunt off and seats it deeper.

    Why: with the slack alone, about one 14 mm dilation + screw trial in eight still fails at
    0 deg, half D and half S. On dev seeds (base seed 7, 0 deg / 14 mm, 100 trials) both
    follow PSM2's calibration error, which neither the controller nor a residual sees:

    - **D:** the trials whose rim slipped had PSM2's error toward world +x (mean +0.76 mm
      against +0.05 mm in those that succeeded): the shunt's leading end went in deeper on
      PSM1's stretched side than planned, and dragged the rim. PSM1's load shows it, climbing
      from about 4.5 N to the jaw's 7 N as PSM2 straightens. So while PSM1's load is over
      ``min_load`` newtons, PSM2 moves along world -x (a full push on its accumulated path)
      until its path offset is ``max_back_off`` metres that way. The offset then stays: it
      corrects the error the load revealed.
    - **S:** the shunts that ended outside the lumen had PSM2's error upward (mean +0.49 mm
      against -0.07 mm): the screw ended with the leading end caught at the rim, and it came
      out when the jaws opened. So while PSM2 screws (its scripted rotation about the fitted
      rim normal over :data:`SCREW_RATE`), it moves along world -z until its path offset is
      ``extra_depth`` metres down.

    On those 100 trials: 91 successes (D 3, S 6) against the slack's 87 (6, 7) and the
    scripted controller's 86 (8, 6). Each alone did worse: the back-off 88 (3, 9), the seat 86
    (12, 2): a deeper shunt drags more rims, and the back-off relieves them. Both act only
    where the slack does (shunts wider than ``min_shunt_od``, a plan with the screw, the
    insertion stage), and only where the fitted rim normal is within ``max_tilt`` of world +z:
    at 30 deg (50 dev trials) the seat made rims slip (38 against the slack's 46) and the
    back-off alone did not help (45). There the rule is ``slack_for_wide_screw``. The variants
    are ``scripts/psm2_rule_variants.py``'s (README, "Residual RL").

    The timing matters: the same 2 mm taken at the insertion's start made 18 rims slip (79 of
    100). The screw test also passes briefly in some trials before the screw (PSM2 turning
    into the rim frame), so up to about 0.6 mm of the seat can come early. SAC's actor cloned
    from this rule (``sac_psm2_demo``) pushed PSM2 down at the insertion's start and with some
    8 mm shunts, and was not shipped. On held-out seed 4 the rule itself had 89 of 100 at
    0 deg / 14 mm against the scripted controller's 90, its trials 1.6 s longer: the dev gain
    did not hold.
    """

    NAME = "slack_back_off_and_seat"
    MEASURED_ON: dict[str, Any] = {
        **SlackForWideScrew.MEASURED_ON,
        # PSM1 x as the slack rules (3.75 mm/s); PSM2 x and z up to 7.5 mm/s, fast enough to act
        # within the 0.2-0.4 s in which a dragged rim's load climbs to the jaw's hold.
        "alpha": [0.15] + [0.0] * (ARM_ACTION_DIM - 1) + [0.3, 0.0, 0.3] + [0.0] * (ARM_ACTION_DIM - 3),
        "action_dims": [PSM1_X, PSM2_X, PSM2_Z],
    }
    """As ``slack_for_wide_screw``'s, with PSM2's world x and z driven too."""

    def __init__(self, action_dims: Sequence[int], push: float = -1.0, threshold: float = -0.05,
                 min_shunt_od: float = 11.0e-3, min_load: float = 4.5, max_back_off: float = 3.0e-3,
                 extra_depth: float = 2.0e-3, max_tilt: float = UPRIGHT_TILT) -> None:  # fmt: skip
        super().__init__(action_dims, push, threshold, min_shunt_od)
        dims = [int(d) for d in action_dims]
        if not {PSM2_X, PSM2_Z} <= set(dims):
            raise ValueError(f"{self.NAME} drives PSM2's x and z (actions {PSM2_X}, {PSM2_Z}) too; the residual acts on {dims}")
        for name, value in (("max_back_off", max_back_off), ("extra_depth", extra_depth)):
            if not 0.0 <= value <= PATH_OFFSET_LIMIT:
                raise ValueError(f"{name} must lie in [0, {PATH_OFFSET_LIMIT}] m (the path offset limit), got {value}")
        if not min_load > 0.0:
            raise ValueError(f"min_load must be positive (N), got {min_load}")
        if not 0.0 <= max_tilt <= np.pi / 2:
            raise ValueError(f"max_tilt must lie in [0, pi/2] rad, got {max_tilt}")
        self.x_index, self.z_index = dims.index(PSM2_X), dims.index(PSM2_Z)
        self.min_load, self.max_back_off, self.extra_depth = float(min_load), float(max_back_off), float(extra_depth)
        self.min_normal_z = float(np.cos(max_tilt))

    @classmethod
    def from_residual_config(cls, config: dict[str, Any], **kwargs: Any):
        rule = super().from_residual_config(config, **kwargs)
        if not rule.observe_forces:
            raise ValueError(f"{cls.NAME} needs a residual that observes the grip forces (observe_forces=True)")
        return rule

    def actions(self, obs: np.ndarray) -> np.ndarray:
        action = super().actions(obs)
        normal = obs[:, slice(*OBS_LAYOUT["rim_normal"])]
        upright = normal[:, 2] >= self.min_normal_z
        acting = (obs[:, INSERTION_STAGE] > 0.5) & self.wide(obs) & (obs[:, self.screw_index] > 0.5) & upright
        psm2_offset = obs[:, -N_OFFSET_AXES:] * FEATURE_SCALE  # the last arm's path offset, cm -> m
        dragged = obs[:, PSM1_LOAD] * FORCE_SCALE > self.min_load
        back_off = acting & dragged & (-psm2_offset[:, 0] < self.max_back_off)
        screwing = np.sum(obs[:, PSM2_ROTATION] * normal, axis=1) > SCREW_RATE
        seat = acting & screwing & (-psm2_offset[:, 2] < self.extra_depth)
        action[:, self.x_index] = np.where(back_off, -1.0, 0.0)
        action[:, self.z_index] = np.where(seat, -1.0, 0.0)
        return action


class SlackAndToolOffset(SlackForWideScrew):
    """:class:`SlackForWideScrew`; and PSM2's path moved by minus its calibration error as the camera measures it.

    Why: the failures left at 14 mm follow PSM2's calibration error (``p_actual - p_believed``),
    which the controller cannot see (README, "Residual RL"). With it set to 0 (an oracle: the
    same episodes, PSM2 calibrated exactly), the scripted controller had 93 of 100 dev trials at
    0 deg / 14 mm (D 3, S 4) against 86 (D 8, S 6). A residual that observes the error as the
    camera measures it (``observe_tool_offset``: render-and-compare of the shunt, once at
    reset, :mod:`avsi_gym.perception.tool`) can take it out of the controller's path: in the
    insertion stage, this rule drives PSM2's accumulated path offset to minus the measured
    offset, a proportional push on each world axis (full while the gap is over one step,
    ``alpha * max_speed * control_dt``), so the shunt runs the path the controller planned.
    It acts on every shunt and plan (a calibration error misplaces an 8 mm shunt too); the
    slack stays as ``slack_for_wide_screw``'s.
    """

    NAME = "slack_and_tool_offset"
    MEASURED_ON: dict[str, Any] = {
        **SlackForWideScrew.MEASURED_ON,
        # PSM2 x, y, z up to 3.75 mm/s: a 1 mm error is taken out in 0.3 s, and a push inside the
        # deadband (0.5, half a step: 0.075 mm) ends the correction.
        "alpha": [0.15] + [0.0] * (ARM_ACTION_DIM - 1) + [0.15] * 3 + [0.0] * (ARM_ACTION_DIM - 3),
        "action_dims": [PSM1_X, *PSM2_TRANSLATION],
        "observe_tool_offset": True,
        "deadband": 0.5,
    }
    """As ``slack_for_wide_screw``'s, with PSM2's translation driven and its measured tool offset observed."""

    def __init__(self, action_dims: Sequence[int], push: float = -1.0, threshold: float = -0.05,
                 min_shunt_od: float = 11.0e-3, step_m: float = 0.15e-3) -> None:  # fmt: skip
        super().__init__(action_dims, push, threshold, min_shunt_od)
        dims = [int(d) for d in action_dims]
        if not set(PSM2_TRANSLATION) <= set(dims):
            raise ValueError(f"{self.NAME} drives PSM2's translation (actions {list(PSM2_TRANSLATION)}) too; "
                             f"the residual acts on {dims}")  # fmt: skip
        if not step_m > 0.0:
            raise ValueError(f"step_m must be positive (m per unit push), got {step_m}")
        self.psm2_index = [dims.index(d) for d in PSM2_TRANSLATION]
        self.step_m = float(step_m)

    @classmethod
    def from_residual_config(cls, config: dict[str, Any], **kwargs: Any):
        rule = super().from_residual_config(config, **kwargs)
        if not rule.observe_tool_offset:
            raise ValueError(f"{cls.NAME} needs a residual that observes PSM2's tool offset (observe_tool_offset=True)")
        start = tool_offset_index(2 * ARM_ACTION_DIM, rule.observe_forces, rule.observe_plan)
        rule.tool_slice = slice(start, start + N_TOOL_OFFSET)
        return rule

    def push_toward(self, target: np.ndarray, path_offset: np.ndarray) -> np.ndarray:
        """The proportional push (rows, per world axis) that drives an arm's path offset to
        ``target`` (both m): full while the gap is over one step, ``step_m``."""
        return np.clip((target - path_offset) / self.step_m, -1.0, 1.0)

    def actions(self, obs: np.ndarray) -> np.ndarray:
        action = super().actions(obs)
        measured = obs[:, self.tool_slice] * FEATURE_SCALE  # p_seen - p_believed, cm -> m
        psm2_offset = obs[:, -N_OFFSET_AXES:] * FEATURE_SCALE  # the last arm's path offset, cm -> m
        push = self.push_toward(-measured, psm2_offset)
        inserting = obs[:, INSERTION_STAGE] > 0.5
        action[:, self.psm2_index] = np.where(inserting[:, None], push, 0.0)
        return action


PSM1_TRANSLATION = (0, 1, 2)
"""Action indices of PSM1's world-frame translation (the rim arm)."""
DILATION_STAGE = OBS_LAYOUT["stage"][0] + STAGES.index("dilation")
"""Observation index of the one-hot stage entry for the dilation."""


class SlackAndArmOffsets(SlackAndToolOffset):
    """:class:`SlackAndToolOffset`; and PSM1's path moved by minus its calibration error too, from the start.

    Why: with PSM1's calibration error also set to 0 (an oracle), the shipped model (which
    corrects PSM2 by its measurement) had 96 of 100 dev trials at 0 deg / 14 mm (D 2, S 2)
    against its 92. The error matters at the grasp: PSM1 takes the rim off the point the
    camera chose, by the error. The same oracle applied only once the insertion starts (PSM1
    then moved by minus the error, as an insertion-stage residual could) had 91: too late. So
    this rule runs on the whole task (``AVSI/ShuntInsertionResidual-v0``) and observes PSM1's
    error as the camera measured it by its jaw at the start (``observe_jaw_offset``):

    - PSM1's y and z: its accumulated path offset driven to minus the measured error in every
      stage, proportionally, as PSM2's is (so the grasp lands where the camera planned it).
    - PSM1's x: the same in the dilation stage; in the insertion, only the slack of
      ``slack_for_wide_screw`` (which moves it along -x), so the correction does not undo it.
    - PSM2: as :class:`SlackAndToolOffset` (in the insertion stage).
    """

    NAME = "slack_and_arm_offsets"
    MEASURED_ON: dict[str, Any] = {
        **SlackAndToolOffset.MEASURED_ON,
        "task": "full",
        # PSM1 and PSM2 x, y, z up to 3.75 mm/s each.
        "alpha": [0.15] * 3 + [0.0] * (ARM_ACTION_DIM - 3) + [0.15] * 3 + [0.0] * (ARM_ACTION_DIM - 3),
        "action_dims": [*PSM1_TRANSLATION, *PSM2_TRANSLATION],
        "observe_jaw_offset": True,
    }
    """As ``slack_and_tool_offset``'s, on the whole task, with PSM1's translation driven and its measured error observed."""

    def __init__(self, action_dims: Sequence[int], push: float = -1.0, threshold: float = -0.05,
                 min_shunt_od: float = 11.0e-3, step_m: float = 0.15e-3) -> None:  # fmt: skip
        super().__init__(action_dims, push, threshold, min_shunt_od, step_m)
        dims = [int(d) for d in action_dims]
        if not set(PSM1_TRANSLATION) <= set(dims):
            raise ValueError(f"{self.NAME} drives PSM1's translation (actions {list(PSM1_TRANSLATION)}) too; "
                             f"the residual acts on {dims}")  # fmt: skip
        self.psm1_index = [dims.index(d) for d in PSM1_TRANSLATION]

    @classmethod
    def from_residual_config(cls, config: dict[str, Any], **kwargs: Any):
        if config.get("task") != "full":
            raise ValueError(f"{cls.NAME} needs a residual on the whole task (task 'full', AVSI/ShuntInsertionResidual-v0): "
                             f"PSM1's error matters at the grasp; got task {config.get('task')!r}")  # fmt: skip
        rule = super().from_residual_config(config, **kwargs)
        if not rule.observe_jaw_offset:
            raise ValueError(f"{cls.NAME} needs a residual that observes PSM1's jaw offset (observe_jaw_offset=True)")
        start = jaw_offset_index(2 * ARM_ACTION_DIM, rule.observe_forces, rule.observe_plan, rule.observe_tool_offset)
        rule.jaw_slice = slice(start, start + N_JAW_OFFSET)
        return rule

    def actions(self, obs: np.ndarray) -> np.ndarray:
        action = super().actions(obs)
        measured = obs[:, self.jaw_slice] * FEATURE_SCALE  # p_seen - p_believed of PSM1's jaw, cm -> m
        psm1_offset = obs[:, -2 * N_OFFSET_AXES : -N_OFFSET_AXES] * FEATURE_SCALE  # the first arm's path offset
        push = self.push_toward(-measured, psm1_offset)
        dilating = obs[:, DILATION_STAGE] > 0.5
        x, y, z = self.psm1_index
        action[:, x] = np.where(dilating, push[:, 0], action[:, x])  # the slack's (0 or a push) after the dilation
        action[:, [y, z]] = push[:, 1:]
        return action


class SeatDeeperWhileScrewing(PathRule):
    """Screw a small shunt deeper into the lumen before it is released.

    Why: at 30 deg / 8 mm the scripted controller releases the shunt 10.5 mm below the
    rim plane, tilted with the vessel, and in about one trial in nine it tumbles in the
    lumen (S). A scripted screw descent of 8.5 mm instead of 4.5 mm looked like it kept
    more of them in (185 against 178 of 200 paired trials, within chance: p = 0.23;
    ``docs/scripted-variants/descent85_seed*.json``). This rule does the same as a residual:
    while PSM2 screws (its scripted rotation about the fitted rim normal exceeds
    ``screw_rate``, in the insertion stage) a shunt narrower than ``max_shunt_od``, it
    moves PSM2 along the rim's inward normal until its path offset has gone ``extra_depth``
    that way. It needs ``accumulate`` (the offset is what it reads and grows).

    Measured (README, "Where the 30 deg / 8 mm Ss come from"): no gain, 174 against the
    scripted controller's 178 of 200 at 30 deg / 8 mm. Those Ss were later found to be the
    simulator's (the shunt's rigid contacts, since fixed: ``RIGID_CONTACT_SOLREF``), so
    nothing was left for the rule to fix. It stays as a tested starting point for
    demonstrations on PSM2.
    """

    NAME = "seat_deeper_while_screwing"
    MEASURED_ON: dict[str, Any] = {
        "task": "insertion",
        "alpha": [0.0] * ARM_ACTION_DIM + [0.15] * 3 + [0.0] * (ARM_ACTION_DIM - 3),  # PSM2 xyz: 3.75 mm/s
        "action_dims": list(PSM2_TRANSLATION),
        "accumulate": True,
        "observe_forces": False,
    }
    """The residual settings the rule runs on in ``avsi-eval`` (``demo:seat_deeper_while_screwing``)."""

    def __init__(self, action_dims: Sequence[int], extra_depth: float = 4.0e-3, max_shunt_od: float = 11.0e-3,
                 screw_rate: float = SCREW_RATE) -> None:  # fmt: skip
        dims = [int(d) for d in action_dims]
        if not set(PSM2_TRANSLATION) <= set(dims):
            raise ValueError(f"seat_deeper_while_screwing drives PSM2's translation (actions {list(PSM2_TRANSLATION)}); "
                             f"the residual acts on {dims}")  # fmt: skip
        if not 0.0 < extra_depth <= PATH_OFFSET_LIMIT:
            raise ValueError(f"extra_depth must lie in (0, {PATH_OFFSET_LIMIT}] m (the path offset limit), got {extra_depth}")
        super().__init__(dims)
        self.index = [dims.index(d) for d in PSM2_TRANSLATION]
        self.extra_depth, self.max_shunt_od, self.screw_rate = float(extra_depth), float(max_shunt_od), float(screw_rate)

    def actions(self, obs: np.ndarray) -> np.ndarray:
        normal = obs[:, slice(*OBS_LAYOUT["rim_normal"])]
        psm2_rotation = obs[:, PSM2_ROTATION]
        psm2_offset = obs[:, -3:] * FEATURE_SCALE  # the last path offset is PSM2's (cm -> m)
        shunt_od = obs[:, OBS_LAYOUT["shunt_od"][0]] * FEATURE_SCALE
        depth_gone = -np.sum(psm2_offset * normal, axis=1)
        screwing = (obs[:, INSERTION_STAGE] > 0.5) & (np.sum(psm2_rotation * normal, axis=1) > self.screw_rate)
        push = screwing & (shunt_od < self.max_shunt_od) & (depth_gone < self.extra_depth)
        action = np.zeros((len(obs), self.n_action), dtype=np.float32)
        action[:, self.index] = np.where(push[:, None], -normal, 0.0)
        return action


DEMONSTRATIONS: dict[str, type[PathRule]] = {
    rule.NAME: rule
    for rule in (SlackWhileStraightening, SlackForWideShunts, SlackForWideScrew, SlackBackOffAndSeat, SlackAndToolOffset,
                 SlackAndArmOffsets, SeatDeeperWhileScrewing)
}
"""Demonstration rules by the name ``avsi-train``'s ``demo_policy`` gives."""

def make_demonstration(name: str, residual_config: dict[str, Any]):
    """The demonstration ``name`` for a residual env of this ``residual_config``."""
    if name not in DEMONSTRATIONS:
        raise ValueError(f"unknown demo_policy {name!r}; known: {', '.join(DEMONSTRATIONS)}")
    return DEMONSTRATIONS[name].from_residual_config(residual_config)


def demonstration_policy(name: str) -> tuple[PathRule, dict[str, Any]]:
    """The rule ``name`` and its residual metadata (its ``MEASURED_ON``), as a trained model
    and its ``best_model.json`` would be: what ``policies.loading`` wraps for ``avsi-eval``."""
    if name not in DEMONSTRATIONS:
        raise ValueError(f"unknown demonstration {name!r}; known: {', '.join(DEMONSTRATIONS)}")
    residual = DEMONSTRATIONS[name].MEASURED_ON
    return make_demonstration(name, residual), {"residual": residual}


__all__ = [
    "DEMONSTRATIONS",
    "PathRule",
    "SlackAndArmOffsets",
    "SlackAndToolOffset",
    "SlackBackOffAndSeat",
    "SeatDeeperWhileScrewing",
    "SlackForWideScrew",
    "SlackForWideShunts",
    "SlackWhileStraightening",
    "demonstration_policy",
    "make_demonstration",
]
