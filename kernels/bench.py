"""Kernels of the benchmarks (not the simulator): the STREAM-like triad that measures the device's
memory bandwidth, with its launcher."""

from __future__ import annotations

import warp as wp

from .launch import launch

wp.set_module_options({"enable_backward": False})

__all__ = ["eval_triad", "launch_eval_triad"]


@wp.kernel
def eval_triad(
    # State in:
    b: wp.array(dtype=float),
    c: wp.array(dtype=float),
    # Control:
    scale: float,
    # Out:
    a_out: wp.array(dtype=float),
):
    """a = b + s c (STREAM triad): 3 x 4 B of traffic per element."""
    i = wp.tid()
    a_out[i] = b[i] + scale * c[i]


def launch_eval_triad(a_out, b, c, scale: float, device) -> None:
    """``a_out = b + scale * c`` over the whole arrays on ``device``."""
    launch(eval_triad, a_out.shape[0], device, b=b, c=c, scale=float(scale), a_out=a_out)
