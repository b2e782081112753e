"""Warp kernels of warpmuscle, imported as ``warpmuscle.kernels`` (setuptools package-dir mapping).

Each module holds ``@wp.kernel`` functions named with a verb (``eval_``, ``apply_``, ``solve_``)
and one host launcher per kernel. Warp's start-up banner, and its native warning that a machine
without a GPU has no CUDA driver (printed on every command, even with ``--device cpu``), are
silenced unless ``WARPMUSCLE_WARP_VERBOSE=1``; anything else Warp prints at start-up is kept, and
``--device cuda`` without a usable GPU is refused with its own message (``config.check_device``).
"""

import os
import sys

import warp as wp

_NO_DRIVER = "Could not find or load the NVIDIA CUDA driver"


def _init_without_driver_warning() -> None:
    """``wp.init()`` with the native stderr captured, the no-CUDA-driver line dropped and anything
    else written back (where stderr is no real file, e.g. captured by pytest, a plain init)."""
    import tempfile

    try:
        fd = sys.stderr.fileno()
    except (AttributeError, ValueError, OSError):
        wp.init()
        return
    sys.stderr.flush()
    saved = os.dup(fd)
    try:
        with tempfile.TemporaryFile() as tmp:
            os.dup2(tmp.fileno(), fd)
            try:
                wp.init()
            finally:
                os.dup2(saved, fd)
            tmp.seek(0)
            text = tmp.read().decode("utf-8", "replace")
    finally:
        os.close(saved)
    kept = "".join(ln for ln in text.splitlines(keepends=True) if _NO_DRIVER not in ln)
    if kept:
        sys.stderr.write(kept)


if not os.environ.get("WARPMUSCLE_WARP_VERBOSE"):
    if hasattr(wp, "LOG_WARNING"):  # Warp >= 1.10: a log level
        wp.config.log_level = wp.LOG_WARNING
    else:
        wp.config.quiet = True
    _init_without_driver_warning()
