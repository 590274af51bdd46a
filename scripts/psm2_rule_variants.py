"""Variants of the PSM2 rule (``policies.demonstrations.SlackBackOffAndSeat``) on a Table I cell.

    MUJOCO_GL=egl python scripts/psm2_rule_variants.py --variant back3_seat2 \\
        --cell dilation_screw/0deg/14mm --trials 100 --seed 7 >> variants.jsonl

Runs the first ``--trials`` trial seeds of ``--seed`` (as ``avsi-eval table1 --seed``; the
choices in the README used seed 7, which Table I never uses) of one cell with the U-Net
perception, on ``--workers`` processes (a progress bar on stderr), and prints one JSON line:
successes, D and S, the failed trials with PSM2's calibration error (``p_actual - p_believed``,
world frame, mm: what neither the controller nor a residual sees), the mean of that error over
the trials that succeeded, and in how many trials PSM2 was backed off or seated. Every variant
keeps the slack on PSM1 of ``slack_for_wide_screw``:

| variant | PSM2 back-off (world -x, while PSM1's load > 4.5 N; at any vessel angle unless said) | PSM2 seat (world -z, while it screws; likewise) |
|---|---|---|
| ``slack`` | none | none (the rule ``slack_for_wide_screw``) |
| ``back3`` | up to 3 mm | none |
| ``seat2`` | none | 2 mm |
| ``back2_seat2`` | up to 2 mm | 2 mm |
| ``back3_seat2`` | up to 3 mm | 2 mm |
| ``back3_seat3`` | up to 3 mm | 3 mm |
| ``back3_seat2_upright`` | up to 3 mm | 2 mm; both only where the fitted rim normal is within 7.5 deg of world +z (the rule's defaults) |

``scripted`` runs the controller alone on the same seeds.
"""

from __future__ import annotations

import json
import math
import os

import numpy as np
from dev_trials import parse_variant_args, run_variant_trials

ANY_TILT = math.pi / 2
VARIANTS: dict[str, dict[str, float]] = {
    "slack": {"max_back_off": 0.0, "extra_depth": 0.0},
    "back3": {"max_back_off": 3e-3, "extra_depth": 0.0, "max_tilt": ANY_TILT},
    "seat2": {"max_back_off": 0.0, "extra_depth": 2e-3, "max_tilt": ANY_TILT},
    "back2_seat2": {"max_back_off": 2e-3, "extra_depth": 2e-3, "max_tilt": ANY_TILT},
    "back3_seat2": {"max_back_off": 3e-3, "extra_depth": 2e-3, "max_tilt": ANY_TILT},
    "back3_seat3": {"max_back_off": 3e-3, "extra_depth": 3e-3, "max_tilt": ANY_TILT},
    "back3_seat2_upright": {"max_back_off": 3e-3, "extra_depth": 2e-3},
}
"""The variants of the module docstring's table -> ``SlackBackOffAndSeat`` settings."""


def run_one(variant: str, cell_key: str, seed: int) -> dict:
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    from eval.trial import Cell, make_env, run_episode
    from policies.demonstrations import SlackBackOffAndSeat
    from policies.loading import ResidualModelPolicy
    from policies.scripted import ScriptedPolicy, experiment_config

    experiment, angle, od = cell_key.split("/")
    cell = Cell(experiment, float(angle.removesuffix("deg")), float(od.removesuffix("mm")))
    env = make_env(cell, "unet")
    config = experiment_config(experiment)
    if variant == "scripted":
        policy = ScriptedPolicy.for_env(env, config)
    else:
        meta = SlackBackOffAndSeat.MEASURED_ON
        rule = SlackBackOffAndSeat.from_residual_config(meta, **VARIANTS[variant])
        policy = ResidualModelPolicy(rule, env, {"residual": meta}, config, source=variant)
    try:
        info, _ = run_episode(env, policy, seed)
        psm2_error_mm = env.unwrapped.sim.arms["psm2"].calibration_offset * 1e3
        offset = policy.path.flat()[0] * 1e3 if variant != "scripted" else np.zeros(6)
    finally:
        env.close()
    return {"ok": bool(info["is_success"]), "mode": info["failure_mode"], "psm2_error_mm": psm2_error_mm.round(2).tolist(),
            "backed_off": bool(offset[3] < -0.1), "seated": bool(offset[5] < -0.1)}  # fmt: skip


def main() -> None:
    args, seeds = parse_variant_args(__doc__.split("\n")[0], VARIANTS)
    results, wall = run_variant_trials(run_one, args, seeds)
    succeeded = [r["psm2_error_mm"] for r in results if r["ok"]]
    print(json.dumps({
        "variant": args.variant, "cell": args.cell, "seed": args.seed, "trials": args.trials,
        "successes": sum(r["ok"] for r in results), "D": sum(r["mode"] == "D" for r in results),
        "S": sum(r["mode"] == "S" for r in results),
        "failed_trials": [[i, r["mode"], r["psm2_error_mm"]] for i, r in enumerate(results) if not r["ok"]],
        "mean_psm2_error_mm_of_successes": np.mean(succeeded, axis=0).round(2).tolist() if succeeded else None,
        "trials_backed_off": sum(r["backed_off"] for r in results), "trials_seated": sum(r["seated"] for r in results),
        "wall_s": round(wall),
    }))  # fmt: skip


if __name__ == "__main__":
    main()
