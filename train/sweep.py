"""``avsi-train sweep``: several seeds (and recipes) of ``avsi-train residual``, here or on a Ray cluster.

    avsi-train sweep --out runs/sweep-sac --seeds 0 1 2 [--hyperparams A.yml --hyperparams B.yml]
                     [--backend ray [--address HOST:PORT]] [--workers N] [avsi-train residual options...]

Every (recipe, seed) is one ``avsi-train residual`` run with its usual run folder,
``<out>/<recipe>-seed<S>/`` (model, held-out evaluations, learning curve, TensorBoard logs).
Options that ``avsi-train residual`` takes (``--env``, ``--algo``, ``--timesteps``,
``--n-envs``, ``--eval-freq``, ``--eval-episodes``, ``--checkpoint-freq``) are passed to every
run. When the runs have ended, ``<out>/sweep.json`` holds each run's final and best held-out
success beside the scripted baseline's on the same held-out seeds, and per recipe the mean
over seeds with a 95% t-interval; ``<out>/sweep_curves.png`` draws the recipes' learning
curves together (the mean over seeds, the band between the lowest and highest seed).

The same command run again resumes: finished runs are kept, unfinished ones go on from
their last checkpoint (``--resume``), missing ones start.

``--backend local`` (the default) runs ``--workers`` runs at a time (default 1: a run's envs
take the cores) as subprocesses. ``--backend ray`` makes each run a Ray task that asks for
as many CPUs as the run has envs; the task trains in a temporary folder on its worker, then
returns the folder, which is written here: the cluster needs no shared file system. A run
lost with its worker or node is started again (from the checkpoint it was shipped with).
The files that ``--resume`` loads (model and replay buffer, pickles) are signed by whoever
wrote them (``avsi_gym.safe_load``): a worker signs what this machine shipped it after this
machine has checked it, and this machine signs what a worker returns, trusting the cluster
(its members hold its Ray token).
"""

from __future__ import annotations

import argparse
import io
import json
import math
import shutil
import statistics
import subprocess
import sys
import tarfile
import tempfile
from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor, as_completed
from contextlib import closing
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from avsi_gym.cli import positive_int
from avsi_gym.distributed import RayUnavailable, add_backend_arguments, check_backend_arguments, ray_session, run_tasks
from train import residual

SWEEP_JSON = "sweep.json"
CURVES_PNG = "sweep_curves.png"
PER_RUN_OPTIONS = ("--out", "--resume", "--seed", "--hyperparams", "--no-progress")
"""Options the sweep sets for each run itself."""
T_975 = (12.706, 4.303, 3.182, 2.776, 2.571, 2.447, 2.365, 2.306, 2.262, 2.228)
"""Student's t 97.5% quantiles for 1-10 degrees of freedom (beyond: 1.96 + 2.4/df, within 0.03)."""


@dataclass(frozen=True)
class RunSpec:
    """One run of the sweep: its recipe (a YAML file, or None for the algorithm's default) and seed."""

    recipe: Path | None
    seed: int
    algo: str

    @property
    def recipe_name(self) -> str:
        return self.recipe.stem if self.recipe else self.algo

    @property
    def name(self) -> str:
        return f"{self.recipe_name}-seed{self.seed}"

    def argv(self, passed: Sequence[str]) -> list[str]:
        """``avsi-train residual`` arguments without ``--out``/``--resume``."""
        recipe = ["--hyperparams", str(self.recipe)] if self.recipe else []
        return [*passed, *recipe, "--seed", str(self.seed), "--no-progress"]


# --------------------------------------------------------------------------- run folders


def run_state(folder: Path, timesteps: int | None = None) -> str:
    """``finished`` (evaluated at its last step, or at ``timesteps`` when given: a longer budget
    makes a finished run unfinished), ``unfinished`` (resumable) or ``new``."""
    run = residual.Run(folder)
    if not (run.config.is_file() and run.model.is_file()):
        return "new"
    try:
        target = timesteps or json.loads(run.config.read_text())["timesteps"]
        evaluations = json.loads(run.evaluations.read_text())["evaluations"]
    except (OSError, ValueError, KeyError):
        return "unfinished"
    return "finished" if evaluations and evaluations[-1]["timesteps"] >= target else "unfinished"


