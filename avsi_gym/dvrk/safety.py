"""The safety layer between a policy and the arms: every command is checked, or none is sent.

A policy (scripted or learned) can output anything: NaN from a diverged
network, a pose in millimetres, a jump across the phantom. The layer sits
between it and the :class:`~avsi_gym.dvrk.arm.Arm` objects and forwards a
command only if every rule below passes for it; otherwise it logs the refusal
with the rule's name, holds **both** arms, latches (every later command is
refused too, rule ``tripped``, until :meth:`SafetyLayer.reset`) and raises
:class:`SafetyViolation`. Any other exception or Ctrl-C inside ``with layer:``
also holds both arms. There is no switch to turn it off: the runner's
``--dry-run`` swaps the arms, not the layer.

Rules, in the order they are checked (the first that fails refuses):

    tripped              an earlier refusal or failure latched the layer
    malformed            not a (4, 4) pose / a scalar jaw angle of numbers
    finite               NaN or inf anywhere in the command
    rigid                rotation not orthonormal, last row not [0, 0, 0, 1]
    clock                the run's clock failed, is not finite, or went backwards
    state_available      no state received from the arm yet
    measured_state       the measured state is unusable: tip pose not a finite rigid
                         transform, jaw angle, setpoint, force or stamps not finite
    fresh_state          last measured_cp older than ``stale_after_s``, or stamped
                         more than ``future_tolerance_s`` after the clock's now
    enabled, homed       the arm must be ENABLED and homed
    workspace            target tip position outside the arm's box (base frame)
    max_step_translation target further than ``max_step_m`` from the measured tip
    max_step_rotation    target rotated more than ``max_step_rad`` from the measured tip
    max_speed            target / previous accepted target distance over the time between them
    max_angular_speed    the same for the rotation
    jaw_limits           jaw angle outside [jaw_min_rad, jaw_max_rad]

Every limit is written so that NaN fails it (``not value <= limit``): a
comparison with NaN is False, so ``value > limit`` would let NaN through. Reading
an arm's state through :meth:`SafeArm.state` applies the state rules too
(``state_available``, ``measured_state``, ``clock``, the future half of
``fresh_state``), so a policy never sees a NaN pose or a state from the future.

Pure numpy, no ROS: property-testable with any :class:`Arm`.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import NoReturn

import numpy as np

from avsi_gym.dvrk.arm import Arm, ArmError, ArmState, ArmStateUnavailable, rigidity_problem, rotation_angle
from avsi_gym.validation import is_real

LOG = logging.getLogger(__name__)

DEG = math.pi / 180.0
MIN_SPEED_DT = 1e-3
"""Two commands closer in time than this are judged as this far apart, so a
repeated identical command is never refused for a division by ~0."""
FUTURE_TOLERANCE_S = 1e-3
"""How far after the clock's reading a state may be stamped. The arms stamp
``received`` on the run's own clock before the layer reads it, so on a sound
clock a state is never from the future; this allows only for rounding."""

RULES = (
    "tripped",
    "malformed",
    "finite",
    "rigid",
    "clock",
    "state_available",
    "measured_state",
    "fresh_state",
    "enabled",
    "homed",
    "workspace",
    "max_step_translation",
    "max_step_rotation",
    "max_speed",
    "max_angular_speed",
    "jaw_limits",
)


@dataclass(frozen=True, eq=False)
class ArmLimits:
    """Limits of one arm, in its base frame, SI units. Validated on construction."""

    workspace_min: np.ndarray  # (3,) m
    workspace_max: np.ndarray  # (3,) m
    max_step_m: float = 0.005
    max_step_rad: float = 10.0 * DEG
    max_speed_m_s: float = 0.05
    max_angular_speed_rad_s: float = 1.0
    jaw_min_rad: float = -20.0 * DEG
    jaw_max_rad: float = 60.0 * DEG

    def __post_init__(self) -> None:
        lo = np.asarray(self.workspace_min, dtype=np.float64)
        hi = np.asarray(self.workspace_max, dtype=np.float64)
        for name, v in (("workspace_min", lo), ("workspace_max", hi)):
            if v.shape != (3,) or not np.isfinite(v).all():
                raise ValueError(f"{name} must be 3 finite numbers (m), got {v.tolist()}")
        if not (lo < hi).all():
            raise ValueError(f"workspace_min must be below workspace_max on every axis, got {lo.tolist()} / {hi.tolist()}")
        object.__setattr__(self, "workspace_min", lo)
        object.__setattr__(self, "workspace_max", hi)
        for name in ("max_step_m", "max_step_rad", "max_speed_m_s", "max_angular_speed_rad_s"):
            value = getattr(self, name)
            if not (is_real(value) and math.isfinite(value) and value > 0):
                raise ValueError(f"{name} must be a positive finite number, got {value!r}")
        jaw = (self.jaw_min_rad, self.jaw_max_rad)
        if not all(is_real(v) and math.isfinite(v) for v in jaw) or not jaw[0] < jaw[1]:
            raise ValueError(f"jaw_min_rad must be below jaw_max_rad, got {self.jaw_min_rad} / {self.jaw_max_rad}")


class SafetyViolation(ArmError):
    """A command the safety layer refused; ``rule`` is one of :data:`RULES`."""

    def __init__(self, arm: str, command: str, rule: str, detail: str) -> None:
        super().__init__(f"{arm} {command} refused by rule {rule!r}: {detail}")
        self.arm, self.command, self.rule, self.detail = arm, command, rule, detail


@dataclass(frozen=True)
class Refusal:
    """One refused command, for the run log."""

    time: float  # the layer's clock, s
    arm: str
    command: str
    rule: str
    detail: str


@dataclass
class _Accepted:
    T: np.ndarray
    time: float


@dataclass
class _ArmRecord:
    arm: Arm
    limits: ArmLimits
    last_pose: _Accepted | None = None
    sent: list[tuple[str, object]] = field(default_factory=list)


class SafetyLayer:
    """Checks and forwards the commands of several arms; holds them all on any failure.

    ``clock`` must be the clock of the arms' :attr:`ArmState.received`
    (:func:`time.monotonic` for :class:`~avsi_gym.dvrk.crtk.CrtkArm`).
    Use the arms through :meth:`arm` and the run inside ``with layer:``.
    """

    def __init__(
        self,
        arms: Mapping[str, Arm],
        limits: Mapping[str, ArmLimits],
        stale_after_s: float,
        clock: Callable[[], float] = time.monotonic,
        future_tolerance_s: float = FUTURE_TOLERANCE_S,
    ) -> None:
        if set(arms) != set(limits):
            raise ValueError(f"arms {sorted(arms)} and limits {sorted(limits)} must name the same arms")
        for name, value in (("stale_after_s", stale_after_s), ("future_tolerance_s", future_tolerance_s)):
            if not (is_real(value) and math.isfinite(value) and value > 0):
                raise ValueError(f"{name} must be a positive finite number of seconds, got {value!r}")
        self._arms = {name: _ArmRecord(arms[name], limits[name]) for name in arms}
        self.stale_after_s = float(stale_after_s)
        self.future_tolerance_s = float(future_tolerance_s)
        self.clock = clock
        self.refusals: list[Refusal] = []
        self.tripped: str | None = None  # why the layer latched, None while armed
        self._last_now: float | None = None  # the latest clock reading: the clock must never go back

    # ---- public -----------------------------------------------------------

    def arm(self, name: str) -> SafeArm:
        """The checked view of arm ``name``: the only way commands should reach it."""
        if name not in self._arms:
            raise KeyError(f"no arm {name!r}; arms are {sorted(self._arms)}")
        return SafeArm(self, name)

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(self._arms)

    def limits(self, name: str) -> ArmLimits:
        return self._arms[name].limits

    def sent(self, name: str) -> list[tuple[str, object]]:
        """Every command forwarded to arm ``name``: (kind, pose or angle), in order."""
        return list(self._arms[name].sent)

    def hold_all(self, reason: str) -> None:
        """Hold every arm; never raises (a failing hold is logged and the next arm still held)."""
        LOG.warning("holding all arms: %s", reason)
        for name, rec in self._arms.items():
            try:
                rec.arm.hold()
            except Exception as exc:  # noqa: BLE001 - every arm must get its hold
                LOG.error("hold of %s failed: %s", name, exc)

    def trip(self, reason: str) -> None:
        """Latch the layer and hold every arm."""
        if self.tripped is None:
            self.tripped = reason
        self.hold_all(reason)

    def reset(self) -> None:
        """Re-arm after a refusal, deliberately (a person decided to go on). Speeds are
        judged afresh and the clock's next reading starts a new time base (a restarted
        simulator)."""
        LOG.warning("safety layer re-armed (was tripped: %s)", self.tripped)
        self.tripped = None
        self._last_now = None
        for rec in self._arms.values():
            rec.last_pose = None

    def __enter__(self) -> SafetyLayer:
        return self

    def __exit__(self, exc_type, exc, tb) -> bool:
        if exc_type is not None:
            self.trip(f"{exc_type.__name__}: {exc}")
        return False  # re-raise

    # ---- checks (pure: they send nothing) ---------------------------------

    def check_pose(self, name: str, command: str, T_base_tip: object) -> np.ndarray:
        """The command as a float (4, 4) array, or :class:`SafetyViolation`."""
        return self._checked_pose(name, command, T_base_tip)[0]

    def _checked_pose(self, name: str, command: str, T_base_tip: object) -> tuple[np.ndarray, float]:
        with np.errstate(over="ignore", invalid="ignore"):  # huge finite inputs are refused, not warned about
            return self._check_pose(name, command, T_base_tip)

    def _check_pose(self, name: str, command: str, T_base_tip: object) -> tuple[np.ndarray, float]:
        """The pose and the clock's reading it was judged at. Every test is written
        ``not value <= limit`` so that a NaN anywhere fails it."""
        rec = self._arms[name]
        T = self._as_pose(name, command, T_base_tip)
        state, now = self._checked_state(name, command, rec.arm)
        lim = rec.limits
        p = T[:3, 3]
        if not ((p >= lim.workspace_min).all() and (p <= lim.workspace_max).all()):
            self._fail(name, command, "workspace", f"tip {_mm(p)} mm outside the box {_mm(lim.workspace_min)}..{_mm(lim.workspace_max)} mm")
        step = float(np.linalg.norm(p - state.position))
        if not step <= lim.max_step_m:
            self._fail(name, command, "max_step_translation", f"{step * 1e3:.2f} mm from the measured tip > {lim.max_step_m * 1e3:.2f} mm")
        turn = rotation_angle(state.T_base_tip[:3, :3], T[:3, :3])
        if not turn <= lim.max_step_rad:
            self._fail(name, command, "max_step_rotation", f"{turn / DEG:.2f} deg from the measured tip > {lim.max_step_rad / DEG:.2f} deg")
        if rec.last_pose is not None:
            dt = max(now - rec.last_pose.time, MIN_SPEED_DT)  # now >= last_pose.time: the clock rule saw to it
            speed = float(np.linalg.norm(p - rec.last_pose.T[:3, 3])) / dt
            if not speed <= lim.max_speed_m_s:
                self._fail(name, command, "max_speed", f"{speed * 1e3:.1f} mm/s since the last command > {lim.max_speed_m_s * 1e3:.1f} mm/s")
            w = rotation_angle(rec.last_pose.T[:3, :3], T[:3, :3]) / dt
            if not w <= lim.max_angular_speed_rad_s:
                self._fail(name, command, "max_angular_speed", f"{w:.3f} rad/s since the last command > {lim.max_angular_speed_rad_s:.3f} rad/s")
        return T, now

    def check_jaw(self, name: str, command: str, angle: object) -> float:
        """The jaw angle as a float, or :class:`SafetyViolation`."""
        rec = self._arms[name]
        self._check_tripped(name, command)
        try:
            value = np.asarray(angle, dtype=np.float64)
        except (TypeError, ValueError) as exc:
            self._fail(name, command, "malformed", f"jaw angle {angle!r} is not a number ({exc})")
        if value.shape not in ((), (1,)):
            self._fail(name, command, "malformed", f"jaw angle must be a scalar, got shape {value.shape}")
        a = float(value.reshape(()))
        if not math.isfinite(a):
            self._fail(name, command, "finite", f"jaw angle {a}")
        self._checked_state(name, command, rec.arm)
        lim = rec.limits
        if not lim.jaw_min_rad <= a <= lim.jaw_max_rad:
            self._fail(name, command, "jaw_limits", f"{a / DEG:.1f} deg outside [{lim.jaw_min_rad / DEG:.1f}, {lim.jaw_max_rad / DEG:.1f}] deg")
        return a

    def checked_state(self, name: str, command: str = "state") -> ArmState:
        """Arm ``name``'s state if it is usable (available, finite, rigid, not from the future,
        on a clock that has not gone back), else a refusal that latches and holds both arms.
        Staleness and the arm's mode are left to the commands: a report may read an old state."""
        self._check_tripped(name, command)
        return self._usable_state(name, command, self._arms[name].arm)[0]

    # ---- forwarding (used by SafeArm) -------------------------------------

    def _send_pose(self, name: str, command: str, T_base_tip: object) -> None:
        rec = self._arms[name]
        T, now = self._checked_pose(name, command, T_base_tip)
        self._forward(name, command, T, lambda: getattr(rec.arm, command)(T))
        rec.last_pose = _Accepted(T, now)

    def _send_jaw(self, name: str, command: str, angle: object) -> None:
        rec = self._arms[name]
        a = self.check_jaw(name, command, angle)
        self._forward(name, command, a, lambda: getattr(rec.arm, command)(a))

    def _forward(self, name: str, command: str, value: object, send: Callable[[], None]) -> None:
        try:
            send()
        except BaseException as exc:
            self.trip(f"{name} {command} failed: {type(exc).__name__}: {exc}")
            raise
        self._arms[name].sent.append((command, value))

    # ---- helpers ----------------------------------------------------------

    def _as_pose(self, name: str, command: str, T_base_tip: object) -> np.ndarray:
        self._check_tripped(name, command)
        try:
            T = np.array(T_base_tip, dtype=np.float64)
        except (TypeError, ValueError) as exc:
            self._fail(name, command, "malformed", f"pose is not numeric ({exc})")
        if T.shape != (4, 4):
            self._fail(name, command, "malformed", f"pose must be (4, 4), got shape {T.shape}")
        if not np.isfinite(T).all():
            self._fail(name, command, "finite", f"pose has {int((~np.isfinite(T)).sum())} non-finite entries")
        problem = rigidity_problem(T)
        if problem:
            self._fail(name, command, "rigid", f"not a rigid transform: {problem}")
        return T

    def _now(self, name: str, command: str) -> float:
        """The clock's reading, refused (rule ``clock``) when it fails, is not finite or
        is earlier than the last reading: a restarted simulator or a replayed bag must not
        make an old state look fresh or two commands look far apart."""
        try:
            now = float(self.clock())
        except Exception as exc:  # noqa: BLE001 - any failure of the clock is a refusal
            self._fail(name, command, "clock", f"the clock failed: {type(exc).__name__}: {exc}")
        if not math.isfinite(now):
            self._fail(name, command, "clock", f"the clock reads {now}")
        if self._last_now is not None and not now >= self._last_now:
            self._fail(name, command, "clock", f"the clock went back {(self._last_now - now) * 1e3:.3f} ms (from {self._last_now:.6f} s to {now:.6f} s)")
        self._last_now = now
        return now

    def _read_then_now(self, name: str, command: str, arm: Arm) -> tuple[ArmState, float]:
        """The arm's state, then the clock's now, in that order: a state that arrived between a
        reading of the clock and the reading of the state would look stamped after ``now``, from
        the future, by up to one tick of a stepped clock (the sim-server's is 40 ms). The clock's
        rule is still judged before the state's (``RULES``' order)."""
        try:
            state: ArmState | ArmStateUnavailable = arm.state()
        except ArmStateUnavailable as exc:
            state = exc
        now = self._now(name, command)
        if isinstance(state, ArmStateUnavailable):
            self._fail(name, command, "state_available", str(state))
        return state, now

    def _usable_state(self, name: str, command: str, arm: Arm) -> tuple[ArmState, float]:
        state, now = self._read_then_now(name, command, arm)
        problem = state_problem(state)
        if problem:
            self._fail(name, command, "measured_state", problem)
        age = now - state.received
        if not -self.future_tolerance_s <= age:
            self._fail(name, command, "fresh_state", f"the measured state is stamped {-age * 1e3:.3f} ms after the clock's now (a state from the future)")
        return state, now

    def _checked_state(self, name: str, command: str, arm: Arm) -> tuple[ArmState, float]:
        state, now = self._usable_state(name, command, arm)
        age = now - state.received
        if not age <= self.stale_after_s:
            self._fail(name, command, "fresh_state", f"last measured_cp is {age * 1e3:.0f} ms old > {self.stale_after_s * 1e3:.0f} ms")
        if not state.enabled:
            self._fail(name, command, "enabled", f"arm is {state.operating_state}, not ENABLED")
        if not state.homed:
            self._fail(name, command, "homed", "arm is not homed")
        return state, now

    def _check_tripped(self, name: str, command: str) -> None:
        if self.tripped is not None:
            self._fail(name, command, "tripped", f"the safety layer stopped the run earlier ({self.tripped}); reset() to go on")

    def _fail(self, name: str, command: str, rule: str, detail: str) -> NoReturn:
        """Log the refusal, latch, hold every arm, raise."""
        refusal = Refusal(self._last_now if self._last_now is not None else math.nan, name, command, rule, detail)
        self.refusals.append(refusal)
        LOG.error("REFUSED %s %s by rule %s: %s", name, command, rule, detail)
        if rule != "tripped":
            self.trip(f"{name} {command} refused by rule {rule}")
        raise SafetyViolation(name, command, rule, detail)


