"""The camera tool tracker on a dVRK (``avsi_gym.dvrk.tool_tracking``): the crops cut from the
run's one frame are the envs' crops, the tracker finds both arms' calibration errors and the
shunt from it, and a dVRK run's context provides what it measures as non-privileged sensors.
Real renders, the shipped tool network, no mocks."""

from __future__ import annotations

import json
import time

import gymnasium as gym
import mujoco
import numpy as np
import pytest

import avsi_gym  # noqa: F401  (registers the env ids)
from avsi_gym.camera import camera_extrinsics, camera_intrinsics
from avsi_gym.dvrk.arm import ENABLED, Arm, ArmState
from avsi_gym.dvrk.camera import Camera, CameraFrame
from avsi_gym.dvrk.config import parse_config
from avsi_gym.dvrk.observation import ARMS
from avsi_gym.dvrk.runner import GripForceGauge, RunLog, Runner, trial_context, trial_scene
from avsi_gym.dvrk.sim_server import SimDvrk
from avsi_gym.dvrk.tool_tracking import DvrkToolTracker, believed_data
from avsi_gym.perception.frames import RGBDFrame, rotate_view
from avsi_gym.perception.pipeline import RimPerception
from avsi_gym.perception.render import PAINTED_RIM_THICKNESS
from avsi_gym.perception.segmenter import load_segmenter
from avsi_gym.perception.tool import JAW_CAMERA, TOOL_CAMERA
from avsi_gym.scene.builder import WORKSPACE_CAMERA, workspace_camera
from policies.loading import load_policy

SEED = 1000  # a held-out seed of the tool network (avsi-eval tracker's first)


@pytest.fixture(scope="module")
def scene():
    """A 14 mm episode with both arms' calibration errors and a hand-off's placement of the shunt."""
    env = gym.make("AVSI/ShuntInsertion-v0", shunt_od_mm=14, perception="oracle", shunt_grasp="handoff")
    env.reset(seed=SEED)
    yield env.unwrapped
    env.close()


def _render(renderer: mujoco.Renderer, data: mujoco.MjData, camera: str) -> tuple[np.ndarray, np.ndarray]:
    renderer.update_scene(data, camera=camera)
    rgb = renderer.render().copy()
    renderer.enable_depth_rendering()
    depth = renderer.render().astype(np.float32)
    renderer.disable_depth_rendering()
    return rgb, depth


def test_a_view_turned_about_the_optical_centre_is_the_render_of_that_camera(scene):
    """rotate_view of the workspace camera's render into tool_cam against tool_cam's own render:
    the same rays, so the same colours and depths up to resampling."""
    sim = scene.sim
    _, w, h = workspace_camera(scene.scene)
    with mujoco.Renderer(sim.model, h, w) as wide, mujoco.Renderer(sim.model, 256, 256) as crop:
        rgb, depth = _render(wide, sim.data, WORKSPACE_CAMERA)
        frame = RGBDFrame(rgb, depth, camera_intrinsics(sim.model, WORKSPACE_CAMERA, w, h), camera_extrinsics(sim.data, WORKSPACE_CAMERA))
        K = camera_intrinsics(sim.model, TOOL_CAMERA, 256, 256)
        T = camera_extrinsics(sim.data, TOOL_CAMERA)
        view = rotate_view(frame, K, T[:3, :3], 256, 256)
        rgb_direct, depth_direct = _render(crop, sim.data, TOOL_CAMERA)
    np.testing.assert_allclose(view.T_world_cam, T, atol=1e-9)  # the same camera centre and axes
    both = (view.depth > 0) & (depth_direct > 0)
    assert both.mean() > 0.99  # the workspace frame holds the whole crop
    error = np.abs(view.depth - depth_direct)[both]
    assert np.median(error) < 1e-4 and np.percentile(error, 90) < 5e-4  # m: nearest-neighbour depth on slanted surfaces
    assert np.mean(np.abs(view.rgb.astype(float) - rgb_direct)) < 6.0  # of 255: bilinear resampling only


