"""One residual step, shared by the residual env (``ResidualWrapper``) and a loaded model (``ResidualModelPolicy``).

:class:`ResidualStep` holds what a residual needs beside its weights: the scripted controller
it corrects, the path offsets it has built up (``accumulate``), the calibration errors measured
at the episode's start and the sensors it reads. Per control step:

1. :meth:`ResidualStep.control` runs the controller once on the base observation (it is
   stateful), shown each tip back on its scripted path, and keeps its action, clipped;
2. :meth:`ResidualStep.observe` is that, then the residual's observation
   (:mod:`policies.residual_features`);
3. :meth:`ResidualStep.act` turns the residual into the total action:
   ``clip(a_scripted + alpha * clip(r, -1, 1), -1, 1)``, with the deadband, and 0 outside the
   task's stages and the spec's ``act_in`` experiments (there the controller runs alone).

It works on one observation or a batch (rows); with measured offsets or grip forces, on one env.
It is built for a :class:`~avsi_gym.policy_context.PolicyContext` (an env gives its own): the
sensors its features need (``policies.residual_features``) come from the context's
``sensors``, so a residual needing what the context lacks or refuses is a
:class:`MissingSensor` when it is built, not an error mid-run.
"""

from __future__ import annotations

from collections.abc import Sequence

import gymnasium as gym
import numpy as np

from avsi_gym.envs.observation import OBS_LAYOUT, ObsView
from avsi_gym.motion import ARM_ACTION_DIM
from avsi_gym.policy_context import PolicyContext, Sensor, policy_context
from policies import residual_features as features
from policies.residual_features import N_OFFSET_AXES, PATH_OFFSET_LIMIT, PLAN_FIELDS
from policies.residual_spec import ResidualSpec
from policies.scripted import ScriptedConfig, ScriptedPolicy, episode_starts


class MissingSensor(ValueError):
    """The context (an env's, or the hardware runner's) cannot provide, or refuses, a sensor the residual observes."""


def compose(base: np.ndarray, residual: np.ndarray, alpha: np.ndarray) -> np.ndarray:
    """The total action ``clip(base + alpha * clip(residual, -1, 1), -1, 1)`` (float32)."""
    res = np.clip(np.asarray(residual, dtype=np.float32), -1.0, 1.0)
    return np.clip(np.asarray(base, dtype=np.float32) + alpha * res, -1.0, 1.0).astype(np.float32)


def expand_residual(residual: np.ndarray, dims: Sequence[int], n_action: int) -> np.ndarray:
    """A compact residual (the ``dims`` entries, on the last axis) as a full ``n_action``-wide one, 0 elsewhere."""
    r = np.asarray(residual, dtype=np.float32)
    full = np.zeros((*r.shape[:-1], n_action), dtype=np.float32)
    full[..., list(dims)] = r
    return full


def apply_deadband(residual: np.ndarray, deadband: float) -> np.ndarray:
    """``residual`` with every entry whose magnitude is below ``deadband`` set to exactly 0 (float32).

    Why: an actor's output is never exactly 0 (SAC's is the tanh of a learned mean),
    so a residual that has learned "nothing to correct here" still moves the arms by
    a hair, and near the shunt's release such hairs change outcomes either way. Inside
    the deadband the scripted controller runs alone, bit for bit."""
    r = np.asarray(residual, dtype=np.float32)
    return np.where(np.abs(r) < deadband, np.float32(0.0), r)


def plan_features(config: ScriptedConfig) -> np.ndarray:
    """The controller's plan as a residual with ``observe_plan`` sees it: one 0/1 per :data:`PLAN_FIELDS`."""
    return np.array([float(getattr(config, name)) for name in PLAN_FIELDS])


