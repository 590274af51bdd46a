"""The clock a trial runs on: the wall clock for a robot, the simulator's for a simulator.

A real dVRK moves in real time, so the runner ticks, the safety layer's speed and
stale-state rules and the arms' receive stamps all read :class:`WallClock`.

``avsi-dvrk sim-server`` may fall behind real time on a loaded machine (it renders
camera frames and steps a deformable vessel). A controller ticking on the wall clock
would then run ahead of the physics, and a trial's outcome would depend on the
machine's speed. So the server publishes its simulated time as a
``rosgraph_msgs/Clock`` topic (the message Gazebo uses for ``/clock``), names it as
``ros.clock_topic`` in the config it writes, and every time-keeping part of the run
reads :class:`RosTopicClock` instead: a slow machine slows the whole trial down.
The topic is private to the server (not ``/clock`` with ``/use_sim_time``), so other
nodes on the same master keep their wall clock.
"""

from __future__ import annotations

import threading
import time
from typing import Protocol

from avsi_gym.dvrk.arm import ArmError

STALL_TIMEOUT_S = 30.0
"""Wall seconds without a clock message after which a sleep gives up: the simulator is gone.
Generous, because a live server also pauses its clock: the env's end-of-trial retract and
settle is one env step of up to 6.5 simulated seconds, a few wall seconds on a loaded machine."""


class ClockStopped(ArmError):
    """The simulator's clock stopped advancing (its process died or hangs)."""


class Clock(Protocol):
    """Seconds on one time base, and sleeping on it."""

    name: str

    def now(self) -> float: ...

    def sleep(self, seconds: float) -> None: ...

    def close(self) -> None: ...


class WallClock:
    """:func:`time.monotonic`: the robot's time is real time."""

    name = "wall"

    def now(self) -> float:
        return time.monotonic()

    def sleep(self, seconds: float) -> None:
        if seconds > 0:
            time.sleep(seconds)

    def close(self) -> None:
        pass


class RosTopicClock:
    """The time published on a ``rosgraph_msgs/Clock`` topic. Call
    :func:`~avsi_gym.dvrk.crtk_ros1.init_node` first; the constructor waits for the first message."""

    def __init__(self, topic: str, timeout_s: float = 5.0, stall_timeout_s: float = STALL_TIMEOUT_S) -> None:
        from avsi_gym.dvrk.crtk_ros1 import import_rospy

        rospy = import_rospy()
        import rosgraph_msgs.msg

        self.name, self.topic, self.stall_timeout_s = f"ros topic {topic}", topic, stall_timeout_s
        self._cond = threading.Condition()
        self._now: float | None = None
        self._sub = rospy.Subscriber(topic, rosgraph_msgs.msg.Clock, self._on_clock, queue_size=10)
        with self._cond:
            if not self._cond.wait_for(lambda: self._now is not None, timeout=timeout_s):
                self.close()
                raise ClockStopped(f"nothing received on the clock topic {topic} within {timeout_s:.1f} s (is the sim-server running?)")

    def _on_clock(self, msg) -> None:
        with self._cond:
            self._now = msg.clock.to_sec()
            self._cond.notify_all()

    def now(self) -> float:
        with self._cond:
            return self._now

    def sleep(self, seconds: float) -> None:
        """Until the published time has advanced ``seconds``; :class:`ClockStopped` if it stalls."""
        with self._cond:
            target = self._now + seconds
            while self._now < target:
                before = self._now
                if not self._cond.wait_for(lambda: self._now != before, timeout=self.stall_timeout_s):
                    raise ClockStopped(f"the clock on {self.topic} stopped at {self._now:.3f} s for {self.stall_timeout_s:g} s (did the sim-server die?)")

    def close(self) -> None:
        self._sub.unregister()


def open_clock(clock_topic: str | None, timeout_s: float) -> Clock:
    """The wall clock, or the simulator's clock when the config names a ``clock_topic``."""
    return WallClock() if clock_topic is None else RosTopicClock(clock_topic, timeout_s)
