"""The shared base of the AVSI envs: scene sampling, arm actions, stages, outcome.

The three registered envs differ only in which arms the agent drives, where the
episode starts and when it ends; see their modules for the full docstrings.
"""

from __future__ import annotations

import copy
import functools
import math
from collections import deque
from collections.abc import Callable
from dataclasses import asdict, replace
from typing import Any

import gymnasium as gym
import mujoco
import numpy as np
from gymnasium import spaces

from avsi_gym import stages
from avsi_gym.camera import CameraFrames, rebind, render_frames, rgb_sensor_noise
from avsi_gym.envs.observation import build_observation, observation_bounds
from avsi_gym.motion import (
    ARM_ACTION_DIM,
    Phase,
    PhaseSequencer,
    Waypoint,
    action_to_jaw,
    dilation_phases,
    jaw_to_action,
)
from avsi_gym.outcome import INSIDE_THRESHOLD, shunt_enclosure, shunt_rim_points
from avsi_gym.perception.frames import RGBDFrame
from avsi_gym.perception.oracle import OraclePerception, RimEstimate, observe_points
from avsi_gym.perception.render import ROI_CAMERA, capture, depth_edges, painted_rim, structured_light_depth
from avsi_gym.perception.tool_camera import capture_tool_frame
from avsi_gym.perception.tool import (
    JAW_CAMERA,
    TOOL_CAMERA,
    ToolOffsetEstimate,
    estimate_tool_offset,
    jaw_geoms,
    render_tool,
    shrink_toward_prior,
    shunt_geoms,
)
from avsi_gym.envs.tool_tracking import TOOL_TRACKING_MODES, TrackedTools, track_tools
from avsi_gym.perception.tool_tracker import ShuntGraspEstimate
from avsi_gym.policy_context import SIMULATOR_SENSORS, TRACKER_SENSORS, PolicyContext, Sensor, Sensors
from avsi_gym.scene.shunt_grasp import ShuntGrasp
from avsi_gym.scene.builder import WORKSPACE_CAMERA, camera_pose, vessel_frame, workspace_camera
from avsi_gym.scene.spec import (
    DEG,
    MAX_RENDER_HEIGHT,
    MAX_RENDER_WIDTH,
    MM,
    SHUNT_OD_RANGE_MM,
    VESSEL_ANGLE_RANGE_DEG,
    NoiseSpec,
    SceneSpec,
)
from avsi_gym.scene.vessel import RimIrregularity
from avsi_gym.sim import JAW_CLOSED_THRESHOLD, AVSISim, SimUnstable
from avsi_gym.validation import check_action, check_bool, check_choice, check_int, check_real, check_seed

ARMS = ("psm1", "psm2")
CAMERA = "paper_cam"
PERCEPTION_MODES = ("unet", "unet-gray", "oracle")
"""``unet``: the paper's pipeline on the rendered RGBD frame with the shipped RGB
weights; ``unet-gray``: the grayscale twin; ``oracle``: the true rim seen through
the depth noise (no segmentation)."""
SHUNT_GRASP_MODES = ("exact", "handoff")
"""``exact``: the shunt sits in PSM2's jaw exactly where the controller expects it (the paper's
Table I); ``handoff``: placed as a surgeon's hand-off leaves it, drawn per episode
(``avsi_gym.scene.shunt_grasp.ShuntGrasp.draw``)."""
# The paper's Table I conditions: with `grid_fraction`, randomised episodes on its hard edges.
RANDOMIZE_GRID_OD_MM = (8.0, 14.0)
RANDOMIZE_GRID_ANGLE_DEG = (0.0, 15.0, 30.0)
RGB_SENSOR_SIGMA = 2.0
"""Camera sensor noise on perception images, 8-bit levels."""
DILATION_SUCCESS_FRACTION = 0.5
"""A dilation counts (no failure D) when the grasped rim point has moved out by
at least this fraction of the paper's 2/3-diameter pull and was still held
when the shunt was released."""
SETTLE_S = 0.3
"""Simulated seconds the scene settles after reset (holders pre-strain the rim)."""
FINAL_SETTLE_S = 0.5
"""Simulated seconds the scene settles after both arms retract, before the verdict."""
RETRACT_LIFT = 15.0 * MM
EARLY_VERDICT_WINDOW_S = 0.2
"""With ``early_verdict``: how long, simulated seconds, the shunt and the vessel must have stayed
put (:data:`EARLY_VERDICT_REST_M`) before an *enclosed* shunt's verdict is taken without the rest of
the retract and settle (:class:`VerdictWatch`). A shunt at rest inside the vessel that moves again
falls further in: one of 280 traced trials had a loose 8 mm shunt, wedged high in the vessel for
0.25 s, drop 20 mm into the cup, enclosed throughout."""
EARLY_VERDICT_OUTSIDE_WINDOW_S = 1.0
"""As :data:`EARLY_VERDICT_WINDOW_S`, for a shunt *not* enclosed: one resting on or across the rim
could still slip in, so its verdict waits for a second of rest."""
EARLY_VERDICT_REST_M = 0.05 * MM
"""At rest: over the window (:data:`EARLY_VERDICT_WINDOW_S`, :data:`EARLY_VERDICT_OUTSIDE_WINDOW_S`),
no point of the shunt's leading rim (the points the success test judges) was further than this, m,
from where it is now."""
EARLY_VERDICT_VESSEL_REST_M = 1.0 * MM
"""At rest: nor any vessel vertex further than this, m. Looser than the shunt's: in some trials the
free rim keeps vibrating by up to 0.6 mm through the whole settle, around a shape that stays."""
EARLY_VERDICT_WINDING_MARGIN = 0.4
"""At rest, the success test must also be clear: every leading-rim point's winding number at least
0.5 plus this (all well inside), or one at most 0.5 less this (one well outside)."""
EARLY_VERDICT_REACH_MARGIN = 5.0 * MM
"""Out of reach: the highest the shunt's leading rim could ever rise, by its energy now, stays
this far, m, below the lowest point of the closed vessel (:meth:`AVSIEnv._shunt_out_of_reach`)."""
CONTROL_DT_MAX = 0.2
"""Longest ``control_dt``, s (5 Hz): a coarser step would settle the scene after reset in one
step or none (``SETTLE_S``) and ask an arm to move further in one step than the 5 mm its
setpoint may lead the tip (``ArmSpec.max_tracking_error``), so actions would lose their scale."""
CONTROL_DT = 0.04
"""Default ``control_dt``, s (25 Hz). With each env's ``default_time_limit_s`` it gives the ids'
registered ``max_episode_steps`` (``avsi_gym.EPISODE_STEPS``: 250, 625, 750)."""