class PathOffsets:
    """A translation residual that moves the scripted path instead of being undone by it.

    The scripted controller steers each arm's tip toward its waypoints from the
    measured pose, so a per-step residual on a translation only nudges it: once the
    arm is near a waypoint the controller takes the correction back the next step,
    and the tip settles at most ``alpha * max_speed * control_dt`` (0.2 mm at the
    defaults) away from where the baseline puts it. With ``accumulate`` the
    translation residuals add up into an offset of the path, world frame: the
    controller is shown each tip at ``p_measured - offset`` (the nominal path) and
    the arm runs ``offset`` away from it. Each offset stays within
    :data:`PATH_OFFSET_LIMIT` of the scripted path. Rotations, and the jaws, stay per step.

    Holds one offset per arm per environment of a batch; ``arms`` are the driven
    arms in action order (7 action entries each, translation first).
    """

    def __init__(self, arms: Sequence[str], step_m: Sequence[float], limit: float = PATH_OFFSET_LIMIT) -> None:
        self.arms = tuple(arms)
        self.step_m = np.asarray(step_m, dtype=np.float64)  # metres per unit translation action, per arm
        self.limit = float(limit)
        self.offsets = np.zeros((0, len(self.arms), N_OFFSET_AXES))

    @classmethod
    def for_env(cls, env: PolicyContext | gym.Env, n_arms: int | None = None) -> PathOffsets:
        """Offsets for the first ``n_arms`` (default all) of the driven arms of ``env`` (a context, or an env's)."""
        context = policy_context(env)
        arms = context.arms[: n_arms or len(context.arms)]
        specs = {"psm1": context.scene.psm1, "psm2": context.scene.psm2}
        return cls(arms, [specs[a].max_speed * context.control_dt for a in arms])

    def start(self, starting: np.ndarray) -> None:
        """Zero the offsets of the envs starting an episode (``starting``: one bool per env)."""
        starting = np.asarray(starting, dtype=bool).ravel()
        if len(self.offsets) != starting.size:
            self.offsets = np.zeros((starting.size, len(self.arms), N_OFFSET_AXES))
        self.offsets[starting] = 0.0

    def clear(self) -> None:
        """Forget every env's offset (the next :meth:`start` sizes the batch anew)."""
        self.offsets = np.zeros((0, len(self.arms), N_OFFSET_AXES))

    def nominal(self, obs: np.ndarray) -> np.ndarray:
        """The observation batch (rows) with each driven arm's tip moved back onto the scripted path."""
        out = np.array(obs, dtype=np.float64, ndmin=2)
        for k, arm in enumerate(self.arms):
            a, b = OBS_LAYOUT[f"{arm}_position"]
            out[:, a:b] -= self.offsets[:, k]
        return out

    def flat(self) -> np.ndarray:
        """The offsets, m, one row per env: (x, y, z) of each driven arm."""
        return self.offsets.reshape(len(self.offsets), len(self.arms) * N_OFFSET_AXES)

    def compose(self, base: np.ndarray, residual: np.ndarray, alpha: np.ndarray) -> np.ndarray:
        """The total action batch: :func:`compose` for rotations and jaws; the translation
        residuals grow the offsets (bounded) and the total carries the step that does so."""
        base = np.array(base, dtype=np.float32, ndmin=2)
        residual = np.array(residual, dtype=np.float32, ndmin=2)
        scaled = alpha * np.clip(residual, -1.0, 1.0)
        total = compose(base, residual, alpha)
        for k in range(len(self.arms)):
            t = slice(k * ARM_ACTION_DIM, k * ARM_ACTION_DIM + 3)
            wanted = self.offsets[:, k] + scaled[:, t] * self.step_m[k]
            norm = np.linalg.norm(wanted, axis=1, keepdims=True)
            wanted *= np.minimum(1.0, self.limit / np.maximum(norm, 1e-12))
            step = (wanted - self.offsets[:, k]) / self.step_m[k]
            total[:, t] = np.clip(base[:, t] + step, -1.0, 1.0)
            self.offsets[:, k] += (total[:, t] - base[:, t]) * self.step_m[k]  # what was sent, after the clip
        return total


def sensors(spec: ResidualSpec, env: PolicyContext | gym.Env, source: str = "the residual") -> dict[str, Sensor]:
    """Feature name -> the sensor of the context (``env``'s, or ``env`` itself) that measures it,
    for every measured feature ``spec`` observes (grip forces, measured offsets). One
    :class:`MissingSensor` names everything the context lacks or refuses as privileged."""
    context = policy_context(env)
    wanted = [f for f in features.included(spec) if f.sensor]
    names = [f.sensor for f in wanted]
    refused, missing = context.refused(names), context.missing(names)
    if refused or missing:
        raise MissingSensor(_missing_message(spec, wanted, refused, missing, context.provider, source))
    return {f.name: context.sensors[f.sensor] for f in wanted}


