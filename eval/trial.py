"""One Table I trial: a cell of the table, a seed, a policy -> what happened.

This module is the single place where an evaluation builds an env and rolls a
policy through one episode; ``table1``, ``video`` and ``bench`` all call it.
"""

from __future__ import annotations

import zlib
from dataclasses import MISSING, asdict, dataclass, fields

from policies import scripted

EXPERIMENTS: tuple[str, ...] = tuple(scripted.EXPERIMENTS)
"""Table I's experiments, in its order (``policies.scripted.EXPERIMENTS`` says what each runs)."""


@dataclass(frozen=True)
class Cell:
    """One row of the paper's Table I."""

    experiment: str  # one of EXPERIMENTS
    vessel_angle_deg: float
    shunt_od_mm: float

    @property
    def key(self) -> str:
        return f"{self.experiment}/{self.vessel_angle_deg:g}deg/{self.shunt_od_mm:g}mm"


TABLE1_CELLS: tuple[Cell, ...] = (
    Cell("no_dilation", 0, 8),
    Cell("no_dilation", 0, 14),
    Cell("dilation_only", 0, 8),
    Cell("dilation_only", 0, 14),
    Cell("dilation_screw", 0, 8),
    Cell("dilation_screw", 0, 14),
    Cell("dilation_screw", 15, 8),
    Cell("dilation_screw", 15, 14),
    Cell("dilation_screw", 30, 8),
    Cell("dilation_screw", 30, 14),
)


def trial_seed(base_seed: int, cell: Cell, index: int) -> int:
    """Seed of trial ``index`` of ``cell``: stable across runs, machines and Python versions."""
    return (zlib.crc32(f"{base_seed}|{cell.key}|{index}".encode()) ^ (base_seed * 0x9E3779B1)) & 0x7FFFFFFF


@dataclass(frozen=True)
class TrialResult:
    experiment: str
    vessel_angle_deg: float
    shunt_od_mm: float
    seed: int
    is_success: bool
    failure_mode: str | None  # "D", "S" or None
    trial_time_s: float
    peak_strain: float
    sim_unstable: bool
    steps: int
    wall_time_s: float
    rim_found: bool = True  # perception found the rim at the start of the trial
    enclosed_fraction: float | None = None  # share of the shunt's leading rim inside the vessel (None: not judged)
    outside_azimuth_deg: float | None = None  # where it sticks out about the vessel axis, 0 = the rim's high side
    shunt_off_axis_m: float | None = None  # the shunt's final distance from the vessel axis (beyond ~0.01: off the vessel)

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict) -> TrialResult:
        """Inverse of ``to_dict`` (a journal line read back); ValueError names a missing or
        mistyped field, so a damaged record is never taken for a trial."""
        if not isinstance(data, dict):
            raise ValueError(f"a trial result is a JSON object, got {type(data).__name__}")
        kept = {}
        for f in fields(cls):
            if f.name not in data:
                if f.default is MISSING:
                    raise ValueError(f"field {f.name!r} is missing")
                continue
            kept[f.name] = _checked(f.name, data[f.name], _FIELD_TYPES[f.name])
        if kept.get("failure_mode") not in (None, "D", "S"):
            raise ValueError(f"field 'failure_mode' is {kept['failure_mode']!r}, not 'D', 'S' or null")
        return cls(**kept)


_FIELD_TYPES: dict[str, tuple[type, ...]] = {
    "experiment": (str,), "vessel_angle_deg": (int, float), "shunt_od_mm": (int, float), "seed": (int,),
    "is_success": (bool,), "failure_mode": (str, type(None)), "trial_time_s": (int, float),
    "peak_strain": (int, float), "sim_unstable": (bool,), "steps": (int,), "wall_time_s": (int, float),
    "rim_found": (bool,), "enclosed_fraction": (int, float, type(None)), "outside_azimuth_deg": (int, float, type(None)),
    "shunt_off_axis_m": (int, float, type(None)),
}  # fmt: skip


