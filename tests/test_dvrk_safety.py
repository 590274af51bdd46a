"""The dVRK safety layer without middleware: rules, refusals, holds, and a property test.

The arms are :class:`ModelArm` (the fake PSM's kinematic model on a test
clock), which records every command that reaches it together with the state it
was in, so the property test judges each forwarded command on its own terms,
not by asking the layer.
"""

from __future__ import annotations

import logging
import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from avsi_gym.dvrk.arm import DISABLED, pose, rotation_angle, rotation_exp
from avsi_gym.dvrk.fake_psm import DEFAULT_START, ModelArm, PsmModel
from avsi_gym.dvrk.safety import RULES, ArmLimits, SafetyLayer, SafetyViolation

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
