"""Reproduce the paper's Table I in simulation: ``avsi-eval table1``.

Runs ``--trials`` episodes per cell through ``eval.trial.run_trial`` (in a process pool),
summarises each cell next to the paper's numbers and writes ``table1.{json,csv,md,png}``.

Nothing finished is lost (``eval.journal``): each trial is journaled in ``--out`` as it
finishes, and the same command run again after a kill, Ctrl-C or a full disk resumes,
running only the trials the journal lacks. ``--out`` is checked and locked before the
first trial; SIGINT and SIGTERM end every worker; the outputs are written as one set.
"""

from __future__ import annotations

import argparse
import copy
import csv
import datetime as _dt
import functools
import json
import math
import os
import platform
import signal
import sys
import threading
from collections.abc import Callable, Iterable, Iterator, Sequence
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from contextlib import closing, contextmanager
from importlib import metadata
from multiprocessing import get_context
from pathlib import Path
from typing import Any

from tqdm import tqdm

from avsi_gym.cli import positive_int
from avsi_gym.distributed import RayUnavailable, add_backend_arguments, check_backend_arguments, ray_session, run_tasks
from eval.journal import (
    Journal,
    JournalError,
    JournalWriteError,
    OutError,
    locked_out,
    prepare_out,
    run_identity,
    write_file_set,
)
from eval.paper import EXPERIMENT_LABELS, PAPER_TABLE1
from eval.trial import TABLE1_CELLS, Cell, TrialResult, trial_seed
from policies.scripted import CONTROLLERS, controller_name

Z95 = 1.959963984540054  # two-sided 95% normal quantile
FAILURE_MODES = ("D", "S")
TrialFn = Callable[[Cell, int, str, str], TrialResult]


# --------------------------------------------------------------------------- statistics


def wilson_interval(successes: int, attempts: int, z: float = Z95) -> tuple[float, float]:
    """Wilson score interval of a binomial proportion.

    Wilson rather than the normal (Wald) interval because cells sit at 0% and 100%,
    where Wald collapses to zero width; with n=20 that would claim false certainty.
    """
    if attempts <= 0:
        return (0.0, 1.0)  # no data: the proportion could be anything
    p = successes / attempts
    z2 = z * z
    denom = 1.0 + z2 / attempts
    centre = (p + z2 / (2 * attempts)) / denom
    half = z * math.sqrt(p * (1 - p) / attempts + z2 / (4 * attempts * attempts)) / denom
    return (max(0.0, centre - half), min(1.0, centre + half))


def paired_outcomes(reference: dict[str, Any], other: dict[str, Any]) -> tuple[int, int] | None:
    """Trials ``other`` won and lost against ``reference`` on the same seeds; None when
    the two rows ran different seeds (no pairing)."""
    if reference["seeds"] != other["seeds"]:
        return None
    pairs = list(zip(reference["outcomes"], other["outcomes"], strict=True))
    gained = sum(1 for ref, new in pairs if ref != "ok" and new == "ok")
    lost = sum(1 for ref, new in pairs if ref == "ok" and new != "ok")
    return gained, lost


def mcnemar_p(gained: int, lost: int) -> float:
    """Two-sided exact McNemar test: how likely a split of the discordant trials at least
    this uneven is if both policies succeed equally often (binomial, p = 1/2)."""
    n = gained + lost
    if n == 0:
        return 1.0
    tail = sum(math.comb(n, k) for k in range(min(gained, lost) + 1)) / 2**n
    return min(1.0, 2.0 * tail)


def _mean(values: Sequence[float]) -> float | None:
    """Mean, or None for no (finite) values; None keeps the JSON free of NaN."""
    finite = [v for v in values if math.isfinite(v)]
    return sum(finite) / len(finite) if finite else None


def _max(values: Sequence[float]) -> float | None:
    finite = [v for v in values if math.isfinite(v)]
    return max(finite) if finite else None


def summarize(cell: Cell, results: list[TrialResult]) -> dict[str, Any]:
    """One Table I row: the simulated cell's statistics beside the paper's numbers."""
    attempts = len(results)
    successes = sum(1 for r in results if r.is_success)
    failures = {m: sum(1 for r in results if not r.is_success and r.failure_mode == m) for m in FAILURE_MODES}
    lo, hi = wilson_interval(successes, attempts)
    strains = [r.peak_strain for r in results]
    return {
        "experiment": cell.experiment,
        "vessel_angle_deg": cell.vessel_angle_deg,
        "shunt_od_mm": cell.shunt_od_mm,
        "attempts": attempts,
        "successes": successes,
        "success_rate": successes / attempts if attempts else None,
        "success_ci95": [lo, hi],
        # Over all trials, as the paper averages (it reports a time for 0/20 cells).
        "avg_trial_time_s": _mean([r.trial_time_s for r in results]),
        "failures": failures,
        "sim_unstable": sum(1 for r in results if r.sim_unstable),
        "mean_peak_strain": _mean(strains),
        "max_peak_strain": _max(strains),
        "seeds": [r.seed for r in results],
        # Per trial, in seed order: "ok", "D" or "S" (compare two runs trial by trial).
        "outcomes": [r.failure_mode or ("ok" if r.is_success else "?") for r in results],
        "rim_not_found": sum(1 for r in results if not r.rim_found),
        # Per trial, in seed order: how much of the shunt's leading rim was inside the vessel and
        # where the rest stuck out (outside_azimuth_deg: 0 = the rim's high side, 180 = its low side),
        # and how far the shunt ended from the vessel's axis (tens of mm: thrown off the vessel).
        "enclosure": [_enclosure_record(r) for r in results],
        "paper": copy.deepcopy(PAPER_TABLE1.get(cell.key)),
    }


