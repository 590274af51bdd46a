"""``avsi-eval <subcommand> [args]``: one entry point for the evaluation tools.

Each subcommand is a module with ``main(argv) -> int``; it is imported only when
chosen, so ``avsi-eval --help`` stays fast and one broken tool does not break the others.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Sequence

# name -> (module, one-line help)
SUBCOMMANDS: dict[str, tuple[str, str]] = {
    "table1": ("eval.table1", "reproduce the paper's Table I in simulation and compare"),
    "video": ("eval.video", "record a video of one trial"),
}


def build_parser() -> argparse.ArgumentParser:
    listing = "\n".join(f"  {name:<8} {text}" for name, (_, text) in SUBCOMMANDS.items())
    parser = argparse.ArgumentParser(
        prog="avsi-eval",
        description="Evaluation tools of avsi-gym.",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog=f"subcommands:\n{listing}\n\nrun 'avsi-eval <subcommand> --help' for its options",
    )
    parser.add_argument("subcommand", choices=SUBCOMMANDS, metavar="subcommand", help=", ".join(SUBCOMMANDS))
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Parse only the subcommand name here; everything after it belongs to the subcommand."""
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = build_parser()
    # Only argv[:1] so that e.g. 'table1 --help' reaches table1's own parser.
    args = parser.parse_args(argv[:1])
    module = importlib.import_module(SUBCOMMANDS[args.subcommand][0])
    return int(module.main(argv[1:]) or 0)


if __name__ == "__main__":
    raise SystemExit(main())
