"""How closely a cloned residual imitates its demonstration rule, step by step.

    MUJOCO_GL=egl python scripts/clone_vs_rule.py residual \\
        --rule slack_for_wide_screw --cell dilation_screw/0deg/14mm --trials 4

Runs the rule through the model's residual env (its metadata: alpha, forces, plan, path
offsets) on the first ``--trials`` trial seeds of ``--seed`` (default 7, not Table I's) of one
cell, with the cell's ablation and Table I's env (U-Net perception), and asks the model for its
action on each observation of the insertion stage (where a model trained on the insertion acts).
Counts action entries (a step's value on one residual dimension). Prints per trial the entries
the rule pushed, the entries where the model's output exceeds its deadband, the largest model
output where the rule is 0, and the steps where the two differ by more than 0.1 on some
dimension, with the first few such steps (the scripted PSM1 x command, PSM1's grip load, rule,
model). Ends with a JSON line: per deadband of ``--deadbands``, the trials in which the model
crosses it where the rule is 0 (in all and per residual dimension), and the entries where the rule
pushes and the model is over it.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("model", help="a model .zip or a shipped model's name (residual, residual_v2, ...)")
    parser.add_argument("--rule", required=True, help="a policies.demonstrations rule, e.g. slack_for_wide_shunts")
    parser.add_argument("--cell", default="dilation_screw/0deg/14mm")
    parser.add_argument("--trials", type=int, default=4)
    parser.add_argument("--seed", type=int, default=7)
    parser.add_argument("--show", type=int, default=5, help="disagreeing steps printed per trial")
    parser.add_argument("--deadbands", default="0.1,0.3,0.5", help="deadbands to count crossings for (comma-separated)")
    args = parser.parse_args()
    try:
        deadbands = [float(d) for d in args.deadbands.split(",")]
    except ValueError:
        parser.error(f"--deadbands must be comma-separated numbers, got {args.deadbands!r}")
    if not all(0.0 <= d < 1.0 for d in deadbands):
        parser.error(f"--deadbands must lie in [0, 1), got {args.deadbands!r}")

    from avsi_gym.envs.observation import OBS_DIM
    from avsi_gym.motion import ARM_ACTION_DIM
    from eval.trial import TABLE1_CELLS, make_env, trial_seed
    from policies.demonstrations import INSERTION_STAGE, make_demonstration
    from policies.loading import SHIPPED_MODELS, load_policy, read_metadata
    from policies.residual import FORCE_SCALE, ResidualWrapper, apply_deadband
    from policies.scripted import experiment_config

    cells = {c.key: c for c in TABLE1_CELLS}
    if args.cell not in cells:
        parser.error(f"--cell must be one of {', '.join(cells)}")
    cell = cells[args.cell]
    model_path = SHIPPED_MODELS.get(args.model, Path(args.model))
    meta = read_metadata(model_path)
    residual = meta.get("residual", meta)  # as policies.loading reads it
    load_index = OBS_DIM + 2 * ARM_ACTION_DIM
    crossed = dict.fromkeys(deadbands, 0)  # trials in which the model crosses each deadband where the rule is 0
    crossed_by_dim: dict[float, np.ndarray] = {}  # the same, per residual dimension
    kept = dict.fromkeys(deadbands, 0)  # entries where the rule pushes and the model is over each deadband
    pushed = 0
    for i in range(args.trials):
        base = make_env(cell)
        policy = load_policy(model_path, base)  # checks the model against its metadata; cached per file
        model, deadband = policy.model, policy.deadband
        env = ResidualWrapper(base, alpha=residual["alpha"], scripted_config=experiment_config(cell.experiment),
                              compact_action=True, accumulate=residual["accumulate"],
                              observe_forces=residual["observe_forces"],
                              observe_plan=residual.get("observe_plan", False),
                              observe_tool_offset=residual.get("observe_tool_offset", False))  # fmt: skip
        rule = make_demonstration(args.rule, env.residual_config())
        obs, _ = env.reset(seed=trial_seed(args.seed, cell, i))
        context, demos, clones = [], [], []
        while True:
            demo, _ = rule.predict(obs)
            clone, _ = model.predict(obs, deterministic=True)
            if obs[INSERTION_STAGE] > 0.5:
                context.append((obs[OBS_DIM], obs[load_index] * FORCE_SCALE))
                demos.append(demo)
                clones.append(clone)
            obs, _, terminated, truncated, _ = env.step(demo)
            if terminated or truncated:
                break
        env.close()
        context, demos, clones = np.array(context), np.array(demos), np.array(clones)
        quiet = demos == 0  # entries (step, action dimension) where the rule adds nothing
        stray = float(np.abs(clones[quiet]).max()) if quiet.any() else 0.0
        pushed += int((~quiet).sum())
        stray_by_dim = np.where(quiet, np.abs(clones), 0.0).max(axis=0)
        for d in deadbands:
            crossed[d] += int(stray >= d)
            crossed_by_dim[d] = crossed_by_dim.get(d, 0) + (stray_by_dim >= d).astype(int)
            kept[d] += int((np.abs(clones[~quiet]) >= d).sum())
        differ = np.flatnonzero(np.abs(demos - clones).max(axis=1) > 0.1)
        print(f"trial {i}: {len(demos)} insertion steps, rule pushed {int((~quiet).sum())} entries, model over the "
              f"deadband {int((apply_deadband(clones, deadband) != 0).sum())}, largest where the rule is 0 "
              f"{stray:.3f}, steps that differ by > 0.1: {len(differ)}")  # fmt: skip
        for k in differ[: args.show]:
            print(f"    step {k}: scripted PSM1 x {context[k, 0]:+.3f}, PSM1 load {context[k, 1]:.2f} N, "
                  f"rule {np.round(demos[k], 2).tolist()}, model {np.round(clones[k], 3).tolist()}")  # fmt: skip
    summary = {"model": str(args.model), "rule": args.rule, "cell": args.cell, "seed": args.seed, "trials": args.trials,
               "trials_crossing_deadband": {f"{d:g}": n for d, n in crossed.items()},
               "trials_crossing_deadband_by_dimension": {f"{d:g}": n.tolist() for d, n in crossed_by_dim.items()},
               "dimensions": residual["action_dims"],
               "rule_push_entries": pushed, "push_entries_over_deadband": {f"{d:g}": n for d, n in kept.items()}}  # fmt: skip
    print(json.dumps(summary))


if __name__ == "__main__":
    main()