def _enclosure_record(r: TrialResult) -> dict[str, float | None]:
    return {"enclosed_fraction": r.enclosed_fraction, "outside_azimuth_deg": r.outside_azimuth_deg,
            "shunt_off_axis_m": r.shunt_off_axis_m}  # fmt: skip


def row_key(row: dict[str, Any]) -> str:
    """The ``Cell.key`` of a summary row."""
    return Cell(row["experiment"], row["vessel_angle_deg"], row["shunt_od_mm"]).key


# --------------------------------------------------------------------------- reading a table back

OUTCOMES = ("ok", *FAILURE_MODES, "?")
_INT_FIELDS = ("attempts", "successes", "sim_unstable")
_OPTIONAL_NUMBERS = ("avg_trial_time_s", "mean_peak_strain", "max_peak_strain")
ROW_FIELDS = ("experiment", "vessel_angle_deg", "shunt_od_mm", *_INT_FIELDS, "success_rate", "success_ci95",
              *_OPTIONAL_NUMBERS, "failures", "seeds", "outcomes")  # fmt: skip
"""The fields of a row that ``--reuse`` and ``avsi-eval merge`` read and print (``summarize`` writes them)."""


def _is_int(value: object) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


def _is_number(value: object) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)


def _row_label(number: int, row: dict[str, Any]) -> str:
    """"row 3 (scripted dilation_screw/0deg/8mm)", or just "row 3" for a row too broken to name."""
    try:
        return f"row {number} ({row.get('policy', 'scripted')} {row_key(row)})"
    except (KeyError, TypeError, ValueError):
        return f"row {number}"


def _type_problem(row: dict[str, Any]) -> str | None:
    """The first field of the wrong type, as a phrase; None when all are right."""
    missing = [k for k in ROW_FIELDS if k not in row]
    if missing:
        return f"lacks field(s) {', '.join(missing)}"
    checks = [
        ("experiment", isinstance(row["experiment"], str), "a string"),
        *((k, _is_number(row[k]), "a number") for k in ("vessel_angle_deg", "shunt_od_mm")),
        *((k, _is_int(row[k]) and row[k] >= 0, "a whole number >= 0") for k in (*_INT_FIELDS, "rim_not_found") if k in row),
        *((k, row[k] is None or _is_number(row[k]), "a number or null") for k in (*_OPTIONAL_NUMBERS, "success_rate")),
        ("success_ci95", isinstance(row["success_ci95"], list) and len(row["success_ci95"]) == 2
         and all(_is_number(v) for v in row["success_ci95"]), "a [low, high] pair"),
        ("failures", isinstance(row["failures"], dict) and all(_is_int(row["failures"].get(m)) for m in FAILURE_MODES),
         "counts of " + " and ".join(FAILURE_MODES)),
        ("seeds", isinstance(row["seeds"], list) and all(_is_int(s) for s in row["seeds"]), "a list of whole numbers"),
        ("outcomes", isinstance(row["outcomes"], list) and all(o in OUTCOMES for o in row["outcomes"]),
         f"a list of {', '.join(map(repr, OUTCOMES))}"),
        ("policy", isinstance(row.get("policy", ""), str), "a string"),
    ]  # fmt: skip
    bad = next(((k, want) for k, good, want in checks if not good), None)
    return None if bad is None else f"{bad[0]} is {row[bad[0]]!r}, not {bad[1]}"


def _enclosure_ok(records: object, attempts: int) -> bool:
    keys = {"enclosed_fraction", "outside_azimuth_deg"}
    optional = {"shunt_off_axis_m"}  # tables before it lack it
    return (isinstance(records, list) and len(records) == attempts
            and all(isinstance(r, dict) and keys <= set(r) <= keys | optional and all(v is None or _is_number(v) for v in r.values()) for r in records))  # fmt: skip


def _count_problem(row: dict[str, Any]) -> str | None:
    """The first count that disagrees with the per-trial lists, as a phrase."""
    attempts, outcomes, seeds = row["attempts"], row["outcomes"], row["seeds"]
    if len(outcomes) != attempts or len(seeds) != attempts:
        return f"attempts is {attempts} but it lists {len(outcomes)} outcomes and {len(seeds)} seeds"
    if len(set(seeds)) != len(seeds):
        return "seeds lists a trial seed twice"
    if "enclosure" in row and not _enclosure_ok(row["enclosure"], attempts):  # tables before it have none
        return f"enclosure is not a list of {attempts} {{enclosed_fraction, outside_azimuth_deg}} records (numbers or null)"
    counted = {"successes": outcomes.count("ok"), **{f"failures.{m}": outcomes.count(m) for m in FAILURE_MODES}}
    stated = {"successes": row["successes"], **{f"failures.{m}": row["failures"][m] for m in FAILURE_MODES}}
    for name, count in counted.items():
        if stated[name] != count:
            return f"{name} is {stated[name]} but its outcomes hold {count} of {attempts} trials"
    for name in ("sim_unstable", "rim_not_found"):
        if row.get(name, 0) > attempts:
            return f"{name} is {row[name]}, more than its {attempts} trials"
    rate = row["successes"] / attempts if attempts else None
    if (rate is None) != (row["success_rate"] is None) or (rate is not None and not math.isclose(rate, row["success_rate"])):
        return f"success_rate is {row['success_rate']!r} but {row['successes']}/{attempts} is {rate!r}"
    if not all(math.isclose(a, b, abs_tol=1e-9) for a, b in zip(row["success_ci95"], wilson_interval(row["successes"], attempts))):
        return f"success_ci95 is {row['success_ci95']}, not the Wilson interval of {row['successes']}/{attempts}"
    return None


