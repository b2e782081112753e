"""Tables over metrics rows: the best line per muscle and joint (the thesis's question) and the goal
table of the improved adaptive line against the common lines (issue 12).

Both take the rows of :func:`~.metrics.metrics_table` / ``LineAnalysis.table()`` (the study's
``metrics``), one method at a time (default ``fd_poly``, the thesis's smoothed finite differences),
and return plain rows; :func:`format_markdown` prints any of them for ``docs/`` or ``report``.
"""

from __future__ import annotations

import numpy as np

from .constants import COMMON_LINES, adaptive_line_name, adaptive_threshold

__all__ = ["best_line_table", "best_line_grid", "goal_table", "goal_count", "format_markdown"]


def _select(rows, method):
    out = {}
    for r in rows:
        if r["method"] == method and np.isfinite(r["rms_cm"]):
            out.setdefault((r["muscle"], r["joint"]), {})[r["line"]] = r
    return out


def best_line_table(rows, method: str = "fd_poly", lines=None) -> list:
    """The line with the lowest RMS error per (muscle, joint).

    Parameters
    ----------
    rows : list of dict
        Metrics rows.
    method : str
        Moment-arm method compared.
    lines : sequence of str or callable, optional
        Candidate lines (names, or a predicate on the name); default every line in the rows.

    Returns
    -------
    list of dict
        ``muscle, joint, line, rms_cm, runner_up, runner_up_rms_cm`` in the rows' order.
    """
    keep = (lambda n: True) if lines is None else (lines if callable(lines) else (lambda n, s=set(lines): n in s))
    out = []
    for (m, j), by in _select(rows, method).items():
        cand = sorted((r["rms_cm"], n) for n, r in by.items() if keep(n))
        if not cand:
            continue
        second = cand[1] if len(cand) > 1 else (np.nan, "")
        out.append({"muscle": m, "joint": j, "line": cand[0][1], "rms_cm": cand[0][0], "runner_up": second[1],
                    "runner_up_rms_cm": second[0]})
    return out


def best_line_grid(rows, method: str = "fd_poly", lines=None):
    """:func:`best_line_table` as a grid: (muscles, joints, cells) with ``cells[(muscle, joint)] =
    (line, rms_cm)`` (missing where the muscle does not cross the joint), for a table whose rows are
    muscles and whose columns are joints."""
    best = best_line_table(rows, method, lines)
    muscles = list(dict.fromkeys(r["muscle"] for r in best))
    joints = list(dict.fromkeys(r["joint"] for r in best))
    return muscles, joints, {(r["muscle"], r["joint"]): (r["line"], r["rms_cm"]) for r in best}


def goal_table(rows, threshold_deg, method: str = "fd_poly", common=COMMON_LINES, thesis: bool = False) -> list:
    """The adaptive line at one threshold against the best common line, per (muscle, joint).

    Returns
    -------
    list of dict
        ``muscle, joint, adaptive_rms_cm, best_common, best_common_rms_cm, gap_cm`` (adaptive minus
        best common: <= 0 meets the goal), ``meets`` (bool), ``thesis_rms_cm`` (the thesis's line at
        the same threshold, NaN when absent).
    """
    name = adaptive_line_name(threshold_deg, thesis=thesis)
    th_name = adaptive_line_name(threshold_deg, thesis=True)
    out = []
    for (m, j), by in _select(rows, method).items():
        if name not in by:
            continue
        c = [(by[n]["rms_cm"], n) for n in common if n in by]
        if not c:
            continue
        best_rms, best = min(c)
        a = by[name]["rms_cm"]
        out.append({"muscle": m, "joint": j, "adaptive_rms_cm": a, "best_common": best,
                    "best_common_rms_cm": best_rms, "gap_cm": a - best_rms, "meets": bool(a <= best_rms),
                    "thesis_rms_cm": by[th_name]["rms_cm"] if th_name in by else np.nan})
    return out


def goal_count(rows, thresholds=None, method: str = "fd_poly", thesis: bool = False) -> dict:
    """``{threshold: (pairs meeting the goal, pairs)}`` for every adaptive threshold in the rows."""
    if thresholds is None:
        thresholds = sorted({a[0] for r in rows if (a := adaptive_threshold(r["line"])) and a[1] == thesis})
    out = {}
    for T in thresholds:
        g = goal_table(rows, T, method, thesis=thesis)
        out[float(T)] = (sum(r["meets"] for r in g), len(g))
    return out


def format_markdown(table, columns=None, digits: int = 3) -> str:
    """A list of row dicts as a Markdown table (floats with ``digits`` decimals)."""
    if not table:
        return ""
    cols = list(columns or table[0])

    def cell(v):
        if isinstance(v, (bool, np.bool_)):
            return "yes" if v else "no"
        if isinstance(v, (float, np.floating)):
            return "" if np.isnan(v) else f"{v:.{digits}f}"
        return str(v)

    lines = ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    lines += ["| " + " | ".join(cell(r.get(c, "")) for c in cols) + " |" for r in table]
    return "\n".join(lines)
