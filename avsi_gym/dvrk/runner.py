"""One trial on a dVRK: camera -> rim perception -> observation -> policy -> safety layer -> arms.

    frame = camera.capture()                       once, at the start (the paper perceives once)
    estimate = perception.run(frame, fixed points)  the env's own RimPerception and weights
    every tick (1 / rate_hz on the run's clock):
        states -> world poses -> stage -> 38-vector observation (exactly the env's)
        policy.predict -> action -> world setpoints (env semantics) -> base-frame targets
        [--confirm-each: ask] -> SafetyLayer -> servo_cp / jaw move_jp
    until the trial is complete (the env's own end condition), the time limit,
    a refusal, a declined motion, an error or Ctrl-C; then both arms are held.

Everything is written to the run folder as it happens (``RunLog``): the frame,
``log.jsonl`` (perception, every tick's observation, action, commands and
measured poses, each refusal), a copy of ``config.yaml`` and ``summary.json``.
``dry_run`` swaps the arms for :class:`RecordingArm` (states read, nothing
sent, not even a hold) and keeps the safety layer, so a dry run also shows
which command the layer would refuse. With ``home`` it records the enabling
and homing it would send and goes on as if they had happened (the arms read
ENABLED and homed, where they are), so it also runs on arms nobody homed yet.

Against ``avsi-dvrk sim-server`` (a config naming ``ros.sim_namespace``) a run
starts by asking the bench for a fresh episode and ends by reading the
simulator's verdict of it (:mod:`avsi_gym.dvrk.sim_bench`), kept in the
summary; on a robot a person readies the bench and judges the trial.

Why this module knows no policy: ``avsi_gym`` must not import ``policies``
(imports point one way, avsi_gym <- policies <- train/eval/deploy). The runner
takes any object with SB3's ``predict`` and the
:class:`~avsi_gym.policy_context.PolicyContext` the policy was built for, made
by :func:`trial_context` from the config: the arms, the scene with the trial's
shunt, the tick's period and what a dVRK can sense (each arm's ``measured_cf``,
:class:`GripForceGauge`). It allows no privileged sensor, so a model observing
what only the simulator measures is refused when it is loaded, naming it;
``deploy.run`` loads the policy (``policies.loading.load_policy``) and runs this.

Time: one tick moves the setpoints as one env step of ``context.control_dt``.
``control_dt = speed_scale / rate_hz``: at ``speed_scale`` 1 the arms move at
the envs' speeds, below 1 the same trajectory is played slower (the policy,
its dwell times and the time limit all run on tick time, not wall time).
The ticks, the safety layer's speed and stale-state rules and the arms' receive
stamps read one clock (:mod:`avsi_gym.dvrk.clock`): the wall clock for a robot,
the simulator's published time against ``avsi-dvrk sim-server``.
"""

from __future__ import annotations

import json
import logging
import math
import shutil
import time
from collections.abc import Callable, Mapping
from dataclasses import replace
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from avsi_gym.dvrk.arm import ENABLED, Arm, ArmState, ArmTimeout, rotation_angle
from avsi_gym.dvrk.camera import Camera, CameraFrame
from avsi_gym.dvrk.config import DvrkConfig
from avsi_gym.dvrk.observation import ARMS, ActionMapper, ArmSetpoint, Calibration, StageTracker, build_observation
from avsi_gym.dvrk.safety import SafetyLayer, SafetyViolation
from avsi_gym.dvrk.sim_bench import SimBench
from avsi_gym.dvrk.tool_tracking import DvrkToolTracker, TrackerReading
from avsi_gym.perception.frames import RGBDFrame
from avsi_gym.perception.oracle import RimEstimate
from avsi_gym.policy_context import PolicyContext, Sensor, Sensors, SensorSpec
from avsi_gym.scene.spec import MM, SceneSpec
from avsi_gym.sim import JAW_CLOSED_THRESHOLD

LOG = logging.getLogger(__name__)

