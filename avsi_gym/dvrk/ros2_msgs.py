"""The ROS 2 messages ``avsi_gym.dvrk`` uses, as Cyclone DDS types that match ROS 2's on the wire.

A ROS 2 node (``rclpy``/``rclcpp`` on any RMW) sends a message of ``pkg/msg/Name`` as the DDS
type ``pkg::msg::dds_::Name_`` on the topic ``rt/<name without its leading slash>``, serialised
as plain CDR (XCDR1, little-endian here) in the order of the ``.msg`` file's fields. Each class
below is that ``.msg`` file field for field (ROS 2 Jazzy; ``crtk_msgs`` from
collaborative-robotics/crtk_msgs, ROS 2 branch), with ROS 2's defaults, so ``Cls()`` is the
message ROS 2 default-constructs. Byte layouts are checked against hand-built CDR in
``tests/test_dvrk_ros2.py``.

Field names are ROS 2's: lower case (``CameraInfo.k``, not ROS 1's ``K``), stamps
``sec``/``nanosec``, no ``Header.seq``; ``Image.data`` (``uint8[]``) is :class:`bytes`.
"""

# No "from __future__ import annotations": cyclonedds resolves the field types at run time.
from dataclasses import dataclass, field

from cyclonedds.idl import IdlStruct
from cyclonedds.idl import types as t


def _ros2(package: str, name: str) -> str:
    return f"{package}::msg::dds_::{name}_"


@dataclass
class Time(IdlStruct, typename=_ros2("builtin_interfaces", "Time")):
    sec: t.int32 = 0
    nanosec: t.uint32 = 0


@dataclass
class Header(IdlStruct, typename=_ros2("std_msgs", "Header")):
    stamp: Time = field(default_factory=Time)
    frame_id: str = ""


@dataclass
class String(IdlStruct, typename=_ros2("std_msgs", "String")):
    data: str = ""


@dataclass
class Empty(IdlStruct, typename=_ros2("std_msgs", "Empty")):
    # IDL has no empty struct: rosidl gives every empty message this one byte
    structure_needs_at_least_one_member: t.uint8 = 0


@dataclass
class Point(IdlStruct, typename=_ros2("geometry_msgs", "Point")):
    x: t.float64 = 0.0
    y: t.float64 = 0.0
    z: t.float64 = 0.0


@dataclass
class Vector3(IdlStruct, typename=_ros2("geometry_msgs", "Vector3")):
    x: t.float64 = 0.0
    y: t.float64 = 0.0
    z: t.float64 = 0.0


@dataclass
class Quaternion(IdlStruct, typename=_ros2("geometry_msgs", "Quaternion")):
    x: t.float64 = 0.0
    y: t.float64 = 0.0
    z: t.float64 = 0.0
    w: t.float64 = 1.0


@dataclass
class Pose(IdlStruct, typename=_ros2("geometry_msgs", "Pose")):
    position: Point = field(default_factory=Point)
    orientation: Quaternion = field(default_factory=Quaternion)


@dataclass
class PoseStamped(IdlStruct, typename=_ros2("geometry_msgs", "PoseStamped")):
    header: Header = field(default_factory=Header)
    pose: Pose = field(default_factory=Pose)


@dataclass
class Transform(IdlStruct, typename=_ros2("geometry_msgs", "Transform")):
    translation: Vector3 = field(default_factory=Vector3)
    rotation: Quaternion = field(default_factory=Quaternion)


@dataclass
class TransformStamped(IdlStruct, typename=_ros2("geometry_msgs", "TransformStamped")):
    header: Header = field(default_factory=Header)
    child_frame_id: str = ""
    transform: Transform = field(default_factory=Transform)


@dataclass
class Wrench(IdlStruct, typename=_ros2("geometry_msgs", "Wrench")):
    force: Vector3 = field(default_factory=Vector3)
    torque: Vector3 = field(default_factory=Vector3)


@dataclass
class WrenchStamped(IdlStruct, typename=_ros2("geometry_msgs", "WrenchStamped")):
    header: Header = field(default_factory=Header)
    wrench: Wrench = field(default_factory=Wrench)


@dataclass
class JointState(IdlStruct, typename=_ros2("sensor_msgs", "JointState")):
    header: Header = field(default_factory=Header)
    name: t.sequence[str] = field(default_factory=list)
    position: t.sequence[t.float64] = field(default_factory=list)
    velocity: t.sequence[t.float64] = field(default_factory=list)
    effort: t.sequence[t.float64] = field(default_factory=list)


