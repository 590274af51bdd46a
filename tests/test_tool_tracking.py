"""Tool tracking (issue 25): clear PVC depth, the shunt's placement, tool data, the tracker, its benchmark."""

from __future__ import annotations

import copy
import json
from pathlib import Path

import cv2
import mujoco
import numpy as np
import pytest

from avsi_gym.envs.tool_tracking import believed_scene
from avsi_gym.perception.clear_plastic import ClearPlasticDepth, clear_plastic_depth
from avsi_gym.perception.datagen import generate_scene, sample_problem, write_dataset_json
from avsi_gym.perception.tool import JAW_CAMERA, TOOL_CAMERA
from avsi_gym.perception.tool_camera import capture_tool_frame
from avsi_gym.perception.tool_classes import CLASSES, PSM1_JAW, SHAFT, SHUNT
from avsi_gym.perception.tool_data import LAYOUT, TOOLS
from avsi_gym.perception.tool_tracker import NearestPoints, ToolFrame, ToolTracker
from avsi_gym.scene.shunt_grasp import ShuntGrasp, body_pose, place_shunt
from eval import tracker as tracker_cli
from eval.trial import Cell, make_env

# ------------------------------------------------------------------ clear PVC depth


def test_clear_plastic_depth_fails_only_on_the_tube_and_as_drawn() -> None:
    rng = np.random.default_rng(0)
    depth = np.full((240, 240), 0.50, dtype=np.float32)
    behind = np.full_like(depth, 0.56)
    tube = np.zeros(depth.shape, dtype=bool)
    tube[:, 120:] = True
    params = ClearPlasticDepth(missing=0.6, see_through=0.5, noise_m=1e-3)
    out = clear_plastic_depth(depth, behind, tube, params, rng)
    assert np.array_equal(out[~tube], depth[~tube])
    on = out[tube]
    missing, through = (on == 0).mean(), np.isclose(on, 0.56).mean()
    assert missing == pytest.approx(0.6, abs=0.08)
    assert through == pytest.approx(0.4 * 0.5, abs=0.06)
    own = on[(on != 0) & ~np.isclose(on, 0.56)]
    assert np.std(own - 0.50) == pytest.approx(1e-3, rel=0.2)


def test_clear_plastic_depth_rejects_mismatched_images() -> None:
    with pytest.raises(ValueError, match="must match"):
        clear_plastic_depth(np.zeros((4, 4)), np.zeros((4, 5)), np.zeros((4, 4), bool),
                            ClearPlasticDepth(0.5, 0.5, 1e-3), np.random.default_rng(0))  # fmt: skip


# ------------------------------------------------------------------ the shunt's placement


def test_a_placement_is_rigid_and_puts_the_shunt_where_it_says() -> None:
    grasp = ShuntGrasp.draw(np.random.default_rng(3))
    assert grasp == ShuntGrasp.draw(np.random.default_rng(3))
    R = grasp.T_tip_shunt[:3, :3]
    assert np.allclose(R @ R.T, np.eye(3)) and np.isclose(np.linalg.det(R), 1.0)
    env = make_env(Cell("dilation_screw", 0, 8), perception="oracle")
    env.reset(seed=0)
    sim = env.unwrapped.sim
    data = copy.copy(sim.data)
    place_shunt(sim.model, data, grasp)
    mujoco.mj_kinematics(sim.model, data)
    expected = body_pose(data, sim.model.body("psm2_tool").id) @ grasp.T_tip_shunt
    assert np.allclose(body_pose(data, sim.model.body("shunt").id), expected, atol=1e-9)
    env.close()


# ------------------------------------------------------------------ the tool data set


def test_tool_data_labels_each_crop_and_regenerates_byte_for_byte(tmp_path: Path) -> None:
    write_dataset_json(tmp_path, 4, 0, 7, TOOLS)
    info = json.loads((tmp_path / "dataset.json").read_text())
    assert info["kind"] == "tools" and info["classes"] == list(CLASSES)
    assert generate_scene(tmp_path, "train", 0, 4, 7, TOOLS) == 4
    seen = {}
    for i in range(4):
        folder = tmp_path / "train" / f"{i:06d}"
        assert sample_problem(folder, 256, {"split": "train", "index": i, "seed": 7}, LAYOUT) is None
        meta = json.loads((folder / "meta.json").read_text())
        labels = cv2.imread(str(folder / "labels.png"), cv2.IMREAD_UNCHANGED)
        depth = np.load(folder / "depth.npy")
        classes = set(np.unique(labels))
        expected = {SHUNT} if meta["camera"] == TOOL_CAMERA else {PSM1_JAW}  # a slid shunt may hide PSM2's jaw
        assert expected | {SHAFT} <= classes, (meta["camera"], classes)
        if meta["camera"] == TOOL_CAMERA:  # clear PVC: the shunt loses far more depth than the metal
            assert (depth[labels == SHUNT] == 0).mean() > (depth[labels == SHAFT] == 0).mean() + 0.2
        seen[i] = (folder / "rgb.png").read_bytes(), (folder / "depth.npy").read_bytes()
    (tmp_path / "train" / "000002" / "depth.npy").unlink()
    assert generate_scene(tmp_path, "train", 0, 4, 7, TOOLS) == 1
    assert (tmp_path / "train" / "000002" / "depth.npy").read_bytes() == seen[2][1]


