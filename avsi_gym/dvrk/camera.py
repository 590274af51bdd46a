"""The RGBD cameras of the hardware wrapper behind one interface: ``Camera.capture() -> CameraFrame``.

Whatever the camera, the perception pipeline gets the same thing: RGB uint8
(H, W, 3), depth float32 metres registered to the RGB pixels (0 = missing), the
pinhole ``K`` of those pixels (OpenCV convention, see
:mod:`avsi_gym.perception.frames`) and a time stamp. :meth:`CameraFrame.to_rgbd`
adds the calibrated ``T_world_cam`` and gives the pipeline's :class:`RGBDFrame`.

Backends (``camera.backend`` in dvrk.yaml):

    realsense  Intel RealSense through pyrealsense2 (depth aligned to colour)
    zivid      Zivid through its SDK; point clouds in mm -> metric depth + K (:func:`zivid_xyz_to_depth`)
    ros        sensor_msgs/Image rgb8/bgr8 + 16UC1/32FC1 depth + CameraInfo (ROS 1 or 2), decoded with numpy
               (cv_bridge is not installable here, and numpy is all it takes)
    replay     the frames a run folder recorded (``frames/*.npz``)

Every vendor SDK and ROS is imported only when its backend is opened, so this
module imports on any machine.
"""

from __future__ import annotations

import threading
import time
from abc import ABC, abstractmethod
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from avsi_gym.dvrk.ros import Bus
from avsi_gym.perception.frames import RGBDFrame

ZIVID_MIN_POINTS = 100
"""Fewer valid points than this cannot pin down a pinhole K by least squares."""
ZIVID_K_RESIDUAL_PX = 0.5
"""An organised point cloud whose points reproject further than this (RMS) from
their pixel centres under the fitted K is not a pinhole image: refuse it."""


class CameraError(RuntimeError):
    """A camera that cannot deliver a frame; the message names the camera and why."""


@dataclass(frozen=True, eq=False)
class CameraFrame:
    """One capture: RGB, registered metric depth, intrinsics, time stamp (s, camera or ROS clock)."""

    rgb: np.ndarray  # (H, W, 3) uint8
    depth: np.ndarray  # (H, W) float32, metres, 0 = missing
    K: np.ndarray  # (3, 3)
    stamp: float

    def to_rgbd(self, T_world_cam: np.ndarray) -> RGBDFrame:
        """The pipeline's validated frame (raises ``ValueError`` naming a bad array)."""
        return RGBDFrame(self.rgb, self.depth, self.K, T_world_cam)

    def save(self, path: Path) -> None:
        """As ``.npz`` (rgb, depth, K, stamp): what :class:`ReplayCamera` reads back."""
        np.savez_compressed(path, rgb=self.rgb, depth=self.depth, K=self.K, stamp=np.float64(self.stamp))

    @classmethod
    def load(cls, path: Path) -> CameraFrame:
        with np.load(path) as z:
            return cls(z["rgb"], z["depth"], z["K"], float(z["stamp"]))


class Camera(ABC):
    """An RGBD camera; ``capture`` blocks until a new frame (or raises :class:`CameraError`)."""

    name: str = "camera"

    @abstractmethod
    def capture(self) -> CameraFrame:
        """The next frame."""

    def close(self) -> None:
        """Release the device or subscriptions."""


# ---- Zivid --------------------------------------------------------------------