class AVSIEnv(gym.Env):
    """Base class; use ``gym.make("AVSI/...")`` with one of the registered ids."""

    metadata = {"render_modes": ["rgb_array", "depth_array", "rgbd_tuple"], "render_fps": 25}
    task: str = "full"  # "dilation", "insertion" or "full"
    active_arms: tuple[str, ...] = ARMS
    default_time_limit_s: float = 30.0

    def __init__(
        self,
        shunt_od_mm: float = 14.0,
        vessel_angle_deg: float = 0.0,
        perception: str = "unet",
        randomize: bool = False,
        grid_fraction: float = 0.0,
        noise: bool = True,
        render_mode: str | None = None,
        width: int | None = None,
        height: int | None = None,
        control_dt: float = CONTROL_DT,
        time_limit_s: float | None = None,
        dilate: bool = True,
        scene: SceneSpec | None = None,
        tool_tracker_error_mm: float = 0.0,
        shunt_grasp: str = "exact",
        tool_tracking: str = "renderer",
        early_verdict: bool = True,
    ) -> None:
        # Every argument is checked before anything is built, so a bad one fails here with its
        # name and never turns into a default ("x or default" made 0 mean "the default").
        self.perception_mode = check_choice("perception", perception, PERCEPTION_MODES)
        self.render_mode = check_choice("render_mode", render_mode, self.metadata["render_modes"], allow_none=True)
        self.randomize = check_bool("randomize", randomize)
        self.grid_fraction = _check_grid_fraction(grid_fraction, self.randomize)
        self.dilate = _check_dilate(dilate, self.task)
        self.base_scene = _env_scene(scene, shunt_od_mm, vessel_angle_deg, width, height)
        self.noise = _env_noise(noise, tool_tracker_error_mm)
        self.shunt_grasp_mode = check_choice("shunt_grasp", shunt_grasp, SHUNT_GRASP_MODES)
        self.tool_tracking = check_choice("tool_tracking", tool_tracking, TOOL_TRACKING_MODES)
        if self.tool_tracking == "network" and self.noise.tool_tracker_sigma > 0.0:  # the tracker errs as it errs
            raise ValueError(f"tool_tracker_error_mm={tool_tracker_error_mm!r} adds a modelled error to the renderer's "
                             "measurement; with tool_tracking='network' the tracker's own error is the measurement's")  # fmt: skip
        self.control_dt, self.frame_skip = _check_control_dt(control_dt, self.base_scene.timestep)
        self.early_verdict = _check_early_verdict(early_verdict, self.task)
        self.time_limit_s = _check_time_limit(time_limit_s, self.default_time_limit_s, self.control_dt)
        self._pipeline = None if perception == "oracle" else _rim_pipeline(perception)
        self.perception_info: dict[str, Any] = {}
        self.metadata = {**self.metadata, "render_fps": int(round(1.0 / self.control_dt))}
        n_act = ARM_ACTION_DIM * len(self.active_arms)
        self.action_space = spaces.Box(-1.0, 1.0, shape=(n_act,), dtype=np.float32)
        low, high = observation_bounds()
        self.observation_space = spaces.Box(low, high, dtype=np.float64)
        self.sim: AVSISim | None = None
        self._renderers: dict[str, mujoco.Renderer] = {}
        self._renderer_model: mujoco.MjModel | None = None

    # ------------------------------------------------------------------ reset
    def _sample_scene(self, rng: np.random.Generator) -> SceneSpec:
        spec = self.base_scene
        if not self.randomize:
            return spec
        vessel = spec.vessel
        vessel = replace(
            vessel,
            young=vessel.young * rng.uniform(0.8, 1.25),
            friction=vessel.friction * rng.uniform(0.8, 1.2),
        )
        od_mm, angle_deg = rng.uniform(8.0, 14.0), rng.uniform(0.0, 30.0)
        # Draw nothing more at grid_fraction 0, so those episodes stay what they were.
        if self.grid_fraction > 0.0 and rng.uniform() < self.grid_fraction:
            od_mm, angle_deg = rng.choice(RANDOMIZE_GRID_OD_MM), rng.choice(RANDOMIZE_GRID_ANGLE_DEG)
        shunt = replace(spec.shunt, outer_diameter=float(od_mm) * MM)
        return replace(spec, vessel=vessel, shunt=shunt, vessel_angle=float(angle_deg) * DEG)

    def _sample_errors(self, rng: np.random.Generator) -> dict[str, Any]:
        n = self.noise
        if not n.enabled:
            return {"irregularity": None, "holder_offsets": None, "calibration_offsets": None}
        return {
            "irregularity": RimIrregularity.sample(rng, n.rim_radius_sigma, n.rim_height_sigma),
            "holder_offsets": rng.normal(size=(2, 3)) * n.holder_sigma,
            "calibration_offsets": (rng.normal(size=3) * n.calibration_sigma, rng.normal(size=3) * n.calibration_sigma),
        }

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        if options:  # these envs take no reset options: a key here would be ignored, not applied
            raise ValueError(f"options: the AVSI envs take no reset options, got {options!r}")
        super().reset(seed=check_seed(seed))
        self._warn_if_registered_time_limit_is_shorter()
        rng = self.np_random
        self.scene = self._sample_scene(rng)
        errors = self._sample_errors(rng)
        self.sim = AVSISim(self.scene, **errors)
        # Drawn only when asked for, so the exact grasp's episodes stay what they were.
        self._true_shunt_grasp = ShuntGrasp.draw(rng) if self.shunt_grasp_mode == "handoff" else ShuntGrasp()
        if self.shunt_grasp_mode == "handoff":
            self.sim.hold_shunt_at(self._true_shunt_grasp)
        self._settle(SETTLE_S)
        self._start_data = copy.copy(self.sim.data)  # the scene as the camera sees it at the start (measure_jaw_offset)
        self.estimate: RimEstimate = self._perceive(rng)
        self._tracked_tools: TrackedTools | None = None
        self._tool_rng = np.random.default_rng(int(rng.integers(2**63))) if self.tool_tracking == "network" else None
        self.t_start = self.sim.time
        self.stage = "insertion" if self.task == "insertion" else "dilation"
        self.done = False
        self.outcome: dict[str, Any] = {}
        self.rim_held_at_release: bool | None = None
        self.verdict_rule: str | None = None  # how the retract and settle ended (_retract_and_settle)
        self.sim_unstable = False
        self._jaw_goal = {name: self.sim.arms[name].jaw_set for name in ARMS}
        if self.task == "insertion" and self.dilate:
            self._run_scripted_dilation()
        self._last_obs = self._get_obs()
        return self._last_obs, self._get_info()

    @property
    def time_limit_steps(self) -> int:
        """Steps after which this env's own time limit truncates (``time_limit_s`` over ``control_dt``).

        Exact for episodes whose clock starts at the first step; ``Insertion-v0``'s reset runs the
        scripted dilation on the episode's clock, so it truncates that much sooner (this is its bound).
        The defaults give the ids' registered ``max_episode_steps``. With other arguments, pass
        ``max_episode_steps=env.unwrapped.time_limit_steps`` to ``gym.make`` as well.
        """
        return time_limit_steps(self.time_limit_s, self.control_dt)

    def _warn_if_registered_time_limit_is_shorter(self) -> None:
        """Once: say that gym.make's TimeLimit (the registered steps, unless overridden) may end
        episodes before this env's own, longer limit, without a verdict (``failure_mode`` None)."""
        registered = time_limit_steps(self.default_time_limit_s, CONTROL_DT)
        # A spec means gym.make built us, and so wrapped us in a TimeLimit; a bare class has none.
        if self.spec is None or self.time_limit_steps <= registered or getattr(self, "_time_limit_warned", False):
            return
        self._time_limit_warned = True
        gym.logger.warn(
            f"time_limit_s={self.time_limit_s:g} at control_dt={self.control_dt:g} s is {self.time_limit_steps} steps, but "
            f"gym.make's TimeLimit truncates at the registered {registered} unless told otherwise: pass "
            f"max_episode_steps={self.time_limit_steps} to gym.make too (if you have not), or episodes end early, without a verdict"
        )

    def _perceive(self, rng: np.random.Generator) -> RimEstimate:
        """The rim state estimation of the paper, once at the start of the episode."""
        cam_pos, _ = camera_pose(self.scene)
        if self._pipeline is None:
            self.perception_info = {"mode": "oracle"}
            return OraclePerception(self.noise, cam_pos).estimate(self.sim.rim_points(), self.sim.holder_points(), rng)
        # The holders are fixed: their positions come from the bench calibration,
        # measured once through the same camera (hence the depth noise).
        fixed = observe_points(self.sim.holder_points(), cam_pos, self.noise, rng)
        result = self._pipeline.run(self.perception_frame(rng), fixed, rng)
        self.perception_info = {
            "mode": self.perception_mode,
            "rim_found": result.estimate.found,
            "rim_points": result.n_points,
            "rim_inliers": result.n_inliers,
            "reason": result.reason,
        }
        return result.estimate

    def perception_frame(self, rng: np.random.Generator | None = None) -> RGBDFrame:
        """What the paper's camera sees of the region around the vessel: RGB with
        sensor noise, structured-light depth (metres, 0 = missing), K, T_world_cam.

        The rim carries its painted band (see ``avsi_gym.perception.render``);
        noise is drawn from ``rng`` (default: the env's generator) unless noise is off.
        """
        if self.sim is None:
            raise RuntimeError("call reset() before perception_frame()")
        rng = self.np_random if rng is None else rng
        cam = self.scene.camera
        renderer = self._get_renderer(ROI_CAMERA, cam.roi_px, cam.roi_px)
        cap = capture(renderer, self.sim.model, self.sim.data, self.sim.rim_points(), with_ground_truth=False)
        rgb, depth = cap.rgb, cap.depth
        if self.noise.enabled:
            rgb = rgb_sensor_noise(rgb, rng, RGB_SENSOR_SIGMA)
            depth = structured_light_depth(depth, rng, self.noise.depth_sigma)
        return RGBDFrame(rgb, depth, cap.K, cap.T_world_cam)

    def workspace_frame(self, rng: np.random.Generator | None = None) -> RGBDFrame:
        """What the paper's camera sees of the workspace, now: the rim and both tools at their
        starts (``workspace_cam``, :func:`avsi_gym.scene.builder.workspace_camera`: 870x563 px at
        the paper camera's 6.4 px/mm). RGB with sensor noise, structured-light depth with clear
        PVC's failures on the shunt (:mod:`avsi_gym.perception.tool_camera`), the rim painted as in
        :meth:`perception_frame`. ``avsi-dvrk sim-server`` serves it as its camera, so a dVRK run
        perceives the rim and tracks the tools in one frame, as on a robot. Noise from ``rng``
        (default: the env's generator); without noise, the depth's clear-PVC failures stay."""
        if self.sim is None:
            raise RuntimeError("call reset() before workspace_frame()")
        rng = self.np_random if rng is None else rng
        _, width, height = workspace_camera(self.scene)
        renderer = self._get_renderer(WORKSPACE_CAMERA, height, width)
        depth_sigma = self.noise.depth_sigma if self.noise.enabled else 0.0
        paint = painted_rim(self.sim.model, self.sim.rim_points())
        cap = capture_tool_frame(renderer, self.sim.model, self.sim.data, WORKSPACE_CAMERA, rng, depth_sigma, decorate=paint)
        rgb = rgb_sensor_noise(cap.rgb, rng, RGB_SENSOR_SIGMA) if self.noise.enabled else cap.rgb
        return RGBDFrame(rgb, cap.depth, cap.K, cap.T_world_cam)

    def measure_tool_offset(self, rng: np.random.Generator | None = None) -> ToolOffsetEstimate:
        """PSM2's calibration error (``p_actual - p_believed``, world, m) as the camera sees it.

        Renders ``tool_cam`` (the paper's camera, cropped around the shunt at PSM2's start;
        call it while PSM2 holds the shunt there, as after ``reset``) with the depth noise of
        the rim frames, drawn from ``rng`` (default: the env's generator), and compares the
        shunt's points with those of the shunt rendered where PSM2 reports it
        (:func:`avsi_gym.perception.tool.estimate_tool_offset`). With ``tool_tracker_error_mm``
        (and noise on) a real tracker's error is added to it, per axis, from ``rng`` too, and
        ``expected`` is what that measurement says of the error (``shrink_toward_prior`` with
        ``NoiseSpec.calibration_sigma``; a residual corrects by it). Nothing in the physics changes.
        """
        if self.sim is None:
            raise RuntimeError("call reset() before measure_tool_offset()")
        if self.tool_tracking == "network":
            return self._tracked().psm2
        return self._measure_arm_offset("psm2", TOOL_CAMERA, shunt_geoms(self.sim.model), self.sim.data, rng)

    def measure_jaw_offset(self, rng: np.random.Generator | None = None) -> ToolOffsetEstimate:
        """PSM1's calibration error (``p_actual - p_believed``, world, m) as the camera saw it at the start.

        As :meth:`measure_tool_offset`, by PSM1's jaw (fingers and wrist block) in ``jaw_cam``
        (the paper's camera cropped around the jaw at PSM1's start), in the scene as it was at
        the episode's start (after the settle, before any arm moved): a camera frame taken then.
        So it can be called at any time, in ``Insertion-v0`` too, whose reset has PSM1 grasp
        the rim. ``tool_tracker_error_mm`` applies to it as to the shunt's.
        """
        if self.sim is None:
            raise RuntimeError("call reset() before measure_jaw_offset()")
        if self.tool_tracking == "network":
            return self._tracked().psm1
        return self._measure_arm_offset("psm1", JAW_CAMERA, jaw_geoms(self.sim.model), self._start_data, rng)

    def measure_shunt_grasp(self) -> ShuntGraspEstimate:
        """Where the shunt sits in PSM2's jaw (``ShuntGrasp``, PSM2's tip frame): with
        ``tool_tracking="network"`` as the camera tool tracker finds it at the episode's start
        (``avsi_gym.envs.tool_tracking``); with ``"renderer"`` the simulator's own placement
        (privileged: exact, the zero placement unless ``shunt_grasp="handoff"``)."""
        if self.sim is None:
            raise RuntimeError("call reset() before measure_shunt_grasp()")
        if self.tool_tracking == "network":
            return self._tracked().shunt_grasp
        return ShuntGraspEstimate(self._true_shunt_grasp, 0, True)

    def _tracked(self) -> TrackedTools:
        """The camera tool tracker's measurement of this episode's start, made once (on first use)."""
        if self._tracked_tools is None:
            px = self.scene.camera.roi_px
            renderer = self._get_renderer(ROI_CAMERA, px, px)  # the rim frames' renderer: same size, other cameras
            rgb_sigma = RGB_SENSOR_SIGMA if self.noise.enabled else 0.0
            depth_sigma = self.noise.depth_sigma if self.noise.enabled else 0.0
            self._tracked_tools = track_tools(self.sim, self._start_data, renderer, self._tool_rng, depth_sigma, rgb_sigma)
        return self._tracked_tools

    def _measure_arm_offset(self, arm: str, camera: str, geoms: np.ndarray, data: mujoco.MjData,
                            rng: np.random.Generator | None) -> ToolOffsetEstimate:  # fmt: skip
        """Render-and-compare of ``geoms`` (``arm``'s tool) in ``camera``, in the scene ``data``."""
        rng = self.np_random if rng is None else rng
        px = self.scene.camera.roi_px
        renderer = self._get_renderer(ROI_CAMERA, px, px)  # the rim frames' renderer: same size, other camera
        model = self.sim.model
        seen = render_tool(renderer, model, data, camera, geoms)
        depth = structured_light_depth(seen.depth, rng, self.noise.depth_sigma) if self.noise.enabled else seen.depth
        # Where the arm reports the tip, less where it is: the shift that shows the scene as it believes it.
        to_believed = self.sim.tip_pose(arm)[:3, 3] - self.sim.tip_pose_actual(arm)[:3, 3]

        def expected_at(offset: np.ndarray) -> np.ndarray:
            view = render_tool(renderer, model, self.sim.data_with_arm_moved(arm, to_believed + offset, data), camera, geoms)
            # The model's render loses the pixels the camera loses at edges, so the clouds compare like with like.
            return view.cloud(np.where(depth_edges(view.depth), 0.0, view.depth) if self.noise.enabled else None)

        estimate = estimate_tool_offset(seen.cloud(depth), expected_at)
        sigma = self.noise.tool_tracker_sigma
        if not (self.noise.enabled and sigma > 0.0 and estimate.found):  # no draw at 0: measurements stay as they were
            return estimate
        measured = estimate.offset + rng.normal(0.0, sigma, 3)
        expected = shrink_toward_prior(measured, self.noise.calibration_sigma, sigma)
        return replace(estimate, offset=measured, expected=expected)

    def _settle(self, seconds: float, until: Callable[[], str | None] | None = None) -> str | None:
        """Step the physics for ``seconds``; with ``until``, stop at the first step it answers (returned)."""
        for _ in range(int(round(seconds / self.control_dt))):
            self.sim.step(self.frame_skip)
            if until is not None and (answer := until()):
                return answer
        return None

    def _run_scripted_dilation(self) -> None:
        """Insertion-v0 starts from the paper's dilation, run by the same primitives."""
        diameter = 2.0 * self.estimate.circle.radius
        seq = PhaseSequencer(dilation_phases(self.estimate.grasp, diameter, self.scene.psm1))
        while not seq.done:
            actions = seq.step(*self._arm_readings(), self.control_dt)
            self._apply_arm_action("psm1", actions["psm1"])
            self._apply_arm_action("psm2", self._hold_action("psm2"))
            self.sim.step(self.frame_skip)

    # ------------------------------------------------------------------- step
    def _validate_action(self, action) -> np.ndarray:
        a = check_action(action, self.action_space.shape)  # real dtype, the space's shape, finite
        return np.clip(a, -1.0, 1.0)  # out-of-range values are clipped, as documented

    def _apply_arm_action(self, name: str, a: np.ndarray) -> None:
        spec = self.sim.arms[name].spec
        self._jaw_goal[name] = action_to_jaw(a[6], spec)
        self.sim.command_arm(
            name,
            a[0:3] * spec.max_speed * self.control_dt,
            a[3:6] * spec.max_angular_speed * self.control_dt,
            self._jaw_goal[name],
            self.control_dt,
        )

    def _hold_action(self, name: str) -> np.ndarray:
        a = np.zeros(ARM_ACTION_DIM)
        a[6] = jaw_to_action(self._jaw_goal[name], self.sim.arms[name].spec)
        return a

    def _arm_readings(self):
        poses = {n: self.sim.tip_pose(n) for n in ARMS}
        jaws = {n: self.sim.jaw_angle(n) for n in ARMS}
        specs = {n: self.sim.arms[n].spec for n in ARMS}
        return poses, jaws, specs

    def step(self, action):
        if self.sim is None:
            raise RuntimeError("call reset() before step()")
        if self.done:
            raise RuntimeError("the episode has ended; call reset()")
        a = self._validate_action(action)
        for i, name in enumerate(self.active_arms):
            self._apply_arm_action(name, a[i * ARM_ACTION_DIM : (i + 1) * ARM_ACTION_DIM])
        for name in ARMS:
            if name not in self.active_arms:
                self._apply_arm_action(name, self._hold_action(name))
        terminated = truncated = False
        try:
            self.sim.step(self.frame_skip)
            self._update_stage()
            terminated = self._check_terminated()
        except SimUnstable as err:
            self.sim_unstable = True
            self.outcome = {"is_success": False, "failure_mode": self._failure_mode(False), "reason": str(err)}
            self.done = True
            return self._last_obs.copy(), 0.0, False, True, self._get_info()
        elapsed = self.sim.time - self.t_start
        if not terminated and elapsed >= self.time_limit_s - 1e-9:
            truncated = True
            self.outcome = {"is_success": False, "failure_mode": self._failure_mode(False), "reason": "time limit"}
        self.done = terminated or truncated
        self._last_obs = self._get_obs()
        reward = 1.0 if terminated and self.outcome.get("is_success") else 0.0
        return self._last_obs, reward, terminated, truncated, self._get_info()

    # ------------------------------------------------------- stages & outcome
    def _update_stage(self) -> None:
        sim = self.sim
        stage = stages.next_stage(self.stage, self._psm2_setpoint_travel(), sim.shunt_held, self.task)
        if stage == "release" and self.stage != "release":
            self.rim_held_at_release = sim.psm1_holding
        self.stage = stage

    def _psm2_setpoint_travel(self) -> float:
        arm = self.sim.arms["psm2"]
        start = np.asarray(arm.spec.start_position) - arm.calibration_offset
        return float(np.linalg.norm(arm.p_set - start))

    def _dilation_target(self) -> float:
        return (2.0 / 3.0) * 2.0 * self.scene.vessel.mid_radius

    def _dilation_achieved(self) -> bool:
        ev = self.sim.events
        return ev.max_pull >= DILATION_SUCCESS_FRACTION * self._dilation_target()

    def _failure_mode(self, enclosed: bool) -> str | None:
        ev = self.sim.events
        attempted = ev.psm1_closed_count > 0
        if not self.estimate.found and self.task != "insertion":
            return "D"  # the rim was not perceived: nothing to grasp
        if self.task == "dilation":
            return None if self._dilation_achieved() and self.sim.psm1_holding else "D"
        if attempted and not (self._dilation_achieved() and self.rim_held_at_release is not False):
            return "D"
        return None if enclosed else "S"

    def _check_terminated(self) -> bool:
        sim = self.sim
        if self.task == "dilation":
            if sim.psm1_holding and sim.grasped_pull() >= 0.9 * self._dilation_target():
                self.outcome = {"is_success": True, "failure_mode": None, "reason": "dilated"}
                return True
            return False
        # The shunt counts as held until PSM2's hold has faded: the retract must not drag it.
        if stages.trial_complete(self.stage, not sim.shunt_free, sim.psm1_holding, sim.jaw_angle("psm1")):
            self._t_release = sim.time
            self._retract_and_settle()
            self._evaluate()
            return True
        return False

    def _retract_and_settle(self) -> None:
        """Both grippers released: lift clear of the vessel, go home, let the scene settle.

        With ``early_verdict`` it ends as soon as the verdict is what the full retract and settle
        would give (:class:`VerdictWatch`); ``self.verdict_rule`` says which rule ended it."""
        watch = VerdictWatch(self) if self.early_verdict else None
        decided = watch.decided if watch is not None else None
        rule = watch.decided_at_release() if watch is not None else None
        rule = rule or self._retract(decided) or self._settle(FINAL_SETTLE_S, until=decided)
        self.verdict_rule = rule or "full settle"

    def _retract(self, until: Callable[[], str | None] | None) -> str | None:
        """Lift both arms clear of the vessel, then home; with ``until``, stop at the first step it answers (returned)."""
        sim = self.sim
        lift = {n: sim.tip_pose(n)[:3, 3] + np.array([0.0, 0.0, RETRACT_LIFT]) for n in ARMS}
        home = {n: np.asarray(sim.arms[n].spec.start_position) - sim.arms[n].calibration_offset for n in ARMS}
        phases = [
            Phase("lift", **{n: Waypoint(lift[n], tolerance=1.0 * MM) for n in ARMS}, timeout=2.0),
            Phase("home", **{n: Waypoint(home[n], tolerance=1.0 * MM) for n in ARMS}, timeout=4.0),
        ]
        seq = PhaseSequencer(phases)
        while not seq.done:
            actions = seq.step(*self._arm_readings(), self.control_dt)
            for name in ARMS:
                self._apply_arm_action(name, actions[name])
            sim.step(self.frame_skip)
            if until is not None and (answer := until()):
                return answer
        return None

    def _shunt_rim_points(self) -> np.ndarray:
        """The points of the shunt's leading rim that the success test judges (world, m)."""
        shunt = self.scene.shunt
        return shunt_rim_points(self.sim.shunt_pose(), 0.5 * shunt.outer_diameter, shunt.length - shunt.grip_offset)

    def _closed_vessel_vertices(self) -> np.ndarray:
        """The rings of the surface the success test closes: a floor ring, then the vessel's vertices.

        The lumen continues below the flex into the rigid mount cup: the surface is closed just
        under the cup's floor (a shunt resting on the floor is inside), one ring below the clamped ring."""
        vessel = self.scene.vessel
        vertices = self.sim.vertex_positions()
        axis = vessel_frame(self.scene)[0][:, 2]
        floor_ring = vertices[: vessel.n_around] - (vessel.lumen_depth + 2.0 * MM - vessel.free_length) * axis
        return np.concatenate([floor_ring, vertices])

    def _shunt_out_of_reach(self) -> bool:
        """Whether the free shunt can never again be enclosed: with all its kinetic energy turned
        into height, its leading rim would still stay :data:`EARLY_VERDICT_REACH_MARGIN` below
        the closed vessel's lowest point (every enclosed point lies above that). Nothing it can
        touch down there gives it energy: the arms touch nothing, the table and the mount cup are
        rigid, and the vessel is out of its reach."""
        sim = self.sim
        m, d, b = sim.model, sim.data, sim.shunt_body
        velocity = np.zeros(6)  # (angular, linear) at the centre of mass, world frame
        mujoco.mj_objectVelocity(m, d, mujoco.mjtObj.mjOBJ_BODY, b, velocity, 0)
        mass = float(m.body_mass[b])
        omega = d.ximat[b].reshape(3, 3).T @ velocity[:3]  # in the principal frame of body_inertia
        kinetic = 0.5 * mass * float(velocity[3:] @ velocity[3:]) + 0.5 * float(m.body_inertia[b] @ omega**2)
        g = -float(m.opt.gravity[2])
        com = d.xipos[b]
        reach = float(np.linalg.norm(self._shunt_rim_points() - com, axis=1).max())
        highest = float(com[2]) + kinetic / (mass * g) + reach
        return highest + EARLY_VERDICT_REACH_MARGIN < float(self._closed_vessel_vertices()[:, 2].min())

    def shunt_enclosure(self):
        """The paper's success geometry now: is the shunt's leading end inside the vessel?

        (``avsi_gym.outcome.shunt_enclosure`` on the current mesh; the verdict uses it
        after the retract-and-settle, the shaped reward during the episode.)
        """
        sim, shunt = self.sim, self.scene.shunt
        vessel = self.scene.vessel
        return shunt_enclosure(
            self._closed_vessel_vertices(),
            sim.mesh.n_rings + 1,
            vessel.n_around,
            sim.shunt_pose(),
            0.5 * shunt.outer_diameter,
            shunt.length - shunt.grip_offset,
        )

    def _evaluate(self) -> None:
        result = self.shunt_enclosure()
        mode = self._failure_mode(result.enclosed)
        self.outcome = {
            "is_success": mode is None,
            "failure_mode": mode,
            "reason": "evaluated",
            "enclosed_fraction": result.fraction_inside,
            "max_height_above_rim": result.max_height_above_rim,
            "outside_azimuth_deg": self._outside_azimuth_deg(result.outside_direction),
            "shunt_off_axis_m": self._shunt_off_axis(),
            "verdict_rule": self.verdict_rule,
            "retract_s": float(self.sim.time - self._t_release),
        }

    def _shunt_off_axis(self) -> float:
        """How far, m, the shunt's centre of mass ended from the vessel's axis: under the
        vessel's inner radius it is in or on the vessel, tens of millimetres once thrown off."""
        R_world_vessel, p_world_vessel = vessel_frame(self.scene)
        d = self.sim.data.xipos[self.sim.shunt_body] - p_world_vessel
        axis = R_world_vessel[:, 2]
        return float(np.linalg.norm(d - (d @ axis) * axis))

    def _outside_azimuth_deg(self, direction: np.ndarray | None) -> float | None:
        """Where the shunt sticks out, as an angle about the vessel's axis: 0 deg toward the
        vessel frame's +y, which is the high side of a tilted rim (the vessel tilts about
        world x), 90 deg toward its +x, 180 deg the low side. None when it is enclosed."""
        if direction is None:
            return None
        R_world_vessel = vessel_frame(self.scene)[0]
        d_vessel = R_world_vessel.T @ direction
        return float(np.degrees(np.arctan2(d_vessel[0], d_vessel[1])))

    # ---------------------------------------------------------- observation
    def _get_obs(self) -> np.ndarray:
        sim = self.sim
        return build_observation(
            self.estimate,
            {name: sim.tip_pose(name) for name in ARMS},
            {name: sim.jaw_angle(name) for name in ARMS},
            self.stage,
            self.scene.shunt.outer_diameter,
            (sim.time - self.t_start) / self.time_limit_s,
        )

    def _get_info(self) -> dict[str, Any]:
        sim = self.sim
        return {
            "is_success": bool(self.outcome.get("is_success", False)),
            "failure_mode": self.outcome.get("failure_mode"),
            "trial_time_s": float(sim.time - self.t_start),
            "stage": self.stage,
            "peak_strain": float(sim.peak_strain),
            "sim_unstable": self.sim_unstable,
            "rim_grasped": sim.psm1_holding,
            "shunt_held": sim.shunt_held,
            "dilation_pull_m": float(sim.events.max_pull),
            "contacts": sim.contact_count(),
            "events": list(sim.events.history),
            "outcome": dict(self.outcome),
            "perception": dict(self.perception_info),
        }

    def grip_forces(self) -> tuple[float, float]:
        """Force, N, on PSM1's grasp of the rim and on PSM2's grip of the shunt (0 when
        not holding), as the arms' wrench estimates read them (``AVSISim.grip_forces``)."""
        return self.sim.grip_forces()

    def policy_context(self, privileged: bool = True) -> PolicyContext:
        """What a policy built for this env may know (``avsi_gym.policy_context``): the driven
        arms, the scene spec it plans with (the env's, before any randomisation: the episode's
        shunt size is in the observation), the control period and the simulator's sensors.

        Why a method and not the env itself: a policy built from it runs on a dVRK too, whose
        runner provides the same context from its config and arms. ``privileged=False`` leaves
        out the sensors only the simulator has and refuses policies that need them, as the
        dVRK runner does, so that what would run on a robot can be checked here."""
        specs = {**SIMULATOR_SENSORS, **(TRACKER_SENSORS if self.tool_tracking == "network" else {})}
        sensors = Sensors(tuple(Sensor(specs[name], read) for name, read in self._sensor_readers().items()))
        return PolicyContext(self.active_arms, self.base_scene, self.control_dt, sensors if privileged else sensors.public(),
                             provider=type(self).__name__ + ("" if privileged else " (privileged sensors off)"),
                             allows_privileged=privileged)  # fmt: skip

    def _sensor_readers(self) -> dict[str, Any]:
        """Each sensor name -> what measures it here (the same methods a caller may use directly)."""
        return {
            "grip_forces": self.grip_forces,
            "tool_offset": self.measure_tool_offset,
            "jaw_offset": self.measure_jaw_offset,
            "shunt_grasp": self.measure_shunt_grasp,
            "calibration_error": self._calibration_errors,
            "segmentation": self.camera_frames,
        }

    def _calibration_errors(self) -> dict[str, np.ndarray]:
        """Each arm's true calibration error (``p_actual - p_believed``, world, m): the privileged truth."""
        if self.sim is None:
            raise RuntimeError("call reset() before reading the calibration errors")
        return {name: self.sim.arms[name].calibration_offset.copy() for name in ARMS}

    def scene_config(self) -> dict[str, Any]:
        """The scene spec and noise of the current episode, for results files."""
        return {"scene": asdict(self.scene), "noise": asdict(self.noise)}

    # ------------------------------------------------------------------ render
    def render(self):
        if self.render_mode is None:
            gym.logger.warn("render() called without a render_mode; pass render_mode to gym.make")
            return None
        r = self._get_renderer()
        r.update_scene(self.sim.data, camera=CAMERA)
        if self.render_mode == "rgb_array":
            return r.render()
        r.enable_depth_rendering()
        depth = r.render()
        r.disable_depth_rendering()
        if self.render_mode == "depth_array":
            return depth
        r.update_scene(self.sim.data, camera=CAMERA)
        return r.render(), depth

    def camera_frames(self) -> CameraFrames:
        """RGB, metric depth, segmentation, intrinsics and ``T_world_cam`` of the
        paper's camera now (the whole view), whatever the ``render_mode``."""
        if self.sim is None:
            raise RuntimeError("call reset() before camera_frames()")
        return render_frames(self._get_renderer(), self.sim.model, self.sim.data, CAMERA)

    def _get_renderer(self, camera: str = CAMERA, height: int | None = None, width: int | None = None) -> mujoco.Renderer:
        """One renderer per camera, following the episode's model."""
        # Each episode compiles its own model (the rim's rest shape is random). A renderer made for
        # the last one is pointed at the new one where that renders the same (avsi_gym.camera.rebind:
        # the same textures and settings; 0.2 s a renderer saved), else remade.
        if self._renderer_model is not self.sim.model:
            if not all(rebind(r, self.sim.model) for r in self._renderers.values()):
                self.close()
            self._renderer_model = self.sim.model
        if camera not in self._renderers:
            cam = self.scene.camera
            height, width = (cam.height if height is None else height), (cam.width if width is None else width)
            self._renderers[camera] = mujoco.Renderer(self.sim.model, height, width)
        return self._renderers[camera]

    def close(self) -> None:
        for renderer in self._renderers.values():
            renderer.close()
        self._renderers = {}
        self._renderer_model = None

    def __getstate__(self):
        state = self.__dict__.copy()
        state["_renderers"] = {}
        state["_renderer_model"] = None
        state["_pipeline"] = None  # the network is reloaded from its file, not pickled
        return state

    def __setstate__(self, state):
        self.__dict__.update(state)
        if self.perception_mode != "oracle":
            self._pipeline = _rim_pipeline(self.perception_mode)