def _listed(items: Sequence[str], last: str = "and") -> str:
    return items[0] if len(items) == 1 else f"{', '.join(items[:-1])} {last} {items[-1]}"


def _missing_message(spec: ResidualSpec, wanted: list, refused: Sequence[str], missing: Sequence[str],
                     provider: str, source: str) -> str:  # fmt: skip
    """Everything the residual observes, and all of it that ``provider`` lacks or refuses, in one sentence."""
    lacking = [f for f in wanted if f.sensor in (*refused, *missing)]
    why = []
    if missing:
        why.append(f"it has no sensor {' or '.join(missing)}")
    if refused:
        plural = len(refused) > 1
        why.append(f"{_listed(list(refused))} {'are privileged sensors' if plural else 'is a privileged sensor'}: only the "
                   f"simulator measures {'them' if plural else 'it'}, and it refuses privileged sensors")  # fmt: skip
    hints = []
    if "grip_forces" in missing:
        hints.append("avsi-dvrk run reads grip forces from the arms' measured_cf")
    if any(n.endswith("_offset") for n in (*refused, *missing)):
        hints.append("the camera tool tracker measures both offsets (an env's tool_tracking='network', avsi-dvrk run's "
                     "DvrkToolTracker)")
    return (f"{source}: the model observes {_listed([f.needs for f in wanted])}, and {provider} cannot provide "
            f"{_listed([f.needs for f in lacking], 'or')} ({'; '.join(why)}); {'; '.join(hints)}")  # fmt: skip


