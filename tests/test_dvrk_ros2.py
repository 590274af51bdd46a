"""ROS 2 over DDS (``avsi_gym.dvrk.ros2``): the messages' bytes as ROS 2 lays them out, and the
transport's naming, stamps and quality of service on a real Cyclone DDS domain on loopback.

The CDR here is built by hand from the CDR rules (XCDR1, what ROS 2's RMWs send): a 4-byte
encapsulation header (``00 01`` little-endian, ``00 00`` big-endian), then each field in its
``.msg`` order, aligned to its own size counted from after the header; a string is a uint32
length that counts its NUL, the bytes and the NUL; a sequence is a uint32 count and its
elements; a fixed array (``float64[9]``) has no count. A type that is a field short, a field
out of order or a float32 where ROS 2 has a float64 fails these byte for byte.
"""

from __future__ import annotations

import struct
import sys
import threading
import time

import numpy as np
import pytest
from dvrk_harness import wait_for

from avsi_gym.dvrk import ros2_msgs as msgs
from avsi_gym.dvrk.config import ConfigError, parse_config, with_ros_arguments
from avsi_gym.dvrk.ros2 import DOMAIN_ID_MAX, dds_topic_name, message_class, time_msg


class Cdr:
    """Plain CDR written by hand (the reference the types are checked against)."""

    def __init__(self, endian: str = "<") -> None:
        self.endian, self.body = endian, bytearray()

    def _align(self, n: int) -> None:
        self.body += b"\0" * (-len(self.body) % n)

    def _put(self, code: str, *values) -> Cdr:
        size = struct.calcsize(code)
        self._align(size)
        self.body += struct.pack(self.endian + code * len(values), *values)
        return self

    def u8(self, v: int) -> Cdr:
        return self._put("B", v)

    def u32(self, v: int) -> Cdr:
        return self._put("I", v)

    def i32(self, v: int) -> Cdr:
        return self._put("i", v)

    def f64(self, *v: float) -> Cdr:
        return self._put("d", *v)

    def string(self, s: str) -> Cdr:
        raw = s.encode() + b"\0"
        self.u32(len(raw))
        self.body += raw
        return self

    def header(self, sec: int, nanosec: int, frame_id: str) -> Cdr:
        return self.i32(sec).u32(nanosec).string(frame_id)

    def seq_f64(self, values) -> Cdr:
        self.u32(len(values))
        return self.f64(*values) if values else self

    def octets(self, raw: bytes) -> Cdr:
        self.u32(len(raw))
        self.body += raw
        return self

    def bytes(self) -> bytes:
        encapsulation = b"\x00\x01\x00\x00" if self.endian == "<" else b"\x00\x00\x00\x00"
        return encapsulation + bytes(self.body)


def _wire(msg) -> bytes:
    """What a writer sends: the sample serialised little-endian, XCDR1, padded to 4 bytes (DDS)."""
    raw = msg.serialize()
    return raw + b"\0" * (-len(raw) % 4)


def _padded(raw: bytes) -> bytes:
    return raw + b"\0" * (-len(raw) % 4)


def _pose_stamped(endian="<") -> bytes:
    return Cdr(endian).header(1, 2, "base").f64(0.1, -0.2, 0.3).f64(0.0, 0.0, 0.6, 0.8).bytes()


def test_pose_stamped_is_laid_out_as_ros2s():
    msg = msgs.PoseStamped()
    msg.header.stamp, msg.header.frame_id = msgs.Time(sec=1, nanosec=2), "base"
    msg.pose.position.x, msg.pose.position.y, msg.pose.position.z = 0.1, -0.2, 0.3
    msg.pose.orientation.z, msg.pose.orientation.w = 0.6, 0.8
    expected = _pose_stamped()
    assert expected[4 + 17:4 + 24] == b"\0" * 7  # "base\0" ends at 17: the float64 starts 8-aligned at 24
    assert _wire(msg) == _padded(expected)
    assert msgs.PoseStamped.deserialize(expected) == msg