def test_a_tool_data_set_and_a_rim_data_set_do_not_share_a_folder(tmp_path: Path) -> None:
    write_dataset_json(tmp_path, 4, 0, 0)
    with pytest.raises(ValueError, match="kind"):
        write_dataset_json(tmp_path, 4, 0, 0, TOOLS)


# ------------------------------------------------------------------ the tracker


@pytest.fixture(scope="module")
def tracked() -> list[dict]:
    """Three episodes' tracker results with the renderer's classes (the tracker's upper bound)."""
    results = []
    for seed in (1, 2, 3):
        env = make_env(Cell("dilation_screw", 0, 8 if seed % 2 else 14), perception="oracle")
        env.reset(seed=seed)
        sim = env.unwrapped.sim
        rng = np.random.default_rng(seed)
        grasp = ShuntGrasp.draw(rng)
        actual = copy.copy(sim.data)
        place_shunt(sim.model, actual, grasp)
        mujoco.mj_kinematics(sim.model, actual)
        believed = believed_scene(sim, sim.data)
        renderer, tracker = mujoco.Renderer(sim.model, 256, 256), ToolTracker(sim.model, 256, 256)
        jaw = capture_tool_frame(renderer, sim.model, actual, JAW_CAMERA, rng, env.unwrapped.noise.depth_sigma)
        tool = capture_tool_frame(renderer, sim.model, actual, TOOL_CAMERA, rng, env.unwrapped.noise.depth_sigma)
        psm1 = tracker.psm1(ToolFrame(jaw.labels, jaw.depth, JAW_CAMERA), believed)
        psm2, placement = tracker.psm2(ToolFrame(tool.labels, tool.depth, TOOL_CAMERA), believed)
        empty = tracker.psm2(ToolFrame(np.zeros_like(tool.labels), tool.depth, TOOL_CAMERA), believed)
        results.append({"truth": {a: sim.arms[a].calibration_offset.copy() for a in ("psm1", "psm2")}, "grasp": grasp,
                        "psm1": psm1, "psm2": psm2, "placement": placement, "empty": empty})  # fmt: skip
        tracker.close()
        renderer.close()
        env.close()
    return results


def test_nearest_points_are_the_exact_nearest_at_a_tools_distance_from_the_origin() -> None:
    rng = np.random.default_rng(4)
    centre = np.array([0.3, -0.2, 0.6])  # metres from the origin, points a few millimetres apart
    points, queries = centre + 5e-3 * rng.normal(size=(900, 3)), centre + 5e-3 * rng.normal(size=(250, 3))
    brute = np.argmin(((queries[:, None, :] - points[None, :, :]) ** 2).sum(axis=2), axis=1)
    assert np.array_equal(NearestPoints(points)(queries), brute)


def test_the_tracker_measures_both_arms_calibration_errors(tracked: list[dict]) -> None:
    for r in tracked:
        assert r["psm1"].found and r["psm2"].found
        assert np.linalg.norm(r["psm1"].offset - r["truth"]["psm1"]) < 0.1e-3
        assert np.linalg.norm(r["psm2"].offset - r["truth"]["psm2"]) < 1.0e-3
        # Across PSM2's shaft (world x, y here) the shaft alone pins it down.
        assert np.abs(r["psm2"].offset[:2] - r["truth"]["psm2"][:2]).max() < 0.15e-3


def test_the_tracker_finds_the_shunts_placement(tracked: list[dict]) -> None:
    errors = [abs(r["placement"].grasp.tilt_rad - r["grasp"].tilt_rad) for r in tracked]
    assert all(r["placement"].found for r in tracked)
    assert np.degrees(max(errors)) < 3.0
    # Better than assuming the shunt sits where it was placed: the prior's centre.
    assert np.mean(errors) < np.mean([abs(r["grasp"].tilt_rad) for r in tracked])


def test_a_frame_without_the_tools_is_not_found(tracked: list[dict]) -> None:
    for r in tracked:
        offset, placement = r["empty"]
        assert not offset.found and not placement.found
        assert np.array_equal(offset.offset, np.zeros(3))


