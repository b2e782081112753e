"""Warp kernels of warpmuscle, imported as ``warpmuscle.kernels`` (setuptools package-dir mapping).

Each module holds ``@wp.kernel`` functions named with a verb (``eval_``, ``apply_``, ``solve_``)
and one host launcher per kernel. Warp's start-up banner is silenced unless
``WARPMUSCLE_WARP_VERBOSE=1``.
"""

import os

import warp as wp

if not os.environ.get("WARPMUSCLE_WARP_VERBOSE"):
    if hasattr(wp, "LOG_WARNING"):  # Warp >= 1.10: a log level
        wp.config.log_level = wp.LOG_WARNING
    else:
        wp.config.quiet = True
