"""Variants of the slack rule (``policies.demonstrations``) on a Table I cell, for choosing one.

    MUJOCO_GL=egl python scripts/slack_rule_variants.py --variant from_load42 \\
        --cell dilation_screw/0deg/14mm --trials 100 --seed 7 >> variants.jsonl

Runs the first ``--trials`` trial seeds of ``--seed`` (as ``avsi-eval table1 --seed``; the
README's choices used seed 7, which Table I never uses) of one cell with the U-Net perception,
on ``--workers`` processes (default 2; a progress bar on stderr), and prints one JSON line:
successes, D and S, the failed trials, the largest PSM1 grip load seen while the scripted
controller eases PSM1 (the rule's window), and in how many trials a load-gated variant pushed. Each variant is
:class:`policies.demonstrations.SlackWhileStraightening` (a full push on PSM1's x, on its
accumulated path, while the scripted PSM1 x command is below -0.05 in the insertion) with:

| variant | alpha | pushes in the window | pushes anywhere in the insertion |
|---|---|---|---|
| ``plain`` | 0.15 | always | never |
| ``plain_alpha010``, ``_020``, ``_030`` | 0.10, 0.20, 0.30 | always | never |
| ``from_load42`` | 0.15 | while PSM1's load > 4.2 N | never |
| ``plain_or_load55`` | 0.15 | always | while PSM1's load > 5.5 N |
| ``from_load42_or_load55`` | 0.15 | while PSM1's load > 4.2 N | while PSM1's load > 5.5 N |
| ``from_load42_latched_or_load55`` | 0.15 | from when PSM1's load > 4.2 N to the window's end | while PSM1's load > 5.5 N |

``scripted`` runs the controller alone on the same seeds.
"""

from __future__ import annotations

import json
import os

import numpy as np
from dev_trials import parse_variant_args, run_variant_trials

VARIANTS: dict[str, dict] = {
    "plain": {"alpha": 0.15},
    "plain_alpha010": {"alpha": 0.10},
    "plain_alpha020": {"alpha": 0.20},
    "plain_alpha030": {"alpha": 0.30},
    "from_load42": {"alpha": 0.15, "min_load": 4.2},
    "plain_or_load55": {"alpha": 0.15, "slip_load": 5.5},
    "from_load42_or_load55": {"alpha": 0.15, "min_load": 4.2, "slip_load": 5.5},
    "from_load42_latched_or_load55": {"alpha": 0.15, "min_load": 4.2, "slip_load": 5.5, "latched": True},
}
"""The variants of the module docstring's table -> their settings."""


def make_rule(min_load: float = 0.0, slip_load: float | None = None, latched: bool = False, **_):
    """A ``SlackWhileStraightening`` variant gated by PSM1's grip load; records the loads it saw."""
    from avsi_gym.envs.observation import OBS_DIM
    from avsi_gym.motion import ARM_ACTION_DIM
    from policies.demonstrations import INSERTION_STAGE, PSM1_X, SlackWhileStraightening
    from policies.residual import FORCE_SCALE

    psm1_load = OBS_DIM + 2 * ARM_ACTION_DIM  # after the observation and the 14-wide scripted action

    class LoadGatedSlack(SlackWhileStraightening):
        max_load, pushed = 0.0, 0

        def actions(self, obs: np.ndarray) -> np.ndarray:
            inserting = obs[:, INSERTION_STAGE] > 0.5
            load = obs[:, psm1_load] * FORCE_SCALE
            window = inserting & (obs[:, OBS_DIM + PSM1_X] < self.threshold)
            push = window & (load > min_load)
            if latched:  # PSM1's x path offset (cm, 6th from the end) already past 0.1 mm
                push |= window & (obs[:, -6] < -0.01)
            if slip_load is not None:
                push |= inserting & (load > slip_load)
            if window.any():
                self.max_load = max(self.max_load, float(load[window].max()))
            self.pushed += int(push.sum())
            action = np.zeros((len(obs), self.n_action), dtype=np.float32)
            action[:, self.index] = np.where(push, self.push, 0.0)
            return action

    return LoadGatedSlack


def run_one(variant: str, cell_key: str, seed: int) -> tuple[bool, str | None, float, int]:
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    from eval.trial import Cell, make_env, run_episode
    from policies.loading import ResidualModelPolicy
    from policies.scripted import ScriptedPolicy, experiment_config

    experiment, angle, od = cell_key.split("/")
    cell = Cell(experiment, float(angle.removesuffix("deg")), float(od.removesuffix("mm")))
    env = make_env(cell, "unet")
    config = experiment_config(experiment)
    rule = None
    if variant == "scripted":
        policy = ScriptedPolicy.for_env(env, config)
    else:
        settings = VARIANTS[variant]
        meta = {"task": "insertion", "alpha": [settings["alpha"]] + [0.0] * 13, "action_dims": [0],
                "accumulate": True, "observe_forces": True}  # fmt: skip
        rule = make_rule(**settings).from_residual_config(meta)
        policy = ResidualModelPolicy(rule, env, {"residual": meta}, config, source=variant)
    try:
        info, _ = run_episode(env, policy, seed)
    finally:
        env.close()
    return bool(info["is_success"]), info["failure_mode"], getattr(rule, "max_load", 0.0), getattr(rule, "pushed", 0)


def main() -> None:
    args, seeds = parse_variant_args(__doc__.split("\n")[0], VARIANTS)
    results, wall = run_variant_trials(run_one, args, seeds)
    fails = [[i, mode] for i, (ok, mode, _, _) in enumerate(results) if not ok]
    print(json.dumps({
        "variant": args.variant, "cell": args.cell, "seed": args.seed, "trials": args.trials,
        "successes": sum(r[0] for r in results), "D": sum(r[1] == "D" for r in results),
        "S": sum(r[1] == "S" for r in results), "failed_trials": fails,
        "max_window_load_n": round(max(r[2] for r in results), 2), "trials_pushed": sum(r[3] > 0 for r in results),
        "wall_s": round(wall),
    }))  # fmt: skip


if __name__ == "__main__":
    main()