# ------------------------------------------------------------------ avsi-eval tracker


def test_the_tracker_benchmark_reports_every_measurement(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert tracker_cli.main(["--episodes", "2", "--labels", "renderer", "--json", "--out", str(tmp_path)]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["episodes"] == 2 and set(summary["times_ms"]) == {JAW_CAMERA, TOOL_CAMERA}
    for key in ("psm1_mm", "psm2_mm", "shunt_axis_deg", "shunt_end_mm", "psm1_mm_today", "psm2_mm_today"):
        assert summary["errors"][key]["found"] == 1.0, key
    # Two episodes: a smoke test of the scores (the accuracy is what the benchmark reports, on 200).
    assert summary["errors"]["psm1_mm"]["p90"] < 0.8 and summary["errors"]["psm2_mm"]["p90"] < 1.5
    assert len((tmp_path / "episodes.jsonl").read_text().splitlines()) == 2
    assert "| PSM2 calibration error (mm) |" in (tmp_path / "summary.md").read_text()


def test_the_tracker_benchmark_names_a_missing_segmenter(capsys: pytest.CaptureFixture[str]) -> None:
    assert tracker_cli.main(["--episodes", "1", "--segmenter", "/nonexistent/tools.pt"]) == 2
    assert "/nonexistent/tools.pt" in capsys.readouterr().err


# ------------------------------------------------------------------ the envs: a hand-off, the tracker's sensors


def _shunt_in_tip_frame(env) -> np.ndarray:
    sim = env.unwrapped.sim
    return np.linalg.inv(body_pose(sim.data, sim.model.body("psm2_tool").id)) @ body_pose(sim.data, sim.model.body("shunt").id)


def test_a_handoff_holds_the_shunt_where_it_was_drawn_and_the_exact_grasp_where_it_was_placed() -> None:
    import gymnasium as gym

    import avsi_gym  # noqa: F401

    placements = []
    for seed in (5, 5, 6):
        env = gym.make("AVSI/ShuntInsertion-v0", perception="oracle", shunt_grasp="handoff")
        env.reset(seed=seed)
        truth = env.unwrapped.measure_shunt_grasp()
        for _ in range(10):  # held through steps that move nothing
            env.step(np.r_[np.zeros(6), -1.0, np.zeros(6), -1.0].astype(np.float32))
        assert np.allclose(_shunt_in_tip_frame(env), truth.grasp.T_tip_shunt, atol=2e-5)
        placements.append(truth.grasp)
        env.close()
    assert placements[0] == placements[1] != placements[2]
    env = gym.make("AVSI/ShuntInsertion-v0", perception="oracle")
    env.reset(seed=5)
    assert env.unwrapped.measure_shunt_grasp().grasp == ShuntGrasp()
    assert np.allclose(_shunt_in_tip_frame(env), np.eye(4), atol=2e-5)
    assert env.unwrapped.policy_context().sensors["shunt_grasp"].privileged
    env.close()


def test_the_tracker_sensors_are_not_privileged_and_the_rest_stay_so() -> None:
    env = make_env(Cell("dilation_screw", 0, 8), perception="oracle", tool_tracking="network")
    public = env.unwrapped.policy_context(privileged=False).sensors
    assert {"tool_offset", "jaw_offset", "shunt_grasp"} <= set(public.names)
    assert "calibration_error" not in public.names and "segmentation" not in public.names
    env.close()


@pytest.mark.parametrize("argument, value", [("shunt_grasp", "loose"), ("tool_tracking", "oracle")])
def test_a_wrong_tool_option_is_named(argument: str, value: str) -> None:
    with pytest.raises(ValueError, match=argument):
        make_env(Cell("dilation_screw", 0, 8), perception="oracle", **{argument: value})


def test_the_scripted_controller_moves_the_tip_so_the_shunt_follows_its_plan() -> None:
    from avsi_gym.perception.tool_tracker import ShuntGraspEstimate
    from policies.scripted import ScriptedPolicy

    env = make_env(Cell("dilation_screw", 30, 14), perception="oracle")
    obs, _ = env.reset(seed=2)
    context = env.unwrapped.policy_context()
    grasp = ShuntGrasp(2e-3, -0.5e-3, np.deg2rad(9.0))
    plain = ScriptedPolicy(None, context.arms, context.scene, context.control_dt)
    corrected = ScriptedPolicy(None, context.arms, context.scene, context.control_dt, lambda: ShuntGraspEstimate(grasp, 0, True))
    waypoints = [[p.psm2 for p in policy.plan(obs).phases if p.psm2 is not None and p.psm2.position is not None]
                 for policy in (plain, corrected)]  # fmt: skip
    assert len(waypoints[0]) == len(waypoints[1]) > 5
    for a, b in zip(*waypoints):
        T_a, T_b = np.eye(4), np.eye(4)
        T_a[:3, :3], T_a[:3, 3] = a.rotation, a.position
        T_b[:3, :3], T_b[:3, 3] = b.rotation, b.position
        assert not np.allclose(T_a, T_b)
        assert np.allclose(T_a, T_b @ grasp.T_tip_shunt, atol=1e-12)  # the shunt where the plain plan had it
    with pytest.raises(ValueError, match="batch"):
        corrected.predict(np.stack([obs, obs]))
    env.close()


def test_the_tracked_controller_needs_the_tracker_and_the_robot_preset_hands_the_shunt_off() -> None:
    from eval.trial import env_options
    from policies.loading import PolicyLoadError, load_policy

    assert env_options("scripted") == {} and env_options("scripted", "robot") == {"shunt_grasp": "handoff"}
    assert env_options("scripted-tracked", "robot") == {"shunt_grasp": "handoff", "tool_tracking": "network"}
    with pytest.raises(ValueError, match="unknown preset 'lab'"):
        env_options("scripted", "lab")
    env = make_env(Cell("dilation_screw", 0, 8), perception="oracle")
    # Without the camera tool tracker the env's shunt_grasp is the simulator's own placement: an oracle, privileged.
    assert load_policy("scripted-tracked", env).privileged_sensors == ("shunt_grasp",)
    with pytest.raises(PolicyLoadError, match="tool_tracking='network'"):
        load_policy("scripted-tracked", env.unwrapped.policy_context(privileged=False))
    env.close()
    env = make_env(Cell("dilation_screw", 0, 8), perception="oracle", tool_tracking="network")
    assert load_policy("scripted-tracked", env).shunt_grasp is not None
    assert load_policy("scripted", env).shunt_grasp is None  # the paper's controller reads no tracker
    env.close()


def test_the_envs_tracker_measures_both_arms_and_the_shunt_once_per_episode_as_seeded() -> None:
    """The shipped tool network, end to end in an env with a hand-off (the robot's conditions)."""
    measured = []
    for _ in range(2):
        env = make_env(Cell("dilation_screw", 0, 14), perception="oracle", shunt_grasp="handoff", tool_tracking="network")
        env.reset(seed=11)
        base = env.unwrapped
        psm1, psm2, grasp = base.measure_jaw_offset(), base.measure_tool_offset(), base.measure_shunt_grasp()
        assert base.measure_tool_offset() is psm2  # measured once per episode
        truth = base._calibration_errors()
        assert psm1.found and psm2.found and grasp.found
        assert np.linalg.norm(psm1.offset - truth["psm1"]) < 0.5e-3
        assert np.linalg.norm(psm2.offset - truth["psm2"]) < 1.5e-3
        assert abs(np.degrees(grasp.grasp.tilt_rad - base._true_shunt_grasp.tilt_rad)) < 4.0
        measured.append((psm1.offset, psm2.offset, grasp.grasp))
        env.close()
    assert np.array_equal(measured[0][0], measured[1][0]) and np.array_equal(measured[0][1], measured[1][1])
    assert measured[0][2] == measured[1][2]


def test_a_residual_on_a_tracked_controller_needs_the_tracker_and_records_it() -> None:
    """``scripted_config.tracked``: the residual's controller corrects by the tracked placement, as
    scripted-tracked does; the spec round-trips it, and a context without the tracker refuses it."""
    from dataclasses import replace

    from policies.residual_spec import ResidualSpec
    from policies.residual_step import MissingSensor, ResidualStep
    from policies.scripted import ScriptedConfig

    spec = ResidualSpec.from_options("full", scripted_config={"frame": "rim", "tracked": True}, observe_tool_offset=True)
    assert spec.scripted_config == ScriptedConfig(frame="rim", tracked=True)
    assert ResidualSpec.from_json(spec.to_json()) == spec
    env = make_env(Cell("dilation_screw", 0, 8), perception="oracle")
    assert ResidualStep(spec, env).privileged_sensors == ("tool_offset", "shunt_grasp")  # the renderer's, the simulator's
    with pytest.raises(MissingSensor, match="its controller is tracked.*tool_tracking='network'"):
        ResidualStep(replace(spec, observe=()), env.unwrapped.policy_context(privileged=False))
    env.close()
    env = make_env(Cell("dilation_screw", 0, 8), perception="oracle", tool_tracking="network")
    step = ResidualStep(spec, env)
    assert step.scripted.shunt_grasp == env.unwrapped.policy_context().sensors["shunt_grasp"]  # the tracker's, not privileged
    assert step.privileged_sensors == ()
    env.close()