class ResidualStep:
    """The scripted controller, the path offsets and the measurements of one residual, and its step (module docstring).

    ``spec``: the residual; ``env``: the context it is built for (or an env, for its context),
    the first ``spec.n_arms`` of whose arms it corrects; ``config``: the controller's
    tuning (default: the spec's ``scripted_config``). ``sensors``: feature name -> the
    context's sensor that measures it.
    """

    def __init__(self, spec: ResidualSpec, env: PolicyContext | gym.Env, config: ScriptedConfig | None = None,
                 source: str = "the residual") -> None:  # fmt: skip
        self.spec, self.context, self.source = spec, policy_context(env), source
        self.alpha = spec.alpha_array
        self.sensors = sensors(spec, self.context, source)
        self.path = PathOffsets.for_env(self.context, spec.n_arms) if spec.accumulate else None
        self.set_config(config or spec.scripted_config)
        self.measured: dict[str, np.ndarray] = {}  # measured offsets, by feature, on each episode's first observation
        self.base_action = np.zeros((1, self.context.action_dim), dtype=np.float32)
        self.residual = np.zeros((1, len(spec.action_dims)), dtype=np.float32)  # the last residual applied, gated
        self._obs = self._starting = self._in_stage = None

    def set_config(self, config: ScriptedConfig) -> None:
        """Correct a controller of this tuning from the next episode on (Table I's ablations)."""
        try:
            self.scripted = ScriptedPolicy.for_env(self.context, config)
        except ValueError as exc:  # a tracked controller without the camera tool tracker
            raise MissingSensor(f"{self.source}: its controller is tracked: {exc}") from None

    @property
    def privileged_sensors(self) -> tuple[str, ...]:
        """The sensors this step reads that its context provides by a privileged implementation
        (empty: nothing it observes is the simulator's alone)."""
        observed = self.context.privileged_among(s.name for s in self.sensors.values())
        return observed + tuple(n for n in self.scripted.privileged_sensors if n not in observed)

    @property
    def acting(self) -> bool:
        """Whether the residual acts in the experiment the controller runs (``act_in``)."""
        return self.spec.acts_in(self.scripted.config)

    def reset(self) -> None:
        """Forget the episode: the controller's plan, the offsets and the measurements."""
        self.scripted.reset()
        self.measured = {}
        if self.path is not None:
            self.path.clear()

    def control(self, base_obs: np.ndarray, episode_start=None) -> np.ndarray:
        """The scripted action for these base observations (rows or one), clipped, kept for :meth:`act`.
        ``episode_start``: SB3's per-env flags (None: an observation at elapsed time 0 starts one)."""
        obs = np.asarray(base_obs, dtype=np.float64)
        batch = obs[None] if obs.ndim == 1 else obs
        starting = episode_starts(batch, episode_start)
        scripted_obs = batch
        if self.path is not None:
            self.path.start(starting)
            scripted_obs = self.path.nominal(batch)  # the controller sees each tip back on its path
        action, _ = self.scripted.predict(scripted_obs, episode_start=starting, deterministic=True)
        self.base_action = np.clip(action, -1.0, 1.0).astype(np.float32)
        self._obs, self._starting = batch, starting
        # Outside its task's stages a residual adds nothing (one learned on Insertion-v0 in a full trial's dilation).
        self._in_stage = np.array([ObsView(o).stage_name in self.spec.stages for o in batch])
        return self.base_action[0] if obs.ndim == 1 else self.base_action

    def observe(self, base_obs: np.ndarray, episode_start=None) -> np.ndarray:
        """:meth:`control`, then what the residual sees (one row or rows, as ``base_obs``)."""
        self.control(base_obs, episode_start)
        res_obs = self.features()
        return res_obs[0] if np.ndim(base_obs) == 1 else res_obs

    def features(self) -> np.ndarray:
        """The residual observation rows of the last :meth:`control`'s observations."""
        batch, spec = self._obs, self.spec
        raw = {"base": batch, "scripted_action": self.base_action[:, : spec.n_action]}
        if "tool_offset" in self.sensors or "jaw_offset" in self.sensors:
            raw.update(self._measure())  # first, as the wrapper always did (a render; nothing in the physics changes)
        if "forces" in self.sensors:
            self._one_env("observes grip forces")
            raw["forces"] = np.array([self.sensors["forces"]()])
        if "plan" in spec.observe:
            raw["plan"] = plan_features(self.scripted.config)  # the episode's: it changes only with the config
        if self.path is not None:
            raw["path_offset"] = self.path.flat()
        return features.encode(spec, raw)

    def _measure(self) -> dict[str, np.ndarray]:
        """The calibration errors observed, measured once per episode on its first observation (PSM2's, then PSM1's)."""
        self._one_env("observes measured tool offsets")
        if not self.measured or self._starting[0]:
            self.measured = {name: self.sensors[name]().best_estimate[None]
                             for name in ("tool_offset", "jaw_offset") if name in self.sensors}  # fmt: skip
        return self.measured

    def _one_env(self, what: str) -> None:
        if len(self._obs) != 1:
            raise ValueError(f"{self.source}: a residual that {what} drives one env, got a batch of {len(self._obs)}")

    def gate(self, residual: np.ndarray) -> np.ndarray:
        """``residual`` (compact rows) clipped, with the deadband, and 0 where the residual does not act."""
        res = apply_deadband(np.clip(np.asarray(residual, dtype=np.float32), -1.0, 1.0), self.spec.deadband)
        acting = self._in_stage & self.acting
        return np.where(acting[:, None], res, np.float32(0.0))

    def act(self, residual: np.ndarray) -> np.ndarray:
        """The total action for the last :meth:`control`: the controller's plus the gated, scaled
        residual (compact, ``spec.action_dims``), one row or rows as the residual."""
        single = np.ndim(residual) == 1
        res = self.gate(np.array(residual, dtype=np.float32, ndmin=2))
        self.residual = res  # what was applied (the wrapper's info)
        full = expand_residual(res, self.spec.action_dims, self.spec.n_action)
        base = self.base_action
        n = self.spec.n_action  # a one-arm residual drives the first arm of a two-arm env
        total = base.copy()
        if self.path is not None:
            total[:, :n] = self.path.compose(base[:, :n], full, self.alpha)
        else:
            total[:, :n] = compose(base[:, :n], full, self.alpha)
        return total[0] if single else total

    def measured_offsets(self) -> np.ndarray | None:
        """The measured calibration errors (m) in observation order, rows; None before any or without any."""
        if not self.measured:
            return None
        return np.concatenate([self.measured[n] for n in ("tool_offset", "jaw_offset") if n in self.measured], axis=1)


__all__ = ["MissingSensor", "PathOffsets", "ResidualStep", "apply_deadband", "compose", "expand_residual",
           "plan_features", "sensors"]  # fmt: skip
