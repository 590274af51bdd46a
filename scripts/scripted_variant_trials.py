"""Scripted Table I trials of a variant: both arms' slide force limit, or any tuning of the controller.

    MUJOCO_GL=egl python scripts/scripted_variant_trials.py --limit 10 --trials 20 --out docs/force-limit/limit10.json
    MUJOCO_GL=egl python scripts/scripted_variant_trials.py --relax-fraction 0.55 --trials 30 \\
        --cells 0/8,0/14,15/8,15/14,30/8,30/14 --out docs/scripted-variants/relax055.json
    MUJOCO_GL=egl python scripts/scripted_variant_trials.py --set screw_descent=0.0085 --trials 100 \\
        --seed 1 --cells 30/8 --out docs/scripted-variants/descent85_seed1.json

Runs the first ``--trials`` seeds of Table I (``--seed``'s trial seeds, as ``avsi-eval table1
--seed``) of dilation + screw cells with the U-Net perception, and prints each cell's outcomes
and the mean peak grip loads; compare trial by trial with the scripted rows of a Table I run of
the same seeds made on the same machine (the defaults: 20 N, ``ScriptedConfig()``). The questions
it answers: does a dVRK's weaker push (its PSM caps insertion near 9.9 N) change the simulated
trials (``--limit``)? How much of the 14 mm failures would PSM1 giving back more of its pull while
PSM2 straightens remove (``--relax-fraction``)? Does a deeper screw keep the released 8 mm shunt
in a tilted lumen (``--set screw_descent=...``)?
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

DEFAULT_CELLS = "0/14,30/14,0/8,30/8"


def run_one(experiment: str, angle: float, od: float, seed: int, limit: float | None, tuning: dict[str, float]) -> dict:
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    from avsi_gym.scene.spec import SceneSpec
    from eval.trial import Cell, make_env, run_episode
    from policies.scripted import ScriptedPolicy, experiment_config

    scene = SceneSpec()
    if limit is not None:
        scene = replace(scene, psm1=replace(scene.psm1, translation_force_limit=limit),
                        psm2=replace(scene.psm2, translation_force_limit=limit))  # fmt: skip
    cell = Cell(experiment, angle, od)
    env = make_env(cell, "unet", scene=scene)
    config = replace(experiment_config(experiment), **tuning)
    policy = ScriptedPolicy.for_env(env, config)
    peak = [0.0, 0.0]

    def track_peaks(e) -> None:
        peak[:] = [max(p, f) for p, f in zip(peak, e.unwrapped.grip_forces())]

    try:
        info, _ = run_episode(env, policy, seed, on_step=track_peaks)
    finally:
        env.close()
    return {"cell": cell.key, "seed": seed, "limit_n": limit, "relax_fraction": policy.config.relax_fraction, **tuning,
            "outcome": "ok" if info["is_success"] else info["failure_mode"], "trial_time_s": float(info["trial_time_s"]),
            "peak_psm1_n": peak[0], "peak_psm2_n": peak[1]}  # fmt: skip


def parse_cells(text: str) -> list[tuple[str, float, float]]:
    """``"0/14,30/8"`` -> dilation + screw cells (angle deg / shunt OD mm)."""
    cells = []
    for item in text.split(","):
        try:
            angle, od = (float(v) for v in item.strip().split("/"))
        except ValueError:
            raise argparse.ArgumentTypeError(f"cell {item.strip()!r} is not ANGLE/OD, e.g. 30/14 (deg / mm)") from None
        cells.append(("dilation_screw", angle, od))
    return cells


def fraction(text: str) -> float:
    value = float(text)
    if not 0.0 <= value <= 1.0:
        raise argparse.ArgumentTypeError(f"must lie in [0, 1], got {value}")
    return value


def tuning_item(text: str) -> tuple[str, float | int]:
    """``"screw_descent=0.0085"`` -> a numeric ScriptedConfig field (SI units) and its value."""
    from dataclasses import fields

    from policies.scripted import ScriptedConfig

    kinds = {"float": float, "int": int, float: float, int: int}  # annotations may be strings
    numeric = {f.name: kinds[f.type] for f in fields(ScriptedConfig) if f.type in kinds}
    name, _, value = text.partition("=")
    if name not in numeric:
        raise argparse.ArgumentTypeError(f"{name!r} is not a numeric ScriptedConfig field; known: {', '.join(sorted(numeric))}")
    try:
        return name, numeric[name](value)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: {name} takes a {numeric[name].__name__}") from None


def main() -> None:
    from eval.trial import Cell, trial_seed

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--limit", type=float, default=None, help="slide force limit of both arms, N (default scene: 20)")
    p.add_argument("--relax-fraction", type=fraction, default=None,
                   help="share of PSM1's pull it gives back while PSM2 straightens (ScriptedConfig.relax_fraction, default 0.35)")  # fmt: skip
    p.add_argument("--set", type=tuning_item, action="append", default=[], metavar="FIELD=VALUE",
                   help="a ScriptedConfig field in SI units, e.g. screw_descent=0.0085; repeatable")  # fmt: skip
    p.add_argument("--seed", type=int, default=0, help="Table I's base seed of the trials (default 0)")
    p.add_argument("--cells", type=parse_cells, default=parse_cells(DEFAULT_CELLS), help=f"dilation + screw cells, angle/OD (default {DEFAULT_CELLS})")
    p.add_argument("--trials", type=int, default=20)
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--out", type=Path, required=True)
    args = p.parse_args()
    tuning = dict(args.set)
    if args.relax_fraction is not None:
        tuning["relax_fraction"] = args.relax_fraction
    if args.limit is None and not tuning:
        p.error("give --limit, --relax-fraction or --set: the default variant is Table I's scripted row")
    cells = args.cells
    tasks = [(*c, trial_seed(args.seed, Cell(*c), i), args.limit, tuning) for c in cells for i in range(args.trials)]
    with ProcessPoolExecutor(args.workers, mp_context=get_context("spawn")) as pool:
        results = list(tqdm(pool.map(run_one, *zip(*tasks)), total=len(tasks), desc="trials", unit="trial"))
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(results, indent=1) + "\n")
    for c in cells:
        rows = [r for r in results if r["cell"] == Cell(*c).key]
        counts = {k: sum(r["outcome"] == k for r in rows) for k in ("ok", "D", "S")}
        mean = lambda key: sum(r[key] for r in rows) / len(rows)  # noqa: E731
        print(f"{Cell(*c).key}: {counts}, mean time {mean('trial_time_s'):.1f} s, "
              f"mean peak grip load PSM1 {mean('peak_psm1_n'):.1f} N, PSM2 {mean('peak_psm2_n'):.1f} N")  # fmt: skip


if __name__ == "__main__":
    main()
