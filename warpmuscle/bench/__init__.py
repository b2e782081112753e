"""The benchmark harness behind ``warpmuscle bench``: throughput, accuracy against speed, stability
and scaling. Each part returns a JSON-able dict (with the machine, device, versions and command)
and writes PNG charts; ``benchmarks/`` holds thin scripts and the measured figures."""

from __future__ import annotations

import json
import os
import platform
import sys

__all__ = ["machine_info", "save_json"]


def machine_info(device: str = "cpu") -> dict:
    """Machine, device and package versions, and the command line, for every figure."""
    from ..h5.common import git_revision, package_versions

    return {"platform": platform.platform(), "processor": platform.processor() or platform.machine(),
            "cpu_count": os.cpu_count(), "device": device, "versions": package_versions(),
            "git_revision": git_revision(), "command": " ".join(sys.argv),
            "note": "Warp CPU kernels run on one thread"}


def save_json(obj: dict, path: str) -> None:
    import numpy as np

    def default(o):
        if isinstance(o, np.ndarray):
            return o.tolist()
        if isinstance(o, np.generic):
            return o.item()
        return str(o)

    with open(path, "w") as fh:
        json.dump(obj, fh, indent=2, default=default)
