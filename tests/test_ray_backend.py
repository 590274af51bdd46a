"""``--backend ray`` (issue 27) on a real Ray cluster: a head node and a worker node, each its own
``ray start`` process, on loopback only (``tests/ray_harness.py``). No mocks of Ray.

- ``avsi-eval table1 --backend ray`` gives the local pool's trials, field for field but the wall
  time; its journal is the local backend's (a run begun locally is finished on the cluster);
- ``avsi-data generate --backend ray`` writes the local backend's bytes;
- ``avsi-train sweep --backend ray`` trains every seed, returns the run folders signed for
  ``--resume`` here, and summarises them;
- a worker node killed in the middle of a Table I run loses no trial, and the table is right;
- the errors: an unreachable head, ``--address`` without ``--backend ray``, Ray not installed.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest

from avsi_gym.safe_load import verify_signature
from eval import table1
from ray_harness import VENV_BIN, LoopbackRayCluster
from test_train_cli import tiny_yaml
from train import data as avsi_data

CELL = "dilation_only/0deg/8mm"
TRIALS = 6
TABLE = ["--trials", str(TRIALS), "--cells", CELL, "--perception", "oracle", "--no-progress"]


@pytest.fixture(scope="module")
def cluster():
    with LoopbackRayCluster(cpus_per_node=1, workers=1) as c:
        yield c


def journal_trials(out: Path) -> dict[tuple[str, int], dict]:
    """The journal's trials by (cell, index), without the one field that differs run to run."""
    lines = [json.loads(line) for line in (out / "table1.journal.jsonl").read_text().splitlines()]
    trials = {}
    for rec in lines:
        if rec["kind"] == "trial":
            result = dict(rec["result"])
            result.pop("wall_time_s")
            trials[rec["cell"], rec["index"]] = {"seed": rec["seed"], **result}
    return trials


@pytest.fixture(scope="module")
def local_run(tmp_path_factory) -> Path:
    """The reference: the same trials on the local process pool."""
    out = tmp_path_factory.mktemp("local") / "table1"
    assert table1.main([*TABLE, "--workers", "2", "--out", str(out)]) == 0
    return out


def avsi(cluster: LoopbackRayCluster, tool: str, *args: str, timeout: float = 300.0) -> subprocess.CompletedProcess:
    return cluster.run([str(VENV_BIN / tool), *args], timeout=timeout)


def test_table1_on_ray_equals_the_local_pool_trial_for_trial(cluster, local_run, tmp_path):
    out = tmp_path / "ray"
    done = avsi(cluster, "avsi-eval", "table1", *TABLE, "--backend", "ray", "--address", cluster.address, "--out", str(out))
    assert done.returncode == 0, done.stderr[-3000:]
    ray_trials, local_trials = journal_trials(out), journal_trials(local_run)
    assert len(ray_trials) == TRIALS and ray_trials == local_trials
    config = json.loads((out / "table1.json").read_text())["config"]
    assert (config["backend"], config["address"]) == ("ray", cluster.address)
    rows = json.loads((out / "table1.json").read_text())["rows"]
    local_rows = json.loads((local_run / "table1.json").read_text())["rows"]
    assert [r["successes"] for r in rows] == [r["successes"] for r in local_rows]