def train_in(folder: Path, argv: Sequence[str], log: Path) -> None:
    """``avsi-train residual`` into ``folder`` (resumed when it holds a run), as a subprocess;
    its output goes to ``log``. Raises RuntimeError, with the log's end, when it fails."""
    where = ["--out", str(folder)] if run_state(folder) == "new" else ["--resume", str(folder)]
    folder.parent.mkdir(parents=True, exist_ok=True)
    with open(log, "ab") as out:
        rc = subprocess.run([sys.executable, "-m", "train.residual", *argv, *where], stdout=out, stderr=subprocess.STDOUT).returncode
    if rc != 0:
        tail = log.read_text(errors="replace")[-2000:]
        raise RuntimeError(f"avsi-train residual {' '.join([*argv, *where])} exited {rc}; the end of {log}:\n{tail}")


def pack(folder: Path) -> bytes:
    """A run folder as a gzipped tar (``checkpoints/``' intermediate models included)."""
    buf = io.BytesIO()
    with tarfile.open(fileobj=buf, mode="w:gz") as tar:
        tar.add(folder, arcname=".")
    return buf.getvalue()


def unpack(data: bytes, folder: Path) -> None:
    """Replace ``folder`` by the packed run: unpacked beside it, then renamed into place, then
    its resumable files signed with this machine's key."""
    from avsi_gym.safe_load import sign_file

    tmp = folder.with_name(folder.name + ".incoming")
    shutil.rmtree(tmp, ignore_errors=True)
    with tarfile.open(fileobj=io.BytesIO(data), mode="r:gz") as tar:
        tar.extractall(tmp, filter="data")  # "data": no absolute paths, links out or devices
    run = residual.Run(tmp)
    for path in (run.model, run.replay_buffer):  # what --resume verifies (residual.check_resumable)
        if path.is_file():
            sign_file(path)
    old = folder.with_name(folder.name + ".replaced")
    if folder.exists():
        folder.rename(old)
    tmp.rename(folder)
    shutil.rmtree(old, ignore_errors=True)


def train_remote(argv: list[str], shipped: bytes | None) -> bytes:
    """A Ray task: train one run in a temporary folder (from ``shipped``, a packed unfinished
    run, when given) and return the packed folder."""
    with tempfile.TemporaryDirectory(prefix="avsi-sweep-") as tmp:
        folder = Path(tmp) / "run"
        if shipped is not None:
            unpack(shipped, folder)
        train_in(folder, argv, Path(tmp) / "train.log")
        shutil.copy(Path(tmp) / "train.log", folder / "train.log")
        return pack(folder)


# --------------------------------------------------------------------------- summary


def t_interval(values: Sequence[float]) -> tuple[float, float] | None:
    """95% t-interval of the mean of ``values`` (None for fewer than two)."""
    if len(values) < 2:
        return None
    df = len(values) - 1
    t = T_975[df - 1] if df <= len(T_975) else 1.96 + 2.4 / df
    half = t * statistics.stdev(values) / math.sqrt(len(values))
    mean = statistics.fmean(values)
    return mean - half, mean + half


def run_summary(spec: RunSpec, folder: Path) -> dict[str, Any]:
    history = json.loads(residual.Run(folder).evaluations.read_text())
    final = history["evaluations"][-1]
    return {"name": spec.name, "recipe": spec.recipe_name, "seed": spec.seed, "folder": str(folder),
            "timesteps": final["timesteps"], "final_success_rate": final["residual"]["success_rate"],
            "best_success_rate": history["best"]["success_rate"], "best_timesteps": history["best"]["timesteps"],
            "baseline_success_rate": history["baseline"]["success_rate"], "held_out_episodes": len(history["seeds"]),
            "curve": [[e["timesteps"], e["residual"]["success_rate"]] for e in history["evaluations"]]}  # fmt: skip


