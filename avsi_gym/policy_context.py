"""What a policy may know of the system it drives: the policy-facing context.

A policy is built for a :class:`PolicyContext`: the arms it drives, the scene spec it plans
with (the shunt's size, the arms' speeds and jaws), the control period, and the
:class:`Sensors` it may read beyond the observation vector. The simulator provides one
(:meth:`avsi_gym.envs.base.AVSIEnv.policy_context`), and so does the dVRK runner, from its
config and arms (:func:`avsi_gym.dvrk.runner.trial_context`). Why a context and not the env:
a policy that reads the env's internals only works where an env exists, and the hardware
side then has to fake one; with a context both sides state what they provide, and a policy
that needs more is refused when it is built, naming what it lacks.

Sensors have names (:data:`SENSOR_NAMES`) and each implementation says whether it is
*privileged*: it reads what only the simulator knows (its true state, its renderer's own
segmentation), so nothing built on it transfers as it is to a robot. The simulator's
implementations are :data:`SIMULATOR_SENSORS`:

{table}

A name is what a policy asks for, an implementation what a context provides: the camera tool
tracker (``tool_tracking="network"``, :mod:`avsi_gym.envs.tool_tracking`) is another,
non-privileged, implementation of ``tool_offset``, ``jaw_offset`` and ``shunt_grasp``
(:data:`TRACKER_SENSORS`), and a context that has it provides it under the same names. A
context that refuses privileged sensors (``allows_privileged`` False: the dVRK runner's)
refuses a policy needing one whose every implementation it knows of is privileged, by the
flag, naming it (:meth:`PolicyContext.refused`); one it merely lacks is named as missing.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field
from typing import Any, Protocol, runtime_checkable

import gymnasium as gym
import numpy as np

from avsi_gym.motion import ARM_ACTION_DIM
from avsi_gym.scene.spec import SceneSpec


@dataclass(frozen=True)
class SensorSpec:
    """One way of measuring something a policy may observe (an implementation's description)."""

    name: str
    """What a policy asks for (one of :data:`SENSOR_NAMES`)."""
    measures: str
    """What it gives, in words."""
    privileged: bool
    """True: it reads what only the simulator knows, so a robot cannot measure it this way."""
    how: str
    """How this implementation measures it, in words (refusals and docs quote it)."""

    def __post_init__(self) -> None:
        if self.name not in SENSOR_NAMES:
            raise ValueError(f"unknown sensor name {self.name!r}; they are {', '.join(SENSOR_NAMES)}")


SENSOR_NAMES: tuple[str, ...] = ("grip_forces", "tool_offset", "jaw_offset", "shunt_grasp", "calibration_error",
                                 "segmentation")  # fmt: skip
"""Every sensor a policy can ask a context for, by name."""

GRIP_FORCES = SensorSpec(
    "grip_forces", "(PSM1, PSM2): force, N, on PSM1's grasp of the rim and on PSM2's grip of the shunt", False,
    "the simulator's grasp forces, as each arm's estimated wrench reads them (`AVSIEnv.grip_forces`); "
    "a dVRK gives the same from each arm's measured_cf",
)  # fmt: skip
TOOL_OFFSET = SensorSpec(
    "tool_offset", "PSM2's calibration error (`ToolOffsetEstimate`, world, m), by the shunt in the camera", True,
    "render-and-compare on the renderer's own segmentation of the shunt (`AVSIEnv.measure_tool_offset`, "
    "`avsi_gym.perception.tool`): an upper bound of what a real tool tracker would give",
)  # fmt: skip
JAW_OFFSET = SensorSpec(
    "jaw_offset", "PSM1's calibration error (`ToolOffsetEstimate`, world, m), by its jaw in the camera at the start",
    True,
    "render-and-compare on the renderer's own segmentation of PSM1's jaw (`AVSIEnv.measure_jaw_offset`): "
    "an upper bound of what a real tool tracker would give",
)  # fmt: skip
SHUNT_GRASP = SensorSpec(
    "shunt_grasp", "where the shunt sits in PSM2's jaw (`ShuntGraspEstimate`: slide, shift, tilt in PSM2's tip frame)", True,
    "the simulator's own placement of the shunt (`AVSIEnv.measure_shunt_grasp` with `tool_tracking=\"renderer\"`)",
)  # fmt: skip
CALIBRATION_ERROR = SensorSpec(
    "calibration_error", "each arm's true calibration error (arm -> `p_actual - p_believed`, world, m)", True,
    "the simulator's own draw of the error (`AVSISim.arms[arm].calibration_offset`)",
)  # fmt: skip
SEGMENTATION = SensorSpec(
    "segmentation", "the paper's camera now, with the renderer's per-pixel labels (`CameraFrames`)", True,
    "the renderer's segmentation (`AVSIEnv.camera_frames`): no camera measures it",
)  # fmt: skip
SIMULATOR_SENSORS: dict[str, SensorSpec] = {
    s.name: s for s in (GRIP_FORCES, TOOL_OFFSET, JAW_OFFSET, SHUNT_GRASP, CALIBRATION_ERROR, SEGMENTATION)
}
"""The simulator's implementation of every sensor name (what the env's context provides)."""
assert tuple(SIMULATOR_SENSORS) == SENSOR_NAMES
_TRACKER_HOW = ("the camera tool tracker (`avsi_gym.envs.tool_tracking`): the tool network's segmentation of the "
                "camera's crops at the start, their structured-light depth with clear PVC's failures, render-and-compare "
                "from where the arms report they are")  # fmt: skip
TRACKER_SENSORS: dict[str, SensorSpec] = {
    "tool_offset": SensorSpec("tool_offset", "PSM2's calibration error (`ToolOffsetEstimate`, world, m), by its wrist "
                              "and shaft in the camera at the start", False, _TRACKER_HOW),
    "jaw_offset": SensorSpec("jaw_offset", JAW_OFFSET.measures, False, _TRACKER_HOW),
    "shunt_grasp": SensorSpec("shunt_grasp", SHUNT_GRASP.measures, False, _TRACKER_HOW + "; the shunt's silhouette"),
}  # fmt: skip
"""The camera tool tracker's implementations (an env with ``tool_tracking="network"`` provides them)."""


@dataclass(frozen=True)
class Sensor:
    """An implementation bound to its reader: calling it measures, now."""

    spec: SensorSpec
    read: Callable[[], Any] = field(compare=False)

    @property
    def name(self) -> str:
        return self.spec.name

    @property
    def privileged(self) -> bool:
        return self.spec.privileged

    def __call__(self) -> Any:
        return self.read()


@dataclass(frozen=True)
class Sensors:
    """A context's sensors, one per name; read-only, iterated in :data:`SENSOR_NAMES` order."""

    items: tuple[Sensor, ...] = ()

    def __post_init__(self) -> None:
        names = [s.name for s in self.items]
        if len(set(names)) != len(names):
            raise ValueError(f"one sensor per name, got {names}")
        object.__setattr__(self, "items", tuple(sorted(self.items, key=lambda s: SENSOR_NAMES.index(s.name))))

    def __contains__(self, name: object) -> bool:
        return any(s.name == name for s in self.items)

    def __getitem__(self, name: str) -> Sensor:
        for s in self.items:
            if s.name == name:
                return s
        raise KeyError(f"no sensor {name!r} here (there are: {', '.join(self.names) or 'none'})")

    def __iter__(self) -> Iterator[Sensor]:
        return iter(self.items)

    def __len__(self) -> int:
        return len(self.items)

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(s.name for s in self.items)

    @property
    def privileged(self) -> tuple[str, ...]:
        """The names of the privileged ones."""
        return tuple(s.name for s in self.items if s.privileged)

    def public(self) -> Sensors:
        """These without the privileged ones: what a robot could provide as well."""
        return Sensors(tuple(s for s in self.items if not s.privileged))


@dataclass(frozen=True)
class PolicyContext:
    """What a policy is built for: see the module docstring.

    ``provider`` names who provides it (refusals say what cannot provide a sensor);
    ``allows_privileged`` False makes a policy that needs a privileged sensor a refusal.
    """

    arms: tuple[str, ...]
    """The arms the policy drives, in action order (7 action entries each)."""
    scene: SceneSpec
    """The scene spec it plans with: the shunt (the env's or the trial's; a randomised episode's
    diameter is in the observation) and the arms' specs (speeds, jaws)."""
    control_dt: float
    """Seconds per step (per tick on a dVRK): the period the policy's speeds and dwell times are in."""
    sensors: Sensors = Sensors()
    provider: str = "the context"
    allows_privileged: bool = True

    def __post_init__(self) -> None:
        if not self.arms or any(a not in ("psm1", "psm2") for a in self.arms):
            raise ValueError(f"arms must be some of ('psm1', 'psm2'), got {self.arms!r}")
        if not self.control_dt > 0.0:
            raise ValueError(f"control_dt must be > 0 s, got {self.control_dt!r}")
        leaked = [n for n in self.sensors.privileged if not self.allows_privileged]
        if leaked:
            raise ValueError(f"{self.provider} refuses privileged sensors but was given {', '.join(leaked)}")

    @property
    def action_dim(self) -> int:
        """The width of the actions the policy answers with."""
        return ARM_ACTION_DIM * len(self.arms)

    @property
    def action_space(self) -> gym.spaces.Box:
        """The env's action space for these arms (``Box(-1, 1, (7 * arms,), float32)``)."""
        return gym.spaces.Box(-1.0, 1.0, shape=(self.action_dim,), dtype=np.float32)

    def refused(self, names: Iterable[str]) -> tuple[str, ...]:
        """Those of ``names`` this context refuses as privileged: its own implementation is
        privileged, or it has none and every implementation known (the simulator's, the camera
        tool tracker's) is, while it does not allow privileged sensors. A sensor the tracker
        could measure is missing, not refused."""
        names = tuple(names)
        if self.allows_privileged:
            return ()
        return tuple(n for n in names if all(spec.privileged for spec in _implementations(self, n)))

    def missing(self, names: Iterable[str]) -> tuple[str, ...]:
        """Those of ``names`` this context has no implementation of and does not refuse."""
        names = tuple(names)
        refused = set(self.refused(names))
        return tuple(n for n in names if n not in self.sensors and n not in refused)

    def privileged_among(self, names: Iterable[str]) -> tuple[str, ...]:
        """Those of ``names`` that this context provides by a privileged implementation."""
        return tuple(n for n in names if n in self.sensors and self.sensors[n].privileged)


def _implementations(context: PolicyContext, name: str) -> tuple[SensorSpec, ...]:
    """The context's own implementation of ``name``, or else every one known."""
    if name in context.sensors:
        return (context.sensors[name].spec,)
    return tuple(known[name] for known in (SIMULATOR_SENSORS, TRACKER_SENSORS) if name in known)


@runtime_checkable
class ProvidesPolicyContext(Protocol):
    """What provides a context: the AVSI envs (``AVSIEnv.policy_context``)."""

    def policy_context(self) -> PolicyContext: ...


def policy_context(env_or_context: PolicyContext | gym.Env | ProvidesPolicyContext) -> PolicyContext:
    """``env_or_context`` itself when it is a context, else the context its env provides
    (the base env's, under any wrappers: user code passes ``gym.make``'s env)."""
    if isinstance(env_or_context, PolicyContext):
        return env_or_context
    base = env_or_context.unwrapped if isinstance(env_or_context, gym.Env) else env_or_context
    if not isinstance(base, ProvidesPolicyContext):
        raise TypeError(f"a policy is built for a PolicyContext or an env that provides one (an AVSI env), "
                        f"got {type(env_or_context).__name__}")  # fmt: skip
    return base.policy_context()


def sensor_table() -> str:
    """:data:`SIMULATOR_SENSORS` as a Markdown table."""
    rows = ["| sensor | privileged | measures | how |", "|---|---|---|---|"]
    for s in SIMULATOR_SENSORS.values():
        rows.append(f"| `{s.name}` | {'yes' if s.privileged else 'no'} | {s.measures} | {s.how} |")
    return "\n".join(rows) + "\n"


__doc__ = __doc__.format(table=sensor_table())

__all__ = [
    "CALIBRATION_ERROR",
    "GRIP_FORCES",
    "JAW_OFFSET",
    "PolicyContext",
    "ProvidesPolicyContext",
    "SEGMENTATION",
    "SENSOR_NAMES",
    "SIMULATOR_SENSORS",
    "Sensor",
    "SensorSpec",
    "Sensors",
    "TOOL_OFFSET",
    "policy_context",
    "sensor_table",
]
