"""The camera backends: RealSense through a pyrealsense2 software device, the Zivid
point-cloud conversion, ROS image topics from a publisher process, and replay."""

from __future__ import annotations

import sys

import numpy as np
import pytest
from ros_image_publisher import K as PUBLISHED_K
from ros_image_publisher import synthetic

from avsi_gym.dvrk.camera import (
    CameraError,
    CameraFrame,
    RealSenseCamera,
    ReplayCamera,
    RosCamera,
    zivid_xyz_to_depth,
)
from avsi_gym.perception.deproject import deproject

# ---- RealSense ------------------------------------------------------------------


def _software_realsense(depth_raw: np.ndarray, rgb: np.ndarray, fx: float, units: float):
    """A rs.software_device with a z16 depth and an rgb8 colour stream (identity extrinsics),
    and a function feeding it one frame pair and returning the syncer's frameset."""
    import pyrealsense2 as rs  # in the test extra (needs libusb-1.0-0, which install_ros.sh installs)
    H, W = depth_raw.shape

    def intrinsics():
        i = rs.intrinsics()
        i.width, i.height, i.fx, i.fy, i.ppx, i.ppy = W, H, fx, fx, (W - 1) / 2, (H - 1) / 2
        i.model, i.coeffs = rs.distortion.none, [0.0] * 5
        return i

    def stream(kind, uid, fmt, bpp):
        s = rs.video_stream()
        s.type, s.index, s.uid, s.width, s.height, s.fps, s.bpp, s.fmt = kind, 0, uid, W, H, 30, bpp, fmt
        s.intrinsics = intrinsics()
        return s

    dev = rs.software_device()
    depth_sensor, colour_sensor = dev.add_sensor("Depth"), dev.add_sensor("Color")
    depth_profile = depth_sensor.add_video_stream(stream(rs.stream.depth, 0, rs.format.z16, 2))
    colour_profile = colour_sensor.add_video_stream(stream(rs.stream.color, 1, rs.format.rgb8, 3))
    depth_sensor.add_read_only_option(rs.option.depth_units, units)
    extrinsics = rs.extrinsics()
    extrinsics.rotation, extrinsics.translation = [1, 0, 0, 0, 1, 0, 0, 0, 1], [0, 0, 0]
    depth_profile.register_extrinsics_to(colour_profile, extrinsics)
    dev.create_matcher(rs.matchers.default)
    syncer = rs.syncer()
    for sensor, profile in ((depth_sensor, depth_profile), (colour_sensor, colour_profile)):
        sensor.open(profile)
        sensor.start(syncer)
    counter = [0]

    def feed_pair():
        n = counter[0] = counter[0] + 1
        for sensor, profile, pixels, bpp in ((depth_sensor, depth_profile, depth_raw, 2), (colour_sensor, colour_profile, rgb, 3)):
            f = rs.software_video_frame()
            f.pixels, f.stride, f.bpp, f.timestamp, f.frame_number = pixels, W * bpp, bpp, 1000.0 * n, n
            f.domain, f.profile = rs.timestamp_domain.hardware_clock, profile.as_video_stream_profile()
            sensor.on_video_frame(f)

    def feed_and_wait():
        """A live pipeline yields matched sets; the syncer may first yield a lone frame."""
        for _ in range(10):
            feed_pair()
            frameset = syncer.wait_for_frames(5000)
            if frameset.size() == 2:
                return frameset
        raise AssertionError("the software device never gave a depth + colour set")

    return dev, feed_and_wait


def test_realsense_software_device_gives_metric_depth_and_K():
    H, W, fx, units = 48, 64, 60.0, 1e-4  # 0.1 mm per count, as the D400 high-accuracy preset
    v, u = np.mgrid[0:H, 0:W]
    depth_m = 0.40 + 0.001 * u  # a tilted plane, 40-46 cm
    depth_raw = np.round(depth_m / units).astype(np.uint16)
    depth_raw[10:14, 20:30] = 0  # a hole
    rgb = np.stack([u * 4, v * 5, np.full_like(u, 77)], axis=2).astype(np.uint8)
    dev, feed = _software_realsense(depth_raw, rgb, fx, units)
    camera = RealSenseCamera(wait_for_frames=feed)
    frame = camera.capture()
    np.testing.assert_array_equal(frame.rgb, rgb)
    np.testing.assert_allclose(frame.K, [[fx, 0, (W - 1) / 2], [0, fx, (H - 1) / 2], [0, 0, 1]], atol=1e-5)
    assert frame.depth.dtype == np.float32
    inner = (slice(2, -2), slice(2, -2))  # alignment may drop the border pixels
    valid = frame.depth[inner] > 0
    assert valid.mean() > 0.9
    error = np.abs(frame.depth[inner][valid] - (depth_raw[inner] * units)[valid])
    # rs.align reprojects every pixel: a few land one pixel over (1 mm on this plane)
    assert np.mean(error <= 2 * units) > 0.99 and error.max() < 1.5e-3
    assert (frame.depth[11:13, 22:28] == 0).all()
    rgbd = frame.to_rgbd(np.eye(4))
    p = deproject(np.pad(np.ones((1, 1), bool), ((24, H - 25), (40, W - 41))), rgbd.depth, rgbd.K)[0]
    np.testing.assert_allclose(p, depth_raw[24, 40] * units * np.array([(40 - (W - 1) / 2) / fx, (24 - (H - 1) / 2) / fx, 1.0]), atol=1e-4)
    assert frame.stamp > 0


