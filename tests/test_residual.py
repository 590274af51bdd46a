"""Residual RL on the scripted controller: exact baseline at zero, clipping, checkers,
a tiny training run that saves, resumes and loads, clear errors for bad model files,
and trained models interchangeable with the scripted policy in ``avsi-eval``."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
import warnings
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch
import yaml

import avsi_gym
from avsi_gym.envs.observation import OBS_DIM, OBS_LAYOUT
from avsi_gym.envs.reward import RewardWeights
from eval.trial import make_policy, run_episode
from policies import residual_features
from policies.loading import SHIPPED_MODELS, PolicyLoadError, load_policy
from policies.residual_features import PATH_OFFSET_LIMIT, PLAN_FIELDS, encode_base
from policies.residual_spec import ARM_ALPHA, ResidualSpec, residual_alpha
from policies.residual_step import PathOffsets, compose
from policies.scripted import ScriptedConfig, ScriptedPolicy, experiment_config
from policies.shipped import recipe
from train import residual as train_residual

ORACLE = {"perception": "oracle"}  # the U-Net's weights may not exist yet
SEED = 3
# Checker resets are the cost: Insertion-v0 runs the scripted dilation in each one.
FAST_RESET = {"AVSI/InsertionResidual-v0": {"dilate": False}}


def scripted_episode(env_id: str, seed: int, config: ScriptedConfig | None = None,
                     **env_kwargs) -> tuple[list[np.ndarray], list[dict], list[np.ndarray]]:
    """Observations, infos and actions of the scripted baseline on a plain env."""
    env = gym.make(env_id, **ORACLE, **env_kwargs)
    policy = ScriptedPolicy.for_env(env, config)
    obs, _ = env.reset(seed=seed)
    observations, infos, actions, start = [obs], [], [], True
    while True:
        action, _ = policy.predict(obs, episode_start=[start])
        start = False
        obs, _, terminated, truncated, info = env.step(action)
        observations.append(obs), infos.append(info), actions.append(action)
        if terminated or truncated:
            return observations, infos, actions


def residual_episode(env: gym.Env, seed: int, act) -> tuple[list[np.ndarray], list[dict], list[float]]:
    obs, _ = env.reset(seed=seed)
    observations, infos, rewards = [obs], [], []
    while True:
        obs, reward, terminated, truncated, info = env.step(act(obs))
        observations.append(obs), infos.append(info), rewards.append(reward)
        if terminated or truncated:
            return observations, infos, rewards


def assert_same_episode(base, res) -> None:
    """Same length, observations, infos (the base env's keys) and applied actions, bit for bit."""
    b_obs, b_infos, b_actions = base
    r_obs, r_infos, _ = res
    assert len(b_obs) == len(r_obs)
    for a, b in zip(b_obs, r_obs):
        np.testing.assert_array_equal(encode_base(a)[0], b[: a.shape[0]])  # the base env's observation, as the residual sees it
    for bi, ri, action in zip(b_infos, r_infos, b_actions):
        assert {k: ri[k] for k in bi} == bi
        np.testing.assert_array_equal(ri["total_action"], action)


@pytest.fixture(scope="module")
def baseline():
    return scripted_episode("AVSI/Dilation-v0", SEED)


@pytest.fixture()
def dilation_residual():
    env = gym.make("AVSI/DilationResidual-v0", **ORACLE)
    yield env
    env.close()


def test_zero_residual_reproduces_the_baseline_episode_exactly(baseline, dilation_residual):
    res = residual_episode(dilation_residual, SEED, lambda obs: np.zeros(7, np.float32))
    assert_same_episode(baseline, res)
    assert res[1][-1]["is_success"] == baseline[1][-1]["is_success"]
    # The residual sees what the base does: the scripted action is in the observation.
    np.testing.assert_array_equal(res[0][1][38:], res[1][1]["base_action"])


def test_shaped_reward_is_the_sum_of_its_documented_terms(baseline, dilation_residual):
    _, infos, rewards = residual_episode(dilation_residual, SEED, lambda obs: np.zeros(7, np.float32))
    terms = [i["reward_terms"] for i in infos]
    w = RewardWeights()
    for reward, t in zip(rewards, terms):
        assert reward == pytest.approx(t["success"] + t["progress"] + t["strain"] + t["time"] + t["slip"])
        assert t["time"] == pytest.approx(-w.time * 0.04)
    assert infos[-1]["is_success"] and terms[-1]["success"] == w.success
    assert sum(t["success"] for t in terms) == w.success  # paid once
    # Potential-based: the progress terms telescope to w * (phi_end - phi_start).
    assert sum(t["progress"] for t in terms) == pytest.approx(w.progress * terms[-1]["potential"] - w.progress * 0.0)
    assert all(i["sparse_reward"] == (1.0 if i["is_success"] else 0.0) for i in infos)


@pytest.mark.parametrize("algo", train_residual.ALGOS)
def test_fresh_model_acts_exactly_zero_and_is_the_baseline(algo, baseline, dilation_residual):
    hp = train_residual.load_hyperparams(algo, "AVSI/DilationResidual-v0")
    hp.algo_kwargs.update(buffer_size=1000) if algo != "ppo" else hp.algo_kwargs.update(n_steps=64, batch_size=64)
    model = train_residual.create_model(algo, dilation_residual, hp, seed=0)
    obs = np.stack([dilation_residual.observation_space.sample() for _ in range(16)])
    action, _ = model.predict(obs, deterministic=True)
    assert np.array_equal(action, np.zeros_like(action)) and action.shape == (16, 7)
    if algo == "sac":
        res = residual_episode(dilation_residual, SEED, lambda o: model.predict(o, deterministic=True)[0])
        assert_same_episode(baseline, res)


def test_total_action_is_clipped_and_the_jaw_stays_scripted(dilation_residual):
    obs, info = dilation_residual.reset(seed=SEED)
    base = info["base_action"]
    residual = np.array([5, -5, 0.5, 1, -1, 0, 1], np.float32)  # out of range -> clipped to [-1, 1]
    _, _, _, _, info = dilation_residual.step(residual)
    alpha = np.asarray(ARM_ALPHA, np.float32)
    np.testing.assert_array_equal(info["residual_action"], np.clip(residual, -1, 1))
    np.testing.assert_array_equal(info["total_action"], np.clip(base + alpha * np.clip(residual, -1, 1), -1, 1))
    assert info["total_action"][6] == base[6]  # alpha 0 on the jaw
    # The total itself is clipped to the base env's range.
    np.testing.assert_array_equal(compose(np.array([0.95, -0.95]), np.array([1.0, -1.0]), np.ones(2, np.float32)), [1.0, -1.0])
    with pytest.raises(ValueError, match="NaN"):
        dilation_residual.step(np.full(7, np.nan, np.float32))
    with pytest.raises(ValueError, match="shape"):
        dilation_residual.step(np.zeros(14, np.float32))


def test_alpha_per_dimension():
    assert residual_alpha(None, 2).tolist() == list(np.float32(ARM_ALPHA)) * 2
    assert residual_alpha(0.5, 1).tolist() == [0.5] * 7
    assert residual_alpha(range(14), 2).tolist() == list(range(14))
    env = gym.make("AVSI/ShuntInsertionResidual-v0", alpha=[0.1] * 14, **ORACLE)
    assert env.get_wrapper_attr("residual_spec").alpha_array.tolist() == list(np.float32([0.1] * 14))
    for bad in ([0.1] * 5, -0.1, np.nan):
        with pytest.raises(ValueError, match="alpha"):
            residual_alpha(bad, 2)


def test_force_observing_compact_residual_is_the_baseline_at_zero_and_sees_the_grip(baseline):
    env = gym.make("AVSI/DilationResidual-v0", observe_forces=True, compact_action=True, **ORACLE)
    dims = np.flatnonzero(np.asarray(ARM_ALPHA) > 0)  # PSM1's translation and rotation, not its jaw
    assert env.action_space.shape == (dims.size,) and env.observation_space.shape == (OBS_DIM + 7 + 2,)
    grips = []

    def zero(obs):
        np.testing.assert_array_equal(obs[-2:], np.array(env.unwrapped.grip_forces()) / 10.0)
        grips.append(obs[-2] * 10.0)
        return np.zeros(dims.size, np.float32)

    observations, infos, _ = residual_episode(env, SEED, zero)
    b_obs, b_infos, b_actions = baseline
    assert len(observations) == len(b_obs)
    for bi, ri, action in zip(b_infos, infos, b_actions):
        assert {k: ri[k] for k in bi} == bi
        np.testing.assert_array_equal(ri["total_action"], action)
    # Nothing is held at the start; the grasp carries the pull (it slips above the jaw's 7 N).
    assert grips[0] == 0.0 and 0.5 < max(grips) < 7.0
    assert env.get_wrapper_attr("residual_config")()["action_dims"] == dims.tolist()


def test_compact_residual_drives_only_the_dimensions_with_alpha():
    alpha = np.zeros(7, np.float32)
    alpha[[0, 2]] = 0.5
    env = gym.make("AVSI/DilationResidual-v0", alpha=alpha, compact_action=True, **ORACLE)
    _, info = env.reset(seed=SEED)
    base = info["base_action"]
    _, _, _, _, info = env.step(np.array([1.0, -1.0], np.float32))
    expected = base.copy()
    expected[[0, 2]] += alpha[[0, 2]] * np.array([1.0, -1.0])
    np.testing.assert_array_equal(info["total_action"], np.clip(expected, -1, 1))
    with pytest.raises(ValueError, match="alpha > 0"):
        gym.make("AVSI/DilationResidual-v0", alpha=0.0, compact_action=True, **ORACLE)


def test_insertion_residual_leaves_the_rim_arm_scripted():
    env = gym.make("AVSI/InsertionResidual-v0", dilate=False, **ORACLE)
    assert env.get_wrapper_attr("residual_spec").alpha_array.tolist() == [0.0] * 7 + list(np.float32(ARM_ALPHA))
    env.close()


def test_ablation_episodes_are_table1s_ablations_bit_for_bit_at_zero():
    """With ablation_fraction, a seed's episode is one of Table I's ablations, and a zero
    residual on it is exactly that ablation's scripted episode on the plain env."""
    env = gym.make("AVSI/InsertionResidual-v0", ablation_fraction=1.0, shunt_od_mm=8, **ORACLE)
    first_seed: dict[str, int] = {}
    for seed in range(16):
        _, info = env.reset(seed=seed)
        first_seed.setdefault(info["experiment"], seed)
    assert set(first_seed) == {"no_dilation", "dilation_only"}
    for experiment, seed in first_seed.items():
        base = scripted_episode("AVSI/Insertion-v0", seed, experiment_config(experiment), shunt_od_mm=8,
                                dilate=experiment != "no_dilation")
        res = residual_episode(env, seed, lambda obs: np.zeros(14, np.float32))
        assert_same_episode(base, res)
    env.close()


def test_ablation_draws_follow_the_seed_and_the_fraction():
    env = gym.make("AVSI/InsertionResidual-v0", ablation_fraction=0.4, **ORACLE)
    draw = env.get_wrapper_attr("_draw_experiment")
    draws = [draw(seed) or "dilation_screw" for seed in range(3000)]
    assert draws == [draw(seed) or "dilation_screw" for seed in range(3000)]  # a seeded reset always draws the same
    # The insertion env's own dilation follows the episode's experiment, back and forth.
    for experiment in ("no_dilation", "dilation_screw"):
        _, info = env.reset(seed=draws.index(experiment))
        assert info["experiment"] == experiment
        assert env.unwrapped.dilate == (experiment != "no_dilation")
    share = {e: draws.count(e) / len(draws) for e in ("no_dilation", "dilation_only", "dilation_screw")}
    assert abs(share["dilation_screw"] - 0.6) < 0.03 and abs(share["no_dilation"] - 0.2) < 0.025, share
    unseeded = [draw(None) for _ in range(50)]  # unseeded resets go on drawing from the last seed's stream
    assert len(set(unseeded)) > 1
    assert gym.make("AVSI/InsertionResidual-v0", **ORACLE).reset(seed=0)[1]["experiment"] == "dilation_screw"
    assert gym.make("AVSI/InsertionResidual-v0", dilate=False, **ORACLE).reset(seed=0)[1]["experiment"] == "no_dilation"
    for kwargs, message in [({"ablation_fraction": 1.5}, r"\[0, 1\]"),
                            ({"ablation_fraction": 0.5, "dilate": False}, "no-dilation ablation already")]:
        with pytest.raises(ValueError, match=message):
            gym.make("AVSI/InsertionResidual-v0", **kwargs, **ORACLE)
    with pytest.raises(ValueError, match="dilation stage has no ablation"):
        gym.make("AVSI/DilationResidual-v0", ablation_fraction=0.5, **ORACLE)
    env.close()


def test_observed_plan_is_the_episodes_ablation_and_a_mismatched_model_is_refused(tmp_path):
    """With observe_plan the residual sees (dilate, screw) of the experiment the controller
    runs this episode, ablations included; the loader builds the same entries, and refuses
    a model whose metadata disagrees about them."""
    env = gym.make("AVSI/InsertionResidual-v0", observe_plan=True, ablation_fraction=1.0, **ORACLE)
    spec = env.get_wrapper_attr("residual_spec")
    assert env.observation_space.shape == (OBS_DIM + 14 + len(PLAN_FIELDS),)
    assert spec.layout()["plan"] == slice(OBS_DIM + 14, OBS_DIM + 16)
    seen = {}
    for seed in range(12):
        obs, info = env.reset(seed=seed)
        assert env.observation_space.contains(obs)
        seen[info["experiment"]] = spec.view(obs).plan.tolist()
    assert seen == {"no_dilation": [0.0, 1.0], "dilation_only": [1.0, 0.0]}
    assert env.get_wrapper_attr("residual_config")()["observe_plan"] is True
    hp = train_residual.load_hyperparams("sac", "AVSI/InsertionResidual-v0")
    hp.algo_kwargs.update(buffer_size=100, policy_kwargs="dict(net_arch=[16])")
    path = tmp_path / "plan.zip"
    train_residual.create_model("sac", env, hp, seed=0).save(path)
    meta = {"algo": "sac", "residual": env.get_wrapper_attr("residual_config")()}
    plain = gym.make("AVSI/ShuntInsertion-v0", **ORACLE)
    path.with_suffix(".json").write_text(json.dumps(meta))
    for experiment, plan in (("dilation_only", [1.0, 0.0]), ("dilation_screw", [1.0, 1.0])):
        policy = make_policy(str(path), plain, experiment)
        obs, _ = plain.reset(seed=0)
        assert policy.spec.view(policy.step.observe(obs, [True])).plan.tolist() == plan  # what the model is shown
    path.with_suffix(".json").write_text(json.dumps({**meta, "residual": {**meta["residual"], "observe_plan": False}}))
    with pytest.raises(PolicyLoadError, match=r"plan\.zip.*observation space"):
        load_policy(path, plain)
    env.close()
    plain.close()


def _tip_after_a_push(accumulate: bool, push: float, steps: int = 30) -> np.ndarray:
    """PSM1's tip (m, relative to the rim centre) after ``steps`` steps of ``push`` on its z
    residual and as many of none, on the Dilation residual (alpha 0.2 on z)."""
    alpha = np.zeros(7, np.float32)
    alpha[2] = 0.2
    env = gym.make("AVSI/DilationResidual-v0", alpha=alpha, compact_action=True, accumulate=accumulate, **ORACLE)
    obs, _ = env.reset(seed=SEED)
    for k in range(2 * steps):
        obs, *_ = env.step(np.array([push if k < steps else 0.0], np.float32))
    env.close()
    a, b = OBS_LAYOUT["psm1_position"]
    return obs[a:b] * 0.01


def test_accumulated_residual_is_the_baseline_at_zero_and_moves_the_path(baseline):
    env = gym.make("AVSI/DilationResidual-v0", accumulate=True, **ORACLE)
    assert env.observation_space.shape == (OBS_DIM + 7 + 3,)
    observations, infos, _ = residual_episode(env, SEED, lambda obs: np.zeros(7, np.float32))
    b_obs, b_infos, b_actions = baseline
    assert len(observations) == len(b_obs)
    for a, b in zip(b_obs, observations):
        np.testing.assert_array_equal(encode_base(a)[0], b[:OBS_DIM])
        np.testing.assert_array_equal(env.get_wrapper_attr("residual_spec").view(b).path_offset, np.zeros(3))
    for bi, ri, action in zip(b_infos, infos, b_actions):
        assert {k: ri[k] for k in bi} == bi
        np.testing.assert_array_equal(ri["total_action"], action)
    assert env.get_wrapper_attr("residual_config")()["accumulate"] is True
    env.close()
    # 30 steps of +1 on z at alpha 0.2 ask for 6 mm: the path offset takes 5 (its limit) and
    # keeps it once the residual stops; the controller takes a per-step push back.
    still = _tip_after_a_push(False, 0.0)
    np.testing.assert_array_equal(_tip_after_a_push(True, 0.0), still)
    moved = _tip_after_a_push(True, 1.0) - still
    nudged = _tip_after_a_push(False, 1.0) - still
    assert moved[2] == pytest.approx(PATH_OFFSET_LIMIT, abs=0.3e-3) and np.abs(moved[:2]).max() < 0.3e-3
    assert np.abs(nudged).max() < 0.5e-3


def test_path_offsets_stay_within_their_limit_and_restart_per_env():
    path = PathOffsets(("psm1", "psm2"), [1e-3, 1e-3], limit=2e-3)
    path.start([True, True])
    alpha = np.full(14, 0.5, np.float32)
    push = np.zeros((2, 14), np.float32)
    push[:, [0, 3]] = 1.0  # PSM1 +x, 0.5 mm a step, and a rotation
    for _ in range(6):
        total = path.compose(np.zeros((2, 14), np.float32), push, alpha)
    np.testing.assert_allclose(path.flat()[:, 0], [2e-3, 2e-3])  # 3 mm asked, 2 mm allowed
    assert np.all(total[:, 0] == 0.0) and np.all(total[:, 3] == 0.5)  # at the limit: no more x; rotations per step
    obs = np.zeros((2, OBS_DIM))
    a, _ = OBS_LAYOUT["psm1_position"]
    assert path.nominal(obs)[0, a] == pytest.approx(-2e-3)
    path.start([False, True])
    np.testing.assert_allclose(path.flat()[:, 0], [2e-3, 0.0])
    # A base action already at the speed limit leaves no room: the offset records what was sent.
    full = np.zeros((2, 14), np.float32)
    full[:, 0] = 1.0
    path.compose(full, push, alpha)
    np.testing.assert_allclose(path.flat()[:, 0], [2e-3, 0.0])


def test_residual_observation_is_relative_to_the_rim_in_centimetres():
    view = {name: np.arange(a, b) for name, (a, b) in OBS_LAYOUT.items()}
    obs = np.zeros(OBS_DIM)
    obs[view["rim_centre"]] = [0.01, 0.02, 0.05]
    obs[view["psm2_position"]] = [0.013, 0.02, 0.06]
    obs[view["psm2_quat"]] = [1.0, 0.0, 0.0, 0.0]
    spec = ResidualSpec(task="insertion")
    out = residual_features.encode(spec, {"base": obs, "scripted_action": np.full(14, 0.5)})[0]
    seen = spec.view(out)
    np.testing.assert_allclose(seen.base_field("psm2_position"), [0.3, 0.0, 1.0])  # cm from the rim centre
    np.testing.assert_allclose(seen.base_field("rim_centre"), [1.0, 2.0, 5.0])
    np.testing.assert_array_equal(seen.base_field("psm2_quat"), [1.0, 0.0, 0.0, 0.0])  # unitless: unchanged
    np.testing.assert_array_equal(seen.scripted_action, 0.5)
    np.testing.assert_allclose(seen.si("base")[view["psm2_position"]], [0.003, 0.0, 0.01])  # back in metres
    batch = residual_features.encode(spec, {"base": np.stack([obs, obs]), "scripted_action": np.zeros((2, 14))})
    assert batch.shape == (2, OBS_DIM + 14)


def test_slip_penalty_is_paid_once_when_the_rim_slips():
    """PSM1 driven away from the vessel at full speed tears the rim out of its jaw."""
    env = gym.make("AVSI/DilationResidual-v0", alpha=[1, 1, 1, 0, 0, 0, 0], **ORACLE)
    obs, _ = env.reset(seed=SEED)
    grasp = OBS_LAYOUT["grasp_point"]
    outward = obs[grasp[0]:grasp[1]] / np.linalg.norm(obs[grasp[0]:grasp[1]])
    slips, events = [], env.unwrapped.sim.events
    for _ in range(400):
        # Scripted until the rim is held, then away from the rim centre and up.
        act = np.zeros(7, np.float32)
        if env.unwrapped.sim.psm1_holding or events.psm1_slipped:
            act[:3] = np.append(outward[:2], 1.0) - np.asarray(env.get_wrapper_attr("base_action")[:3])
        obs, _, terminated, truncated, info = env.step(act)
        slips.append(info["reward_terms"]["slip"])
        if terminated or truncated:
            break
    assert events.psm1_slipped, "the test should have torn the rim out of the jaw"
    assert slips.count(-RewardWeights().slip) == 1 and sum(slips) == -RewardWeights().slip
    env.close()


@pytest.mark.parametrize("env_id", avsi_gym.RESIDUAL_ENV_IDS)
def test_env_checkers_without_warnings(env_id):
    from gymnasium.utils.env_checker import check_env
    from stable_baselines3.common.env_checker import check_env as sb3_check_env

    env = gym.make(env_id, shunt_od_mm=8, **ORACLE, **FAST_RESET.get(env_id, {}))
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(env)
        sb3_check_env(env, warn=True)
    # Gymnasium advises checking unwrapped envs; the residual env is a wrapper by design
    # (its spaces exist only there), so that one advice is expected and nothing else.
    messages = [str(w.message) for w in caught if "is different from the unwrapped version" not in str(w.message)]
    assert messages == []
    assert env.observation_space.shape == (38 + env.action_space.shape[0],)
    env.close()


def tiny_hyperparams(path: Path) -> Path:
    path.write_text(
        "AVSI/DilationResidual-v0:\n"
        "  n_timesteps: 200\n  policy: MlpPolicy\n"
        "  env_kwargs: {perception: oracle, randomize: true, noise: true}\n"
        "  buffer_size: 2000\n  batch_size: 32\n  learning_starts: 60\n  gradient_steps: 1\n"
        '  policy_kwargs: "dict(net_arch=[32, 32])"\n'
        "avsi-train:\n"
        "  AVSI/DilationResidual-v0: {critic_warmup_steps: 5, eval_freq: 100, eval_episodes: 1, checkpoint_freq: 100}\n"
    )
    return path


def test_tiny_training_run_completes_saves_resumes_and_loads(tmp_path):
    from stable_baselines3 import SAC

    run = tmp_path / "run"
    argv = ["--env", "AVSI/DilationResidual-v0", "--algo", "sac", "--n-envs", "1", "--seed", "1",
            "--hyperparams", str(tiny_hyperparams(tmp_path / "tiny.yml")), "--out", str(run), "--no-progress"]  # fmt: skip
    assert train_residual.main(argv) == 0
    for name in ("config.json", "model.zip", "replay_buffer.pkl", "best_model.zip", "best_model.json",
                 "evaluations.json", "learning_curve.png", "checkpoints/model_200_steps.zip"):  # fmt: skip
        assert (run / name).is_file(), name
    assert any((run / "tb").glob("events.out.tfevents.*"))
    first = SAC.load(run / "model.zip")
    first.load_replay_buffer(run / "replay_buffer.pkl")
    assert first.num_timesteps == 200 and first.replay_buffer.size() == 200
    with pytest.raises(SystemExit, match="already holds a run"):
        train_residual.main(argv)

    assert train_residual.main(["--resume", str(run), "--timesteps", "300", "--no-progress"]) == 0
    resumed = SAC.load(run / "model.zip")
    resumed.load_replay_buffer(run / "replay_buffer.pkl")
    assert resumed.num_timesteps == 300 and resumed.replay_buffer.size() == 300  # nothing lost
    history = json.loads((run / "evaluations.json").read_text())
    assert [e["timesteps"] for e in history["evaluations"]] == [100, 200, 300]
    assert history["seeds"] == [train_residual.EVAL_SEED_BASE]
    assert json.loads((run / "config.json").read_text())["resumes"] == 1

    env = gym.make("AVSI/Dilation-v0", **ORACLE)
    info, steps = run_episode(env, load_policy(run / "best_model.zip", env), seed=SEED)
    assert steps > 0 and info["failure_mode"] in (None, "D", "S")


@pytest.mark.parametrize("stop", [signal.SIGTERM, signal.SIGINT], ids=["SIGTERM", "SIGINT"])
def test_a_stopped_training_run_saves_everything_for_resume(tmp_path, stop):
    """`timeout` or a scheduler (SIGTERM) and Ctrl-C (SIGINT) lose no step of a real run."""
    from stable_baselines3 import SAC

    run = tmp_path / "run"
    hyperparams = tiny_hyperparams(tmp_path / "tiny.yml")
    cmd = [sys.executable, "-m", "train.cli", "residual", "--env", "AVSI/DilationResidual-v0", "--n-envs", "1",
           "--timesteps", "100000", "--hyperparams", str(hyperparams), "--out", str(run), "--no-progress"]  # fmt: skip
    # A new session, and SIGINT back to its default: a shell runs background jobs with SIGINT
    # ignored, and a child would inherit that (Python then installs no KeyboardInterrupt handler).
    proc = subprocess.Popen(cmd, cwd=Path(__file__).parents[1], stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            text=True, start_new_session=True,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))  # fmt: skip
    try:
        checkpoint = run / "checkpoints" / "model_100_steps.zip"
        deadline = time.monotonic() + 300
        while not checkpoint.exists() and proc.poll() is None and time.monotonic() < deadline:
            time.sleep(0.2)
        assert checkpoint.exists(), proc.communicate(timeout=60)[0] if proc.poll() is not None else "no checkpoint in 300 s"
        proc.send_signal(stop)
        output, _ = proc.communicate(timeout=120)
    finally:
        proc.kill()
    assert proc.returncode == 130, output
    assert "interrupted: saving the model and replay buffer" in output
    model = SAC.load(run / "model.zip")
    model.load_replay_buffer(run / "replay_buffer.pkl")
    assert 100 <= model.num_timesteps < 100000
    # SB3 counts a step before its callbacks and stores it after them, so a stop that lands in
    # a callback (the checkpoint or the evaluation) drops that one transition per env.
    assert model.num_timesteps - 1 <= model.replay_buffer.size() <= model.num_timesteps
    assert json.loads((run / "config.json").read_text())["timesteps"] == 100000


