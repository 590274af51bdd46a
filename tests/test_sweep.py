"""``avsi-train sweep`` on the local backend: a run folder per seed, the summary, resuming (a longer
``--timesteps`` goes on from the finished run), and the options it refuses. The Ray backend's
tests are in test_ray_backend.py."""

from __future__ import annotations

import contextlib
import io
import json
import math

import pytest
from test_train_cli import tiny_yaml

from train import sweep



def run_sweep(*args: str) -> tuple[int, str]:
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        rc = sweep.main(list(args))
    return rc, out.getvalue()


def test_a_local_sweep_trains_summarises_and_resumes_a_longer_budget(tmp_path):
    recipe = tiny_yaml(tmp_path / "tiny.yml", learning_starts=100, checkpoint_freq=100_000)
    args = ["--out", str(tmp_path / "sweep"), "--seeds", "3", "--hyperparams", str(recipe),
            "--env", "AVSI/DilationResidual-v0", "--n-envs", "1"]  # fmt: skip
    rc, text = run_sweep(*args)
    assert rc == 0, text
    summary = json.loads((tmp_path / "sweep" / "sweep.json").read_text())
    assert [(r["name"], r["timesteps"]) for r in summary["runs"]] == [("tiny-seed3", 200)]
    assert summary["recipes"]["tiny"]["final_success_ci95"] is None  # one seed: no interval
    assert "tiny: final held-out success" in text
    rc, text = run_sweep(*args, "--timesteps", "300")
    assert rc == 0 and "0 finished already, 1 to run" in text
    summary = json.loads((tmp_path / "sweep" / "sweep.json").read_text())
    assert summary["runs"][0]["timesteps"] == 300
    config = json.loads((tmp_path / "sweep" / "tiny-seed3" / "config.json").read_text())
    assert config["resumes"] == 1  # went on from the finished run, not a new one


@pytest.mark.parametrize("option", ["--seed", "--resume"])
def test_options_the_sweep_sets_per_run_are_refused(option, tmp_path, capsys):
    with pytest.raises(SystemExit) as exit_:
        sweep.main(["--out", str(tmp_path), "--seeds", "0", option, "1"])
    assert exit_.value.code == 2 and f"{option} is set by the sweep for each run" in capsys.readouterr().err


def test_an_unknown_option_fails_before_any_run(tmp_path, capsys):
    with pytest.raises(SystemExit):
        sweep.main(["--out", str(tmp_path / "s"), "--seeds", "0", "--timesteeps", "5"])
    assert "unrecognized arguments: --timesteeps" in capsys.readouterr().err
    assert not (tmp_path / "s").exists()


def test_the_t_interval_of_three_seeds():
    lo, hi = sweep.t_interval([0.5, 0.6, 0.7])
    half = 4.303 * 0.1 / math.sqrt(3)
    assert lo == pytest.approx(0.6 - half) and hi == pytest.approx(0.6 + half)
    assert sweep.t_interval([0.5]) is None