def summarize(runs: list[dict[str, Any]]) -> dict[str, Any]:
    recipes: dict[str, dict[str, Any]] = {}
    for name in dict.fromkeys(r["recipe"] for r in runs):
        mine = [r for r in runs if r["recipe"] == name]
        finals = [r["final_success_rate"] for r in mine]
        recipes[name] = {"seeds": [r["seed"] for r in mine], "final_success_mean": statistics.fmean(finals),
                         "final_success_ci95": t_interval(finals),
                         "baseline_success_rate": mine[0]["baseline_success_rate"]}  # fmt: skip
    return {"runs": runs, "recipes": recipes}


def plot_curves(summary: dict[str, Any], path: Path) -> None:
    """Each recipe's held-out success over steps: the mean over seeds, the min-max band; the baseline."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.5, 4.0))
    for i, (name, recipe) in enumerate(summary["recipes"].items()):
        curves = [r["curve"] for r in summary["runs"] if r["recipe"] == name]
        steps = sorted(set.intersection(*(set(s for s, _ in c) for c in curves)))  # points every seed has
        values = [[dict(c)[s] * 100 for c in curves] for s in steps]
        color = f"C{i}"
        ax.plot(steps, [statistics.fmean(v) for v in values], "o-", color=color, label=f"{name} ({len(curves)} seeds)")
        ax.fill_between(steps, [min(v) for v in values], [max(v) for v in values], color=color, alpha=0.2)
        ax.axhline(100 * recipe["baseline_success_rate"], color=color, linestyle="--", linewidth=0.8)
    ax.set_xlabel("environment steps")
    ax.set_ylabel("held-out success (%)")
    ax.set_ylim(-5, 105)
    ax.grid(alpha=0.3)
    ax.legend(loc="lower right", fontsize=8)
    ax.set_title("sweep: mean over seeds, min-max band; dashed: scripted baseline")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


# --------------------------------------------------------------------------- running


def _run_local(specs: list[RunSpec], out: Path, passed: list[str], workers: int) -> None:
    def one(spec: RunSpec) -> None:
        print(f"{spec.name}: training (its output: {out / spec.name}.log)", flush=True)
        train_in(out / spec.name, spec.argv(passed), out / f"{spec.name}.log")
        print(f"{spec.name}: finished ({out / spec.name})", flush=True)

    with ThreadPoolExecutor(workers) as pool:  # threads: each run is a subprocess
        for fut in as_completed([pool.submit(one, s) for s in specs]):
            fut.result()


def _run_ray(ray, specs: list[RunSpec], out: Path, passed: list[str], workers: int | None, cpus: int) -> None:
    shipped = []
    for spec in specs:
        folder = out / spec.name
        if run_state(folder) != "new":  # checked here before it is shipped, as --resume would
            config = json.loads(residual.Run(folder).config.read_text())
            residual.check_resumable(residual.Run(folder), config["algo"])
            shipped.append(pack(folder))
        else:
            shipped.append(None)
    stream = run_tasks(ray, train_remote, [(s.argv(passed), p) for s, p in zip(specs, shipped)], num_cpus=cpus,
                       in_flight=workers, on_error=lambda k, exc: _noted(exc, specs[k]))  # fmt: skip
    print(f"{len(specs)} runs sent to the cluster, {cpus} CPU(s) each; each comes back with its output in train.log", flush=True)
    with closing(stream):
        for k, packed in stream:
            unpack(packed, out / specs[k].name)
            print(f"{specs[k].name}: finished on the cluster ({out / specs[k].name})", flush=True)


def _noted(exc: BaseException, spec: RunSpec) -> BaseException:
    exc.add_note(f"in the sweep's run {spec.name}")
    return exc


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="avsi-train sweep", description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter,
                                epilog="Any other option is passed to every avsi-train residual run.",
                                allow_abbrev=False)  # --seed must reach the runs' check, not abbreviate --seeds  # fmt: skip
    p.add_argument("--out", type=Path, required=True, help="sweep folder: one run folder per recipe and seed")
    p.add_argument("--seeds", type=int, nargs="+", required=True, help="training seeds, e.g. 0 1 2")
    p.add_argument("--hyperparams", type=Path, action="append", default=None, metavar="YAML",
                   help="a recipe; repeat for several (default: the algorithm's train/hyperparams/<algo>.yml)")  # fmt: skip
    p.add_argument("--workers", type=positive_int, default=None,
                   help="runs at a time (local default 1; ray default: as many as the cluster takes)")  # fmt: skip
    add_backend_arguments(p, "training run")
    return p


def check_passed(passed: list[str]) -> argparse.Namespace:
    """Parse the options meant for the runs with ``avsi-train residual``'s own parser (so a typo
    fails here, before any run starts); refuse those the sweep sets per run."""
    for option in passed:
        if option.split("=", 1)[0] in PER_RUN_OPTIONS:
            raise ValueError(f"{option} is set by the sweep for each run; give --out, --seeds and --hyperparams to the sweep")
    parser = residual.build_parser()
    parser.prog = "avsi-train sweep (options passed to avsi-train residual)"
    return parser.parse_args(passed)


def run_cpus(run_args: argparse.Namespace, recipes: list[Path | None]) -> int:
    """CPUs a run's task asks for: its envs (each a process) or, with one env, one."""
    if run_args.n_envs is not None:
        return max(1, run_args.n_envs)
    return max(residual.load_hyperparams(run_args.algo, run_args.env, r).n_envs for r in recipes)


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args, passed = parser.parse_known_args(list(sys.argv[1:] if argv is None else argv))
    check_backend_arguments(parser, args)
    try:
        run_args = check_passed(passed)
        recipes = args.hyperparams or [None]
        cpus = run_cpus(run_args, recipes)
    except (ValueError, OSError) as exc:
        parser.error(str(exc))
    specs = [RunSpec(r, s, run_args.algo) for r in recipes for s in dict.fromkeys(args.seeds)]
    if len({s.name for s in specs}) < len(specs):
        parser.error("two recipes share a file name; their runs' folders would clash")
    args.out.mkdir(parents=True, exist_ok=True)
    todo = [s for s in specs if run_state(args.out / s.name, run_args.timesteps) != "finished"]
    print(f"avsi-train sweep: {len(specs)} runs, {len(specs) - len(todo)} finished already, {len(todo)} to run", flush=True)
    try:
        if args.backend == "ray" and todo:
            with ray_session(args.address, num_cpus=args.workers and args.workers * cpus) as ray:
                _run_ray(ray, todo, args.out, passed, args.workers, cpus)
        elif todo:
            _run_local(todo, args.out, passed, args.workers or 1)
    except RayUnavailable as exc:
        print(f"avsi-train sweep: error: {exc}", file=sys.stderr)
        return 2
    except (RuntimeError, SystemExit) as exc:
        print(f"avsi-train sweep: error: {exc}\nthe runs that finished are kept; rerun the same command to go on",
              file=sys.stderr)  # fmt: skip
        return 1
    except KeyboardInterrupt:
        print("\ninterrupted: rerun the same command to go on (unfinished local runs resume from their last save)", file=sys.stderr)
        return 130
    summary = summarize([run_summary(s, args.out / s.name) for s in specs])
    residual.write_json(args.out / SWEEP_JSON, summary)
    plot_curves(summary, args.out / CURVES_PNG)
    for name, r in summary["recipes"].items():
        ci = r["final_success_ci95"]
        band = f", 95% CI {100 * ci[0]:.0f}-{100 * ci[1]:.0f}%" if ci else ""
        print(f"{name}: final held-out success {100 * r['final_success_mean']:.0f}% over seeds {r['seeds']}{band} "
              f"(scripted baseline {100 * r['baseline_success_rate']:.0f}%)")  # fmt: skip
    print(f"wrote {args.out / SWEEP_JSON}, {args.out / CURVES_PNG}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
