"""The dVRK safety layer without middleware: rules, refusals, holds, and a property test.

The arms are :class:`ModelArm` (the fake PSM's kinematic model on a test
clock), which records every command that reaches it together with the state it
was in, so the property test judges each forwarded command on its own terms,
not by asking the layer.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import os
from types import SimpleNamespace

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from avsi_gym.dvrk.arm import DISABLED, ArmStateUnavailable, pose, rotation_angle, rotation_exp
from avsi_gym.dvrk.clock import ClockJumped
from avsi_gym.dvrk.crtk import msg_to_pose
from avsi_gym.dvrk.fake_psm import DEFAULT_START, ModelArm, PsmModel
from avsi_gym.dvrk.safety import RULES, ArmLimits, SafetyLayer, SafetyViolation, state_problem

STALE = 0.05
LIMITS = ArmLimits(
    workspace_min=np.array([-0.02, -0.02, -0.12]),
    workspace_max=np.array([0.02, 0.02, -0.08]),
    max_step_m=0.004,
    max_step_rad=0.1,
    max_speed_m_s=0.05,
    max_angular_speed_rad_s=1.0,
    jaw_min_rad=-0.35,
    jaw_max_rad=1.05,
)


class Clock:
    def __init__(self) -> None:
        self.t = 100.0

    def __call__(self) -> float:
        return self.t


def make_layer(clock: Clock | None = None, start: np.ndarray | None = None) -> tuple[SafetyLayer, dict[str, ModelArm], Clock]:
    clock = clock or Clock()
    T_start = DEFAULT_START if start is None else pose(DEFAULT_START[:3, :3], start)
    arms = {name: ModelArm(name, PsmModel(T_setpoint=T_start.copy()), clock) for name in ("psm1", "psm2")}
    for arm in arms.values():
        arm.home()
    layer = SafetyLayer(arms, {name: LIMITS for name in arms}, stale_after_s=STALE, clock=clock)
    return layer, arms, clock


def shifted(dx: float = 0.0, dy: float = 0.0, dz: float = 0.0, R: np.ndarray | None = None) -> np.ndarray:
    T = DEFAULT_START.copy()
    T[:3, 3] += [dx, dy, dz]
    if R is not None:
        T[:3, :3] = T[:3, :3] @ R
    return T


def refused_rule(call) -> str:
    with pytest.raises(SafetyViolation) as info:
        call()
    return info.value.rule


def test_a_small_step_is_forwarded():
    layer, arms, _ = make_layer()
    layer.arm("psm1").servo_cp(shifted(dx=0.001))
    layer.arm("psm1").move_jaw(0.5)
    assert [c[0] for c in arms["psm1"].commands] == ["servo_cp", "move_jaw"]
    assert layer.refusals == [] and layer.tripped is None


@pytest.mark.parametrize(
    ("command", "rule"),
    [
        (lambda a: a.servo_cp(np.full((4, 4), np.nan)), "finite"),
        (lambda a: a.move_cp(shifted(dx=np.inf)), "finite"),
        (lambda a: a.move_cp("not a pose"), "malformed"),
        (lambda a: a.move_cp(np.eye(3)), "malformed"),
        (lambda a: a.move_cp(2.0 * shifted()), "rigid"),
        (lambda a: a.move_cp(shifted() @ np.diag([1.0, 1.0, -1.0, 1.0])), "rigid"),
        (lambda a: a.move_cp(shifted(dx=0.03)), "workspace"),
        (lambda a: a.move_cp(shifted(dz=-0.1 * 1000)), "workspace"),  # millimetres
        (lambda a: a.servo_cp(shifted(dx=0.01)), "max_step_translation"),
        (lambda a: a.servo_cp(shifted(R=rotation_exp([0.0, 0.0, 0.3]))), "max_step_rotation"),
        (lambda a: a.move_jaw(1.2), "jaw_limits"),
        (lambda a: a.servo_jaw(float("nan")), "finite"),
        (lambda a: a.servo_jaw([0.1, 0.2]), "malformed"),
    ],
)
def test_each_rule_refuses_and_holds_both_arms(command, rule, caplog):
    layer, arms, _ = make_layer()
    with caplog.at_level(logging.ERROR, logger="avsi_gym.dvrk.safety"):
        assert refused_rule(lambda: command(layer.arm("psm1"))) == rule
    assert rule in RULES
    assert arms["psm1"].commands == [] and arms["psm2"].commands == []
    assert arms["psm1"].holds == 1 and arms["psm2"].holds == 1
    assert f"by rule {rule}" in caplog.text
    assert layer.refusals[-1].rule == rule


def test_state_rules():
    layer, arms, clock = make_layer()
    clock.t += 2 * STALE  # no fresh measured_cp since
    assert refused_rule(lambda: layer.arm("psm2").servo_cp(shifted())) == "fresh_state"
    layer.reset()
    arms["psm2"].advance(0.0)
    arms["psm2"].model.command_state("disable")
    assert arms["psm2"].model.state == DISABLED
    assert refused_rule(lambda: layer.arm("psm2").servo_cp(shifted())) == "enabled"
    layer.reset()
    arms["psm2"].model.command_state("enable")
    arms["psm2"].model.command_state("unhome")
    assert refused_rule(lambda: layer.arm("psm2").move_jaw(0.0)) == "homed"


def test_speed_is_judged_between_consecutive_commands():
    layer, arms, clock = make_layer()
    arm = layer.arm("psm1")
    arm.servo_cp(shifted(dx=0.001))
    clock.t += 0.01
    arms["psm1"].advance(0.01)
    # 1 mm more in 10 ms is 100 mm/s > 50 mm/s, though within the 4 mm step.
    assert refused_rule(lambda: arm.servo_cp(shifted(dx=0.002))) == "max_speed"


def test_a_refusal_latches_until_reset():
    layer, arms, _ = make_layer()
    refused_rule(lambda: layer.arm("psm1").move_cp(shifted(dx=0.03)))
    assert refused_rule(lambda: layer.arm("psm2").servo_cp(shifted())) == "tripped"
    layer.reset()
    layer.arm("psm2").servo_cp(shifted())
    assert len(arms["psm2"].commands) == 1


@pytest.mark.parametrize("exc", [RuntimeError("policy crashed"), KeyboardInterrupt()])
def test_any_exception_or_ctrl_c_in_the_run_holds_both_arms(exc):
    layer, arms, _ = make_layer()
    with pytest.raises(type(exc)), layer:
        layer.arm("psm1").servo_cp(shifted(dx=0.001))
        raise exc
    assert arms["psm1"].holds == 1 and arms["psm2"].holds == 1
    assert layer.tripped is not None
    assert refused_rule(lambda: layer.arm("psm1").servo_cp(shifted())) == "tripped"


def test_a_failing_arm_command_holds_both_arms():
    layer, arms, _ = make_layer()

    def broken(T):
        raise OSError("link down")

    arms["psm2"].servo_cp = broken
    with pytest.raises(OSError):
        layer.arm("psm2").servo_cp(shifted())
    assert arms["psm1"].holds == 1 and arms["psm2"].holds == 1 and layer.tripped


def test_limits_are_validated():
    with pytest.raises(ValueError, match="workspace_min must be below"):
        ArmLimits(workspace_min=np.zeros(3), workspace_max=np.zeros(3))
    with pytest.raises(ValueError, match="max_speed_m_s"):
        ArmLimits(workspace_min=-np.ones(3), workspace_max=np.ones(3), max_speed_m_s=float("nan"))


# ---- property test ----------------------------------------------------------

_weird = st.sampled_from([np.nan, np.inf, -np.inf, 1e300, -1e300, 1e3, 0.0])
_tiny, _small = st.floats(-0.0004, 0.0004), st.floats(-0.006, 0.006)
_tiny_turn, _turn = st.floats(-0.01, 0.01), st.floats(-0.2, 0.2)
_pose_strategy = st.one_of(
    # near the arm: most pass, some break the step / speed / workspace rules
    st.tuples(_tiny, _tiny, _tiny, _tiny_turn, _tiny_turn, _tiny_turn).map(lambda v: ("near", v)),
    st.tuples(_small, _small, _small, _turn, _turn, _turn).map(lambda v: ("near", v)),
    st.tuples(st.floats(allow_nan=True, allow_infinity=True), _weird, st.integers(0, 15)).map(lambda v: ("weird", v)),
    st.lists(st.floats(allow_nan=True, allow_infinity=True, width=32), min_size=16, max_size=16).map(lambda v: ("raw", v)),
)
_command = st.one_of(
    st.tuples(st.sampled_from(["move_cp", "servo_cp"]), st.sampled_from(["psm1", "psm2"]), _pose_strategy),
    st.tuples(
        st.sampled_from(["move_jaw", "servo_jaw"]),
        st.sampled_from(["psm1", "psm2"]),
        st.one_of(st.floats(-2, 2), _weird, st.floats(allow_nan=True, allow_infinity=True)),
    ),
    st.tuples(st.just("disturb"), st.sampled_from(["psm1", "psm2"]), st.sampled_from(["disable", "enable", "unhome", "home"])),
)
_dt = st.one_of(st.sampled_from([0.0, 0.01, 0.02, 0.04]), st.floats(0.0, 0.12))
_step = st.tuples(_dt, st.booleans() | st.just(True), _command)  # dt, publish state?, command


def _build_pose(arm: ModelArm, spec) -> object:
    kind, v = spec
    T = arm.model.T_setpoint.copy()
    if kind == "near":
        T[:3, 3] += v[:3]
        T[:3, :3] = T[:3, :3] @ rotation_exp(v[3:])
        return T
    if kind == "weird":
        value, weird, index = v
        T.flat[index] = weird if index % 2 else value
        return T
    return np.asarray(v, dtype=np.float64).reshape(4, 4)


def _check_forwarded(arm: ModelArm, limits: ArmLimits) -> None:
    """Judge every command that reached ``arm`` by the limits alone."""
    last_pose: tuple[np.ndarray, float] | None = None
    for kind, value, state, t in arm.commands:
        if kind == "reset":  # a person re-armed the layer: speed is judged afresh
            last_pose = None
            continue
        assert state.enabled and state.homed, kind
        assert t - state.received <= STALE + 1e-12
        if kind.endswith("_cp"):
            T = value
            assert T.shape == (4, 4) and np.isfinite(T).all()
            assert np.allclose(T[:3, :3].T @ T[:3, :3], np.eye(3), atol=1e-4) and np.linalg.det(T[:3, :3]) > 0
            p = T[:3, 3]
            assert (p >= limits.workspace_min).all() and (p <= limits.workspace_max).all()
            assert np.linalg.norm(p - state.position) <= limits.max_step_m + 1e-12
            assert rotation_angle(state.T_base_tip[:3, :3], T[:3, :3]) <= limits.max_step_rad + 1e-9
            if last_pose is not None:
                dt = max(t - last_pose[1], 1e-3)
                assert np.linalg.norm(p - last_pose[0][:3, 3]) / dt <= limits.max_speed_m_s + 1e-9
                assert rotation_angle(last_pose[0][:3, :3], T[:3, :3]) / dt <= limits.max_angular_speed_rad_s + 1e-9
            last_pose = (T, t)
        else:
            assert math.isfinite(value) and limits.jaw_min_rad <= value <= limits.jaw_max_rad


_start = st.one_of(  # mostly inside the box, sometimes just outside it
    st.just((0.0, 0.0, -0.1)),
    st.tuples(st.floats(-0.019, 0.019), st.floats(-0.019, 0.019), st.floats(-0.119, -0.081)),
    st.tuples(st.floats(-0.021, 0.021), st.floats(-0.021, 0.021), st.floats(-0.121, -0.079)),
)


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(_step, min_size=1, max_size=25), st.booleans(), _start)
def test_no_forwarded_command_is_ever_outside_the_limits(steps, reset_after_refusal, start):
    layer, arms, clock = make_layer(start=np.array(start))
    for dt, publish, (kind, name, arg) in steps:
        clock.t += dt
        for arm in arms.values():
            if publish:
                arm.advance(dt)
            else:
                arm.model.step(dt)  # moves, but the measurement goes stale
        if kind == "disturb":
            arms[name].model.command_state(arg)
            if arg == "home":
                arms[name].model.homed = arms[name].model.state == "ENABLED"
            continue
        safe = layer.arm(name)
        value = _build_pose(arms[name], arg) if kind.endswith("_cp") else arg
        holds_before = {n: a.holds for n, a in arms.items()}
        try:
            getattr(safe, kind)(value)
        except SafetyViolation as exc:
            assert exc.rule in RULES
            if exc.rule != "tripped":
                assert all(a.holds > holds_before[n] for n, a in arms.items()), "a refusal must hold both arms"
            if reset_after_refusal:
                layer.reset()
                for arm in arms.values():
                    arm.commands.append(("reset", None, None, clock.t))
    for name, arm in arms.items():
        _check_forwarded(arm, LIMITS)


# ---- unusable measured states, clocks that jump -----------------------------


class CorruptArm(ModelArm):
    """A :class:`ModelArm` whose reported state can be corrupted field by field (``corrupt``),
    as a torn message, a zero quaternion or a replayed bag would corrupt it."""

    def __init__(self, *args, journal: list | None = None, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self.corrupt: dict[str, object] = {}
        self.journal = journal if journal is not None else []  # every arm's forwarded commands, in order

    def state(self):
        if self.corrupt.get("unavailable"):
            raise ArmStateUnavailable(f"{self.name}: nothing received yet")
        s = super().state()
        fields = {k: v for k, v in self.corrupt.items() if k != "unavailable"}
        return dataclasses.replace(s, **fields) if fields else s

    def _record(self, kind: str, value: object) -> None:
        super()._record(kind, value)
        self.journal.append((self.name, *self.commands[-1]))


def make_corrupt_layer(clock=None):
    clock = clock or Clock()
    journal: list = []
    arms = {name: CorruptArm(name, PsmModel(T_setpoint=DEFAULT_START.copy()), clock, journal=journal) for name in ("psm1", "psm2")}
    for arm in arms.values():
        arm.home()
    layer = SafetyLayer(arms, {name: LIMITS for name in arms}, stale_after_s=STALE, clock=clock)
    return layer, arms, clock


def _bad_pose(index: int, value: float) -> np.ndarray:
    T = DEFAULT_START.copy()
    T.flat[index] = value
    return T


# What CrtkArm makes of a measured_cp whose quaternion is (0, 0, 0, 0): the message's fields, no ROS needed.
_ZERO_QUATERNION_MSG = SimpleNamespace(pose=SimpleNamespace(position=SimpleNamespace(x=0.0, y=0.0, z=-0.1), orientation=SimpleNamespace(x=0.0, y=0.0, z=0.0, w=0.0)))
ZERO_QUATERNION_POSE = msg_to_pose(_ZERO_QUATERNION_MSG)
_NON_FINITE = [math.nan, math.inf, -math.inf]
_MEASURED_CORRUPTIONS = [
    *[({"T_base_tip": _bad_pose(i, v)}, f"T_base_tip[{i}]={v}") for i in range(16) for v in _NON_FINITE],
    *[({"T_base_setpoint": _bad_pose(i, v)}, f"setpoint[{i}]={v}") for i in (0, 3, 5, 11) for v in _NON_FINITE],
    *[({field: v}, f"{field}={v}") for field in ("jaw", "stamp", "received") for v in _NON_FINITE],
    *[({"force_base": np.array([0.0, v, 0.0])}, f"force={v}") for v in _NON_FINITE],
    ({"T_base_tip": ZERO_QUATERNION_POSE}, "zero quaternion"),
    ({"T_base_tip": DEFAULT_START @ np.diag([1.0, 1.0, -1.0, 1.0])}, "reflection"),
    ({"T_base_tip": np.diag([1.01, 1.0, 1.0, 1.0]) @ DEFAULT_START}, "not orthonormal"),
    ({"T_base_tip": DEFAULT_START[:3]}, "shape (3, 4)"),
    ({"jaw": None}, "jaw None"),
]


@pytest.mark.parametrize("command", ["servo_cp", "move_cp", "move_jaw", "state"])
@pytest.mark.parametrize(("corruption", "label"), _MEASURED_CORRUPTIONS, ids=[c[1] for c in _MEASURED_CORRUPTIONS])
def test_an_unusable_measured_state_is_refused_by_its_own_rule(corruption, label, command):
    layer, arms, _ = make_corrupt_layer()
    arms["psm1"].corrupt = corruption
    safe = layer.arm("psm1")
    call = {"servo_cp": lambda: safe.servo_cp(shifted(dx=0.001)), "move_cp": lambda: safe.move_cp(shifted(dx=0.001)),
            "move_jaw": lambda: safe.move_jaw(0.2), "state": safe.state}[command]  # fmt: skip
    assert refused_rule(call) == "measured_state"
    assert arms["psm1"].commands == [] and arms["psm2"].commands == []
    assert arms["psm1"].holds == 1 and arms["psm2"].holds == 1
    assert refused_rule(lambda: layer.arm("psm2").move_jaw(0.2)) == "tripped"  # latched


@pytest.mark.parametrize("reset_first", [False, True])
def test_a_nan_measured_position_does_not_let_a_12_cm_jump_through(reset_first):
    """The defect: ``step > max_step_m`` is False for NaN, so with a NaN tip the step rule passed."""
    layer, arms, _ = make_corrupt_layer()
    if reset_first:
        layer.arm("psm1").servo_cp(shifted(dx=0.001))
        layer.reset()
    arms["psm1"].corrupt = {"T_base_tip": _bad_pose(3, math.nan)}
    assert refused_rule(lambda: layer.arm("psm1").move_cp(shifted(dz=-0.12))) in {"measured_state", "workspace"}
    assert refused_rule(lambda: layer.arm("psm1").move_cp(shifted(dx=0.019))) == "tripped"
    assert [c for c in arms["psm1"].commands if c[0] == "move_cp"] == []


def test_a_zero_quaternion_does_not_let_a_half_turn_through():
    layer, arms, _ = make_corrupt_layer()
    arms["psm1"].corrupt = {"T_base_tip": ZERO_QUATERNION_POSE}
    half_turn = shifted(R=rotation_exp([0.0, 0.0, math.pi]))
    assert refused_rule(lambda: layer.arm("psm1").servo_cp(half_turn)) == "measured_state"
    assert arms["psm1"].commands == []


@pytest.mark.parametrize("index", range(16))
@pytest.mark.parametrize("value", _NON_FINITE)
def test_a_non_finite_entry_anywhere_in_a_commanded_pose_is_refused(index, value):
    layer, arms, _ = make_corrupt_layer()
    assert refused_rule(lambda: layer.arm("psm2").servo_cp(_bad_pose(index, value))) == "finite"
    assert arms["psm2"].holds == 1 and arms["psm1"].holds == 1


@pytest.mark.parametrize("value", [*_NON_FINITE, 1e300, -1e300])
def test_a_non_finite_or_absurd_jaw_command_is_refused(value):
    layer, arms, _ = make_corrupt_layer()
    rule = refused_rule(lambda: layer.arm("psm1").servo_jaw(value))
    assert rule == ("finite" if not math.isfinite(value) else "jaw_limits")


class StateArrivesNow(CorruptArm):
    """An arm whose latest state arrives as it is read, with the stepped clock's next tick: the
    sim-server's clock and its state topics advance together, 40 ms at a time."""

    def state(self):
        self.clock.t += 0.040  # a tick of the simulated clock and its state message land together
        self.corrupt = {"received": self.clock.t}
        return super().state()