@pytest.mark.parametrize("stopping", [False, True], ids=["periodic", "final"])
def test_a_stop_during_a_save_waits_for_the_files_and_is_not_lost(tmp_path, stopping):
    """Ctrl-C in the middle of ``save_latest`` neither cuts the files short nor vanishes:
    a periodic save raises it once the model and buffer are in place, the final one drops it."""
    import os

    from stable_baselines3 import SAC

    model = SAC("MlpPolicy", gym.make("Pendulum-v1"), buffer_size=100, learning_starts=10, seed=0)
    model.learn(20)
    save = model.save
    model.save = lambda path: (os.kill(os.getpid(), signal.SIGINT), save(path))  # Ctrl-C mid-save
    run = train_residual.Run(tmp_path)
    # Python's Ctrl-C handler, whatever this process inherited (a background job ignores SIGINT).
    inherited = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        if stopping:
            train_residual.save_latest(model, run, "sac", stopping=True)
        else:
            with pytest.raises(KeyboardInterrupt):
                train_residual.save_latest(model, run, "sac")
        assert signal.getsignal(signal.SIGINT) is signal.default_int_handler  # handlers restored
    finally:
        signal.signal(signal.SIGINT, inherited)
    assert SAC.load(run.model).num_timesteps == 20
    assert run.replay_buffer.stat().st_size > 0


