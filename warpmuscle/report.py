"""``warpmuscle report``: of a run file, the metrics as CSV and Markdown, a heatmap, and per muscle and
sweep a figure in the thesis's Appendix A style; of a sweep file, the cells as CSV and Markdown and
the speed-accuracy figure."""

from __future__ import annotations

import csv
import json
import os

import numpy as np

from . import lines as L
from .errors import GridError, OutputError, WarpMuscleError, suggest
from .h5.common import text
from .paths import check_output_folder, describe_write_error, safe_filename
from .h5.grid import cell_moment_arms, is_grid_file, open_grid, read_cells
from .h5.run import muscle_sweeps, open_run, read_geometry, read_metrics, read_muscle_sweep
from .plots import _fmt_value, pareto_front, plot_frame_3d, plot_metrics_heatmap, plot_muscle_sweep, plot_speed_accuracy, save_figure

__all__ = ["write_report", "write_sweep_report", "speed_accuracy", "pareto_front", "run_status", "status_lines",
           "write_text_file", "exit_status"]


def write_text_file(path, write) -> str:
    """``write(path)`` (a function that writes the file), a failed write as one clear error and no
    half-written file left."""
    import contextlib

    try:
        write(path)
    except OSError as exc:
        with contextlib.suppress(OSError):
            os.unlink(path)
        raise OutputError(describe_write_error(path, exc)) from None
    return str(path)


def run_status(h5) -> dict:
    """What went wrong in a run (file or cell group): ``{"diverged": {"muscle/sweep": status},
    "unsettled": {"muscle/sweep": [frame indices]}, "frames": {"muscle/sweep": frame count}}``."""
    diverged = json.loads(text(h5.attrs.get("diverged", "{}")) or "{}")
    unsettled, frames = {}, {}
    for m, sw in muscle_sweeps(h5):
        g = h5["muscles"][m][sw]
        if "simulation" in g and "settled" in g["simulation"]:
            settled = np.asarray(g["simulation/settled"][()]).astype(bool)
            frames[f"{m}/{sw}"] = int(settled.size)
            if not settled.all():
                unsettled[f"{m}/{sw}"] = [int(k) for k in np.flatnonzero(~settled)]
    return {"diverged": diverged, "unsettled": unsettled, "frames": frames}


def exit_status(status: dict, allow_unsettled: bool = False) -> int:
    """1 when a world diverged, or (unless ``allow_unsettled``) a frame did not settle; else 0."""
    return 1 if status["diverged"] or (status["unsettled"] and not allow_unsettled) else 0


def status_lines(status: dict) -> list[str]:
    """One line per diverged world and per muscle-sweep with unsettled frames (empty when all is well)."""
    out = []
    for k, st in status["diverged"].items():
        out.append(f"DIVERGED  {k}: {st.get('status', '?')} at step {st.get('step', '?')} (no lines computed)")
    for k, idx in status["unsettled"].items():
        shown = ", ".join(str(i) for i in idx[:12]) + (" ..." if len(idx) > 12 else "")
        out.append(f"UNSETTLED {k}: {len(idx)} of {status['frames'].get(k, '?')} frames did not settle "
                   f"within the substep budget (frames {shown})")
    return out


def _read_run(path, method):
    """Everything the report draws, read first, so that a damaged file fails before any output."""
    with open_run(path) as h5:
        try:
            rows = read_metrics(h5)
            per = {(m, sw): read_muscle_sweep(h5, m, sw) for m, sw in muscle_sweeps(h5)}
            meta = {"scene": text(h5.attrs.get("scene", "")), "sign": text(h5.attrs.get("sign_convention", ""))}
            status = run_status(h5)
            geometry = {(m, sw): g for m, sw in per if (g := read_geometry(h5, m, sw)) is not None}
        except (KeyError, OSError, RuntimeError, ValueError, TypeError) as exc:
            raise WarpMuscleError(f"{path}: damaged or incomplete run file ({type(exc).__name__}: {exc}); "
                                  "rerun `warpmuscle run` to write it again") from None
    for (m, sw), d in per.items():
        for ds in ("moment_arm_smoothed", "moment_arm_fixed_topology"):
            if ds not in d["fibres"]:
                raise WarpMuscleError(f"{path}: damaged or incomplete run file (muscles/{m}/{sw}/fibres/{ds} missing)")
        F = len(np.atleast_1d(d["angle"]))
        arrays = [(f"fibres/{k}", v) for k, v in d["fibres"].items()]
        arrays += [(f"lines/{n}/{k}", v) for n, g in d["lines"].items() for k, v in g.items()]
        for name, v in arrays:
            if np.ndim(v) == 0 or len(v) != F:
                raise WarpMuscleError(f"{path}: damaged or incomplete run file (muscles/{m}/{sw}/{name} has "
                                      f"{'no frame axis' if np.ndim(v) == 0 else f'{len(v)} frames'}, its angle "
                                      f"{F}); rerun `warpmuscle run` to write it again")
    return rows, per, meta, status, geometry


