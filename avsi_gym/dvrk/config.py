"""``dvrk.yaml``: the calibration, limits and topics of one dVRK set-up, validated on load.

A typo in a safety limit must not silently fall back to a default, and a file
written in millimetres must not drive an arm 1000 times too far. So every key
is checked against the schema (unknown keys are errors), every number against
its unit's plausible range, every transform for rigidity, and each message
names the file and the field: ``dvrk.yaml: arms.psm1.workspace.min: ...``.

All values are SI: metres, radians, seconds. Transforms are named by their
frames: ``T_cam_psm1`` is PSM1's base frame in the camera frame
(``p_cam = T_cam_psm1 @ p_psm1``). Workspace boxes are in each arm's base frame,
the frame of its ``measured_cp`` and of every command sent to it.
``avsi_gym/dvrk/dvrk.example.yaml`` documents every field.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, NoReturn

import numpy as np

from avsi_gym.dvrk.arm import RIGID_TOLERANCE
from avsi_gym.dvrk.crtk import CP_TYPES, CrtkTopics
from avsi_gym.dvrk.ros import ROS_VERSIONS
from avsi_gym.dvrk.safety import ArmLimits
from avsi_gym.strict_yaml import YamlFileError, load_yaml
from avsi_gym.validation import is_real

EXAMPLE = Path(__file__).with_name("dvrk.example.yaml")
ARM_NAMES = ("psm1", "psm2")
CAMERA_BACKENDS: dict[str, tuple[str, ...]] = {
    "ros": ("rgb_topic", "depth_topic", "camera_info_topic", "depth_scale_m", "timeout_s"),
    "realsense": ("serial", "width", "height", "fps"),
    "zivid": ("settings_file",),
    "replay": ("path",),
}
"""Camera backends and the options each one takes."""
MAX_TRANSLATION_M = 2.0
"""No dVRK workspace or camera sits further than this from an arm's base: a
larger number is millimetres."""
MIN_CAMERA_TILT = 0.1
"""The camera must look down at the table: its optical axis' world z component
below -0.1 (about 6 deg below the horizontal). A T_world_cam failing this is
usually a world frame without z up, camera axes that are not OpenCV's, or (for
some poses) the inverse."""
_TOPIC_KEYS = tuple(n for n in CrtkTopics.field_names() if n not in ("namespace", "cp_type"))


class ConfigError(ValueError):
    """A bad ``dvrk.yaml``; the message names the file and the field."""


@dataclass(frozen=True, eq=False)
class ArmConfig:
    name: str
    topics: CrtkTopics
    limits: ArmLimits


@dataclass(frozen=True)
class CameraConfig:
    backend: str
    options: dict[str, Any]


@dataclass(frozen=True, eq=False)
class DvrkConfig:
    """A validated ``dvrk.yaml``."""

    path: Path | None
    master_uri: str | None  # None: $ROS_MASTER_URI
    connect_timeout_s: float
    clock_topic: str | None  # None: the wall clock (a robot); a rosgraph_msgs/Clock topic (a simulator), see dvrk.clock
    rate_hz: float
    stale_after_s: float
    arms: dict[str, ArmConfig]
    T_cam_arm: dict[str, np.ndarray]  # arm name -> T_cam_<arm> (4, 4)
    camera: CameraConfig
    fixed_points_cam: np.ndarray  # (2, 3) holders' grip points, camera frame, m
    T_world_cam: np.ndarray  # (4, 4) the camera in the world frame (z up from the table, as the simulator's)
    shunt_od_m: float  # outer diameter of the shunt in PSM2's jaw, m
    time_limit_s: float  # the trial's time limit (the envs': 30 s)
    sim_namespace: str | None = None  # None: a robot; the sim-server's bench topics (reset, episode, verdict), see dvrk.sim_bench
    ros_version: int = 1  # 1: rospy and a master; 2: DDS (dvrk.ros2)
    domain_id: int | None = None  # ROS 2's DDS domain; None: $ROS_DOMAIN_ID, else 0
    localhost_only: bool | None = None  # ROS 2: discovery on 127.0.0.1 only; None: as $ROS_AUTOMATIC_DISCOVERY_RANGE says

    def open_bus(self, node_name: str = "avsi_dvrk"):
        """This process's ROS node as the config says (:func:`avsi_gym.dvrk.ros.open_bus`)."""
        from avsi_gym.dvrk.ros import open_bus

        return open_bus(self.ros_version, master_uri=self.master_uri, domain_id=self.domain_id, localhost_only=self.localhost_only,
                        timeout_s=self.connect_timeout_s, node_name=node_name)  # fmt: skip

    @property
    def control_period_s(self) -> float:
        return 1.0 / self.rate_hz

    def limits(self) -> dict[str, ArmLimits]:
        return {name: arm.limits for name, arm in self.arms.items()}

    @property
    def fixed_points_world(self) -> np.ndarray:
        """(2, 3) the holders' grip points in the world frame, m."""
        return self.fixed_points_cam @ self.T_world_cam[:3, :3].T + self.T_world_cam[:3, 3]

    def T_world_base(self, arm: str) -> np.ndarray:
        """Arm ``arm``'s base frame in the world: ``T_world_cam @ T_cam_<arm>``."""
        return self.T_world_cam @ self.T_cam_arm[arm]


