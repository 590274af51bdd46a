"""ROS 1 for :mod:`avsi_gym.dvrk.ros`: this process's ``rospy`` node and its master.

``rospy`` is imported only when a node starts, so the rest of ``avsi_gym`` imports on
machines without ROS. A master that does not answer is reported within ``timeout_s``
(rospy itself would wait for ever). ``crtk_msgs`` is neither on PyPI nor in Debian: when
it cannot be imported its two message classes are generated at run time from their
``.msg`` text with ``genpy.dynamic`` (same md5 sums as the real package).
"""

from __future__ import annotations

import ipaddress
import logging
import os
import socket
import threading
import time
import xmlrpc.client
from collections.abc import Callable
from typing import Any
from urllib.parse import urlsplit

from avsi_gym.dvrk.arm import ArmError
from avsi_gym.dvrk.ros import Bus, RosUnavailable, check_qos
from avsi_gym.dvrk.ros_master import DEFAULT_MASTER_URI, master_hint

LOG = logging.getLogger(__name__)

OPERATING_STATE_MSG = "Header header\nstring state\nbool is_homed\nbool is_busy\n"
STRING_STAMPED_MSG = "std_msgs/Header header\nstring string\n"
_MSG_SEPARATOR = "\n" + "=" * 80 + "\nMSG: std_msgs/Header\n"


class MasterUnreachable(ArmError):
    """No ROS master answers at the URI in time."""


def import_rospy():
    """``rospy``, or :class:`RosUnavailable` saying how to install it."""
    try:
        import rospy
    except ImportError as exc:
        raise RosUnavailable(
            f"rospy cannot be imported ({exc}); install ROS 1 with 'bash scripts/install_ros.sh' "
            "(Debian packages, linked into .venv), or use ROS 2 (--ros 2, pip install -e '.[ros2]')"
        ) from None
    return rospy


class _TimeoutTransport(xmlrpc.client.Transport):
    def __init__(self, timeout_s: float) -> None:
        super().__init__()
        self._timeout_s = timeout_s

    def make_connection(self, host):
        conn = super().make_connection(host)
        conn.timeout = self._timeout_s
        return conn


def wait_for_master(master_uri: str, timeout_s: float) -> None:
    """Return once a ROS master answers at ``master_uri``; :class:`MasterUnreachable` after ``timeout_s``."""
    if not master_uri.startswith("http://"):
        raise MasterUnreachable(f"ROS master URI must look like http://HOST:PORT, got {master_uri!r}")
    deadline = time.monotonic() + timeout_s
    last = "no answer"
    while True:
        left = deadline - time.monotonic()
        try:
            proxy = xmlrpc.client.ServerProxy(master_uri, transport=_TimeoutTransport(max(min(left, 1.0), 0.05)))
            code, _, _ = proxy.getPid("/avsi_gym_probe")
            if code == 1:
                return
            last = f"getPid returned code {code}"
        except (OSError, socket.timeout, xmlrpc.client.Error) as exc:
            last = f"{type(exc).__name__}: {exc}"
        if time.monotonic() >= deadline:
            raise MasterUnreachable(
                f"no ROS master answers at {master_uri} within {timeout_s:.1f} s ({last}); {master_hint(master_uri)}; "
                "for a dVRK, point ROS_MASTER_URI / ros.master_uri in dvrk.yaml at its console's master"
            )
        time.sleep(0.1)


_node_lock = threading.Lock()
_node_master: str | None = None


def init_node(name: str = "avsi_dvrk", master_uri: str | None = None, timeout_s: float = 5.0) -> str:
    """Start this process's ROS node (once; later calls check the master matches). Returns the master URI.

    ``master_uri`` defaults to ``$ROS_MASTER_URI``. Signals stay Python's
    (``disable_signals``), so Ctrl-C raises ``KeyboardInterrupt`` where the
    safety layer can hold the arms. The node listens only on the interface that
    reaches the master (:func:`bind_to_master_interface`) unless ``ROS_IP`` or
    ``ROS_HOSTNAME`` is set.
    """
    global _node_master
    uri = master_uri or os.environ.get("ROS_MASTER_URI")
    if not uri:
        raise MasterUnreachable(
            f"no ROS master: ROS_MASTER_URI is not set and no master_uri was given; "
            f"export ROS_MASTER_URI={DEFAULT_MASTER_URI} and {master_hint(DEFAULT_MASTER_URI)}"
        )
    with _node_lock:
        if _node_master is not None:
            if uri != _node_master:
                raise ArmError(f"this process's ROS node already talks to {_node_master}, cannot switch to {uri}")
            return uri
        rospy = import_rospy()
        wait_for_master(uri, timeout_s)
        os.environ["ROS_MASTER_URI"] = uri  # rospy reads it from here
        bind_to_master_interface(uri)
        rospy.init_node(name, argv=[], anonymous=True, disable_signals=True)
        _node_master = uri
    return uri


def interface_towards(master_uri: str) -> str:
    """The local IPv4 address this machine reaches ``master_uri`` from: ``127.0.0.1`` for a
    master on loopback, else the address of the route the kernel picks (a UDP ``connect``
    sends nothing)."""
    url = urlsplit(master_uri)
    if not url.hostname:
        raise MasterUnreachable(f"ROS master URI must look like http://HOST:PORT, got {master_uri!r}")
    try:
        infos = socket.getaddrinfo(url.hostname, url.port or 11311, socket.AF_INET, socket.SOCK_STREAM)
    except OSError as exc:
        raise MasterUnreachable(f"cannot resolve the ROS master's host {url.hostname!r} ({exc})") from None
    master_ip = infos[0][4][0]
    if ipaddress.ip_address(master_ip).is_loopback:
        return "127.0.0.1"
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as probe:
        probe.connect((master_ip, url.port or 11311))
        return probe.getsockname()[0]


