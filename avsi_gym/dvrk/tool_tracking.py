"""The camera tool tracker on a dVRK: the run's one frame and the arms' measured poses give each
arm's calibration error and where the shunt sits in PSM2's jaw.

The same tracker as the envs' (:mod:`avsi_gym.envs.tool_tracking`, :mod:`avsi_gym.perception.tool_tracker`),
fed from what a run has instead of from renders:

* **the crops** ``jaw_cam`` (PSM1's jaw) and ``tool_cam`` (the shunt in PSM2's jaw) are cut from the
  run's frame (:func:`~avsi_gym.perception.frames.rotate_view`): views from the frame's optical centre
  (the calibration's ``T_world_cam``) turned toward each tool where its arm reports it, 40 mm across
  at 256 px, as the tool network was trained on;
* **the arms' models** are the trial's scene (its shunt) with each tool where the arm's measured pose
  puts it (calibration applied: the world frame), its jaw as measured, the shunt where it should be
  in PSM2's jaw: what the robot knows of itself.

Each tool must be in the frame at the trial's start, as the paper's camera sees both arms' tools
beside the vessel. What comes out is :class:`~avsi_gym.envs.tool_tracking.TrackedTools`, the
sensors ``tool_offset``, ``jaw_offset`` and ``shunt_grasp`` with the tracker's (not privileged)
implementations (:data:`avsi_gym.policy_context.TRACKER_SENSORS`): the runner measures once, after
the rim, and a policy reads them as it reads an env's.
"""

from __future__ import annotations

import copy
import logging
from collections.abc import Mapping
from dataclasses import dataclass

import mujoco
import numpy as np

from avsi_gym.camera import camera_extrinsics, camera_intrinsics
from avsi_gym.envs.tool_tracking import TrackedTools, tool_segmenter
from avsi_gym.perception.frames import RGBDFrame, rotate_view
from avsi_gym.perception.tool import JAW_CAMERA, TOOL_CAMERA, ToolOffsetEstimate
from avsi_gym.perception.tool_tracker import ShuntGraspEstimate, ToolFrame, ToolTracker
from avsi_gym.policy_context import TRACKER_SENSORS, Sensor
from avsi_gym.scene.builder import crop_camera_fovy_deg, crop_camera_pose, jaw_centre, shunt_centre
from avsi_gym.scene.shunt_grasp import ShuntGrasp, place_shunt
from avsi_gym.scene.spec import SceneSpec
from avsi_gym.sim import AVSISim, zyx_euler

LOG = logging.getLogger(__name__)

ARMS = ("psm1", "psm2")
NOT_TRACKED = TrackedTools(ToolOffsetEstimate(np.zeros(3), 0, False), ToolOffsetEstimate(np.zeros(3), 0, False),
                           ShuntGraspEstimate(ShuntGrasp(), 0, False))  # fmt: skip
"""What the sensors read when the tracker could not measure (each ``found`` False: zero corrections)."""


def believed_data(sim: AVSISim, T_world_tip: Mapping[str, np.ndarray], jaws: Mapping[str, float]) -> mujoco.MjData:
    """A copy of ``sim``'s state (render-only) with each arm's tool at its measured ``T_world_tip``
    (world, m), its jaw at the measured angle (rad) and the shunt where it should be in PSM2's jaw."""
    model = sim.model
    data = copy.copy(sim.data)
    q = model.jnt_qposadr
    for arm in ARMS:
        for joint, angle in zip(("yaw", "pitch", "roll"), zyx_euler(np.asarray(T_world_tip[arm])[:3, :3])):
            data.qpos[q[model.joint(f"{arm}_{joint}").id]] = angle
        data.qpos[sim.jaw_qpos[arm]] = data.qpos[sim.jaw_qpos[arm] + 1] = 0.5 * float(jaws[arm])
    mujoco.mj_kinematics(model, data)
    for arm in ARMS:  # the rotation joints turn about the tool's origin: the translation goes last
        shift = np.asarray(T_world_tip[arm], dtype=float)[:3, 3] - data.site_xpos[sim.tip_site[arm]]
        for axis, delta in zip("xyz", shift):
            data.qpos[q[model.joint(f"{arm}_{axis}").id]] += delta
    mujoco.mj_kinematics(model, data)
    place_shunt(model, data, ShuntGrasp())
    mujoco.mj_kinematics(model, data)
    return data


def aim_crop_camera(model: mujoco.MjModel, camera: str, spec: SceneSpec, target: np.ndarray, p_world_cam: np.ndarray) -> None:
    """Put ``model``'s crop ``camera`` at the optical centre ``p_world_cam``, turned toward ``target``
    (world, m), its field of view ``CameraSpec.roi_size`` there (call ``mj_kinematics`` after)."""
    cam = model.camera(camera).id
    p, R = crop_camera_pose(spec, target, p_world_cam)
    model.cam_pos[cam] = p
    mujoco.mju_mat2Quat(model.cam_quat[cam], np.ascontiguousarray(R).ravel())
    model.cam_fovy[cam] = crop_camera_fovy_deg(spec, target, p_world_cam)


SENSOR_PARTS = {"tool_offset": "psm2", "jaw_offset": "psm1", "shunt_grasp": "shunt_grasp"}
"""Each tracker sensor -> the part of :class:`TrackedTools` it reads."""


@dataclass(frozen=True)
class TrackerReading:
    """A tracker sensor's reader: one part of the run's measurement (the runner finds its tracker by it)."""

    tracker: DvrkToolTracker
    part: str

    def __call__(self):
        return getattr(self.tracker.read(), self.part)