def test_training_envs_close_after_an_interrupt_inside_step_wait():
    """Ctrl-C between two workers' replies in SubprocVecEnv.step_wait must not hang the exit."""
    import threading

    from stable_baselines3.common.vec_env import SubprocVecEnv

    env = SubprocVecEnv([lambda: gym.make("Pendulum-v1")] * 2)
    env.reset()
    env.step_async(np.zeros((2, 1), dtype=np.float32))
    env.remotes[0].recv()  # step_wait got this far when the KeyboardInterrupt arrived
    closer = threading.Thread(target=train_residual.close_vec, args=(env,), daemon=True)
    closer.start()
    closer.join(timeout=60)
    assert not closer.is_alive(), "closing the training envs hung"
    assert env.closed and not any(p.is_alive() for p in env.processes)


@pytest.fixture(scope="module")
def zero_model(tmp_path_factory) -> Path:
    """A fresh (zero-output) SAC model of the Dilation residual, saved as avsi-train does."""
    out = tmp_path_factory.mktemp("zero")
    env = gym.make("AVSI/DilationResidual-v0", **ORACLE)
    hp = train_residual.load_hyperparams("sac", "AVSI/DilationResidual-v0")
    hp.algo_kwargs.update(buffer_size=1000, policy_kwargs="dict(net_arch=[32, 32])")
    train_residual.create_model("sac", env, hp, seed=0).save(out / "best_model.zip")
    meta = {"algo": "sac", "env_id": "AVSI/DilationResidual-v0", "residual": env.get_wrapper_attr("residual_config")()}
    (out / "best_model.json").write_text(json.dumps(meta))
    return out / "best_model.zip"


