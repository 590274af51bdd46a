"""What knowing an arm's calibration error exactly would be worth, on a Table I cell.

    MUJOCO_GL=egl python scripts/oracle_calibration.py --variant zero_psm2 \\
        --cell dilation_screw/0deg/14mm --trials 100 --seed 7 >> oracle.jsonl

Runs the first ``--trials`` trial seeds of ``--seed`` of one cell (as ``avsi-eval table1 --seed``;
seed 7 is no Table I seed) with the U-Net perception, on ``--workers`` processes, with the chosen
arms' calibration errors (``p_actual - p_believed``) drawn as always and then set to 0, so every
other draw of the episode is the same as without. Prints one JSON line: successes, D, S and the
failed trials' indices.

| variant | arms calibrated exactly | controller |
|---|---|---|
| ``scripted`` | none | the scripted controller |
| ``zero_psm2`` | PSM2 (the shunt arm) | the scripted controller |
| ``zero_psm1`` | PSM1 (the rim arm) | the scripted controller |
| ``slack_zero_psm2`` | PSM2 | ``demo:slack_for_wide_screw`` (``residual_v3``'s rule) |
| ``residual_zero_psm1`` | PSM1 | ``residual_v4`` (shipped when it ran; it measures PSM2's error itself) |
| ``residual_psm1_at_insertion`` | PSM1, from the insertion's start only (it then moves by minus its error, as an insertion-stage residual could) | ``residual_v4`` |
"""

from __future__ import annotations

import os

import numpy as np
from dev_trials import print_outcome_counts

VARIANTS: dict[str, tuple[str, ...]] = {
    "zero_psm2": ("psm2",), "zero_psm1": ("psm1",), "slack_zero_psm2": ("psm2",), "residual_zero_psm1": ("psm1",),
    "residual_psm1_at_insertion": (),
}
"""The variants of the module docstring's table -> the arms whose calibration error is set to 0 at the start."""
AT_INSERTION: dict[str, str] = {"residual_psm1_at_insertion": "psm1"}
"""Variants -> the arm whose calibration error is set to 0 when the insertion stage starts."""
POLICIES: dict[str, str] = {"slack": "demo:slack_for_wide_screw", "residual": "residual_v4"}
"""A variant's name prefix -> the policy it runs (otherwise the scripted controller)."""


def run_one(variant: str, cell_key: str, seed: int) -> dict:
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    from eval.trial import Cell, make_env, run_episode
    from policies.loading import load_policy
    from policies.scripted import experiment_config

    experiment, angle, od = cell_key.split("/")
    cell = Cell(experiment, float(angle.removesuffix("deg")), float(od.removesuffix("mm")))
    env = make_env(cell, "unet")
    exact = VARIANTS.get(variant, ())
    draw = env.unwrapped._sample_errors

    def with_exact_arms(rng: np.random.Generator) -> dict:
        errors = draw(rng)
        errors["calibration_offsets"] = tuple(
            np.zeros(3) if arm in exact else offset for arm, offset in zip(("psm1", "psm2"), errors["calibration_offsets"])
        )
        return errors

    env.unwrapped._sample_errors = with_exact_arms
    if variant in AT_INSERTION:
        _exact_from_the_insertion(env.unwrapped, AT_INSERTION[variant])
    name = next((policy for prefix, policy in POLICIES.items() if variant.startswith(prefix)), "scripted")
    policy = load_policy(name, env, experiment_config(experiment))
    try:
        info, _ = run_episode(env, policy, seed)
    finally:
        env.close()
    return {"ok": bool(info["is_success"]), "mode": info["failure_mode"]}


def _exact_from_the_insertion(base, arm: str) -> None:
    """Set ``arm``'s calibration error to 0 on the step the insertion stage starts: the arm then
    runs to where it believes it is, moving by minus the error (within its tracking limit)."""
    update_stage = base._update_stage

    def update_and_calibrate() -> None:
        before = base.stage
        update_stage()
        if before == "dilation" and base.stage == "insertion":
            base.sim.arms[arm].calibration_offset = np.zeros(3)

    base._update_stage = update_and_calibrate


def main() -> None:
    print_outcome_counts(__doc__.split("\n")[0], VARIANTS, run_one)


if __name__ == "__main__":
    main()