def write_report(path: str, out: str, method: str = "fd_poly", frame: int | None = None) -> list[str]:
    """Write the report files of a run or sweep file into folder ``out``; returns their paths. The
    input is read and checked first; a folder this call created is removed again if writing fails.
    ``frame``: with a run stored by ``run --store-geometry``, also draw that frame (negative: from
    the end; default the middle one) of every muscle and sweep in 3D with its bones and fibres."""
    import shutil

    from . import lines as L

    if method not in L.MOMENT_ARM_METHODS:
        raise WarpMuscleError(f"--method {method!r}: must be one of {', '.join(L.MOMENT_ARM_METHODS)}"
                              f"{suggest(str(method), L.MOMENT_ARM_METHODS)}")
    check_output_folder(out)
    if os.path.isfile(path) and is_grid_file(path):
        return write_sweep_report(path, out, method=method)
    rows, per, meta, status, geometry = _read_run(path, method)
    if frame is not None and not geometry:
        raise WarpMuscleError(f"--frame {frame}: {path} holds no frame geometry; run it with "
                              "`warpmuscle run --store-geometry` to draw a frame")
    created = not os.path.isdir(out)
    try:
        os.makedirs(out, exist_ok=True)
    except OSError as exc:
        raise OutputError(describe_write_error(out, exc)) from None
    try:
        files = _write_run_report(rows, per, meta, status, out, method)
        for (m, sw), geo in geometry.items():
            n = len(geo["angle"])
            k = n // 2 if frame is None else frame
            if not -n <= k < n:
                raise WarpMuscleError(f"--frame {k}: {m}/{sw} has frames 0..{n - 1}")
            k = k % n
            p = os.path.join(out, f"{safe_filename(m)}_{safe_filename(sw)}_frame{k}.png")
            files.append(save_figure(plot_frame_3d(geo, k, m, sw), p, dpi=90))
        return files
    except BaseException:
        if created:
            shutil.rmtree(out, ignore_errors=True)
        raise


def _write_run_report(rows, per, meta, status, out, method) -> list[str]:
    files = []
    cols = list(rows[0]) if rows else []

    def csv_file(p):
        with open(p, "w", newline="") as fh:
            w = csv.DictWriter(fh, fieldnames=cols)
            w.writeheader()
            w.writerows(rows)

    files.append(write_text_file(os.path.join(out, "metrics.csv"), csv_file))

    def md_file(p):
        with open(p, "w") as fh:
            fh.write(f"# Moment-arm metrics: {meta['scene']}\n\n")
            problems = status_lines(status)
            if problems:
                fh.write("**The run is not clean:**\n\n" + "".join(f"- {line}\n" for line in problems) + "\n")
            fh.write(f"{meta['sign'].rstrip('.')}. Every line and method is scored against one reference: "
                     f"{L.REFERENCE_DESCRIPTION}; `rms_cm`: root mean square over the frames, `rms_sum_cm`: the "
                     "thesis's root of the summed squares; `in_range`: fraction of frames inside the fibres' "
                     "range; `max_jump_cm`: the largest frame-to-frame change of the moment arm; "
                     "`max_jump_beyond_fibres_cm`: the same beyond the fibres' own raw change (a topology jump "
                     "shows here, a steep curve or the simulation's scatter does not).\n\n")
            show = ["muscle", "sweep", "line", "method", "rms_cm", "std_cm", "in_range", "max_jump_cm",
                    "max_jump_beyond_fibres_cm"]
            fh.write("| " + " | ".join(show) + " |\n|" + "---|" * len(show) + "\n")
            for r in rows:
                cells = [r.get(c, float("nan")) for c in show]
                fh.write("| " + " | ".join(f"{v:.3f}" if isinstance(v, float) else str(v) for v in cells) + " |\n")

    files.append(write_text_file(os.path.join(out, "metrics.md"), md_file))
    if any(r["method"] == method for r in rows):
        files.append(write_text_file(os.path.join(out, "best_lines.md"),
                                     lambda p: _write_best_lines(p, rows, meta, method)))
    if any(r["method"] == method for r in rows):
        files.append(save_figure(plot_metrics_heatmap(rows, method), os.path.join(out, f"rms_heatmap_{method}.png"),
                                 dpi=110))
    for (muscle, sweep), data in per.items():
        p = os.path.join(out, f"{safe_filename(muscle)}_{safe_filename(sweep)}.png")
        files.append(save_figure(plot_muscle_sweep(data, muscle, sweep), p, dpi=90))
    return files


