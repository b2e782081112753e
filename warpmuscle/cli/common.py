"""Small helpers the command modules share."""

from __future__ import annotations

import argparse
import sys

__all__ = ["command_line", "key_value", "positive_int", "check_writable"]


def command_line() -> list:
    """The command as typed (stored in output files)."""
    return ["warpmuscle"] + sys.argv[1:]


def key_value(text: str):
    """argparse type of ``--set`` on ``preprocess``: ``key=value`` -> (key, value)."""
    key, sep, value = text.partition("=")
    if not sep or not key:
        raise argparse.ArgumentTypeError(f"expected key=value, got {text!r}")
    return key.strip().replace("-", "_"), value.strip()


def positive_int(text: str) -> int:
    try:
        n = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be an integer, got {text!r}") from None
    if n < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1, got {n}")
    return n


def check_writable(path: str) -> None:
    from ..h5.common import check_output_path

    check_output_path(path)
