"""Every registered AVSI env: checkers, determinism, pickling, rendering, bad input."""

from __future__ import annotations

import pickle
import warnings

import gymnasium as gym
import numpy as np
import pytest

import avsi_gym
from avsi_gym.envs.observation import OBS_DIM, ObsView
from avsi_gym.scene.spec import VesselSpec

ENV_IDS = avsi_gym.ENV_IDS
SMALL = {"width": 96, "height": 64}


def make(env_id: str, **kwargs) -> gym.Env:
    return gym.make(env_id, shunt_od_mm=8, **kwargs)


def rollout(env: gym.Env, seed: int, n_steps: int) -> list[np.ndarray]:
    obs, _ = env.reset(seed=seed)
    rng = np.random.default_rng(seed)
    out = [obs]
    for _ in range(n_steps):
        obs, _, terminated, truncated, _ = env.step(rng.uniform(-1, 1, env.action_space.shape))
        out.append(obs)
        if terminated or truncated:
            break
    return out


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_gymnasium_env_checker_without_warnings(env_id):
    from gymnasium.utils.env_checker import check_env

    env = make(env_id)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(env.unwrapped)
    assert [str(w.message) for w in caught] == []
    env.close()


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_sb3_env_checker_without_warnings(env_id):
    from stable_baselines3.common.env_checker import check_env

    env = make(env_id)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(env, warn=True)
    assert [str(w.message) for w in caught] == []
    env.close()


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_same_seed_same_episode_bit_for_bit(env_id):
    a = rollout(make(env_id), seed=7, n_steps=25)
    b = rollout(make(env_id), seed=7, n_steps=25)
    assert len(a) == len(b)
    for x, y in zip(a, b):
        assert np.array_equal(x, y)
    c = rollout(make(env_id), seed=8, n_steps=1)
    assert not np.array_equal(a[0], c[0]), "a different seed must give a different scene"


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_pickled_env_continues_identically(env_id):
    env = make(env_id)
    env.reset(seed=3)
    clone = pickle.loads(pickle.dumps(env.unwrapped))
    rng = np.random.default_rng(0)
    for _ in range(5):
        a = rng.uniform(-1, 1, env.action_space.shape)
        o1, *_ = env.unwrapped.step(a)
        o2, *_ = clone.step(a)
        assert np.array_equal(o1, o2)


@pytest.mark.parametrize("mode", ["rgb_array", "depth_array", "rgbd_tuple"])
def test_render_modes(mode):
    env = make("AVSI/ShuntInsertion-v0", render_mode=mode, **SMALL)
    env.reset(seed=0)
    frame = env.render()
    rgb, depth = frame if mode == "rgbd_tuple" else (frame, frame)
    if mode in ("rgb_array", "rgbd_tuple"):
        assert rgb.shape == (64, 96, 3) and rgb.dtype == np.uint8
        assert rgb.std() > 5, "the image should show a scene, not a flat colour"
    if mode in ("depth_array", "rgbd_tuple"):
        assert depth.shape == (64, 96) and np.isfinite(depth).all()
        # The camera is 0.5 m from the rim: the centre pixel sees the vessel or table near there.
        assert 0.35 < float(depth[32, 48]) < 0.7
    env.close()


def test_an_empty_mujoco_gl_renders_through_egl_as_an_unset_one():
    """`MUJOCO_GL= cmd` sets the variable to ''; importing avsi_gym must still pick EGL."""
    import os
    import subprocess
    import sys

    code = ("import avsi_gym, gymnasium as gym, os; "
            "env = gym.make('AVSI/Dilation-v0', perception='oracle', render_mode='rgb_array', width=96, height=64); "
            "env.reset(seed=0); print(os.environ['MUJOCO_GL'], env.render().shape)")  # fmt: skip
    done = subprocess.run([sys.executable, "-c", code], env={**os.environ, "MUJOCO_GL": ""},
                          capture_output=True, text=True, timeout=120)  # fmt: skip
    assert done.returncode == 0, done.stderr[-2000:]
    assert done.stdout.split() == ["egl", "(64,", "96,", "3)"]


