"""How much of a residual's gain stays when its tool-offset measurements err as a real tracker's would.

    MUJOCO_GL=egl python scripts/tool_tracker_error.py --variant residual_err0.5mm \\
        --cell dilation_screw/0deg/14mm --trials 100 --seed 7 >> tracker_error.jsonl

``residual_v4`` reads PSM2's calibration error from the simulator's camera
(``AVSIEnv.measure_tool_offset``), which is within about 0.02 mm: an upper bound of what a shunt
tracker on a real RGBD camera gives; the shipped ``residual`` reads PSM1's too (``measure_jaw_offset``,
within about 0.06 mm). Here each measurement gets an error of standard deviation
sigma per world axis (the env's ``tool_tracker_error_mm``; the calibration errors themselves are
0.6 mm per axis). Runs the first ``--trials`` trial seeds of ``--seed`` (as ``avsi-eval table1
--seed``; seed 7 is no Table I seed) of one cell with the U-Net perception, on ``--workers``
processes, and prints one JSON line: successes, D, S and the failed trials' indices.

| variant | policy | sigma per axis |
|---|---|---|
| ``scripted`` | the scripted controller | (it measures nothing) |
| ``residual`` | ``residual_v4`` (shipped when the ``residual*`` variants were measured) | 0 (the simulator's measurement) |
| ``residual_err0.25mm`` | as above, correcting by the measurement's ``expected`` (``shrink_toward_prior``) | 0.25 mm |
| ``residual_err0.5mm`` | as above | 0.5 mm |
| ``residual_err1mm`` | as above | 1 mm |
| ``residual_err0.25mm_trusted`` | as above, correcting by the whole measurement (``offset``) | 0.25 mm |
| ``residual_err0.5mm_trusted`` | as above | 0.5 mm |
| ``residual_err1mm_trusted`` | as above | 1 mm |
| ``arm_err0.5mm``, ``arm_err1mm`` | the shipped ``residual``, both arms' measurements erring, by ``expected`` | 0.5, 1 mm |
"""

from __future__ import annotations

import os

from dev_trials import print_outcome_counts

VARIANTS: dict[str, float] = {
    "residual": 0.0, "residual_err0.25mm": 0.25, "residual_err0.5mm": 0.5, "residual_err1mm": 1.0,
    "residual_err0.25mm_trusted": 0.25, "residual_err0.5mm_trusted": 0.5, "residual_err1mm_trusted": 1.0,
    "arm_err0.5mm": 0.5, "arm_err1mm": 1.0,
}
"""The variants of the module docstring's table -> the tracker's error, mm per axis."""


def run_one(variant: str, cell_key: str, seed: int) -> dict:
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    from eval.trial import Cell, make_env, run_episode
    from policies.loading import load_policy
    from policies.scripted import experiment_config

    experiment, angle, od = cell_key.split("/")
    cell = Cell(experiment, float(angle.removesuffix("deg")), float(od.removesuffix("mm")))
    env = make_env(cell, "unet", tool_tracker_error_mm=VARIANTS.get(variant, 0.0))
    if variant.endswith("_trusted"):
        _trust_measurements(env.unwrapped)
    name = {"scripted": "scripted", "arm": "residual"}.get(variant.split("_")[0], "residual_v4")
    policy = load_policy(name, env, experiment_config(experiment))
    try:
        info, _ = run_episode(env, policy, seed)
    finally:
        env.close()
    return {"ok": bool(info["is_success"]), "mode": info["failure_mode"]}


def _trust_measurements(base) -> None:
    """Make ``base.measure_tool_offset`` give the whole measurement as its best estimate (no ``expected``)."""
    from dataclasses import replace

    measure = base.measure_tool_offset
    base.measure_tool_offset = lambda rng=None: replace(measure(rng), expected=None)


def main() -> None:
    print_outcome_counts(__doc__.split("\n")[0], VARIANTS, run_one)


if __name__ == "__main__":
    main()
