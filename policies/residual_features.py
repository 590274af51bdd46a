"""What a residual observes: one ordered registry of observation features.

A residual's observation is the concatenation, in :data:`FEATURES` order, of the features its
:class:`~policies.residual_spec.ResidualSpec` includes. The registry is the only place that knows
a feature's size, bounds, scaling and position, so the observation space
(:func:`observation_space`), the layout (:func:`layout`), the vector itself (:func:`join`, from
each feature's :meth:`Feature.encode`) and the named view of it (:class:`ResidualView`,
``spec.view(obs).tool_offset``) cannot disagree. The order and values are those every shipped
model was trained on: a new feature goes at its place in the tuple, and off by default.

{table}
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
from gymnasium import spaces

from avsi_gym.envs.observation import OBS_DIM, OBS_LAYOUT, observation_bounds
from avsi_gym.motion import ARM_ACTION_DIM
from avsi_gym.policy_context import SENSOR_NAMES, SIMULATOR_SENSORS
from avsi_gym.scene.spec import MM

if TYPE_CHECKING:
    from policies.residual_spec import ResidualSpec

FEATURE_SCALE = 0.01
"""Lengths in the residual observation are in centimetres: millimetre-scale
differences in metres are too small for an MLP's inputs."""
RELATIVE_FIELDS = ("grasp_point", "fixed_point_1", "fixed_point_2", "psm1_position", "psm2_position")
"""Base-observation points the residual sees relative to the fitted rim centre."""
LENGTH_FIELDS = ("rim_centre", "rim_radius", "shunt_od", *RELATIVE_FIELDS)
"""Base-observation lengths the residual sees in centimetres."""
FORCE_SCALE = 10.0
"""Grip forces are in units of 10 N: PSM1's jaw holds the rim up to 7 N (``ArmSpec.grip_force``)."""
FORCE_BOUND = 5.0
"""Upper bound of a scaled force in the observation space (50 N)."""
PLAN_FIELDS = ("dilate", "screw")
"""The controller's plan, 1 or 0 each: whether this episode dilates and whether it screws (Table I's ablations)."""
TOOL_OFFSET_BOUND = 1.0
"""Bound of each measured calibration-error entry in the observation space, cm (10 mm; the errors are about 1 mm)."""
PATH_OFFSET_LIMIT = 5.0 * MM
"""With ``accumulate``: how far, m, the residual may move an arm's path from the scripted one."""
N_OFFSET_AXES = 3
"""Per driven arm, the path offset (world x, y, z)."""
DRIVEN_ARMS = ("psm1", "psm2")
"""The arms a residual drives, in action order: a one-arm (dilation) residual drives PSM1."""


def encode_base(obs: np.ndarray) -> np.ndarray:
    """The base AVSI observation rows as the residual sees them: points relative to the fitted
    rim centre, lengths in centimetres (float64; the input is not changed)."""
    o = np.array(obs, dtype=np.float64, ndmin=2)
    a0, a1 = OBS_LAYOUT["rim_centre"]
    centre = o[:, a0:a1].copy()
    for name in RELATIVE_FIELDS:
        b0, b1 = OBS_LAYOUT[name]
        o[:, b0:b1] -= centre
    for name in LENGTH_FIELDS:
        b0, b1 = OBS_LAYOUT[name]
        o[:, b0:b1] /= FEATURE_SCALE
    return o


def _base_bounds(size: int) -> tuple[np.ndarray, np.ndarray]:
    low, high = observation_bounds()
    for name in RELATIVE_FIELDS:  # a difference of two bounded points
        b0, b1 = OBS_LAYOUT[name]
        low[b0:b1], high[b0:b1] = -2.0, 2.0
    for name in LENGTH_FIELDS:
        b0, b1 = OBS_LAYOUT[name]
        low[b0:b1] /= FEATURE_SCALE
        high[b0:b1] /= FEATURE_SCALE
    return low, high


