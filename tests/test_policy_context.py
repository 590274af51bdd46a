"""The policy-facing context (``avsi_gym.policy_context``): the env and the dVRK runner provide
one, policies are built for it (an env is asked for its own), every sensor has a name and a
privileged flag, the residual features name those sensors, and a context that refuses
privileged sensors refuses a model by the flag, naming them."""

from __future__ import annotations

import re
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

import avsi_gym  # noqa: F401  (registers the env ids)
from avsi_gym.dvrk.runner import GripForceGauge, trial_context, trial_scene
from avsi_gym.dvrk.tool_tracking import DvrkToolTracker
from avsi_gym.policy_context import (
    SENSOR_NAMES,
    SIMULATOR_SENSORS,
    TRACKER_SENSORS,
    PolicyContext,
    Sensor,
    Sensors,
    SensorSpec,
    policy_context,
)
from avsi_gym.scene.spec import SceneSpec
from policies import residual_features as features
from policies.loading import SHIPPED_MODELS, PolicyLoadError, load_policy, read_metadata
from policies.residual_spec import ResidualSpec
from policies.residual_step import MissingSensor, ResidualStep
from policies.scripted import ScriptedPolicy
from policies.shipped import DVRK_MODELS

ORACLE = {"perception": "oracle"}
ROOT = Path(__file__).resolve().parents[1]


def test_every_sensor_has_a_name_and_a_flag_and_the_features_name_them():
    assert tuple(SIMULATOR_SENSORS) == SENSOR_NAMES
    privileged = {n for n, s in SIMULATOR_SENSORS.items() if s.privileged}
    # Grip forces are not privileged: a dVRK has them (each arm's measured_cf).
    assert privileged == {"tool_offset", "jaw_offset", "shunt_grasp", "calibration_error", "segmentation"}
    # The camera tool tracker implements three of them, and none privileged.
    assert set(TRACKER_SENSORS) == {"tool_offset", "jaw_offset", "shunt_grasp"}
    assert not any(s.privileged for s in TRACKER_SENSORS.values())
    assert all(TRACKER_SENSORS[n].measures.split("(")[0] == SIMULATOR_SENSORS[n].measures.split("(")[0]
               for n in ("jaw_offset", "shunt_grasp"))  # fmt: skip
    assert {f.sensor for f in features.FEATURES if f.sensor} == {"grip_forces", "tool_offset", "jaw_offset"}
    with pytest.raises(ValueError, match="unknown sensor name 'tracker'"):
        SensorSpec("tracker", "-", False, "-")
    # A tracker is another implementation of the same name, not privileged: room for the next issue.
    tracker = SensorSpec("tool_offset", "PSM2's calibration error", False, "a tool tracker")
    context = PolicyContext(("psm1", "psm2"), SceneSpec(), 0.04, Sensors((Sensor(tracker, lambda: None),)),
                            provider="a robot with a tracker", allows_privileged=False)  # fmt: skip
    # jaw_offset it lacks: the camera tool tracker could measure it, so it is missing, not refused;
    # calibration_error only the simulator knows, so it is refused.
    assert context.refused(["tool_offset", "jaw_offset", "calibration_error"]) == ("calibration_error",)
    assert context.missing(["tool_offset", "jaw_offset", "grip_forces"]) == ("jaw_offset", "grip_forces")
    with pytest.raises(ValueError, match="one sensor per name"):
        Sensors((Sensor(tracker, lambda: None), Sensor(tracker, lambda: None)))


def test_the_env_provides_its_context_and_its_sensors_read_what_its_methods_do():
    env = gym.make("AVSI/ShuntInsertion-v0", randomize=True, **ORACLE)
    base = env.unwrapped
    context = policy_context(env)  # through gym.make's wrappers
    assert (context.arms, context.scene, context.control_dt) == (base.active_arms, base.base_scene, base.control_dt)
    assert context.action_space == env.action_space and context.allows_privileged
    assert context.sensors.names == SENSOR_NAMES
    assert context.sensors.privileged == ("tool_offset", "jaw_offset", "shunt_grasp", "calibration_error", "segmentation")
    env.reset(seed=3)
    assert context.sensors["grip_forces"]() == base.grip_forces()
    truth = context.sensors["calibration_error"]()
    np.testing.assert_array_equal(truth["psm2"], base.sim.arms["psm2"].calibration_offset)
    assert context.sensors["segmentation"]().segmentation.shape == (base.scene.camera.height, base.scene.camera.width)
    dilation = gym.make("AVSI/Dilation-v0", **ORACLE)
    assert policy_context(dilation).arms == ("psm1",) and policy_context(dilation).action_dim == 7
    with pytest.raises(TypeError, match="PolicyContext or an env that provides one"):
        policy_context(gym.make("CartPole-v1"))
    env.close(), dilation.close()


