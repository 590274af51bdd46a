"""What the dev-seed variant scripts share: their command line and their pool of trials.

``slack_rule_variants.py``, ``psm2_rule_variants.py``, ``oracle_calibration.py`` and
``tool_tracker_error.py`` each run one variant on the first ``--trials`` trial seeds of
``--seed`` of one Table I cell, on ``--workers`` processes.
"""

from __future__ import annotations

import argparse
import json
import time
from collections.abc import Callable, Iterable
from concurrent.futures import ProcessPoolExecutor
from multiprocessing import get_context
from typing import Any

from tqdm import tqdm


def parse_variant_args(description: str, variants: Iterable[str]) -> tuple[argparse.Namespace, list[int]]:
    """The variant, cell, trials, seed and workers of a variant script, and the trial seeds they give."""
    parser = argparse.ArgumentParser(description=description)
    parser.add_argument("--variant", required=True, choices=["scripted", *variants])
    parser.add_argument("--cell", required=True, help="a Table I cell key, e.g. dilation_screw/0deg/14mm")
    parser.add_argument("--trials", type=int, default=100)
    parser.add_argument("--seed", type=int, default=7, help="base seed of the trial seeds (default 7: not Table I's)")
    parser.add_argument("--workers", type=int, default=2)
    args = parser.parse_args()
    from eval.trial import TABLE1_CELLS, trial_seed

    cells = {c.key: c for c in TABLE1_CELLS}
    if args.cell not in cells:
        parser.error(f"--cell must be one of {', '.join(cells)}")
    if args.trials < 1 or args.workers < 1:
        parser.error("--trials and --workers must be at least 1")
    return args, [trial_seed(args.seed, cells[args.cell], i) for i in range(args.trials)]


def run_variant_trials(run_one: Callable[[str, str, int], Any], args: argparse.Namespace,
                       seeds: list[int]) -> tuple[list[Any], float]:  # fmt: skip
    """``run_one(variant, cell, seed)`` for every seed on ``args.workers`` processes (a progress bar on
    stderr): the results in seed order, and the wall time, s."""
    start = time.perf_counter()
    with ProcessPoolExecutor(args.workers, mp_context=get_context("spawn")) as pool:
        jobs = pool.map(run_one, [args.variant] * len(seeds), [args.cell] * len(seeds), seeds)
        results = list(tqdm(jobs, total=len(seeds), desc=f"{args.variant} {args.cell}", unit="trial"))
    return results, time.perf_counter() - start


def print_outcome_counts(description: str, variants: Iterable[str], run_one: Callable[[str, str, int], dict]) -> None:
    """A variant script's main: run ``run_one`` (whose results have ``ok`` and ``mode``) on the
    command line's trials and print one JSON line: successes, D, S and the failed trials' indices."""
    args, seeds = parse_variant_args(description, variants)
    results, wall = run_variant_trials(run_one, args, seeds)
    print(json.dumps({
        "variant": args.variant, "cell": args.cell, "seed": args.seed, "trials": args.trials,
        "successes": sum(r["ok"] for r in results), "D": sum(r["mode"] == "D" for r in results),
        "S": sum(r["mode"] == "S" for r in results),
        "failed_trials": [i for i, r in enumerate(results) if not r["ok"]], "wall_s": round(wall),
    }))  # fmt: skip
