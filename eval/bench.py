"""Speed benchmarks of avsi-gym: ``avsi-bench sim`` and ``avsi-bench perception``.

``sim`` runs full scripted trials in this process, one after another, and measures
how fast the simulation runs: the real-time factor (simulated seconds of the trial
per wall-clock second of the episode loop), control and physics steps per second,
and the contact count sampled after every control step. ``env.reset`` (model
compilation and the settle) is timed separately as ``reset_wall_s`` and is not part
of the episode wall time. Trial seeds are those of ``avsi-eval table1 --seed S``.

The issue's requirement: on ``dilation_screw/0deg/14mm`` the median real-time
factor is at least 3 (aim: 10). ``sim`` uses oracle perception, so it measures
the physics alone.

``perception`` times the rim pipeline per frame on one CPU thread: segmentation
(the network, with its pre/post-processing), deprojection and RANSAC + least
squares, separately and end to end, on perception frames of held-out scenes
(rendering them is timed apart and not counted). Aim: <= 50 ms end to end.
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

from avsi_gym.cli import positive_int
from eval.table1 import cells_arg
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
    env = TimedReset(make_env(cell, perception="oracle"))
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


PERCEPTION_AIM_MS = 50.0


def run_perception(model: str, frames: int, seed: int) -> dict[str, Any]:
    import numpy as np
    import torch

    from avsi_gym.perception.pipeline import RimPerception
    from avsi_gym.perception.render import PAINTED_RIM_THICKNESS
    from avsi_gym.perception.segmenter import load_segmenter

    torch.set_num_threads(1)
    pipeline = RimPerception(load_segmenter(model), rim_thickness=PAINTED_RIM_THICKNESS)
    env = make_env(Cell("dilation_screw", 0.0, 14.0), perception="oracle")
    timings: dict[str, list[float]] = {"render": [], "segmentation": [], "deprojection": [], "ransac": [], "total": [],
                                       "tool_offset": [], "jaw_offset": []}  # fmt: skip
    found, errors = 0, {"tool_offset": [], "jaw_offset": []}
    try:
        for i in range(frames + 1):  # frame 0 warms up the renderer and the network
            env.reset(seed=seed + i)
            base = env.unwrapped
            start = time.perf_counter()
            frame = base.perception_frame()
            render_s = time.perf_counter() - start
            result = pipeline.run(frame, base.sim.holder_points(), np.random.default_rng(i))
            measured = {}
            for key, measure, arm in (("tool_offset", base.measure_tool_offset, "psm2"),
                                      ("jaw_offset", base.measure_jaw_offset, "psm1")):  # fmt: skip
                start = time.perf_counter()
                estimate = measure(np.random.default_rng(i))
                measured[key] = (time.perf_counter() - start, estimate.offset - base.sim.arms[arm].calibration_offset)
            if i == 0:
                continue
            for key, (seconds, error) in measured.items():
                timings[key].append(seconds)
                errors[key].append(float(np.abs(error).max()))
            found += result.estimate.found
            timings["render"].append(render_s)
            for key in ("segmentation", "deprojection", "ransac", "total"):
                timings[key].append(result.timings_s[key])
        height, width = frame.shape
    finally:
        env.close()
    return {
        "benchmark": "perception",
        "model": model,
        "frames": frames,
        "resolution": f"{width}x{height}",
        "threads": torch.get_num_threads(),
        "median_ms": {k: 1e3 * statistics.median(v) for k, v in timings.items()},
        "p90_ms": {k: 1e3 * float(np.percentile(v, 90)) for k, v in timings.items()},
        "aim_total_ms": PERCEPTION_AIM_MS,
        "meets_aim": 1e3 * statistics.median(timings["total"]) <= PERCEPTION_AIM_MS,
        "rim_found": found,
        "tool_offset_max_error_mm": 1e3 * max(errors["tool_offset"]),
        "jaw_offset_max_error_mm": 1e3 * max(errors["jaw_offset"]),
        "note": "render is the simulator's capture, not part of the pipeline's total; tool_offset and jaw_offset are "
                "AVSIEnv.measure_tool_offset and measure_jaw_offset (PSM2's and PSM1's calibration errors, "
                "render-and-compare), not part of it either",
        "machine": machine_info(),
    }


def format_perception(report: dict[str, Any]) -> str:
    rows = [f"rim pipeline, {report['resolution']}, {report['threads']} thread, {report['frames']} frames, model {report['model']}"]
    for key, ms in report["median_ms"].items():
        rows.append(f"  {key:<13} median {ms:7.1f} ms   p90 {report['p90_ms'][key]:7.1f} ms")
    verdict = "met" if report["meets_aim"] else "NOT met"
    rows.append(f"aim: total <= {report['aim_total_ms']:g} ms: {verdict}; rim found in {report['rim_found']}/{report['frames']}")
    rows.append(f"tool offset (PSM2's calibration error, once per episode; not in the total): "
                f"largest error {report['tool_offset_max_error_mm']:.3f} mm over the {report['frames']} frames")
    rows.append(f"jaw offset (PSM1's, once per episode; not in the total): "
                f"largest error {report['jaw_offset_max_error_mm']:.3f} mm")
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
    per = sub.add_parser("perception", help="per-frame latency of the rim pipeline, one thread",
                         description="Time segmentation, deprojection and RANSAC per frame on one CPU thread.")
    per.add_argument("--json", action="store_true", help="print one JSON object instead of a table")
    per.add_argument("--frames", type=positive_int, default=20, help="frames to time (default: 20)")
    per.add_argument("--model", default="unet", help="unet, unet-gray or a model file (default: unet)")
    per.add_argument("--seed", type=int, default=0, help="seed of the first scene (default: 0)")
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.command == "sim":
        by_key = {c.key: c for c in TABLE1_CELLS}
        cells = args.cells or [by_key[k] for k in DEFAULT_CELLS]
        report = run_sim(cells, args.trials, args.seed)
        print(json.dumps(report, indent=2) if args.json else format_table(report))
    elif args.command == "perception":
        report = run_perception(args.model, args.frames, args.seed)
        print(json.dumps(report, indent=2) if args.json else format_perception(report))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
