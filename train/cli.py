"""``avsi-train <subcommand> [args]``: one entry point for the training tools.

Each subcommand is a module with ``main(argv) -> int``, imported only when chosen
(``avsi_gym.cli``).
"""

from __future__ import annotations

import sys
from collections.abc import Sequence

from avsi_gym.cli import dispatch

# name -> (module, one-line help)
SUBCOMMANDS: dict[str, tuple[str, str]] = {
    "segmentation": ("train.segmentation", "train the rim segmentation U-Net on LUV-labelled renders"),
    "residual": ("train.residual", "residual RL (SAC/TD3/PPO) on top of the scripted controller"),
    "sweep": ("train.sweep", "several seeds and recipes of 'residual', here or on a Ray cluster, summarised together"),
}


def main(argv: Sequence[str] | None = None) -> int:
    return dispatch("avsi-train", "Training tools of avsi-gym.", SUBCOMMANDS, sys.argv[1:] if argv is None else argv)


if __name__ == "__main__":
    raise SystemExit(main())