TRACKING_FRACTION_OF_STEP = 0.8
"""Setpoints stay within this fraction of the safety layer's ``max_step_m`` and
``max_step_rad`` of the measured tip, so that an arm lagging its setpoint is waited for, not refused."""
MIN_TICK_SPACING = 0.75
"""Two ticks are never closer than this fraction of the period (a late tick is not
followed by an early one), so the layer's speed rule sees the planned speed."""
SPEED_MARGIN = 0.8
"""Poses are sent no faster than this fraction of the layer's ``max_speed_m_s`` and
``max_angular_speed_rad_s`` (the runner waits), so timing jitter is never a refusal."""
POSE_CHANGE_M = 1e-7
JAW_CHANGE_RAD = 1e-4
"""A target this close to the last one sent is not sent again: servo_cp holds the
last setpoint, and re-sending jaw/move_jp would restart the jaw's trajectory."""
VERDICT_TIMEOUT_S = 30.0
"""Wall seconds a run that ended with the trial (completed, time limit) waits for the
simulator's verdict: the env judges at the same moment, give or take a few ticks and
its end-of-trial retract, which is slow on a loaded machine."""
EPISODE_TIMEOUT_S = 60.0
"""Wall seconds for the simulator's answer to a reset (the env's reset renders and settles)."""


class RunnerError(RuntimeError):
    """The run cannot start or go on; the message says why."""


class GripForceGauge:
    """The dVRK's ``grip_forces`` sensor (``avsi_gym.policy_context``; ``AVSIEnv.grip_forces``
    in the simulator), which a force-observing residual reads: per arm, the magnitude of its ``measured_cf`` force less the
    reading of the run's first tick, when PSM1 holds nothing and PSM2 only the shunt
    (a tare: the dVRK's wrench estimate has an offset of its own).

    The runner feeds it every tick's states (:meth:`update`); a policy calls it.
    """

    def __init__(self) -> None:
        self._tare: dict[str, np.ndarray] = {}
        self._states: Mapping[str, ArmState] = {}

    def update(self, states: Mapping[str, ArmState]) -> None:
        self._states = states
        for name, state in states.items():
            if name not in self._tare and state.force_base is not None:
                self._tare[name] = np.asarray(state.force_base, dtype=np.float64).copy()

    def __call__(self) -> tuple[float, float]:
        """(PSM1, PSM2) in N; RunnerError for an arm that publishes no ``measured_cf``."""
        forces = []
        for name in ARMS:
            state = self._states.get(name)
            if state is None or state.force_base is None:  # update() tares every force it sees
                raise RunnerError(
                    f"{name} publishes no measured_cf (its estimated wrench), which this policy observes; "
                    "enable it on the dVRK or set the topic in dvrk.yaml"
                )
            forces.append(float(np.linalg.norm(np.asarray(state.force_base) - self._tare[name])))
        return forces[0], forces[1]


class Policy(Protocol):
    def predict(self, observation: np.ndarray, state: Any = None, episode_start: Any = None, deterministic: bool = True) -> tuple[np.ndarray, Any]: ...


MEASURED_CF_GRIP_FORCES = SensorSpec(
    "grip_forces", "(PSM1, PSM2): force, N, on PSM1's grasp of the rim and on PSM2's grip of the shunt", False,
    "each arm's measured_cf (its estimated wrench) less the run's first reading (GripForceGauge)",
)  # fmt: skip
"""The dVRK's implementation of the ``grip_forces`` sensor (not privileged: a robot measures it)."""
PROVIDER = "the dVRK runner"
"""How a refusal names the runner's context."""


def trial_scene(shunt_od_m: float) -> SceneSpec:
    """The scene of a dVRK trial: ``AVSI/ShuntInsertion-v0``'s, with this shunt."""
    base = SceneSpec()
    return replace(base, shunt=replace(base.shunt, outer_diameter=float(shunt_od_m)))


def trial_context(shunt_od_m: float, control_dt: float, active_arms: tuple[str, ...] = ARMS,
                  grip_forces: GripForceGauge | None = None, tool_tracker: DvrkToolTracker | None = None) -> PolicyContext:  # fmt: skip
    """The context a policy for a dVRK trial is built for: ``AVSI/ShuntInsertion-v0``'s arms and
    scene with this shunt, one tick's ``control_dt``, and the sensors a dVRK and its camera give:
    the grip forces when a ``GripForceGauge`` is given (the runner feeds it every tick), and each
    arm's calibration error and the shunt's placement in PSM2's jaw when a ``DvrkToolTracker`` is
    (for :func:`trial_scene`; the runner measures with it once, from the frame it finds the rim in).
    Privileged sensors are refused: a robot has no simulator to measure them."""
    scene = trial_scene(shunt_od_m)
    if tool_tracker is not None and tool_tracker.scene != scene:
        raise ValueError("the tool tracker is for another scene than the trial's: make it with DvrkToolTracker(trial_scene(shunt_od_m))")
    sensors = () if grip_forces is None else (Sensor(MEASURED_CF_GRIP_FORCES, grip_forces),)
    sensors += () if tool_tracker is None else tool_tracker.sensors
    return PolicyContext(tuple(active_arms), scene, float(control_dt), Sensors(sensors), provider=PROVIDER,
                         allows_privileged=False)  # fmt: skip


