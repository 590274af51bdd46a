"""The paper's Table I as data, keyed by ``Cell.key`` (see ``shared/notes/paper.md``).

Every cell of the paper was run 20 times on the dVRK. ``avg_trial_time_s`` is the
paper's average over all 20 trials (it is given even for cells with 0 successes),
so the simulator's figure is averaged over all trials too.
"""

from __future__ import annotations

from typing import Any

PAPER_ATTEMPTS = 20


def _row(successes: int, avg_trial_time_s: float, d: int, s: int) -> dict[str, Any]:
    """One paper row; checks that successes and failures add up to the attempts."""
    assert successes + d + s == PAPER_ATTEMPTS, "paper row does not add up to 20 trials"
    return {
        "successes": successes,
        "attempts": PAPER_ATTEMPTS,
        "success_rate": successes / PAPER_ATTEMPTS,
        "avg_trial_time_s": avg_trial_time_s,
        "failures": {"D": d, "S": s},
    }


# Keys must match eval.trial.Cell.key exactly; tests check that every TABLE1_CELLS key is here.
PAPER_TABLE1: dict[str, dict[str, Any]] = {
    "no_dilation/0deg/8mm": _row(20, 9.0, 0, 0),
    "no_dilation/0deg/14mm": _row(0, 10.1, 0, 20),
    "dilation_only/0deg/8mm": _row(19, 13.7, 1, 0),
    "dilation_only/0deg/14mm": _row(1, 13.9, 0, 19),
    "dilation_screw/0deg/8mm": _row(19, 14.5, 0, 1),
    "dilation_screw/0deg/14mm": _row(16, 14.4, 0, 4),
    "dilation_screw/15deg/8mm": _row(18, 15.0, 1, 1),
    "dilation_screw/15deg/14mm": _row(18, 14.7, 0, 2),
    "dilation_screw/30deg/8mm": _row(17, 13.8, 1, 2),
    "dilation_screw/30deg/14mm": _row(10, 14.8, 0, 10),
}

# Human-readable experiment names, as the paper's Table I prints them.
EXPERIMENT_LABELS: dict[str, str] = {
    "no_dilation": "No dilation",
    "dilation_only": "Dilation only (no screw)",
    "dilation_screw": "Dilation + screw",
}
