"""ROS 2 for :mod:`avsi_gym.dvrk.ros`: CRTK topics over DDS with Cyclone DDS, without ``rclpy``.

A ROS 2 topic is a DDS topic: ``/PSM1/measured_cp`` of ``geometry_msgs/msg/PoseStamped`` is the
DDS topic ``rt/PSM1/measured_cp`` of type ``geometry_msgs::msg::dds_::PoseStamped_``, in plain
CDR (:mod:`avsi_gym.dvrk.ros2_msgs`). Any DDS participant that names and encodes topics so
exchanges them with ROS 2 nodes over the standard RTPS wire protocol, whatever RMW those run
(``rmw_cyclonedds_cpp``, ``rmw_fastrtps_cpp``): this module is such a participant, built on the
``cyclonedds`` wheel from PyPI (pip-installable where ``rclpy`` is not; ``pip install -e '.[ros2]'``).
What it does not do: ROS 2 parameters, services and actions, and the ``ros_discovery_info``
graph topic (so ``ros2 node list`` does not show it; ``ros2 topic list/echo`` do see its topics).

Quality of service, per kind of topic (:data:`avsi_gym.dvrk.ros.QOS_KINDS`), chosen to match
the dVRK's ROS 2 publishers and subscribers (``rclcpp`` defaults: reliable, volatile, keep last):

    writers   reliable, keep last ``depth``; ``latched``: transient local
    stream    reader best effort (matches reliable and best-effort writers: a camera node
              publishing with the sensor-data profile, as well as the dVRK's defaults)
    events    reader reliable, volatile
    latched   two readers, transient local and volatile: the first receives a latched
              writer's last sample on joining, the second a volatile writer at all (DDS does
              not match a transient-local reader to a volatile writer); a latched writer's
              samples thus arrive twice, which the state topics using it do not mind

Discovery: ``localhost_only`` keeps every packet on 127.0.0.1 (unicast discovery to the
loopback's participant ports, no multicast), as ``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST``
does for a ROS 2 node; otherwise Cyclone DDS's defaults (multicast discovery on the default
interface), or the file that ``$CYCLONEDDS_URI`` names. Received messages are handed to the
callbacks on a dispatch thread (one shared, one per image subscription), as rospy's run on its threads.
"""

from __future__ import annotations

import logging
import math
import os
import threading
import time
import weakref
from collections.abc import Callable
from typing import Any

from avsi_gym.dvrk.arm import ArmError
from avsi_gym.dvrk.ros import Bus, RosUnavailable, check_qos

LOG = logging.getLogger(__name__)

DOMAIN_ID_MAX = 232  # ROS 2's limit for the default RTPS port mapping
INTEROP_CONFIG = """<CycloneDDS><Domain Id="any">
  <Compatibility><IgnoreTypeInformation>1.15</IgnoreTypeInformation></Compatibility>
  <Internal><SocketReceiveBufferSize max="4MB"/></Internal>
</Domain></CycloneDDS>"""
"""Cyclone DDS as a peer of ROS 2 nodes. ``IgnoreTypeInformation`` 1.15 (eProsima's vendor id)
matches Fast DDS endpoints by type name, as ROS 2 does: Cyclone 11 rejects the XTypes type
objects Fast DDS 3 announces for any type with a sequence (a zero member flag,
eclipse-cyclonedds/cyclonedds#2184, commit be8370c "Reject invalid TryConstruct"), and would
never match them. A 4 MB receive buffer (as the kernel allows) lets a camera frame of a few MB
arrive in about 10 ms instead of 0.1-0.3 s of retransmits."""

LOCALHOST_CONFIG = """<CycloneDDS><Domain Id="any">
  <General><Interfaces><NetworkInterface address="127.0.0.1"/></Interfaces><AllowMulticast>false</AllowMulticast></General>
  <Discovery><ParticipantIndex>auto</ParticipantIndex><MaxAutoParticipantIndex>60</MaxAutoParticipantIndex>
    <Peers><Peer address="127.0.0.1"/></Peers></Discovery>
</Domain></CycloneDDS>"""
"""Cyclone DDS on loopback only: unicast discovery to 127.0.0.1's participant ports."""


