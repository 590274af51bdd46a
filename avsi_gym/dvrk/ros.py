"""One publish/subscribe interface over ROS 1 and ROS 2, so every ROS user in ``avsi_gym.dvrk``
(the CRTK arm, the camera, the clock, the sim-server and its bench) is written once.

A :class:`Bus` is this process's node: ROS 1 through ``rospy`` (:mod:`avsi_gym.dvrk.ros1`),
ROS 2 through Cyclone DDS (:mod:`avsi_gym.dvrk.ros2`). Topics are named and typed as ROS
names them (``/PSM1/measured_cp``, ``"geometry_msgs/PoseStamped"``); message objects have the
fields of the ROS version's message (ROS 2's ``CameraInfo`` has ``k`` where ROS 1's has ``K``,
its stamps are ``sec``/``nanosec``): :meth:`Bus.stamp` and :meth:`Bus.seconds` convert times.

What a topic carries decides its quality of service (:data:`QOS_KINDS`):

    stream    a state sent at a rate (poses, jaw, images, the clock): the newest sample matters,
              a lost one is replaced by the next
    events    each message matters (commands, the bench's requests)
    latched   the last message is kept for subscribers that join later (ROS 1 ``latch=True``,
              ROS 2 durability ``TRANSIENT_LOCAL``)

Publishers are reliable on both versions (a reliable writer serves best-effort and reliable
readers alike). How each kind maps on ROS 2 and why: :mod:`avsi_gym.dvrk.ros2`.
"""

from __future__ import annotations

import threading
from abc import ABC, abstractmethod
from collections.abc import Callable
from typing import Any, Protocol

from avsi_gym.dvrk.arm import ArmError

ROS_VERSIONS = (1, 2)
QOS_KINDS = ("stream", "events", "latched")


class RosUnavailable(ArmError):
    """The ROS version asked for cannot be imported here."""


class Publication(Protocol):
    name: str

    def publish(self, msg: Any) -> None: ...

    def subscriber_count(self) -> int: ...

    def close(self) -> None: ...


class Subscription(Protocol):
    name: str

    def publisher_count(self) -> int: ...

    def close(self) -> None: ...


class Bus(ABC):
    """This process's ROS node (see the module's docstring)."""

    version: int
    where: str  # what it is connected to, in words (the master's URI, the DDS domain)

    @abstractmethod
    def message(self, ros_type: str) -> type:
        """The message class of ``"package/Type"`` (``crtk_msgs`` included where not installed)."""

    @abstractmethod
    def publisher(self, topic: str, ros_type: str, qos: str = "stream", depth: int = 1) -> Publication: ...

    @abstractmethod
    def subscribe(self, topic: str, ros_type: str, callback: Callable[[Any], None], qos: str = "stream", depth: int = 1) -> Subscription:
        """Call ``callback(msg)`` on a transport thread for every message received."""

    @abstractmethod
    def stamp(self, t: float | None = None) -> Any:
        """A header stamp of ``t`` seconds (default: now on the wall clock)."""

    @staticmethod
    @abstractmethod
    def seconds(stamp: Any) -> float:
        """The seconds of a header stamp."""

    def is_shutdown(self) -> bool:
        return False


def check_qos(qos: str) -> str:
    if qos not in QOS_KINDS:
        raise ValueError(f"qos must be one of {QOS_KINDS}, got {qos!r}")
    return qos


_bus_lock = threading.Lock()
_buses: dict[int, Bus] = {}


def open_bus(
    version: int = 1,
    master_uri: str | None = None,
    domain_id: int | None = None,
    localhost_only: bool | None = None,
    timeout_s: float = 5.0,
    node_name: str = "avsi_dvrk",
) -> Bus:
    """This process's node on ROS ``version``, started on the first call (a later one must name
    the same master or domain). ROS 1 needs a master (``master_uri``, default ``$ROS_MASTER_URI``);
    ROS 2 a DDS domain (``domain_id``, default ``$ROS_DOMAIN_ID`` or 0)."""
    if version not in ROS_VERSIONS:
        raise ValueError(f"ROS version must be one of {ROS_VERSIONS}, got {version!r}")
    with _bus_lock:
        if version not in _buses:
            _buses[version] = _start(version, master_uri, domain_id, localhost_only, timeout_s, node_name)
            return _buses[version]
        bus = _buses[version]
    bus.check_same(master_uri=master_uri, domain_id=domain_id)  # type: ignore[attr-defined]
    return bus


def _start(version: int, master_uri, domain_id, localhost_only, timeout_s: float, node_name: str) -> Bus:
    if version == 1:
        from avsi_gym.dvrk.ros1 import Ros1Bus

        return Ros1Bus.start(node_name, master_uri, timeout_s)
    from avsi_gym.dvrk.ros2 import Ros2Bus

    return Ros2Bus.start(node_name, domain_id, localhost_only)


def ros_where(bus: Bus) -> dict[str, Any]:
    """The ``ros`` entries of a dvrk.yaml that reach ``bus``'s master or DDS domain."""
    if bus.version == 1:
        return {"version": 1, "master_uri": bus.master_uri}  # type: ignore[attr-defined]
    return {"version": 2, "domain_id": bus.domain_id, "localhost_only": bus.localhost_only}  # type: ignore[attr-defined]


def add_ros_arguments(parser, default_version: int | None = 1) -> None:
    """``--ros``, ``--domain-id`` and ``--localhost-only`` (``default_version`` None: the config's)."""
    from avsi_gym.cli import non_negative_int

    says = f"default {default_version}" if default_version else "default: the config's ros.version"
    parser.add_argument("--ros", type=int, choices=ROS_VERSIONS, default=default_version, help=f"ROS version ({says}); 2 runs over DDS, see avsi_gym/dvrk/ros2.py")
    parser.add_argument("--domain-id", type=non_negative_int, default=None, help="ROS 2: the DDS domain (default: the config's, else $ROS_DOMAIN_ID, else 0)")
    parser.add_argument("--localhost-only", action="store_true", default=None,
                        help="ROS 2: keep discovery and traffic on 127.0.0.1 (as ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST)")  # fmt: skip