def test_a_state_that_arrives_with_the_clocks_next_tick_is_not_from_the_future():
    """The race the sim-server end-to-end test hit under load: the layer read the clock, then the
    state, and a state stamped on the tick that arrived in between was 40 ms in the future."""
    clock = Clock()
    arms = {name: StateArrivesNow(name, PsmModel(T_setpoint=DEFAULT_START.copy()), clock) for name in ("psm1", "psm2")}
    for arm in arms.values():
        arm.home()
    layer = SafetyLayer(arms, {name: LIMITS for name in arms}, stale_after_s=STALE, clock=clock)
    layer.arm("psm1").servo_cp(shifted(dx=0.001))
    assert len(arms["psm1"].commands) == 1 and not layer.refusals


@pytest.mark.parametrize(
    ("future_s", "refused"),
    [(0.0, False), (0.0005, False), (0.002, True), (5.0, True), (1e9, True)],
)
def test_a_state_from_the_future_is_not_fresh(future_s, refused):
    """The defect: ``age <= stale_after_s`` holds for every negative age, so a state stamped in
    the future counted as fresh for ever."""
    layer, arms, clock = make_corrupt_layer()
    arms["psm1"].corrupt = {"received": clock.t + future_s}
    if refused:
        assert refused_rule(lambda: layer.arm("psm1").servo_cp(shifted(dx=0.001))) == "fresh_state"
        assert "future" in layer.refusals[-1].detail
    else:
        layer.arm("psm1").servo_cp(shifted(dx=0.001))
        assert len(arms["psm1"].commands) == 1