def domain_config(localhost_only: bool) -> str:
    """The participant's Cyclone DDS configuration: :data:`INTEROP_CONFIG`, then
    :data:`LOCALHOST_CONFIG` if asked, then the user's ``$CYCLONEDDS_URI`` (later entries win)."""
    parts = [INTEROP_CONFIG, *([LOCALHOST_CONFIG] if localhost_only else []), *filter(None, [os.environ.get("CYCLONEDDS_URI")])]
    return ",".join(parts)


_POLL_S = 0.1  # the dispatch thread's wait: how soon a new reader or close() is noticed


def import_cyclonedds():
    """The ``cyclonedds`` modules, or :class:`RosUnavailable` saying how to install them."""
    try:
        import cyclonedds.core  # noqa: F401
        import cyclonedds.domain  # noqa: F401
    except ImportError as exc:
        raise RosUnavailable(f"ROS 2 needs Cyclone DDS, which cannot be imported ({exc}); pip install -c constraints.txt -e '.[ros2]'") from None
    import cyclonedds

    return cyclonedds


def dds_topic_name(topic: str) -> str:
    """The DDS name of a ROS 2 topic: ``/PSM1/measured_cp`` -> ``rt/PSM1/measured_cp``."""
    if not topic.startswith("/") or topic.endswith("/") or "//" in topic:
        raise ValueError(f"a ROS 2 topic name must be absolute, without empty parts, got {topic!r}")
    return "rt" + topic


def message_class(ros_type: str) -> type:
    """The Cyclone DDS class of ``"package/Type"`` (also ``"package/msg/Type"``, ROS 2's spelling)."""
    import_cyclonedds()
    from avsi_gym.dvrk.ros2_msgs import MESSAGES

    package, _, name = ros_type.replace("/msg/", "/").partition("/")
    cls = MESSAGES.get(f"{package}/{name}")
    if cls is None:
        raise ValueError(f"no ROS 2 message {ros_type!r} here; avsi_gym.dvrk.ros2_msgs has {', '.join(sorted(MESSAGES))}")
    return cls


def time_msg(t: float):
    """``builtin_interfaces/Time`` of ``t`` seconds (nanoseconds rounded, carried into seconds)."""
    from avsi_gym.dvrk.ros2_msgs import Time

    if not math.isfinite(t):
        raise ValueError(f"a stamp must be finite, got {t}")
    ns = round(t * 1e9)
    return Time(sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000)


_domains: dict[int, tuple[Any, bool]] = {}
_domains_lock = threading.Lock()


def _domain(domain_id: int, localhost_only: bool):
    """This process's Cyclone DDS domain ``domain_id``, configured once (Cyclone allows one per id)."""
    from cyclonedds.domain import Domain

    with _domains_lock:
        if domain_id not in _domains:
            _domains[domain_id] = (Domain(domain_id, domain_config(localhost_only)), localhost_only)
        domain, configured = _domains[domain_id]
    if configured != localhost_only:
        raise ArmError(f"DDS domain {domain_id} is already configured here with localhost_only={configured}; it cannot also be {localhost_only}")
    return domain


class _Publication:
    def __init__(self, name: str, writer) -> None:
        self.name, self._writer = name, writer

    def publish(self, msg: Any) -> None:
        if self._writer is None:
            raise ArmError(f"{self.name}: this publisher was closed")
        self._writer.write(msg)

    def subscriber_count(self) -> int:
        return int(self._writer.get_publication_matched_status().current_count)

    def close(self) -> None:
        self._writer = None  # the last reference: cyclonedds deletes the DDS writer with its Python object