def row_problem(row: object) -> str | None:
    """What is wrong with a table1.json row (a missing or mistyped field, or a count that
    its per-trial lists contradict), or None for a row ``summarize`` could have written."""
    if not isinstance(row, dict):
        return f"is {type(row).__name__}, not an object"
    return _type_problem(row) or _count_problem(row)


def read_table(path: Path) -> tuple[list[dict[str, Any]], dict[str, Any]]:
    """Rows and config of a table1.json written by ``avsi-eval table1`` or ``merge``, every row
    checked (``row_problem``); ValueError names the file, the row and the field.

    The paper's numbers are taken from ``eval.paper``, not the file: they are reference data,
    and a file's copy could be stale or edited.
    """
    try:
        data = json.loads(Path(path).read_text())
        rows, config = data["rows"], data["config"]
    except (OSError, UnicodeDecodeError, json.JSONDecodeError, KeyError, TypeError) as exc:
        raise ValueError(f"{path}: not a table1.json written by avsi-eval table1 ({type(exc).__name__}: {exc})") from None
    if not isinstance(rows, list) or not isinstance(config, dict):
        raise ValueError(f"{path}: not a table1.json written by avsi-eval table1 (rows must be a list, config an object)")
    for number, row in enumerate(rows, 1):
        problem = row_problem(row)
        if problem:
            raise ValueError(f"{path}: not a table1.json written by avsi-eval table1: {_row_label(number, row)} {problem}")
        row["paper"] = copy.deepcopy(PAPER_TABLE1.get(row_key(row)))
        row["policy"] = current_controller_name(row.get("policy", "scripted"), config)
    return rows, config


LEGACY_CONTROLLERS = {"scripted": "rim"}
"""What a table written before the paper's controller existed (no ``controllers`` in its config)
called ``scripted``: the rim-frame controller, ``scripted-rim`` today."""


def current_controller_name(policy: str, config: dict[str, Any]) -> str:
    """Today's name of a table's policy: a scripted controller is named by the frame it ran in
    (the table's ``controllers``), so an old table's ``scripted`` row reads as ``scripted-rim``."""
    frame = config.get("controllers", LEGACY_CONTROLLERS).get(policy)
    return policy if frame is None else controller_name(frame)


# --------------------------------------------------------------------------- outputs

CSV_COLUMNS = (
    "policy", "cell", "experiment", "vessel_angle_deg", "shunt_od_mm", "attempts", "successes",
    "success_rate", "success_ci95_lo", "success_ci95_hi", "avg_trial_time_s",
    "failures_D", "failures_S", "sim_unstable", "mean_peak_strain", "max_peak_strain", "seeds",
    "paper_successes", "paper_attempts", "paper_success_rate", "paper_avg_trial_time_s",
    "paper_failures_D", "paper_failures_S",
)  # fmt: skip


def _flat_row(row: dict[str, Any]) -> dict[str, Any]:
    """A row flattened to CSV_COLUMNS; missing paper values stay empty."""
    paper = row.get("paper") or {}
    paper_fail = paper.get("failures", {})
    return {
        "policy": row.get("policy", "scripted"),
        "cell": row_key(row),
        **{k: row[k] for k in ("experiment", "vessel_angle_deg", "shunt_od_mm", "attempts", "successes",
                               "success_rate", "avg_trial_time_s", "sim_unstable",
                               "mean_peak_strain", "max_peak_strain")},
        "success_ci95_lo": row["success_ci95"][0],
        "success_ci95_hi": row["success_ci95"][1],
        "failures_D": row["failures"]["D"],
        "failures_S": row["failures"]["S"],
        "seeds": " ".join(str(s) for s in row["seeds"]),
        "paper_successes": paper.get("successes"),
        "paper_attempts": paper.get("attempts"),
        "paper_success_rate": paper.get("success_rate"),
        "paper_avg_trial_time_s": paper.get("avg_trial_time_s"),
        "paper_failures_D": paper_fail.get("D"),
        "paper_failures_S": paper_fail.get("S"),
    }  # fmt: skip


