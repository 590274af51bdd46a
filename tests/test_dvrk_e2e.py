"""End to end: ``avsi-dvrk run --policy scripted`` against ``avsi-dvrk sim-server``, both as
subprocesses on a real rosmaster (ROS 1) or in a DDS domain of the session's own on loopback
(ROS 2, ``--ros 2``), the runner perceiving with the U-Net from the served camera images; the
simulator's own verdict says whether the 8 mm trial succeeded. Every test runs on both versions.

Also through the same server: ``check`` reports without moving anything and names an
unreachable master or a missing arm; a dry run with ``--home`` on arms nobody homed publishes
nothing on any command topic (not even the homing); two trials in a row each get a fresh
episode and print their verdict; ``replay`` draws the run. One server for the module: each
run asks it for a fresh episode (an episode nothing moved in is kept, so the dry run does not
use up the first trial's seed).
"""

from __future__ import annotations

import json
import re
import sys
import threading

import numpy as np
import pytest
import yaml
from dvrk_harness import REPO, free_port, restore_sigint, wait_for

SEED = 1  # the scripted controller succeeds on this 8 mm / 0 deg scene in the env (test_dvrk_observation)
RUN_TIMEOUT_S = 600.0
"""Wall seconds for the whole run. The runner ticks on the simulator's published clock, so a
slow machine makes the 30 s trial take longer instead of changing it; this only catches a hang."""


@pytest.fixture(scope="module", params=[1, 2], ids=["ros1", "ros2"])
def sim(request, tmp_path_factory):
    ros = request.getfixturevalue("ros" if request.param == 1 else "ros2")
    tmp = tmp_path_factory.mktemp("sim")
    prefix = ros.namespace("sim").rsplit("/", 1)[0]
    config = tmp / "sim.yaml"
    argv = [sys.executable, "-m", "deploy.cli", "sim-server", "--ros", str(ros.version), "--shunt-od-mm", "8", "--vessel-angle-deg", "0",
            "--seed", str(SEED), "--prefix", prefix, "--write-config", str(config), "--camera-period", "1.0"]  # fmt: skip
    proc = ros.start(f"sim_server{prefix.replace('/', '_')}", argv, "serving", timeout_s=120)
    yield ros, prefix, config, tmp
    proc.kill()
    proc.wait(timeout=10)


def avsi_dvrk(ros, *args: str, timeout: float = 150.0):
    import subprocess

    argv = [sys.executable, "-m", "deploy.cli", *args]
    return subprocess.run(argv, env=ros.env, cwd=REPO, capture_output=True, text=True, timeout=timeout, preexec_fn=restore_sigint)


def _variant(config, tmp, name: str, edit) -> str:
    doc = yaml.safe_load(config.read_text())
    edit(doc)
    path = tmp / f"{name}.yaml"
    path.write_text(yaml.safe_dump(doc))
    return str(path)


class CommandRecorder:
    """Every message on both arms' command topics (as the robot would receive them)."""

    def __init__(self, bus, prefix: str) -> None:
        self.lock, self.seen = threading.Lock(), []
        topics = {"servo_cp": "geometry_msgs/PoseStamped", "move_cp": "geometry_msgs/PoseStamped", "jaw/move_jp": "sensor_msgs/JointState",
                  "jaw/servo_jp": "sensor_msgs/JointState", "hold": "std_msgs/Empty", "state_command": "crtk_msgs/StringStamped"}  # fmt: skip
        self.subs = [bus.subscribe(f"{prefix}/{arm}/{t}", ros_type, self._on(f"{arm}/{t}"), qos="events", depth=100)
                     for arm in ("PSM1", "PSM2") for t, ros_type in topics.items()]  # fmt: skip

    def _on(self, name: str):
        def callback(msg) -> None:
            with self.lock:
                self.seen.append(name)

        return callback

    def close(self) -> None:
        for s in self.subs:
            s.close()