def test_loaded_model_and_scripted_policy_are_interchangeable_in_eval(zero_model):
    env = gym.make("AVSI/Dilation-v0", **ORACLE)
    scripted_info, scripted_steps = run_episode(env, make_policy("scripted", env, "dilation_screw"), seed=SEED)
    model_info, model_steps = run_episode(env, make_policy(str(zero_model), env, "dilation_screw"), seed=SEED)
    assert (model_info, model_steps) == (scripted_info, scripted_steps)
    # Batched predict, as SB3's: one action row per observation.
    policy = load_policy(zero_model, env)
    obs, _ = env.reset(seed=SEED)
    actions, state = policy.predict(np.stack([obs, obs]), episode_start=np.array([True, True]))
    assert actions.shape == (2, 7) and state is None


def test_force_observing_compact_model_loads_and_is_the_baseline_at_zero(tmp_path):
    kwargs = {"observe_forces": True, "compact_action": True, **ORACLE}
    residual = gym.make("AVSI/DilationResidual-v0", **kwargs)
    hp = train_residual.load_hyperparams("sac", "AVSI/DilationResidual-v0")
    hp.algo_kwargs.update(buffer_size=100, policy_kwargs="dict(net_arch=[16])")
    path = tmp_path / "force.zip"
    train_residual.create_model("sac", residual, hp, seed=0).save(path)
    meta = {"algo": "sac", "residual": residual.get_wrapper_attr("residual_config")()}
    path.with_suffix(".json").write_text(json.dumps(meta))
    env = gym.make("AVSI/Dilation-v0", **ORACLE)
    scripted = run_episode(env, make_policy("scripted", env, "dilation_screw"), seed=SEED)
    assert run_episode(env, make_policy(str(path), env, "dilation_screw"), seed=SEED) == scripted
    # Metadata that disagrees with the model's spaces is refused, naming the file.
    # The hardware runner's context has no simulator to read forces from (a dVRK's measured_cf is not wired yet).
    from avsi_gym.dvrk.runner import GripForceGauge, trial_context

    with pytest.raises(PolicyLoadError, match=r"force\.zip.*observes grip forces.*no sensor grip_forces"):
        load_policy(path, trial_context(0.008, 0.04, active_arms=("psm1",)))
    # avsi-dvrk run's context reads them from the arms' measured_cf (tests/test_dvrk_runner.py).
    assert load_policy(path, trial_context(0.008, 0.04, active_arms=("psm1",), grip_forces=GripForceGauge())).privileged_sensors == ()
    path.with_suffix(".json").write_text(json.dumps({**meta, "residual": {**meta["residual"], "observe_forces": False}}))
    with pytest.raises(PolicyLoadError, match=r"force\.zip.*observation space"):
        load_policy(path, env)
    path.with_suffix(".json").write_text(json.dumps({**meta, "residual": {**meta["residual"], "action_dims": [0, 1]}}))
    with pytest.raises(PolicyLoadError, match=r"force\.zip.*action_dims"):
        load_policy(path, env)


