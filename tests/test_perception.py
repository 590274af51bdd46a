"""The perception data generator (LUV labels), the assembled pipeline, and its wiring into the envs."""

from __future__ import annotations

import json
from dataclasses import replace

import gymnasium as gym
import numpy as np
import pytest

import avsi_gym  # noqa: F401
from avsi_gym.envs.observation import ObsView
from avsi_gym.perception.circle import fit_circle_lsq
from avsi_gym.perception.datagen import SAMPLE_FILES, generate_scene, read_sample, write_dataset_json
from avsi_gym.perception.frames import RGBDFrame
from avsi_gym.perception.pipeline import RimPerception
from avsi_gym.perception.render import PAINTED_RIM_THICKNESS, capture, luv_label
from avsi_gym.perception.segmenter import mask_iou
from avsi_gym.scene.spec import DEG, SceneSpec
from eval.perception import circle_errors
from policies.scripted import ScriptedPolicy

LUV_MIN_IOU = 0.85
"""The UV-threshold labels must agree with the simulator's segmentation at least this well."""


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    root = tmp_path_factory.mktemp("data")
    write_dataset_json(root, 4, 0, seed=7)
    assert generate_scene(root, "train", 0, 4, seed=7) == 4
    return root


def test_generator_writes_every_file_in_plain_formats(dataset):
    info = json.loads((dataset / "dataset.json").read_text())
    assert info["width"] == info["height"] == 256 and info["n_train"] == 4
    for i in range(4):
        folder = dataset / "train" / f"{i:06d}"
        assert sorted(p.name for p in folder.iterdir()) == sorted(SAMPLE_FILES)
        s = read_sample(folder)
        assert s["rgb"].shape == s["uv"].shape == (256, 256, 3) and s["rgb"].dtype == np.uint8
        assert s["depth"].dtype == np.float32 and s["depth"].shape == (256, 256)
        valid = s["depth"][s["depth"] > 0]
        assert 0.4 < np.median(valid) < 0.7  # metres, about 0.5 m from the camera
        assert (s["depth"] == 0).any()  # structured light loses edges
        T = np.asarray(s["meta"]["T_world_cam"])
        RGBDFrame(s["rgb"], s["depth"], np.asarray(s["meta"]["K"]), T)  # validates


def test_luv_labels_agree_with_ground_truth(dataset):
    ious = []
    for i in range(4):
        s = read_sample(dataset / "train" / f"{i:06d}")
        assert (s["mask"] == luv_label(s["uv"])).all()
        ious.append(mask_iou(s["mask"], s["gt"]))
    assert np.mean(ious) >= LUV_MIN_IOU, ious
    # ...but not identical: the label noise of the LUV step is real and measured.
    assert any(iou < 0.999 for iou in ious)


def test_resume_regenerates_exactly_the_missing_sample(dataset):
    folder = dataset / "train" / "000002"
    before = {f: (folder / f).read_bytes() for f in ("rgb.png", "mask.png", "depth.npy")}
    for f in folder.iterdir():
        f.unlink()
    folder.rmdir()
    (dataset / "train" / "000002.tmp123").mkdir()  # debris of an interrupted writer
    assert generate_scene(dataset, "train", 0, 4, seed=7) == 1
    assert {f: (folder / f).read_bytes() for f in before} == before
    assert generate_scene(dataset, "train", 0, 4, seed=7) == 0  # nothing left to do


def test_dataset_settings_clash_is_refused(dataset):
    with pytest.raises(ValueError, match="other settings"):
        write_dataset_json(dataset, 4, 0, seed=8)


def test_pipeline_geometry_on_ground_truth_masks():
    """Deprojection + RANSAC + refinement on the exact band, in task conditions, meets the
    issue's median accuracy (the rim is out of round, so single scenes scatter)."""
    env = gym.make("AVSI/ShuntInsertion-v0", perception="oracle", vessel_angle_deg=15)
    errors = []
    for seed in range(4):
        env.reset(seed=seed)
        base = env.unwrapped
        cam = base.scene.camera
        renderer = base._get_renderer("rim_cam", cam.roi_px, cam.roi_px)
        cap = capture(renderer, base.sim.model, base.sim.data, base.sim.rim_points())
        frame = RGBDFrame(cap.rgb, cap.depth, cap.K, cap.T_world_cam)
        result = RimPerception(None, rim_thickness=PAINTED_RIM_THICKNESS).run(frame, base.sim.holder_points(), np.random.default_rng(0), mask=cap.band_gt)
        assert result.estimate.found and result.n_inliers > 500
        truth = fit_circle_lsq(base.sim.rim_points(), toward=cap.T_world_cam[:3, 3])
        errors.append(circle_errors(result.estimate.circle, truth))
    env.close()
    median = {k: float(np.median([e[k] for e in errors])) for k in errors[0]}
    assert median["centre_mm"] < 0.5 and median["normal_deg"] < 3.0 and median["radius_mm"] < 0.3, errors