def test_check_reports_and_moves_nothing_then_names_what_is_missing(sim):
    ros, prefix, config, tmp = sim
    recorder = CommandRecorder(ros.bus, prefix)
    try:
        out = avsi_dvrk(ros, "check", "--config", str(config), timeout=60)
        assert out.returncode == 0, out.stdout + out.stderr
        assert "psm1: DISABLED, homed False" in out.stdout and "psm2: DISABLED" in out.stdout
        assert "camera (ros): 870x563" in out.stdout and "check: OK (nothing was moved)" in out.stdout
        assert ("ros: the ROS master at" if ros.version == 1 else "ros: ROS 2 (DDS domain") in out.stdout, out.stdout
        assert recorder.seen == []
    finally:
        recorder.close()
    missing = _variant(config, tmp, "missing", lambda d: d["arms"]["psm2"].update(namespace="/nobody/PSM2") or d["ros"].update(connect_timeout_s=1.0))
    out = avsi_dvrk(ros, "check", "--config", missing, "--no-camera", timeout=60)
    assert out.returncode == 1 and "FAIL psm2: psm2: nothing received yet on measured_cp" in out.stdout, out.stdout
    if ros.version == 1:
        closed = _variant(config, tmp, "closed", lambda d: d["ros"].update(master_uri=f"http://127.0.0.1:{free_port()}", connect_timeout_s=1.0))
        out = avsi_dvrk(ros, "check", "--config", closed, timeout=60)
        assert out.returncode == 1 and "FAIL ros: no ROS master answers at" in out.stdout, out.stdout
    else:  # ROS 2 has no master to miss; another domain is a world where nobody serves the arms
        other = _variant(config, tmp, "other_domain", lambda d: d["ros"].update(domain_id=(d["ros"]["domain_id"] + 1) % 200, connect_timeout_s=1.0))
        out = avsi_dvrk(ros, "check", "--config", other, "--no-camera", timeout=60)
        assert out.returncode == 1 and "FAIL ros: nothing received on the clock topic" in out.stdout, out.stdout


def _operating_states(bus, prefix: str) -> dict[str, str]:
    from avsi_gym.dvrk.crtk import CrtkArm, CrtkTopics

    out = {}
    for arm in ("PSM1", "PSM2"):
        client = CrtkArm.connect(arm.lower(), CrtkTopics(namespace=f"{prefix}/{arm}"), bus, timeout_s=15.0)
        try:
            s = client.state()
            out[arm] = f"{s.operating_state}, homed {s.homed}"
        finally:
            client.close()
    return out


def _events(run_dir, kind: str) -> list[dict]:
    return [e for e in map(json.loads, (run_dir / "log.jsonl").read_text().splitlines()) if e["event"] == kind]


def test_dry_run_with_home_on_unhomed_arms_publishes_nothing(sim):
    """The recommended dry run on a fresh server: --home is recorded, not sent, and the dry run
    goes on as if the arms were homed, every command still judged by the safety layer."""
    ros, prefix, config, tmp = sim
    assert _operating_states(ros.bus, prefix) == {"PSM1": "DISABLED, homed False", "PSM2": "DISABLED, homed False"}
    short = _variant(config, tmp, "short", lambda d: d["task"].update(time_limit_s=1.0))
    recorder = CommandRecorder(ros.bus, prefix)
    connected, done = [], threading.Event()

    def watch() -> None:  # the runner's publishers do reach the recorder while it runs
        while not done.is_set():
            connected.append(sum(s.publisher_count() > 0 for s in recorder.subs))
            done.wait(0.05)

    watcher = threading.Thread(target=watch)
    watcher.start()
    try:
        run_dir = tmp / "dry"
        out = avsi_dvrk(ros, "run", "--config", short, "--policy", "scripted", "--dry-run", "--home", "--run-dir", str(run_dir))
        assert out.returncode == 0, out.stdout + out.stderr
        summary = json.loads((run_dir / "summary.json").read_text())
        assert summary["dry_run"] and summary["status"] == "time_limit" and summary["commands_forwarded"]["psm2"] > 0
        assert summary["commands_sent_to_robot"] == {"psm1": 0, "psm2": 0} and summary["refusals"] == []
        assert [(e["arm"], e["sent"], e["recorded"]) for e in _events(run_dir, "home")] == [
            ("psm1", False, ["enable", "home"]), ("psm2", False, ["enable", "home"])]  # fmt: skip
        assert max(connected) >= 12  # every command topic of both arms had the runner's publisher
        assert recorder.seen == []  # no motion, no jaw, no hold, no state_command: the homing was not sent
        assert "--home is logged, not sent" in out.stdout and "verdict: none: a dry run moves nothing" in out.stdout
        assert f"log: {run_dir}" in out.stdout
    finally:
        done.set()
        watcher.join()
        recorder.close()
    assert _operating_states(ros.bus, prefix) == {"PSM1": "DISABLED, homed False", "PSM2": "DISABLED, homed False"}