def test_joint_state_strings_and_sequences():
    msg = msgs.JointState(name=["jaw", "ab"], position=[0.5], velocity=[], effort=[-1.0, 2.0])
    msg.header.stamp = msgs.Time(sec=7, nanosec=999_999_999)
    cdr = Cdr().header(7, 999_999_999, "").u32(2).string("jaw").string("ab").seq_f64([0.5]).seq_f64([]).seq_f64([-1.0, 2.0])
    assert _wire(msg) == _padded(cdr.bytes())
    assert msgs.JointState.deserialize(cdr.bytes()) == msg


def test_big_endian_cdr_from_another_machine_decodes():
    """A node on a big-endian machine sends ``00 00`` CDR: every number is read byte-swapped."""
    pose = msgs.PoseStamped.deserialize(_pose_stamped(">"))
    assert (pose.header.stamp.sec, pose.header.stamp.nanosec, pose.header.frame_id) == (1, 2, "base")
    assert (pose.pose.position.x, pose.pose.position.y, pose.pose.orientation.w) == (0.1, -0.2, 0.8)
    js = msgs.JointState.deserialize(Cdr(">").header(3, 4, "j").u32(1).string("jaw").seq_f64([1.25]).seq_f64([]).seq_f64([]).bytes())
    assert js.name == ["jaw"] and js.position == [1.25] and js.header.stamp.sec == 3


def test_camera_info_fixed_arrays_have_no_count():
    K = [500.0, 0.0, 320.0, 0.0, 510.0, 240.0, 0.0, 0.0, 1.0]
    msg = msgs.CameraInfo(height=480, width=640, distortion_model="plumb_bob", d=[0.1, 0.0, 0.0, 0.0, 0.0], k=K)
    msg.header.frame_id = "camera"
    cdr = (Cdr().header(0, 0, "camera").u32(480).u32(640).string("plumb_bob").seq_f64([0.1, 0.0, 0.0, 0.0, 0.0])
           .f64(*K).f64(*[0.0] * 9).f64(*[0.0] * 12).u32(0).u32(0)
           .u32(0).u32(0).u32(0).u32(0).u8(0))  # fmt: skip
    assert _wire(msg) == _padded(cdr.bytes())


def test_image_data_is_one_block_of_bytes_each_way():
    pixels = np.arange(2 * 3 * 3, dtype=np.uint8).reshape(2, 3, 3)
    msg = msgs.Image(height=2, width=3, encoding="rgb8", is_bigendian=0, step=9, data=pixels.tobytes())
    cdr = Cdr().header(0, 0, "").u32(2).u32(3).string("rgb8").u8(0).u32(9).octets(pixels.tobytes())
    assert _wire(msg) == _padded(cdr.bytes())
    back = msgs.Image.deserialize(cdr.bytes())
    assert isinstance(back.data, bytes) and back.data == pixels.tobytes()
    assert _wire(msgs.Image(data=pixels)) == _wire(msgs.Image(data=pixels.tobytes()))  # any buffer writes the same
    assert _wire(msgs.Image(data=list(pixels.ravel()))) == _wire(msgs.Image(data=pixels.tobytes()))


def test_crtk_std_and_clock_messages():
    op = msgs.OperatingState(state="ENABLED", is_homed=True, is_busy=False)
    assert _wire(op) == _padded(Cdr().header(0, 0, "").string("ENABLED").u8(1).u8(0).bytes())
    cmd = msgs.StringStamped(string="home")
    assert _wire(cmd) == _padded(Cdr().header(0, 0, "").string("home").bytes())
    assert _wire(msgs.Empty()) == _padded(Cdr().u8(0).bytes())  # rosidl's one-byte placeholder
    assert _wire(msgs.Clock(clock=msgs.Time(sec=5, nanosec=6))) == Cdr().i32(5).u32(6).bytes()
    wrench = msgs.WrenchStamped()
    wrench.wrench.force.z = 1.5
    assert _wire(wrench) == _padded(Cdr().header(0, 0, "").f64(0.0, 0.0, 1.5, 0.0, 0.0, 0.0).bytes())


