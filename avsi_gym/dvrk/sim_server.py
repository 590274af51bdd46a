"""A simulator-backed dVRK: the CRTK topics of PSM1 and PSM2 and a camera, served from a MuJoCo env.

    avsi-dvrk sim-server --start-master --shunt-od-mm 8 --vessel-angle-deg 0 --seed 1 --write-config sim.yaml
    avsi-dvrk run --config sim.yaml --policy scripted --home      # again: the next episode

On ROS 1 it needs a ROS master: ``--start-master`` starts one on 127.0.0.1 when none
answers at ``$ROS_MASTER_URI`` (default ``http://127.0.0.1:11311``) and stops it on exit
(:mod:`avsi_gym.dvrk.ros_master`). On ROS 2 (``--ros 2 [--domain-id N] [--localhost-only]``)
it joins a DDS domain (:mod:`avsi_gym.dvrk.ros2`), and the config it writes says which.

So everything ``avsi-dvrk run`` does on a robot (topics, messages, the
enable/home handshake, calibration, camera images, the safety layer, timing)
is exercised end to end against a trial whose verdict is the simulator's own.

Design: it wraps ``AVSI/ShuntInsertion-v0`` (oracle perception, for the env's
own bookkeeping only: the runner perceives from the served images). The camera
is the paper's, cut to the workspace (``AVSIEnv.workspace_frame``: the rim and both
tools, 870x563 px at the real sensor's density, clear PVC's depth failures on the
shunt), so the runner finds the rim and tracks the tools in one frame, as on a
robot; its calibration (``T_world_cam``) is exact. Each arm's
base frame is placed somewhere in the world (:func:`base_frames`, deliberately
not the identity) and every pose on the wire is in it. Each control tick
(``control_dt``, at most as fast as real time) the latest commanded pose (``servo_cp`` or
``move_cp``, base frame) is turned into the env action that moves the arm's
setpoint toward it at most at the env's speed (clipped to [-1, 1]), the latest
jaw goal into the jaw action, and the env steps: its physics, stage logic,
termination and success verdict decide. When the env ends, the verdict is
published latched as JSON on ``<prefix>/avsi_sim/verdict`` (``std_msgs/String``)
and printed; later motion commands are ignored until the next episode.

Trials in a row: a server serves one episode after another. A dVRK between two
trials stays ENABLED and homed and holds where it released; nothing on the robot
marks a new trial (re-homing a homed arm is skipped by the client, since homing
moves the joints), and the bench is made ready again by a person: a new phantom,
the shunt back in PSM2's jaw, the arms back at their start. The server plays that
person on request: a message on ``<prefix>/avsi_sim/reset`` (``std_msgs/String``,
any token) starts the next episode, the env reset with seed ``--seed`` + its
number, the arms' CRTK states (enabled, homed) left as they are, and is answered
on the latched ``<prefix>/avsi_sim/episode`` (JSON: episode, seed, the token,
the simulated time of the reset). The runner sends it before every trial when its
config names ``ros.sim_namespace`` (:mod:`avsi_gym.dvrk.sim_bench`). An episode in
which nothing has moved yet is kept as it is (a dry run before a real run sees the
scene the real run gets). The calibration, the limits and the fixed points of the
written config stay episode 0's, as a bench's are measured once.

The env's clock starts with the first motion command (a phantom on a bench
waits for the robot), so a slow start of the client does not eat its time
limit. Arms start DISABLED and unhomed (:class:`~avsi_gym.dvrk.fake_psm.PsmModel`'s
state machine); motion is ignored until enabled and homed, as the dVRK does.
Measured poses are the env's *measured* tips (``sim.tip_pose``: the arm's
hand-eye calibration error included), published after every control step (so on the
simulated clock no state is older than a step) and at ``publish_hz`` by their own thread, so a
long env step (the env's retract-and-settle) does not starve them either.

Time: the simulation falls behind real time on a loaded machine (a rendered
camera frame costs a few hundred ms of the loop). So simulated time, one
``control_dt`` per tick, is published on ``<prefix>/avsi_sim/clock``
(``rosgraph_msgs/Clock``), stamps every state message, and is named as
``ros.clock_topic`` in the written config: the runner ticks on it
(:mod:`avsi_gym.dvrk.clock`), so a trial plays out the same on a slow machine,
only slower.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import signal
import sys
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from avsi_gym.dvrk.arm import DISABLED, ArmError, pose, rotation_exp, rotation_vector
from avsi_gym.dvrk.fake_psm import PsmModel
from avsi_gym.dvrk.ros import Bus, add_ros_arguments, open_bus, ros_where
from avsi_gym.dvrk.ros_master import DEFAULT_MASTER_URI, start_master, stop_master
from avsi_gym.motion import ARM_ACTION_DIM, jaw_to_action

ARMS = ("psm1", "psm2")
WORKSPACE_MARGIN_M = 0.01
"""The safety workspace written to the config is the env's box (mapped to each base
frame) plus this much: the env clips first, the safety layer is the second line."""


def base_frames(T_world_start: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """``T_world_<arm>``: each base frame 12 cm above its arm's start, z pointing down-ish, turned about z.

    Deliberately neither the identity nor axis-aligned, so that a frame mix-up in
    the client shows as a wrong motion, not as a coincidence.
    """
    out = {}
    for k, name in enumerate(ARMS):
        p = T_world_start[name][:3, 3] + np.array([0.0, 0.0, 0.12])
        R = rotation_exp([0.0, 0.0, (0.7 if k == 0 else -0.9)]) @ rotation_exp([math.pi - 0.3, 0.0, 0.0])
        out[name] = pose(R, p)
    return out


@dataclass
class _ArmServer:
    model: PsmModel  # the CRTK state machine (its own kinematics unused)
    T_world_base: np.ndarray
    T_base_world: np.ndarray
    goal_world: np.ndarray | None = None
    jaw_goal: float | None = None


class SimDvrk:
    """The env, its arms' CRTK state and the topics; :meth:`serve` runs until ROS shuts down."""

    def __init__(
        self,
        shunt_od_mm: float,
        vessel_angle_deg: float,
        seed: int,
        prefix: str = "",
        publish_hz: float = 50.0,
        camera_period_s: float = 1.0,
        home_time_s: float = 0.3,
        time_limit_s: float | None = None,
    ) -> None:
        import gymnasium as gym

        import avsi_gym  # noqa: F401  (registers the envs)
        from avsi_gym.envs.base import CONTROL_DT, time_limit_steps
        from avsi_gym.envs.shunt_insertion import ShuntInsertionEnv

        # gym.make's TimeLimit must not cut a --time-limit-s longer than the registered 30 s short.
        steps = time_limit_steps(time_limit_s or ShuntInsertionEnv.default_time_limit_s, CONTROL_DT)
        # early_verdict=False: the served verdict is the full retract and settle's, the simulator's own
        # check of a run; a run against the server is paced by wall time, so the saving would be nothing.
        self.env = gym.make("AVSI/ShuntInsertion-v0", shunt_od_mm=shunt_od_mm, vessel_angle_deg=vessel_angle_deg,
                            perception="oracle", time_limit_s=time_limit_s, max_episode_steps=steps,
                            early_verdict=False)  # fmt: skip
        self.base = self.env.unwrapped
        self.env.reset(seed=seed)
        self.seed, self.prefix = seed, prefix.rstrip("/")
        self.publish_hz, self.camera_period_s = publish_hz, camera_period_s
        self.camera_rng = np.random.default_rng([seed, 1])  # not the env's: rendering must not change its draws
        sim = self.base.sim
        frames = base_frames({n: sim.tip_pose(n) for n in ARMS})
        self.arms = {
            n: _ArmServer(PsmModel(home_time_s=home_time_s, state=DISABLED), frames[n], np.linalg.inv(frames[n]), jaw_goal=sim.arms[n].jaw_set)
            for n in ARMS
        }
        self.T_world_cam = self.base.workspace_frame(self.camera_rng).T_world_cam
        self.lock = threading.Lock()
        self.started = False
        self.steps, self.wall_started = 0, None
        self.sim_time = 0.0  # s, published on the clock topic: the runner's ticks follow it (dvrk.clock)
        self.verdict: dict[str, Any] | None = None
        self.episode = 0
        self.episode_record = self._episode_record(None)
        self.resetting = False  # motion commands are dropped while the env resets
        self._reset_requests: list[str] = []  # tokens from the reset topic, served by the control loop
        self._snapshot = self._read_state()

    # ---- geometry and the config it implies -----------------------------------

    def namespace(self, arm: str) -> str:
        return f"{self.prefix}/{arm.upper()}"

    def topic(self, name: str) -> str:
        return f"{self.bench_namespace()}/{name}"

    def bench_namespace(self) -> str:
        """Where the bench's own topics live (clock, camera, reset, episode, verdict): ``ros.sim_namespace``."""
        return f"{self.prefix}/avsi_sim"

    def config(self, bus: Bus | None = None) -> dict[str, Any]:
        """A dvrk.yaml consistent with this server on ``bus``: transforms, topics, limits
        (without a bus: the ROS entries left to the reader's defaults)."""
        base, sim = self.base, self.base.sim
        centre = np.asarray(base.scene.vessel.rim_centre)
        T_cam_world = np.linalg.inv(self.T_world_cam)
        arms = {}
        for n in ARMS:
            spec = sim.arms[n].spec
            half = np.asarray(spec.workspace_half_extent)
            corners = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)]) * half + centre
            T = self.arms[n].T_base_world
            in_base = corners @ T[:3, :3].T + T[:3, 3]
            arms[n] = {
                "namespace": self.namespace(n),
                "cp_type": "PoseStamped",
                "workspace": {"min": _round(in_base.min(axis=0) - WORKSPACE_MARGIN_M), "max": _round(in_base.max(axis=0) + WORKSPACE_MARGIN_M)},
                "max_step_m": 0.008,
                "max_step_rad": 0.2,
                "max_speed_m_s": 2.0 * spec.max_speed,
                "max_angular_speed_rad_s": 2.0 * spec.max_angular_speed,
                "jaw_min_rad": round(spec.jaw_closed - 0.01, 6),
                "jaw_max_rad": round(spec.jaw_open + 0.01, 6),
            }
        fixed_cam = sim.holder_points() @ T_cam_world[:3, :3].T + T_cam_world[:3, 3]
        return {
            "ros": {**(ros_where(bus) if bus else {}), "connect_timeout_s": 10.0, "clock_topic": self.topic("clock"), "sim_namespace": self.bench_namespace()},
            "control": {"rate_hz": round(1.0 / base.control_dt, 6), "stale_after_s": 0.25},
            "arms": arms,
            "task": {"shunt_od_m": float(base.scene.shunt.outer_diameter), "time_limit_s": float(base.time_limit_s)},
            "calibration": {
                "T_world_cam": _round(self.T_world_cam),
                **{f"T_cam_{n}": _round(T_cam_world @ self.arms[n].T_world_base) for n in ARMS},
            },
            "camera": {
                "backend": "ros",
                "rgb_topic": self.topic("camera/rgb"),
                "depth_topic": self.topic("camera/depth"),
                "camera_info_topic": self.topic("camera/camera_info"),
                "depth_scale_m": 0.001,
                "timeout_s": 3.0 * self.camera_period_s + 2.0,
            },
            "fixed_points": {"mode": "fixed", "positions_cam": _round(fixed_cam)},
        }

    # ---- the control tick -----------------------------------------------------

    def action(self) -> np.ndarray:
        """The env action moving each setpoint toward its arm's latest goal (caller holds the lock)."""
        sim, dt = self.base.sim, self.base.control_dt
        out = np.zeros(ARM_ACTION_DIM * len(ARMS))
        for i, n in enumerate(ARMS):
            arm, server = sim.arms[n], self.arms[n]
            a = out[i * ARM_ACTION_DIM : (i + 1) * ARM_ACTION_DIM]
            if server.goal_world is not None:
                a[0:3] = _unit_clip((server.goal_world[:3, 3] - arm.p_set) / (arm.spec.max_speed * dt))
                a[3:6] = _unit_clip(rotation_vector(server.goal_world[:3, :3] @ arm.R_set.T) / (arm.spec.max_angular_speed * dt))
            a[6] = jaw_to_action(server.jaw_goal, arm.spec)
        return out

    def tick(self, dt: float) -> None:
        with self.lock:
            for server in self.arms.values():
                server.model.step(dt)
            if not self.started or self.verdict is not None:
                return
            action = self.action()
        if self.wall_started is None:
            self.wall_started = time.monotonic()
        self.steps += 1
        _, _, terminated, truncated, info = self.env.step(action)
        snapshot = self._read_state()
        with self.lock:
            self._snapshot = snapshot
            if terminated or truncated:
                self.verdict = {
                    "is_success": bool(info["is_success"]),
                    "failure_mode": info["failure_mode"],
                    "outcome": info["outcome"],
                    "trial_time_s": float(info["trial_time_s"]),
                    "terminated": bool(terminated),
                    "env_steps": self.steps,
                    "real_time_factor": self.steps * self.base.control_dt / max(time.monotonic() - self.wall_started, 1e-9),
                    "episode": self.episode,
                    "seed": self.episode_seed,
                    "shunt_od_mm": float(self.base.scene.shunt.outer_diameter * 1000.0),
                    "vessel_angle_deg": float(math.degrees(self.base.scene.vessel_angle)),
                }

    # ---- episodes -------------------------------------------------------------

    @property
    def episode_seed(self) -> int:
        return self.seed + self.episode

    def _episode_record(self, request: str | None, kept: bool = False) -> dict[str, Any]:
        """The answer to a reset: ``sim_time`` is the clock at the reset (states stamped later are
        this episode's); ``kept``: nothing had moved yet, so the episode was not reset."""
        return {"episode": self.episode, "seed": self.episode_seed, "request": request, "sim_time": self.sim_time, "kept": kept}

    def on_reset(self, request: str) -> None:
        with self.lock:
            self._reset_requests.append(request)

    def serve_reset(self) -> dict[str, Any] | None:
        """The answer to the oldest pending reset request, after starting the next episode
        if this one has begun (control-loop thread); None when nothing was asked."""
        with self.lock:
            if not self._reset_requests:
                return None
            request = self._reset_requests.pop(0)
            untouched = not self.started  # no motion command yet: the scene is as the reset left it
            self.resetting = not untouched
        if not untouched:
            self._next_episode()
        with self.lock:
            self.episode_record = self._episode_record(request, kept=untouched)
            return dict(self.episode_record)

    def _next_episode(self) -> None:
        """Reset the env for the next trial; the arms' CRTK state stays (a dVRK stays enabled and homed)."""
        self.episode += 1
        self.env.reset(seed=self.episode_seed)
        snapshot = self._read_state()
        sim = self.base.sim
        with self.lock:
            for n, server in self.arms.items():
                server.goal_world, server.jaw_goal = None, sim.arms[n].jaw_set
            self._snapshot = snapshot
            self.started, self.verdict, self.steps, self.wall_started = False, None, 0, None
            self.resetting = False

    def _read_state(self) -> dict[str, tuple[np.ndarray, np.ndarray, float, np.ndarray]]:
        """Per arm: measured tip, setpoint (both base frame), jaw angle and the load on
        its grip (``AVSISim.grip_forces_world``, base frame: its ``measured_cf``), now."""
        sim = self.base.sim
        forces = sim.grip_forces_world()
        out = {}
        for n in ARMS:
            T = self.arms[n].T_base_world
            out[n] = (T @ sim.tip_pose(n), T @ pose(sim.arms[n].R_set, sim.arms[n].p_set), sim.jaw_angle(n), T[:3, :3] @ forces[n])
        return out

    # ---- commands (the bus's threads) ---------------------------------------------

    def on_pose(self, arm: str, T_base_tip: np.ndarray) -> None:
        with self.lock:
            server = self.arms[arm]
            if not server.model.can_move or self.verdict is not None or self.resetting or not np.isfinite(T_base_tip).all():
                return
            server.goal_world = server.T_world_base @ T_base_tip
            self.started = True

    def on_jaw(self, arm: str, angle: float) -> None:
        with self.lock:
            server = self.arms[arm]
            if not server.model.can_move or self.verdict is not None or self.resetting or not math.isfinite(angle):
                return
            server.jaw_goal = float(angle)
            self.started = True

    def on_hold(self, arm: str) -> None:
        with self.lock:
            if self.resetting:
                return  # the new episode's arms start without a goal
            server, sim = self.arms[arm], self.base.sim
            server.goal_world = pose(sim.arms[arm].R_set, sim.arms[arm].p_set)

    # ---- ROS ------------------------------------------------------------------

    def serve(self, bus: Bus, on_verdict=None, on_episode=None) -> None:
        """Subscribe, publish, and run the control loop on ``bus`` until it shuts down (or it fails)."""
        self.bus = bus
        servers = {n: self._arm_server(n) for n in ARMS}
        camera_pubs = {k: bus.publisher(self.topic(f"camera/{k}"), ros_type, qos="latched") for k, ros_type in (
            ("rgb", "sensor_msgs/Image"), ("depth", "sensor_msgs/Image"), ("camera_info", "sensor_msgs/CameraInfo"))}  # fmt: skip
        verdict_pub = bus.publisher(self.topic("verdict"), "std_msgs/String", qos="latched")
        self._String = bus.message("std_msgs/String")
        self._episode_pub = bus.publisher(self.topic("episode"), "std_msgs/String", qos="latched", depth=10)
        self._episode_pub.publish(self._String(data=json.dumps(self.episode_record)))
        reset_sub = bus.subscribe(self.topic("reset"), "std_msgs/String", lambda m: self.on_reset(m.data), qos="events", depth=10)
        self._Clock = bus.message("rosgraph_msgs/Clock")
        self._clock_pub = bus.publisher(self.topic("clock"), "rosgraph_msgs/Clock", depth=10)
        self._stop = threading.Event()
        publisher = threading.Thread(target=self._publish_loop, args=(servers,), daemon=True)
        publisher.start()
        try:
            self._control_loop(servers, camera_pubs, verdict_pub, on_verdict, on_episode)
        finally:
            reset_sub.close()
            self._stop.set()  # a dead simulation must not keep publishing its last state as fresh
            publisher.join(timeout=1.0)

    def _control_loop(self, servers, camera_pubs, verdict_pub, on_verdict, on_episode) -> None:
        from avsi_gym.dvrk.camera import encode_camera_info, encode_image

        bus = self.bus
        Image, Info = bus.message("sensor_msgs/Image"), bus.message("sensor_msgs/CameraInfo")
        dt = self.base.control_dt
        next_tick = last_frame = time.monotonic()
        last_frame -= self.camera_period_s
        verdict_sent = False
        while not bus.is_shutdown():
            answer = self.serve_reset()
            if answer is not None:
                verdict_sent = False  # a new episode has no verdict yet; a kept one had none
                last_frame = -math.inf  # the new scene's frame at once
            now = time.monotonic()
            if now - last_frame >= self.camera_period_s:
                frame = self.base.workspace_frame(self.camera_rng)
                stamp = bus.stamp()
                h, w = frame.depth.shape
                camera_pubs["rgb"].publish(encode_image(frame.rgb, "rgb8", Image, stamp))
                camera_pubs["depth"].publish(encode_image(frame.depth.astype(np.float32), "32FC1", Image, stamp))
                camera_pubs["camera_info"].publish(encode_camera_info(frame.K, w, h, Info, stamp))
                last_frame = now
            if answer is not None:  # after the new scene's state and frame are out
                self._episode_pub.publish(self._String(data=json.dumps(answer)))
                if on_episode is not None:
                    on_episode(answer)
            self.tick(dt)
            # Every simulated step's state goes out before the clock says it happened: on the
            # simulated clock no measured state is older than a step, however the publishing
            # thread (50 Hz of wall time, for the stretches the clock stands still) is scheduled.
            self._publish_states(servers)
            self._advance_clock(dt)
            if self.verdict is not None and not verdict_sent:
                verdict_pub.publish(self._String(data=json.dumps(self.verdict)))
                verdict_sent = True
                if on_verdict is not None:
                    on_verdict(self.verdict)
            next_tick += dt
            if time.monotonic() - next_tick > dt:
                next_tick = time.monotonic()
            time.sleep(max(next_tick - time.monotonic(), 0.0))

    def _advance_clock(self, dt: float) -> None:
        """Simulated time moves one control step per loop, however long the loop took."""
        with self.lock:
            self.sim_time += dt
            now = self.bus.stamp(self.sim_time)
        self._clock_pub.publish(self._Clock(clock=now))

    def _arm_server(self, n: str):
        """Arm ``n``'s CRTK topics; motion and jaw commands go to the env's goals, either kind."""
        from avsi_gym.dvrk.crtk import CrtkArmServer, CrtkTopics

        model = self.arms[n].model

        def state_command(command: str) -> None:
            with self.lock:
                model.command_state(command)

        return CrtkArmServer(
            self.bus,
            CrtkTopics(namespace=self.namespace(n)),
            on_state_command=state_command,
            on_move_cp=lambda T: self.on_pose(n, T),
            on_servo_cp=lambda T: self.on_pose(n, T),
            on_move_jaw=lambda a: self.on_jaw(n, a),
            on_servo_jaw=lambda a: self.on_jaw(n, a),
            on_hold=lambda: self.on_hold(n),
        )

    def _publish_loop(self, servers: dict[str, Any]) -> None:
        period = 1.0 / self.publish_hz
        while not self.bus.is_shutdown() and not self._stop.is_set():
            self._publish_states(servers)
            time.sleep(period)

    def _publish_states(self, servers: dict[str, Any]) -> None:
        """Both arms' state topics, now, stamped on the simulated clock."""
        with self.lock:
            snapshot = dict(self._snapshot)
            ops = {n: (s.model.state, s.model.homed, s.model.busy) for n, s in self.arms.items()}
            stamp = self.bus.stamp(self.sim_time)  # the robot's stamps are on its (simulated) clock
        for n in ARMS:
            T_meas, T_set, jaw, force = snapshot[n]
            servers[n].publish(T_meas, T_set, jaw, *ops[n], stamp=stamp, force_base=force)