def test_rotate_view_keeps_a_frame_it_does_not_turn_and_refuses_a_bad_rotation():
    rng = np.random.default_rng(0)
    K = np.array([[300.0, 0.0, 63.5], [0.0, 300.0, 47.5], [0.0, 0.0, 1.0]])
    frame = RGBDFrame(rng.integers(0, 255, (96, 128, 3), dtype=np.uint8), rng.uniform(0.4, 0.6, (96, 128)).astype(np.float32),
                      K, np.eye(4))  # fmt: skip
    same = rotate_view(frame, K, np.eye(3), 128, 96)
    np.testing.assert_array_equal(same.rgb, frame.rgb)
    np.testing.assert_allclose(same.depth, frame.depth, rtol=1e-6)
    with pytest.raises(ValueError, match="det -1"):
        rotate_view(frame, K, np.diag([1.0, 1.0, -1.0]), 128, 96)
    with pytest.raises(ValueError, match="positive size"):
        rotate_view(frame, K, np.eye(3), 0, 96)


def test_the_believed_scene_puts_each_tool_where_its_arm_reports_it(scene):
    sim = scene.sim
    T_world_tip = {n: sim.tip_pose(n) for n in ARMS}
    jaws = {n: sim.jaw_angle(n) for n in ARMS}
    tracker = DvrkToolTracker(scene.scene)
    believed = believed_data(tracker._model(), T_world_tip, jaws)
    model = tracker._model().model
    for n in ARMS:
        site = model.site(f"{n}_tip").id
        np.testing.assert_allclose(believed.site_xpos[site], T_world_tip[n][:3, 3], atol=1e-9)
        np.testing.assert_allclose(believed.site_xmat[site].reshape(3, 3), T_world_tip[n][:3, :3], atol=1e-9)


def test_the_tracker_finds_both_calibration_errors_and_the_shunt_in_the_run_frame(scene):
    """From the frame avsi-dvrk sim-server serves and the arms' measured poses, as a dVRK run has
    them: each arm's error (the envs' tracker: 0.2-0.35 mm median, 0.5-0.8 mm 90th percentile),
    the shunt's placement near the hand-off's."""
    sim = scene.sim
    frame = scene.workspace_frame(np.random.default_rng(3))
    tracker = DvrkToolTracker(scene.scene)
    with pytest.raises(RuntimeError, match="measured nothing yet"):
        tracker.sensors[0].read()
    tracked = tracker.measure(frame, {n: sim.tip_pose(n) for n in ARMS}, {n: sim.jaw_angle(n) for n in ARMS})
    assert tracker.failure is None and tracked.psm1.found and tracked.psm2.found and tracked.shunt_grasp.found
    for estimate, arm in ((tracked.psm1, "psm1"), (tracked.psm2, "psm2")):
        truth = sim.arms[arm].calibration_offset
        error = np.abs(estimate.offset - truth)
        # Across the shaft (world x, y) the crop measures well; along it (z) only the wrist does, which
        # the shunt hides on PSM2 (the envs' tracker: 0.55 mm there on this seed, the tracker's known limit).
        assert error[:2].max() < 0.2e-3 and error[2] < 1.0e-3, (arm, error)
    true_grasp, grasp = scene._true_shunt_grasp, tracked.shunt_grasp.grasp
    assert abs(grasp.tilt_rad - true_grasp.tilt_rad) < np.deg2rad(4.0) and abs(grasp.along_m - true_grasp.along_m) < 1.5e-3
    record = tracker.record()
    assert record["psm1_found"] and json.dumps(record, default=list)  # the run's log takes it
    reads = {s.name: s.read() for s in tracker.sensors}
    assert reads["tool_offset"] is tracked.psm2 and reads["shunt_grasp"] is tracked.shunt_grasp


def test_a_frame_that_misses_the_tools_is_not_tracked_and_says_why(scene):
    sim = scene.sim
    frame = scene.workspace_frame(np.random.default_rng(3))
    away = frame.T_world_cam.copy()
    away[:3, :3] = away[:3, :3] @ np.array([[1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, -1.0]])  # looking away
    tracker = DvrkToolTracker(scene.scene)
    tracked = tracker.measure(RGBDFrame(frame.rgb, frame.depth, frame.K, away), {n: sim.tip_pose(n) for n in ARMS},
                              {n: sim.jaw_angle(n) for n in ARMS})  # fmt: skip
    assert not (tracked.psm1.found or tracked.psm2.found or tracked.shunt_grasp.found)
    assert tracker.failure is not None and np.all(tracked.psm2.offset == 0.0)