def _gauges(context: PolicyContext) -> list[GripForceGauge]:
    """The context's sensors that the runner feeds with each tick's arm states."""
    return [s.read for s in context.sensors if isinstance(s.read, GripForceGauge)]


def _tool_tracker(context: PolicyContext) -> DvrkToolTracker | None:
    """The context's tool tracker (the runner measures with it before the first tick), or None."""
    return next((s.read.tracker for s in context.sensors if isinstance(s.read, TrackerReading)), None)


class RecordingArm(Arm):
    """A dry run's arm: reads the real arm's state, records every command, sends none (not even holds).

    ``enable``/``home`` record what :class:`~avsi_gym.dvrk.crtk.CrtkArm` would send
    (enable unless ENABLED, home unless homed) and from then on the state reads ENABLED
    and homed, with the pose, jaw and stamps the real arm reports: the safety layer then
    judges each command as it would after that homing. What the dry run cannot show is
    the homing's own motion (the joints to the home pose): its path starts where the arm is.
    """

    def __init__(self, arm: Arm) -> None:
        self.name, self._arm = arm.name, arm
        self.commands: list[tuple[str, Any]] = []
        self._enabled = self._homed = False  # what the recorded (unsent) commands would have made of it

    def state(self) -> ArmState:
        s = self._arm.state()
        if not (self._enabled or self._homed):
            return s
        enabled = s.enabled or self._enabled
        return replace(s, enabled=enabled, homed=s.homed or self._homed, operating_state=ENABLED if enabled else s.operating_state)

    def move_cp(self, T_base_tip: np.ndarray) -> None:
        self.commands.append(("move_cp", np.array(T_base_tip)))

    def servo_cp(self, T_base_tip: np.ndarray) -> None:
        self.commands.append(("servo_cp", np.array(T_base_tip)))

    def move_jaw(self, angle: float) -> None:
        self.commands.append(("move_jaw", float(angle)))

    def servo_jaw(self, angle: float) -> None:
        self.commands.append(("servo_jaw", float(angle)))

    def enable(self, timeout_s: float = 5.0) -> None:
        if not self.state().enabled:
            self.commands.append(("enable", None))
        self._enabled = True

    def home(self, timeout_s: float = 30.0) -> None:
        self.enable(timeout_s)
        if not self.state().homed:
            self.commands.append(("home", None))
        self._homed = True

    def hold(self) -> None:
        self.commands.append(("hold", None))


def _jsonable(value: Any) -> Any:
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, Mapping):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_jsonable(v) for v in value]
    if isinstance(value, float) and not math.isfinite(value):
        return str(value)
    return value


def tick_timing(work_s: list[float], clock_t: list[float], period_s: float, paced_s: list[float] | None = None) -> dict[str, Any] | None:
    """How the ticks kept time: the wall time each worked (``work``: reading the states to the last
    publish, which must stay under the period; the pacing's waits for the speed limits are not
    work, ``paced`` counts the ticks that waited), and the spacing of their starts on the run's
    clock (``interval``; ``late``: spacings over 1.5 periods), in milliseconds."""
    if not work_s:
        return None

    def spread(values_s) -> dict[str, float]:
        ms = np.asarray(values_s, dtype=np.float64) * 1e3
        return {"p50": round(float(np.median(ms)), 3), "p90": round(float(np.percentile(ms, 90)), 3),
                "p99": round(float(np.percentile(ms, 99)), 3), "max": round(float(ms.max()), 3)}  # fmt: skip

    intervals = np.diff(clock_t)
    return {
        "ticks": len(work_s),
        "period_ms": round(period_s * 1e3, 3),
        "work_ms": spread(work_s),
        "work_over_period": int(np.sum(np.asarray(work_s) > period_s)),
        "paced": int(np.sum(np.asarray(paced_s) > 0)) if paced_s is not None else 0,
        "interval_ms": spread(intervals) if len(intervals) else None,
        "late": int(np.sum(intervals > 1.5 * period_s)),
    }