@dataclass
class Image(IdlStruct, typename=_ros2("sensor_msgs", "Image")):
    header: Header = field(default_factory=Header)
    height: t.uint32 = 0
    width: t.uint32 = 0
    encoding: str = ""
    is_bigendian: t.uint8 = 0
    step: t.uint32 = 0
    data: t.sequence[t.uint8] = field(default_factory=bytes)  # bytes: see _octets_in_one_copy


def _octets_in_one_copy(cls: type, member: str) -> type:
    """``cls`` with its ``sequence<uint8>`` ``member`` read as :class:`bytes` and written from any
    buffer in one copy, on the wire as before (a uint32 count, then the bytes).

    cyclonedds 11 packs such a sequence element by element (a 2 MB image: 0.1 s to write, and a
    list of two million ints read back) and cannot declare a ``bytes`` field's type at all, so
    the declared type stays ``sequence<uint8>`` and only this type's serialiser for the member
    is swapped (``tests/test_dvrk_ros2.py`` checks the bytes against hand-built CDR).
    """
    from cyclonedds.idl._machinery import PlainCdrV2SequenceOfPrimitiveMachine

    class OctetsMachine(PlainCdrV2SequenceOfPrimitiveMachine):
        def serialize(self, buffer, value, *args, **kwargs):
            data = memoryview(value).cast("B") if not isinstance(value, list) else bytes(value)
            buffer.align(4)
            buffer.write("I", 4, data.nbytes if isinstance(data, memoryview) else len(data))
            buffer.write_bytes(data)

        def deserialize(self, buffer, *args, **kwargs):
            buffer.align(4)
            return buffer.read_bytes(buffer.read("I", 4))

    idl = cls.__idl__
    idl.populate()
    for machine in (idl.v1_machine, idl.v2_machine):
        built = machine.members_machines.get(member)
        if not isinstance(built, PlainCdrV2SequenceOfPrimitiveMachine) or built.size != 1:
            raise TypeError(f"{cls.__name__}.{member}: cyclonedds built a {type(built).__name__}, not a sequence of octets")
        machine.members_machines[member] = OctetsMachine(t.uint8)
    return cls


Image = _octets_in_one_copy(Image, "data")




@dataclass
class RegionOfInterest(IdlStruct, typename=_ros2("sensor_msgs", "RegionOfInterest")):
    x_offset: t.uint32 = 0
    y_offset: t.uint32 = 0
    height: t.uint32 = 0
    width: t.uint32 = 0
    do_rectify: bool = False


@dataclass
class CameraInfo(IdlStruct, typename=_ros2("sensor_msgs", "CameraInfo")):
    header: Header = field(default_factory=Header)
    height: t.uint32 = 0
    width: t.uint32 = 0
    distortion_model: str = ""
    d: t.sequence[t.float64] = field(default_factory=list)
    k: t.array[t.float64, 9] = field(default_factory=lambda: [0.0] * 9)
    r: t.array[t.float64, 9] = field(default_factory=lambda: [0.0] * 9)
    p: t.array[t.float64, 12] = field(default_factory=lambda: [0.0] * 12)
    binning_x: t.uint32 = 0
    binning_y: t.uint32 = 0
    roi: RegionOfInterest = field(default_factory=RegionOfInterest)


@dataclass
class Clock(IdlStruct, typename=_ros2("rosgraph_msgs", "Clock")):
    clock: Time = field(default_factory=Time)


@dataclass
class OperatingState(IdlStruct, typename=_ros2("crtk_msgs", "OperatingState")):
    header: Header = field(default_factory=Header)
    state: str = ""
    is_homed: bool = False
    is_busy: bool = False


@dataclass
class StringStamped(IdlStruct, typename=_ros2("crtk_msgs", "StringStamped")):
    header: Header = field(default_factory=Header)
    string: str = ""


MESSAGES: dict[str, type] = {
    f"{cls.__idl_typename__.split('::')[0]}/{cls.__name__}": cls  # "geometry_msgs/PoseStamped"
    for cls in (Time, Header, String, Empty, Point, Vector3, Quaternion, Pose, PoseStamped, Transform, TransformStamped,
                Wrench, WrenchStamped, JointState, Image, RegionOfInterest, CameraInfo, Clock, OperatingState, StringStamped)
}  # fmt: skip