def test_render_follows_the_new_model_after_reset():
    env = make("AVSI/ShuntInsertion-v0", render_mode="rgb_array", **SMALL)
    env.reset(seed=0)
    first = env.render()
    env.reset(seed=1)
    assert env.render().shape == first.shape
    env.close()


def test_observation_layout_is_what_the_docstring_says():
    env = make("AVSI/ShuntInsertion-v0", noise=False)
    obs, info = env.reset(seed=0)
    assert obs.shape == (OBS_DIM,) == env.observation_space.shape
    v = ObsView(obs)
    assert v.stage_name == "dilation" and info["stage"] == "dilation"
    assert np.isclose(np.linalg.norm(v.rim_normal), 1.0)
    # Noise off: the fitted circle is the rim bead's mid-surface circle (7.85 mm; the
    # polygon's chords pull the fit about 0.04 mm inside it).
    assert abs(float(v.rim_radius[0]) - VesselSpec().rim_mid_radius) < 0.1e-3
    assert float(v.shunt_od[0]) == pytest.approx(8e-3)
    # The grasp point lies opposite the two fixed points.
    mid = v.fixed_points.mean(axis=0) - v.rim_centre
    assert (v.grasp_point - v.rim_centre) @ mid < 0
    assert float(v.rim_found[0]) == 1.0
    assert float(v.time_fraction[0]) == 0.0


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_non_finite_actions_raise(bad):
    env = make("AVSI/Dilation-v0")
    env.reset(seed=0)
    a = np.zeros(7)
    a[2] = bad
    with pytest.raises(ValueError, match="NaN or infinite"):
        env.step(a)


def test_wrong_action_shape_raises():
    env = make("AVSI/Dilation-v0")
    env.reset(seed=0)
    with pytest.raises(ValueError, match="shape"):
        env.step(np.zeros(14))


def test_out_of_range_actions_are_clipped():
    big, unit = make("AVSI/Dilation-v0"), make("AVSI/Dilation-v0")
    big.reset(seed=2)
    unit.reset(seed=2)
    a = np.array([5.0, -3.0, 2.0, 0.0, 0.0, 9.0, -7.0])
    o1, *_ = big.step(a)
    o2, *_ = unit.step(np.clip(a, -1, 1))
    assert np.array_equal(o1, o2)


def test_bad_constructor_arguments_name_the_problem():
    with pytest.raises(ValueError, match="vessel_angle"):
        gym.make("AVSI/ShuntInsertion-v0", vessel_angle_deg=60)
    with pytest.raises(ValueError, match="outer diameter"):
        gym.make("AVSI/ShuntInsertion-v0", shunt_od_mm=20)
    with pytest.raises(ValueError, match="perception"):
        gym.make("AVSI/ShuntInsertion-v0", perception="magic")
    from avsi_gym.envs import ShuntInsertionEnv

    with pytest.raises(ValueError, match="render_mode"):
        ShuntInsertionEnv(render_mode="human")


def test_step_before_reset_raises():
    env = make("AVSI/Dilation-v0")
    with pytest.raises(RuntimeError, match="reset"):
        env.unwrapped.step(np.zeros(7))


def test_physics_divergence_truncates_with_a_flag_not_an_exception():
    env = make("AVSI/ShuntInsertion-v0")
    obs0, _ = env.reset(seed=0)
    env.unwrapped.sim.data.qvel[:] = 1e12  # blow the state up
    obs, reward, terminated, truncated, info = env.step(np.zeros(14))
    assert truncated and not terminated
    assert info["sim_unstable"] is True and info["is_success"] is False
    assert np.isfinite(obs).all()
    with pytest.raises(RuntimeError, match="ended"):
        env.step(np.zeros(14))


def test_randomize_draws_angle_and_size_from_the_seed():
    env = make("AVSI/ShuntInsertion-v0", randomize=True)
    sizes = set()
    for seed in range(3):
        obs, _ = env.reset(seed=seed)
        sizes.add(round(float(ObsView(obs).shunt_od[0]), 6))
        assert 0.0 <= env.unwrapped.scene.vessel_angle <= np.deg2rad(30)
    assert len(sizes) == 3
    obs_again, _ = env.reset(seed=0)
    assert round(float(ObsView(obs_again).shunt_od[0]), 6) in sizes