class _Subscription:
    def __init__(self, name: str, dispatcher: _Dispatcher, readers: list[tuple[Any, Any]], own_dispatcher: bool = False) -> None:
        self.name, self._dispatcher, self._readers = name, dispatcher, readers  # (read condition, DDS reader) pairs
        self._own_dispatcher = own_dispatcher

    def publisher_count(self) -> int:
        """Writers matched to any of its readers (a latched subscription's two see the same writers)."""
        return max((int(r.get_subscription_matched_status().current_count) for _, r in self._readers), default=0)

    def close(self) -> None:
        self._dispatcher.detach([c for c, _ in self._readers])
        self._readers = []
        if self._own_dispatcher:
            self._dispatcher.close()


class _Dispatcher:
    """A thread that waits on its readers' conditions and hands each new sample to its callback."""

    def __init__(self, participant, name: str) -> None:
        from cyclonedds.core import GuardCondition, WaitSet

        self._lock = threading.Lock()
        self._readers: dict[Any, tuple[Any, Callable[[Any], None], int]] = {}  # condition -> reader, callback, depth
        self._waitset = WaitSet(participant)
        # Never empty: Cyclone's wait on a waitset with nothing attached returns at once (a busy loop
        # that took a core); the guard also wakes the thread when it is closed.
        self._wake = GuardCondition(participant)
        self._waitset.attach(self._wake)
        self._closed = threading.Event()
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)
        self._thread.start()

    def attach(self, condition, reader, callback: Callable[[Any], None], depth: int) -> None:
        with self._lock:
            self._waitset.attach(condition)
            self._readers[condition] = (reader, callback, max(depth, 1))

    def detach(self, conditions: list) -> None:
        with self._lock:
            for condition in conditions:
                if self._readers.pop(condition, None) is not None:
                    self._waitset.detach(condition)

    def close(self) -> None:
        self._closed.set()
        self._wake.set(True)
        self._thread.join(timeout=2 * _POLL_S + 1.0)

    def _run(self) -> None:
        from cyclonedds.internal import InvalidSample
        from cyclonedds.util import duration

        timeout = duration(seconds=_POLL_S)
        while not self._closed.is_set():
            self._waitset.wait(timeout)
            with self._lock:
                ready = [(c, r, cb, n) for c, (r, cb, n) in self._readers.items()]
            for condition, reader, callback, depth in ready:
                try:
                    samples = reader.take(N=depth, condition=condition)
                except Exception as exc:  # noqa: BLE001 - a reader closed meanwhile, or a sample that does not decode
                    LOG.warning("ROS 2: reading %s failed: %s", reader.topic.name, exc)
                    continue
                for sample in samples:
                    if isinstance(sample, InvalidSample):
                        continue  # a writer went away or disposed its instance: no message, nothing to hand on
                    try:
                        callback(sample)
                    except Exception:  # noqa: BLE001 - as rospy: a failing callback is logged, the node goes on
                        LOG.exception("ROS 2: a callback on %s failed", reader.topic.name)


_OWN_THREAD_TYPES = ("sensor_msgs/Image",)
"""Decoding a camera image takes milliseconds: its subscriptions get a thread each, so that
the arms' 100 Hz states never wait behind a frame."""