def test_tool_offset_observing_residual_is_the_baseline_at_zero_and_sees_the_measured_offset(baseline, tmp_path):
    env = gym.make("AVSI/DilationResidual-v0", observe_tool_offset=True, randomize=True, **ORACLE)
    assert env.observation_space.shape == (OBS_DIM + 7 + 3,)
    observations, infos, _ = residual_episode(env, SEED, lambda obs: np.zeros(7, np.float32))
    base = env.unwrapped
    base.reset(seed=SEED)  # the wrapper measured right after this reset: so does this
    tool_cm = observations[0][-3:]
    np.testing.assert_array_equal(tool_cm, base.measure_tool_offset().offset / 0.01)
    np.testing.assert_allclose(tool_cm * 0.01, base.sim.arms["psm2"].calibration_offset, atol=0.05e-3)
    assert all(np.array_equal(o[-3:], tool_cm) for o in observations)  # measured once, seen all episode
    # The measurement draws after the reset's draws: the episode is the plain one, bit for bit
    # (on a randomised env, so the calibration error is not 0).
    plain = gym.make("AVSI/DilationResidual-v0", randomize=True, **ORACLE)
    p_obs, p_infos, _ = residual_episode(plain, SEED, lambda obs: np.zeros(7, np.float32))
    assert len(p_obs) == len(observations)
    for a, b in zip(p_obs, observations):
        np.testing.assert_array_equal(a, b[:-3])
    for a, b in zip(p_infos, infos):
        np.testing.assert_array_equal(a["total_action"], b["total_action"])
    assert env.get_wrapper_attr("residual_config")()["observe_tool_offset"] is True
    # A saved model with it loads in avsi-eval (which measures at each episode's start) and is
    # refused where nothing can measure the offset (the dVRK runner's context).
    hp = train_residual.load_hyperparams("sac", "AVSI/DilationResidual-v0")
    hp.algo_kwargs.update(buffer_size=100, policy_kwargs="dict(net_arch=[16])")
    path = tmp_path / "tool.zip"
    train_residual.create_model("sac", env, hp, seed=0).save(path)
    path.with_suffix(".json").write_text(json.dumps({"algo": "sac", "residual": env.get_wrapper_attr("residual_config")()}))
    dilation = gym.make("AVSI/Dilation-v0", randomize=True, **ORACLE)
    scripted = run_episode(dilation, make_policy("scripted", dilation, "dilation_screw"), seed=SEED)
    policy = make_policy(str(path), dilation, "dilation_screw")
    assert run_episode(dilation, policy, seed=SEED) == scripted
    np.testing.assert_array_equal(policy.measured[0], tool_cm * 0.01)
    assert policy.privileged_sensors == ("tool_offset",)
    from avsi_gym.dvrk.runner import trial_context

    with pytest.raises(PolicyLoadError, match=r"tool\.zip.*tool offset.*it has no sensor tool_offset.*camera tool tracker"):
        load_policy(path, trial_context(0.008, 0.04, active_arms=("psm1",)))  # a dVRK run without the tracker
    path.with_suffix(".json").write_text(json.dumps({"algo": "sac", "residual": plain.get_wrapper_attr("residual_config")()}))
    with pytest.raises(PolicyLoadError, match=r"tool\.zip.*observation space"):
        load_policy(path, dilation)
    for e in (env, plain, dilation):
        e.close()