def _unit_clip(a: np.ndarray) -> np.ndarray:
    """Scale ``a`` so that no entry exceeds 1 in magnitude (keeps the direction, unlike np.clip)."""
    peak = float(np.abs(a).max())
    return a / peak if peak > 1.0 else a


def _round(a: np.ndarray) -> list:
    return np.round(np.asarray(a, dtype=float), 9).tolist()


def main(argv: Sequence[str] | None = None) -> int:
    from avsi_gym.cli import non_negative_int, positive_float

    parser = argparse.ArgumentParser(prog="avsi-dvrk sim-server", description=__doc__.split("\n\n")[0])
    parser.add_argument("--shunt-od-mm", type=positive_float, default=8.0)
    parser.add_argument("--vessel-angle-deg", type=float, default=0.0)
    parser.add_argument("--seed", type=non_negative_int, default=0, help="the first episode's seed; episode k has seed + k")
    parser.add_argument("--write-config", type=Path, default=None, metavar="PATH", help="write the matching dvrk.yaml here (else print it)")
    parser.add_argument("--prefix", default="", help="namespace prefix of every topic, e.g. /sim (default: /PSM1, /PSM2, /avsi_sim)")
    parser.add_argument("--time-limit-s", type=positive_float, default=None, help="the env's time limit (default: its own, 30 s)")
    parser.add_argument("--camera-period", type=positive_float, default=1.0, help="seconds between rendered camera frames")
    add_ros_arguments(parser)
    parser.add_argument("--master-timeout", type=positive_float, default=5.0)
    parser.add_argument("--start-master", action="store_true",
                        help=f"ROS 1: start a ROS master on 127.0.0.1 (at $ROS_MASTER_URI, default {DEFAULT_MASTER_URI}) unless one answers there; it stops with the server")  # fmt: skip
    args = parser.parse_args(argv)
    if args.prefix and not args.prefix.startswith("/"):
        parser.error(f"--prefix must start with '/', got {args.prefix!r}")
    if args.start_master and args.ros == 2:
        parser.error("--start-master is for ROS 1; ROS 2 has no master (participants find each other in their DDS domain)")
    # SIGTERM (kill, timeout, a scheduler) ends the server through its clean-up, so the master it started goes too
    signal.signal(signal.SIGTERM, lambda signum, frame: sys.exit(128 + signum))
    own_master = None
    try:
        try:
            own_master, uri = _master(args)
            bus = open_bus(args.ros, master_uri=uri, domain_id=args.domain_id, localhost_only=args.localhost_only,
                           timeout_s=args.master_timeout, node_name="avsi_sim_dvrk")  # fmt: skip
        except ArmError as exc:
            print(f"sim-server: {exc}", file=sys.stderr)
            return 1
        return _serve(args, bus)
    finally:
        stop_master(own_master)


