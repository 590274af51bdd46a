"""``avsi-bench sim``'s bare-physics comparison: the replay of the env's own ``mj_step`` sequence
reproduces the env's final state (so the env/bare ratio compares the same physics), the replay's
exactness check notices a missing input, and the report carries the new fields with sane values.

On ``dilation_only/0deg/8mm``, the cheapest cell whose episode still grasps the rim (``eq_data``,
``eq_active``) and releases the shunt (the weld's fading ``eq_solref``): about 2 s a run."""

from __future__ import annotations

import json
import math

import mujoco
import numpy as np
import pytest

from eval import bench
from eval.trial import Cell, trial_seed

CELL = Cell("dilation_only", 0.0, 8.0)
SEED = trial_seed(0, CELL, 0)


@pytest.fixture(scope="module")
def recorded():
    run = bench._run(CELL, SEED, "scripted", record=True)
    assert mujoco.mj_step is bench._MJ_STEP  # the recorder is gone once the run ends
    return run


def test_replay_reproduces_the_envs_final_state(recorded) -> None:
    rec = recorded["recorder"]
    bare = bench.replay(rec)
    assert bare["qpos"].tobytes() == recorded["qpos"].tobytes()
    assert bare["qvel"].tobytes() == recorded["qvel"].tobytes()
    # The same physics steps, the same simulated time, and nothing but MuJoCo wrote the state.
    assert bare["sim_s"] == pytest.approx(recorded["info"]["trial_time_s"], abs=1e-12)
    assert bare["physics_steps"] == round(recorded["info"]["trial_time_s"] / recorded["timestep"])
    assert rec.state_writes == 0 and rec.foreign_calls == 0
    assert rec.untracked_model_fields() == []
    # The env's inputs are there: the servo targets, the grasp weld's anchor and switch, the fade.
    written = {(owner, name) for _, writes in rec.calls for owner, name, _ in writes}
    assert {("data", "ctrl"), ("data", "eq_active"), ("model", "eq_data"), ("model", "eq_solref")} <= written
    assert bench.replay(rec)["qpos"].tobytes() == bare["qpos"].tobytes()  # a replay leaves the recording as it was


def test_replay_without_an_input_is_not_exact(recorded) -> None:
    rec = recorded["recorder"]
    saved = rec.calls
    try:  # forget the shunt weld's fade: the replay must then end elsewhere
        rec.calls = [(n, tuple(w for w in writes if w[1] != "eq_solref")) for n, writes in saved]
        bare = bench.replay(rec)
    finally:
        rec.calls = saved
    assert bare["qpos"].tobytes() != recorded["qpos"].tobytes()
    assert np.abs(bare["qpos"] - recorded["qpos"]).max() > 0.0


def test_bench_sim_json_has_the_bare_physics_fields(capsys: pytest.CaptureFixture[str]) -> None:
    assert bench.main(["sim", "--json", "--trials", "1", "--cells", CELL.key]) == 0
    report = json.loads(capsys.readouterr().out)
    cell = report["cells"][CELL.key]
    trial = cell["per_trial"][0]
    for key in ("bare_wall_s", "bare_real_time_factor", "env_over_bare", "physics_share"):
        assert math.isfinite(trial[key]) and trial[key] > 0, key
    assert trial["physics_share"] < 1.0  # the env does more than step the physics
    # The ratio is the two real-time factors' (the same simulated seconds, two wall times).
    assert trial["env_over_bare"] == pytest.approx(trial["real_time_factor"] / trial["bare_real_time_factor"])
    assert trial["bare_real_time_factor"] == pytest.approx(trial["sim_s"] / trial["bare_wall_s"])
    assert trial["replay_exact"] is True and trial["replay_max_abs_diff"] == 0.0
    assert trial["rerun_identical"] is True
    assert trial["replay_physics_steps"] == trial["physics_steps"]
    assert trial["replay_state_writes"] == 0 and trial["replay_untracked_model_fields"] == []
    assert cell["median_env_over_bare"] == trial["env_over_bare"]
    assert cell["median_bare_real_time_factor"] == trial["bare_real_time_factor"]
    assert report["median_env_over_bare"] == {CELL.key: cell["median_env_over_bare"]}
    assert report["median_bare_real_time_factor"] == {CELL.key: cell["median_bare_real_time_factor"]}
    assert report["median_physics_share"] == {CELL.key: cell["median_physics_share"]}
    assert report["bare_target"] == {"env_over_bare_min": 0.95}
    assert report["meets_bare_target"] == (cell["median_env_over_bare"] >= 0.95)
    assert report["replay_exact"] is True and report["rerun_identical"] is True
    table = bench.format_table(report)
    assert "env/bare" in table and "bareRTF" in table and "bit for bit" in table
    assert f"{cell['median_env_over_bare']:.3f}" in table.splitlines()[2]
