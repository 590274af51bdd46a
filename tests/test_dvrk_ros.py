"""The CRTK client against real ROS 1 and real ROS 2: fake PSM nodes in their own processes.

ROS 1: the session's ``rosmaster --core`` on 127.0.0.1 on a free port (``tests/conftest.py``);
ROS 2: the session's own DDS domain, discovery on 127.0.0.1 only. Fake PSMs are
``python -m avsi_gym.dvrk.fake_psm [--ros 2]`` subprocesses, each under its own namespace so
that one test's node never talks to another's client; every process is killed at teardown.
This process's own ROS 1 node (the client) can talk to one master only, for its whole life
(rospy's rule), hence one master per pytest process. The tests of the protocol (handshake,
motion, jaw, staleness, the safety layer on the wire) run on both versions (the ``node``
fixture); those of the master and of where rospy listens on ROS 1 alone.

Needs ROS 1 (``scripts/setup.sh`` installs it through ``scripts/install_ros.sh``) and Cyclone
DDS (the ``ros2`` extra); without them the fixtures fail and say so.
"""

from __future__ import annotations

import ipaddress
import os
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from dvrk_harness import HOST, REPO, free_port, kill, wait_for
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from avsi_gym.dvrk.arm import ArmTimeout, rotation_exp
from avsi_gym.dvrk.crtk import CrtkArm, CrtkTopics, msg_to_pose
from avsi_gym.dvrk.ros1 import MasterUnreachable, bind_to_master_interface, interface_towards, wait_for_master
from avsi_gym.dvrk.safety import ArmLimits, SafetyLayer, SafetyViolation


@pytest.fixture(params=[1, 2], ids=["ros1", "ros2"])
def node(request):
    """The session's ROS 1 or ROS 2 harness (``dvrk_harness.Ros``), killing what the test started."""
    harness = request.getfixturevalue("ros" if request.param == 1 else "ros2")
    yield harness
    harness.kill_all()


def connect(harness, ns: str, **topics) -> CrtkArm:
    return CrtkArm.connect(ns.strip("/").lower(), CrtkTopics(namespace=ns, **topics), harness.bus, timeout_s=15.0)


def test_enable_home_handshake(node):
    ns = node.namespace()
    node.fake_psm(ns, "--home-time", "0.3")
    arm = connect(node, ns)
    try:
        s = arm.state()
        assert (s.operating_state, s.enabled, s.homed) == ("DISABLED", False, False)
        arm.enable(timeout_s=5.0)
        assert arm.state().enabled and not arm.state().homed
        start = time.monotonic()
        arm.home(timeout_s=5.0)
        assert time.monotonic() - start >= 0.25  # the fake's homing took its time
        s = arm.state()
        assert s.enabled and s.homed and not s.busy
        assert s.T_base_tip.shape == (4, 4) and s.age() < 0.5
    finally:
        arm.close()


def test_home_times_out_with_the_state_it_saw(node):
    ns = node.namespace()
    node.fake_psm(ns, "--home-time", "30")
    arm = connect(node, ns)
    try:
        with pytest.raises(ArmTimeout, match=r"did not home within 0.5 s .*state ENABLED, homed False, busy True"):
            arm.home(timeout_s=0.5)
    finally:
        arm.close()


def test_move_cp_converges_at_bounded_speed(node):
    ns = node.namespace()
    node.fake_psm(ns, "--speed", "0.02", "--home-time", "0.05")
    arm = connect(node, ns)
    try:
        arm.home(timeout_s=5.0)
        start = arm.state().T_base_tip
        goal = start.copy()
        goal[:3, 3] += [0.01, -0.005, 0.004]
        goal[:3, :3] = goal[:3, :3] @ rotation_exp([0.0, 0.0, 0.2])
        t0 = time.monotonic()
        arm.move_cp(goal)
        wait_for(lambda: arm.state().busy, 5.0, "busy")
        mid = arm.state()
        assert np.linalg.norm(mid.position - start[:3, 3]) < np.linalg.norm(goal[:3, 3] - start[:3, 3])
        wait_for(lambda: not arm.state().busy, 10.0, "the move to end")
        elapsed = time.monotonic() - t0
        end = arm.state().T_base_tip
        np.testing.assert_allclose(end, goal, atol=1e-6)
        assert elapsed >= np.linalg.norm(goal[:3, 3] - start[:3, 3]) / 0.02 * 0.9  # not faster than 20 mm/s
        # setpoint_cp is its own stream: its last sample may land just after operating_state says idle
        wait_for(lambda: np.allclose(arm.state().T_base_setpoint, goal, atol=1e-6), 2.0, "the setpoint at the goal")
    finally:
        arm.close()