class RunLog:
    """The run folder: ``frames/NNNNNN.npz``, ``log.jsonl``, ``config.yaml``, ``summary.json``."""

    def __init__(self, run_dir: Path, config_path: Path | None) -> None:
        self.dir = Path(run_dir)
        (self.dir / "frames").mkdir(parents=True, exist_ok=False)
        if config_path is not None:
            shutil.copyfile(config_path, self.dir / "config.yaml")
        self._log = open(self.dir / "log.jsonl", "w")
        self._frames = 0

    @staticmethod
    def new_dir(root: Path = Path("runs")) -> Path:
        """``runs/dvrk-<UTC timestamp>``."""
        return Path(root) / f"dvrk-{datetime.now(timezone.utc).strftime('%Y%m%dT%H%M%S.%fZ')}"

    def frame(self, frame: CameraFrame) -> Path:
        path = self.dir / "frames" / f"{self._frames:06d}.npz"
        frame.save(path)
        self._frames += 1
        return path

    def write(self, event: str, **fields: Any) -> None:
        self._log.write(json.dumps({"event": event, "wall": time.time(), **_jsonable(fields)}) + "\n")
        self._log.flush()

    def summary(self, **fields: Any) -> dict:
        data = _jsonable(fields)
        (self.dir / "summary.json").write_text(json.dumps(data, indent=2) + "\n")
        return data

    def close(self) -> None:
        self._log.close()


def estimate_record(estimate: RimEstimate) -> dict[str, Any]:
    c, g = estimate.circle, estimate.grasp
    return {
        "found": bool(estimate.found),
        "centre": c.centre,
        "normal": c.normal,
        "radius": float(c.radius),
        "grasp_point": g.grasp_point,
        "fixed_points": estimate.fixed_points,
    }