class DvrkToolTracker:
    """The tool tracker of one dVRK run: :meth:`measure` once, then :attr:`sensors` read the result."""

    def __init__(self, scene: SceneSpec) -> None:
        """``scene``: the trial's (its shunt; the arms' models come from it)."""
        self.scene = scene
        self.result: TrackedTools | None = None
        self.failure: str | None = None
        """Why the last :meth:`measure` could not track (the sensors then read ``found`` False), or None."""
        self._sim: AVSISim | None = None
        self._tracker: ToolTracker | None = None  # its renderer takes a few hundred ms to make: made once
        self.sensors = tuple(Sensor(TRACKER_SENSORS[name], TrackerReading(self, part)) for name, part in SENSOR_PARTS.items())
        """The sensors ``tool_offset``, ``jaw_offset`` and ``shunt_grasp`` (a context provides them)."""

    def read(self) -> TrackedTools:
        if self.result is None:
            raise RuntimeError("the tool tracker has measured nothing yet: the runner measures after the rim, "
                               "before the first tick")  # fmt: skip
        return self.result

    def _model(self) -> AVSISim:
        if self._sim is None:  # compiled on first use (the scene's vessel is built with it, never stepped)
            self._sim = AVSISim(self.scene)
        return self._sim

    def _render_and_compare(self) -> ToolTracker:
        if self._tracker is None:
            px = self.scene.camera.roi_px
            self._tracker = ToolTracker(self._model().model, px, px)
        return self._tracker

    def warm_up(self) -> None:
        """Compile the arms' model, make its renderer and load the tool network now (otherwise the
        first :meth:`measure` does: about a second)."""
        self._render_and_compare()
        tool_segmenter()

    def close(self) -> None:
        """Free the renderer (a later :meth:`measure` makes a new one)."""
        if self._tracker is not None:
            self._tracker.close()
            self._tracker = None

    def crops(self, frame: RGBDFrame, T_world_tip: Mapping[str, np.ndarray], jaws: Mapping[str, float]) -> tuple[dict[str, RGBDFrame], mujoco.MjData]:
        """The frame cut into ``jaw_cam`` and ``tool_cam`` around the tools where the arms report
        them, and the believed scene with the crop cameras there."""
        sim = self._model()
        px = self.scene.camera.roi_px
        targets = {JAW_CAMERA: jaw_centre(T_world_tip["psm1"][:3, 3]), TOOL_CAMERA: shunt_centre(self.scene, T_world_tip["psm2"][:3, 3])}
        for camera, target in targets.items():
            aim_crop_camera(sim.model, camera, self.scene, target, frame.T_world_cam[:3, 3])
        believed = believed_data(sim, T_world_tip, jaws)
        views = {}
        for camera in targets:
            K = camera_intrinsics(sim.model, camera, px, px)
            views[camera] = rotate_view(frame, K, camera_extrinsics(believed, camera)[:3, :3], px, px)
        return views, believed

    def measure(self, frame: RGBDFrame, T_world_tip: Mapping[str, np.ndarray], jaws: Mapping[str, float]) -> TrackedTools:
        """Each arm's calibration error and the shunt's placement from ``frame`` (the run's, with the
        calibration's ``T_world_cam``), the arms at their measured ``T_world_tip`` (world) and ``jaws``
        (rad). A tool the frame does not show enough of is not found (its estimate 0, ``found`` False)."""
        try:
            views, believed = self.crops(frame, T_world_tip, jaws)
        except ValueError as exc:  # a crop's rays miss the frame entirely, a malformed pose
            self.failure, self.result = f"the tools' crops could not be cut from the frame: {exc}", NOT_TRACKED
            LOG.warning(self.failure)
            return self.result
        segmenter = tool_segmenter()
        frames = {cam: ToolFrame(segmenter.predict_labels(v.rgb), v.depth, cam) for cam, v in views.items()}
        tracker = self._render_and_compare()
        psm1 = tracker.psm1(frames[JAW_CAMERA], believed)
        psm2, grasp = tracker.psm2(frames[TOOL_CAMERA], believed)
        self.result = TrackedTools(psm1, psm2, grasp)
        missing = [name for name, found in (("PSM1's jaw", psm1.found), ("PSM2's wrist", psm2.found), ("the shunt", grasp.found)) if not found]
        self.failure = f"not found in the frame: {', '.join(missing)}" if missing else None
        return self.result

    def record(self) -> dict:
        """The last measurement for the run's log (world, m; the placement in PSM2's tip frame, m and rad)."""
        r = self.read()
        g = r.shunt_grasp.grasp
        return {
            "psm1_offset": r.psm1.offset, "psm1_found": r.psm1.found,
            "psm2_offset": r.psm2.offset, "psm2_found": r.psm2.found,
            "shunt_grasp": {"along_m": g.along_m, "across_m": g.across_m, "tilt_rad": g.tilt_rad}, "shunt_found": r.shunt_grasp.found,
            "failure": self.failure,
        }  # fmt: skip


def tracking_line(record: Mapping) -> str:
    """One line of a run's tool tracking (:meth:`DvrkToolTracker.record`), for the terminal."""

    def offset(arm: str) -> str:
        if not record[f"{arm}_found"]:
            return f"{arm.upper()} not found"
        x, y, z = (1e3 * float(v) for v in record[f"{arm}_offset"])
        return f"{arm.upper()} off by ({x:+.2f}, {y:+.2f}, {z:+.2f}) mm"

    g = record["shunt_grasp"]
    shunt = (f"the shunt {1e3 * g['along_m']:+.2f} mm along its axis, {1e3 * g['across_m']:+.2f} mm across, "
             f"tilted {np.degrees(g['tilt_rad']):+.1f} deg in PSM2's jaw" if record["shunt_found"] else "the shunt not found")  # fmt: skip
    return f"tools: {offset('psm1')}, {offset('psm2')} (world), {shunt}"