def _checked(name: str, value: object, types: tuple[type, ...]) -> object:
    # bool is an int subclass: true must not pass for a seed, nor 1 for a success.
    if isinstance(value, bool) != (bool in types) or not isinstance(value, types):
        raise ValueError(f"field {name!r} is {value!r}, not of type {'/'.join(t.__name__ for t in types)}")
    return value


def make_policy(policy: str, env, experiment: str):
    """The scripted baseline, or a trained residual model (a ``.zip`` path or a shipped
    name, see ``policies.loading``) on top of it, with the cell's ablation either way.

    Both take the plain env's observations and return its actions, so the trial
    runs the same env whatever the policy.
    """
    from policies.loading import load_policy

    return load_policy(policy, env, scripted.experiment_config(experiment))


PRESETS: dict[str, dict[str, str]] = {"paper": {}, "robot": {"shunt_grasp": "handoff"}}
"""Env options of each Table I preset: ``paper`` the paper's conditions; ``robot`` the shunt placed in
PSM2's jaw as a hand-off leaves it, unknown to the controller (``docs/tool_tracking.md``)."""


def env_options(policy: str, preset: str = "paper") -> dict[str, str]:
    """The env options of a trial of ``policy`` under ``preset``, with those its sensors need
    (``policies.loading.sensing_options``: the tracked controller's and a model's camera tool
    tracker). The scene and its draws are the same whatever they are: the tracker's own generator
    is drawn last at reset, so trials of any two policies on one seed stay paired."""
    from policies.loading import sensing_options

    if preset not in PRESETS:
        raise ValueError(f"unknown preset {preset!r}; they are {', '.join(PRESETS)}")
    return {**PRESETS[preset], **sensing_options(policy)}


def make_env(cell: Cell, perception: str = "unet", render_mode: str | None = None, **kwargs):
    import gymnasium as gym

    import avsi_gym  # noqa: F401  (registers the envs)

    return gym.make(
        "AVSI/ShuntInsertion-v0",
        shunt_od_mm=cell.shunt_od_mm,
        vessel_angle_deg=cell.vessel_angle_deg,
        perception=perception,
        render_mode=render_mode,
        **kwargs,
    )


def run_episode(env, policy, seed: int, on_step=None) -> tuple[dict, int]:
    """Roll ``policy`` through one episode; returns the final info and the step count."""
    obs, info = env.reset(seed=seed)
    episode_start = True
    steps = 0
    while True:
        action, _ = policy.predict(obs, episode_start=[episode_start], deterministic=True)
        episode_start = False
        obs, _, terminated, truncated, info = env.step(action)
        steps += 1
        if on_step is not None:
            on_step(env)
        if terminated or truncated:
            return info, steps


def run_trial(cell: Cell, seed: int, policy: str = "scripted", perception: str = "unet", preset: str = "paper") -> TrialResult:
    """One seeded Table I trial of ``cell`` (under ``preset``: :data:`PRESETS`)."""
    import time

    env = make_env(cell, perception, **env_options(policy, preset))
    try:
        agent = make_policy(policy, env, cell.experiment)
        start = time.perf_counter()
        info, steps = run_episode(env, agent, seed)
        wall = time.perf_counter() - start
    finally:
        env.close()
    return TrialResult(
        experiment=cell.experiment,
        vessel_angle_deg=cell.vessel_angle_deg,
        shunt_od_mm=cell.shunt_od_mm,
        seed=seed,
        is_success=bool(info["is_success"]),
        failure_mode=info["failure_mode"],
        trial_time_s=float(info["trial_time_s"]),
        peak_strain=float(info["peak_strain"]),
        sim_unstable=bool(info["sim_unstable"]),
        steps=steps,
        wall_time_s=wall,
        rim_found=bool(info.get("perception", {}).get("rim_found", True)),
        enclosed_fraction=_optional_float(info.get("outcome", {}).get("enclosed_fraction")),
        outside_azimuth_deg=_optional_float(info.get("outcome", {}).get("outside_azimuth_deg")),
        shunt_off_axis_m=_optional_float(info.get("outcome", {}).get("shunt_off_axis_m")),
    )


def _optional_float(value: object) -> float | None:
    return None if value is None else float(value)
