"""``warpmuscle report``: of a run file, the metrics as CSV and Markdown, a heatmap, and per muscle and
sweep a figure in the thesis's Appendix A style; of a sweep file, the cells as CSV and Markdown and
the speed-accuracy figure."""

from __future__ import annotations

import csv
import json
import os

import numpy as np

from .errors import GridError
from .h5.common import text
from .h5.grid import cell_moment_arms, is_grid_file, open_grid, read_cells
from .h5.run import muscle_sweeps, open_run, read_metrics, read_muscle_sweep
from .plots import _fmt_value, pareto_front, plot_metrics_heatmap, plot_muscle_sweep, plot_speed_accuracy

__all__ = ["write_report", "write_sweep_report", "speed_accuracy", "pareto_front"]


def write_report(path: str, out: str, method: str = "fd_poly") -> list[str]:
    """Write the report files of a run or sweep file into folder ``out``; returns their paths."""
    if os.path.isfile(path) and is_grid_file(path):
        return write_sweep_report(path, out, method=method)
    files = []
    with open_run(path) as h5:
        rows = read_metrics(h5)
        os.makedirs(out, exist_ok=True)
        cols = list(rows[0]) if rows else []
        p = os.path.join(out, "metrics.csv")
        with open(p, "w", newline="") as fh:
            w = csv.DictWriter(fh, fieldnames=cols)
            w.writeheader()
            w.writerows(rows)
        files.append(p)
        p = os.path.join(out, "metrics.md")
        with open(p, "w") as fh:
            fh.write(f"# Moment-arm metrics: {text(h5.attrs.get('scene', ''))}\n\n")
            fh.write(f"{text(h5.attrs.get('sign_convention', ''))}. Errors against the fibres' mean moment arm by the "
                     "same method; `in_range`: fraction of frames inside the fibres' range.\n\n")
            show = ["muscle", "sweep", "line", "method", "rms_cm", "std_cm", "in_range", "max_jump_cm"]
            fh.write("| " + " | ".join(show) + " |\n|" + "---|" * len(show) + "\n")
            for r in rows:
                fh.write("| " + " | ".join(f"{r[c]:.3f}" if isinstance(r[c], float) else str(r[c]) for c in show) + " |\n")
        files.append(p)
        if rows:
            p = os.path.join(out, f"rms_heatmap_{method}.png")
            plot_metrics_heatmap(rows, method).savefig(p, dpi=110)
            files.append(p)
        for muscle, sweep in muscle_sweeps(h5):
            p = os.path.join(out, f"{muscle}_{sweep}.png")
            plot_muscle_sweep(read_muscle_sweep(h5, muscle, sweep), muscle, sweep).savefig(p, dpi=90)
            files.append(p)
    return files


# ============================================================================ sweep files

def _errors(h5, rows, reference, line, method):
    """Per cell (by id): moment-arm error [cm] and which cell is the reference."""
    ok = [r for r in rows if r["status"] == "ok" and r["id"] in h5["cell"]]
    if reference == "fibres":
        if line == "fibres":
            raise GridError("reference='fibres' compares a line with the fibres: choose line= another line")
        err = {}
        for r in ok:
            g = h5["cell"][r["id"]]
            table = g["metrics"][()] if "metrics" in g else []
            met = [x for x in table if text(x["line"]) == line and text(x["method"]) == method]
            v = [float(x["rms_cm"]) for x in met if np.isfinite(x["rms_cm"])]
            err[r["id"]] = float(np.sqrt(np.mean(np.square(v)))) if v else np.nan
        return err, None
    if reference in (None, "finest"):
        if not ok:
            return {}, None
        ref = _finest(ok)
    else:
        ref = str(reference)
        if ref not in h5["cell"]:
            raise GridError(f"reference cell '{ref}' is not in the file{suggest(ref, list(h5['cell']))}")
    ref_ma = cell_moment_arms(h5["cell"][ref], line, method)
    err = {}
    for r in ok:
        ma = cell_moment_arms(h5["cell"][r["id"]], line, method)
        sq = []
        for k, (a_ref, m_ref) in ref_ma.items():
            if k not in ma:
                continue
            a, m = ma[k]
            v = m if (len(a) == len(a_ref) and np.allclose(a, a_ref)) else np.interp(a_ref, a, m)
            sq.append(np.square((v - m_ref) * 100.0))
        err[r["id"]] = float(np.sqrt(np.nanmean(np.concatenate(sq)))) if sq else np.nan
    return err, ref


