"""The :class:`~avsi_gym.dvrk.arm.Arm` interface over CRTK topics, on ROS 1 or ROS 2 (:mod:`avsi_gym.dvrk.ros`).

dVRK 2.x serves each arm under a namespace (``/PSM1``, ``/PSM2``)::

    measured_cp, setpoint_cp     robot -> us   geometry_msgs/PoseStamped (TransformStamped before dVRK 2.2)
    operating_state              robot -> us   crtk_msgs/OperatingState (state, is_homed, is_busy)
    jaw/measured_js              robot -> us   sensor_msgs/JointState (one angle, rad)
    measured_cf                  robot -> us   geometry_msgs/WrenchStamped (estimated tip wrench; optional)
    state_command                us -> robot   crtk_msgs/StringStamped ("enable", "home", ...)
    move_cp, servo_cp            us -> robot   as measured_cp
    jaw/move_jp, jaw/servo_jp    us -> robot   sensor_msgs/JointState
    hold                         us -> robot   std_msgs/Empty

The names and types are the same on ROS 2 (``geometry_msgs/msg/PoseStamped``, ...; dVRK 2.3+
builds its nodes for both). Every name and the ``_cp`` message type are configurable
(:class:`CrtkTopics`) for other dVRK releases. The state topics are read as ``stream``
(the newest sample matters), ``operating_state`` as ``latched`` (a dVRK latches it on ROS 1
and publishes it on change), commands are ``events``: see :mod:`avsi_gym.dvrk.ros`.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, fields
from typing import Any

import numpy as np

from avsi_gym.dvrk.arm import (
    ENABLED,
    Arm,
    ArmError,
    ArmState,
    ArmStateUnavailable,
    ArmTimeout,
    check_pose,
    matrix_to_quat_xyzw,
    quat_xyzw_to_matrix,
)
from avsi_gym.dvrk.ros import Bus

LOG = logging.getLogger(__name__)

CP_TYPES = ("PoseStamped", "TransformStamped")

@dataclass(frozen=True)
class CrtkTopics:
    """Where one arm's CRTK interface lives; names are relative to ``namespace``.

    ``hold`` or ``jaw_*`` set to ``None``: the release has no such topic
    (without ``jaw_measured_js`` the state's jaw is NaN, which the safety layer
    refuses as an unusable measured state: a trial needs the jaw).
    """

    namespace: str = "/PSM1"
    cp_type: str = "PoseStamped"
    operating_state_type: str = "crtk_msgs/OperatingState"
    string_stamped_type: str = "crtk_msgs/StringStamped"
    measured_cp: str = "measured_cp"
    setpoint_cp: str | None = "setpoint_cp"
    operating_state: str = "operating_state"
    state_command: str = "state_command"
    move_cp: str = "move_cp"
    servo_cp: str = "servo_cp"
    jaw_measured_js: str | None = "jaw/measured_js"
    measured_cf: str | None = "measured_cf"
    jaw_move_jp: str | None = "jaw/move_jp"
    jaw_servo_jp: str | None = "jaw/servo_jp"
    hold: str | None = "hold"

    def __post_init__(self) -> None:
        if self.cp_type not in CP_TYPES:
            raise ValueError(f"cp_type must be one of {CP_TYPES}, got {self.cp_type!r}")
        if not self.namespace.startswith("/"):
            raise ValueError(f"namespace must be absolute (start with '/'), got {self.namespace!r}")
        for name in ("operating_state_type", "string_stamped_type"):
            if "/" not in getattr(self, name):
                raise ValueError(f"{name} must be 'package/Type', got {getattr(self, name)!r}")

    def topic(self, field_name: str) -> str:
        """The full name of a topic, e.g. ``topic("jaw_move_jp") == "/PSM1/jaw/move_jp"``."""
        relative = getattr(self, field_name)
        if relative is None:
            raise ValueError(f"{self.namespace} has no {field_name} topic configured")
        return relative if relative.startswith("/") else f"{self.namespace.rstrip('/')}/{relative}"

    @classmethod
    def field_names(cls) -> tuple[str, ...]:
        return tuple(f.name for f in fields(cls))


def pose_to_msg(T_base_tip: np.ndarray, msg_class, stamp=None):
    """A ``PoseStamped`` or ``TransformStamped`` of a 4x4 pose."""
    msg = msg_class()
    if stamp is not None:
        msg.header.stamp = stamp
    p, q = T_base_tip[:3, 3], matrix_to_quat_xyzw(T_base_tip[:3, :3])
    if hasattr(msg, "pose"):
        msg.pose.position.x, msg.pose.position.y, msg.pose.position.z = (float(v) for v in p)
        o = msg.pose.orientation
    else:
        msg.transform.translation.x, msg.transform.translation.y, msg.transform.translation.z = (float(v) for v in p)
        o = msg.transform.rotation
    o.x, o.y, o.z, o.w = (float(v) for v in q)
    return msg


def msg_to_pose(msg) -> np.ndarray:
    """The 4x4 pose of a ``PoseStamped`` or ``TransformStamped``."""
    if hasattr(msg, "pose"):
        p, o = msg.pose.position, msg.pose.orientation
    else:
        p, o = msg.transform.translation, msg.transform.rotation
    T = np.eye(4)
    q = np.array([o.x, o.y, o.z, o.w])
    T[:3, :3] = quat_xyzw_to_matrix(q) if np.linalg.norm(q) > 0 else np.full((3, 3), np.nan)
    T[:3, 3] = [p.x, p.y, p.z]
    return T


# ---- the arm ----------------------------------------------------------------


class CrtkArmServer:
    """The robot side of one arm's CRTK topics, as a dVRK console serves them: state
    out (:meth:`publish`), commands in (the handlers). The fake PSM and the
    simulator-backed dVRK both serve their arms through it.

    Handlers run on the bus's callback threads: ``on_state_command(str)``,
    ``on_move_cp(T)``, ``on_servo_cp(T)`` (4x4 in the base frame), ``on_move_jaw(rad)``,
    ``on_servo_jaw(rad)``, ``on_hold()``. A jaw message without a position gives NaN,
    which the receiver must refuse.
    """

    def __init__(
        self,
        bus: Bus,
        topics: CrtkTopics,
        on_state_command: Callable[[str], None],
        on_move_cp: Callable[[np.ndarray], None],
        on_servo_cp: Callable[[np.ndarray], None],
        on_move_jaw: Callable[[float], None],
        on_servo_jaw: Callable[[float], None],
        on_hold: Callable[[], None],
    ) -> None:
        t, cp = topics, f"geometry_msgs/{topics.cp_type}"
        self._bus = bus
        self._cp, self._OperatingState = bus.message(cp), bus.message(t.operating_state_type)
        self._JointState, self._Wrench = bus.message("sensor_msgs/JointState"), bus.message("geometry_msgs/WrenchStamped")
        self._pubs = {
            "measured_cp": bus.publisher(t.topic("measured_cp"), cp),
            "setpoint_cp": bus.publisher(t.topic("setpoint_cp"), cp),
            "operating_state": bus.publisher(t.topic("operating_state"), t.operating_state_type, qos="latched"),
            "jaw_measured_js": bus.publisher(t.topic("jaw_measured_js"), "sensor_msgs/JointState"),
            "measured_cf": bus.publisher(t.topic("measured_cf"), "geometry_msgs/WrenchStamped"),
        }
        self._subs = [
            bus.subscribe(t.topic("state_command"), t.string_stamped_type, lambda m: on_state_command(m.string), qos="events", depth=10),
            bus.subscribe(t.topic("move_cp"), cp, lambda m: on_move_cp(msg_to_pose(m)), qos="events"),
            bus.subscribe(t.topic("servo_cp"), cp, lambda m: on_servo_cp(msg_to_pose(m)), qos="events"),
            bus.subscribe(t.topic("jaw_move_jp"), "sensor_msgs/JointState", lambda m: on_move_jaw(_first_position(m)), qos="events"),
            bus.subscribe(t.topic("jaw_servo_jp"), "sensor_msgs/JointState", lambda m: on_servo_jaw(_first_position(m)), qos="events"),
            bus.subscribe(t.topic("hold"), "std_msgs/Empty", lambda m: on_hold(), qos="events"),
        ]

    def publish(self, T_measured: np.ndarray, T_setpoint: np.ndarray, jaw: float,
                state: str, homed: bool, busy: bool, stamp=None, force_base: np.ndarray | None = None) -> None:  # fmt: skip
        """One tick of the arm's state topics, all with one stamp (default: now);
        ``measured_cf`` only with ``force_base`` (N, base frame; the torque sent is zero)."""
        stamp = self._bus.stamp() if stamp is None else stamp
        self._pubs["measured_cp"].publish(pose_to_msg(T_measured, self._cp, stamp))
        self._pubs["setpoint_cp"].publish(pose_to_msg(T_setpoint, self._cp, stamp))
        op = self._OperatingState(state=state, is_homed=homed, is_busy=busy)
        op.header.stamp = stamp
        self._pubs["operating_state"].publish(op)
        js = self._JointState(position=[jaw])
        js.header.stamp = stamp
        self._pubs["jaw_measured_js"].publish(js)
        if force_base is not None:
            cf = self._Wrench()
            cf.header.stamp = stamp
            cf.wrench.force.x, cf.wrench.force.y, cf.wrench.force.z = (float(v) for v in force_base)
            self._pubs["measured_cf"].publish(cf)


def _first_position(msg) -> float:
    return float(msg.position[0]) if len(msg.position) else float("nan")


class CrtkArm(Arm):
    """One dVRK arm through its CRTK topics on ``bus`` (:func:`avsi_gym.dvrk.ros.open_bus`)."""

    def __init__(self, name: str, topics: CrtkTopics, bus: Bus, expected_period_s: float = 0.01, clock: Callable[[], float] = time.monotonic) -> None:
        self.name = name
        self.topics = topics
        self.expected_period_s = expected_period_s
        self.clock = clock  # stamps ArmState.received: the run's clock (dvrk.clock)
        self._bus = bus
        t, cp = topics, f"geometry_msgs/{topics.cp_type}"
        self._JointState, self._cp_class = bus.message("sensor_msgs/JointState"), bus.message(cp)
        self._StringStamped, self._Empty = bus.message(t.string_stamped_type), bus.message("std_msgs/Empty")
        self._cond = threading.Condition()
        self._measured: tuple[np.ndarray, float, float] | None = None  # T, stamp, received
        self._setpoint: tuple[np.ndarray, float] | None = None  # T, received
        self._op: Any = None
        self._jaw: float | None = None
        self._force: np.ndarray | None = None
        self._subs = [
            bus.subscribe(t.topic("measured_cp"), cp, self._on_measured_cp),
            bus.subscribe(t.topic("operating_state"), t.operating_state_type, self._on_operating_state, qos="latched", depth=10),
        ]
        if t.setpoint_cp:
            self._subs.append(bus.subscribe(t.topic("setpoint_cp"), cp, self._on_setpoint_cp))
        if t.jaw_measured_js:
            self._subs.append(bus.subscribe(t.topic("jaw_measured_js"), "sensor_msgs/JointState", self._on_jaw))
        if t.measured_cf:
            self._subs.append(bus.subscribe(t.topic("measured_cf"), "geometry_msgs/WrenchStamped", self._on_measured_cf))
        self._pubs: dict[str, Any] = {
            "state_command": bus.publisher(t.topic("state_command"), t.string_stamped_type, qos="events", depth=10),
            "move_cp": bus.publisher(t.topic("move_cp"), cp, qos="events"),
            "servo_cp": bus.publisher(t.topic("servo_cp"), cp, qos="events"),
        }
        for key in ("jaw_move_jp", "jaw_servo_jp"):
            if getattr(t, key):
                self._pubs[key] = bus.publisher(t.topic(key), "sensor_msgs/JointState", qos="events")
        if t.hold:
            self._pubs["hold"] = bus.publisher(t.topic("hold"), "std_msgs/Empty", qos="events")

    @classmethod
    def connect(
        cls,
        name: str,
        topics: CrtkTopics,
        bus: Bus,
        timeout_s: float = 5.0,
        expected_period_s: float = 0.01,
        clock: Callable[[], float] = time.monotonic,
    ) -> CrtkArm:
        """Subscribe, and wait until the arm talks and listens."""
        arm = cls(name, topics, bus, expected_period_s, clock)
        try:
            arm.wait_connected(timeout_s)
        except BaseException:
            arm.close()
            raise
        return arm

    # ---- callbacks (the bus's threads) ----------------------------------------

    def _on_measured_cp(self, msg) -> None:
        with self._cond:
            self._measured = (msg_to_pose(msg), self._bus.seconds(msg.header.stamp), self.clock())
            self._cond.notify_all()

    def _on_setpoint_cp(self, msg) -> None:
        with self._cond:
            self._setpoint = (msg_to_pose(msg), self.clock())

    def _on_operating_state(self, msg) -> None:
        with self._cond:
            self._op = msg
            self._cond.notify_all()

    def _on_jaw(self, msg) -> None:
        with self._cond:
            self._jaw = float(msg.position[0]) if len(msg.position) else float("nan")

    def _on_measured_cf(self, msg) -> None:
        f = msg.wrench.force
        with self._cond:
            self._force = np.array([f.x, f.y, f.z], dtype=np.float64)

    # ---- Arm --------------------------------------------------------------

    def state(self) -> ArmState:
        with self._cond:
            return self._state_locked()

    def _state_locked(self) -> ArmState:
        missing = [what for what, value in (("measured_cp", self._measured), ("operating_state", self._op)) if value is None]
        if self.topics.jaw_measured_js and self._jaw is None:
            missing.append("jaw/measured_js")
        if missing:
            raise ArmStateUnavailable(f"{self.name}: nothing received yet on {', '.join(missing)} under {self.topics.namespace}")
        T, stamp, received = self._measured
        op = self._op
        return ArmState(
            T_base_tip=T.copy(),
            jaw=float("nan") if self._jaw is None else self._jaw,
            stamp=stamp,
            received=received,
            enabled=op.state == ENABLED,
            homed=bool(op.is_homed),
            busy=bool(op.is_busy),
            operating_state=str(op.state),
            T_base_setpoint=None if self._setpoint is None else self._setpoint[0].copy(),
            force_base=None if self._force is None else self._force.copy(),
        )

    def wait_connected(self, timeout_s: float) -> None:
        """Wait for the arm's state and a subscriber on each command topic; :class:`ArmTimeout` naming what is missing."""
        deadline = time.monotonic() + timeout_s
        self.wait_for_state(timeout_s)
        while True:
            silent = [pub.name for pub in self._pubs.values() if pub.subscriber_count() == 0]
            silent = [n for n in silent if not n.endswith("/hold")]  # optional on dVRK releases
            if not silent:
                return
            if time.monotonic() > deadline:
                raise ArmTimeout(f"{self.name}: no subscriber on {', '.join(silent)} after {timeout_s:.1f} s (wrong namespace or release?)")
            time.sleep(0.02)

    def wait_for_state(self, timeout_s: float) -> ArmState:
        """The first complete state, waiting up to ``timeout_s``."""
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while True:
                try:
                    return self._state_locked()
                except ArmStateUnavailable as exc:
                    left = deadline - time.monotonic()
                    if left <= 0:
                        raise ArmTimeout(f"{exc} after {timeout_s:.1f} s (is the arm's node running?)") from None
                    self._cond.wait(min(left, 0.1))

    def _wait_until(self, predicate, timeout_s: float, what: str) -> None:
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while True:
                if self._op is not None and predicate(self._op):
                    return
                left = deadline - time.monotonic()
                if left <= 0:
                    seen = "nothing" if self._op is None else f"state {self._op.state}, homed {self._op.is_homed}, busy {self._op.is_busy}"
                    raise ArmTimeout(f"{self.name} did not {what} within {timeout_s:.1f} s (last operating_state: {seen})")
                self._cond.wait(min(left, 0.1))

    def state_command(self, command: str) -> None:
        msg = self._StringStamped()
        msg.header.stamp = self._bus.stamp()
        msg.string = command
        self._pubs["state_command"].publish(msg)

    def enable(self, timeout_s: float = 5.0) -> None:
        self.state_command("enable")
        self._wait_until(lambda op: op.state == ENABLED, timeout_s, "become ENABLED")

    def home(self, timeout_s: float = 30.0) -> None:
        """Enable if needed, then home unless already homed (homing moves the joints)."""
        deadline = time.monotonic() + timeout_s
        if self.state().operating_state != ENABLED:
            self.enable(timeout_s)
        if self.state().homed:
            return
        self.state_command("home")
        self._wait_until(lambda op: op.state == ENABLED and op.is_homed and not op.is_busy, max(deadline - time.monotonic(), 0.0), "home")

    def move_cp(self, T_base_tip: np.ndarray) -> None:
        self._publish_cp("move_cp", T_base_tip)

    def servo_cp(self, T_base_tip: np.ndarray) -> None:
        self._publish_cp("servo_cp", T_base_tip)

    def _publish_cp(self, key: str, T_base_tip: np.ndarray) -> None:
        T = check_pose(T_base_tip)
        self._pubs[key].publish(pose_to_msg(T, self._cp_class, self._bus.stamp()))

    def move_jaw(self, angle: float) -> None:
        self._publish_jaw("jaw_move_jp", angle)

    def servo_jaw(self, angle: float) -> None:
        self._publish_jaw("jaw_servo_jp", angle)

    def _publish_jaw(self, key: str, angle: float) -> None:
        if key not in self._pubs:
            raise ArmError(f"{self.name} has no {key} topic configured")
        angle = float(angle)
        if not np.isfinite(angle):
            raise ValueError(f"{self.name}: jaw angle must be finite, got {angle}")
        msg = self._JointState()
        msg.header.stamp = self._bus.stamp()
        msg.position = [angle]
        self._pubs[key].publish(msg)

    def hold(self) -> None:
        """``hold`` (where configured), then ``move_cp`` to the current setpoint (else the
        measured pose): the trajectory in progress ends where it is on every release.
        A setpoint or measurement that is not a finite rigid pose (a torn message) is
        skipped for the next one. The jaw is left alone: re-commanding a closed jaw's
        measured angle would loosen a grasp."""
        try:
            if "hold" in self._pubs:
                self._pubs["hold"].publish(self._Empty())
            target = self._hold_target()
            if target is not None:
                self.move_cp(target)
        except Exception as exc:  # noqa: BLE001 - hold is the failure path; it must not raise
            LOG.error("%s: hold failed: %s", self.name, exc)

    def _hold_target(self) -> np.ndarray | None:
        with self._cond:
            candidates = []
            if self._setpoint is not None and self._setpoint_is_fresh():
                candidates.append(self._setpoint[0])
            if self._measured is not None:
                candidates.append(self._measured[0])
        for T in candidates:
            try:
                return check_pose(T)
            except ValueError:
                continue
        return None

    def _setpoint_is_fresh(self) -> bool:
        try:
            return self.clock() - self._setpoint[1] < 10 * self.expected_period_s
        except ArmError:  # the clock went back: judge nothing by it, hold at the measured pose
            return False

    def close(self) -> None:
        for handle in [*self._subs, *self._pubs.values()]:
            handle.close()
        self._subs, self._pubs = [], {}
