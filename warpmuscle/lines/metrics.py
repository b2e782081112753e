"""Comparison of each line's moment arm with the fibres' (thesis 6.2.1)."""

from __future__ import annotations

import numpy as np

from ..errors import ParameterError

__all__ = ["line_metrics", "metrics_table"]


def line_metrics(moment_arm, fibre_moment_arms) -> dict:
    """Compare one line's moment arm with the fibres' (thesis 6.2.1).

    Parameters
    ----------
    moment_arm : (F,) float
        The line's moment arm [m].
    fibre_moment_arms : (F, n_fibres) float
        The fibres' moment arms by the same method [m].

    Returns
    -------
    dict
        With ``err = moment_arm - mean over fibres`` per frame (NaN frames left out):
        ``rms`` = sqrt(mean(err^2)) [m]; ``std`` = population standard deviation of err [m];
        ``rms_sum`` = sqrt(sum(err^2)) [m], the thesis' printed formula
        ``x_RMS = sqrt(x_1^2 + ... + x_n^2)`` (a root of the sum of squares, sqrt(n) * rms, not a
        mean); ``in_range`` = fraction of frames where the moment arm lies within the fibres'
        [min, max]; ``max_jump`` = largest |change| between consecutive frames [m];
        ``n_frames`` used.
    """
    r = np.asarray(moment_arm, float).reshape(-1)
    fm = np.asarray(fibre_moment_arms, float).reshape(len(r), -1)
    ok = np.isfinite(r) & np.isfinite(fm).all(axis=1)
    err = r[ok] - fm[ok].mean(axis=1)
    n = int(ok.sum())
    inside = (r[ok] >= fm[ok].min(axis=1)) & (r[ok] <= fm[ok].max(axis=1))
    jumps = np.abs(np.diff(r))
    jumps = jumps[np.isfinite(jumps)]
    return {
        "rms": float(np.sqrt(np.mean(err ** 2))) if n else np.nan,
        "std": float(np.std(err)) if n else np.nan,
        "rms_sum": float(np.sqrt(np.sum(err ** 2))) if n else np.nan,
        "in_range": float(inside.mean()) if n else np.nan,
        "max_jump": float(jumps.max()) if jumps.size else np.nan,
        "n_frames": n,
    }


def metrics_table(moment_arms: dict, *, muscle: str = "muscle", joint: str = "joint",
                  reference: str = "fibres", info: dict | None = None) -> list:
    """One row per (line, method) comparing the line with the fibres by the same method.

    Parameters
    ----------
    moment_arms : dict
        ``{line: {method: (F, B)}}`` from :func:`compute_moment_arms`; must hold ``reference``.
    muscle, joint : str
        Labels for the rows.
    reference : str
        The ground-truth line (its own rows are omitted).
    info : dict, optional
        ``{line: ActionLine.info}``; adaptive lines add ``max_via_points`` and ``blown_up``.

    Returns
    -------
    list of dict
        Columns ``muscle, joint, line, method, rms_cm, std_cm, in_range, max_jump_cm`` (cm, the
        moment arms' OpenSim sign), plus ``rms_sum_cm`` (the thesis' sum form, see
        :func:`line_metrics`) and ``n_frames``.
    """
    if reference not in moment_arms:
        raise ParameterError(f"metrics need the '{reference}' moment arms")
    rows = []
    for name, by_method in moment_arms.items():
        if name == reference:
            continue
        for method, r in by_method.items():
            if method not in moment_arms[reference]:
                continue
            m = line_metrics(np.asarray(r)[:, 0] if np.ndim(r) == 2 else r, moment_arms[reference][method])
            row = {"muscle": muscle, "joint": joint, "line": name, "method": method,
                   "rms_cm": 100 * m["rms"], "std_cm": 100 * m["std"], "in_range": m["in_range"],
                   "max_jump_cm": 100 * m["max_jump"], "rms_sum_cm": 100 * m["rms_sum"], "n_frames": m["n_frames"]}
            if info and name in info and "via_point_count" in info[name]:
                row["max_via_points"] = int(np.max(info[name]["via_point_count"]))
                row["blown_up"] = bool(info[name]["blown_up"])
            rows.append(row)
    return rows