def test_a_policy_built_for_the_env_and_one_built_for_its_context_act_alike():
    env = gym.make("AVSI/ShuntInsertion-v0", **ORACLE)
    obs, _ = env.reset(seed=1)
    context = env.unwrapped.policy_context()
    for name in ("scripted", "residual_v3"):
        a, _ = load_policy(name, env).predict(obs, episode_start=[True])
        b, _ = load_policy(name, context).predict(obs, episode_start=[True])
        np.testing.assert_array_equal(a, b)
    by_env, by_context = ScriptedPolicy.for_env(env), ScriptedPolicy.for_env(context)
    assert (by_env.arms, by_env.shunt, by_env.control_dt) == (by_context.arms, by_context.shunt, by_context.control_dt)
    assert by_env.privileged_sensors == ()
    env.close()


def test_which_sensors_a_model_needs_and_which_of_them_are_privileged_can_be_asked():
    env = gym.make("AVSI/ShuntInsertion-v0", **ORACLE)
    for name in SHIPPED_MODELS:
        policy = load_policy(name, env)
        needed = features.sensors_needed(policy.spec)
        controller = ("shunt_grasp",) if policy.spec.scripted_config.tracked else ()  # read by its tracked controller
        assert set(needed) == {s.name for s in policy.step.sensors.values()} | set(controller)
        assert policy.privileged_sensors == features.privileged_in_simulator(policy.spec)
    # the renderer's offsets, and the simulator's own placement for its tracked controller
    assert load_policy("residual", env).privileged_sensors == ("tool_offset", "jaw_offset", "shunt_grasp")
    tracked = gym.make("AVSI/ShuntInsertion-v0", **ORACLE, tool_tracking="network")
    assert load_policy("residual", tracked).privileged_sensors == ()  # the same sensors from the camera tool tracker
    # avsi-dvrk run's help names the models a dVRK can run: each loads for a dVRK run's context.
    dvrk = trial_context(0.008, 0.04, grip_forces=GripForceGauge(), tool_tracker=DvrkToolTracker(trial_scene(0.008)))
    for name in SHIPPED_MODELS:
        if name in DVRK_MODELS:
            assert load_policy(name, dvrk).privileged_sensors == ()
        else:
            with pytest.raises(PolicyLoadError):
                load_policy(name, dvrk)
    env.close()
    tracked.close()


def test_a_context_that_refuses_privileged_sensors_refuses_a_model_by_the_flag():
    env = gym.make("AVSI/ShuntInsertion-v0", **ORACLE)
    public = env.unwrapped.policy_context(privileged=False)  # what a robot could provide, in the simulator
    assert public.sensors.names == ("grip_forces",) and not public.allows_privileged
    with pytest.raises(PolicyLoadError, match=r"it has no sensor tool_offset or jaw_offset.*tool_tracking='network'"):
        load_policy("residual", public)  # the renderer's offsets are left out, and the tracker would measure them
    assert load_policy("residual_v3", public).privileged_sensors == ()
    dvrk = trial_context(0.008, 0.04, grip_forces=GripForceGauge())  # without the camera tool tracker
    with pytest.raises(PolicyLoadError, match=r"the dVRK runner cannot provide PSM2's measured tool offset or PSM1's "
                                              r"measured jaw offset \(it has no sensor tool_offset or jaw_offset\).*"
                                              r"camera tool tracker measures both"):  # fmt: skip
        load_policy("residual", dvrk)
    spec = ResidualSpec.from_options("full", observe_tool_offset=True)
    with pytest.raises(MissingSensor, match="it has no sensor tool_offset"):
        ResidualStep(spec, public)
    assert ResidualStep(spec, env).privileged_sensors == ("tool_offset",)
    with pytest.raises(ValueError, match="refuses privileged sensors but was given tool_offset"):
        PolicyContext(("psm2",), SceneSpec(), 0.04, Sensors((Sensor(SIMULATOR_SENSORS["tool_offset"], lambda: None),)),
                      provider="the robot", allows_privileged=False)  # fmt: skip
    env.close()


def test_the_shipped_models_metadata_say_which_sensors_they_need_without_an_env():
    """A model's needs are a property of its spec (its metadata), not of the env it is loaded for."""
    for name, path in SHIPPED_MODELS.items():
        meta = read_metadata(path)
        spec = ResidualSpec.from_json(meta, str(path))
        assert features.privileged_in_simulator(spec) == (("tool_offset", "jaw_offset", "shunt_grasp") if name == "residual" else ())


def test_policies_and_deploy_read_no_env_internals():
    """The env boundary: policies and deploy ask for a context, never for the env's attributes."""
    leak = re.compile(r"\.(base_scene|active_arms|grip_forces|measure_tool_offset|measure_jaw_offset)\b|getattr\(env|"
                      r"unwrapped\.control_dt")  # fmt: skip
    for path in [*sorted((ROOT / "policies").glob("*.py")), *sorted((ROOT / "deploy").glob("*.py"))]:
        lines = enumerate(path.read_text().splitlines(), 1)
        hits = [f"{path.name}:{i}: {line.strip()}" for i, line in lines if leak.search(line)]
        assert not hits, hits