# ---- Zivid ------------------------------------------------------------------------


def _zivid_like(H: int = 120, W: int = 160, K=((1800.0, 0, 79.3), (0, 1795.0, 60.1), (0, 0, 1))) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """An organised point cloud as copy_data('xyz') returns it: float32 mm, NaN holes."""
    K = np.asarray(K)
    v, u = np.mgrid[0:H, 0:W]
    z_m = 0.50 + 0.0004 * u - 0.0002 * v
    x_m, y_m = (u - K[0, 2]) / K[0, 0] * z_m, (v - K[1, 2]) / K[1, 1] * z_m
    xyz = (np.stack([x_m, y_m, z_m], axis=2) * 1000.0).astype(np.float32)
    xyz[40:60, 50:90] = np.nan  # no point (occlusion, specularity)
    xyz[0, :] = np.nan
    return xyz, z_m, K


def test_zivid_point_cloud_to_metric_depth_and_K():
    xyz, z_m, K = _zivid_like()
    depth, K_fit = zivid_xyz_to_depth(xyz)
    assert depth.dtype == np.float32 and depth.shape == z_m.shape
    assert (depth[40:60, 50:90] == 0).all() and (depth[0] == 0).all()
    ok = depth > 0
    np.testing.assert_allclose(depth[ok], z_m[ok], rtol=1e-6)
    np.testing.assert_allclose(K_fit, K, atol=0.05)
    rgbd = CameraFrame(np.zeros((*depth.shape, 3), np.uint8), depth, K_fit, 0.0).to_rgbd(np.eye(4))
    mask = np.zeros(depth.shape, bool)
    mask[80, 120] = True
    np.testing.assert_allclose(deproject(mask, rgbd.depth, rgbd.K)[0] * 1000.0, xyz[80, 120], atol=0.01)


def test_zivid_conversion_refuses_what_is_not_a_pinhole_cloud():
    xyz, _, _ = _zivid_like()
    with pytest.raises(ValueError, match="only 0 valid points"):
        zivid_xyz_to_depth(np.full_like(xyz, np.nan))
    scrambled = xyz.reshape(-1, 3)[np.random.default_rng(0).permutation(xyz.shape[0] * xyz.shape[1])].reshape(xyz.shape)
    with pytest.raises(ValueError, match="not a pinhole image"):
        zivid_xyz_to_depth(scrambled)
    with pytest.raises(ValueError, match=r"\(H, W, 3\)"):
        zivid_xyz_to_depth(xyz[..., :2])


# ---- ROS image topics -------------------------------------------------------------


@pytest.fixture(params=[1, 2], ids=["ros1", "ros2"])
def node(request):
    harness = request.getfixturevalue("ros" if request.param == 1 else "ros2")
    yield harness
    harness.kill_all()


@pytest.mark.parametrize("variant", ["bgr8-16UC1", "rgb8-32FC1"])
def test_ros_image_topics_round_trip(node, variant):
    ns = node.namespace("camera")
    argv = [sys.executable, "tests/ros_image_publisher.py", ns, variant, str(node.version)]
    node.start(f"images{ns.replace('/', '_')}", argv, "publishing")
    camera = RosCamera(node.bus, f"{ns}/rgb", f"{ns}/depth", f"{ns}/info", depth_scale_m=0.001, timeout_s=10.0)
    try:
        frame = camera.capture()
    finally:
        camera.close()
    rgb, depth = synthetic()
    np.testing.assert_array_equal(frame.rgb, rgb)
    np.testing.assert_allclose(frame.depth, depth, atol=0.0006)  # 16UC1 is rounded to 1 mm
    assert (frame.depth[:3, :4] == 0).all() and frame.depth.dtype == np.float32
    np.testing.assert_allclose(frame.K, PUBLISHED_K)
    assert frame.to_rgbd(np.eye(4)).shape == depth.shape


def test_ros_camera_names_the_silent_topic(node):
    camera = RosCamera(node.bus, "/nobody/rgb", "/nobody/depth", "/nobody/info", timeout_s=0.3)
    try:
        with pytest.raises(CameraError, match=r"nothing new on /nobody/rgb, /nobody/depth, /nobody/info within 0.3 s"):
            camera.capture()
    finally:
        camera.close()


# ---- replay -----------------------------------------------------------------------


def test_replay_plays_a_run_folder_in_order(tmp_path):
    rgb, depth = synthetic()
    (tmp_path / "frames").mkdir()
    for i in range(3):
        CameraFrame(rgb, depth + 0.01 * i, PUBLISHED_K, 10.0 + i).save(tmp_path / "frames" / f"{i:06d}.npz")
    camera = ReplayCamera(tmp_path)
    frames = [camera.capture() for _ in range(3)]
    assert [f.stamp for f in frames] == [10.0, 11.0, 12.0]
    np.testing.assert_allclose(frames[2].depth, depth + 0.02)
    with pytest.raises(CameraError, match="all 3 frames"):
        camera.capture()
    with pytest.raises(CameraError, match="no frames"):
        ReplayCamera(tmp_path / "nothing")