def write_csv(rows: list[dict[str, Any]], path: Path) -> None:
    """One line per cell with flat columns (sim and paper side by side)."""
    with path.open("w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=CSV_COLUMNS)
        writer.writeheader()
        for row in rows:
            writer.writerow(_flat_row(row))


def _pct(rate: float | None) -> str:
    """A whole percentage where it is one, else one decimal: 179/200 reads 89.5%, not 90%."""
    if rate is None:
        return "–"
    percent = 100 * rate
    return f"{percent:.0f}%" if abs(percent - round(percent)) < 1e-9 else f"{percent:.1f}%"


def _secs(t: float | None) -> str:
    return "–" if t is None else f"{t:.1f}"


def policies_of(rows: list[dict[str, Any]]) -> list[str]:
    """The policies the rows hold, in the order they were run."""
    return list(dict.fromkeys(row.get("policy", "scripted") for row in rows))


def _sim_pct(row: dict[str, Any]) -> str:
    lo, hi = row["success_ci95"]
    return f"{_pct(row['success_rate'])} ({100 * lo:.0f}–{100 * hi:.0f})"


def _failures(row: dict[str, Any]) -> str:
    return f"{row['failures']['D']}/{row['failures']['S']}"


def _paper_failures(paper: dict[str, Any]) -> str:
    pf = paper.get("failures")
    return f"{pf['D']}/{pf['S']}" if pf else "–"


def _cell_columns(row: dict[str, Any]) -> list[str]:
    return [EXPERIMENT_LABELS.get(row["experiment"], row["experiment"]), f"{row['vessel_angle_deg']:g}", f"{row['shunt_od_mm']:g}"]


def markdown_table(rows: list[dict[str, Any]]) -> str:
    """The rows as a Markdown table laid out like the paper's Table I; with rows of
    several policies, one table with the policies side by side."""
    policies = policies_of(rows)
    if len(policies) > 1:
        return _comparison_table(rows, policies)
    header = ("| experiment | angle (deg) | shunt OD (mm) | sim successes | sim % (95% CI) | paper % "
              "| sim avg time (s) | paper avg time (s) | sim D/S | paper D/S |")  # fmt: skip
    lines = [header, "|" + "---|" * 10]
    for row in rows:
        paper = row.get("paper") or {}
        cells = [
            *_cell_columns(row),
            f"{row['successes']}/{row['attempts']}",
            _sim_pct(row),
            _pct(paper.get("success_rate")),
            _secs(row["avg_trial_time_s"]),
            _secs(paper.get("avg_trial_time_s")),
            _failures(row),
            _paper_failures(paper),
        ]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def _comparison_table(rows: list[dict[str, Any]], policies: list[str]) -> str:
    """Success % (95% CI), mean trial time and D/S of each policy, then the paper's."""
    by_policy = {p: {row_key(r): r for r in rows if r.get("policy", "scripted") == p} for p in policies}
    keys = list(dict.fromkeys(row_key(r) for r in rows))
    header = ["experiment", "angle (deg)", "shunt OD (mm)"]
    header += [f"{p} % (95% CI)" for p in policies] + ["paper %"]
    header += [f"{p} time (s)" for p in policies] + ["paper time (s)"]
    header += [f"{p} D/S" for p in policies] + ["paper D/S"]
    reference, others = policies[0], policies[1:]
    header += [f"{p} vs {reference}: gained/lost (McNemar p)" for p in others]
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for key in keys:
        present = [by_policy[p].get(key) for p in policies]
        first = next(r for r in present if r is not None)
        paper = first.get("paper") or {}
        cells = _cell_columns(first)
        cells += [_sim_pct(r) if r else "–" for r in present] + [_pct(paper.get("success_rate"))]
        cells += [_secs(r["avg_trial_time_s"]) if r else "–" for r in present] + [_secs(paper.get("avg_trial_time_s"))]
        cells += [_failures(r) if r else "–" for r in present] + [_paper_failures(paper)]
        cells += [_paired(present[0], r) for r in present[1:]]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def _paired(reference: dict[str, Any] | None, other: dict[str, Any] | None) -> str:
    pairing = paired_outcomes(reference, other) if reference and other else None
    if pairing is None:
        return "–"
    gained, lost = pairing
    return f"{gained}/{lost} ({mcnemar_p(gained, lost):.2g})"


_SHORT_LABELS = {"no_dilation": "no dil.", "dilation_only": "dil. only", "dilation_screw": "dil.+screw"}


def write_png(rows: list[dict[str, Any]], path: Path) -> None:
    """Grouped bars per cell: each policy's simulated success rate (with its 95%
    Wilson CI) beside the paper's."""
    import matplotlib  # lazy: keeps worker processes and --help fast

    matplotlib.use("Agg")  # no screen on CI or the training machines
    import matplotlib.pyplot as plt

    policies = policies_of(rows)
    keys = list(dict.fromkeys(row_key(r) for r in rows))
    first = {row_key(r): r for r in reversed(rows)}
    n, groups = len(keys), len(policies) + 1
    width = 0.8 / groups
    fig, ax = plt.subplots(figsize=(max(6.0, 0.45 * n * groups + 2), 4.5))
    for g, policy in enumerate(policies):
        mine = {row_key(r): r for r in rows if r.get("policy", "scripted") == policy}
        xs = [i + (g - (groups - 1) / 2) * width for i, k in enumerate(keys) if k in mine]
        sim = [100 * (mine[k]["success_rate"] or 0.0) for k in keys if k in mine]
        ci = [mine[k]["success_ci95"] for k in keys if k in mine]
        # Clamped at 0: the Wilson bounds can sit a rounding error inside the rate.
        err = [[max(0.0, s - 100 * lo) for s, (lo, _) in zip(sim, ci)], [max(0.0, 100 * hi - s) for s, (_, hi) in zip(sim, ci)]]
        label = "simulation (95% CI)" if len(policies) == 1 else f"{policy} (95% CI)"
        ax.bar(xs, sim, width, yerr=err, capsize=3, label=label)
    paper = [100 * ((first[k].get("paper") or {}).get("success_rate") or 0.0) for k in keys]
    ax.bar([i + (groups - 1) / 2 * width for i in range(n)], paper, width, label="paper (dVRK, n=20)", color="tab:gray")
    labels = [f"{_SHORT_LABELS.get(first[k]['experiment'], first[k]['experiment'])}\n"
              f"{first[k]['vessel_angle_deg']:g}°, {first[k]['shunt_od_mm']:g} mm" for k in keys]  # fmt: skip
    ax.set_xticks(range(n), labels, fontsize=8)
    ax.set_ylabel("success rate (%)")
    ax.set_ylim(0, 110)
    ax.set_title("Table I: shunt insertion success, simulation vs paper", pad=24)
    # Above the axes: inside, it would hide bars at 0% or 100%.
    ax.legend(loc="lower center", bbox_to_anchor=(0.5, 1.0), ncol=groups, fontsize=8, frameon=False)
    ax.grid(axis="y", alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def write_outputs(rows: list[dict[str, Any]], config: dict[str, Any], out_dir: Path) -> dict[str, Path]:
    """Write table1.json, .csv, .md and .png into ``out_dir``; returns their paths.

    Atomic as a set (``eval.journal.write_file_set``): table1.json, which ``--reuse``
    and ``avsi-eval merge`` read, is renamed into place last, so whenever it exists
    the other three beside it are from the same write.
    """
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    document = json.dumps({"rows": rows, "config": config}, indent=2, allow_nan=False) + "\n"  # fails before any write
    writers = {
        "table1.png": lambda path: write_png(rows, path),
        "table1.csv": lambda path: write_csv(rows, path),
        "table1.md": lambda path: path.write_text(markdown_table(rows)),
        "table1.json": lambda path: path.write_text(document),
    }
    written = write_file_set(out_dir, writers, commit="table1.json")
    return {name.rsplit(".", 1)[1]: path for name, path in written.items()}


def publish(rows: list[dict[str, Any]], config: dict[str, Any], out_dir: Path) -> None:
    """Write the outputs, print the Markdown table, and say where the files went (stderr)."""
    paths = write_outputs(rows, config, out_dir)
    print(markdown_table(rows), end="")
    print(f"\nwrote {', '.join(str(p) for p in paths.values())}", file=sys.stderr)


# --------------------------------------------------------------------------- running


def _run_one(cell: Cell, seed: int, policy: str, perception: str, preset: str = "paper") -> TrialResult:
    """Worker entry point; imports run_trial lazily so this module imports without it."""
    from eval.trial import run_trial

    # The paper's preset is run_trial's default: passed on only when it is another.
    extra = {} if preset == "paper" else {"preset": preset}
    return run_trial(cell, seed, policy=policy, perception=perception, **extra)


def _die_with_parent(parent: int) -> None:
    """Linux: have the kernel SIGKILL this worker when its parent dies.

    Nothing in the parent runs on SIGKILL (or an OOM kill), so without this its workers
    would finish their trials orphaned, at ~500 MB each.
    """
    if not sys.platform.startswith("linux"):
        return
    import ctypes

    try:
        ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGKILL, 0, 0, 0)  # 1 = PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        return
    if os.getppid() != parent:  # the parent died before prctl took effect
        os._exit(1)


def _init_worker(parent: int | None = None) -> None:
    """Pool initializer: one thread per worker, leave Ctrl-C to the parent, die with it."""
    # W workers each starting cpu_count BLAS/torch threads would oversubscribe the cores.
    for var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
        os.environ.setdefault(var, "1")
    # The parent catches KeyboardInterrupt and stops the pool; workers dying on SIGINT
    # mid-trial would only add tracebacks.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    if parent is not None:
        _die_with_parent(parent)


def build_tasks(cells: Iterable[Cell], trials: int, seed: int) -> list[tuple[Cell, int, int]]:
    """(cell, trial index, seed) for every trial to run."""
    return [(cell, i, trial_seed(seed, cell, i)) for cell in cells for i in range(trials)]


def _stop_pool(pool: ProcessPoolExecutor) -> None:
    """Cancel the trials that have not started and end the workers before returning, so
    Ctrl-C or SIGTERM exits at once and leaves no worker behind."""
    # ``_processes`` is private (hence getattr), and shutdown() clears it: read it first.
    workers = list((getattr(pool, "_processes", None) or {}).values())
    # Cancel through shutdown, not Future.cancel(): on Python 3.11 the pool's manager thread
    # would otherwise try to fail our cancelled futures when the workers die, and print a traceback.
    pool.shutdown(wait=False, cancel_futures=True)
    # Running trials cannot be cancelled; without terminating them, exit would wait for them.
    for proc in workers:
        proc.terminate()
    for proc in workers:
        proc.join(5.0)
        if proc.is_alive():  # stuck where SIGTERM cannot reach it
            proc.kill()
            proc.join(5.0)


def _noted(exc: BaseException, cell: Cell, seed: int) -> BaseException:
    """Say which trial failed, keeping the original exception type and traceback."""
    exc.add_note(f"in trial {cell.key} seed {seed} (rerun it with eval.trial.run_trial)")
    return exc


def _iter_ray(
    ray: Any, tasks: Sequence[tuple[Cell, int, int]], workers: int | None, policy: str, perception: str, trial_fn: TrialFn
) -> Iterator[tuple[int, TrialResult]]:
    """Yield (task index, TrialResult) as the trials, each a Ray task, finish (at most ``workers`` at once)."""
    arguments = [(cell, seed, policy, perception) for cell, _, seed in tasks]
    stream = run_tasks(ray, trial_fn, arguments, in_flight=workers,
                       on_error=lambda k, exc: _noted(exc, tasks[k][0], tasks[k][2]))  # fmt: skip
    with closing(stream):
        yield from stream


def _iter_results(
    tasks: Sequence[tuple[Cell, int, int]], workers: int, policy: str, perception: str, trial_fn: TrialFn
) -> Iterator[tuple[int, TrialResult]]:
    """Yield (task index, TrialResult) as trials finish, inline or in a process pool."""
    if workers <= 1:
        for k, (cell, _, seed) in enumerate(tasks):
            try:
                res = trial_fn(cell, seed, policy, perception)
            except Exception as exc:
                raise _noted(exc, cell, seed)
            yield k, res
        return
    # spawn, not fork: MuJoCo GL contexts and torch thread pools are not fork-safe.
    pool = ProcessPoolExecutor(workers, mp_context=get_context("spawn"), initializer=_init_worker, initargs=(os.getpid(),))
    pending: dict[Future, int] = {}
    try:
        for k, (cell, _, seed) in enumerate(tasks):
            pending[pool.submit(trial_fn, cell, seed, policy, perception)] = k
        while pending:
            done, _ = wait(pending, return_when=FIRST_COMPLETED)
            for fut in done:
                k = pending.pop(fut)
                try:
                    res = fut.result()
                except Exception as exc:
                    cell, _, seed = tasks[k]
                    raise _noted(exc, cell, seed)
                yield k, res
    except BaseException:  # KeyboardInterrupt, Terminated, a failed trial, or the consumer closing us
        _stop_pool(pool)
        raise
    pool.shutdown(wait=True)


def run_table1(
    cells: Sequence[Cell],
    trials: int,
    seed: int,
    workers: int,
    policy: str,
    perception: str,
    progress: bool = True,
    *,
    trial_fn: TrialFn = _run_one,
    journal: Journal | None = None,
    ray: Any = None,
) -> list[dict[str, Any]]:
    """Run ``trials`` episodes of every cell and return one summary row per cell.

    Rows come in TABLE1_CELLS order and each row's trials in index order, so the
    output does not depend on which worker finished first. ``trial_fn`` exists for
    tests (it must be picklable when ``workers > 1``). With a ``journal``, the trials
    it holds are taken from it and not run, and each trial that finishes is journaled
    before it counts. With ``ray`` (a connected ``ray`` module, see
    :func:`avsi_gym.distributed.ray_session`) the trials are Ray tasks, at most
    ``workers`` at once (None: as many as the cluster takes).
    A KeyboardInterrupt cancels pending trials, stops the workers and propagates.
    """
    tasks = build_tasks(cells, trials, seed)
    journaled = journal.finished(policy) if journal else {}
    results: list[TrialResult | None] = [journaled.get((cell.key, i)) for cell, i, _ in tasks]
    todo = [k for k, res in enumerate(results) if res is None]
    ok = sum(1 for res in results if res is not None and res.is_success)
    # closing(): stop the pool as soon as we leave, not when the traceback is freed.
    if ray is not None:
        stream = _iter_ray(ray, [tasks[k] for k in todo], workers, policy, perception, trial_fn)
    else:
        stream = _iter_results([tasks[k] for k in todo], max(1, min(workers, len(todo))), policy, perception, trial_fn)
    bar = tqdm(total=len(tasks), initial=len(tasks) - len(todo), desc=f"table1 {policy}", unit="trial", disable=not progress)
    with closing(stream), bar:
        for j, res in stream:
            k = todo[j]
            if journal is not None:
                cell, index, trial_seed_ = tasks[k]
                journal.record(policy, cell, index, trial_seed_, res)
            results[k] = res
            ok += bool(res.is_success)
            bar.set_postfix_str(f"success {ok}/{bar.n + 1}", refresh=False)
            bar.update(1)
    by_cell: dict[Cell, list[TrialResult]] = {c: [] for c in cells}
    for (cell, _, _), res in zip(tasks, results):
        by_cell[cell].append(res)
    order = [c for c in TABLE1_CELLS if c in by_cell] + [c for c in by_cell if c not in TABLE1_CELLS]
    return [{**summarize(c, by_cell[c]), "policy": policy} for c in order]


# --------------------------------------------------------------------------- command line


def parse_cells(spec: str | None) -> list[Cell]:
    """Cells named by ``--cells``: comma-separated keys or key prefixes, in TABLE1_CELLS order.

    ``dilation_screw`` selects its six cells, ``dilation_screw/30deg`` two, a full key one;
    ``None``, ``""`` and ``all`` select every cell. Raises ValueError on unknown names.
    """
    if spec is None or spec.strip() in ("", "all"):
        return list(TABLE1_CELLS)
    chosen: set[Cell] = set()
    unknown: list[str] = []
    for token in (t.strip().strip("/") for t in spec.split(",")):
        if not token:
            continue
        # Match on whole path segments so "dilation" does not select "dilation_only".
        hits = [c for c in TABLE1_CELLS if c.key == token or c.key.startswith(token + "/")]
        if hits:
            chosen.update(hits)
        else:
            unknown.append(token)
    if unknown or not chosen:
        valid = "\n  ".join([*sorted(set(c.experiment for c in TABLE1_CELLS)), *(c.key for c in TABLE1_CELLS)])
        raise ValueError(f"unknown cell(s): {', '.join(unknown) or repr(spec)}; valid cells or prefixes:\n  {valid}")
    return [c for c in TABLE1_CELLS if c in chosen]


def cells_arg(spec: str) -> list[Cell]:
    """argparse type for ``--cells``."""
    try:
        return parse_cells(spec)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None




def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="avsi-eval table1",
        description="Reproduce the paper's Table I in simulation and compare with the paper.",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog="cells: " + ", ".join(c.key for c in TABLE1_CELLS),
    )
    parser.add_argument("--trials", type=positive_int, default=20, help="trials per cell (default: 20, as the paper)")
    parser.add_argument("--seed", type=int, default=0, help="base seed (default: 0)")
    parser.add_argument("--workers", type=positive_int, default=None,
                        help="trials at once: worker processes, 1 runs inline (default: cpu count); with "
                             "--backend ray, Ray tasks at once (default: as many as the cluster's CPUs take)")  # fmt: skip
    add_backend_arguments(parser, "trial")
    parser.add_argument("--cells", type=cells_arg, default=list(TABLE1_CELLS),
                        help="comma-separated cell keys or prefixes, e.g. dilation_screw or "
                             "dilation_screw/30deg/14mm (default: all)")  # fmt: skip
    parser.add_argument("--policy", action="append", default=None,
                        help="'scripted' (default: the paper's controller), 'scripted-rim' (its insertion in the fitted "
                             "rim frame, this project's), 'scripted-tracked' (the paper's, correcting its insertion by the camera "
                             "tool tracker's shunt placement), 'residual' or 'residual_v3' (the shipped models), 'demo:NAME' "
                             "(a hand-written residual of policies.demonstrations: slack_and_arm_offsets, "
                             "slack_and_tool_offset, slack_for_wide_screw, slack_for_wide_shunts, slack_while_straightening) "
                             "or a path to a trained model; repeat it to run several on the same seeds, side by side")  # fmt: skip
    parser.add_argument("--perception", default="unet", choices=("unet", "unet-gray", "oracle"),
                        help="how the rim is perceived (default: unet, the paper's pipeline)")  # fmt: skip
    parser.add_argument("--preset", default="paper", choices=("paper", "robot"),
                        help="paper: the paper's conditions (default); robot: the shunt placed in PSM2's jaw as a "
                             "hand-off leaves it, unknown to the controller (docs/tool_tracking.md)")  # fmt: skip
    parser.add_argument("--reuse", type=Path, action="append", default=[], metavar="TABLE1_JSON",
                        help="take the rows of policies already in this table1.json (same trials, seed, "
                             "perception, preset) instead of running them again, e.g. the scripted baseline; "
                             "repeatable (the first file holding a cell wins)")  # fmt: skip
    parser.add_argument("--out", type=Path, default=Path("results"),
                        help="output folder (default: results/); it keeps the run's journal, so the same "
                             "command run again after an interruption resumes the run")  # fmt: skip
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    return parser


