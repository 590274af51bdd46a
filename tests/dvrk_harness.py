"""What the dVRK tests share: a real rosmaster on 127.0.0.1, a DDS domain of their own on
127.0.0.1, and the processes a test starts.

A process's rospy node can talk to one master for its whole life, so pytest's
process has one master for the session (``tests/conftest.py``'s ``ros``
fixture), and one ROS 2 domain (``ros2``), and every other node (fake PSMs, the
simulator-backed dVRK, image publishers, ``avsi-dvrk run``) is a subprocess, killed at teardown.
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Sequence
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
HOST = "127.0.0.1"


def restore_sigint() -> None:
    """A child's ``preexec_fn``: CI runs with SIGINT ignored and children inherit that, so a
    node under test would shrug off the Ctrl-C a test (or a user) sends it."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def free_port() -> int:
    with socket.socket() as s:
        s.bind((HOST, 0))
        return s.getsockname()[1]


def kill(proc: subprocess.Popen, sig: int = signal.SIGKILL, timeout_s: float = 10.0) -> None:
    """Signal the process group (a node may fork) and reap it."""
    if proc.poll() is None:
        try:
            os.killpg(proc.pid, sig)
        except ProcessLookupError:
            pass
    proc.wait(timeout=timeout_s)


def wait_for(predicate, timeout_s: float, what: str):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        time.sleep(0.01)
    raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")


class Ros:
    """The session's ROS 1 master or ROS 2 domain, its environment, this process's node on it
    (``bus``), and the processes a test started."""

    def __init__(self, uri: str, env: dict[str, str], bus, version: int = 1) -> None:
        self.uri, self.env, self.bus, self.version = uri, env, bus, version
        self.procs: list[subprocess.Popen] = []
        self._n = 0

    @property
    def home(self) -> Path:
        return Path(self.env["ROS_HOME"])

    def namespace(self, arm: str = "PSM1") -> str:
        self._n += 1
        return f"/t{self._n}/{arm}"

    def start(self, name: str, argv: Sequence[str], ready: str, timeout_s: float = 60.0, env: dict | None = None) -> subprocess.Popen:
        """Start ``argv`` (output to ``<ROS_HOME>/<name>.log``); return once the log shows ``ready``."""
        log = self.home / f"{name}.log"
        with open(log, "w") as out:
            proc = subprocess.Popen(list(argv), env=env or self.env, cwd=REPO, stdout=out, stderr=subprocess.STDOUT, start_new_session=True,
                                    preexec_fn=restore_sigint)  # fmt: skip
        self.procs.append(proc)
        deadline = time.monotonic() + timeout_s
        while ready not in log.read_text():
            assert proc.poll() is None and time.monotonic() < deadline, f"{name} did not start:\n{log.read_text()}"
            time.sleep(0.05)
        return proc

    def log(self, name: str) -> str:
        return (self.home / f"{name}.log").read_text()

    def fake_psm(self, namespace: str, *args: str) -> subprocess.Popen:
        """Start a fake PSM and return once it serves its topics."""
        argv = [sys.executable, "-m", "avsi_gym.dvrk.fake_psm", "--ns", namespace, "--ros", str(self.version), *args]
        return self.start(f"fake{namespace.replace('/', '_')}", argv, "serving")

    def kill_all(self) -> None:
        for proc in self.procs:
            kill(proc)
        self.procs.clear()


def ros_env(uri: str | None, home: Path) -> dict[str, str]:
    """The environment of a test's subprocesses: on the session's ROS 1 master (``uri``; None: none)."""
    env = dict(os.environ, ROS_IP=HOST, ROS_HOME=str(home), ROS_LOG_DIR=str(home / "log"))
    if uri is not None:
        env["ROS_MASTER_URI"] = uri
    env["PYTHONPATH"] = os.pathsep.join(p for p in (str(REPO), os.environ.get("PYTHONPATH")) if p)
    return env


def python(*args: str) -> list[str]:
    return [sys.executable, *args]