def _finite_pose_problem(what: str, T: object) -> str | None:
    try:
        T = np.asarray(T, dtype=np.float64)
    except (TypeError, ValueError):
        return f"{what} is not numeric"
    if T.shape != (4, 4):
        return f"{what} has shape {T.shape}, not (4, 4)"
    if not np.isfinite(T).all():
        return f"{what} has {int((~np.isfinite(T)).sum())} non-finite entries"
    problem = rigidity_problem(T)
    return None if problem is None else f"{what} is not a rigid transform: {problem}"


def state_problem(state: ArmState) -> str | None:
    """Why a measured state cannot be trusted for a limit, or None. A zero quaternion on
    ``measured_cp`` arrives as a NaN rotation, a torn message as NaN or inf: each would
    make a limit compare with NaN, so each is refused here by name."""
    problem = _finite_pose_problem("measured tip pose", state.T_base_tip)
    if problem is None and state.T_base_setpoint is not None:
        problem = _finite_pose_problem("setpoint pose", state.T_base_setpoint)
    if problem:
        return problem
    values = {"jaw angle": state.jaw, "stamp": state.stamp, "received time": state.received}
    for what, value in values.items():
        if not (is_real(value) and math.isfinite(value)):
            return f"measured {what} is {value!r}, not a finite number"
    if state.force_base is not None:
        f = np.asarray(state.force_base)
        if f.shape != (3,) or not np.issubdtype(f.dtype, np.number) or not np.isfinite(f).all():
            return f"measured force {f.tolist()} is not 3 finite numbers"
    return None