@pytest.mark.parametrize("reading", [math.nan, math.inf, -math.inf, "broken", "back"])
def test_a_clock_that_fails_or_goes_back_is_a_refusal(reading):
    layer, arms, clock = make_corrupt_layer()
    layer.arm("psm1").servo_cp(shifted(dx=0.001))

    def glitch():
        if reading == "broken":
            raise ClockJumped("the clock on /sim/clock went back")
        return clock.t - 0.5 if reading == "back" else reading

    layer.clock = glitch
    assert refused_rule(lambda: layer.arm("psm1").servo_cp(shifted(dx=0.001))) == "clock"
    assert arms["psm1"].holds == 1 and arms["psm2"].holds == 1
    layer.clock = clock
    assert refused_rule(lambda: layer.arm("psm1").servo_cp(shifted(dx=0.001))) == "tripped"


def test_after_a_reset_the_clock_may_start_a_new_time_base():
    """A restarted simulator is a new time base once a person re-arms the layer; the state
    stamped on the old one is then from the future until the arm reports again."""
    layer, arms, clock = make_corrupt_layer()
    layer.arm("psm1").servo_cp(shifted(dx=0.001))
    clock.t -= 50.0
    assert refused_rule(lambda: layer.arm("psm1").servo_cp(shifted(dx=0.001))) == "clock"
    layer.reset()
    assert refused_rule(lambda: layer.arm("psm1").servo_cp(shifted(dx=0.001))) == "fresh_state"
    layer.reset()
    for arm in arms.values():
        arm.advance(0.0)
    layer.arm("psm1").servo_cp(shifted(dx=0.001))
    assert len(arms["psm1"].commands) == 2


