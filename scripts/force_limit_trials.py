"""Scripted Table I trials with both arms' slide force limit changed (``ArmSpec.translation_force_limit``).

    MUJOCO_GL=egl python scripts/force_limit_trials.py --limit 10 --trials 20 --out docs/force-limit/limit10.json

Runs the first ``--trials`` seeds of Table I (``--seed 0``'s trial seeds) of four dilation +
screw cells with the U-Net perception, and prints each cell's outcomes and the mean peak grip
loads; compare trial by trial with the scripted rows of ``docs/table1-residual/table1.json``
(the default limit, 20 N). The question it answers: does a dVRK's weaker push (its PSM caps
insertion near 9.9 N) change the simulated trials?
"""

from __future__ import annotations

import argparse
import json
import os
from concurrent.futures import ProcessPoolExecutor
from dataclasses import replace
from multiprocessing import get_context
from pathlib import Path

from tqdm import tqdm

CELLS = [("dilation_screw", 0, 14), ("dilation_screw", 30, 14), ("dilation_screw", 0, 8), ("dilation_screw", 30, 8)]


def run_one(experiment: str, angle: float, od: float, seed: int, limit: float) -> dict:
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    from avsi_gym.scene.spec import SceneSpec
    from eval.trial import Cell, make_env, make_policy, run_episode

    base = SceneSpec()
    scene = replace(base, psm1=replace(base.psm1, translation_force_limit=limit),
                    psm2=replace(base.psm2, translation_force_limit=limit))  # fmt: skip
    cell = Cell(experiment, angle, od)
    env = make_env(cell, "unet", scene=scene)
    peak = [0.0, 0.0]

    def track_peaks(e) -> None:
        peak[:] = [max(p, f) for p, f in zip(peak, e.unwrapped.grip_forces())]

    try:
        info, _ = run_episode(env, make_policy("scripted", env, experiment), seed, on_step=track_peaks)
    finally:
        env.close()
    return {"cell": cell.key, "seed": seed, "limit_n": limit, "outcome": "ok" if info["is_success"] else info["failure_mode"],
            "trial_time_s": float(info["trial_time_s"]), "peak_psm1_n": peak[0], "peak_psm2_n": peak[1]}  # fmt: skip


def main() -> None:
    from eval.trial import Cell, trial_seed

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--limit", type=float, required=True, help="slide force limit of both arms, N (default scene: 20)")
    p.add_argument("--trials", type=int, default=20)
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--out", type=Path, required=True)
    args = p.parse_args()
    tasks = [(*c, trial_seed(0, Cell(*c), i), args.limit) for c in CELLS for i in range(args.trials)]
    with ProcessPoolExecutor(args.workers, mp_context=get_context("spawn")) as pool:
        results = list(tqdm(pool.map(run_one, *zip(*tasks)), total=len(tasks), desc="trials", unit="trial"))
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(results, indent=1) + "\n")
    for c in CELLS:
        rows = [r for r in results if r["cell"] == Cell(*c).key]
        counts = {k: sum(r["outcome"] == k for r in rows) for k in ("ok", "D", "S")}
        mean = lambda key: sum(r[key] for r in rows) / len(rows)  # noqa: E731
        print(f"{Cell(*c).key}: {counts}, mean time {mean('trial_time_s'):.1f} s, "
              f"mean peak grip load PSM1 {mean('peak_psm1_n'):.1f} N, PSM2 {mean('peak_psm2_n'):.1f} N")  # fmt: skip


if __name__ == "__main__":
    main()