def test_rim_not_visible_gives_not_found_and_a_D():
    """A camera that looks at the vessel from below the table sees no rim."""
    scene = SceneSpec()
    scene = replace(scene, camera=replace(scene.camera, elevation=-25 * DEG))
    env = gym.make("AVSI/ShuntInsertion-v0", shunt_od_mm=8, scene=scene)
    obs, info = env.reset(seed=0)
    view = ObsView(obs)
    assert float(view.rim_found[0]) == 0.0 and not info["perception"]["rim_found"]
    assert "rim not found" in info["perception"]["reason"]
    assert np.isfinite(obs).all() and env.observation_space.contains(obs)
    policy = ScriptedPolicy.for_env(env)
    for _ in range(200):
        obs, _, terminated, truncated, info = env.step(policy.predict(obs)[0])
        if terminated or truncated:
            break
    assert terminated and info["failure_mode"] == "D" and not info["is_success"]
    env.close()


@pytest.mark.parametrize("mode", ["unet", "unet-gray"])
def test_envs_see_the_rim_through_the_learned_pipeline(mode):
    env = gym.make("AVSI/ShuntInsertion-v0", perception=mode, vessel_angle_deg=30)
    obs, info = env.reset(seed=1)
    base = env.unwrapped
    truth = fit_circle_lsq(base.sim.rim_points(), toward=base.perception_frame().T_world_cam[:3, 3])
    view = ObsView(obs)
    assert info["perception"]["mode"] == mode and float(view.rim_found[0]) == 1.0
    assert np.linalg.norm(view.rim_centre - truth.centre) < 1.5e-3
    assert abs(float(view.rim_radius[0]) - truth.radius) < 1.0e-3
    # Same seed, same perception, bit for bit.
    again, _ = env.reset(seed=1)
    assert np.array_equal(obs, again)
    env.close()


def test_scripted_policy_succeeds_through_the_learned_pipeline():
    env = gym.make("AVSI/ShuntInsertion-v0", shunt_od_mm=8)
    policy = ScriptedPolicy.for_env(env)
    obs, info = env.reset(seed=0)
    assert info["perception"]["mode"] == "unet"
    for _ in range(1000):
        obs, _, terminated, truncated, info = env.step(policy.predict(obs)[0])
        if terminated or truncated:
            break
    assert info["is_success"], info["outcome"]
    env.close()


def test_grasp_plan_is_the_papers():
    """g equidistant from the fixed points on the long arc; z = c_n, x = unit(g - c), y = z x x;
    pre-grasp 5 mm along the normal."""
    from avsi_gym.perception.circle import Circle
    from avsi_gym.perception.grasp import plan_grasp

    rng = np.random.default_rng(0)
    for _ in range(20):
        n = rng.normal(size=3)
        n /= np.linalg.norm(n)
        c = rng.uniform(-0.05, 0.05, size=3)
        circle = Circle(c, n, float(rng.uniform(3e-3, 10e-3)))
        a = rng.normal(size=3)
        a -= (a @ n) * n
        a /= np.linalg.norm(a)
        b = np.cross(n, a)
        theta = rng.uniform(0, 2 * np.pi)
        half = np.deg2rad(60.0)  # fixed points 120 deg apart
        fixed = np.stack([circle.centre + circle.radius * (np.cos(theta + s * half) * a + np.sin(theta + s * half) * b)
                          for s in (-1, 1)])  # fmt: skip
        plan = plan_grasp(circle, fixed)
        g = plan.grasp_point
        assert np.isclose(np.linalg.norm(g - fixed[0]), np.linalg.norm(g - fixed[1]))
        assert np.isclose(np.linalg.norm(g - c), circle.radius) and np.isclose((g - c) @ n, 0.0, atol=1e-12)
        # On the long arc: 120 deg from each fixed point, not 60.
        cos_to_fixed = (g - c) @ (fixed[0] - c) / circle.radius**2
        assert np.isclose(cos_to_fixed, np.cos(np.deg2rad(120.0)))
        R = plan.R_world_grasp
        assert np.allclose(R[:, 2], n) and np.allclose(R[:, 0], (g - c) / circle.radius)
        assert np.allclose(R[:, 1], np.cross(R[:, 2], R[:, 0])) and np.isclose(np.linalg.det(R), 1.0)
        assert np.allclose(plan.pre_grasp_point, g + 5e-3 * n)