def test_the_layers_own_settings_refuse_nan():
    with pytest.raises(ValueError, match="stale_after_s"):
        make_layer_with(stale_after_s=math.nan)
    with pytest.raises(ValueError, match="future_tolerance_s"):
        make_layer_with(future_tolerance_s=-1.0)
    with pytest.raises(ValueError, match="jaw_min_rad"):
        ArmLimits(workspace_min=-np.ones(3), workspace_max=np.ones(3), jaw_min_rad=math.nan)
    with pytest.raises(ValueError, match="max_step_m"):
        ArmLimits(workspace_min=-np.ones(3), workspace_max=np.ones(3), max_step_m=True)


def make_layer_with(**kwargs) -> SafetyLayer:
    arms = {"psm1": ModelArm("psm1")}
    return SafetyLayer(arms, {"psm1": LIMITS}, **{"stale_after_s": STALE, **kwargs})


# ---- the fuzz test: 100,000 generated states and commands --------------------

FUZZ_STEPS_PER_EXAMPLE = (50, 70)  # 2,000 examples of at least 50 steps: at least 100,000 states
FUZZ_EXAMPLES = int(os.environ.get("AVSI_FUZZ_EXAMPLES", 2_000))
FUZZ_MIN_STEPS = 100_000

# Each step is one integer drawn by hypothesis and decoded below: drawing every field of 100,000
# steps through hypothesis' strategies takes minutes, one integer a step takes seconds, and
# hypothesis still shrinks a failure (towards 0, the plainest step) and replays it from its seed.
_BAD_VALUES = (math.nan, math.inf, -math.inf, 1e300, -1e300)
_ARMS = ("psm1", "psm2")


