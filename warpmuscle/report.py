"""``warpmuscle report``: metrics of a run file as CSV and Markdown, a heatmap, and per muscle and
joint a figure in the thesis's Appendix A style."""

from __future__ import annotations

import csv
import os

import numpy as np

from .errors import WarpMuscleError

__all__ = ["read_metrics", "write_report"]


def read_metrics(h5) -> list[dict]:
    arr = h5["metrics"][()]
    rows = []
    for r in arr:
        d = {}
        for name in arr.dtype.names:
            v = r[name]
            d[name] = v.decode() if isinstance(v, bytes) else v.item()
        rows.append(d)
    return rows


def write_report(path: str, out: str, method: str = "fd_poly") -> list[str]:
    """Write the report files into folder ``out``; returns their paths."""
    import h5py

    from .plots import plot_metrics_heatmap, plot_muscle_joint

    if not os.path.isfile(path):
        raise WarpMuscleError(f"{path}: file not found")
    from .sweep import is_sweep_file, write_sweep_report

    if is_sweep_file(path):
        return write_sweep_report(path, out, method=method)
    try:
        h5 = h5py.File(path, "r")
    except OSError as exc:
        raise WarpMuscleError(f"{path}: not a readable HDF5 file ({exc})") from None
    os.makedirs(out, exist_ok=True)
    files = []
    with h5:
        if h5.attrs.get("format") != "warpmuscle-run":
            raise WarpMuscleError(f"{path}: not a warpmuscle run file (format {h5.attrs.get('format')!r})")
        rows = read_metrics(h5)
        cols = list(rows[0]) if rows else []
        p = os.path.join(out, "metrics.csv")
        with open(p, "w", newline="") as fh:
            w = csv.DictWriter(fh, fieldnames=cols)
            w.writeheader()
            w.writerows(rows)
        files.append(p)
        p = os.path.join(out, "metrics.md")
        with open(p, "w") as fh:
            fh.write(f"# Moment-arm metrics: {h5.attrs.get('scene', '')}\n\n")
            fh.write(f"{h5.attrs.get('sign_convention', '')}. Errors against the fibres' mean moment arm by the "
                     "same method; `in_range`: fraction of frames inside the fibres' range.\n\n")
            show = ["muscle", "joint", "line", "method", "rms_cm", "std_cm", "in_range", "max_jump_cm"]
            fh.write("| " + " | ".join(show) + " |\n|" + "---|" * len(show) + "\n")
            for r in rows:
                fh.write("| " + " | ".join(f"{r[c]:.3f}" if isinstance(r[c], float) else str(r[c]) for c in show) + " |\n")
        files.append(p)
        if rows:
            p = os.path.join(out, f"rms_heatmap_{method}.png")
            plot_metrics_heatmap(rows, method).savefig(p, dpi=110)
            files.append(p)
        for muscle in h5["muscles"]:
            for joint in h5["muscles"][muscle]:
                p = os.path.join(out, f"{muscle}_{joint}.png")
                plot_muscle_joint(h5["muscles"][muscle][joint], muscle, joint).savefig(p, dpi=90)
                files.append(p)
    return files