def test_a_run_begun_on_the_local_pool_is_finished_on_the_cluster(cluster, local_run, tmp_path):
    out = tmp_path / "resumed"
    shutil.copytree(local_run, out)
    journal = out / "table1.journal.jsonl"
    lines = journal.read_text().splitlines(keepends=True)
    journal.write_text("".join(lines[: 1 + TRIALS // 2]))  # the head and half the trials
    for f in out.glob("table1.[!j]*"):
        f.unlink()
    done = avsi(cluster, "avsi-eval", "table1", *TABLE, "--backend", "ray", "--address", cluster.address, "--out", str(out))
    assert done.returncode == 0, done.stderr[-3000:]
    assert f"{TRIALS // 2} of {TRIALS} trials already finished" in done.stderr
    assert journal_trials(out) == journal_trials(local_run)


def test_data_generation_on_ray_writes_the_local_backends_bytes(cluster, tmp_path):
    local, ray = tmp_path / "local", tmp_path / "ray"
    assert avsi_data.main(["generate", "--n", "4", "--val", "0", "--workers", "1", "--out", str(local), "--no-progress"]) == 0
    done = avsi(cluster, "avsi-data", "generate", "--n", "4", "--val", "0", "--out", str(ray), "--no-progress",
                "--backend", "ray", "--address", cluster.address)  # fmt: skip
    assert done.returncode == 0, done.stderr[-3000:]
    files = sorted(p.relative_to(local) for p in local.rglob("*") if p.is_file())
    assert len(files) > 4 and files == sorted(p.relative_to(ray) for p in ray.rglob("*") if p.is_file())
    assert all((local / f).read_bytes() == (ray / f).read_bytes() for f in files)
    # Resuming on the cluster: only the missing sample is rendered again, with the same bytes.
    shutil.rmtree(ray / "train" / "000002")
    again = avsi(cluster, "avsi-data", "generate", "--n", "4", "--val", "0", "--out", str(ray), "--no-progress",
                 "--backend", "ray", "--address", cluster.address)  # fmt: skip
    assert again.returncode == 0 and "1 written now, 3 already there" in again.stdout
    assert all((local / f).read_bytes() == (ray / f).read_bytes() for f in files)


def test_a_tiny_sweep_on_ray_trains_every_seed_and_summarises_them(cluster, tmp_path):
    recipe = tiny_yaml(tmp_path / "tiny.yml", learning_starts=100, checkpoint_freq=100_000)
    out = tmp_path / "sweep"
    args = ["sweep", "--out", str(out), "--seeds", "1", "2", "--hyperparams", str(recipe), "--backend", "ray",
            "--address", cluster.address, "--env", "AVSI/DilationResidual-v0", "--n-envs", "1"]  # fmt: skip
    done = avsi(cluster, "avsi-train", *args)
    assert done.returncode == 0, done.stdout[-2000:] + done.stderr[-3000:]
    summary = json.loads((out / "sweep.json").read_text())
    assert [(r["name"], r["timesteps"]) for r in summary["runs"]] == [("tiny-seed1", 200), ("tiny-seed2", 200)]
    assert summary["recipes"]["tiny"]["seeds"] == [1, 2]
    assert 0.0 <= summary["recipes"]["tiny"]["final_success_mean"] <= 1.0
    assert (out / "sweep_curves.png").stat().st_size > 1000
    for run in ("tiny-seed1", "tiny-seed2"):
        for name in ("model.zip", "replay_buffer.pkl"):
            verify_signature(out / run / name)  # signed here: --resume takes the cluster's runs
        assert "trained 1" in (out / run / "train.log").read_text()  # the worker's log came back with the run
    again = avsi(cluster, "avsi-train", *args)
    assert again.returncode == 0 and "2 finished already, 0 to run" in again.stdout


def test_a_worker_node_killed_mid_run_loses_no_trial(cluster, local_run, tmp_path):
    out = tmp_path / "killed"
    run = cluster.popen([str(VENV_BIN / "avsi-eval"), "table1", *TABLE, "--backend", "ray", "--address", cluster.address,
                         "--out", str(out)], stdout=subprocess.PIPE, stderr=subprocess.PIPE)  # fmt: skip
    journal = out / "table1.journal.jsonl"
    deadline = time.monotonic() + 120.0
    while not (journal.is_file() and '"kind":"trial"' in journal.read_text()):
        assert run.poll() is None and time.monotonic() < deadline, "no trial finished"
        time.sleep(0.1)
    assert len(journal_trials(out)) < TRIALS  # killed while trials were still running on both nodes
    cluster.kill_worker(cluster.workers[0])
    _, stderr = run.communicate(timeout=240.0)
    assert run.returncode == 0, stderr.decode()[-3000:]
    assert journal_trials(out) == journal_trials(local_run)
    cluster.add_worker()  # the cluster as it was, for any test after this one
    cluster.wait_for_nodes(2)


def test_an_unreachable_head_is_an_error_that_says_what_to_start(cluster, tmp_path):
    start = time.monotonic()
    done = avsi(cluster, "avsi-eval", "table1", *TABLE, "--backend", "ray", "--address", "127.0.0.1:1", "--out",
                str(tmp_path / "x"), timeout=60.0)  # fmt: skip
    assert done.returncode == 2 and time.monotonic() - start < 30.0
    assert "cannot start or join the Ray cluster at 127.0.0.1:1" in done.stderr and "ray start --head" in done.stderr


def test_address_without_the_ray_backend_is_refused(tmp_path, capsys):
    with pytest.raises(SystemExit) as exit_:
        table1.main([*TABLE, "--address", "auto", "--out", str(tmp_path)])
    assert exit_.value.code == 2 and "--address is for --backend ray" in capsys.readouterr().err


def test_without_ray_installed_the_backend_says_how_to_install_it(tmp_path):
    hidden = tmp_path / "no_ray"
    (hidden / "ray").mkdir(parents=True)
    (hidden / "ray" / "__init__.py").write_text("raise ImportError('No module named ray')\n")
    done = subprocess.run([sys.executable, "-m", "train.data", "generate", "--n", "1", "--val", "0", "--out",
                           str(tmp_path / "d"), "--backend", "ray"], capture_output=True, text=True,
                          env={**os.environ, "PYTHONPATH": str(hidden)}, timeout=120)  # fmt: skip
    assert done.returncode == 2
    assert "--backend ray needs Ray, an optional extra: pip install -c constraints.txt -e '.[ray]'" in done.stderr