class VerdictWatch:
    """Along the final retract and settle (``early_verdict``): is the verdict already what the
    full retract and settle would give?

    Why it can be: from the trial's end on, neither arm is coupled to the vessel or the shunt.
    Both grasps are off (PSM1's jaw open, PSM2's hold faded: ``stages.trial_complete``), the
    arms' geoms collide with nothing (``avsi_gym.scene.builder``: visual only) and PSM2 never
    grasps again; the retract holds PSM1's jaw at its measured angle, open. So the shunt, the
    vessel, the table and the mount cup go on alone for the retract's time plus
    ``FINAL_SETTLE_S``, and the verdict is the success test on where they end, with the
    grasp events (which decide D) fixed. Three rules take it earlier:

    - ``"dilation failure"`` (at the release, before any retract): the failure mode is D whatever
      the enclosure (``_failure_mode`` gives D for both answers: the rim not found, not dilated
      or not held at the release), and no event can change it without PSM1 closing its jaw.
    - ``"out of reach"``: the shunt can never be enclosed again, by its energy
      (:meth:`AVSIEnv._shunt_out_of_reach`): a thrown shunt on the table. The verdict is S.
    - ``"at rest"``: PSM1's jaw is open, the success test is clear by
      :data:`EARLY_VERDICT_WINDING_MARGIN`, and for :data:`EARLY_VERDICT_WINDOW_S` (enclosed) or
      :data:`EARLY_VERDICT_OUTSIDE_WINDOW_S` (not enclosed) no point of the shunt's leading rim has
      been further than :data:`EARLY_VERDICT_REST_M` from where it is (nor any vessel vertex than
      :data:`EARLY_VERDICT_VESSEL_REST_M`). A scene at rest that nothing touches stays at rest; if
      friction lets go, gravity moves the shunt down, into the vessel, hence the longer wait for a
      shunt outside.

    The first is exact; the second is exact but for numerical energy the contacts could add
    (a 5 mm margin of height); the third is the physics' rest, checked trial for trial against
    the full settle (``docs/simulation.md``, "The verdict's early decision").
    """

    def __init__(self, env: AVSIEnv) -> None:
        self.env = env
        # Control steps of rest each verdict needs: (enclosed, not enclosed).
        self.windows = tuple(max(1, int(round(seconds / env.control_dt)))
                             for seconds in (EARLY_VERDICT_WINDOW_S, EARLY_VERDICT_OUTSIDE_WINDOW_S))  # fmt: skip
        self.history: deque[tuple[np.ndarray, np.ndarray]] = deque(maxlen=max(self.windows) + 1)

    def decided_at_release(self) -> str | None:
        """``"dilation failure"`` when the events alone make the trial a D, else None."""
        return "dilation failure" if self.env._failure_mode(True) is not None else None

    def decided(self) -> str | None:
        """After a control step: ``"out of reach"`` or ``"at rest"`` when the verdict is decided, else None."""
        env, sim = self.env, self.env.sim
        if sim.psm1_holding or not sim.shunt_free or sim.jaw_angle("psm1") < JAW_CLOSED_THRESHOLD:
            self.history.clear()  # never after the trial's end, but then nothing is decided
            return None
        if env._shunt_out_of_reach():
            return "out of reach"
        self.history.append((env._shunt_rim_points(), sim.vertex_positions().copy()))
        if not self._still(min(self.windows)):  # cheap: the success test (a few ms) only once still
            return None
        result = env.shunt_enclosure()
        if abs(result.min_winding - INSIDE_THRESHOLD) < EARLY_VERDICT_WINDING_MARGIN:
            return None
        return "at rest" if self._still(self.windows[0] if result.enclosed else self.windows[1]) else None

    def _still(self, window: int) -> bool:
        """Whether the last ``window`` steps' shunt rim and vessel stayed within the rest thresholds of now."""
        if len(self.history) <= window:
            return False
        rim, vertices = self.history[-1]
        return all(
            np.linalg.norm(past_rim - rim, axis=1).max() <= EARLY_VERDICT_REST_M
            and np.linalg.norm(past_vertices - vertices, axis=1).max() <= EARLY_VERDICT_VESSEL_REST_M
            for past_rim, past_vertices in list(self.history)[-(window + 1) : -1]
        )