def load_config(path: str | Path) -> DvrkConfig:
    """Read and validate ``path``; :class:`ConfigError` naming the first bad field."""
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"{path}: no such file (start from {EXAMPLE})")
    try:
        data = load_yaml(path)  # one key once, UTF-8, bounded: a repeated limit must not silently win
    except YamlFileError as exc:
        raise ConfigError(str(exc)) from None
    return parse_config(data, source=str(path), path=path)


def parse_config(data: Any, source: str = "dvrk.yaml", path: Path | None = None) -> DvrkConfig:
    """Validate an already-parsed document (what :func:`load_config` reads)."""
    root = _Node(data, source, "")
    root.keys(required=("arms", "calibration", "camera", "fixed_points"), optional=("ros", "control", "task"))
    ros = root.child("ros", {})
    ros.keys(optional=("version", "master_uri", "connect_timeout_s", "clock_topic", "sim_namespace", "domain_id", "localhost_only"))
    version = ros.value.get("version", 1)
    if version not in ROS_VERSIONS or isinstance(version, bool):
        ros.fail(f"must be one of {', '.join(map(str, ROS_VERSIONS))}, got {version!r}", "version")
    for key in ("domain_id", "localhost_only") if version == 1 else ("master_uri",):
        if key in ros.value:
            ros.fail(f"is for ROS {3 - version}, and this file says ros.version: {version}", key)
    control = root.child("control", {})
    control.keys(optional=("rate_hz", "stale_after_s"))
    rate_hz = control.number("rate_hz", 10.0, low=0.1, high=200.0, unit="Hz")
    arms_node = root.child("arms")
    arms_node.keys(optional=ARM_NAMES)
    if not arms_node.value:
        arms_node.fail(f"name at least one arm ({', '.join(ARM_NAMES)})")
    arms = {name: _arm(arms_node.child(name), name) for name in arms_node.value}
    calibration = root.child("calibration")
    calibration.keys(required=("T_world_cam", *(f"T_cam_{name}" for name in arms)))
    task = root.child("task", {})
    task.keys(optional=("shunt_od_m", "time_limit_s"))
    return DvrkConfig(
        path=path,
        master_uri=ros.string("master_uri", None),
        connect_timeout_s=ros.number("connect_timeout_s", 5.0, low=0.1, high=120.0, unit="s"),
        clock_topic=_absolute_name(ros, "clock_topic"),
        rate_hz=rate_hz,
        stale_after_s=control.number("stale_after_s", 0.05, low=0.005, high=1.0, unit="s"),
        arms=arms,
        T_cam_arm={name: calibration.transform(f"T_cam_{name}") for name in arms},
        camera=_camera(root.child("camera")),
        fixed_points_cam=_fixed_points(root.child("fixed_points")),
        T_world_cam=_world_camera(calibration),
        shunt_od_m=task.number("shunt_od_m", 0.014, low=0.002, high=0.03, unit="m"),
        time_limit_s=task.number("time_limit_s", 30.0, low=0.1, high=600.0, unit="s"),
        sim_namespace=_absolute_name(ros, "sim_namespace"),
        ros_version=version,
        domain_id=_domain_id(ros),
        localhost_only=ros.flag("localhost_only", None),
    )


def with_ros_arguments(config: DvrkConfig, args) -> DvrkConfig:
    """``config`` with the command line's ``--ros``, ``--domain-id`` and ``--localhost-only``
    (:func:`avsi_gym.dvrk.ros.add_ros_arguments`) in place of its ``ros`` entries."""
    version = args.ros or config.ros_version
    if version == 1 and (args.domain_id is not None or args.localhost_only):
        raise ConfigError(f"{config.path or 'dvrk.yaml'}: --domain-id and --localhost-only are for ROS 2; pass --ros 2 (the config says ros.version: {config.ros_version})")
    changes: dict[str, Any] = {"ros_version": version}
    if version != config.ros_version:
        changes.update(master_uri=None, domain_id=None, localhost_only=None)  # the other version's entries do not apply
    if args.domain_id is not None:
        changes["domain_id"] = args.domain_id
    if args.localhost_only:
        changes["localhost_only"] = True
    return replace(config, **changes)