def test_accumulating_model_loads_replays_its_path_offsets_and_is_refused_with_wrong_metadata(tmp_path):
    alpha = np.zeros(7, np.float32)
    alpha[2] = 0.2
    kwargs = {"alpha": alpha, "compact_action": True, "accumulate": True, **ORACLE}
    residual = gym.make("AVSI/DilationResidual-v0", **kwargs)
    hp = train_residual.load_hyperparams("sac", "AVSI/DilationResidual-v0")
    hp.algo_kwargs.update(buffer_size=100, policy_kwargs="dict(net_arch=[16])")
    model = train_residual.create_model("sac", residual, hp, seed=0)
    path = tmp_path / "offset.zip"
    model.save(path)
    meta = {"algo": "sac", "residual": residual.get_wrapper_attr("residual_config")()}
    path.with_suffix(".json").write_text(json.dumps(meta))
    env = gym.make("AVSI/Dilation-v0", **ORACLE)
    scripted = run_episode(env, make_policy("scripted", env, "dilation_screw"), seed=SEED)
    assert run_episode(env, make_policy(str(path), env, "dilation_screw"), seed=SEED) == scripted
    # A model that pushes z up: the loaded policy builds the same path offset as the wrapper.
    with torch.no_grad():
        model.actor.mu.bias.fill_(1.0)
    model.save(path)
    steps = 20
    obs, _ = residual.reset(seed=SEED)
    policy = load_policy(path, env)
    plain, _ = env.reset(seed=SEED)
    for k in range(steps):
        obs, *_, info = residual.step(model.predict(obs, deterministic=True)[0])
        action, _ = policy.predict(plain, episode_start=[k == 0])
        np.testing.assert_array_equal(action, info["total_action"])
        plain, *_ = env.step(action)
    np.testing.assert_allclose(policy.path.flat()[0, 2], steps * np.tanh(1.0) * 0.2 * 1e-3, rtol=1e-5)
    policy.reset()
    assert policy.path.flat().size == 0  # a reset policy starts its next episode on the scripted path
    path.with_suffix(".json").write_text(json.dumps({**meta, "residual": {**meta["residual"], "accumulate": False}}))
    with pytest.raises(PolicyLoadError, match=r"offset\.zip.*observation space"):
        load_policy(path, env)


def test_a_deadband_makes_small_residuals_exactly_the_baseline_and_travels_with_the_model(tmp_path, baseline):
    """Residual entries under the deadband are 0 in the wrapper and in a loaded model (its
    metadata carries the deadband); larger ones pass unchanged; a bad deadband is refused."""
    residual = gym.make("AVSI/DilationResidual-v0", deadband=0.05, **ORACLE)
    small = np.array([0.04, -0.049, 0.0, 0.03, -0.01, 0.02, 0.0], np.float32)
    assert_same_episode(baseline, residual_episode(residual, SEED, lambda obs: small))
    _, info = residual.reset(seed=SEED)
    mixed = np.array([0.04, -0.5, 0.05, 2.0, 0.0, 0.0, 0.0], np.float32)
    _, _, _, _, info = residual.step(mixed)
    np.testing.assert_array_equal(info["residual_action"], np.float32([0.0, -0.5, 0.05, 1.0, 0.0, 0.0, 0.0]))
    hp = train_residual.load_hyperparams("sac", "AVSI/DilationResidual-v0")
    hp.algo_kwargs.update(buffer_size=100, policy_kwargs="dict(net_arch=[16])")
    model = train_residual.create_model("sac", residual, hp, seed=0)
    with torch.no_grad():
        model.actor.mu.bias.fill_(float(np.arctanh(0.03)))  # a steady stray output of 0.03, as a clone's
    path = tmp_path / "stray.zip"
    model.save(path)
    meta = {"algo": "sac", "residual": residual.get_wrapper_attr("residual_config")()}
    assert meta["residual"]["deadband"] == 0.05
    path.with_suffix(".json").write_text(json.dumps(meta))
    env = gym.make("AVSI/Dilation-v0", **ORACLE)
    scripted = run_episode(env, make_policy("scripted", env, "dilation_screw"), seed=SEED)
    assert run_episode(env, make_policy(str(path), env, "dilation_screw"), seed=SEED) == scripted
    # Without the deadband the same stray output moves the arm: the test can fail.
    path.with_suffix(".json").write_text(json.dumps({**meta, "residual": {**meta["residual"], "deadband": 0.0}}))
    assert run_episode(env, make_policy(str(path), env, "dilation_screw"), seed=SEED) != scripted
    for bad in (-0.1, 1.0, float("nan")):
        with pytest.raises(ValueError, match="deadband"):
            gym.make("AVSI/DilationResidual-v0", deadband=bad, **ORACLE)
    path.with_suffix(".json").write_text(json.dumps({**meta, "residual": {**meta["residual"], "deadband": 2}}))
    with pytest.raises(PolicyLoadError, match=r"stray\.zip.*deadband"):
        load_policy(path, env)


