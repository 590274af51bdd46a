"""Speed benchmarks of avsi-gym: ``avsi-bench sim``.

``sim`` runs full scripted trials in this process, one after another, and measures
how fast the simulation runs: the real-time factor (simulated seconds of the trial
per wall-clock second of the episode loop), control and physics steps per second,
and the contact count sampled after every control step. ``env.reset`` (model
compilation and the settle) is timed separately as ``reset_wall_s`` and is not part
of the episode wall time. Trial seeds are those of ``avsi-eval table1 --seed S``.

The issue's requirement: on ``dilation_screw/0deg/14mm`` the median real-time
factor is at least 3 (aim: 10).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import time
from collections.abc import Sequence
from typing import Any

import gymnasium as gym

from eval.table1 import cells_arg, positive_int
from eval.trial import TABLE1_CELLS, Cell, make_env, make_policy, run_episode, trial_seed

REQUIRED = {"cell": "dilation_screw/0deg/14mm", "real_time_factor_min": 3.0, "aim": 10.0}
DEFAULT_CELLS = ("dilation_screw/0deg/14mm", "dilation_screw/0deg/8mm", "no_dilation/0deg/14mm")


class TimedReset(gym.Wrapper):
    """Records the wall time of the last ``reset`` so the episode loop can be timed without it."""

    reset_wall_s: float = 0.0

    def reset(self, **kwargs):
        start = time.perf_counter()
        out = self.env.reset(**kwargs)
        self.reset_wall_s = time.perf_counter() - start
        return out


def bench_trial(cell: Cell, seed: int, policy: str = "scripted") -> dict[str, Any]:
    """One full trial of ``cell``; its timings and contact statistics."""
    env = TimedReset(make_env(cell))
    contacts: list[int] = []
    try:
        agent = make_policy(policy, env, cell.experiment)
        start = time.perf_counter()
        info, steps = run_episode(env, agent, seed, on_step=lambda e: contacts.append(e.unwrapped.sim.contact_count()))
        total = time.perf_counter() - start
        sim = env.unwrapped.sim
        timestep = float(sim.model.opt.timestep)
        frame_skip = int(env.unwrapped.frame_skip)
    finally:
        env.close()
    wall = max(total - env.reset_wall_s, 1e-9)
    sim_s = float(info["trial_time_s"])
    return {
        "seed": seed,
        "is_success": bool(info["is_success"]),
        "failure_mode": info["failure_mode"],
        "sim_s": sim_s,
        "wall_s": wall,
        "reset_wall_s": env.reset_wall_s,
        "control_steps": steps,
        # The final step also retracts and settles, so count physics steps from the sim clock.
        "physics_steps": int(round(sim_s / timestep)),
        "frame_skip": frame_skip,
        "control_steps_per_s": steps / wall,
        "physics_steps_per_s": sim_s / timestep / wall,
        "real_time_factor": sim_s / wall,
        "contacts_mean": statistics.fmean(contacts) if contacts else 0.0,
        "contacts_max": max(contacts, default=0),
    }


def summarize_cell(trials: list[dict[str, Any]]) -> dict[str, Any]:
    med = lambda key: statistics.median(t[key] for t in trials)  # noqa: E731
    return {
        "median_real_time_factor": med("real_time_factor"),
        "median_control_steps_per_s": med("control_steps_per_s"),
        "median_physics_steps_per_s": med("physics_steps_per_s"),
        "median_sim_s": med("sim_s"),
        "median_wall_s": med("wall_s"),
        "median_reset_wall_s": med("reset_wall_s"),
        "contacts_mean": statistics.fmean(t["contacts_mean"] for t in trials),
        "contacts_max": max(t["contacts_max"] for t in trials),
        "trials": len(trials),
        "successes": sum(t["is_success"] for t in trials),
        "per_trial": trials,
    }


def machine_info() -> dict[str, Any]:
    import mujoco

    return {
        "cpu_count": os.cpu_count(),
        "platform": platform.platform(),
        "processor": platform.processor() or platform.machine(),
        "python": platform.python_version(),
        "mujoco": mujoco.__version__,
    }


def run_sim(cells: Sequence[Cell], trials: int, seed: int) -> dict[str, Any]:
    results = {c.key: summarize_cell([bench_trial(c, trial_seed(seed, c, i)) for i in range(trials)]) for c in cells}
    required = results.get(REQUIRED["cell"])
    return {
        "benchmark": "sim",
        "seed": seed,
        "trials_per_cell": trials,
        "required": dict(REQUIRED),
        "meets_required": None if required is None
        else required["median_real_time_factor"] >= REQUIRED["real_time_factor_min"],
        "median_real_time_factor": {k: v["median_real_time_factor"] for k, v in results.items()},
        "cells": results,
        "machine": machine_info(),
    }


def format_table(report: dict[str, Any]) -> str:
    head = f"{'cell':<26} {'RTF':>6} {'ctrl/s':>7} {'phys/s':>8} {'cont.mean':>9} {'cont.max':>8} {'success':>8}"
    rows = [head, "-" * len(head)]
    for key, c in report["cells"].items():
        rows.append(f"{key:<26} {c['median_real_time_factor']:>6.2f} {c['median_control_steps_per_s']:>7.1f} "
                    f"{c['median_physics_steps_per_s']:>8.0f} {c['contacts_mean']:>9.1f} {c['contacts_max']:>8d} "
                    f"{c['successes']:>4}/{c['trials']:<3}")
    req, ok = report["required"], report["meets_required"]
    verdict = "not run" if ok is None else ("met" if ok else "NOT met")
    m = report["machine"]
    rows += ["", f"RTF = median real-time factor (sim s / wall s); required on {req['cell']}: "
             f">= {req['real_time_factor_min']:g} (aim {req['aim']:g}): {verdict}",
             f"machine: {m['cpu_count']} CPUs, {m['platform']}, mujoco {m['mujoco']}, python {m['python']}"]
    return "\n".join(rows)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="avsi-bench", description="Speed benchmarks of avsi-gym.")
    sub = parser.add_subparsers(dest="command", required=True, metavar="command")
    sim = sub.add_parser("sim", help="real-time factor of full scripted trials, single process",
                         description="Run full scripted trials in this process and report how fast the sim runs.")
    sim.add_argument("--json", action="store_true", help="print one JSON object instead of a table")
    sim.add_argument("--trials", type=positive_int, default=3, help="trials per cell (default: 3)")
    sim.add_argument("--cells", type=cells_arg, default=None,
                     help=f"comma-separated cell keys or prefixes (default: {','.join(DEFAULT_CELLS)})")
    sim.add_argument("--seed", type=int, default=0, help="base seed, as 'avsi-eval table1 --seed' (default: 0)")
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.command == "sim":
        by_key = {c.key: c for c in TABLE1_CELLS}
        cells = args.cells or [by_key[k] for k in DEFAULT_CELLS]
        report = run_sim(cells, args.trials, args.seed)
        print(json.dumps(report, indent=2) if args.json else format_table(report))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