def test_servo_cp_and_jaw(node):
    ns = node.namespace()
    node.fake_psm(ns, "--home-time", "0.05", "--jaw-speed", "2.0")
    arm = connect(node, ns)
    try:
        arm.home(timeout_s=5.0)
        target = arm.state().T_base_tip.copy()
        target[:3, 3] += [0.0005, 0.0, 0.0]
        arm.servo_cp(target)
        wait_for(lambda: np.allclose(arm.state().T_base_tip, target, atol=1e-9), 5.0, "servo_cp")
        arm.move_jaw(1.0)
        wait_for(lambda: 0.05 < arm.state().jaw < 0.95, 5.0, "the jaw on its way")
        wait_for(lambda: abs(arm.state().jaw - 1.0) < 1e-9, 5.0, "the jaw open")
        arm.servo_jaw(-0.3)
        wait_for(lambda: abs(arm.state().jaw + 0.3) < 1e-9, 5.0, "the jaw closed at once")
    finally:
        arm.close()


def test_motion_is_ignored_until_homed(node):
    ns = node.namespace()
    node.fake_psm(ns)
    arm = connect(node, ns)
    try:
        before = arm.state().T_base_tip
        moved = before.copy()
        moved[:3, 3] += 0.001
        arm.servo_cp(moved)
        time.sleep(0.2)
        np.testing.assert_allclose(arm.state().T_base_tip, before)
    finally:
        arm.close()


def _topic_types(ros) -> tuple[dict[str, str], dict[str, list[str]], dict[str, list[str]]]:
    import rosgraph

    master = rosgraph.Master("/avsi_test_probe", master_uri=ros.uri)
    types = dict(master.getTopicTypes())
    pubs, subs, _ = master.getSystemState()
    return types, {t: n for t, n in pubs}, {t: n for t, n in subs}


@pytest.mark.parametrize("cp_type", ["PoseStamped", "TransformStamped"])
def test_exact_topic_names_and_types(procs, cp_type):
    ns = procs.namespace()
    procs.fake_psm(ns, "--cp-type", cp_type)
    arm = connect(procs, ns, cp_type=cp_type)
    try:
        types, pubs, subs = _topic_types(procs)
        cp = f"geometry_msgs/{cp_type}"
        robot_out = {"measured_cp": cp, "setpoint_cp": cp, "operating_state": "crtk_msgs/OperatingState", "jaw/measured_js": "sensor_msgs/JointState",
                     "measured_cf": "geometry_msgs/WrenchStamped"}  # fmt: skip
        robot_in = {
            "state_command": "crtk_msgs/StringStamped",
            "move_cp": cp,
            "servo_cp": cp,
            "jaw/move_jp": "sensor_msgs/JointState",
            "jaw/servo_jp": "sensor_msgs/JointState",
            "hold": "std_msgs/Empty",
        }
        for rel, ros_type in {**robot_out, **robot_in}.items():
            topic = f"{ns}/{rel}"
            assert types.get(topic) == ros_type, topic
        client = [n for n in pubs[f"{ns}/move_cp"]]
        assert any(n.startswith("/avsi_test_client") for n in client)
        for rel in robot_out:
            assert any(n.startswith("/avsi_test_client") for n in subs[f"{ns}/{rel}"]), rel
            assert any(n.startswith("/fake_") for n in pubs[f"{ns}/{rel}"]), rel
        for rel in robot_in:
            assert any(n.startswith("/fake_") for n in subs[f"{ns}/{rel}"]), rel
        wait_for(lambda: arm.state().force_base is not None, 5.0, "measured_cf")
        assert arm.state().force_base.tolist() == [0.0, 0.0, 0.0]  # a fake arm carries no load
    finally:
        arm.close()


def test_state_goes_stale_when_the_node_dies(node):
    ns = node.namespace()
    fake = node.fake_psm(ns, "--home-time", "0.05")
    arm = connect(node, ns)
    try:
        arm.home(timeout_s=5.0)
        layer = SafetyLayer({"psm1": arm}, {"psm1": _LIMITS_AROUND(arm)}, stale_after_s=0.2)
        safe = layer.arm("psm1")
        safe.servo_cp(arm.state().T_base_tip)  # fresh: accepted
        assert arm.state().age() < 0.2
        kill(fake)
        time.sleep(0.4)
        assert arm.state().age() > 0.35
        with pytest.raises(SafetyViolation) as info:
            safe.servo_cp(arm.state().T_base_tip)
        assert info.value.rule == "fresh_state"
    finally:
        arm.close()


def test_connect_names_a_missing_arm(node):
    with pytest.raises(ArmTimeout, match=r"nothing received yet on measured_cp, operating_state, jaw/measured_js under /nobody"):
        CrtkArm.connect("psm1", CrtkTopics(namespace="/nobody"), node.bus, timeout_s=0.5)