def _check_early_verdict(early_verdict: bool, task: str) -> bool:
    early = check_bool("early_verdict", early_verdict)
    if not early and task == "dilation":  # Dilation-v0 judges at once: it has no retract to run in full
        raise ValueError("early_verdict=False applies to the envs that retract and settle before their verdict "
                         f"(AVSI/Insertion-v0, AVSI/ShuntInsertion-v0); this env's task is {task!r}")  # fmt: skip
    return early


def _env_scene(scene: SceneSpec | None, shunt_od_mm: float, vessel_angle_deg: float,
               width: int | None, height: int | None) -> SceneSpec:  # fmt: skip
    """``scene`` (default: ``SceneSpec()``) with the env's shunt, angle and (when given) render size."""
    if scene is None:
        scene = SceneSpec()
    elif not isinstance(scene, SceneSpec):
        raise TypeError(f"scene must be None or an avsi_gym.scene.SceneSpec, got {type(scene).__name__}")
    od_mm = check_real("shunt_od_mm (the shunt's outer diameter)", shunt_od_mm, *SHUNT_OD_RANGE_MM, unit="mm")
    angle_deg = check_real("vessel_angle_deg", vessel_angle_deg, *VESSEL_ANGLE_RANGE_DEG, unit="deg")
    # None keeps the scene's size; an explicit 0 is refused, not read as "the default".
    cam = scene.camera
    width = cam.width if width is None else check_int("width", width, 1, MAX_RENDER_WIDTH)
    height = cam.height if height is None else check_int("height", height, 1, MAX_RENDER_HEIGHT)
    return replace(
        scene,
        shunt=replace(scene.shunt, outer_diameter=od_mm * MM),
        vessel_angle=angle_deg * DEG,
        camera=replace(cam, width=width, height=height),
    )  # SceneSpec checks the rest