def zivid_xyz_to_depth(xyz_mm: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Metric depth and the pinhole K of an organised Zivid point cloud.

    ``xyz_mm`` is ``PointCloud.copy_data("xyz")``: (H, W, 3) float32 in the
    camera frame, **millimetres**, NaN where there is no point. Depth is z in
    metres (0 where NaN). K is fitted by least squares to the pixels: pixel
    ``(u, v)`` sees ``u = fx * x / z + cx`` and ``v = fy * y / z + cy``
    (Zivid's cloud is already undistorted and registered to its RGB). Raises
    ``ValueError`` for too few points or a cloud that is not a pinhole image.
    """
    xyz = np.asarray(xyz_mm, dtype=np.float64)
    if xyz.ndim != 3 or xyz.shape[2] != 3:
        raise ValueError(f"xyz must be an organised (H, W, 3) point cloud, got shape {xyz.shape}")
    z = xyz[..., 2]
    valid = np.isfinite(xyz).all(axis=2) & (z > 0)
    if valid.sum() < ZIVID_MIN_POINTS:
        raise ValueError(f"only {int(valid.sum())} valid points (need {ZIVID_MIN_POINTS}) to fit the intrinsics")
    v, u = np.nonzero(valid)
    x_over_z, y_over_z = xyz[v, u, 0] / z[v, u], xyz[v, u, 1] / z[v, u]
    fx, cx, res_u = _fit_line(x_over_z, u)
    fy, cy, res_v = _fit_line(y_over_z, v)
    rms = float(np.sqrt(np.mean(res_u**2 + res_v**2)))
    if not (fx > 0 and fy > 0) or rms > ZIVID_K_RESIDUAL_PX:
        raise ValueError(f"the point cloud is not a pinhole image (fx {fx:.4g}, fy {fy:.4g}, reprojection RMS {rms:.3g} px)")
    depth = np.where(valid, z / 1000.0, 0.0).astype(np.float32)
    K = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
    return depth, K


def _fit_line(x: np.ndarray, y: np.ndarray) -> tuple[float, float, np.ndarray]:
    """Slope, intercept and residuals of ``y ~ slope * x + intercept``."""
    A = np.stack([x, np.ones_like(x)], axis=1)
    (slope, intercept), *_ = np.linalg.lstsq(A, y, rcond=None)
    return float(slope), float(intercept), y - A @ [slope, intercept]


class ZividCamera(Camera):
    """A Zivid camera through its Python SDK (``zivid``, built against the native SDK: install it on the lab machine)."""

    name = "zivid"

    def __init__(self, settings_file: str | None = None) -> None:
        try:
            import zivid
        except ImportError as exc:
            raise CameraError(f"zivid: the Zivid SDK's Python package cannot be imported ({exc}); install the Zivid SDK and 'pip install zivid'") from None
        self._app = zivid.Application()
        try:
            self._camera = self._app.connect_camera()
        except RuntimeError as exc:
            raise CameraError(f"zivid: no camera connected ({exc})") from None
        if settings_file:
            self._settings = zivid.Settings.load(settings_file)
        else:
            self._settings = zivid.Settings(acquisitions=[zivid.Settings.Acquisition()])

    def capture(self) -> CameraFrame:
        frame = self._camera.capture(self._settings)
        cloud = frame.point_cloud()
        depth, K = zivid_xyz_to_depth(cloud.copy_data("xyz"))
        rgb = np.ascontiguousarray(cloud.copy_data("rgba")[..., :3])
        return CameraFrame(rgb, depth, K, time.time())

    def close(self) -> None:
        self._camera.disconnect()


# ---- RealSense ----------------------------------------------------------------


def realsense_frameset_to_frame(frameset: Any, align: Any, depth_units_m: float | None = None) -> CameraFrame:
    """A pyrealsense2 frameset -> :class:`CameraFrame`: depth aligned to colour, scaled to metres.

    ``align`` is an ``rs.align(rs.stream.color)``; K is the colour stream's
    intrinsics (the aligned depth shares them). ``depth_units_m`` overrides the
    frame's own depth unit (``get_units``, metres per raw count).
    """
    aligned = align.process(frameset)
    depth_frame, color_frame = aligned.get_depth_frame(), aligned.get_color_frame()
    if not depth_frame or not color_frame:
        raise CameraError("realsense: the frameset lacks a depth or a colour frame")
    units = float(depth_units_m or depth_frame.get_units())
    depth = np.asanyarray(depth_frame.get_data()).astype(np.float32) * np.float32(units)
    color = np.asanyarray(color_frame.get_data())
    fmt = str(color_frame.profile.format())
    if fmt.endswith("bgr8"):
        color = color[..., ::-1]
    elif not fmt.endswith("rgb8"):
        raise CameraError(f"realsense: colour format {fmt} is not rgb8 or bgr8")
    i = color_frame.profile.as_video_stream_profile().get_intrinsics()
    K = np.array([[i.fx, 0.0, i.ppx], [0.0, i.fy, i.ppy], [0.0, 0.0, 1.0]])
    return CameraFrame(np.ascontiguousarray(color), depth, K, float(frameset.get_timestamp()) / 1000.0)


class RealSenseCamera(Camera):
    """An Intel RealSense through ``pyrealsense2``: colour rgb8 and z16 depth aligned to it.

    ``wait_for_frames`` is any callable returning a frameset (a live
    ``rs.pipeline``'s by default; a ``rs.syncer``'s in tests with a
    ``rs.software_device``), so that the conversion is the same code either way.
    """

    name = "realsense"

    def __init__(
        self,
        serial: str | None = None,
        width: int = 1280,
        height: int = 720,
        fps: int = 30,
        timeout_s: float = 5.0,
        wait_for_frames: Callable[[], Any] | None = None,
    ) -> None:
        rs = import_realsense()
        self._align = rs.align(rs.stream.color)
        self._pipeline = None
        if wait_for_frames is None:
            pipeline, config = rs.pipeline(), rs.config()
            if serial:
                config.enable_device(str(serial))
            config.enable_stream(rs.stream.depth, int(width), int(height), rs.format.z16, int(fps))
            config.enable_stream(rs.stream.color, int(width), int(height), rs.format.rgb8, int(fps))
            try:
                pipeline.start(config)
            except RuntimeError as exc:
                raise CameraError(f"realsense: cannot start {width}x{height}@{fps} on {serial or 'the first device'} ({exc})") from None
            self._pipeline = pipeline
            wait_for_frames = lambda: pipeline.wait_for_frames(int(timeout_s * 1000))  # noqa: E731
        self._wait = wait_for_frames

    def capture(self) -> CameraFrame:
        try:
            frameset = self._wait()
        except RuntimeError as exc:
            raise CameraError(f"realsense: no frames ({exc})") from None
        return realsense_frameset_to_frame(frameset, self._align)

    def close(self) -> None:
        if self._pipeline is not None:
            self._pipeline.stop()


def import_realsense():
    try:
        import pyrealsense2 as rs
    except ImportError as exc:
        raise CameraError(
            f"realsense: pyrealsense2 cannot be imported ({exc}); 'pip install pyrealsense2' "
            "(on Debian it also needs 'apt-get install libusb-1.0-0')"
        ) from None
    return rs


# ---- ROS image topics ---------------------------------------------------------

_COLOUR_ENCODINGS = {"rgb8": (3, False), "bgr8": (3, True), "rgba8": (4, False), "bgra8": (4, True)}
_DEPTH_ENCODINGS = {"16UC1": np.uint16, "mono16": np.uint16, "32FC1": np.float32}


def _image_array(msg: Any, dtype: np.dtype, channels: int) -> np.ndarray:
    """The (H, W[, C]) array of a ``sensor_msgs/Image``, honouring ``step`` padding and endianness."""
    dtype = np.dtype(dtype).newbyteorder(">" if msg.is_bigendian else "<")
    row_bytes = msg.width * channels * dtype.itemsize
    if msg.step < row_bytes or len(msg.data) < msg.step * msg.height:
        raise CameraError(f"image {msg.width}x{msg.height} {msg.encoding}: step {msg.step} / {len(msg.data)} bytes is too short")
    buf = np.frombuffer(bytes(msg.data), dtype=np.uint8).reshape(msg.height, msg.step)[:, :row_bytes]
    arr = np.ascontiguousarray(buf).view(dtype).reshape(msg.height, msg.width, channels)
    return arr.astype(dtype.newbyteorder("="))


def decode_rgb(msg: Any) -> np.ndarray:
    """RGB uint8 (H, W, 3) of an rgb8/bgr8/rgba8/bgra8 ``sensor_msgs/Image``."""
    if msg.encoding not in _COLOUR_ENCODINGS:
        raise CameraError(f"colour image encoding {msg.encoding!r} is not one of {', '.join(_COLOUR_ENCODINGS)}")
    channels, bgr = _COLOUR_ENCODINGS[msg.encoding]
    arr = _image_array(msg, np.uint8, channels)[..., :3]
    return np.ascontiguousarray(arr[..., ::-1] if bgr else arr)


def decode_depth(msg: Any, depth_scale_m: float = 0.001) -> np.ndarray:
    """Depth float32 metres (0 = missing) of a 16UC1 (``depth_scale_m`` per count) or 32FC1 (metres) image."""
    if msg.encoding not in _DEPTH_ENCODINGS:
        raise CameraError(f"depth image encoding {msg.encoding!r} is not one of {', '.join(_DEPTH_ENCODINGS)}")
    raw = _image_array(msg, _DEPTH_ENCODINGS[msg.encoding], 1)[..., 0]
    if raw.dtype == np.uint16:
        return raw.astype(np.float32) * np.float32(depth_scale_m)
    depth = raw.astype(np.float32)
    return np.where(np.isfinite(depth) & (depth > 0), depth, 0.0).astype(np.float32)


def camera_info_K(msg: Any) -> np.ndarray:
    """The 3x3 K of a ``sensor_msgs/CameraInfo`` (its ``K`` field on ROS 1, ``k`` on ROS 2; row-major)."""
    K = np.asarray(msg.K if hasattr(msg, "K") else msg.k, dtype=np.float64).reshape(3, 3)
    if not K[0, 0] > 0:
        raise CameraError("camera_info has no intrinsics (K[0] = 0): is the camera calibrated?")
    return K


def encode_image(array: np.ndarray, encoding: str, image_class: type, stamp: Any = None, frame_id: str = "camera") -> Any:
    """A ``sensor_msgs/Image`` (of ``image_class``, the bus's) of an rgb8 (H, W, 3) uint8 or
    32FC1 (H, W) float32 array (little-endian)."""
    array = np.ascontiguousarray(array)
    expected = {"rgb8": (np.uint8, 3), "32FC1": (np.float32, 2), "16UC1": (np.uint16, 2)}
    if encoding not in expected or array.dtype != expected[encoding][0] or array.ndim != expected[encoding][1]:
        raise ValueError(f"cannot encode a {array.dtype} array of shape {array.shape} as {encoding}")
    msg = image_class(height=array.shape[0], width=array.shape[1], encoding=encoding, is_bigendian=0)
    msg.step = array.shape[1] * array.itemsize * (array.shape[2] if array.ndim == 3 else 1)
    msg.data = array.astype(array.dtype.newbyteorder("<")).tobytes()
    msg.header.frame_id = frame_id
    if stamp is not None:
        msg.header.stamp = stamp
    return msg


def encode_camera_info(K: np.ndarray, width: int, height: int, info_class: type, stamp: Any = None, frame_id: str = "camera") -> Any:
    """A ``sensor_msgs/CameraInfo`` (of ``info_class``, the bus's) of an undistorted pinhole camera."""
    K = np.asarray(K, dtype=np.float64)
    P = np.zeros((3, 4))
    P[:, :3] = K
    msg = info_class(width=int(width), height=int(height), distortion_model="plumb_bob")
    values = [0.0] * 5, K.ravel().tolist(), np.eye(3).ravel().tolist(), P.ravel().tolist()
    names = ("D", "K", "R", "P") if hasattr(msg, "K") else ("d", "k", "r", "p")  # ROS 1's names, ROS 2's
    for name, value in zip(names, values, strict=True):
        setattr(msg, name, value)
    msg.header.frame_id = frame_id
    if stamp is not None:
        msg.header.stamp = stamp
    return msg


class RosCamera(Camera):
    """RGB, depth and camera_info topics (e.g. realsense2_camera's aligned depth), on ROS 1 or 2.

    ``capture`` returns the first set of the three messages that all arrived
    after it was called, so a frame is never older than the call (a stale
    frame would show the scene before the last motion).
    """

    name = "ros"

    def __init__(self, bus: Bus, rgb_topic: str, depth_topic: str, camera_info_topic: str, depth_scale_m: float = 0.001, timeout_s: float = 2.0) -> None:
        self.topics = (rgb_topic, depth_topic, camera_info_topic)
        self.depth_scale_m, self.timeout_s = float(depth_scale_m), float(timeout_s)
        self._bus = bus
        self._cond = threading.Condition()
        self._latest: dict[str, tuple[Any, float]] = {}
        self._subs = [
            bus.subscribe(topic, ros_type, self._on(key))
            for key, topic, ros_type in (
                ("rgb", rgb_topic, "sensor_msgs/Image"), ("depth", depth_topic, "sensor_msgs/Image"), ("info", camera_info_topic, "sensor_msgs/CameraInfo"))
        ]  # fmt: skip

    def _on(self, key: str):
        def callback(msg) -> None:
            with self._cond:
                self._latest[key] = (msg, time.monotonic())
                self._cond.notify_all()

        return callback

    def capture(self) -> CameraFrame:
        called = time.monotonic()
        deadline = called + self.timeout_s
        with self._cond:
            while True:
                fresh = {k: m for k, (m, t) in self._latest.items() if t >= called}
                if len(fresh) == 3:
                    break
                left = deadline - time.monotonic()
                if left <= 0:
                    missing = [topic for key, topic in zip(("rgb", "depth", "info"), self.topics, strict=True) if key not in fresh]
                    raise CameraError(f"ros camera: nothing new on {', '.join(missing)} within {self.timeout_s:.1f} s (is the camera node running?)")
                self._cond.wait(min(left, 0.1))
        rgb, depth = decode_rgb(fresh["rgb"]), decode_depth(fresh["depth"], self.depth_scale_m)
        if rgb.shape[:2] != depth.shape:
            raise CameraError(f"ros camera: rgb {rgb.shape[:2]} and depth {depth.shape} differ: subscribe to the depth aligned to colour")
        return CameraFrame(rgb, depth, camera_info_K(fresh["info"]), self._bus.seconds(fresh["rgb"].header.stamp))

    def close(self) -> None:
        for sub in self._subs:
            sub.close()
        self._subs = []


# ---- replay -------------------------------------------------------------------


class ReplayCamera(Camera):
    """The frames a run recorded, in order (``<run>/frames/*.npz``, or a folder of them)."""

    name = "replay"

    def __init__(self, path: str | Path) -> None:
        path = Path(path)
        folder = path / "frames" if (path / "frames").is_dir() else path
        self.files = sorted(folder.glob("*.npz"))
        if not self.files:
            raise CameraError(f"replay: no frames (*.npz) in {folder}")
        self._next = 0

    def capture(self) -> CameraFrame:
        if self._next >= len(self.files):
            raise CameraError(f"replay: all {len(self.files)} frames of {self.files[0].parent} were played")
        frame = CameraFrame.load(self.files[self._next])
        self._next += 1
        return frame


def open_camera(backend: str, options: dict[str, Any], bus: Bus | None = None) -> Camera:
    """The camera of a dvrk.yaml ``camera`` section (see :data:`avsi_gym.dvrk.config.CAMERA_BACKENDS`);
    the ``ros`` backend subscribes on ``bus`` (the run's node)."""
    if backend == "ros":
        keys = ("rgb_topic", "depth_topic", "camera_info_topic")
        missing = [k for k in keys if k not in options]
        if missing:
            raise CameraError(f"camera backend ros needs {', '.join(missing)}")
        if bus is None:
            raise CameraError("camera backend ros needs the run's ROS node (open_camera(..., bus=open_bus(...)))")
        return RosCamera(bus, **options)
    if backend == "realsense":
        return RealSenseCamera(**options)
    if backend == "zivid":
        return ZividCamera(**options)
    if backend == "replay":
        if "path" not in options:
            raise CameraError("camera backend replay needs path (a run folder)")
        return ReplayCamera(options["path"])
    raise CameraError(f"unknown camera backend {backend!r}")
