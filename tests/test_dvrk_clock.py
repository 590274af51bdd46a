"""The run's clock (``avsi_gym.dvrk.clock``): a trial against the sim-server ticks on the
simulator's published time, over a real rosmaster and over ROS 2, and a stopped simulator is an error."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from avsi_gym.dvrk.clock import ClockJumped, ClockStopped, PublishedTime, RosTopicClock, WallClock, open_clock
from avsi_gym.dvrk.fake_psm import ModelArm
from avsi_gym.dvrk.safety import ArmLimits, SafetyLayer, SafetyViolation


class ClockPublisher:
    """Publishes ``rosgraph_msgs/Clock`` from this process: ``rate`` simulated seconds per wall second."""

    def __init__(self, bus, topic: str, rate: float, period_s: float = 0.01) -> None:
        self.bus, self.Clock = bus, bus.message("rosgraph_msgs/Clock")
        self.pub = bus.publisher(topic, "rosgraph_msgs/Clock", depth=10)
        self.rate, self.period_s, self.sim_time = rate, period_s, 1.0
        self.running = threading.Event()
        self.running.set()
        self.done = threading.Event()
        self.thread = threading.Thread(target=self._loop, daemon=True)
        self.thread.start()

    def _loop(self) -> None:
        while not self.done.is_set():
            if self.running.is_set():
                self.sim_time += self.rate * self.period_s
                self.pub.publish(self.Clock(clock=self.bus.stamp(self.sim_time)))
            time.sleep(self.period_s)

    def close(self) -> None:
        self.done.set()
        self.thread.join()
        self.pub.close()


@pytest.fixture(params=[1, 2], ids=["ros1", "ros2"])
def on(request):
    """(the session's ROS 1 or ROS 2 node, a clock topic of the test's own)."""
    harness = request.getfixturevalue("ros" if request.param == 1 else "ros2")
    return harness.bus, f"{harness.namespace('clock')}/{request.node.name.replace('[', '_').replace(']', '')}"


def test_sleep_follows_the_published_time_not_the_wall(on):
    bus, clock_topic = on
    publisher = ClockPublisher(bus, clock_topic, rate=0.25)  # a simulator at a quarter of real time
    try:
        clock = RosTopicClock(bus, clock_topic, timeout_s=5.0)
        start, wall = clock.now(), time.monotonic()
        clock.sleep(0.1)
        assert clock.now() - start >= 0.1
        assert time.monotonic() - wall >= 0.3  # 0.1 simulated s took about 0.4 wall s
        clock.close()
    finally:
        publisher.close()


def test_a_stopped_clock_is_an_error_naming_the_topic(on):
    bus, clock_topic = on
    publisher = ClockPublisher(bus, clock_topic, rate=1.0)
    try:
        clock = RosTopicClock(bus, clock_topic, timeout_s=5.0, stall_timeout_s=0.3)
        publisher.running.clear()  # the simulator died
        t0 = time.monotonic()
        with pytest.raises(ClockStopped, match=rf"the clock on {clock_topic} stopped at .* for 0.3 s"):
            clock.sleep(10.0)
        assert time.monotonic() - t0 < 2.0
        clock.close()
    finally:
        publisher.close()


def test_a_silent_clock_topic_fails_fast(on):
    bus, clock_topic = on
    with pytest.raises(ClockStopped, match=rf"nothing received on the clock topic {clock_topic} within 0.3 s"):
        RosTopicClock(bus, clock_topic, timeout_s=0.3)


def test_no_clock_topic_is_the_wall_clock():
    clock = open_clock(None, None, timeout_s=1.0)
    assert isinstance(clock, WallClock)
    t0 = clock.now()
    clock.sleep(0.02)
    assert clock.now() - t0 >= 0.02


def test_a_clock_that_goes_back_stops_for_good_and_the_layer_refuses(on):
    """A restarted sim-server publishes its time from 0 again: the old measured state must not
    become fresh, so the clock latches the fault and the safety layer refuses by rule ``clock``."""
    bus, clock_topic = on
    publisher = ClockPublisher(bus, clock_topic, rate=1.0)
    try:
        clock = RosTopicClock(bus, clock_topic, timeout_s=5.0)
        arms = {"psm1": ModelArm("psm1", clock=clock.now)}
        arms["psm1"].home()
        limits = ArmLimits(workspace_min=np.array([-1.0, -1.0, -1.0]), workspace_max=np.array([1.0, 1.0, 1.0]))
        layer = SafetyLayer(arms, {"psm1": limits}, stale_after_s=0.5, clock=clock.now)
        arms["psm1"].advance(0.0)
        layer.arm("psm1").move_jaw(0.1)  # a sound clock: forwarded
        publisher.sim_time = 0.0  # the server restarts
        deadline = time.monotonic() + 5.0
        while time.monotonic() < deadline:
            try:
                clock.now()
            except ClockJumped:
                break
            time.sleep(0.01)
        with pytest.raises(ClockJumped, match=rf"the clock on {clock_topic} went back"):
            clock.now()
        with pytest.raises(ClockJumped):
            clock.sleep(0.01)
        with pytest.raises(SafetyViolation) as info:
            layer.arm("psm1").move_jaw(0.2)
        assert info.value.rule == "clock" and "ClockJumped" in info.value.detail
        assert arms["psm1"].holds == 1 and len(arms["psm1"].commands) == 1
        clock.close()
    finally:
        publisher.close()


def test_published_time_refuses_an_earlier_or_non_finite_time():
    clock = PublishedTime("the clock on /t")
    clock.advance_to(2.0)
    clock.advance_to(2.0)  # the same time again is not a jump
    assert clock.now() == 2.0
    clock.advance_to(1.5)
    with pytest.raises(ClockJumped, match="went back from 2.000000 s to 1.500000 s"):
        clock.now()
    clock.advance_to(3.0)  # latched: a later time does not heal it
    with pytest.raises(ClockJumped):
        clock.now()
    broken = PublishedTime("the clock on /u")
    broken.advance_to(float("nan"))
    with pytest.raises(ClockJumped, match="published nan"):
        broken.sleep(0.1)