def _env_noise(noise: bool, tool_tracker_error_mm: float) -> NoiseSpec:
    enabled = check_bool("noise", noise)
    sigma_mm = check_real("tool_tracker_error_mm", tool_tracker_error_mm, 0.0, unit="mm")
    if sigma_mm > 0.0 and not enabled:  # with noise off the error is never drawn: refuse, not ignore
        raise ValueError(f"tool_tracker_error_mm={tool_tracker_error_mm!r} needs noise=True (with noise off it is never applied)")
    return replace(NoiseSpec(), tool_tracker_sigma=sigma_mm * MM, enabled=enabled)


def _check_grid_fraction(grid_fraction: float, randomize: bool) -> float:
    fraction = check_real("grid_fraction", grid_fraction, 0.0, 1.0)
    if fraction > 0.0 and not randomize:  # only randomised episodes draw from the grid
        raise ValueError(f"grid_fraction={grid_fraction!r} needs randomize=True (without it every episode is the fixed scene)")
    return fraction


def _check_dilate(dilate: bool, task: str) -> bool:
    dilate = check_bool("dilate", dilate)
    if not dilate and task != "insertion":  # only Insertion-v0 runs a dilation of its own
        raise ValueError("dilate=False applies to AVSI/Insertion-v0 only (its reset's scripted dilation); "
                         f"this env's task is {task!r}")  # fmt: skip
    return dilate