def test_unreachable_master_is_a_clear_error_within_the_timeout(ros):
    closed = f"http://{HOST}:{free_port()}"
    t0 = time.monotonic()
    with pytest.raises(MasterUnreachable, match=rf"no ROS master answers at {closed} within 0.5 s"):
        wait_for_master(closed, 0.5)
    assert time.monotonic() - t0 < 1.5
    # a port that accepts but never answers (a hung master) times out too
    with socket.socket() as silent:
        silent.bind((HOST, 0))
        silent.listen()
        uri = f"http://{HOST}:{silent.getsockname()[1]}"
        t0 = time.monotonic()
        with pytest.raises(MasterUnreachable, match="TimeoutError|timed out"):
            wait_for_master(uri, 0.5)
        assert time.monotonic() - t0 < 2.0


def test_unreachable_master_from_a_fresh_process(ros):
    """The real entry point, in a process with no node yet: connect() fails fast, naming the master."""
    closed = f"http://{HOST}:{free_port()}"
    code = (
        "import time; t = time.monotonic()\n"
        "from avsi_gym.dvrk.ros import open_bus\n"
        "from avsi_gym.dvrk.ros1 import MasterUnreachable\n"
        "try:\n"
        f"    open_bus(1, master_uri={closed!r}, timeout_s=1.0)\n"
        "except MasterUnreachable as exc:\n"
        "    print('ERR', exc); print('ELAPSED', time.monotonic() - t)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], env=ros.env, cwd=REPO, capture_output=True, text=True, timeout=60)
    assert f"ERR no ROS master answers at {closed} within 1.0 s" in out.stdout, out.stdout + out.stderr
    elapsed = float(out.stdout.split("ELAPSED")[1])
    assert elapsed < 3.0
    node = subprocess.run(
        [sys.executable, "-m", "avsi_gym.dvrk.fake_psm", "--master-timeout", "1"],
        env=dict(ros.env, ROS_MASTER_URI=closed),
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert node.returncode == 1 and "no ROS master answers" in node.stderr


# ---- the safety layer on the wire --------------------------------------------


def _LIMITS_AROUND(arm: CrtkArm, half_box: float = 0.01) -> ArmLimits:
    p = arm.state().position
    return ArmLimits(
        workspace_min=p - half_box,
        workspace_max=p + half_box,
        max_step_m=0.003,
        max_step_rad=0.1,
        max_speed_m_s=0.05,
        max_angular_speed_rad_s=1.0,
        jaw_min_rad=-0.35,
        jaw_max_rad=1.05,
    )


class _Recorder:
    """Every command message that crosses the wire on an arm's command topics."""

    def __init__(self, bus, topics: CrtkTopics) -> None:
        self.lock = threading.Lock()
        self.poses: list[np.ndarray] = []
        self.jaws: list[float] = []
        cp = f"geometry_msgs/{topics.cp_type}"
        self.subs = [
            bus.subscribe(topics.topic(k), cp, self._pose, qos="events", depth=1000) for k in ("move_cp", "servo_cp")
        ] + [bus.subscribe(topics.topic(k), "sensor_msgs/JointState", self._jaw, qos="events", depth=1000) for k in ("jaw_move_jp", "jaw_servo_jp")]

    def _pose(self, msg) -> None:
        with self.lock:
            self.poses.append(msg_to_pose(msg))

    def _jaw(self, msg) -> None:
        with self.lock:
            self.jaws.extend(msg.position)

    def close(self) -> None:
        for s in self.subs:
            s.close()


_wire_command = st.one_of(
    st.tuples(st.sampled_from(["move_cp", "servo_cp"]), st.lists(st.floats(-0.004, 0.004), min_size=3, max_size=3), st.floats(-0.15, 0.15)),
    st.tuples(st.sampled_from(["move_cp", "servo_cp"]), st.lists(st.floats(allow_nan=True, allow_infinity=True), min_size=3, max_size=3), st.floats(allow_nan=True)),
    st.tuples(st.sampled_from(["move_jaw", "servo_jaw"]), st.just([]), st.floats(allow_nan=True, allow_infinity=True) | st.floats(-0.5, 1.2)),
)


@pytest.fixture(scope="module", params=[1, 2], ids=["ros1", "ros2"])
def wire(request):
    """One fake PSM, a client arm and a recorder shared by the examples of the property test."""
    harness = request.getfixturevalue("ros" if request.param == 1 else "ros2")
    ns = harness.namespace()
    proc = harness.fake_psm(ns, "--home-time", "0.05", "--speed", "0.05")
    arm = connect(harness, ns)
    arm.home(timeout_s=5.0)
    recorder = _Recorder(harness.bus, arm.topics)
    wait_for(lambda: all(s.publisher_count() > 0 for s in recorder.subs), 10.0, "the recorder's connections")
    limits = _LIMITS_AROUND(arm)
    yield arm, recorder, limits
    recorder.close()
    arm.close()
    kill(proc)


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])
@given(st.lists(_wire_command, min_size=1, max_size=6))
def test_no_command_outside_the_limits_is_ever_published(wire, commands):
    arm, recorder, limits = wire
    with recorder.lock:
        recorder.poses.clear()
        recorder.jaws.clear()
    layer = SafetyLayer({"psm1": arm}, {"psm1": limits}, stale_after_s=0.5)
    safe = layer.arm("psm1")
    for kind, dp, angle in commands:
        try:
            if kind.endswith("_cp"):
                T = arm.state().T_base_tip.copy()
                with np.errstate(all="ignore"):  # a policy's inf/NaN output, refused by the layer
                    T[:3, 3] += dp
                    T[:3, :3] = T[:3, :3] @ rotation_exp([0.0, 0.0, angle])
                getattr(safe, kind)(T)
            else:
                getattr(safe, kind)(angle)
        except SafetyViolation:
            layer.reset()
        time.sleep(0.02)
    forwarded = layer.sent("psm1")
    n_jaw = sum(1 for kind, _ in forwarded if kind.endswith("jaw"))
    time.sleep(0.1)
    with recorder.lock:
        poses, jaws = list(recorder.poses), list(recorder.jaws)
    for T in poses:  # forwarded commands and holds (which re-send the current setpoint)
        assert np.isfinite(T).all()
        assert (T[:3, 3] >= limits.workspace_min - 1e-9).all() and (T[:3, 3] <= limits.workspace_max + 1e-9).all()
    for a in jaws:
        assert np.isfinite(a) and limits.jaw_min_rad <= a <= limits.jaw_max_rad
    # nothing but forwarded jaw commands went out (queue_size 1 may drop an
    # intermediate one, never the last)
    assert len(jaws) <= n_jaw
    if n_jaw:
        assert jaws and jaws[-1] == [v for kind, v in forwarded if kind.endswith("jaw")][-1]


