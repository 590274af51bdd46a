"""The run's clock (``avsi_gym.dvrk.clock``): a trial against the sim-server ticks on the
simulator's published time, over a real rosmaster, and a stopped simulator is an error."""

from __future__ import annotations

import threading
import time

import pytest

from avsi_gym.dvrk.clock import ClockStopped, RosTopicClock, WallClock, open_clock


class ClockPublisher:
    """Publishes ``rosgraph_msgs/Clock`` from this process: ``rate`` simulated seconds per wall second."""

    def __init__(self, topic: str, rate: float, period_s: float = 0.01) -> None:
        import rosgraph_msgs.msg
        import rospy

        self.pub = rospy.Publisher(topic, rosgraph_msgs.msg.Clock, queue_size=10)
        self.rate, self.period_s, self.sim_time = rate, period_s, 1.0
        self.running = threading.Event()
        self.running.set()
        self.done = threading.Event()
        self.thread = threading.Thread(target=self._loop, daemon=True)
        self.thread.start()

    def _loop(self) -> None:
        import rosgraph_msgs.msg
        import rospy

        while not self.done.is_set():
            if self.running.is_set():
                self.sim_time += self.rate * self.period_s
                self.pub.publish(rosgraph_msgs.msg.Clock(clock=rospy.Time.from_sec(self.sim_time)))
            time.sleep(self.period_s)

    def close(self) -> None:
        self.done.set()
        self.thread.join()
        self.pub.unregister()


@pytest.fixture
def clock_topic(ros, request):
    return f"{ros.namespace('clock')}/{request.node.name.replace('[', '_').replace(']', '')}"


def test_sleep_follows_the_published_time_not_the_wall(clock_topic):
    publisher = ClockPublisher(clock_topic, rate=0.25)  # a simulator at a quarter of real time
    try:
        clock = RosTopicClock(clock_topic, timeout_s=5.0)
        start, wall = clock.now(), time.monotonic()
        clock.sleep(0.1)
        assert clock.now() - start >= 0.1
        assert time.monotonic() - wall >= 0.3  # 0.1 simulated s took about 0.4 wall s
        clock.close()
    finally:
        publisher.close()


def test_a_stopped_clock_is_an_error_naming_the_topic(clock_topic):
    publisher = ClockPublisher(clock_topic, rate=1.0)
    try:
        clock = RosTopicClock(clock_topic, timeout_s=5.0, stall_timeout_s=0.3)
        publisher.running.clear()  # the simulator died
        t0 = time.monotonic()
        with pytest.raises(ClockStopped, match=rf"the clock on {clock_topic} stopped at .* for 0.3 s"):
            clock.sleep(10.0)
        assert time.monotonic() - t0 < 2.0
        clock.close()
    finally:
        publisher.close()


def test_a_silent_clock_topic_fails_fast(clock_topic):
    with pytest.raises(ClockStopped, match=rf"nothing received on the clock topic {clock_topic} within 0.3 s"):
        RosTopicClock(clock_topic, timeout_s=0.3)


def test_no_clock_topic_is_the_wall_clock():
    clock = open_clock(None, timeout_s=1.0)
    assert isinstance(clock, WallClock)
    t0 = clock.now()
    clock.sleep(0.02)
    assert clock.now() - t0 >= 0.02
