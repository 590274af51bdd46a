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
    from avsi_gym.dvrk.ros import open_bus
    from avsi_gym.dvrk.ros1 import wait_for_master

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
        ros = Ros(uri, env, open_bus(1, master_uri=uri, timeout_s=5.0, node_name="avsi_test_client"))
        yield ros
        ros.kill_all()
    finally:
        kill(master)
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


@pytest.fixture(scope="session")
def ros2(tmp_path_factory):
    """A DDS domain of this session's own, discovery and traffic on 127.0.0.1 only, and this
    process's ROS 2 participant in it; subprocesses join it through their environment
    (``ROS_DOMAIN_ID``, ``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST``)."""
    try:
        import cyclonedds  # noqa: F401
    except ImportError as exc:
        pytest.fail(f"Cyclone DDS cannot be imported ({exc}); pip install -c constraints.txt -e '.[ros2]' installs it", pytrace=False)
    from avsi_gym.dvrk.ros import open_bus

    domain_id = 100 + os.getpid() % 100  # not ROS 2's default 0, and not another session's on this machine
    home = tmp_path_factory.mktemp("ros2_home")
    env = dict(ros_env(None, home), ROS_DOMAIN_ID=str(domain_id), ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST")
    ros = Ros(f"dds://domain/{domain_id}", env, open_bus(2, domain_id=domain_id, localhost_only=True, node_name="avsi_test_client"), version=2)
    yield ros
    ros.kill_all()


@pytest.fixture
def procs(ros):
    """``ros``, killing every process the test started when it ends."""
    yield ros
    ros.kill_all()
