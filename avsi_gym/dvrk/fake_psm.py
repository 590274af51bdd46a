"""A small fake PSM obeying the dVRK 2.x CRTK protocol, as its own ROS 1 node.

    python -m avsi_gym.dvrk.fake_psm --ns /PSM1 [--rate-hz 100] [--speed 0.02] ...

It exists so that the CRTK client and the safety layer are tested against real
ROS traffic (a real master, real topics, real message types) without a robot.
What it models (:class:`PsmModel`, pure numpy, also usable without ROS):

- operating state: starts DISABLED and not homed; ``enable`` -> ENABLED,
  ``disable`` -> DISABLED, ``home`` (only when ENABLED) -> busy for
  ``home_time_s``, then homed; ``unhome``;
- motion only when ENABLED and homed (otherwise ignored, as the dVRK does):
  ``move_cp`` moves the setpoint in a straight line at ``speed`` m/s and rotates
  it at ``angular_speed`` rad/s, busy until there; ``servo_cp`` sets it at once;
  ``hold`` stops where it is;
- jaw: ``jaw/move_jp`` at ``jaw_speed`` rad/s, ``jaw/servo_jp`` at once;
- measured = setpoint (no tracking error), all published at ``rate_hz``.
"""

from __future__ import annotations

import argparse
import sys
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np

from avsi_gym.dvrk.arm import DISABLED, ENABLED, Arm, ArmState, pose, rotation_exp, rotation_vector
from avsi_gym.dvrk.ros import add_ros_arguments

DEFAULT_START = pose(np.diag([1.0, -1.0, -1.0]), [0.0, 0.0, -0.10])
"""A plausible tip pose in the PSM base frame: 10 cm down the shaft, z toward the tissue."""


@dataclass
class PsmModel:
    """Kinematics and CRTK state machine of one PSM; ``step(dt)`` advances it."""

    T_setpoint: np.ndarray = field(default_factory=lambda: DEFAULT_START.copy())
    jaw: float = 0.0
    speed: float = 0.02  # m/s
    angular_speed: float = 0.5  # rad/s
    jaw_speed: float = 2.0  # rad/s
    home_time_s: float = 0.3
    state: str = DISABLED
    homed: bool = False
    goal: np.ndarray | None = None
    jaw_goal: float | None = None
    homing_left_s: float | None = None
    ignored: list[str] = field(default_factory=list)  # why commands were dropped, for tests

    @property
    def busy(self) -> bool:
        return self.goal is not None or self.homing_left_s is not None

    @property
    def can_move(self) -> bool:
        return self.state == ENABLED and self.homed

    def command_state(self, command: str) -> None:
        if command == "enable":
            self.state = ENABLED
        elif command == "disable":
            self.state, self.goal, self.homing_left_s = DISABLED, None, None
        elif command == "home" and self.state == ENABLED:
            self.homing_left_s = self.home_time_s
        elif command == "unhome":
            self.homed = False
        else:
            self.ignored.append(f"state_command {command!r} in state {self.state}")

    def move_cp(self, T: np.ndarray) -> None:
        if self._accept("move_cp", T):
            self.goal = np.array(T, dtype=np.float64)

    def servo_cp(self, T: np.ndarray) -> None:
        if self._accept("servo_cp", T):
            self.goal, self.T_setpoint = None, np.array(T, dtype=np.float64)

    def move_jaw(self, angle: float) -> None:
        if self._accept("jaw/move_jp", angle):
            self.jaw_goal = float(angle)

    def servo_jaw(self, angle: float) -> None:
        if self._accept("jaw/servo_jp", angle):
            self.jaw_goal, self.jaw = None, float(angle)

    def hold(self) -> None:
        self.goal, self.jaw_goal = None, None

    def _accept(self, what: str, value) -> bool:
        if not self.can_move:
            self.ignored.append(f"{what} while {self.state}, homed {self.homed}")
            return False
        if not np.isfinite(np.asarray(value, dtype=np.float64)).all():
            self.ignored.append(f"{what} with non-finite values")
            return False
        return True

    def step(self, dt: float) -> None:
        if self.homing_left_s is not None:
            self.homing_left_s -= dt
            if self.homing_left_s <= 0:
                self.homing_left_s, self.homed = None, True
        if self.goal is not None:
            self._step_pose(dt)
        if self.jaw_goal is not None:
            delta = self.jaw_goal - self.jaw
            limit = self.jaw_speed * dt
            self.jaw = self.jaw_goal if abs(delta) <= limit else self.jaw + np.sign(delta) * limit
            if self.jaw == self.jaw_goal:
                self.jaw_goal = None

    def _step_pose(self, dt: float) -> None:
        p, goal_p = self.T_setpoint[:3, 3], self.goal[:3, 3]
        delta = goal_p - p
        dist = float(np.linalg.norm(delta))
        limit = self.speed * dt
        p = goal_p.copy() if dist <= limit else p + delta * (limit / dist)
        R = self.T_setpoint[:3, :3]
        w = rotation_vector(R.T @ self.goal[:3, :3])
        angle = float(np.linalg.norm(w))
        limit = self.angular_speed * dt
        R = self.goal[:3, :3].copy() if angle <= limit else R @ rotation_exp(w * (limit / angle))
        self.T_setpoint = pose(R, p)
        if np.array_equal(p, goal_p) and angle <= limit:
            self.goal = None