def _rows(raw: np.ndarray) -> np.ndarray:
    return np.array(raw, dtype=np.float64, ndmin=2)


def _scaled(scale: float) -> Callable[[np.ndarray], np.ndarray]:
    return lambda raw: _rows(raw) / scale


def _bounded(lo: float, hi: float) -> Callable[[int], tuple[np.ndarray, np.ndarray]]:
    return lambda size: (np.full(size, lo, dtype=np.float64), np.full(size, hi, dtype=np.float64))


@dataclass(frozen=True)
class Feature:
    """One block of the residual observation."""

    name: str
    """Its attribute in :class:`ResidualView` and its key in :func:`join`."""
    option: str | None
    """The residual option (metadata key) that includes it; None: always included."""
    size: int
    """Entries (per driven arm when ``per_arm``)."""
    per_arm: bool
    unit: str
    meaning: str
    source: str
    scale: float
    """Observation units per SI unit are ``1 / scale`` (:meth:`ResidualView.si` multiplies back)."""
    encode: Callable[[np.ndarray], np.ndarray]
    """Raw rows (SI units: m, N, 0/1) -> observation rows (float64)."""
    bounds: Callable[[int], tuple[np.ndarray, np.ndarray]]
    """Size -> (low, high) of the observation space."""
    sensor: str | None = None
    """The sensor that measures it (one of ``avsi_gym.policy_context.SENSOR_NAMES``), if any:
    a residual step asks its context for it, so a model's needs are checked against what the
    context provides."""
    needs: str = ""
    """What a policy observing it needs, in words (the loader's refusal names it)."""

    def __post_init__(self) -> None:
        if self.sensor is not None and self.sensor not in SENSOR_NAMES:
            raise ValueError(f"feature {self.name}: unknown sensor {self.sensor!r} (they are {', '.join(SENSOR_NAMES)})")

    def entries(self, n_arms: int) -> int:
        return self.size * n_arms if self.per_arm else self.size


FEATURES: tuple[Feature, ...] = (
    Feature("base", None, OBS_DIM, False, "cm (lengths)",
            "the base env's observation, with `grasp_point`, `fixed_point_*` and `psm*_position` minus `rim_centre`",
            "the base env", FEATURE_SCALE, encode_base, _base_bounds),
    Feature("scripted_action", None, ARM_ACTION_DIM, True, "[-1, 1]",
            "the scripted action the residual will be added to (every dimension of the driven arms)",
            "`ScriptedPolicy.predict`, clipped to [-1, 1]", 1.0, _rows, _bounded(-1.0, 1.0)),
    Feature("forces", "observe_forces", 2, False, "10 N",
            "force on PSM1's grasp of the rim (0 when not holding; it slips above 7 N), then on PSM2's grip of the shunt",
            "sensor `grip_forces`", FORCE_SCALE, _scaled(FORCE_SCALE), _bounded(0.0, FORCE_BOUND),
            sensor="grip_forces", needs="grip forces"),
    Feature("plan", "observe_plan", len(PLAN_FIELDS), False, "-",
            "1 if this episode's controller dilates, 1 if it screws (else 0; Table I's ablations)",
            "`plan_features`", 1.0, _rows, _bounded(0.0, 1.0)),
    Feature("tool_offset", "observe_tool_offset", 3, False, "cm",
            "PSM2's calibration error (`p_seen - p_believed` of the shunt, world x, y, z), measured once at the "
            "episode's start (0 if the shunt was not seen; with a tracker's error, its `best_estimate`)",
            "sensor `tool_offset`", FEATURE_SCALE, _scaled(FEATURE_SCALE),
            _bounded(-TOOL_OFFSET_BOUND, TOOL_OFFSET_BOUND), sensor="tool_offset",
            needs="PSM2's measured tool offset"),
    Feature("jaw_offset", "observe_jaw_offset", 3, False, "cm",
            "PSM1's calibration error (`p_seen - p_believed` of its jaw, world x, y, z), as the camera saw it at the "
            "episode's start (0 if not seen; with a tracker's error, its `best_estimate`)",
            "sensor `jaw_offset`", FEATURE_SCALE, _scaled(FEATURE_SCALE),
            _bounded(-TOOL_OFFSET_BOUND, TOOL_OFFSET_BOUND), sensor="jaw_offset",
            needs="PSM1's measured jaw offset"),
    Feature("path_offset", "accumulate", N_OFFSET_AXES, True, "cm",
            "each driven arm's path offset (world x, y, z), PSM1's first", "`PathOffsets`", FEATURE_SCALE,
            _scaled(FEATURE_SCALE), _bounded(-PATH_OFFSET_LIMIT / FEATURE_SCALE, PATH_OFFSET_LIMIT / FEATURE_SCALE)),
)  # fmt: skip
"""Every feature a residual can observe, in observation order."""
FEATURE_BY_NAME: dict[str, Feature] = {f.name: f for f in FEATURES}
OBSERVABLE: tuple[str, ...] = tuple(f.name for f in FEATURES if f.option and f.option.startswith("observe_"))
"""The features a spec chooses to observe (``ResidualSpec.observe``); the path offset follows ``accumulate``."""