def test_insertion_env_starts_dilated_unless_told_not_to():
    dilated = make("AVSI/Insertion-v0", noise=False)
    _, info = dilated.reset(seed=0)
    assert info["stage"] == "insertion" and info["rim_grasped"]
    assert info["dilation_pull_m"] > 5e-3
    plain = make("AVSI/Insertion-v0", dilate=False)
    _, info = plain.reset(seed=0)
    assert not info["rim_grasped"] and info["dilation_pull_m"] == 0.0


def test_make_vec_and_subproc_vec_env():
    from stable_baselines3.common.env_util import make_vec_env
    from stable_baselines3.common.vec_env import SubprocVecEnv

    vec = gym.make_vec("AVSI/Dilation-v0", num_envs=2, vectorization_mode="sync", shunt_od_mm=8)
    obs, _ = vec.reset(seed=[0, 1])
    assert obs.shape == (2, OBS_DIM)
    obs, *_ = vec.step(np.zeros((2, 7)))
    assert np.isfinite(obs).all()
    vec.close()

    sub = make_vec_env("avsi_gym:AVSI/Dilation-v0", n_envs=2, seed=0, vec_env_cls=SubprocVecEnv,
                       env_kwargs={"shunt_od_mm": 8})
    obs = sub.reset()
    assert obs.shape == (2, OBS_DIM)
    obs, rewards, dones, infos = sub.step(np.zeros((2, 7)))
    assert len(infos) == 2 and "is_success" in infos[0]
    sub.close()


def test_camera_frames_deproject_onto_the_scene():
    """Depth + intrinsics + extrinsics put vessel pixels where the vessel is."""
    env = make("AVSI/ShuntInsertion-v0", width=160, height=100)
    env.reset(seed=0)
    frames = env.unwrapped.camera_frames()
    assert frames.rgb.shape == (100, 160, 3) and frames.depth.shape == (100, 160)
    from avsi_gym.camera import SHUNT, VESSEL

    v, u = np.nonzero(frames.segmentation == VESSEL)
    assert len(u) > 20, "the vessel must be visible from the paper's camera"
    assert (frames.segmentation == SHUNT).any()
    z = frames.depth[v, u]
    p_cam = np.linalg.inv(frames.K) @ np.stack([u + 0.5, v + 0.5, np.ones_like(u, dtype=float)]) * z
    p_world = (frames.T_world_cam[:3, :3] @ p_cam).T + frames.T_world_cam[:3, 3]
    rim_centre = np.asarray(env.unwrapped.scene.vessel.rim_centre)
    dist = np.linalg.norm(p_world - rim_centre, axis=1)
    # Every vessel pixel lies on the tube: within its radius + height of the rim centre.
    assert np.percentile(dist, 95) < 0.025


def test_grid_fraction_draws_table1_conditions_and_zero_changes_nothing():
    def conditions(env, seeds):
        out = []
        for seed in seeds:
            env.reset(seed=seed)
            scene = env.unwrapped.scene
            out.append((round(scene.shunt.outer_diameter * 1e3, 9), round(float(np.rad2deg(scene.vessel_angle)), 9)))
        return out

    seeds = range(12)
    uniform = conditions(make("AVSI/ShuntInsertion-v0", randomize=True, perception="oracle"), seeds)
    zero = conditions(make("AVSI/ShuntInsertion-v0", randomize=True, grid_fraction=0.0, perception="oracle"), seeds)
    assert zero == uniform
    grid = conditions(make("AVSI/ShuntInsertion-v0", randomize=True, grid_fraction=1.0, perception="oracle"), seeds)
    assert all(od in (8.0, 14.0) and angle in (0.0, 15.0, 30.0) for od, angle in grid)
    assert len(set(grid)) > 2
    with pytest.raises(ValueError, match="grid_fraction"):
        make("AVSI/Insertion-v0", grid_fraction=1.5)