class FakePsmNode:
    """A :class:`PsmModel` behind the CRTK topics of one namespace."""

    def __init__(self, bus, model: PsmModel, namespace: str, cp_type: str = "PoseStamped") -> None:
        from avsi_gym.dvrk.crtk import CrtkArmServer, CrtkTopics

        self.model, self._bus, self._lock = model, bus, threading.Lock()
        self.topics = CrtkTopics(namespace=namespace, cp_type=cp_type)
        locked = self._locked
        self._server = CrtkArmServer(
            bus,
            self.topics,
            on_state_command=locked(model.command_state),
            on_move_cp=locked(model.move_cp),
            on_servo_cp=locked(model.servo_cp),
            on_move_jaw=locked(model.move_jaw),
            on_servo_jaw=locked(model.servo_jaw),
            on_hold=locked(model.hold),
        )

    def _locked(self, handler):
        def callback(*args) -> None:
            with self._lock:
                handler(*args)

        return callback

    def spin(self, rate_hz: float, duration_s: float | None = None) -> None:
        """Step and publish at ``rate_hz`` until ROS shuts down (or ``duration_s`` passes)."""
        period = 1.0 / rate_hz
        start = last = next_tick = time.monotonic()
        while not self._bus.is_shutdown() and (duration_s is None or last - start < duration_s):
            now = time.monotonic()
            with self._lock:
                self.model.step(now - last)
                T, jaw = self.model.T_setpoint.copy(), self.model.jaw
                state, homed, busy = self.model.state, self.model.homed, self.model.busy
            last = now
            self._server.publish(T, T, jaw, state, homed, busy, force_base=np.zeros(3))  # no load on a fake arm
            next_tick += period
            time.sleep(max(next_tick - time.monotonic(), 0.0))


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m avsi_gym.dvrk.fake_psm", description=__doc__.split("\n\n")[0])
    parser.add_argument("--ns", default="/PSM1", help="CRTK namespace (default /PSM1)")
    parser.add_argument("--cp-type", default="PoseStamped", choices=("PoseStamped", "TransformStamped"))
    parser.add_argument("--rate-hz", type=float, default=100.0)
    parser.add_argument("--speed", type=float, default=0.02, help="move_cp speed, m/s")
    parser.add_argument("--angular-speed", type=float, default=0.5, help="move_cp angular speed, rad/s")
    parser.add_argument("--jaw-speed", type=float, default=2.0, help="jaw/move_jp speed, rad/s")
    parser.add_argument("--home-time", type=float, default=0.3, help="seconds homing takes")
    parser.add_argument("--position", type=float, nargs=3, default=list(DEFAULT_START[:3, 3]), metavar=("X", "Y", "Z"), help="start tip position, m")
    parser.add_argument("--duration", type=float, default=None, help="exit after this many seconds")
    parser.add_argument("--master-timeout", type=float, default=5.0)
    add_ros_arguments(parser)
    args = parser.parse_args(argv)

    from avsi_gym.dvrk.arm import ArmError
    from avsi_gym.dvrk.ros import open_bus

    namespace = args.ns if args.ns.startswith("/") else "/" + args.ns
    model = PsmModel(
        T_setpoint=pose(DEFAULT_START[:3, :3], args.position),
        speed=args.speed,
        angular_speed=args.angular_speed,
        jaw_speed=args.jaw_speed,
        home_time_s=args.home_time,
    )
    try:
        bus = open_bus(args.ros, domain_id=args.domain_id, localhost_only=args.localhost_only, timeout_s=args.master_timeout,
                       node_name=f"fake_{namespace.strip('/').replace('/', '_').lower()}")  # fmt: skip
    except ArmError as exc:
        print(f"fake_psm: {exc}", file=sys.stderr)
        return 1
    node = FakePsmNode(bus, model, namespace, args.cp_type)
    print(f"fake_psm: serving {namespace} at {args.rate_hz:g} Hz", flush=True)
    try:
        node.spin(args.rate_hz, args.duration)
    except KeyboardInterrupt:
        pass
    return 0


