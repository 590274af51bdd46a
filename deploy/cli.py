"""``avsi-dvrk``: check a dVRK set-up, run a trial on it, replay a run, serve a simulated dVRK."""

from __future__ import annotations

import sys
from collections.abc import Sequence

from avsi_gym.cli import dispatch

SUBCOMMANDS = {
    "check": ("avsi_gym.dvrk.check", "connect and report arms, camera and calibration; moves nothing"),
    "run": ("deploy.run", "one trial: camera -> perception -> policy -> safety layer -> arms"),
    "replay": ("avsi_gym.dvrk.replay", "summarise a run folder and draw its overview image"),
    "sim-server": ("avsi_gym.dvrk.sim_server", "serve PSM1, PSM2 and a camera from the MuJoCo simulator"),
}


def main(argv: Sequence[str] | None = None) -> int:
    return dispatch("avsi-dvrk", __doc__, SUBCOMMANDS, sys.argv[1:] if argv is None else argv)


if __name__ == "__main__":
    sys.exit(main())