def test_act_in_leaves_other_experiments_to_the_scripted_controller(tmp_path, baseline):
    """With act_in, a residual acts only in the Table I experiments named: in the wrapper and in a
    loaded model (its metadata carries act_in), a full push in any other experiment is exactly the
    scripted episode; in a named one it moves the arm. Unknown names are refused."""
    push = lambda obs: np.ones(7, np.float32)  # noqa: E731
    only = experiment_config("dilation_only")  # the dilation stage is the same with the screw or without
    gated = gym.make("AVSI/DilationResidual-v0", scripted_config=only, act_in=["dilation_screw"], **ORACLE)
    episode = residual_episode(gated, SEED, push)
    assert_same_episode(baseline, episode)
    assert not any(info["residual_action"].any() for info in episode[1])
    acting = gym.make("AVSI/DilationResidual-v0", scripted_config=only, act_in=["dilation_only"], **ORACLE)
    assert residual_episode(acting, SEED, push)[1][-1]["total_action"].tolist() != baseline[2][-1].tolist()
    hp = train_residual.load_hyperparams("sac", "AVSI/DilationResidual-v0")
    hp.algo_kwargs.update(buffer_size=100, policy_kwargs="dict(net_arch=[16])")
    model = train_residual.create_model("sac", gated, hp, seed=0)
    with torch.no_grad():
        model.actor.mu.bias.fill_(1.0)
    path = tmp_path / "gated.zip"
    model.save(path)
    meta = {"algo": "sac", "residual": gated.get_wrapper_attr("residual_config")()}
    assert meta["residual"]["act_in"] == ["dilation_screw"]
    path.with_suffix(".json").write_text(json.dumps(meta))
    env = gym.make("AVSI/Dilation-v0", **ORACLE)
    scripted = run_episode(env, make_policy("scripted", env, "dilation_only"), seed=SEED)
    assert run_episode(env, make_policy(str(path), env, "dilation_only"), seed=SEED) == scripted
    assert run_episode(env, make_policy(str(path), env, "dilation_screw"), seed=SEED) != scripted
    with pytest.raises(ValueError, match="act_in must name Table I experiments"):
        gym.make("AVSI/DilationResidual-v0", act_in=["dilation"], **ORACLE)
    path.with_suffix(".json").write_text(json.dumps({**meta, "residual": {**meta["residual"], "act_in": []}}))
    with pytest.raises(PolicyLoadError, match=r"gated\.zip.*act_in"):
        load_policy(path, env)
    for e in (gated, acting, env):
        e.close()


def test_bad_model_files_give_clear_errors(tmp_path, zero_model):
    env = gym.make("AVSI/Dilation-v0", **ORACLE)
    with pytest.raises(FileNotFoundError, match="missing.zip"):
        load_policy(tmp_path / "missing.zip", env)
    truncated = tmp_path / "truncated.zip"
    truncated.write_bytes(zero_model.read_bytes()[:2000])
    with pytest.raises(PolicyLoadError, match=r"truncated\.zip.*(truncated|corrupt)"):
        load_policy(truncated, env)
    text = tmp_path / "notes.zip"
    text.write_text("not a model")
    with pytest.raises(PolicyLoadError, match="notes.zip"):
        load_policy(text, env)
    # A model of the plain env (38 observations), not of a residual env.
    from stable_baselines3 import SAC

    plain = tmp_path / "plain.zip"
    SAC("MlpPolicy", env, buffer_size=100, policy_kwargs={"net_arch": [8]}).save(plain)
    with pytest.raises(PolicyLoadError, match=r"plain\.zip.*observation space"):
        load_policy(plain, env)
    # A 14-wide (two-arm) residual cannot drive the 7-wide Dilation env.
    wide = tmp_path / "wide.zip"
    residual = gym.make("AVSI/ShuntInsertionResidual-v0", **ORACLE)
    SAC("MlpPolicy", residual, buffer_size=100, policy_kwargs={"net_arch": [8]}).save(wide)
    with pytest.raises(PolicyLoadError, match=r"wide\.zip.*14 action dimensions"):
        load_policy(wide, env)


@pytest.mark.parametrize("algo", train_residual.ALGOS)
def test_hyperparameter_files_build_models_for_every_residual_id(algo):
    env = gym.make("AVSI/DilationResidual-v0", **ORACLE)
    for env_id in avsi_gym.RESIDUAL_ENV_IDS:
        hp = train_residual.load_hyperparams(algo, env_id)
        assert hp.env_kwargs.get("randomize") is True and hp.avsi["eval_episodes"] > 0
        if "buffer_size" in hp.algo_kwargs:
            hp.algo_kwargs["buffer_size"] = 100  # the shipped 200k would allocate for nothing here
        train_residual.create_model(algo, env, hp, seed=0)


