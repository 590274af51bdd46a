"""The runner offline: real simulator frames and the real U-Net pipeline, in-process arms
that report the simulator's poses. A dry run sends nothing, a declined motion stops the
run with both arms held, and so do Ctrl-C, a refusal and a malformed action."""

from __future__ import annotations

import json
import time
from dataclasses import replace

import numpy as np
import pytest

from avsi_gym.dvrk.arm import ENABLED, Arm, ArmState
from avsi_gym.dvrk.camera import Camera, CameraFrame
from avsi_gym.dvrk.config import parse_config
from avsi_gym.dvrk.observation import ARMS
from avsi_gym.dvrk.runner import GripForceGauge, RunLog, Runner, RunnerError, trial_context
from avsi_gym.dvrk.sim_server import SimDvrk
from avsi_gym.perception.pipeline import RimPerception
from avsi_gym.perception.render import PAINTED_RIM_THICKNESS
from avsi_gym.perception.segmenter import load_segmenter
from avsi_gym.policy_context import PolicyContext
from policies.scripted import ScriptedPolicy


class BenchArm(Arm):
    """An enabled, homed arm standing still at a pose; counts what reaches it."""

    def __init__(self, name: str, T_base_tip: np.ndarray, jaw: float) -> None:
        self.name, self.T, self.jaw = name, T_base_tip, jaw
        self.commands: list[tuple[str, object]] = []
        self.holds = 0
        self.operating_state = ENABLED
        self.force_base: np.ndarray | None = None  # measured_cf, N, when this arm publishes one

    def state(self) -> ArmState:
        now = time.monotonic()
        force = None if self.force_base is None else self.force_base.copy()
        return ArmState(self.T.copy(), self.jaw, now, now, self.operating_state == ENABLED, True, False, self.operating_state,
                        force_base=force)  # fmt: skip

    def move_cp(self, T):
        self.commands.append(("move_cp", T))

    def servo_cp(self, T):
        self.commands.append(("servo_cp", T))

    def move_jaw(self, a):
        self.commands.append(("move_jaw", a))

    def servo_jaw(self, a):
        self.commands.append(("servo_jaw", a))

    def enable(self, timeout_s=5.0):
        pass

    def home(self, timeout_s=30.0):
        pass

    def hold(self):
        self.holds += 1


class StillCamera(Camera):
    def __init__(self, frame: CameraFrame) -> None:
        self.frame = frame

    def capture(self) -> CameraFrame:
        return self.frame


@pytest.fixture(scope="module")
def bench():
    """The simulator-backed dVRK's scene and config, without ROS; the shipped U-Net."""
    server = SimDvrk(8.0, 0.0, seed=1)
    frame = server.base.workspace_frame(np.random.default_rng(5))  # what the server serves
    snapshot = server._read_state()
    perception = RimPerception(load_segmenter("unet"), rim_thickness=PAINTED_RIM_THICKNESS)
    yield server, CameraFrame(frame.rgb, frame.depth, frame.K, 0.0), snapshot, perception
    server.env.close()


def _runner(bench, tmp_path, time_limit_s=0.4, policy=None, **kwargs):
    server, frame, snapshot, perception = bench
    doc = server.config(None)
    doc["task"]["time_limit_s"] = time_limit_s
    config = parse_config(doc)
    arms = {n: BenchArm(n, snapshot[n][0], snapshot[n][2]) for n in ARMS}
    context = trial_context(config.shunt_od_m, 1.0 / config.rate_hz, grip_forces=GripForceGauge())
    policy = policy or ScriptedPolicy.for_env(context)
    log = RunLog(tmp_path / "run", None)
    return Runner(config, arms, StillCamera(frame), perception, policy, context, log, **kwargs), arms


def _events(tmp_path, kind):
    return [e for e in map(json.loads, (tmp_path / "run" / "log.jsonl").read_text().splitlines()) if e["event"] == kind]


