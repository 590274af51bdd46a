"""How closely a cloned residual imitates its demonstration rule, step by step.

    MUJOCO_GL=egl python scripts/clone_vs_rule.py policies/weights/residual_wide_sac.zip \\
        --rule slack_for_wide_shunts --cell dilation_screw/0deg/14mm --trials 4

Runs the rule through the model's residual env (its metadata: alpha, forces, path offsets) on
the first ``--trials`` trial seeds of ``--seed`` (default 7, not Table I's) of one cell, with the
U-Net perception, and asks the model for its action on each observation of the insertion stage
(where a model trained on the insertion acts). Prints per trial the steps the rule pushed, the
steps the model's output exceeds the deadband, and those where the two differ by more than 0.1,
with the first few such steps (the scripted PSM1 x command, PSM1's grip load, rule, model).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("model", type=Path)
    parser.add_argument("--rule", required=True, help="a policies.demonstrations rule, e.g. slack_for_wide_shunts")
    parser.add_argument("--cell", default="dilation_screw/0deg/14mm")
    parser.add_argument("--trials", type=int, default=4)
    parser.add_argument("--seed", type=int, default=7)
    parser.add_argument("--show", type=int, default=5, help="disagreeing steps printed per trial")
    args = parser.parse_args()

    import gymnasium as gym

    from avsi_gym.envs.observation import OBS_DIM
    from avsi_gym.motion import ARM_ACTION_DIM
    from eval.trial import TABLE1_CELLS, trial_seed
    from policies.demonstrations import INSERTION_STAGE, make_demonstration
    from policies.loading import load_policy, read_metadata
    from policies.residual import FORCE_SCALE, ResidualWrapper, apply_deadband

    cells = {c.key: c for c in TABLE1_CELLS}
    if args.cell not in cells:
        parser.error(f"--cell must be one of {', '.join(cells)}")
    cell = cells[args.cell]
    meta = read_metadata(args.model)
    residual = meta.get("residual", meta)  # as policies.loading reads it
    load_index = OBS_DIM + 2 * ARM_ACTION_DIM
    for i in range(args.trials):
        base = gym.make("AVSI/ShuntInsertion-v0", shunt_od_mm=cell.shunt_od_mm, vessel_angle_deg=cell.vessel_angle_deg)
        policy = load_policy(args.model, base)  # checks the model against its metadata; cached per file
        model, deadband = policy.model, policy.deadband
        env = ResidualWrapper(base, alpha=residual["alpha"], compact_action=True, accumulate=residual["accumulate"],
                              observe_forces=residual["observe_forces"])  # fmt: skip
        rule = make_demonstration(args.rule, env.residual_config())
        obs, _ = env.reset(seed=trial_seed(args.seed, cell, i))
        rows = []
        while True:
            demo, _ = rule.predict(obs)
            clone, _ = model.predict(obs, deterministic=True)
            if obs[INSERTION_STAGE] > 0.5:
                rows.append((obs[OBS_DIM], obs[load_index] * FORCE_SCALE, demo[0], clone[0]))
            obs, _, terminated, truncated, _ = env.step(demo)
            if terminated or truncated:
                break
        env.close()
        rows = np.array(rows)
        differ = np.flatnonzero(np.abs(rows[:, 2] - rows[:, 3]) > 0.1)
        print(f"trial {i}: {len(rows)} insertion steps, rule pushed {int((rows[:, 2] != 0).sum())}, model over the "
              f"deadband {int((apply_deadband(rows[:, 3], deadband) != 0).sum())}, differ by > 0.1: {len(differ)}")  # fmt: skip
        for k in differ[: args.show]:
            print(f"    step {k}: scripted PSM1 x {rows[k, 0]:+.3f}, load {rows[k, 1]:.2f} N, rule {rows[k, 2]:+.2f}, model {rows[k, 3]:+.3f}")


if __name__ == "__main__":
    main()
