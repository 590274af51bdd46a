"""The residual models shipped in ``policies/weights``, by name (no heavy imports: command lines list them).

One naming scheme: a shipped model's name is its file's stem (``residual`` is
``policies/weights/residual.zip``, metadata in ``residual.json``; ``MANIFEST.json`` lists both
with their SHA-256). Each one's recipe is ``train/hyperparams/<name>.yml``.
"""

from __future__ import annotations

from pathlib import Path

WEIGHTS = Path(__file__).with_name("weights")
"""The folder of the shipped models, their metadata and ``MANIFEST.json``."""

SHIPPED_MODELS: dict[str, Path] = {
    "residual": WEIGHTS / "residual.zip",
    "residual_v3": WEIGHTS / "residual_v3.zip",
}
"""Names of the models shipped with the package -> their files: ``residual``, SAC's actor cloned
from ``policies.demonstrations``' rule ``slack_and_arm_offsets`` on the whole task (both arms' paths
moved by minus their calibration errors as the camera tool tracker measures them,
``observe_tool_offset`` and ``observe_jaw_offset``, and the slack for a wide shunt's screw on PSM1's
path; dilation + screw only, ``act_in``; its controller corrects by the tracked shunt placement;
README "Policies"), and ``residual_v3``, cloned from
``slack_for_wide_screw`` (PSM1's path, the controller's plan observed)."""
DVRK_MODELS = ("residual", "residual_v3")
"""The shipped models a dVRK can run: they observe what its arms and camera measure (``residual``
the camera tool tracker's offsets: an env's ``tool_tracking="network"``, a dVRK run's
``DvrkToolTracker``; in an env with the default ``tool_tracking="renderer"`` the same sensors are the
simulator's privileged render-and-compare)."""

FORMER_FILES: dict[str, str] = {"residual_arm_sac": "residual", "residual_screw_sac": "residual_v3"}
"""Earlier file stems of the shipped models -> their names: a path to the old file in
``policies/weights`` loads the renamed one (with its metadata)."""
RETIRED_MODELS = ("residual_v0", "residual_v1", "residual_v2", "residual_v4")
"""Names of earlier shipped models whose files were removed (``docs/history/residual.md`` records them)."""


def recipe(name: str) -> Path:
    """The hyperparameter file a shipped model was trained with."""
    return Path(__file__).parents[1] / "train" / "hyperparams" / f"{name}.yml"


__all__ = ["DVRK_MODELS", "FORMER_FILES", "RETIRED_MODELS", "SHIPPED_MODELS", "WEIGHTS", "recipe"]