def _master(args: argparse.Namespace):
    """(the master process this server started or None, the master URI or None for $ROS_MASTER_URI)."""
    if not args.start_master:
        return None, None
    uri = os.environ.get("ROS_MASTER_URI") or DEFAULT_MASTER_URI
    proc = start_master(uri, timeout_s=max(args.master_timeout, 10.0))
    print(f"sim-server: {'started a ROS master' if proc else 'using the ROS master already running'} at {uri}", flush=True)
    return proc, uri


def _serve(args: argparse.Namespace, bus: Bus) -> int:
    server = SimDvrk(args.shunt_od_mm, args.vessel_angle_deg, args.seed, prefix=args.prefix, camera_period_s=args.camera_period, time_limit_s=args.time_limit_s)
    text = yaml.safe_dump(server.config(bus), sort_keys=False)
    if args.write_config:
        args.write_config.write_text(f"# written by avsi-dvrk sim-server (seed {args.seed}); see avsi_gym/dvrk/dvrk.example.yaml\n{text}")
        print(f"sim-server: wrote {args.write_config}", flush=True)
    else:
        print(text, flush=True)
    names = ", ".join(server.namespace(n) for n in ARMS)
    print(f"sim-server: serving {names} and {server.topic('camera')} on {bus.where}", flush=True)

    def report(verdict: dict) -> None:
        print(f"sim-server: verdict {json.dumps(verdict)}", flush=True)

    def new_episode(record: dict) -> None:
        how = "kept: nothing has moved in it yet" if record["kept"] else "ready"
        print(f"sim-server: episode {record['episode']} (seed {record['seed']}) {how}", flush=True)

    try:
        server.serve(bus, on_verdict=report, on_episode=new_episode)
    except KeyboardInterrupt:
        pass
    finally:
        server.env.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