def _domain_id(ros: _Node) -> int | None:
    from avsi_gym.dvrk.ros2 import DOMAIN_ID_MAX

    value = ros.value.get("domain_id")
    if value is not None and (isinstance(value, bool) or not isinstance(value, int) or not 0 <= value <= DOMAIN_ID_MAX):
        ros.fail(f"must be an integer in 0..{DOMAIN_ID_MAX} (ROS 2's DDS domain), got {value!r}", "domain_id")
    return value


def _absolute_name(ros: _Node, key: str) -> str | None:
    """An optional ROS name of the ``ros`` section (a topic or a namespace), which must be absolute."""
    name = ros.string(key, None)
    if name is not None and not name.startswith("/"):
        ros.fail(f"must be an absolute topic name (starting with /), got {name!r}", key)
    return name


def _world_camera(calibration: _Node) -> np.ndarray:
    """``T_world_cam``, checked to put the camera above the table looking down (world z up)."""
    T = calibration.transform("T_world_cam")
    down = float(T[2, 2])  # world z of the optical axis
    if down > -MIN_CAMERA_TILT:
        calibration.fail(
            f"the camera's optical axis has world z component {down:+.2f}: it must look down at the table "
            f"(below {-MIN_CAMERA_TILT:g}) in a world frame with z up; check it is T_world_cam, not its inverse, "
            "with OpenCV camera axes (z forward)",
            "T_world_cam",
        )
    if T[2, 3] <= 0:
        calibration.fail(f"the camera is {T[2, 3]:.3f} m above the world origin: the world's z must point up from the table", "T_world_cam")
    return T


def _arm(node: _Node, name: str) -> ArmConfig:
    limit_keys = ("max_step_m", "max_step_rad", "max_speed_m_s", "max_angular_speed_rad_s", "jaw_min_rad", "jaw_max_rad")
    node.keys(required=("namespace", "workspace"), optional=("cp_type", "topics", *limit_keys))
    namespace = node.string("namespace")
    if not namespace.startswith("/"):
        node.fail(f"must be absolute (start with '/'), got {namespace!r}", "namespace")
    cp_type = node.string("cp_type", "PoseStamped")
    if cp_type not in CP_TYPES:
        node.fail(f"must be one of {', '.join(CP_TYPES)}, got {cp_type!r}", "cp_type")
    topics_node = node.child("topics", {})
    topics_node.keys(optional=_TOPIC_KEYS)
    overrides = {key: topics_node.string(key, None) for key in topics_node.value}
    workspace = node.child("workspace")
    workspace.keys(required=("min", "max"))
    lo, hi = workspace.vector("min", 3, max_abs=MAX_TRANSLATION_M), workspace.vector("max", 3, max_abs=MAX_TRANSLATION_M)
    if not (lo < hi).all():
        workspace.fail(f"min must be below max on every axis, got min {lo.tolist()}, max {hi.tolist()}")
    jaw_min = node.number("jaw_min_rad", math.radians(-20.0), low=-math.pi / 2, high=math.pi / 2, unit="rad")
    jaw_max = node.number("jaw_max_rad", math.radians(60.0), low=-math.pi / 2, high=math.pi / 2, unit="rad")
    if not jaw_min < jaw_max:
        node.fail(f"must be above jaw_min_rad ({jaw_min:.3f}), got {jaw_max:.3f}", "jaw_max_rad")
    limits = ArmLimits(
        workspace_min=lo,
        workspace_max=hi,
        max_step_m=node.number("max_step_m", 0.005, low=1e-4, high=0.05, unit="m"),
        max_step_rad=node.number("max_step_rad", math.radians(10.0), low=1e-3, high=0.5, unit="rad"),
        max_speed_m_s=node.number("max_speed_m_s", 0.05, low=1e-3, high=0.2, unit="m/s"),
        max_angular_speed_rad_s=node.number("max_angular_speed_rad_s", 1.0, low=1e-3, high=3.0, unit="rad/s"),
        jaw_min_rad=jaw_min,
        jaw_max_rad=jaw_max,
    )
    return ArmConfig(name, CrtkTopics(namespace=namespace, cp_type=cp_type, **overrides), limits)


def _camera(node: _Node) -> CameraConfig:
    backend = node.string("backend")
    if backend not in CAMERA_BACKENDS:
        node.fail(f"must be one of {', '.join(CAMERA_BACKENDS)}, got {backend!r}", "backend")
    node.keys(required=("backend",), optional=CAMERA_BACKENDS[backend])
    return CameraConfig(backend, {k: v for k, v in node.value.items() if k != "backend"})