def included(spec: ResidualSpec) -> tuple[Feature, ...]:
    """The features of ``spec``'s observation, in order."""
    return tuple(f for f in FEATURES if f.option is None or spec.option(f.option))


def sensors_needed(spec: ResidualSpec) -> tuple[str, ...]:
    """The sensor names ``spec``'s observation reads, in feature order, then ``shunt_grasp`` when
    its controller is tracked (what its context must provide)."""
    observed = tuple(f.sensor for f in included(spec) if f.sensor)
    return observed + (("shunt_grasp",) if spec.scripted_config.tracked else ())


def privileged_in_simulator(spec: ResidualSpec) -> tuple[str, ...]:
    """The sensors ``spec`` needs whose simulator implementation is privileged
    (``avsi_gym.policy_context.SIMULATOR_SENSORS``): a model trained on them learned from
    what only the simulator measures, and a robot needs another implementation of each."""
    return tuple(n for n in sensors_needed(spec) if SIMULATOR_SENSORS[n].privileged)


def layout(spec: ResidualSpec) -> dict[str, slice]:
    """Feature name -> its slice of ``spec``'s observation."""
    out, start = {}, 0
    for feature in included(spec):
        stop = start + feature.entries(spec.n_arms)
        out[feature.name] = slice(start, stop)
        start = stop
    return out


def observation_size(spec: ResidualSpec) -> int:
    return sum(f.entries(spec.n_arms) for f in included(spec))


def observation_space(spec: ResidualSpec) -> spaces.Box:
    """The bounds of ``spec``'s observation (float64)."""
    bounds = [f.bounds(f.entries(spec.n_arms)) for f in included(spec)]
    low = np.concatenate([b[0] for b in bounds])
    high = np.concatenate([b[1] for b in bounds])
    return spaces.Box(low, high, dtype=np.float64)


def join(spec: ResidualSpec, parts: Mapping[str, np.ndarray]) -> np.ndarray:
    """``spec``'s observation rows from each included feature's rows (observation units):
    the inverse of :meth:`ResidualSpec.view`. A missing, extra or wrongly sized part is a ``ValueError``."""
    features = included(spec)
    names = [f.name for f in features]
    if sorted(parts) != sorted(names):
        raise ValueError(f"a residual observation of this spec joins {names}, got {sorted(parts)}")
    rows = [np.array(parts[f.name], dtype=np.float64, ndmin=2) for f in features]
    n = max(len(r) for r in rows)
    rows = [np.broadcast_to(r, (n, r.shape[1])) for r in rows]  # a per-episode feature (the plan) spans the batch
    for feature, r in zip(features, rows):
        if r.shape[1] != feature.entries(spec.n_arms):
            raise ValueError(f"feature {feature.name} has {feature.entries(spec.n_arms)} entries here, got {r.shape[1]}")
    return np.concatenate(rows, axis=1)


