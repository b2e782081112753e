"""Comparison of each line's moment arm with the fibres' (thesis 6.2.1)."""

from __future__ import annotations

import numpy as np

from ..errors import ParameterError
from .constants import REFERENCE

__all__ = ["line_metrics", "reference_moment_arms", "metrics_table"]


def line_metrics(moment_arm, fibre_moment_arms, raw_fibre_moment_arms=None) -> dict:
    """Compare one line's moment arm with the fibres' (thesis 6.2.1).

    Parameters
    ----------
    moment_arm : (F,) float
        The line's moment arm [m].
    fibre_moment_arms : (F, n_fibres) float
        The fibres' moment arms [m] (the reference: their tendon-excursion moment arms).
    raw_fibre_moment_arms : (F, n_fibres) float, optional
        The fibres' unsmoothed finite-difference moment arms [m], for ``max_jump_beyond_fibres``.

    Returns
    -------
    dict
        With ``err = moment_arm - mean over fibres`` per frame (NaN frames left out):
        ``rms`` = sqrt(mean(err^2)) [m]; ``std`` = population standard deviation of err [m];
        ``rms_sum`` = sqrt(sum(err^2)) [m], the thesis' printed formula
        ``x_RMS = sqrt(x_1^2 + ... + x_n^2)`` (a root of the sum of squares, sqrt(n) * rms, not a
        mean); ``in_range`` = fraction of frames where the moment arm lies within the fibres'
        [min, max]; ``max_jump`` = largest |change| between consecutive frames [m];
        ``max_jump_excess`` = largest |change of err| between consecutive frames [m] (the jump beyond
        the reference's own change: a topology change shows here, a steep but smooth curve does
        not); ``max_jump_beyond_fibres`` = largest |change of (moment_arm - the raw fibres' mean)|
        between consecutive frames [m] (beyond the fibres' own frame-to-frame change, scatter
        included; NaN without ``raw_fibre_moment_arms``); ``n_frames`` used.
    """
    r = np.asarray(moment_arm, float).reshape(-1)
    fm = np.asarray(fibre_moment_arms, float).reshape(len(r), -1)
    ok = np.isfinite(r) & np.isfinite(fm).all(axis=1)
    err = r[ok] - fm[ok].mean(axis=1)
    n = int(ok.sum())
    inside = (r[ok] >= fm[ok].min(axis=1)) & (r[ok] <= fm[ok].max(axis=1))
    jumps = np.abs(np.diff(r))
    jumps = jumps[np.isfinite(jumps)]
    ej = np.abs(np.diff(r - fm.mean(axis=1)))
    ej = ej[np.isfinite(ej)]
    bj = np.zeros(0)
    if raw_fibre_moment_arms is not None:
        raw = np.asarray(raw_fibre_moment_arms, float).reshape(len(r), -1).mean(axis=1)
        bj = np.abs(np.diff(r - raw))
        bj = bj[np.isfinite(bj)]
    return {
        "rms": float(np.sqrt(np.mean(err ** 2))) if n else np.nan,
        "std": float(np.std(err)) if n else np.nan,
        "rms_sum": float(np.sqrt(np.sum(err ** 2))) if n else np.nan,
        "in_range": float(inside.mean()) if n else np.nan,
        "max_jump": float(jumps.max()) if jumps.size else np.nan,
        "max_jump_excess": float(ej.max()) if ej.size else np.nan,
        "max_jump_beyond_fibres": float(bj.max()) if bj.size else np.nan,
        "n_frames": n,
    }


def reference_moment_arms(moment_arms: dict, reference=REFERENCE) -> np.ndarray:
    """The fibres' tendon-excursion moment arms (F, n_fibres) [m]: each simulated fibre's length
    differentiated along the sweep and smoothed by the degree-4 polynomial (``REFERENCE``, the
    thesis's "Poly" curves); their mean over fibres is the ground truth of every score."""
    line, method = reference
    if line not in moment_arms or method not in moment_arms[line]:
        raise ParameterError(f"metrics need the '{line}' moment arms by '{method}'")
    return np.asarray(moment_arms[line][method])


def metrics_table(moment_arms: dict, *, muscle: str = "muscle", joint: str = "joint", reference=REFERENCE,
                  info: dict | None = None) -> list:
    """One row per (line, method), every one scored against the same ground truth.

    The reference is independent of the line's method: the fibres' tendon-excursion moment arm
    (:func:`reference_moment_arms`), so the columns are comparable (fixed topology of a line is
    scored against the same curve as its finite differences).

    Parameters
    ----------
    moment_arms : dict
        ``{line: {method: (F, B)}}`` from :func:`compute_moment_arms`; must hold the reference.
    muscle, joint : str
        Labels for the rows.
    reference : (line, method)
        The ground truth (default ``REFERENCE``); that line's own rows are omitted.
    info : dict, optional
        ``{line: ActionLine.info}``; adaptive lines add ``max_via_points`` and ``blown_up``.

    Returns
    -------
    list of dict
        Columns ``muscle, joint, line, method``, ``rms_cm`` (root mean square of the error over
        frames), ``rms_sum_cm`` (the thesis's root-sum-square, ``sqrt(sum err^2)``, labelled as such),
        ``std_cm``, ``in_range`` (against the fibres' [min, max] of the reference method),
        ``max_jump_cm`` (largest frame-to-frame change of the line's moment arm),
        ``max_jump_excess_cm`` (the same of its error against the reference),
        ``max_jump_beyond_fibres_cm`` (the same against the fibres' raw finite differences, when the
        reference line has ``fd``), ``n_frames``.
    """
    ref = reference_moment_arms(moment_arms, reference)
    raw = moment_arms[reference[0]].get("fd")
    rows = []
    for name, by_method in moment_arms.items():
        if name == reference[0]:
            continue
        for method, r in by_method.items():
            m = line_metrics(np.asarray(r)[:, 0] if np.ndim(r) == 2 else r, ref, raw)
            row = {"muscle": muscle, "joint": joint, "line": name, "method": method,
                   "rms_cm": 100 * m["rms"], "std_cm": 100 * m["std"], "in_range": m["in_range"],
                   "max_jump_cm": 100 * m["max_jump"], "max_jump_excess_cm": 100 * m["max_jump_excess"],
                   "max_jump_beyond_fibres_cm": 100 * m["max_jump_beyond_fibres"],
                   "rms_sum_cm": 100 * m["rms_sum"], "n_frames": m["n_frames"]}
            if info and name in info and "via_point_count" in info[name]:
                row["max_via_points"] = int(np.max(info[name]["via_point_count"]))
                row["blown_up"] = bool(info[name]["blown_up"])
            rows.append(row)
    return rows