def test_dry_run_computes_and_logs_everything_and_sends_nothing(bench, tmp_path):
    runner, arms = _runner(bench, tmp_path, dry_run=True)
    summary = runner.run()
    assert summary["status"] == "time_limit" and summary["ticks"] == 10
    assert summary["estimate"]["found"]
    for arm in arms.values():
        assert arm.commands == [] and arm.holds == 0  # not even the final hold reached the arm
    recorded = {n: [kind for kind, _ in runner.arms[n].commands] for n in ARMS}
    assert all("servo_cp" in kinds and kinds[-1] == "hold" for kinds in recorded.values())
    assert summary["commands_sent_to_robot"] == {"psm1": 0, "psm2": 0} and summary["commands_forwarded"]["psm1"] > 0
    ticks = _events(tmp_path, "tick")
    assert len(ticks) == 10 and len(ticks[0]["obs"]) == 38 and len(ticks[0]["action"]) == 14
    assert (tmp_path / "run" / "frames" / "000000.npz").is_file() and (tmp_path / "run" / "summary.json").is_file()


def test_declining_a_motion_stops_the_run_with_both_arms_held(bench, tmp_path):
    asked: list[str] = []

    def confirm(text: str) -> bool:
        asked.append(text)
        return len(asked) <= 2

    runner, arms = _runner(bench, tmp_path, time_limit_s=5.0, confirm=confirm)
    summary = runner.run()
    assert summary["status"] == "declined" and summary["ticks"] == 2
    assert len(asked) == 3 and "servo_cp to world" in asked[0]
    sent_ticks = _events(tmp_path, "tick")[:2]
    for n, arm in arms.items():
        assert arm.holds >= 1
        expected = sum(1 for e in sent_ticks for c in e["commands"] if c["arm"] == n)
        assert len(arm.commands) == expected  # the declined tick's commands never left


def test_ctrl_c_holds_both_arms(bench, tmp_path):
    server, *_ = bench
    inner = ScriptedPolicy.for_env(trial_context(0.008, 0.04))
    calls = [0]

    class Interrupted:
        def predict(self, obs, state=None, episode_start=None, deterministic=True):
            calls[0] += 1
            if calls[0] == 3:
                raise KeyboardInterrupt
            return inner.predict(obs, episode_start=episode_start)

    runner, arms = _runner(bench, tmp_path, time_limit_s=5.0, policy=Interrupted())
    summary = runner.run()
    assert summary["status"] == "interrupted"
    assert all(arm.holds >= 1 for arm in arms.values())


def test_a_refusal_ends_the_run_logged_with_both_arms_held(bench, tmp_path):
    inner = ScriptedPolicy.for_env(trial_context(0.008, 0.04))
    holder = {}

    class DisablesPsm1:
        def predict(self, obs, state=None, episode_start=None, deterministic=True):
            holder["n"] = holder.get("n", 0) + 1
            if holder["n"] == 3:
                holder["arms"]["psm1"].operating_state = "DISABLED"  # e.g. the operator's foot pedal
            return inner.predict(obs, episode_start=episode_start)

    runner, arms = _runner(bench, tmp_path, time_limit_s=5.0, policy=DisablesPsm1())
    holder["arms"] = arms
    summary = runner.run()
    assert summary["status"] == "refused" and summary["refusals"][0]["rule"] == "enabled"
    assert _events(tmp_path, "refusal")[0]["arm"] == "psm1"
    assert all(arm.holds >= 1 for arm in arms.values())


def test_a_malformed_action_ends_the_run_before_anything_is_sent(bench, tmp_path):
    class NaNPolicy:
        def predict(self, obs, state=None, episode_start=None, deterministic=True):
            return np.full(14, np.nan), None

    runner, arms = _runner(bench, tmp_path, time_limit_s=5.0, policy=NaNPolicy())
    summary = runner.run()
    assert summary["status"] == "error" and "NaN or infinite" in summary["detail"]
    assert all(arm.commands == [] and arm.holds >= 1 for arm in arms.values())


class ForceReadingPolicy:
    """The scripted controller, reading the grip forces each tick as a force-observing residual does."""

    def __init__(self, context: PolicyContext, on_tick=None) -> None:
        self.context, self.on_tick, self.seen = context, on_tick, []
        self.scripted = ScriptedPolicy.for_env(context)

    def predict(self, obs, state=None, episode_start=None, deterministic=True):
        self.seen.append(self.context.sensors["grip_forces"]())
        if self.on_tick is not None:
            self.on_tick(len(self.seen))
        return self.scripted.predict(obs, episode_start=episode_start)