@pytest.mark.parametrize("name", sorted(SHIPPED_MODELS))
def test_each_shipped_models_recipe_builds_its_env_and_model_and_its_metadata_says_so(name):
    """train/hyperparams/<name>.yml is how the shipped model was made: its metadata records that
    file, the same env and options (the residual block is the recipe's spec) and the checkpoint."""
    path = recipe(name)
    env_id = next(key for key in yaml.safe_load(path.read_text()) if key.startswith("AVSI/"))
    hp = train_residual.load_hyperparams("sac", env_id, path)
    meta = json.loads(SHIPPED_MODELS[name].with_suffix(".json").read_text())
    assert meta["env_id"] == env_id and meta["recipe"].startswith(f"train/hyperparams/{name}.yml:")
    # scripted_config: older metadata leave it out (the legacy frame); the specs below compare it.
    assert ({k: v for k, v in hp.env_kwargs.items() if k != "scripted_config"}
            == {k: v for k, v in meta["env_kwargs"].items() if k != "scripted_config"})  # fmt: skip
    assert ResidualSpec.from_recipe(env_id, hp.env_kwargs) == ResidualSpec.from_json(meta)
    assert meta["timesteps"] == hp.avsi["checkpoint_freq"] and len(meta["seeds"]) == hp.avsi["eval_episodes"]
    assert f"model_{meta['timesteps']}_steps.zip" in meta["recipe"]
    env = gym.make(env_id, **hp.env_kwargs)
    assert env.unwrapped.grid_fraction == hp.env_kwargs.get("grid_fraction", 0.0)
    hp.algo_kwargs["buffer_size"] = 100
    model = train_residual.create_model("sac", env, hp, seed=0)
    obs = np.stack([env.observation_space.sample() for _ in range(4)])
    assert not model.predict(obs, deterministic=True)[0].any()  # a fresh model is the baseline, with gSDE too


@pytest.mark.parametrize("name", sorted(SHIPPED_MODELS))
def test_the_shipped_residuals_load_with_their_training_metadata(name):
    env = gym.make("AVSI/ShuntInsertion-v0", **ORACLE)
    policy = load_policy(name, env)
    spec = policy.spec
    assert SHIPPED_MODELS[name] == SHIPPED_MODELS[name].with_name(f"{name}.zip") and SHIPPED_MODELS[name].is_file()
    assert spec.scripted_config.frame == "rim" and spec.accumulate and spec.deadband == 0.5
    assert policy.path is not None and {"forces", "plan"} <= set(spec.observe)
    if name == "residual":  # both arms' translation, on their paths, from the start, seeing both measured errors
        assert spec.task == "full"
        np.testing.assert_array_equal(spec.alpha_array, np.float32(([0.15] * 3 + [0.0] * 4) * 2))
        assert set(policy.step.sensors) == {"forces", "tool_offset", "jaw_offset"}
        assert policy.acting and not load_policy(name, env, experiment_config("no_dilation")).acting
        assert not load_policy(name, env, experiment_config("dilation_only")).acting
    else:  # residual_v3: PSM1's pull axis, on its path, seeing the grip forces and the plan
        assert spec.task == "insertion" and spec.act_in is None and spec.ablation_fraction == 0.6
        np.testing.assert_array_equal(spec.alpha_array, np.float32([0.15] + [0.0] * 13))
        assert set(policy.step.sensors) == {"forces"}
    obs, _ = env.reset(seed=SEED)
    action, _ = policy.predict(obs, episode_start=[True])
    assert action.shape == (14,) and np.all(np.abs(action) <= 1)
    env.close()


def test_jaw_offset_observing_residual_sees_psm1s_measured_error_after_psm2s_and_loads(tmp_path):
    env = gym.make("AVSI/DilationResidual-v0", observe_tool_offset=True, observe_jaw_offset=True, randomize=True, **ORACLE)
    assert env.observation_space.shape == (OBS_DIM + 7 + 6,)
    observations, infos, _ = residual_episode(env, SEED, lambda obs: np.zeros(7, np.float32))
    base = env.unwrapped
    base.reset(seed=SEED)  # the wrapper measured right after this reset, PSM2 then PSM1: so does this
    tool_cm, jaw_cm = base.measure_tool_offset().offset / 0.01, base.measure_jaw_offset().offset / 0.01
    np.testing.assert_array_equal(observations[0][-6:], np.concatenate([tool_cm, jaw_cm]))
    np.testing.assert_allclose(jaw_cm * 0.01, base.sim.arms["psm1"].calibration_offset, atol=0.1e-3)
    assert all(np.array_equal(o[-6:], observations[0][-6:]) for o in observations)
    plain = gym.make("AVSI/DilationResidual-v0", randomize=True, **ORACLE)
    p_obs, p_infos, _ = residual_episode(plain, SEED, lambda obs: np.zeros(7, np.float32))
    for a, b in zip(p_infos, infos, strict=True):  # zero residual: the plain episode
        np.testing.assert_array_equal(a["total_action"], b["total_action"])
    config = env.get_wrapper_attr("residual_config")()
    assert config["observe_jaw_offset"] is True
    hp = train_residual.load_hyperparams("sac", "AVSI/DilationResidual-v0")
    hp.algo_kwargs.update(buffer_size=100, policy_kwargs="dict(net_arch=[16])")
    path = tmp_path / "jaw.zip"
    train_residual.create_model("sac", env, hp, seed=0).save(path)
    path.with_suffix(".json").write_text(json.dumps({"algo": "sac", "residual": config}))
    dilation = gym.make("AVSI/Dilation-v0", randomize=True, **ORACLE)
    policy = make_policy(str(path), dilation, "dilation_screw")
    run_episode(dilation, policy, seed=SEED)
    np.testing.assert_array_equal(policy.measured[0], np.concatenate([tool_cm, jaw_cm]) * 0.01)
    from avsi_gym.dvrk.runner import trial_context

    # One refusal names everything the model needs and the context lacks: both measured offsets.
    with pytest.raises(PolicyLoadError, match=r"jaw\.zip.*PSM2's measured tool offset and PSM1's measured jaw offset.*"
                                              r"it has no sensor tool_offset or jaw_offset"):
        load_policy(path, trial_context(0.008, 0.04, active_arms=("psm1",)))
    path.with_suffix(".json").write_text(json.dumps({"algo": "sac", "residual": {**config, "observe_jaw_offset": False}}))
    with pytest.raises(PolicyLoadError, match=r"jaw\.zip.*observation space"):
        load_policy(path, dilation)
    for e in (env, plain, dilation):
        e.close()


def test_a_residual_sees_the_tool_offset_a_noisy_tracker_implies_not_its_raw_measurement():
    """With a tracker's error (the env's tool_tracker_error_mm) the wrapper shows the residual
    the measurement's best estimate (shrunk toward 0), the correction a noisy measurement warrants."""
    env = gym.make("AVSI/DilationResidual-v0", observe_tool_offset=True, randomize=True,
                   tool_tracker_error_mm=0.5, **ORACLE)  # fmt: skip
    obs, _ = env.reset(seed=SEED)
    base = env.unwrapped
    base.reset(seed=SEED)  # the wrapper measured right after this reset: so does this
    estimate = base.measure_tool_offset()
    np.testing.assert_array_equal(obs[-3:], estimate.best_estimate / 0.01)
    assert np.abs(estimate.best_estimate).sum() < np.abs(estimate.offset).sum()
    env.close()