def _decode_corruption(rng: np.random.Generator) -> dict:
    kind = int(rng.integers(12))
    bad = _BAD_VALUES[int(rng.integers(len(_BAD_VALUES)))]
    if kind == 0:
        return {"T_base_tip": _bad_pose(int(rng.integers(16)), bad)}
    if kind == 1:
        return {"T_base_setpoint": _bad_pose(int(rng.integers(16)), bad)}
    if kind == 2:
        return {"T_base_tip": ZERO_QUATERNION_POSE}
    if kind == 3:
        return {"T_base_tip": np.diag([rng.uniform(0.9, 1.1), 1.0, 1.0, 1.0]) @ DEFAULT_START}
    if kind == 4:
        return {"T_base_tip": DEFAULT_START @ np.diag([1.0, -1.0, 1.0, 1.0])}
    if kind == 5:
        return {_ARMS_FIELDS[int(rng.integers(3))]: bad}
    if kind == 6:
        return {"force_base": np.insert(np.zeros(2), int(rng.integers(3)), bad)}
    if kind == 7:
        return {"future": float(rng.choice([rng.uniform(-0.01, 0.01), rng.uniform(0.0, 10.0), 1e6]))}
    if kind in (8, 9):
        return {"past": float(rng.uniform(0.0, 0.2) if kind == 8 else rng.uniform(0.0, 100.0))}
    if kind == 10:
        return {"unavailable": True}
    return {"T_base_tip": _bad_pose(int(rng.integers(12)), float(rng.normal(0.0, 0.05)))}  # finite, rarely rigid