def _fixed_points(node: _Node) -> np.ndarray:
    node.keys(required=("mode", "positions_cam"))
    mode = node.string("mode")
    if mode != "fixed":
        node.fail(f"only 'fixed' (measured positions_cam) is supported so far, got {mode!r}", "mode")
    points = np.stack([node.vector(f"positions_cam[{i}]", 3, value=v, max_abs=MAX_TRANSLATION_M) for i, v in enumerate(node.list("positions_cam", 2))])
    if np.linalg.norm(points[0] - points[1]) < 1e-3:
        node.fail("the two fixed points coincide", "positions_cam")
    return points


class _Node:
    """One mapping of the document and its dotted path, for messages that name the field."""

    def __init__(self, value: Any, source: str, path: str) -> None:
        self.value, self.source, self.path = value, source, path
        if not isinstance(value, Mapping):
            self.fail(f"must be a mapping, got {type(value).__name__}")

    def fail(self, message: str, key: str | None = None) -> NoReturn:
        where = ".".join(p for p in (self.path, key) if p) or "(top level)"
        raise ConfigError(f"{self.source}: {where}: {message}")

    def keys(self, required: tuple[str, ...] = (), optional: tuple[str, ...] = ()) -> None:
        for key in required:
            if key not in self.value:
                self.fail(f"missing (required: {', '.join(required)})", key)
        known = (*required, *optional)
        for key in self.value:
            if key not in known:
                self.fail(f"unknown key (known: {', '.join(known)})", str(key))

    def child(self, key: str, default: Any = None) -> _Node:
        value = self.value.get(key, default)
        path = f"{self.path}.{key}" if self.path else key
        return _Node(value, self.source, path)

    def string(self, key: str, default: Any = ...) -> Any:
        value = self._get(key, default)
        if value is not None and not isinstance(value, str):
            self.fail(f"must be a string, got {value!r}", key)
        return value

    def flag(self, key: str, default: Any = ...) -> Any:
        value = self._get(key, default)
        if value is not None and not isinstance(value, bool):
            self.fail(f"must be true or false, got {value!r}", key)
        return value

    def number(self, key: str, default: float, low: float, high: float, unit: str) -> float:
        value = self._get(key, default)
        if not _is_number(value):
            self.fail(f"must be a finite number ({unit}), got {value!r}", key)
        if not low <= value <= high:
            self.fail(f"{value!r} {unit} is outside the plausible range [{low:g}, {high:g}] {unit} (SI units?)", key)
        return float(value)

    def list(self, key: str, n: int) -> list:
        value = self._get(key, ...)
        if not isinstance(value, list) or len(value) != n:
            self.fail(f"must be a list of {n} entries, got {value!r}", key)
        return value

    def vector(self, key: str, n: int, value: Any = ..., max_abs: float = math.inf) -> np.ndarray:
        if value is ...:
            value = self._get(key, ...)
        if not isinstance(value, list) or len(value) != n or not all(_is_number(v) for v in value):
            self.fail(f"must be a list of {n} numbers (m), got {value!r}", key)
        v = np.asarray(value, dtype=np.float64)
        if np.abs(v).max() > max_abs:
            self.fail(f"{value} has entries beyond {max_abs:g} m: millimetres? pass metres", key)
        return v

    def transform(self, key: str) -> np.ndarray:
        value = self._get(key, ...)
        rows_ok = isinstance(value, list) and len(value) == 4 and all(isinstance(r, list) and len(r) == 4 for r in value)
        if not rows_ok or not all(_is_number(x) for r in value for x in r):
            self.fail("must be a 4x4 list of lists of numbers (a homogeneous transform, metres)", key)
        T = np.asarray(value, dtype=np.float64)
        if not np.allclose(T[3], [0, 0, 0, 1], rtol=0.0, atol=RIGID_TOLERANCE):
            self.fail(f"last row must be [0, 0, 0, 1], got {T[3].tolist()}", key)
        R = T[:3, :3]
        err = float(np.abs(R.T @ R - np.eye(3)).max())
        if err > RIGID_TOLERANCE:
            self.fail(f"rotation is not orthonormal (max |R^T R - I| = {err:.2e}); give at least 6 decimals", key)
        if np.linalg.det(R) < 0:
            self.fail("rotation has det -1 (a reflection)", key)
        if np.linalg.norm(T[:3, 3]) > MAX_TRANSLATION_M:
            self.fail(f"translation {T[:3, 3].tolist()} is beyond {MAX_TRANSLATION_M:g} m: millimetres? pass metres", key)
        U, _, Vt = np.linalg.svd(R)  # snap a rounded rotation
        T[:3, :3] = U @ Vt
        return T

    def _get(self, key: str, default: Any) -> Any:
        if key in self.value:
            return self.value[key]
        if default is ...:
            self.fail("missing", key)
        return default


def _is_number(v: Any) -> bool:
    return is_real(v) and math.isfinite(v)
