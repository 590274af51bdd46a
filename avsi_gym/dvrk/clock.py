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

Time on a clock only goes forward. A topic clock that receives an earlier time than
it has shown (a restarted sim-server, a replayed bag, a second publisher) stops for
good: :meth:`RosTopicClock.now` and :meth:`~RosTopicClock.sleep` raise
:class:`ClockJumped` from then on, so the safety layer refuses (rule ``clock``) and
holds the arms instead of taking an old measured state for a fresh one.
"""

from __future__ import annotations

import math
import threading
import time
from typing import Protocol

from avsi_gym.dvrk.arm import ArmError
from avsi_gym.dvrk.ros import Bus

STALL_TIMEOUT_S = 30.0
"""Wall seconds without a clock message after which a sleep gives up: the simulator is gone.
Generous, because a live server also pauses its clock: the env's end-of-trial retract and
settle is one env step of up to 6.5 simulated seconds, a few wall seconds on a loaded machine."""


class ClockStopped(ArmError):
    """The simulator's clock stopped advancing (its process died or hangs)."""


class ClockJumped(ArmError):
    """The clock went backwards (or published a time that is not finite): nothing timed on it can be trusted."""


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


class PublishedTime:
    """A time that only goes forward, advanced by whoever publishes it (no ROS here).

    An earlier or non-finite time latches a fault: :meth:`now` and :meth:`sleep` raise
    :class:`ClockJumped` from then on, whatever is published after it."""

    def __init__(self, source: str, stall_timeout_s: float = STALL_TIMEOUT_S) -> None:
        self.source, self.stall_timeout_s = source, stall_timeout_s
        self._cond = threading.Condition()
        self._now: float | None = None
        self._fault: str | None = None

    def advance_to(self, t: float) -> None:
        with self._cond:
            if self._fault is None:
                if not math.isfinite(t):
                    self._fault = f"{self.source} published {t}"
                elif self._now is not None and t < self._now:
                    self._fault = f"{self.source} went back from {self._now:.6f} s to {t:.6f} s (a restarted sim-server or a replayed bag?)"
                else:
                    self._now = t
            self._cond.notify_all()

    def wait_first(self, timeout_s: float) -> bool:
        """Whether a first time arrived within ``timeout_s``."""
        with self._cond:
            return self._cond.wait_for(lambda: self._now is not None or self._fault is not None, timeout=timeout_s)

    def _checked_locked(self) -> float:
        if self._fault is not None:
            raise ClockJumped(self._fault)
        return self._now

    def now(self) -> float:
        with self._cond:
            return self._checked_locked()

    def sleep(self, seconds: float) -> None:
        """Until the time has advanced ``seconds``; :class:`ClockStopped` if it stalls,
        :class:`ClockJumped` if it goes back."""
        with self._cond:
            target = self._checked_locked() + seconds
            while self._checked_locked() < target:
                before = self._now
                if not self._cond.wait_for(lambda: self._now != before or self._fault is not None, timeout=self.stall_timeout_s):
                    raise ClockStopped(f"{self.source} stopped at {self._now:.3f} s for {self.stall_timeout_s:g} s (did the sim-server die?)")


class RosTopicClock:
    """The time published on a ``rosgraph_msgs/Clock`` topic (a :class:`PublishedTime`) on
    ``bus``; the constructor waits for the first message."""

    def __init__(self, bus: Bus, topic: str, timeout_s: float = 5.0, stall_timeout_s: float = STALL_TIMEOUT_S) -> None:
        self.name, self.topic = f"ros topic {topic}", topic
        self.time = PublishedTime(f"the clock on {topic}", stall_timeout_s)
        self._sub = bus.subscribe(topic, "rosgraph_msgs/Clock", lambda msg: self.time.advance_to(bus.seconds(msg.clock)), depth=10)
        if not self.time.wait_first(timeout_s):
            self.close()
            raise ClockStopped(f"nothing received on the clock topic {topic} within {timeout_s:.1f} s (is the sim-server running?)")

    def now(self) -> float:
        return self.time.now()

    def sleep(self, seconds: float) -> None:
        self.time.sleep(seconds)

    def close(self) -> None:
        self._sub.close()


def open_clock(bus: Bus | None, clock_topic: str | None, timeout_s: float) -> Clock:
    """The wall clock, or the simulator's clock on ``bus`` when the config names a ``clock_topic``."""
    if clock_topic is None:
        return WallClock()
    if bus is None:
        raise ValueError(f"the clock topic {clock_topic} needs a ROS node (bus)")
    return RosTopicClock(bus, clock_topic, timeout_s)