def best_lines_markdown(rows, method: str = "fd_poly") -> str:
    """The thesis's question answered: the best line per muscle (rows) and joint (columns), cell =
    winning line and its RMS error [cm]; then the improved adaptive line at the threshold chosen for
    every muscle (:data:`warpmuscle.lines.GOAL_THRESHOLD_DEG`) against the best common line."""
    muscles, joints, cells = L.best_line_grid(rows, method)
    out = [f"## Best line per muscle and joint ({method}, RMS error in cm)", "",
           "| muscle | " + " | ".join(joints) + " |", "|---|" + "---|" * len(joints)]
    for m in muscles:
        out.append(f"| {m} | " + " | ".join(f"{cells[(m, j)][0]} {cells[(m, j)][1]:.3f}" if (m, j) in cells else ""
                                              for j in joints) + " |")
    T = L.GOAL_THRESHOLD_DEG
    goal = L.goal_table(rows, T, method)
    if goal:
        n = sum(r["meets"] for r in goal)
        out += ["", f"## The improved adaptive line at {T:g} deg against the best common line", "",
                f"{n} of {len(goal)} muscle-joint pairs at most the best common line's error "
                f"(gap = adaptive minus best common, cm; <= 0 meets it).", "",
                L.format_markdown(goal, ["muscle", "joint", "adaptive_rms_cm", "best_common", "best_common_rms_cm",
                                         "gap_cm", "meets", "thesis_rms_cm"])]
    return "\n".join(out) + "\n"