def _mm(v: np.ndarray) -> str:
    return "[" + ", ".join(f"{x * 1e3:.4g}" for x in v) + "]"


class SafeArm(Arm):
    """One arm seen through its :class:`SafetyLayer`: motion is checked, the rest forwarded."""

    def __init__(self, layer: SafetyLayer, name: str) -> None:
        self._layer = layer
        self.name = name
        self._arm = layer._arms[name].arm

    def state(self) -> ArmState:
        """The arm's state, refused (latching, holding both arms) when it is unusable."""
        return self._layer.checked_state(self.name)

    def move_cp(self, T_base_tip: np.ndarray) -> None:
        self._layer._send_pose(self.name, "move_cp", T_base_tip)

    def servo_cp(self, T_base_tip: np.ndarray) -> None:
        self._layer._send_pose(self.name, "servo_cp", T_base_tip)

    def move_jaw(self, angle: float) -> None:
        self._layer._send_jaw(self.name, "move_jaw", angle)

    def servo_jaw(self, angle: float) -> None:
        self._layer._send_jaw(self.name, "servo_jaw", angle)

    def enable(self, timeout_s: float = 5.0) -> None:
        self._guarded(lambda: self._arm.enable(timeout_s), "enable")

    def home(self, timeout_s: float = 30.0) -> None:
        self._guarded(lambda: self._arm.home(timeout_s), "home")

    def hold(self) -> None:
        self._arm.hold()

    def _guarded(self, call: Callable[[], None], what: str) -> None:
        try:
            call()
        except BaseException as exc:
            self._layer.trip(f"{self.name} {what} failed: {type(exc).__name__}: {exc}")
            raise