def test_a_dvrk_context_with_the_tracker_gives_its_sensors_unprivileged_and_runs_the_tracked_policies():
    tracker = DvrkToolTracker(trial_scene(0.014))
    context = trial_context(0.014, 0.04, grip_forces=GripForceGauge(), tool_tracker=tracker)
    assert context.sensors.names == ("grip_forces", "tool_offset", "jaw_offset", "shunt_grasp")
    assert context.sensors.privileged == () and not context.allows_privileged
    assert load_policy("residual", context).privileged_sensors == ()
    assert load_policy("scripted-tracked", context).shunt_grasp is context.sensors["shunt_grasp"]
    with pytest.raises(ValueError, match="another scene"):
        trial_context(0.008, 0.04, tool_tracker=tracker)


class StillArm(Arm):
    """An enabled, homed arm standing at a pose; records what reaches it."""

    def __init__(self, name: str, T_base_tip: np.ndarray, jaw: float) -> None:
        self.name, self.T, self.jaw, self.commands = name, T_base_tip, jaw, []

    def state(self) -> ArmState:
        now = time.monotonic()
        return ArmState(self.T.copy(), self.jaw, now, now, True, True, False, ENABLED, force_base=np.zeros(3))

    def move_cp(self, T):
        self.commands.append("move_cp")

    servo_cp = move_cp

    def move_jaw(self, a):
        self.commands.append("jaw")

    servo_jaw = move_jaw

    def enable(self, timeout_s=5.0):
        pass

    def home(self, timeout_s=30.0):
        pass

    def hold(self):
        pass


class StillCamera(Camera):
    def __init__(self, frame: CameraFrame) -> None:
        self.frame = frame

    def capture(self) -> CameraFrame:
        return self.frame


def test_a_dry_run_tracks_the_tools_in_its_frame_and_the_residual_reads_them(tmp_path):
    """The runner measures once, from the frame it found the rim in, logs it, and the shipped
    residual's observation carries what it measured (the sim-server's scene, no ROS)."""
    server = SimDvrk(14.0, 0.0, seed=2)
    try:
        rgbd = server.base.workspace_frame(np.random.default_rng(5))
        snapshot = server._read_state()
        doc = server.config(None)
        doc["task"]["time_limit_s"] = 0.2
        config = parse_config(doc)
        tracker = DvrkToolTracker(trial_scene(config.shunt_od_m))
        context = trial_context(config.shunt_od_m, 1.0 / config.rate_hz, grip_forces=GripForceGauge(), tool_tracker=tracker)
        policy = load_policy("residual", context)
        arms = {n: StillArm(n, snapshot[n][0], snapshot[n][2]) for n in ARMS}
        perception = RimPerception(load_segmenter("unet"), rim_thickness=PAINTED_RIM_THICKNESS)
        runner = Runner(config, arms, StillCamera(CameraFrame(rgbd.rgb, rgbd.depth, rgbd.K, 0.0)), perception, policy, context,
                        RunLog(tmp_path / "run", None), dry_run=True)  # fmt: skip
        summary = runner.run()
        truth = {n: server.base.sim.arms[n].calibration_offset for n in ARMS}
    finally:
        server.env.close()
    assert summary["status"] == "time_limit" and summary["estimate"]["found"]
    tracked = summary["tool_tracking"]
    assert tracked["psm1_found"] and tracked["psm2_found"] and tracked["shunt_found"] and tracked["failure"] is None
    for arm in ARMS:
        assert np.abs(np.asarray(tracked[f"{arm}_offset"]) - truth[arm]).max() < 1.0e-3, arm
    events = [json.loads(line) for line in (tmp_path / "run" / "log.jsonl").read_text().splitlines()]
    assert [e["event"] for e in events].count("tool_tracking") == 1
    np.testing.assert_allclose(policy.measured[0][:3], tracked["psm2_offset"])  # what the residual observed
    np.testing.assert_allclose(policy.measured[0][3:6], tracked["psm1_offset"])
