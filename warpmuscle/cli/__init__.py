"""The ``warpmuscle`` command line: one module per command, each with ``add_parser(subparsers)``
(which registers the command and its handler) and ``handle(args) -> exit status``."""

from __future__ import annotations

import argparse
import sys

from .. import __version__
from ..errors import WarpMuscleError
from . import bench, preprocess, report, run, scene, sweep

__all__ = ["main", "build_parser", "COMMANDS"]

#: the command modules, in the order ``warpmuscle --help`` lists them
COMMANDS = (preprocess, run, report, bench, scene, sweep)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="warpmuscle", description="The warpmuscle command line.")
    p.add_argument("--version", action="version", version=f"warpmuscle {__version__}")
    sub = p.add_subparsers(dest="command", metavar="COMMAND")
    for module in COMMANDS:
        module.add_parser(sub)
    return p


def main(argv=None) -> int:
    """Run the command line; returns the exit status (0 ok, 1 a run finished with failures or
    divergence, 2 bad input, 130 interrupted)."""
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    try:
        return int(args.func(args) or 0)
    except WarpMuscleError as exc:
        print(f"warpmuscle: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("warpmuscle: interrupted", file=sys.stderr)
        return 130
