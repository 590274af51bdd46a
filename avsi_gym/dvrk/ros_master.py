"""A ROS 1 master of the simulator's own, on loopback (``avsi-dvrk sim-server --start-master``).

A dVRK brings its master (the console's ``roscore``); the simulator-backed dVRK
needs one too, and a new user has none running. ``roscore`` itself is not part of
the Debian ROS packages this project installs (``scripts/install_ros.sh``);
``rosmaster --core -p PORT`` is, and it is all the nodes here need (no
parameter server defaults, no ``rosout``). So :func:`master_hint` names that
command in every "no master" message and :func:`start_master` runs it.

The master it starts listens on 127.0.0.1 only (``ROS_IP``), lives in the
server's process group (a Ctrl-C or a group kill ends both) and is told by
the kernel to stop if the server dies without cleaning up (``PR_SET_PDEATHSIG``
on Linux): a leftover master would keep answering for a simulator that is gone.
"""

from __future__ import annotations

import ctypes
import ipaddress
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from urllib.parse import urlsplit

from avsi_gym.dvrk.arm import ArmError

DEFAULT_MASTER_URI = "http://127.0.0.1:11311"
"""ROS 1's default master, on loopback: where ``--start-master`` starts one when
``ROS_MASTER_URI`` is not set."""
_PR_SET_PDEATHSIG = 1


class MasterStartFailed(ArmError):
    """``--start-master`` could not start (or may not start) a master."""


def master_port(master_uri: str) -> int:
    return urlsplit(master_uri).port or 11311


def master_hint(master_uri: str) -> str:
    """What to run for a master at ``master_uri``: a command that works with this project's ROS."""
    return (
        f"start one with 'rosmaster --core -p {master_port(master_uri)}' ('roscore' where a full ROS install has it), "
        "or let 'avsi-dvrk sim-server --start-master' start its own"
    )


def is_loopback_uri(master_uri: str) -> bool:
    host = urlsplit(master_uri).hostname or ""
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def _child_setup() -> None:
    """In the master's process before exec: Ctrl-C ends it (a parent may ignore SIGINT,
    as CI does, and children inherit that), and it dies with its parent."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)
    if sys.platform.startswith("linux"):
        try:
            ctypes.CDLL(None, use_errno=True).prctl(_PR_SET_PDEATHSIG, signal.SIGTERM, 0, 0, 0)
        except (OSError, AttributeError):
            pass  # without it, a SIGKILLed server leaves the master; a group kill still ends it


def start_master(master_uri: str, timeout_s: float = 10.0) -> subprocess.Popen | None:
    """Start ``rosmaster --core`` at ``master_uri`` unless a master answers there already.

    Returns the process (stop it with :func:`stop_master`), or None when a running master
    is used. :class:`MasterStartFailed` for a URI off this machine's loopback (a master
    elsewhere is someone else's: this starts none there), a missing ``rosmaster`` or a
    master that does not come up (its port taken, its own error quoted).
    """
    from avsi_gym.dvrk.ros1 import MasterUnreachable, wait_for_master

    if not is_loopback_uri(master_uri):
        raise MasterStartFailed(f"--start-master starts a master on 127.0.0.1 only; ROS_MASTER_URI is {master_uri}: unset it, or start that master")
    try:
        wait_for_master(master_uri, 0.5)
        return None
    except MasterUnreachable:
        pass
    exe = shutil.which("rosmaster")
    if exe is None:
        raise MasterStartFailed("rosmaster is not installed: 'bash scripts/install_ros.sh' installs ROS 1 (python3-rosmaster)")
    env = dict(os.environ, ROS_MASTER_URI=master_uri, ROS_IP="127.0.0.1")  # ROS_IP: listen on loopback only
    env.pop("ROS_HOSTNAME", None)
    errors = tempfile.TemporaryFile(mode="w+")
    proc = subprocess.Popen([exe, "--core", "-p", str(master_port(master_uri))], env=env, stdout=subprocess.DEVNULL, stderr=errors, preexec_fn=_child_setup)  # fmt: skip
    try:
        _wait_up(proc, master_uri, timeout_s, errors)
    except BaseException:
        stop_master(proc)
        raise
    finally:
        errors.close()
    return proc


def _wait_up(proc: subprocess.Popen, master_uri: str, timeout_s: float, errors) -> None:
    from avsi_gym.dvrk.ros1 import MasterUnreachable, wait_for_master

    deadline = time.monotonic() + timeout_s
    while True:
        if proc.poll() is not None:
            errors.seek(0)
            tail = errors.read()[-600:].strip() or "no output"
            raise MasterStartFailed(f"rosmaster exited with status {proc.returncode} (port {master_port(master_uri)} taken?): {tail}")
        try:
            wait_for_master(master_uri, 0.25)
            return
        except MasterUnreachable:
            if time.monotonic() > deadline:
                raise MasterStartFailed(f"rosmaster started but does not answer at {master_uri} after {timeout_s:.1f} s") from None


def stop_master(proc: subprocess.Popen | None, timeout_s: float = 5.0) -> None:
    """SIGTERM, then SIGKILL after ``timeout_s``; reaps it."""
    if proc is None or proc.poll() is not None:
        return
    proc.terminate()
    try:
        proc.wait(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait(timeout=timeout_s)