# ---- where the nodes listen -------------------------------------------------


def _listening_addresses(pid: int) -> set[tuple[str, int]]:
    """(address, port) of every TCP socket process ``pid`` listens on, from /proc."""
    inodes = set()
    for fd in Path(f"/proc/{pid}/fd").iterdir():
        try:
            target = os.readlink(fd)
        except OSError:
            continue
        if target.startswith("socket:["):
            inodes.add(target[8:-1])
    found = set()
    for table, width in (("tcp", 8), ("tcp6", 32)):
        for line in Path(f"/proc/{pid}/net/{table}").read_text().splitlines()[1:]:
            fields = line.split()
            local, state, inode = fields[1], fields[3], fields[9]
            if state == "0A" and inode in inodes:  # 0A: LISTEN
                hex_ip, hex_port = local.split(":")
                raw = bytes.fromhex(hex_ip)
                ip = str(ipaddress.ip_address(raw[::-1] if width == 8 else b"".join(raw[i:i + 4][::-1] for i in range(0, 16, 4))))
                found.add((ip, int(hex_port, 16)))
    return found


def test_a_node_listens_on_loopback_only_for_a_master_on_loopback(procs):
    """Without ROS_IP/ROS_HOSTNAME rospy would bind 0.0.0.0: a node that commands a robot must
    not be reachable from every network the machine is on."""
    env = {k: v for k, v in procs.env.items() if k not in ("ROS_IP", "ROS_HOSTNAME")}
    ns = procs.namespace()
    proc = procs.start("fake_bind", [sys.executable, "-m", "avsi_gym.dvrk.fake_psm", "--ns", ns], "serving", env=env)
    listening = wait_for(lambda: _listening_addresses(proc.pid), 10.0, "the node's servers")
    assert len(listening) >= 2  # XML-RPC and TCPROS
    assert {ip for ip, _ in listening} == {"127.0.0.1"}, listening


def test_the_interface_towards_a_master_on_loopback_is_loopback():
    assert interface_towards("http://localhost:11311") == "127.0.0.1"
    assert interface_towards("http://127.0.0.7:11311/") == "127.0.0.1"
    with pytest.raises(MasterUnreachable, match="http://HOST:PORT"):
        interface_towards("11311")


def test_the_users_ros_ip_decides_where_the_node_listens(monkeypatch):
    monkeypatch.setenv("ROS_IP", "127.0.0.1")
    assert bind_to_master_interface("http://localhost:11311") is None
    monkeypatch.delenv("ROS_IP")
    monkeypatch.setenv("ROS_HOSTNAME", "localhost")
    assert bind_to_master_interface("http://localhost:11311") is None