def _write_best_lines(path, rows, meta, method) -> None:
    with open(path, "w") as fh:
        fh.write(f"# Which line predicts the moment arm best: {meta['scene']}\n\n")
        fh.write(best_lines_markdown(rows, method))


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
    in folder ``out``; returns their paths. The file is read (and the figure drawn) before any output."""
    import shutil

    check_output_folder(out)
    try:
        rows = read_cells(sweep_file)
        fig = speed_accuracy(sweep_file, method=method)
    except (KeyError, OSError, RuntimeError, ValueError, TypeError) as exc:
        raise WarpMuscleError(f"{sweep_file}: damaged or incomplete sweep file ({type(exc).__name__}: {exc})") from None
    varied = _varied_keys([r["params"] for r in rows])
    created = not os.path.isdir(out)
    try:
        os.makedirs(out, exist_ok=True)
    except OSError as exc:
        raise OutputError(describe_write_error(out, exc)) from None
    try:
        return _write_sweep_files(rows, varied, fig, sweep_file, out)
    except BaseException:
        if created:
            shutil.rmtree(out, ignore_errors=True)
        raise


def ladder_comparison(sweep_file, method: str = "fd_poly", tolerances=(0.1, 0.5)):
    """For a sweep file that varies ``sim.model`` (the ladder of fibre models, docs/ladder.md): per
    muscle and sweep, each rung's RMS difference [cm] of the fibres' mean moment arm from the
    ``full`` cell's (cells whose other varied parameters equal the full cell's), the rungs on the
    Pareto front of (cell wall time, difference) and the cheapest rung within each tolerance, as
    ``bench ladder`` reports. None when the file does not vary ``sim.model`` or has no ``full`` cell."""
    from .bench.ladder import pareto

    h5, own = open_grid(sweep_file)
    try:
        rows = [r for r in read_cells(h5) if r["status"] == "ok" and r["id"] in h5["cell"]]
        varied = _varied_keys([r["params"] for r in rows])
        if "sim.model" not in varied:
            return None
        full = [r for r in rows if str(r["params"].get("sim.model", "full")) == "full"]
        if not full:
            return None
        ref_row = full[0]
        others = [k for k in varied if k != "sim.model"]
        cells = [r for r in rows if all(r["params"].get(k) == ref_row["params"].get(k) for k in others)]
        ref = cell_moment_arms(h5["cell"][ref_row["id"]], "fibres", method)
        table = {}
        for r in cells:
            model = str(r["params"].get("sim.model", "full"))
            ma = cell_moment_arms(h5["cell"][r["id"]], "fibres", method)
            for key, (a_ref, m_ref) in ref.items():
                if key not in ma:
                    continue
                a, m = ma[key]
                v = m if (len(a) == len(a_ref) and np.allclose(a, a_ref)) else np.interp(a_ref, a, m)
                err = float(np.sqrt(np.nanmean(np.square((v - m_ref) * 100.0))))
                table.setdefault(key, {})[model] = (float(r["wall_time_s"]), err)
    finally:
        if own:
            h5.close()
    out = []
    for (muscle, sweep), pts in table.items():
        by_cost = sorted(pts, key=lambda k: pts[k][0])
        out.append({"muscle": muscle, "sweep": sweep, "rungs": pts, "pareto": pareto(pts),
                    **{f"cheapest_within_{t:g}_cm": next((k for k in by_cost if pts[k][1] <= t), None)
                       for t in tolerances}})
    return out


def ladder_markdown(comparison, tolerances=(0.1, 0.5)) -> str:
    """:func:`ladder_comparison` as a Markdown table."""
    rungs = list(dict.fromkeys(k for c in comparison for k in c["rungs"]))
    head = ["muscle", "sweep"] + [f"{k} cm (cell s)" for k in rungs] + ["Pareto front"] + \
        [f"cheapest within {t:g} cm" for t in tolerances]
    lines = ["# Ladder of fibre models: each rung against `full`", "",
             "RMS over frames of the fibres' mean moment arm against the `full` cell's [cm], with each cell's "
             "wall time [s] (all its muscles).", "",
             "| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for c in comparison:
        cells = [f"{c['rungs'][k][1]:.3f} ({c['rungs'][k][0]:.1f})" if k in c["rungs"] else "" for k in rungs]
        lines.append("| " + " | ".join([c["muscle"], c["sweep"], *cells, ", ".join(c["pareto"])]
                                       + [str(c[f"cheapest_within_{t:g}_cm"] or "-") for t in tolerances]) + " |")
    return "\n".join(lines) + "\n"


def _write_sweep_files(rows, varied, fig, sweep_file, out) -> list[str]:
    files = []
    cols = ["index", "id", "status", "wall_time_s", "summary_rms_cm", "batch_size"] + varied + ["error"]

    def csv_file(p):
        with open(p, "w", newline="") as fh:
            w = csv.writer(fh)
            w.writerow(cols)
            for r in rows:
                w.writerow([r["index"], r["id"], r["status"], r["wall_time_s"], r["summary_rms_cm"], r["batch_size"]]
                           + [_fmt_value(r["params"].get(k)) for k in varied]
                           + [r["error"].splitlines()[0] if r["error"] else ""])

    def md_file(p):
        with open(p, "w") as fh:
            fh.write(f"# Sweep {os.path.basename(os.fspath(sweep_file))}\n\n")
            show = ["#", "id", "status", "wall s", "summary rms cm"] + [k for k in varied]
            fh.write("| " + " | ".join(show) + " |\n|" + "---|" * len(show) + "\n")
            for r in rows:
                fh.write("| " + " | ".join([str(r["index"] + 1), r["id"], r["status"], f"{r['wall_time_s']:.2f}",
                                            f"{r['summary_rms_cm']:.3f}"]
                                           + [_fmt_value(r["params"].get(k)) for k in varied]) + " |\n")

    files.append(write_text_file(os.path.join(out, "cells.csv"), csv_file))
    files.append(write_text_file(os.path.join(out, "cells.md"), md_file))
    files.append(save_figure(fig, os.path.join(out, "speed_accuracy.png"), dpi=110))
    if "sim.model" in varied:
        comp = ladder_comparison(sweep_file)
        if comp:
            md = ladder_markdown(comp)

            def ladder_file(p):
                with open(p, "w") as fh:
                    fh.write(md)

            files.append(write_text_file(os.path.join(out, "ladder.md"), ladder_file))
    return files
