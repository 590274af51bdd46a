"""Command-line plumbing shared by ``avsi-eval``, ``avsi-train``, ``avsi-data`` and ``avsi-bench``:
the ``<prog> <subcommand> [args]`` dispatcher and argparse value types.

Each subcommand is a module with ``main(argv) -> int``; it is imported only when
chosen, so ``--help`` stays fast and one broken tool does not break the others.
"""

from __future__ import annotations

import argparse
import importlib
from collections.abc import Mapping, Sequence


def build_parser(prog: str, description: str, subcommands: Mapping[str, tuple[str, str]]) -> argparse.ArgumentParser:
    """A parser of the subcommand name alone; ``subcommands`` maps name -> (module, one-line help)."""
    width = max(map(len, subcommands), default=0)
    listing = "\n".join(f"  {name:<{width}}  {text}" for name, (_, text) in subcommands.items())
    parser = argparse.ArgumentParser(
        prog=prog,
        description=description,
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog=f"subcommands:\n{listing}\n\nrun '{prog} <subcommand> --help' for its options",
    )
    parser.add_argument("subcommand", choices=subcommands, metavar="subcommand", help=", ".join(subcommands))
    return parser


def dispatch(prog: str, description: str, subcommands: Mapping[str, tuple[str, str]], argv: Sequence[str]) -> int:
    """Parse only the subcommand name; everything after it goes to that module's ``main``."""
    argv = list(argv)
    # Only argv[:1] so that e.g. 'table1 --help' reaches table1's own parser.
    args = build_parser(prog, description, subcommands).parse_args(argv[:1])
    module = importlib.import_module(subcommands[args.subcommand][0])
    return int(module.main(argv[1:]) or 0)


def non_negative_int(text: str) -> int:
    value = int(text)
    if value < 0:
        raise argparse.ArgumentTypeError(f"must be >= 0, got {value}")
    return value


def positive_int(text: str) -> int:
    value = int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1, got {value}")
    return value


def positive_float(text: str) -> float:
    value = float(text)
    if not value > 0:
        raise argparse.ArgumentTypeError(f"must be > 0, got {value}")
    return value