class Ros2Bus(Bus):
    """One DDS participant for this process, in domain ``domain_id`` (see the module's docstring)."""

    version = 2

    def __init__(self, domain_id: int, localhost_only: bool, node_name: str = "avsi_dvrk") -> None:
        import_cyclonedds()
        from cyclonedds.domain import DomainParticipant

        if not 0 <= domain_id <= DOMAIN_ID_MAX:
            raise ValueError(f"a ROS 2 domain id must be in 0..{DOMAIN_ID_MAX}, got {domain_id}")
        self.domain_id, self.localhost_only, self.node_name = domain_id, localhost_only, node_name
        scope = "127.0.0.1 only" if localhost_only else ("$CYCLONEDDS_URI" if os.environ.get("CYCLONEDDS_URI") else "Cyclone DDS's default interface")
        self.where = f"ROS 2 (DDS domain {domain_id}, {scope})"
        self._domain = _domain(domain_id, localhost_only)
        self.participant = DomainParticipant(domain_id)
        self._topics: dict[tuple[str, type], Any] = {}
        self._lock = threading.Lock()
        self._shared = _Dispatcher(self.participant, "avsi-ros2-dispatch")
        self._dispatchers: weakref.WeakSet[_Dispatcher] = weakref.WeakSet([self._shared])  # the shared one and each image subscription's
        self._closed = threading.Event()

    @classmethod
    def start(cls, node_name: str, domain_id: int | None, localhost_only: bool | None) -> Ros2Bus:
        if domain_id is None:
            domain_id = int(os.environ.get("ROS_DOMAIN_ID") or 0)
        if localhost_only is None:
            localhost_only = os.environ.get("ROS_AUTOMATIC_DISCOVERY_RANGE", "").upper() == "LOCALHOST" or os.environ.get("ROS_LOCALHOST_ONLY") == "1"
        return cls(domain_id, localhost_only, node_name)

    def check_same(self, master_uri: str | None = None, domain_id: int | None = None) -> None:
        if domain_id is not None and domain_id != self.domain_id:
            raise ArmError(f"this process's ROS 2 participant is in DDS domain {self.domain_id}, cannot switch to {domain_id}")

    # ---- Bus ----------------------------------------------------------------

    def message(self, ros_type: str) -> type:
        return message_class(ros_type)

    def publisher(self, topic: str, ros_type: str, qos: str = "stream", depth: int = 1) -> _Publication:
        from cyclonedds.pub import DataWriter

        writer = DataWriter(self.participant, self._topic(topic, ros_type), self._qos(reliable=True, latched=check_qos(qos) == "latched", depth=depth))
        return _Publication(topic, writer)

    def subscribe(self, topic: str, ros_type: str, callback: Callable[[Any], None], qos: str = "stream", depth: int = 1) -> _Subscription:
        from cyclonedds.core import ReadCondition, SampleState
        from cyclonedds.sub import DataReader

        dds_topic = self._topic(topic, ros_type)
        kinds = {"stream": [(False, False)], "events": [(True, False)], "latched": [(True, True), (True, False)]}[check_qos(qos)]
        dispatcher, own = self._shared, ros_type.replace("/msg/", "/") in _OWN_THREAD_TYPES
        if own:
            dispatcher = _Dispatcher(self.participant, f"avsi-ros2-{topic}")
            with self._lock:
                self._dispatchers.add(dispatcher)
        readers = []
        for reliable, latched in kinds:
            reader = DataReader(self.participant, dds_topic, self._qos(reliable, latched, depth))
            condition = ReadCondition(reader, SampleState.NotRead)
            dispatcher.attach(condition, reader, callback, depth)
            readers.append((condition, reader))
        return _Subscription(topic, dispatcher, readers, own_dispatcher=own)

    def stamp(self, t: float | None = None) -> Any:
        return time_msg(time.time() if t is None else t)

    @staticmethod
    def seconds(stamp: Any) -> float:
        return stamp.sec + stamp.nanosec * 1e-9

    def is_shutdown(self) -> bool:
        return self._closed.is_set()

    def close(self) -> None:
        """Stop dispatching (the participant and its entities go with the process)."""
        self._closed.set()
        for dispatcher in list(self._dispatchers):
            dispatcher.close()

    # ---- DDS ----------------------------------------------------------------

    def _topic(self, topic: str, ros_type: str):
        from cyclonedds.topic import Topic

        cls, name = self.message(ros_type), dds_topic_name(topic)
        with self._lock:
            key = (name, cls)
            if key not in self._topics:
                self._topics[key] = Topic(self.participant, name, cls)
            return self._topics[key]

    @staticmethod
    def _qos(reliable: bool, latched: bool, depth: int):
        from cyclonedds.qos import Policy, Qos
        from cyclonedds.util import duration

        return Qos(
            Policy.Reliability.Reliable(duration(milliseconds=100)) if reliable else Policy.Reliability.BestEffort,
            Policy.Durability.TransientLocal if latched else Policy.Durability.Volatile,
            Policy.History.KeepLast(max(depth, 1)),
            Policy.DataRepresentation(use_cdrv0_representation=True),  # XCDR1, what ROS 2's RMWs read and write
        )