def test_dds_names_of_ros2_topics_and_types():
    assert dds_topic_name("/PSM1/jaw/measured_js") == "rt/PSM1/jaw/measured_js"
    for bad in ("PSM1/measured_cp", "/PSM1//measured_cp", "/PSM1/"):
        with pytest.raises(ValueError, match="absolute"):
            dds_topic_name(bad)
    assert message_class("geometry_msgs/msg/PoseStamped") is message_class("geometry_msgs/PoseStamped") is msgs.PoseStamped
    assert msgs.PoseStamped.__idl_typename__ == "geometry_msgs::msg::dds_::PoseStamped_"
    assert msgs.OperatingState.__idl_typename__ == "crtk_msgs::msg::dds_::OperatingState_"
    with pytest.raises(ValueError, match="no ROS 2 message 'nav_msgs/Odometry'"):
        message_class("nav_msgs/Odometry")


def test_stamps_carry_nanoseconds_into_seconds():
    assert time_msg(1.5) == msgs.Time(sec=1, nanosec=500_000_000)
    assert time_msg(1.9999999999) == msgs.Time(sec=2, nanosec=0)
    assert time_msg(0.0) == msgs.Time(sec=0, nanosec=0)
    with pytest.raises(ValueError, match="finite"):
        time_msg(float("nan"))


# ---- the transport on a real domain -------------------------------------------------------


def _collect(bus, topic: str, ros_type: str, qos: str, depth: int = 10):
    got, lock = [], threading.Lock()

    def on(msg) -> None:
        with lock:
            got.append(msg)

    return got, bus.subscribe(topic, ros_type, on, qos=qos, depth=depth)


def test_a_latched_topic_reaches_a_subscriber_that_joins_later(ros2):
    topic = f"{ros2.namespace('latched')}/state"
    pub = ros2.bus.publisher(topic, "std_msgs/String", qos="latched")
    pub.publish(msgs.String(data="before anyone listened"))
    got, sub = _collect(ros2.bus, topic, "std_msgs/String", "latched")
    volatile, vsub = _collect(ros2.bus, topic, "std_msgs/String", "events")
    try:
        wait_for(lambda: got, 5.0, "the latched sample")
        assert {m.data for m in got} == {"before anyone listened"}
        time.sleep(0.3)
        assert volatile == []  # an events subscription only hears what is sent after it joined
        pub.publish(msgs.String(data="after"))
        wait_for(lambda: volatile, 5.0, "the new sample")
        assert [m.data for m in volatile] == ["after"]
    finally:
        sub.close()
        vsub.close()
        pub.close()


def test_events_arrive_in_order_and_counts_see_each_other(ros2):
    """Across processes: a subprocess publishes 50 numbered commands; none is lost or reordered,
    both ends count the other as matched, and its exit hands the callback nothing (DDS tells the
    reader its writer is gone with a sample that carries no message)."""
    topic = f"{ros2.namespace('events')}/cmd"
    got, sub = _collect(ros2.bus, topic, "std_msgs/String", "events", depth=100)
    code = (
        "import sys, time\n"
        "from avsi_gym.dvrk.ros import open_bus\n"
        "bus = open_bus(2)\n"
        f"pub = bus.publisher({topic!r}, 'std_msgs/String', qos='events', depth=100)\n"
        "deadline = time.monotonic() + 20\n"
        "while pub.subscriber_count() == 0 and time.monotonic() < deadline: time.sleep(0.02)\n"
        "print('matched', pub.subscriber_count(), flush=True)\n"
        "String = bus.message('std_msgs/String')\n"
        "for i in range(50): pub.publish(String(data=str(i)))\n"
        "time.sleep(1.0)\n"
    )
    proc = ros2.start("events_publisher", [sys.executable, "-c", code], "matched 1")
    try:
        wait_for(lambda: len(got) == 50, 10.0, "50 commands")
        assert sub.publisher_count() == 1
        proc.wait(timeout=30)
        wait_for(lambda: sub.publisher_count() == 0, 10.0, "the writer's departure")
        time.sleep(0.3)
        assert [m.data for m in got] == [str(i) for i in range(50)]
    finally:
        sub.close()
        ros2.kill_all()


