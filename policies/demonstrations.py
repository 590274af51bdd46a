"""Hand-written residuals: demonstrations a learning agent can start from.

A demonstration maps the residual observation
(:func:`policies.residual.residual_observation`) to a residual action, with the
``predict`` of an SB3 model, so ``avsi-eval`` can run one and ``avsi-train`` can
learn from one: its ``demo_policy`` setting runs a share of the warm-up episodes
with it (into the replay buffer) and, with ``bc_steps``, pre-trains the actor to
imitate it before SAC or TD3 learns on (see ``train/residual.py``).

    from policies.demonstrations import make_demonstration
    demo = make_demonstration("slack_while_straightening", env.get_wrapper_attr("residual_config")())
    action, _ = demo.predict(obs)

Each rule also names the residual it was measured on (its ``MEASURED_ON``), so
``avsi-eval table1 --policy demo:slack_while_straightening`` runs it on Table I
like a trained model (``policies.loading``).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
from gymnasium import spaces

from avsi_gym.envs.observation import OBS_DIM, OBS_LAYOUT, STAGES
from avsi_gym.motion import ARM_ACTION_DIM
from policies.residual import residual_observation_space

PSM1_X = 0
"""Action index of PSM1's world-x translation (the rim arm's pull axis)."""
INSERTION_STAGE = OBS_LAYOUT["stage"][0] + STAGES.index("insertion")
"""Observation index of the one-hot stage entry for the insertion."""


class SlackWhileStraightening:
    """Give the rim more slack while PSM2 straightens the shunt in the lumen.

    Why: at 14 mm the rim slips out of PSM1's jaw in the insertion's "straighten"
    phase, when PSM1's load peaks at 5-7 N against the jaw's 7 N. The scripted
    controller already eases PSM1 back along world -x then (its ``relax_fraction``,
    0.35 of the pull); easing it further (0.55) removes most of those slips
    (``docs/scripted-variants/relax055.json``). This rule does the same as a
    residual: ``push`` on PSM1's x while the scripted PSM1 x command (in the
    observation) is below ``threshold``, in the insertion stage, and 0 otherwise.

    It needs an accumulating residual (``accumulate=True``) on PSM1's x: a per-step
    residual is steered back out by the controller, so the push would move the
    rim arm by a fraction of a millimetre.
    """

    MEASURED_ON: dict[str, Any] = {
        "task": "insertion",
        "alpha": [0.15] + [0.0] * (2 * ARM_ACTION_DIM - 1),  # PSM1 x: up to 3.75 mm/s more
        "action_dims": [PSM1_X],
        "accumulate": True,
        "observe_forces": False,
    }
    """The residual settings (``ResidualWrapper.residual_config()`` keys) the rule runs on in
    ``avsi-eval``: those its measurements in the README were made with."""

    def __init__(self, action_dims: Sequence[int], push: float = -1.0, threshold: float = -0.05) -> None:
        dims = [int(d) for d in action_dims]
        if PSM1_X not in dims:
            raise ValueError(f"slack_while_straightening drives PSM1's x (action {PSM1_X}); the residual acts on {dims}")
        if not -1.0 <= push <= 1.0:
            raise ValueError(f"push must lie in [-1, 1], got {push}")
        self.n_action = len(dims)
        self.index = dims.index(PSM1_X)
        self.push, self.threshold = float(push), float(threshold)
        self.action_space = spaces.Box(-1.0, 1.0, shape=(self.n_action,), dtype=np.float32)
        self.observation_space: spaces.Box | None = None  # known once the residual is (from_residual_config)

    @classmethod
    def from_residual_config(cls, config: dict[str, Any], **kwargs: Any) -> "SlackWhileStraightening":
        """The rule for a residual env of this ``ResidualWrapper.residual_config()``."""
        if config.get("task") not in ("insertion", "full") or not config.get("accumulate"):
            raise ValueError("slack_while_straightening needs an insertion or full-task residual with accumulate=True "
                             f"(got task {config.get('task')!r}, accumulate={config.get('accumulate')})")  # fmt: skip
        rule = cls(config["action_dims"], **kwargs)
        rule.observation_space = residual_observation_space(2 * ARM_ACTION_DIM, bool(config.get("observe_forces")), True)
        return rule

    def predict(self, observation: np.ndarray, state: Any = None, episode_start: Any = None,
                deterministic: bool = True) -> tuple[np.ndarray, Any]:  # fmt: skip
        """The residual for one observation or a batch (rows); SB3's signature."""
        obs = np.array(observation, dtype=np.float64, ndmin=2)
        straightening = (obs[:, INSERTION_STAGE] > 0.5) & (obs[:, OBS_DIM + PSM1_X] < self.threshold)
        action = np.zeros((len(obs), self.n_action), dtype=np.float32)
        action[:, self.index] = np.where(straightening, self.push, 0.0)
        return (action[0] if np.ndim(observation) == 1 else action), state


DEMONSTRATIONS = {"slack_while_straightening": SlackWhileStraightening}
"""Demonstration rules by the name ``avsi-train``'s ``demo_policy`` gives."""

def make_demonstration(name: str, residual_config: dict[str, Any]):
    """The demonstration ``name`` for a residual env of this ``residual_config``."""
    if name not in DEMONSTRATIONS:
        raise ValueError(f"unknown demo_policy {name!r}; known: {', '.join(DEMONSTRATIONS)}")
    return DEMONSTRATIONS[name].from_residual_config(residual_config)


def demonstration_policy(name: str) -> tuple[SlackWhileStraightening, dict[str, Any]]:
    """The rule ``name`` and its residual metadata (its ``MEASURED_ON``), as a trained model
    and its ``best_model.json`` would be: what ``policies.loading`` wraps for ``avsi-eval``."""
    if name not in DEMONSTRATIONS:
        raise ValueError(f"unknown demonstration {name!r}; known: {', '.join(DEMONSTRATIONS)}")
    residual = DEMONSTRATIONS[name].MEASURED_ON
    return make_demonstration(name, residual), {"residual": residual}


__all__ = ["DEMONSTRATIONS", "SlackWhileStraightening", "demonstration_policy", "make_demonstration"]