if __name__ == "__main__":
    sys.exit(main())


class ModelArm(Arm):
    """A :class:`PsmModel` as an in-process :class:`Arm` on a caller's clock, no ROS.

    For offline tests of the safety layer and runner: ``clock`` is the time
    base of :attr:`ArmState.received` and :meth:`advance` steps the model.
    Every forwarded command is kept in ``commands`` with the state the arm was
    in when it arrived, so a test can judge each one independently of the layer.
    """

    def __init__(self, name: str, model: PsmModel | None = None, clock: Callable[[], float] = time.monotonic) -> None:
        self.name = name
        self.model = model or PsmModel()
        self.clock = clock
        self.last_report = clock()
        self.commands: list[tuple[str, object, ArmState, float]] = []  # kind, value, state then, clock then
        self.holds = 0

    def advance(self, dt: float) -> None:
        """Step the model by ``dt`` and report a fresh state (as a robot publishing would)."""
        self.model.step(dt)
        self.last_report = self.clock()

    def state(self) -> ArmState:
        m = self.model
        return ArmState(
            T_base_tip=m.T_setpoint.copy(),
            jaw=m.jaw,
            stamp=self.last_report,
            received=self.last_report,
            enabled=m.state == ENABLED,
            homed=m.homed,
            busy=m.busy,
            operating_state=m.state,
            T_base_setpoint=m.T_setpoint.copy(),
        )

    def _record(self, kind: str, value: object) -> None:
        self.commands.append((kind, value, self.state(), self.clock()))

    def move_cp(self, T_base_tip: np.ndarray) -> None:
        self._record("move_cp", np.array(T_base_tip, dtype=np.float64))
        self.model.move_cp(T_base_tip)

    def servo_cp(self, T_base_tip: np.ndarray) -> None:
        self._record("servo_cp", np.array(T_base_tip, dtype=np.float64))
        self.model.servo_cp(T_base_tip)

    def move_jaw(self, angle: float) -> None:
        self._record("move_jaw", float(angle))
        self.model.move_jaw(angle)

    def servo_jaw(self, angle: float) -> None:
        self._record("servo_jaw", float(angle))
        self.model.servo_jaw(angle)

    def enable(self, timeout_s: float = 5.0) -> None:
        self.model.command_state("enable")

    def home(self, timeout_s: float = 30.0) -> None:
        """Enable and home at once (the model's homing time is skipped)."""
        self.model.command_state("enable")
        self.model.homed = True

    def hold(self) -> None:
        self.holds += 1
        self.model.hold()
