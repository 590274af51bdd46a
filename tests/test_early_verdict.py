"""``early_verdict`` (issue 27): the final retract and settle ends once the verdict is decided, with
the same ``is_success`` and ``failure_mode`` as the full settle, and the episode before it unchanged.

Each case is one seeded trial run twice, early verdict on and off (oracle perception, about 3 s a
trial), chosen to end by each of the rules: the scene at rest (a seated shunt, a shunt resting
partly outside), the shunt out of the vessel's reach (thrown onto the table) and a dilation failure
(decided at the release). docs/simulation.md has the Table I comparison trial for trial.
"""

from __future__ import annotations

import gymnasium as gym
import pytest

import avsi_gym  # noqa: F401
from avsi_gym.envs.base import EARLY_VERDICT_WINDOW_S
from eval.trial import Cell, make_env, make_policy, run_episode, trial_seed

BASE_SEED = 10
CASES = [
    # (cell, trial index, the rule that ends its retract early, its verdict)
    (Cell("dilation_screw", 0, 8), 0, "at rest", None),
    (Cell("dilation_only", 0, 14), 1, "at rest", "S"),
    (Cell("no_dilation", 0, 14), 1, "out of reach", "S"),
    (Cell("dilation_screw", 0, 14), 1, "dilation failure", "D"),
]


def _trial(cell: Cell, index: int, early_verdict: bool) -> tuple[dict, int]:
    env = make_env(cell, "oracle", early_verdict=early_verdict)
    try:
        return run_episode(env, make_policy("scripted", env, cell.experiment), trial_seed(BASE_SEED, cell, index))
    finally:
        env.close()


@pytest.mark.parametrize("cell, index, rule, mode", CASES, ids=[f"{c.key}#{i}" for c, i, *_ in CASES])
def test_the_early_verdict_is_the_full_settles(cell, index, rule, mode):
    early, early_steps = _trial(cell, index, early_verdict=True)
    full, full_steps = _trial(cell, index, early_verdict=False)
    # The outcome, trial for trial.
    assert (early["is_success"], early["failure_mode"]) == (full["is_success"], full["failure_mode"]) == (mode is None, mode)
    assert early["outcome"]["verdict_rule"] == rule and full["outcome"]["verdict_rule"] == "full settle"
    # The episode up to the release is the same: same steps, same grasp events.
    assert early_steps == full_steps and early["events"] == full["events"]
    # Only the retract and settle is shorter; the full one is lift, home and 0.5 s of settle.
    saved = full["trial_time_s"] - early["trial_time_s"]
    assert saved == pytest.approx(full["outcome"]["retract_s"] - early["outcome"]["retract_s"], abs=1e-9)
    assert full["outcome"]["retract_s"] > 2.0 and saved > 1.0
    if rule == "dilation failure":
        assert early["outcome"]["retract_s"] == 0.0  # decided at the release: no retract at all
    elif rule == "at rest":
        assert early["outcome"]["retract_s"] >= EARLY_VERDICT_WINDOW_S  # it must have stayed put that long
    if mode != "D":  # the enclosure is judged on a scene that no longer changes it
        assert (early["outcome"]["enclosed_fraction"] == 1.0) == (full["outcome"]["enclosed_fraction"] == 1.0)


def test_early_verdict_is_an_argument_checked_like_the_others():
    assert gym.make("AVSI/ShuntInsertion-v0", perception="oracle").unwrapped.early_verdict is True
    assert gym.make("AVSI/Insertion-v0", perception="oracle", early_verdict=False).unwrapped.early_verdict is False
    with pytest.raises(TypeError, match="early_verdict"):
        gym.make("AVSI/ShuntInsertion-v0", perception="oracle", early_verdict="no")
    with pytest.raises(ValueError, match="early_verdict"):  # Dilation-v0 judges at once: nothing to run in full
        gym.make("AVSI/Dilation-v0", perception="oracle", early_verdict=False)