def encode(spec: ResidualSpec, raw: Mapping[str, np.ndarray]) -> np.ndarray:
    """:func:`join` of each feature's :meth:`Feature.encode` of its raw rows (SI units)."""
    return join(spec, {name: FEATURE_BY_NAME[name].encode(value) for name, value in raw.items()})


class ResidualView:
    """Named, read-only access to residual observations of one spec (one row or a batch).

    ``view.tool_offset`` is that feature's entries (observation units, last axis);
    ``view.si("tool_offset")`` the same in SI units; ``view.base_field("shunt_od")`` one field
    of the base observation as the residual sees it; ``view.path_offset_of("psm2")`` one arm's path offset.
    """

    def __init__(self, spec: ResidualSpec, obs: np.ndarray) -> None:
        self._spec, self._obs, self._layout = spec, np.asarray(obs), layout(spec)
        if self._obs.shape[-1] != observation_size(spec):
            raise ValueError(f"a residual observation of this spec has {observation_size(spec)} entries, "
                             f"got {self._obs.shape[-1]}")  # fmt: skip

    def __getattr__(self, name: str) -> np.ndarray:
        if name.startswith("_"):
            raise AttributeError(name)
        try:
            where = self._layout[name]
        except KeyError:
            feature = FEATURE_BY_NAME.get(name)
            if feature is None:
                raise AttributeError(f"no residual observation feature {name!r} (they are {[f.name for f in FEATURES]})") from None
            raise AttributeError(f"this residual does not observe {name} ({feature.option}=False)") from None
        return self._obs[..., where]

    def si(self, name: str) -> np.ndarray:
        """Feature ``name`` in SI units (m, N, 0/1; the base feature's lengths only are scaled)."""
        return getattr(self, name) * FEATURE_BY_NAME[name].scale

    def base_field(self, name: str) -> np.ndarray:
        """Field ``name`` of the base observation (``OBS_LAYOUT``), as the residual sees it."""
        a, b = OBS_LAYOUT[name]
        return self.base[..., a:b]

    def path_offset_of(self, arm: str) -> np.ndarray:
        """``arm``'s path offset (world x, y, z, cm)."""
        k = DRIVEN_ARMS[: self._spec.n_arms].index(arm)
        return self.path_offset[..., k * N_OFFSET_AXES : (k + 1) * N_OFFSET_AXES]


def observation_table() -> str:
    """The residual observation's features as a Markdown table (registry order)."""
    rows = ["| feature (`view` name) | entries | included when | meaning | unit | source |",
            "|---|---|---|---|---|---|"]  # fmt: skip
    for f in FEATURES:
        entries = f"{f.size} per driven arm" if f.per_arm else str(f.size)
        when = "always" if f.option is None else f"`{f.option}`"
        rows.append(f"| `{f.name}` | {entries} | {when} | {f.meaning} | {f.unit} | {f.source} |")
    return "\n".join(rows) + "\n"


__doc__ = __doc__.format(table=observation_table())

__all__ = [
    "DRIVEN_ARMS",
    "FEATURES",
    "FEATURE_SCALE",
    "FORCE_BOUND",
    "FORCE_SCALE",
    "Feature",
    "N_OFFSET_AXES",
    "OBSERVABLE",
    "PATH_OFFSET_LIMIT",
    "PLAN_FIELDS",
    "ResidualView",
    "TOOL_OFFSET_BOUND",
    "encode",
    "encode_base",
    "included",
    "join",
    "layout",
    "observation_size",
    "observation_space",
    "observation_table",
    "privileged_in_simulator",
    "sensors_needed",
]