_ARMS_FIELDS = ("jaw", "stamp", "received")


def _decode_pose(rng: np.random.Generator) -> tuple:
    kind = int(rng.integers(8))
    if kind < 4:  # near the arm: mostly accepted
        return ("near", (*rng.uniform(-0.0004, 0.0004, 3), *rng.uniform(-0.01, 0.01, 3)))
    if kind < 6:  # further: breaks the step, speed or workspace rules
        return ("near", (*rng.uniform(-0.008, 0.008, 3), *rng.uniform(-0.3, 0.3, 3)))
    if kind == 6:
        return ("weird", (float(rng.normal(0.0, 1e3)), _BAD_VALUES[int(rng.integers(5))], int(rng.integers(16))))
    return ("raw", tuple(rng.choice([*_BAD_VALUES, 0.0, 1.0, float(rng.normal())], 16)))


def _decode_command(rng: np.random.Generator) -> tuple:
    kind = int(rng.integers(20))
    name = _ARMS[int(rng.integers(2))]
    if kind < 11:
        return ("move_cp" if kind % 2 else "servo_cp", name, _decode_pose(rng))
    if kind < 17:
        jaw = rng.uniform(-0.5, 1.2) if kind < 15 else _BAD_VALUES[int(rng.integers(5))]
        return ("move_jaw" if kind % 2 else "servo_jaw", name, float(jaw))
    if kind < 19:
        return ("state", name, None)
    return ("disturb", name, ("disable", "enable", "unhome", "home")[int(rng.integers(4))])