def _check_control_dt(control_dt: float, timestep: float) -> tuple[float, int]:
    """``control_dt`` and the physics steps per env step (it must be a whole number of them)."""
    dt = check_real("control_dt", control_dt, 0.0, CONTROL_DT_MAX, lo_open=True, unit="s")
    frame_skip = int(round(dt / timestep))
    if frame_skip < 1 or abs(frame_skip * timestep - dt) > 1e-9:
        raise ValueError(f"control_dt must be a whole multiple of the physics timestep ({timestep:g} s), got {control_dt!r}")
    return dt, frame_skip


def time_limit_steps(time_limit_s: float, control_dt: float) -> int:
    """The first step whose elapsed time reaches ``time_limit_s``, with ``step``'s 1e-9 s tolerance."""
    return max(1, math.ceil((time_limit_s - 1e-9) / control_dt))


def _check_time_limit(time_limit_s: float | None, default: float, control_dt: float) -> float:
    """None: the env's default; else positive and at least one step (a shorter one truncates at once)."""
    if time_limit_s is None:
        return float(default)
    limit = check_real("time_limit_s", time_limit_s, 0.0, lo_open=True, unit="s")
    if limit < control_dt - 1e-9:
        raise ValueError(f"time_limit_s must be at least one step (control_dt = {control_dt:g} s), got {time_limit_s!r}")
    return limit


@functools.lru_cache(maxsize=4)
def _rim_pipeline(mode: str):
    """The learned pipeline for a perception mode, loaded once per process."""
    # Imported here: torch is needed only when a network perceives.
    from avsi_gym.perception.pipeline import load_rim_perception

    return load_rim_perception(mode)
