"""Keyword launches: every kernel argument is passed by its name, so two same-typed arrays cannot
be swapped silently (``wp.launch`` itself takes a positional list)."""

from __future__ import annotations

import warp as wp

__all__ = ["launch", "kernel_args"]

_ARGS: dict = {}


def kernel_args(kernel) -> tuple:
    """The kernel's parameter names, in order."""
    names = _ARGS.get(id(kernel))
    if names is None:
        names = tuple(a.label for a in kernel.adj.args)
        _ARGS[id(kernel)] = names
    return names


def launch(kernel, dim, device, **args) -> None:
    """``wp.launch(kernel, dim, inputs=[args[name] for each parameter])``; a missing or unknown name
    is a TypeError naming it."""
    names = kernel_args(kernel)
    if len(args) != len(names) or any(n not in args for n in names):
        missing = [n for n in names if n not in args]
        extra = [n for n in args if n not in names]
        raise TypeError(f"{kernel.key}: missing arguments {missing}, unknown arguments {extra}")
    wp.launch(kernel, dim=dim, inputs=[args[n] for n in names], device=device)