def test_a_frame_of_megabytes_arrives_whole(ros2):
    topic = f"{ros2.namespace('camera')}/rgb"
    got, sub = _collect(ros2.bus, topic, "sensor_msgs/Image", "stream", depth=1)
    pub = ros2.bus.publisher(topic, "sensor_msgs/Image")
    rgb = np.random.default_rng(0).integers(0, 255, (720, 1280, 3), dtype=np.uint8)
    try:
        wait_for(lambda: pub.subscriber_count() > 0, 5.0, "the subscription")
        pub.publish(msgs.Image(height=720, width=1280, encoding="rgb8", step=1280 * 3, data=rgb.tobytes()))
        wait_for(lambda: got, 10.0, "the frame")
        assert np.array_equal(np.frombuffer(got[0].data, np.uint8).reshape(720, 1280, 3), rgb)
    finally:
        sub.close()
        pub.close()


def test_an_idle_bus_sleeps():
    """With nothing left to read (every subscription closed, an image one's thread ended too) the
    dispatch threads wait: Cyclone's wait on an empty waitset returns at once, which once spun a core."""
    from avsi_gym.dvrk.ros2 import Ros2Bus

    bus = Ros2Bus(DOMAIN_ID_MAX - 1, localhost_only=True)  # a domain of its own, so nothing arrives
    try:
        for ros_type in ("std_msgs/String", "sensor_msgs/Image"):
            bus.subscribe("/idle/topic", ros_type, lambda m: None).close()
        threads = {t.name for t in threading.enumerate()}
        assert "avsi-ros2-dispatch" in threads and "avsi-ros2-/idle/topic" not in threads
        cpu, wall = time.process_time(), time.monotonic()
        time.sleep(1.0)
        assert time.process_time() - cpu < 0.3 * (time.monotonic() - wall)
    finally:
        bus.close()


# ---- choosing ROS 2 -------------------------------------------------------------------------


def _config(ros: dict) -> dict:
    from avsi_gym.dvrk.config import EXAMPLE
    from avsi_gym.strict_yaml import load_yaml

    doc = load_yaml(EXAMPLE)
    doc["ros"] = ros
    return doc


def test_the_config_chooses_ros2_and_refuses_the_other_versions_keys():
    config = parse_config(_config({"version": 2, "domain_id": 7, "localhost_only": True}))
    assert (config.ros_version, config.domain_id, config.localhost_only, config.master_uri) == (2, 7, True, None)
    assert parse_config(_config({})).ros_version == 1
    for ros, message in (
        ({"version": 3}, r"ros.version: must be one of 1, 2, got 3"),
        ({"version": 2, "master_uri": "http://127.0.0.1:11311"}, r"ros.master_uri: is for ROS 1, and this file says ros.version: 2"),
        ({"domain_id": 3}, r"ros.domain_id: is for ROS 2, and this file says ros.version: 1"),
        ({"version": 2, "domain_id": DOMAIN_ID_MAX + 1}, rf"ros.domain_id: must be an integer in 0..{DOMAIN_ID_MAX}"),
        ({"version": 2, "localhost_only": "yes"}, r"ros.localhost_only: must be true or false"),
    ):
        with pytest.raises(ConfigError, match=message):
            parse_config(_config(ros))


def test_the_command_line_switches_a_config_to_ros2():
    import argparse

    from avsi_gym.dvrk.ros import add_ros_arguments

    parser = argparse.ArgumentParser()
    add_ros_arguments(parser, default_version=None)
    ros1 = parse_config(_config({"master_uri": "http://127.0.0.1:11311"}))
    switched = with_ros_arguments(ros1, parser.parse_args(["--ros", "2", "--domain-id", "9", "--localhost-only"]))
    assert (switched.ros_version, switched.domain_id, switched.localhost_only, switched.master_uri) == (2, 9, True, None)
    assert with_ros_arguments(ros1, parser.parse_args([])).master_uri == "http://127.0.0.1:11311"  # nothing asked: as the file says
    with pytest.raises(ConfigError, match="--domain-id and --localhost-only are for ROS 2; pass --ros 2"):
        with_ros_arguments(ros1, parser.parse_args(["--domain-id", "9"]))