def _version(dist: str) -> str | None:
    try:
        return metadata.version(dist)
    except metadata.PackageNotFoundError:
        return None


def run_config(args: argparse.Namespace, argv: Sequence[str]) -> dict[str, Any]:
    """What is needed to rerun and trust a table: arguments, versions, time."""
    return {
        "argv": list(argv),
        "trials": args.trials,
        "seed": args.seed,
        "workers": args.workers,
        "backend": args.backend,
        "address": args.address,
        "cells": [c.key for c in args.cells],
        "policy": args.policy,
        "perception": args.perception,
        "preset": args.preset,
        "reuse": [str(p) for p in args.reuse],
        "out": str(args.out),
        "controllers": dict(CONTROLLERS),  # which frame each scripted policy name ran in (read_table)
        "versions": {d: _version(d) for d in ("avsi-gym", "mujoco", "gymnasium", "numpy")},
        "python": platform.python_version(),
        "platform": platform.platform(),
        "timestamp": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
    }


def reusable_rows(path: Path, args: argparse.Namespace) -> list[dict[str, Any]]:
    """The rows of ``path`` (a table1.json) for ``args``' policies and cells, each checked.

    Raises ValueError when the file was made with other trials, seed or perception, since
    its rows would not be the same trials, or when a row is not one ``summarize`` could
    have written for this run (``read_table``; its seeds must be this run's trial seeds).
    """
    rows, config = read_table(path)
    for key in ("trials", "seed", "perception", "preset"):
        if config.get(key, "paper" if key == "preset" else None) != getattr(args, key):  # tables before presets: paper
            raise ValueError(f"--reuse {path}: it was run with {key}={config.get(key)!r}, this run asks for {getattr(args, key)!r}")
    wanted = {c.key: c for c in args.cells}
    chosen = []
    for number, row in enumerate(rows, 1):
        cell = wanted.get(row_key(row))
        if row.get("policy", "scripted") not in args.policy or cell is None:
            continue
        if row["seeds"] != [trial_seed(args.seed, cell, i) for i in range(args.trials)]:
            raise ValueError(f"--reuse {path}: {_row_label(number, row)} seeds are not the {args.trials} trial seeds "
                             f"of --seed {args.seed}; it is not a row of this run")  # fmt: skip
        chosen.append(row)
    return chosen


