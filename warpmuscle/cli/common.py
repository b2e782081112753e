"""Small helpers the command modules share."""

from __future__ import annotations

import argparse
import os
import sys

__all__ = ["command_line", "key_value", "positive_int", "check_writable", "check_method", "FIGURE_FORMATS",
           "check_figure_path"]

#: figure file types matplotlib writes without extra packages
FIGURE_FORMATS = ("png", "pdf", "svg", "jpg", "jpeg", "eps", "ps", "tif", "tiff", "webp")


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


def check_writable(path: str, kind: str | None = None) -> None:
    """An output file path must be writable (``kind``: it may only replace a file of that kind)."""
    from ..paths import check_output_path

    check_output_path(path, kind=kind)


def check_figure_path(path: str) -> None:
    """A figure path must be writable and end in a format matplotlib writes."""
    from ..errors import WarpMuscleError, suggest

    ext = os.path.splitext(path)[1].lower().lstrip(".")
    if ext not in FIGURE_FORMATS:
        raise WarpMuscleError(f"{path}: cannot write a figure as '.{ext}'{suggest(ext, FIGURE_FORMATS)}; use one of "
                              + ", ".join("." + f for f in FIGURE_FORMATS))
    check_writable(path)


def check_method(method: str) -> None:
    """A moment-arm method name must be one the tables have."""
    from .. import lines as L
    from ..errors import WarpMuscleError, suggest

    if method not in L.MOMENT_ARM_METHODS:
        raise WarpMuscleError(f"--method {method!r}: must be one of {', '.join(L.MOMENT_ARM_METHODS)}"
                              f"{suggest(str(method), L.MOMENT_ARM_METHODS)}")