def test_a_force_observing_policy_reads_measured_cf_less_its_first_reading(bench, tmp_path):
    runner, arms = _runner(bench, tmp_path, dry_run=True)
    offsets = {"psm1": np.array([0.5, -1.0, 2.0]), "psm2": np.array([0.0, 0.3, -0.2])}
    for name, arm in arms.items():
        arm.force_base = offsets[name].copy()

    def load_the_rim(tick: int) -> None:  # after the first tick PSM1 feels 5 N (3-4-5) more
        arms["psm1"].force_base = offsets["psm1"] + [3.0, 0.0, 4.0]

    runner.policy = ForceReadingPolicy(runner.context, load_the_rim)
    summary = runner.run()
    assert summary["status"] == "time_limit"
    assert runner.policy.seen[0] == (0.0, 0.0)  # the tare: a dVRK's wrench estimate is offset
    assert all(f == pytest.approx((5.0, 0.0)) for f in runner.policy.seen[1:])
    assert _events(tmp_path, "tick")[1]["measured"]["psm1"]["force_base"] == pytest.approx([3.5, -1.0, 6.0])


def test_a_force_observing_policy_without_measured_cf_stops_before_anything_is_sent(bench, tmp_path):
    runner, arms = _runner(bench, tmp_path, time_limit_s=5.0)
    arms["psm1"].force_base = np.zeros(3)  # PSM2 publishes none
    runner.policy = ForceReadingPolicy(runner.context)
    summary = runner.run()
    assert summary["status"] == "error" and "psm2 publishes no measured_cf" in summary["detail"]
    assert all(arm.commands == [] and arm.holds >= 1 for arm in arms.values())
    with pytest.raises(RunnerError, match="psm1 publishes no measured_cf"):
        GripForceGauge()()  # nothing measured yet


def test_the_trial_context_is_what_a_policy_is_built_for():
    context = trial_context(0.008, 0.02)
    assert context.arms == ARMS and context.action_space.shape == (14,) and len(context.sensors) == 0
    assert not context.allows_privileged and context.provider == "the dVRK runner"
    policy = ScriptedPolicy.for_env(context)
    assert policy.control_dt == 0.02 and policy.shunt.outer_diameter == 0.008
    assert replace(context, control_dt=0.04).control_dt == 0.04
    gauge = GripForceGauge()
    sensed = trial_context(0.008, 0.02, grip_forces=gauge)
    assert sensed.sensors.names == ("grip_forces",) and sensed.sensors["grip_forces"].read is gauge
    assert sensed.sensors.privileged == ()


def test_the_runner_refuses_a_context_that_allows_privileged_sensors(bench, tmp_path):
    server, frame, snapshot, perception = bench
    config = parse_config(server.config(None))
    arms = {n: BenchArm(n, snapshot[n][0], snapshot[n][2]) for n in ARMS}
    context = server.env.unwrapped.policy_context()  # the simulator's: its measured offsets are privileged
    with pytest.raises(RunnerError, match="no privileged sensor.*tool_offset, jaw_offset"):
        Runner(config, arms, StillCamera(frame), perception, ScriptedPolicy.for_env(context), context,
               RunLog(tmp_path / "run", None))  # fmt: skip


def test_tick_timing_summarises_work_and_spacing():
    from avsi_gym.dvrk.runner import tick_timing

    work = [0.010] * 97 + [0.020, 0.030, 0.050]
    clock_t = [0.04 * i for i in range(99)] + [0.04 * 98 + 0.08]  # the last tick came two periods after the one before
    timing = tick_timing(work, clock_t, 0.04, paced_s=[0.0] * 98 + [0.03, 0.01])
    assert timing["ticks"] == 100 and timing["period_ms"] == 40.0 and timing["paced"] == 2
    assert timing["work_ms"]["p50"] == pytest.approx(10.0) and timing["work_ms"]["max"] == pytest.approx(50.0)
    assert timing["work_over_period"] == 1 and timing["late"] == 1
    assert timing["interval_ms"]["p50"] == pytest.approx(40.0) and timing["interval_ms"]["max"] == pytest.approx(80.0)
    assert tick_timing([], [], 0.04) is None