def check_policy(policy: str, cell: Cell) -> None:
    """Load ``policy`` once here, so a missing or unusable model fails before any trial runs."""
    from eval.trial import env_options, make_env, make_policy

    env = make_env(cell, perception="oracle", **env_options(policy))
    try:
        make_policy(policy, env, cell.experiment)
    finally:
        env.close()


class Terminated(BaseException):
    """SIGTERM, raised in the main thread as KeyboardInterrupt is for SIGINT, so that the
    same clean-up (stop the pool, end the workers) runs. BaseException: trial code that
    catches Exception must not swallow it."""


@contextmanager
def _sigterm_raises() -> Iterator[None]:
    """Turn SIGTERM into Terminated for the block (only the main thread can set handlers)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def handler(signum: int, frame: object) -> None:
        raise Terminated(signum)

    previous = signal.signal(signal.SIGTERM, handler)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


def _error(message: str) -> None:
    print(f"avsi-eval table1: error: {message}", file=sys.stderr)


def _check_policies(args: argparse.Namespace) -> str | None:
    """The first policy that cannot be loaded, as an error message; None when all load."""
    for policy in args.policy:
        if policy != "scripted":
            from policies.loading import PolicyLoadError

            try:
                check_policy(policy, args.cells[0])
            except (FileNotFoundError, PolicyLoadError) as exc:
                return str(exc)
    return None


def _run_policies(args: argparse.Namespace, reused: list[dict[str, Any]], journal: Journal,
                  ray: Any = None) -> list[dict[str, Any]]:  # fmt: skip
    """Every policy's rows in ``args.cells`` order: taken from ``reused``, else run (resumed from ``journal``)."""
    done = {(r.get("policy", "scripted"), row_key(r)) for r in reused}
    rows = []
    for policy in args.policy:
        todo = [c for c in args.cells if (policy, c.key) not in done]
        ran = run_table1(todo, args.trials, args.seed, args.workers, policy, args.perception,
                         progress=not args.no_progress, journal=journal, ray=ray,
                         trial_fn=functools.partial(_run_one, preset=args.preset)) if todo else []  # fmt: skip
        mine = {row_key(r): r for r in [*ran, *reversed(reused)] if r.get("policy", "scripted") == policy}
        rows += [mine[c.key] for c in args.cells]
    return rows


