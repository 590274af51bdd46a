"""A camera node for tests: publishes a known RGBD frame on three topics at 10 Hz, on ROS 1 or 2.

    python tests/ros_image_publisher.py NAMESPACE {bgr8-16UC1|rgb8-32FC1} [1|2]

The frame is :func:`synthetic` (shared with the test). Messages are packed here
by hand, with padded rows (``step`` > width * pixel size), independently of
``avsi_gym.dvrk.camera``'s encoder, so the round trip tests its decoder honestly.
"""

from __future__ import annotations

import sys
import time

import numpy as np

H, W, PAD = 30, 40, 8
K = np.array([[55.0, 0.0, 19.5], [0.0, 56.0, 14.5], [0.0, 0.0, 1.0]])


def synthetic() -> tuple[np.ndarray, np.ndarray]:
    """RGB uint8 and depth in metres (0 = missing at one corner)."""
    v, u = np.mgrid[0:H, 0:W]
    rgb = np.stack([u * 6, v * 8, (u + v) * 3], axis=2).astype(np.uint8)
    depth = (0.45 + 0.001 * u + 0.002 * v).astype(np.float32)
    depth[:3, :4] = 0.0
    return rgb, depth


def _packed(rows: np.ndarray) -> tuple[bytes, int]:
    """Rows as bytes with PAD junk bytes after each."""
    flat = rows.reshape(rows.shape[0], -1).view(np.uint8)
    padded = np.concatenate([flat, np.full((rows.shape[0], PAD), 0xAB, np.uint8)], axis=1)
    return padded.tobytes(), padded.shape[1]


def main() -> None:
    from avsi_gym.dvrk.ros import open_bus

    ns, variant = sys.argv[1], sys.argv[2]
    version = int(sys.argv[3]) if len(sys.argv) > 3 else 1
    bus = open_bus(version, node_name="image_publisher")  # ROS 2: the domain of $ROS_DOMAIN_ID, loopback per the environment
    Image, Info = bus.message("sensor_msgs/Image"), bus.message("sensor_msgs/CameraInfo")
    rgb, depth = synthetic()
    colour = Image(height=H, width=W, is_bigendian=0)
    depth_msg = Image(height=H, width=W)
    if variant == "bgr8-16UC1":
        colour.encoding = "bgr8"
        colour.data, colour.step = _packed(np.ascontiguousarray(rgb[..., ::-1]))
        depth_msg.encoding, depth_msg.is_bigendian = "16UC1", 1  # big-endian on purpose
        depth_msg.data, depth_msg.step = _packed(np.round(depth * 1000).astype(">u2"))
    else:
        colour.encoding = "rgb8"
        colour.data, colour.step = _packed(rgb)
        d = depth.copy()
        d[d == 0] = np.nan
        depth_msg.encoding, depth_msg.is_bigendian = "32FC1", 0
        depth_msg.data, depth_msg.step = _packed(d.astype("<f4"))
    info = Info(height=H, width=W)
    if version == 1:
        info.K = K.ravel().tolist()
    else:
        info.k = K.ravel().tolist()
    pubs = [bus.publisher(f"{ns}/{t}", c) for t, c in (("rgb", "sensor_msgs/Image"), ("depth", "sensor_msgs/Image"), ("info", "sensor_msgs/CameraInfo"))]
    print("publishing", flush=True)
    while not bus.is_shutdown():
        stamp = bus.stamp()
        for pub, msg in zip(pubs, (colour, depth_msg, info), strict=True):
            msg.header.stamp = stamp
            pub.publish(msg)
        time.sleep(0.1)


if __name__ == "__main__":
    main()
