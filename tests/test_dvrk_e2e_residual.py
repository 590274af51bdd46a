"""End to end: ``avsi-dvrk run --policy residual`` (the shipped residual, which observes both arms'
calibration errors) against ``avsi-dvrk sim-server`` at 8 and 14 mm, both as subprocesses on a
real rosmaster. The runner finds the rim and tracks the tools in the one served frame (the
camera tool tracker: the tool network and render-and-compare from the arms' measured poses), the
residual reads what it measured, and the simulator's verdict judges the trial."""

from __future__ import annotations

import json
import sys

import pytest
from dvrk_harness import REPO, restore_sigint

from test_dvrk_e2e import RUN_TIMEOUT_S, _events

SEEDS = {8: 1, 14: 4}
"""Per shunt size, an episode the residual completes in the env (0 deg; the server's ``--seed``)."""


@pytest.fixture(params=sorted(SEEDS), ids=lambda od: f"{od}mm")
def sim(request, ros, tmp_path):
    od = request.param
    prefix = ros.namespace(f"res{od}").rsplit("/", 1)[0]
    config = tmp_path / "sim.yaml"
    argv = [sys.executable, "-m", "deploy.cli", "sim-server", "--shunt-od-mm", str(od), "--vessel-angle-deg", "0",
            "--seed", str(SEEDS[od]), "--prefix", prefix, "--write-config", str(config)]  # fmt: skip
    proc = ros.start(f"sim_server{prefix.replace('/', '_')}", argv, "serving", timeout_s=120)
    yield ros, od, config, tmp_path
    proc.kill()
    proc.wait(timeout=10)


def test_the_shipped_residual_runs_on_the_simulated_dvrk_with_the_camera_tool_tracker(sim):
    import subprocess

    ros, od, config, tmp = sim
    run_dir = tmp / "run"
    argv = [sys.executable, "-m", "deploy.cli", "run", "--config", str(config), "--policy", "residual", "--home", "--run-dir", str(run_dir)]
    out = subprocess.run(argv, env=ros.env, cwd=REPO, capture_output=True, text=True, timeout=RUN_TIMEOUT_S, preexec_fn=restore_sigint)
    assert out.returncode == 0, out.stdout + out.stderr
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["status"] == "completed" and summary["refusals"] == [] and summary["estimate"]["found"]
    tracked = summary["tool_tracking"]  # measured once, in the frame the rim was found in
    assert tracked["psm1_found"] and tracked["psm2_found"] and tracked["shunt_found"] and tracked["failure"] is None
    assert [e["event"] for e in _events(run_dir, "tool_tracking")] == ["tool_tracking"]
    assert "tools: PSM1" in out.stdout  # the run says what the tracker measured
    verdict = summary["verdict"]
    assert verdict is not None and verdict["shunt_od_mm"] == pytest.approx(od)
    assert verdict["is_success"] is True, verdict
