"""The hardware observation and action mapping against the simulator itself: a sim state
seen through arbitrary calibration transforms gives the env's own observation, the
stage tracker follows the env's stages, and actions move setpoints as the env does."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

import avsi_gym  # noqa: F401  (registers the envs)
from avsi_gym.dvrk.arm import pose, rotation_exp
from avsi_gym.dvrk.observation import ARMS, ActionMapper, Calibration, StageTracker, build_observation
from avsi_gym.envs.observation import STAGES
from policies.scripted import ScriptedPolicy


def _random_pose(rng: np.random.Generator, reach: float) -> np.ndarray:
    return pose(rotation_exp(rng.normal(size=3) * 1.5), rng.uniform(-reach, reach, size=3))


@pytest.fixture(scope="module")
def rollout():
    """A scripted 8 mm trial (oracle perception), with the env's state at every step."""
    env = gym.make("AVSI/ShuntInsertion-v0", shunt_od_mm=8, perception="oracle")
    base = env.unwrapped
    policy = ScriptedPolicy.for_env(env)
    obs, _ = env.reset(seed=1)
    steps = []
    start = True
    while True:
        sim = base.sim
        state = {
            "obs": obs,
            "T_world_tip": {n: sim.tip_pose(n) for n in ARMS},
            "jaws": {n: sim.jaw_angle(n) for n in ARMS},
            "setpoints": {n: pose(sim.arms[n].R_set.copy(), sim.arms[n].p_set.copy()) for n in ARMS},
            "jaw_goals": dict(base._jaw_goal),
            "stage": base.stage,
            "time_fraction": (sim.time - base.t_start) / base.time_limit_s,
        }
        action, _ = policy.predict(obs, episode_start=[start])
        start = False
        state["action"] = action
        steps.append(state)
        obs, _, terminated, truncated, info = env.step(action)
        if terminated or truncated:
            break
    yield base, steps, info
    env.close()


def test_a_sim_state_through_any_calibration_gives_the_envs_observation(rollout):
    base, steps, _ = rollout
    rng = np.random.default_rng(7)
    for trial in range(5):
        calib = Calibration(_random_pose(rng, 0.6), {n: _random_pose(rng, 0.3) for n in ARMS})
        for s in steps[:: max(1, len(steps) // 12)]:
            # what the arms would report: their tips in their own base frames
            T_base_tip = {n: np.linalg.inv(calib.T_world_base(n)) @ s["T_world_tip"][n] for n in ARMS}
            T_world_tip = {n: calib.to_world(n, T_base_tip[n]) for n in ARMS}
            obs = build_observation(base.estimate, T_world_tip, s["jaws"], s["stage"], base.scene.shunt.outer_diameter, s["time_fraction"])
            np.testing.assert_allclose(obs, s["obs"], atol=1e-9, err_msg=f"calibration {trial}")


def test_stage_tracker_follows_the_env(rollout):
    _, steps, info = rollout
    assert info["is_success"]
    tracker = StageTracker(steps[0]["setpoints"]["psm2"][:3, 3])
    seen = []
    for s in steps:
        stage = tracker.update(s["setpoints"]["psm2"][:3, 3], s["jaws"]["psm2"])
        assert stage == s["stage"], f"step {len(seen)}"
        seen.append(stage)
    assert set(seen) == set(STAGES)  # all three stages were crossed


def test_actions_move_setpoints_as_the_env_and_map_into_each_base_frame(rollout):
    base, steps, _ = rollout
    rng = np.random.default_rng(3)
    calib = Calibration(_random_pose(rng, 0.6), {n: _random_pose(rng, 0.3) for n in ARMS})
    specs = {n: base.sim.arms[n].spec for n in ARMS}
    s0 = steps[0]
    mapper = ActionMapper.start(specs, base.active_arms, base.control_dt, base.scene.vessel.rim_centre, s0["setpoints"], s0["jaw_goals"])
    for k, (s, nxt) in enumerate(zip(steps[:-1], steps[1:], strict=True)):
        mapper.setpoints = {n: type(v)(s["setpoints"][n][:3, 3].copy(), s["setpoints"][n][:3, :3].copy(), v.jaw_goal) for n, v in mapper.setpoints.items()}
        new = mapper.step(s["action"], s["T_world_tip"])
        for n in ARMS:
            np.testing.assert_allclose(new[n].T_world_tip, nxt["setpoints"][n], atol=1e-9, err_msg=f"step {k} {n}")
            assert new[n].jaw_goal == pytest.approx(nxt["jaw_goals"][n])
            T_base = calib.to_base(n, new[n].T_world_tip)
            np.testing.assert_allclose(calib.T_world_base(n) @ T_base, nxt["setpoints"][n], atol=1e-9)
            np.testing.assert_allclose(T_base, np.linalg.inv(calib.T_cam_arm[n]) @ np.linalg.inv(calib.T_world_cam) @ nxt["setpoints"][n], atol=1e-9)


def test_mapper_refuses_bad_actions(rollout):
    base, steps, _ = rollout
    specs = {n: base.sim.arms[n].spec for n in ARMS}
    mapper = ActionMapper.start(specs, base.active_arms, 0.04, np.zeros(3), steps[0]["setpoints"], steps[0]["jaw_goals"])
    with pytest.raises(ValueError, match=r"shape \(14,\)"):
        mapper.step(np.zeros(7), steps[0]["T_world_tip"])
    bad = np.zeros(14)
    bad[3] = np.nan
    with pytest.raises(ValueError, match=r"NaN or infinite values at indices \[3\]"):
        mapper.step(bad, steps[0]["T_world_tip"])


def test_rotation_vector_of_a_nearly_identity_rotation_is_finite():
    """A goal a rounding error away from the setpoint once gave NaN (the skew part's norm was 0)."""
    from avsi_gym.dvrk.arm import rotation_vector

    R = rotation_exp([0.0, 0.0, 0.3])
    near = R @ R.T  # identity up to rounding
    w = rotation_vector(near)
    assert np.isfinite(w).all() and np.linalg.norm(w) < 1e-7
    tiny = rotation_exp([1e-9, -2e-9, 3e-9])
    np.testing.assert_allclose(rotation_vector(tiny), [1e-9, -2e-9, 3e-9], atol=1e-15)