class Runner:
    """One trial; see the module docstring. ``confirm(text) -> bool`` is asked before every
    tick that moves something (``--confirm-each``); ``clock``/``sleep`` are for tests."""

    def __init__(
        self,
        config: DvrkConfig,
        arms: Mapping[str, Arm],
        camera: Camera,
        perception: Any,
        policy: Policy,
        context: PolicyContext,
        log: RunLog,
        dry_run: bool = False,
        confirm: Callable[[str], bool] | None = None,
        home: bool = False,
        seed: int = 0,
        clock: Callable[[], float] = time.monotonic,
        sleep: Callable[[float], None] = time.sleep,
        bench: SimBench | None = None,
    ) -> None:
        missing = [n for n in ARMS if n not in arms]
        if missing:
            raise RunnerError(f"the trial needs both PSMs; dvrk.yaml has no {', '.join(missing)}")
        self.config, self.camera, self.perception, self.policy, self.context, self.log = config, camera, perception, policy, context, log
        self.dry_run, self.confirm, self.home, self.clock, self.sleep = dry_run, confirm, home, clock, sleep
        if context.allows_privileged or context.sensors.privileged:
            raise RunnerError(f"a dVRK run uses no privileged sensor (the simulator's alone), and this context allows them "
                              f"({', '.join(context.sensors.privileged) or 'none given'}): build it with trial_context")  # fmt: skip
        self._gauges = _gauges(context)
        self.tool_tracker = _tool_tracker(context)
        self.bench = bench  # a sim-server's bench, None on a robot
        self.episode: dict[str, Any] | None = None
        self.arms: dict[str, Arm] = {n: RecordingArm(a) if dry_run else a for n, a in arms.items()}
        self.layer = SafetyLayer(self.arms, config.limits(), config.stale_after_s, clock=clock)
        self.calib = Calibration(config.T_world_cam, config.T_cam_arm)
        self.rng = np.random.default_rng(seed)
        self.period_s = config.control_period_s
        self.ticks = 0
        self.tick_work_s: list[float] = []  # wall seconds each tick worked, from reading the states to the last publish
        self.tick_paced_s: list[float] = []  # wall seconds each tick waited before a command to keep to the speed limits
        self._paced_s = 0.0
        self.tick_clock_t: list[float] = []  # the run's clock at each tick's start
        self.stage = "dilation"
        self.estimate: RimEstimate | None = None
        self.frame: RGBDFrame | None = None  # the one camera frame: the rim and the tools are measured in it
        self._sent_T: dict[str, np.ndarray | None] = {n: None for n in ARMS}
        self._sent_jaw: dict[str, float | None] = {n: None for n in ARMS}
        self._sent_at: dict[str, float] = {n: -math.inf for n in ARMS}

    # ---- the run ------------------------------------------------------------

    def run(self) -> dict:
        """The trial, ending with both arms held whatever happens; returns the summary."""
        started, t0, wall0 = datetime.now(timezone.utc), self.clock(), time.monotonic()
        status, detail = "error", ""
        try:
            with self.layer:
                status, detail = self._run()
        except SafetyViolation as exc:
            status, detail = "refused", str(exc)
        except KeyboardInterrupt:
            status, detail = "interrupted", "Ctrl-C"
        except Exception as exc:  # noqa: BLE001 - logged, summarised, arms held
            status, detail = "error", f"{type(exc).__name__}: {exc}"
            LOG.exception("run failed")
        finally:
            self.layer.hold_all(f"run ended: {status}")
            for r in self.layer.refusals:
                self.log.write("refusal", time=r.time, arm=r.arm, command=r.command, rule=r.rule, detail=r.detail)
            self.log.write("tick_work", work_s=np.round(self.tick_work_s, 6), paced_s=np.round(self.tick_paced_s, 6))
            self.log.write("end", status=status, detail=detail)
        verdict = self._verdict(status)
        summary = self.log.summary(
            status=status,
            detail=detail,
            verdict=verdict,
            episode=self.episode,
            dry_run=self.dry_run,
            ticks=self.ticks,
            stage=self.stage,
            rate_hz=self.config.rate_hz,
            control_dt=self.context.control_dt,
            policy_time_s=self.ticks * self.context.control_dt,
            clock_time_s=self.clock() - t0,  # on the run's clock: the simulator's time against a sim-server
            wall_time_s=time.monotonic() - wall0,
            tick_timing=tick_timing(self.tick_work_s, self.tick_clock_t, self.period_s, self.tick_paced_s),
            started_utc=started.isoformat(),
            estimate=None if self.estimate is None else estimate_record(self.estimate),
            tool_tracking=None if self.tool_tracker is None or self.tool_tracker.result is None else self.tool_tracker.record(),
            refusals=[{"arm": r.arm, "command": r.command, "rule": r.rule, "detail": r.detail} for r in self.layer.refusals],
            # forwarded by the safety layer: to the robot, or to the recording arms of a dry run
            commands_forwarded={n: len(self.layer.sent(n)) for n in ARMS},
            commands_sent_to_robot={n: 0 if self.dry_run else len(self.layer.sent(n)) for n in ARMS},
        )
        self.log.close()
        return summary

    def _run(self) -> tuple[str, str]:
        self._start_episode()
        self._prepare_arms()
        estimate = self.estimate = self._perceive()
        if not estimate.found:
            return "rim_not_found", "perception did not find the rim: nothing was moved"
        states = self._states()
        T_world_tip = {n: self.calib.to_world(n, s.T_base_tip) for n, s in states.items()}
        jaws = {n: s.jaw for n, s in states.items()}
        self._track_tools(T_world_tip, jaws)
        if not jaws["psm2"] < JAW_CLOSED_THRESHOLD:  # the env's trial starts with the shunt held
            raise RunnerError(
                f"psm2's jaw is at {math.degrees(jaws['psm2']):.1f} deg, not closed (< {math.degrees(JAW_CLOSED_THRESHOLD):.0f} deg): "
                "put the shunt in PSM2's closed jaw first (an open jaw is the release stage: the trial would end at once)"
            )
        specs = {"psm1": self.context.scene.psm1, "psm2": self.context.scene.psm2}
        limits = self.config.limits()
        tracking_m = {n: min(specs[n].max_tracking_error, TRACKING_FRACTION_OF_STEP * limits[n].max_step_m) for n in ARMS}
        tracking_rad = {n: TRACKING_FRACTION_OF_STEP * limits[n].max_step_rad for n in ARMS}
        mapper = ActionMapper.start(
            specs, self.context.arms, self.context.control_dt, estimate.circle.centre, T_world_tip, jaws, tracking_m, tracking_rad
        )
        tracker = StageTracker(T_world_tip["psm2"][:3, 3].copy())
        self._sent_jaw = dict(jaws)
        next_tick = last_tick = self.clock()
        while True:
            if self.ticks:
                next_tick, last_tick = self._wait(next_tick, last_tick)
            outcome = self._tick(mapper, tracker)
            if outcome is not None:
                return outcome
            self.ticks += 1

    def _tick(self, mapper: ActionMapper, tracker: StageTracker) -> tuple[str, str] | None:
        work_started, clock_t, self._paced_s = time.perf_counter(), self.clock(), 0.0
        states = self._states()
        T_world_tip = {n: self.calib.to_world(n, s.T_base_tip) for n, s in states.items()}
        jaws = {n: float(s.jaw) for n, s in states.items()}
        self.stage = tracker.update(mapper.setpoints["psm2"].p_world, jaws["psm2"])
        if tracker.trial_complete(jaws):
            return "completed", "the shunt and the rim are released (the env's end condition)"
        t_policy = self.ticks * self.context.control_dt
        if t_policy >= self.config.time_limit_s - 1e-9:
            return "time_limit", f"{self.config.time_limit_s:g} s of trial time"
        obs = build_observation(self.estimate, T_world_tip, jaws, self.stage, self.config.shunt_od_m, t_policy / self.config.time_limit_s)
        for gauge in self._gauges:
            gauge.update(states)
        action, _ = self.policy.predict(obs, episode_start=np.array([self.ticks == 0]), deterministic=True)
        action = np.asarray(action, dtype=np.float64)
        setpoints = mapper.step(action, T_world_tip)  # ValueError for a malformed action: the run ends, arms held
        commands = self._commands(setpoints)
        self.log.write(
            "tick",
            tick=self.ticks,
            t=t_policy,
            clock_t=clock_t,  # the run's clock at the tick's start (a sim-server's simulated time)
            stage=self.stage,
            obs=obs,
            action=action,
            measured={n: {"T_base_tip": s.T_base_tip, "jaw": s.jaw, "p_world": T_world_tip[n][:3, 3], "force_base": s.force_base}
                      for n, s in states.items()},  # fmt: skip
            commands=commands,
        )
        if commands and self.confirm is not None and not self.confirm(self._describe(commands, T_world_tip)):
            return "declined", f"motion of tick {self.ticks} declined at the terminal"
        self._send(commands)
        # states, observation, policy, safety layer, publish; not the pacing's wait for the speed limit
        self.tick_work_s.append(time.perf_counter() - work_started - self._paced_s)
        self.tick_paced_s.append(self._paced_s)
        self.tick_clock_t.append(clock_t)
        return None

    # ---- pieces -------------------------------------------------------------

    def _start_episode(self) -> None:
        """A sim-server's bench: a fresh episode for this trial, and arm states from it."""
        if self.bench is None:
            return
        self.episode = self.bench.reset(timeout_s=EPISODE_TIMEOUT_S)
        self.log.write("episode", **self.episode)
        deadline = time.monotonic() + max(self.config.connect_timeout_s, 5.0)
        for name, arm in self.arms.items():  # states stamped after the reset are the new episode's
            while not arm.state().stamp > self.episode["sim_time"]:
                if time.monotonic() > deadline:
                    raise ArmTimeout(f"{name}: no state of episode {self.episode['episode']} after the bench's reset")
                time.sleep(0.01)

    def _verdict(self, status: str) -> dict[str, Any] | None:
        """The simulator's verdict of this run's episode, when the trial ran to its end
        (a dry run moves nothing, an early end leaves the env to its time limit)."""
        if self.bench is None or self.episode is None or self.dry_run or status not in ("completed", "time_limit"):
            return None
        try:
            verdict = self.bench.verdict(self.episode["episode"], VERDICT_TIMEOUT_S)
        except KeyboardInterrupt:  # the arms are held already; the wait is all Ctrl-C ends here
            verdict = None
        self.log.write("verdict", verdict=verdict)
        return verdict

    def _prepare_arms(self) -> None:
        for name in ARMS:
            safe = self.layer.arm(name)
            if self.home:  # a dry run's arms record it (RecordingArm), nothing is sent
                safe.home(timeout_s=max(self.config.connect_timeout_s, 30.0))
                arm = self.arms[name]
                self.log.write("home", arm=name, sent=not self.dry_run, recorded=[k for k, _ in arm.commands] if isinstance(arm, RecordingArm) else None)
            s = safe.state()
            if not (s.enabled and s.homed):
                raise RunnerError(f"{name} is {s.operating_state}, homed {s.homed}: enable and home it (dVRK console, or --home)")

    def _perceive(self) -> RimEstimate:
        frame = self.camera.capture()
        path = self.log.frame(frame)
        rgbd = self.frame = frame.to_rgbd(self.config.T_world_cam)
        fixed = self.config.fixed_points_world
        result = self.perception.run(rgbd, fixed, self.rng, p_world_roi=fixed.mean(axis=0))
        self.log.write(
            "perception",
            frame=str(path.relative_to(self.log.dir)),
            T_world_cam=self.config.T_world_cam,
            K=frame.K,
            estimate=estimate_record(result.estimate),
            n_points=result.n_points,
            n_inliers=result.n_inliers,
            reason=result.reason,
            timings_s=result.timings_s,
        )
        return result.estimate

    def _track_tools(self, T_world_tip: Mapping[str, np.ndarray], jaws: Mapping[str, float]) -> None:
        """The tools in the rim's frame, once, before the arms move (a context with a tool tracker)."""
        if self.tool_tracker is None:
            return
        start = time.perf_counter()
        self.tool_tracker.measure(self.frame, T_world_tip, jaws)
        self.log.write("tool_tracking", **self.tool_tracker.record(), time_s=time.perf_counter() - start)

    def _states(self) -> dict[str, ArmState]:
        return {n: self.layer.arm(n).state() for n in ARMS}

    def _commands(self, setpoints: Mapping[str, ArmSetpoint]) -> list[dict[str, Any]]:
        """The commands of this tick: a pose or jaw target that differs from the last one sent."""
        out = []
        for n in ARMS:
            T_base = self.calib.to_base(n, setpoints[n].T_world_tip)
            last = self._sent_T[n]
            if last is None or np.abs(T_base - last).max() > POSE_CHANGE_M:
                out.append({"arm": n, "kind": "servo_cp", "value": T_base, "p_world": setpoints[n].p_world})
            jaw = setpoints[n].jaw_goal
            if self._sent_jaw[n] is None or abs(jaw - self._sent_jaw[n]) > JAW_CHANGE_RAD:
                out.append({"arm": n, "kind": "move_jaw", "value": jaw})
        return out

    def _send(self, commands: list[dict[str, Any]]) -> None:
        for c in commands:
            safe = self.layer.arm(c["arm"])
            if c["kind"] == "servo_cp":
                self._pace(c["arm"], c["value"])
                safe.servo_cp(c["value"])
                self._sent_T[c["arm"]], self._sent_at[c["arm"]] = c["value"], self.clock()
            else:
                safe.move_jaw(c["value"])
                self._sent_jaw[c["arm"]] = c["value"]

    def _pace(self, arm: str, T_base: np.ndarray) -> None:
        """Wait until this pose is within ``SPEED_MARGIN`` of the layer's speed limits since the
        last one sent: a tick delayed by the machine must not make the next one look fast."""
        last = self._sent_T[arm]
        if last is None:
            return
        lim = self.config.arms[arm].limits
        need = max(
            float(np.linalg.norm(T_base[:3, 3] - last[:3, 3])) / (SPEED_MARGIN * lim.max_speed_m_s),
            rotation_angle(last[:3, :3], T_base[:3, :3]) / (SPEED_MARGIN * lim.max_angular_speed_rad_s),
        )
        wait = self._sent_at[arm] + need - self.clock()
        if wait > 0:
            started = time.perf_counter()
            self.sleep(wait)
            self._paced_s += time.perf_counter() - started

    @staticmethod
    def _describe(commands: list[dict[str, Any]], T_world_tip: Mapping[str, np.ndarray]) -> str:
        parts = []
        for c in commands:
            if c["kind"] == "servo_cp":
                step = np.linalg.norm(c["p_world"] - T_world_tip[c["arm"]][:3, 3])
                parts.append(f"{c['arm']} servo_cp to world {np.round(c['p_world'] / MM, 2).tolist()} mm ({step / MM:.2f} mm from its tip)")
            else:
                parts.append(f"{c['arm']} jaw to {math.degrees(c['value']):.1f} deg")
        return "; ".join(parts)

    def _wait(self, next_tick: float, last_tick: float) -> tuple[float, float]:
        next_tick += self.period_s
        now = self.clock()
        if now - next_tick > self.period_s:  # more than a tick late: start again from now
            next_tick = now
        target = max(next_tick, last_tick + MIN_TICK_SPACING * self.period_s)
        if target > now:
            self.sleep(target - now)
        return next_tick, self.clock()