def decode_fuzz_step(gene: int) -> tuple:
    """One step of the fuzz: (clock event, publish?, arm to corrupt, corruption, command)."""
    rng = np.random.default_rng(gene)
    roll = int(rng.integers(20))
    if roll < 16:
        event = ("dt", float(rng.choice([0.0, 0.01, 0.02, 0.04, rng.uniform(0.0, 0.12)])))
    elif roll < 18:
        event = ("back", float(rng.uniform(1e-6, 100.0)))
    else:
        event = ("glitch", (math.nan, math.inf, -math.inf, "raise")[int(rng.integers(4))])
    publish = bool(rng.integers(8))  # 7 in 8 steps the arms report
    corruption = _decode_corruption(rng) if rng.integers(4) == 0 else {}  # a quarter of the states corrupt
    return event, publish, _ARMS[int(rng.integers(2))], corruption, _decode_command(rng)


class FuzzClock(Clock):
    """The test clock, with one-step glitches: a non-finite reading or a clock that raises."""

    glitch: object = None

    def __call__(self) -> float:
        if self.glitch == "raise":
            raise ClockJumped("the clock on /sim/clock went back")
        return self.t if self.glitch is None else self.glitch


def _apply_corruption(arm: CorruptArm, corruption: dict, now: float) -> None:
    corruption = dict(corruption)
    if "future" in corruption:
        corruption["received"] = now + corruption.pop("future")
    if "past" in corruption:
        corruption["received"] = now - corruption.pop("past")
    arm.corrupt = corruption


def _judge_journal(journal: list, limits: ArmLimits) -> None:
    """Judge every forwarded command, in the order it reached the arms, by the limits alone:
    a usable state, a clock that never went back, a state neither stale nor from the future."""
    last_pose: dict[str, tuple[np.ndarray, float]] = {}
    last_t = -math.inf
    for name, kind, value, state, t in journal:
        if kind == "reset":  # a person re-armed the layer: time and speed are judged afresh
            last_pose, last_t = {}, -math.inf
            continue
        assert math.isfinite(t) and t >= last_t, "a command was forwarded on a clock that went back or failed"
        last_t = t
        assert state_problem(state) is None, f"a command was forwarded on an unusable state: {state_problem(state)}"
        assert -1e-3 <= t - state.received <= STALE + 1e-12, "a command was forwarded on a stale or future state"
        assert state.enabled and state.homed
        if kind.endswith("_cp"):
            T, p = value, value[:3, 3]
            assert np.isfinite(T).all() and np.allclose(T[:3, :3].T @ T[:3, :3], np.eye(3), atol=1e-4) and np.linalg.det(T[:3, :3]) > 0
            assert (p >= limits.workspace_min).all() and (p <= limits.workspace_max).all()
            assert np.linalg.norm(p - state.position) <= limits.max_step_m + 1e-12
            assert rotation_angle(state.T_base_tip[:3, :3], T[:3, :3]) <= limits.max_step_rad + 1e-9
            if name in last_pose:
                T0, t0 = last_pose[name]
                dt = max(t - t0, 1e-3)
                assert np.linalg.norm(p - T0[:3, 3]) / dt <= limits.max_speed_m_s + 1e-9
                assert rotation_angle(T0[:3, :3], T[:3, :3]) / dt <= limits.max_angular_speed_rad_s + 1e-9
            last_pose[name] = (T, t)
        else:
            assert math.isfinite(value) and limits.jaw_min_rad <= value <= limits.jaw_max_rad