def _resume_note(journal: Journal, args: argparse.Namespace, reused: list[dict[str, Any]]) -> str | None:
    """"resuming ...: 7 of 12 trials already finished" when the journal holds trials of this run."""
    done = {(r.get("policy", "scripted"), row_key(r)) for r in reused}
    total = sum(args.trials for p in args.policy for c in args.cells if (p, c.key) not in done)
    kept = sum(1 for p, key, _ in journal.entries if (p, key) not in done)
    if not kept:
        return None
    return f"resuming {journal.path}: {kept} of {total} trials already finished, {total - kept} to run"


def _run_journaled(args: argparse.Namespace, argv: Sequence[str], reused: list[dict[str, Any]], config: dict[str, Any],
                   ray: Any = None) -> int:  # fmt: skip
    """Open (or resume) the journal, run what it lacks, publish; the caller holds --out's lock."""
    identity = run_identity(args.policy, args.cells, args.seed, args.trials, args.perception, args.preset)
    try:
        journal = Journal.open(args.out, identity, argv)
    except (JournalError, OutError) as exc:
        _error(str(exc))
        return 2
    except JournalWriteError as exc:
        _error(f"{exc}; nothing ran")
        return 1
    resume = f"rerun the same command to resume: the finished trials are in {journal.path}"
    try:
        for note in [*journal.notes, _resume_note(journal, args, reused)]:
            if note:
                print(note, file=sys.stderr)
        rows = _run_policies(args, reused, journal, ray)
        config["journal"] = {"path": journal.path.name, "trials_journaled": len(journal.entries)}
        publish(rows, config, args.out)
    except KeyboardInterrupt:
        print(f"\ninterrupted: pending trials cancelled; {resume}", file=sys.stderr)
        return 130
    except Terminated:
        print(f"\nterminated (SIGTERM): pending trials cancelled; {resume}", file=sys.stderr)
        return 128 + signal.SIGTERM
    except JournalWriteError as exc:
        _error(f"{exc}; the trials journaled before it are safe. Free space, then {resume}")
        return 1
    except OSError as exc:  # writing the outputs
        _error(f"cannot write the outputs to {args.out}: {exc}; no trial is lost: {resume}")
        return 1
    finally:
        journal.close()
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    """``avsi-eval table1``: run (resuming from --out's journal), write outputs, print the Markdown table."""
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = build_parser()
    args = parser.parse_args(argv)
    check_backend_arguments(parser, args)
    args.policy = list(dict.fromkeys(args.policy or ["scripted"]))
    if args.backend == "local" and args.workers is None:
        args.workers = os.cpu_count() or 1
    config = run_config(args, argv)
    try:
        reused = [row for path in args.reuse for row in reusable_rows(path, args)]
        prepare_out(args.out)  # before any trial: a bad --out must not cost the run
    except (ValueError, OutError) as exc:
        _error(str(exc))
        return 2
    problem = _check_policies(args)
    if problem:
        _error(problem)
        return 2
    with _sigterm_raises():
        try:
            with locked_out(args.out, "avsi-eval table1"):
                if args.backend == "local":
                    return _run_journaled(args, argv, reused, config)
                with ray_session(args.address, num_cpus=args.workers) as ray:
                    return _run_journaled(args, argv, reused, config, ray)
        except (OutError, RayUnavailable) as exc:
            _error(str(exc))
            return 2
        except Terminated:  # before the journal was open: nothing ran
            return 128 + signal.SIGTERM


if __name__ == "__main__":
    raise SystemExit(main())
