"""PSM2's calibration error as the camera measures it (``avsi_gym.perception.tool``,
``AVSIEnv.measure_tool_offset``): render-and-compare recovers a shift, the simulator's
camera measures the error far below its size, and measuring leaves the episode as it was."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

import avsi_gym  # noqa: F401  (registers the envs)
from avsi_gym.perception.tool import MIN_SHUNT_POINTS, estimate_tool_offset, shrink_toward_prior
from policies.scripted import ScriptedPolicy

ORACLE = {"perception": "oracle", "randomize": True}


def test_render_and_compare_recovers_the_shift_even_when_the_visible_surface_changes():
    rng = np.random.default_rng(0)
    surface = rng.normal(size=(2000, 3)) * 5e-3
    shift = np.array([0.8e-3, -0.4e-3, 1.1e-3])

    def visible(points: np.ndarray, offset: np.ndarray) -> np.ndarray:
        # What a camera sees of a shifted body changes a little with the shift: a slice of
        # points whose depth (z) is behind the shifted body's silhouette goes missing.
        moved = points + offset
        return moved[moved[:, 0] < 8e-3 + 0.3 * offset[0]]

    seen = visible(surface, shift)
    estimate = estimate_tool_offset(seen, lambda offset: visible(surface, offset))
    assert estimate.found and estimate.n_points == len(seen)
    np.testing.assert_allclose(estimate.offset, shift, atol=1e-5)
    one_round = estimate_tool_offset(seen, lambda offset: visible(surface, offset), iterations=1).offset
    assert np.abs(one_round - shift).max() > np.abs(estimate.offset - shift).max()  # the refinement helps
    too_few = estimate_tool_offset(seen[: MIN_SHUNT_POINTS - 1], lambda offset: visible(surface, offset))
    assert not too_few.found and not too_few.offset.any()
    hidden = estimate_tool_offset(seen, lambda offset: surface[:10])  # the model's render shows nothing
    assert not hidden.found and not hidden.offset.any()


@pytest.fixture(scope="module")
def env():
    env = gym.make("AVSI/ShuntInsertion-v0", **ORACLE)
    yield env
    env.close()


def test_the_camera_measures_psm2s_calibration_error_to_a_twentieth_of_a_millimetre(env):
    base = env.unwrapped
    with pytest.raises(RuntimeError, match="reset"):
        gym.make("AVSI/ShuntInsertion-v0", **ORACLE).unwrapped.measure_tool_offset()
    errors, sizes = [], []
    for seed in range(3):
        env.reset(seed=seed)
        estimate = base.measure_tool_offset()
        truth = base.sim.arms["psm2"].calibration_offset  # p_actual - p_believed
        assert estimate.found and estimate.n_points > 10 * MIN_SHUNT_POINTS
        errors.append(estimate.offset - truth), sizes.append(truth)
    assert np.abs(errors).max() < 0.05e-3
    assert np.abs(sizes).max() > 0.5e-3  # errors worth measuring: about 0.6 mm per axis
    # Seeded: the same reset gives the same measurement, bit for bit.
    env.reset(seed=1)
    again = base.measure_tool_offset().offset
    np.testing.assert_array_equal(again, errors[1] + sizes[1])


def test_the_camera_measures_psm1s_calibration_error_by_its_jaw_as_it_was_at_the_start():
    """PSM1's jaw, in the frame the camera took at the start: within 0.1 mm of its error (about
    0.6 mm per axis), the same in Insertion-v0, whose reset has PSM1 grasp and stretch the rim."""
    with pytest.raises(RuntimeError, match="reset"):
        gym.make("AVSI/ShuntInsertion-v0", **ORACLE).unwrapped.measure_jaw_offset()
    full, insertion = (gym.make(env_id, **ORACLE) for env_id in ("AVSI/ShuntInsertion-v0", "AVSI/Insertion-v0"))
    errors = []
    for seed in range(3):
        estimates = []
        for env in (full, insertion):
            env.reset(seed=seed)
            estimates.append(env.unwrapped.measure_jaw_offset())
        truth = full.unwrapped.sim.arms["psm1"].calibration_offset
        assert all(e.found and e.n_points >= MIN_SHUNT_POINTS for e in estimates)
        assert insertion.unwrapped.sim.psm1_holding  # its jaw is in the rim now, and measured as it was
        np.testing.assert_array_equal(estimates[0].offset, estimates[1].offset)
        errors.append(estimates[0].offset - truth)
    assert np.abs(errors).max() < 0.1e-3
    for env in (full, insertion):
        env.close()


def test_without_noise_the_arm_is_where_it_believes_and_the_measurement_is_zero():
    env = gym.make("AVSI/ShuntInsertion-v0", perception="oracle", noise=False)
    env.reset(seed=0)
    estimate = env.unwrapped.measure_tool_offset()
    env.close()
    assert estimate.found
    np.testing.assert_allclose(estimate.offset, 0.0, atol=1e-9)


def test_measuring_leaves_the_episode_as_it_was(env):
    """The measurement renders a copy of the state and draws after every draw of the reset:
    the scripted episode that follows is the same, bit for bit."""
    def rollout(measure: bool) -> list[np.ndarray]:
        obs, _ = env.reset(seed=4)
        if measure:
            env.unwrapped.measure_tool_offset()
            env.unwrapped.measure_jaw_offset()
        policy = ScriptedPolicy.for_env(env)
        observations = [obs]
        for k in range(60):
            action, _ = policy.predict(obs, episode_start=[k == 0])
            obs, *_ = env.step(action)
            observations.append(obs)
        return observations

    for a, b in zip(rollout(False), rollout(True)):
        np.testing.assert_array_equal(a, b)


def test_a_tool_tracker_error_spreads_the_measurement_by_its_size_and_is_refused_when_bad():
    """With tool_tracker_error_mm the measurement errs by about that much per axis, from the
    env's seeded generator; without it (the default) the measurement is the simulator's."""
    noisy = gym.make("AVSI/ShuntInsertion-v0", tool_tracker_error_mm=0.5, **ORACLE)
    base = noisy.unwrapped
    errors = []
    for seed in range(6):
        noisy.reset(seed=seed)
        errors.append(base.measure_tool_offset().offset - base.sim.arms["psm2"].calibration_offset)
    noisy.reset(seed=5)
    estimate = base.measure_tool_offset()
    np.testing.assert_array_equal(estimate.offset - base.sim.arms["psm2"].calibration_offset, errors[-1])
    # What a residual corrects by: the measurement shrunk by what a 0.5 mm error implies for a 0.6 mm one.
    share = base.noise.calibration_sigma**2 / (base.noise.calibration_sigma**2 + 0.5e-3**2)
    np.testing.assert_allclose(estimate.best_estimate, share * estimate.offset, rtol=1e-12)
    noisy.reset(seed=5)
    exact = gym.make("AVSI/ShuntInsertion-v0", **ORACLE)
    exact.reset(seed=5)
    plain = exact.unwrapped.measure_tool_offset()
    assert plain.expected is None and plain.best_estimate is plain.offset  # an exact tracker: the measurement
    exact.close()
    rms = float(np.sqrt(np.mean(np.square(errors))))
    assert 0.25e-3 < rms < 0.8e-3, rms  # 18 draws of sigma 0.5 mm, the tracker's own error 0.02 mm at most
    noisy.close()
    for bad in (-0.1, float("nan"), float("inf")):
        with pytest.raises(ValueError, match="tool_tracker_error_mm"):
            gym.make("AVSI/ShuntInsertion-v0", tool_tracker_error_mm=bad, **ORACLE)


def test_shrinking_a_noisy_measurement_toward_the_prior_leaves_less_error_than_trusting_it():
    rng = np.random.default_rng(0)
    prior, error = 0.6e-3, 0.5e-3
    truth = rng.normal(0.0, prior, (20000, 3))
    measured = truth + rng.normal(0.0, error, truth.shape)
    left_trusted = np.sqrt(np.mean((measured - truth) ** 2))
    left_shrunk = np.sqrt(np.mean((shrink_toward_prior(measured, prior, error) - truth) ** 2))
    expected = prior * error / np.hypot(prior, error)  # the posterior's standard deviation
    assert abs(left_trusted - error) < 0.02 * error
    assert abs(left_shrunk - expected) < 0.02 * expected and left_shrunk < 0.8 * left_trusted
    np.testing.assert_array_equal(shrink_toward_prior(measured, prior, 0.0), measured)  # an exact tracker: trust it
    assert not shrink_toward_prior(measured, 0.0, error).any()  # no calibration error: nothing to correct
    with pytest.raises(ValueError, match="prior_sigma"):
        shrink_toward_prior(measured, -1e-3, error)