def _fuzz_one_step(layer, arms, clock, step, reset_after_refusal, counts) -> None:
    (event, value), publish, corrupt_name, corruption, (kind, name, arg) = step
    clock.glitch = None
    if event == "dt":
        clock.t += value
    elif event == "back":
        clock.t -= value
    for arm in arms.values():
        arm.corrupt = {}
        if publish:
            arm.advance(value if event == "dt" else 0.0)
    _apply_corruption(arms[corrupt_name], corruption, clock.t)
    if event == "glitch":
        clock.glitch = value
    counts["states"] += 1
    if kind == "disturb":
        arms[name].model.command_state(arg)
        if arg == "home":
            arms[name].model.homed = arms[name].model.state == "ENABLED"
        return
    counts["commands"] += 1
    was_tripped = layer.tripped is not None
    holds_before = {n: a.holds for n, a in arms.items()}
    forwarded_before = len(arms["psm1"].journal)
    safe = layer.arm(name)
    try:
        if kind == "state":
            state = safe.state()
            assert state_problem(state) is None and clock.t - state.received >= -1e-3
        else:
            getattr(safe, kind)(_build_pose(arms[name], arg) if kind.endswith("_cp") else arg)
        assert not was_tripped, "a latched layer accepted a command"
    except SafetyViolation as exc:
        counts["refused"] += 1
        assert exc.rule in RULES and len(arms["psm1"].journal) == forwarded_before
        assert (exc.rule == "tripped") == was_tripped, "a latched layer must refuse by rule 'tripped', a live one by its rule"
        assert layer.tripped is not None, "every refusal latches"
        if not was_tripped:
            assert all(a.holds > holds_before[n] for n, a in arms.items()), "a refusal must hold both arms"
        if reset_after_refusal:
            layer.reset()
            arms["psm1"].journal.append(("-", "reset", None, None, clock.t))


def test_fuzz_no_command_outside_the_limits_is_ever_accepted_and_every_refusal_latches_and_holds():
    """At least 100,000 generated states and commands (non-finite and non-rigid measured poses,
    zero quaternions, NaN jaws, stamps and forces, stale and future states, clocks that go back,
    read NaN or raise, non-finite and absurd commands, arms disabled and unhomed). Prints the count."""
    counts = {"examples": 0, "states": 0, "commands": 0, "refused": 0, "forwarded": 0}

    genes = st.lists(st.integers(0, 2**64 - 1), min_size=FUZZ_STEPS_PER_EXAMPLE[0], max_size=FUZZ_STEPS_PER_EXAMPLE[1])

    @settings(max_examples=FUZZ_EXAMPLES, deadline=None, database=None, suppress_health_check=list(HealthCheck))
    @given(genes, st.sampled_from([True, True, True, False]))
    def run(steps, reset_after_refusal):
        layer, arms, clock = make_corrupt_layer(FuzzClock())
        for gene in steps:
            _fuzz_one_step(layer, arms, clock, decode_fuzz_step(gene), reset_after_refusal, counts)
        journal = arms["psm1"].journal
        _judge_journal(journal, LIMITS)
        counts["examples"] += 1
        counts["forwarded"] += sum(1 for entry in journal if entry[1] != "reset")

    logger = logging.getLogger("avsi_gym.dvrk.safety")
    logger.disabled = True  # tens of thousands of refusals: logging them would take most of the time
    try:
        run()
    finally:
        logger.disabled = False
    print(f"\nsafety fuzz: {counts}")
    assert counts["states"] >= FUZZ_MIN_STEPS and counts["commands"] >= 0.8 * FUZZ_MIN_STEPS
    assert counts["forwarded"] > 0.1 * counts["commands"], "the fuzz must also reach commands the layer accepts"