def test_scripted_trials_in_a_row_against_the_simulator_each_get_a_fresh_episode_and_a_verdict(sim):
    """Two runs against one server, as a user repeats a trial: the first (seed 1) succeeds; the
    second gets the next episode (a new scene, the shunt back in PSM2's closed jaw) and its own
    verdict. Each run prints the verdict and where its log is."""
    ros, prefix, config, tmp = sim
    verdicts = []
    sub = ros.bus.subscribe(f"{prefix}/avsi_sim/verdict", "std_msgs/String", lambda m: verdicts.append(json.loads(m.data)), qos="latched", depth=10)
    recorder = CommandRecorder(ros.bus, prefix)  # the positive control of the dry run's test
    try:
        run_dir = tmp / "run"
        out = avsi_dvrk(ros, "run", "--config", str(config), "--policy", "scripted", "--home", "--run-dir", str(run_dir), timeout=RUN_TIMEOUT_S)
        assert out.returncode == 0, out.stdout + out.stderr
        summary = json.loads((run_dir / "summary.json").read_text())
        assert summary["status"] == "completed" and summary["refusals"] == []
        assert summary["estimate"]["found"]  # the U-Net found the rim in the served image
        assert summary["episode"]["seed"] == SEED  # the dry run before moved nothing: its episode was kept
        verdict = wait_for(lambda: [v for v in verdicts if v["episode"] == summary["episode"]["episode"]], 30.0, "the simulator's verdict")[-1]
        assert verdict["is_success"] is True and verdict["failure_mode"] is None and verdict["terminated"], verdict
        assert verdict["shunt_od_mm"] == pytest.approx(8.0)
        assert summary["verdict"] == verdict  # the runner read the same verdict
        assert "avsi-dvrk run: verdict: SUCCESS (the simulator's, episode" in out.stdout and f"log: {run_dir}" in out.stdout, out.stdout
        timing = summary["tick_timing"]  # every tick timed, and spaced by the period on the simulator's clock
        assert timing["ticks"] == summary["ticks"] == len(_events(run_dir, "tick_work")[0]["work_s"])
        assert timing["period_ms"] == pytest.approx(40.0) and timing["interval_ms"]["p50"] == pytest.approx(40.0, abs=1.0)
        assert "ticks every 40 ms: work p50" in out.stdout
        assert {"PSM1/servo_cp", "PSM2/servo_cp", "PSM2/jaw/move_jp", "PSM1/hold"} <= set(recorder.seen)
        # measured_cf carries the simulator's grip loads: PSM1 holds the stretched rim (a few N), PSM2
        # pushes the 8 mm shunt in (about 1 N at the ticks' samples).
        ticks = _events(run_dir, "tick")
        peak = {n: max(np.linalg.norm(t["measured"][n]["force_base"]) for t in ticks) for n in ("psm1", "psm2")}
        assert ticks[0]["measured"]["psm1"]["force_base"] == [0.0, 0.0, 0.0] and peak["psm1"] > 1.0 and peak["psm2"] > 0.2

        again = tmp / "run_again"  # the same command once more: the server ended its episode with the verdict
        out2 = avsi_dvrk(ros, "run", "--config", str(config), "--policy", "scripted", "--home", "--run-dir", str(again), timeout=RUN_TIMEOUT_S)
        second = json.loads((again / "summary.json").read_text())
        assert second["status"] in ("completed", "time_limit"), out2.stdout + out2.stderr
        assert second["episode"]["episode"] == summary["episode"]["episode"] + 1 and second["episode"]["seed"] == SEED + 1
        assert second["verdict"] is not None and second["verdict"]["episode"] == second["episode"]["episode"]
        assert re.search(r"avsi-dvrk run: verdict: (SUCCESS|FAILURE [DS]:) .*episode", out2.stdout), out2.stdout
        wait_for(lambda: [v for v in verdicts if v["episode"] == second["episode"]["episode"]], 30.0, "the second episode's verdict")
    finally:
        sub.close()
        recorder.close()
    replay = avsi_dvrk(ros, "replay", str(run_dir), timeout=60)
    assert replay.returncode == 0 and "status: completed" in replay.stdout and (run_dir / "overview.png").is_file()
    assert "verdict: SUCCESS" in replay.stdout