def bind_to_master_interface(master_uri: str) -> str | None:
    """Make this process's node listen on the interface that reaches the master only.

    rospy binds its XML-RPC and TCPROS servers to every interface (0.0.0.0) unless
    ``ROS_IP``/``ROS_HOSTNAME`` names a loopback address, which would expose a node
    that commands a robot to every network the machine is on. With neither set, this
    sets ``ROS_IP`` to :func:`interface_towards` the master (the address other nodes
    are told to call back on) and, for an address other than loopback, where rospy
    would still bind 0.0.0.0, binds that address (``rosgraph.network.get_bind_address``,
    which rospy's servers call at bind time). Returns the address, or None when the
    user's ``ROS_IP``/``ROS_HOSTNAME`` decides.
    """
    if os.environ.get("ROS_IP") or os.environ.get("ROS_HOSTNAME"):
        return None
    address = interface_towards(master_uri)
    os.environ["ROS_IP"] = address
    if address != "127.0.0.1":
        import rosgraph.network

        default = rosgraph.network.get_bind_address
        rosgraph.network.get_bind_address = lambda compare=None: address if compare is None else default(compare)
    LOG.info("ROS node listens on %s (the interface towards %s)", address, master_uri)
    return address


_message_cache: dict[str, Any] = {}

_GENERATED = {"OperatingState": OPERATING_STATE_MSG, "StringStamped": STRING_STAMPED_MSG}
"""The CRTK messages generated where their package is not installed (any package name: releases differ)."""


def message_class(ros_type: str):
    """The rospy class of ``"package/Type"``: the installed package's, else (for the CRTK
    types of :data:`_GENERATED`) one generated from its ``.msg`` text."""
    if ros_type in _message_cache:
        return _message_cache[ros_type]
    package, name = _split_type(ros_type)
    try:
        cls = getattr(__import__(f"{package}.msg", fromlist=[name]), name, None)
    except ImportError as exc:
        if name not in _GENERATED:
            raise RosUnavailable(f"the ROS 1 messages of {package} cannot be imported ({exc}); bash scripts/install_ros.sh installs them") from None
        cls = None
    if cls is None and name in _GENERATED:
        import genpy.dynamic
        import std_msgs.msg

        text = _GENERATED[name] + _MSG_SEPARATOR + std_msgs.msg.Header._full_text
        cls = genpy.dynamic.generate_dynamic(ros_type, text)[ros_type]
    if cls is None:
        raise ValueError(f"{package} has no message {name}")
    _message_cache[ros_type] = cls
    return cls


def _split_type(ros_type: str) -> tuple[str, str]:
    package, _, name = ros_type.partition("/")
    if not package or not name or "/" in name:
        raise ValueError(f"a message type must be 'package/Type', got {ros_type!r}")
    return package, name


class _Publication:
    def __init__(self, pub) -> None:
        self._pub, self.name = pub, pub.resolved_name

    def publish(self, msg: Any) -> None:
        self._pub.publish(msg)

    def subscriber_count(self) -> int:
        return self._pub.get_num_connections()

    def close(self) -> None:
        self._pub.unregister()


class _Subscription:
    def __init__(self, sub) -> None:
        self._sub, self.name = sub, sub.resolved_name

    def publisher_count(self) -> int:
        return self._sub.get_num_connections()

    def close(self) -> None:
        self._sub.unregister()


class Ros1Bus(Bus):
    """This process's rospy node (:func:`init_node`) as a :class:`~avsi_gym.dvrk.ros.Bus`."""

    version = 1

    def __init__(self, master_uri: str) -> None:
        self.master_uri, self.where = master_uri, f"the ROS master at {master_uri}"
        self._rospy = import_rospy()

    @classmethod
    def start(cls, node_name: str, master_uri: str | None, timeout_s: float) -> Ros1Bus:
        return cls(init_node(node_name, master_uri, timeout_s))

    def check_same(self, master_uri: str | None = None, domain_id: int | None = None) -> None:
        if master_uri is not None and master_uri != self.master_uri:
            raise ArmError(f"this process's ROS node already talks to {self.master_uri}, cannot switch to {master_uri}")

    def message(self, ros_type: str) -> type:
        return message_class(ros_type)

    def publisher(self, topic: str, ros_type: str, qos: str = "stream", depth: int = 1) -> _Publication:
        latch = check_qos(qos) == "latched"
        return _Publication(self._rospy.Publisher(topic, self.message(ros_type), queue_size=depth, latch=latch))

    def subscribe(self, topic: str, ros_type: str, callback: Callable[[Any], None], qos: str = "stream", depth: int = 1) -> _Subscription:
        check_qos(qos)
        buff_size = 2**26 if ros_type == "sensor_msgs/Image" else 65536  # a whole image per read: rospy drops what does not fit
        return _Subscription(self._rospy.Subscriber(topic, self.message(ros_type), callback, queue_size=depth, buff_size=buff_size))

    def stamp(self, t: float | None = None) -> Any:
        return self._rospy.Time.now() if t is None else self._rospy.Time.from_sec(t)

    @staticmethod
    def seconds(stamp: Any) -> float:
        return stamp.to_sec()

    def is_shutdown(self) -> bool:
        return self._rospy.is_shutdown()