_FINER_SMALLER = ("sweep.dt", "sim.dt_scale", "sweep.settle_speed", "sweep.approach_step_deg", "step_deg")
_FINER_LARGER = ("sweep.min_substeps", "sweep.max_substeps", "sweep.xpbd_iterations", "n_fibres", "n_slices",
                 "n_around", "n_along")


def _finest(rows) -> str:
    """The finest completed cell: the best summed rank over the resolution parameters the cells vary
    (smaller dt, step_deg, settle_speed; more substeps, iterations, fibres, slices, surface points),
    ties (and sweeps varying none of them) broken by the longest wall time."""
    keys = [k for k in _varied_keys([r["params"] for r in rows]) if all(k in r["params"] for r in rows)]
    score = np.zeros(len(rows))
    for k in keys:
        smaller = k in _FINER_SMALLER or k.endswith(_FINER_SMALLER[-1])
        larger = k in _FINER_LARGER or k.split(".")[-1] in _FINER_LARGER
        vals = [r["params"][k] for r in rows]
        if not (smaller or larger) or not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in vals):
            continue
        v = np.asarray(vals, float)
        uniq = np.unique(v)
        rank = np.searchsorted(uniq, v)  # 0 = smallest
        score += rank if smaller else (len(uniq) - 1 - rank)
    best = np.flatnonzero(score == score.min())
    return rows[max(best, key=lambda i: rows[i]["wall_time_s"])]["id"]


def speed_accuracy(sweep_file, reference: str = "finest", line: str = "fibres", method: str = "fd_poly"):
    """The speed-accuracy figure of a sweep file (:func:`warpmuscle.plots.plot_speed_accuracy`).

    ``reference="finest"``: the RMS difference [cm] of ``line``'s moment arms (default the fibres'
    mean) from the same in the finest cell (see :func:`_finest`; or give a cell id), over every
    muscle, sweep and frame (interpolated at the reference's angles where the frames differ).
    ``reference="fibres"``: the metrics' rms_cm of ``line`` against the fibres.
    """
    h5, own = open_grid(sweep_file)
    try:
        rows = read_cells(h5)
        err, ref = _errors(h5, rows, reference, line, method)
    finally:
        if own:
            h5.close()
    return plot_speed_accuracy(rows, err, ref, _varied_keys([r["params"] for r in rows]), reference=reference,
                               line=line, method=method)


def _varied_keys(params_list) -> list:
    keys = list(dict.fromkeys(k for p in params_list for k in p))
    return [k for k in keys if len({json.dumps(p.get(k), sort_keys=True, default=str) for p in params_list}) > 1]


def write_sweep_report(sweep_file, out: str, method: str = "fd_poly") -> list[str]:
    """``warpmuscle report`` on a sweep file: ``cells.csv``, ``cells.md`` and ``speed_accuracy.png``
    in folder ``out``; returns their paths."""
    import csv

    rows = read_cells(sweep_file)
    os.makedirs(out, exist_ok=True)
    varied = _varied_keys([r["params"] for r in rows])
    files = []
    p = os.path.join(out, "cells.csv")
    cols = ["index", "id", "status", "wall_time_s", "summary_rms_cm", "batch_size"] + varied + ["error"]
    with open(p, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(cols)
        for r in rows:
            w.writerow([r["index"], r["id"], r["status"], r["wall_time_s"], r["summary_rms_cm"], r["batch_size"]]
                       + [_fmt_value(r["params"].get(k)) for k in varied] + [r["error"].splitlines()[0] if r["error"] else ""])
    files.append(p)
    p = os.path.join(out, "cells.md")
    with open(p, "w") as fh:
        fh.write(f"# Sweep {os.path.basename(os.fspath(sweep_file))}\n\n")
        show = ["#", "id", "status", "wall s", "summary rms cm"] + [k for k in varied]
        fh.write("| " + " | ".join(show) + " |\n|" + "---|" * len(show) + "\n")
        for r in rows:
            fh.write("| " + " | ".join([str(r["index"] + 1), r["id"], r["status"], f"{r['wall_time_s']:.2f}",
                                        f"{r['summary_rms_cm']:.3f}"] + [_fmt_value(r["params"].get(k)) for k in varied]) + " |\n")
    files.append(p)
    p = os.path.join(out, "speed_accuracy.png")
    speed_accuracy(sweep_file, method=method).savefig(p, dpi=110)
    files.append(p)
    return files
