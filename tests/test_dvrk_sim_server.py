"""The simulator-backed dVRK and its ROS master: without one running, its error names a command
that starts one (and that command works); ``--start-master`` starts its own on 127.0.0.1, serves
through it and takes it down on exit. Real rosmaster processes, a real sim-server, no mocks."""

from __future__ import annotations

import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import yaml
from dvrk_harness import HOST, REPO, free_port, kill, restore_sigint, wait_for

from avsi_gym.dvrk.ros1 import MasterUnreachable, wait_for_master
from avsi_gym.dvrk.ros_master import MasterStartFailed, start_master


def _env(ros, uri: str | None) -> dict[str, str]:
    env = dict(ros.env)
    env.pop("ROS_MASTER_URI")
    if uri is not None:
        env["ROS_MASTER_URI"] = uri
    return env


def _run(argv: list[str], env: dict[str, str], timeout: float = 120.0) -> subprocess.CompletedProcess:
    return subprocess.run(argv, env=env, cwd=REPO, capture_output=True, text=True, timeout=timeout, preexec_fn=restore_sigint)


def _answers(uri: str) -> bool:
    try:
        wait_for_master(uri, 0.3)
        return True
    except MasterUnreachable:
        return False


def _listening_addresses(port: int) -> set[str]:
    """Local addresses of the TCP sockets listening on ``port`` (IPv4, /proc/net/tcp)."""
    out = set()
    for line in Path("/proc/net/tcp").read_text().splitlines()[1:]:
        local, state = line.split()[1], line.split()[3]
        ip_hex, port_hex = local.split(":")
        if state == "0A" and int(port_hex, 16) == port:
            out.add(".".join(str(int(ip_hex[i : i + 2], 16)) for i in (6, 4, 2, 0)))
    return out


def test_without_a_master_the_error_names_a_command_that_starts_one(ros):
    uri = f"http://{HOST}:{free_port()}"
    out = _run([sys.executable, "-m", "deploy.cli", "sim-server", "--master-timeout", "0.5"], _env(ros, uri))
    assert out.returncode == 1, out.stdout + out.stderr
    assert f"no ROS master answers at {uri}" in out.stderr and "--start-master" in out.stderr, out.stderr
    command = re.search(r"start one with '([^']+)'", out.stderr).group(1)
    assert command == f"rosmaster --core -p {uri.rsplit(':', 1)[1]}"
    master = subprocess.Popen(command.split(), env=dict(_env(ros, uri), ROS_IP=HOST), stdout=subprocess.DEVNULL,
                              stderr=subprocess.DEVNULL, start_new_session=True, preexec_fn=restore_sigint)  # fmt: skip
    try:
        wait_for_master(uri, 20.0)  # the command it names does start a master
    finally:
        kill(master)


def test_start_master_serves_through_its_own_master_on_loopback_and_takes_it_down(procs, tmp_path):
    ros = procs
    port = free_port()
    uri = f"http://{HOST}:{port}"
    assert not _answers(uri)
    config = tmp_path / "sim.yaml"
    argv = [sys.executable, "-m", "deploy.cli", "sim-server", "--start-master", "--seed", "1", "--camera-period", "5", "--write-config", str(config)]
    server = ros.start(f"own_master_{port}", argv, "serving", timeout_s=120, env=_env(ros, uri))
    try:
        assert f"sim-server: started a ROS master at {uri}" in ros.log(f"own_master_{port}")
        assert _answers(uri) and _listening_addresses(port) == {HOST}  # loopback only
        assert yaml.safe_load(config.read_text())["ros"]["master_uri"] == uri
        # a client with no ROS_MASTER_URI at all finds the master through the written config
        out = _run([sys.executable, "-m", "deploy.cli", "check", "--config", str(config), "--no-camera"], _env(ros, None), timeout=60)
        assert out.returncode == 0 and "psm1: DISABLED, homed False" in out.stdout and f"ros: the ROS master at {uri}" in out.stdout, out.stdout + out.stderr
        server.send_signal(signal.SIGTERM)
        server.wait(timeout=30)
        wait_for(lambda: not _answers(uri), 10.0, "the server's master to stop with it")
    finally:
        kill(server)


def test_start_master_uses_a_running_master_and_starts_none_off_loopback(ros):
    assert start_master(ros.uri) is None  # the session's master answers: nothing started
    with pytest.raises(MasterStartFailed, match=r"starts a master on 127\.0\.0\.1 only; ROS_MASTER_URI is http://10\.1\.2\.3:11311"):
        start_master("http://10.1.2.3:11311")


def test_a_started_master_dies_with_a_killed_parent(procs):
    ros = procs
    """Even a SIGKILLed sim-server (no clean-up) leaves no master answering for it."""
    uri = f"http://{HOST}:{free_port()}"
    code = f"import time; from avsi_gym.dvrk.ros_master import start_master; start_master({uri!r}); print('up', flush=True); time.sleep(120)"
    parent = ros.start(f"master_parent_{uri.rsplit(':', 1)[1]}", [sys.executable, "-c", code], "up", timeout_s=60, env=_env(ros, uri))
    try:
        assert _answers(uri)
        parent.send_signal(signal.SIGKILL)  # the parent only, not its group
        parent.wait(timeout=10)
        deadline = time.monotonic() + 10.0
        while _answers(uri) and time.monotonic() < deadline:
            time.sleep(0.1)
        assert not _answers(uri)
    finally:
        kill(parent)
