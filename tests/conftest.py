"""Shared fixtures: the dVRK tests' one real rosmaster per pytest process (see ``dvrk_harness``), one torch thread."""

from __future__ import annotations

import os
import subprocess

import pytest
from dvrk_harness import HOST, Ros, free_port, kill, ros_env

import avsi_gym  # noqa: F401  (before any test module imports mujoco: it sets MUJOCO_GL to egl when unset)


@pytest.fixture(autouse=True)
def run_signing_key(tmp_path_factory, monkeypatch):
    """A signing key of the test session's own for ``avsi-train``'s run files, so tests never write
    the user's ``~/.config/avsi-gym`` key (subprocesses inherit the variable)."""
    from avsi_gym.safe_load import KEY_ENV

    monkeypatch.setenv(KEY_ENV, str(tmp_path_factory.getbasetemp() / "run-signing.key"))


@pytest.fixture
def one_torch_thread():
    """One torch thread for a test (the segmentation tests' modules ask for it): tiny tensors gain
    nothing from two, and on a busy 2-core machine OpenMP spinning costs 100x."""
    import torch

    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(previous)


@pytest.fixture(scope="session")
def ros(tmp_path_factory):
    """``rosmaster --core`` on 127.0.0.1 on a free port, and this process's node on it.

    ROS 1 is part of the test set-up (``scripts/setup.sh`` runs ``scripts/install_ros.sh``), so
    a machine without it fails here, saying how to install it, rather than skipping."""
    try:
        import rospy  # noqa: F401
    except ImportError as exc:
        pytest.fail(f"ROS 1 cannot be imported ({exc}); 'bash scripts/install_ros.sh' installs it", pytrace=False)
    from avsi_gym.dvrk.crtk_ros1 import init_node, wait_for_master

    port = free_port()
    uri = f"http://{HOST}:{port}"
    home = tmp_path_factory.mktemp("ros_home")
    env = ros_env(uri, home)
    master = subprocess.Popen(
        ["rosmaster", "--core", "-p", str(port)],
        env=env,
        stdout=subprocess.DEVNULL,
        stderr=open(home / "rosmaster.log", "w"),
        start_new_session=True,
    )
    saved = {k: os.environ.get(k) for k in ("ROS_IP", "ROS_HOME", "ROS_LOG_DIR")}
    try:
        wait_for_master(uri, 20.0)
        os.environ.update(ROS_IP=HOST, ROS_HOME=env["ROS_HOME"], ROS_LOG_DIR=env["ROS_LOG_DIR"])
        init_node("avsi_test_client", master_uri=uri, timeout_s=5.0)
        ros = Ros(uri, env)
        yield ros
        ros.kill_all()
    finally:
        kill(master)
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


@pytest.fixture
def procs(ros):
    """``ros``, killing every process the test started when it ends."""
    yield ros
    ros.kill_all()
