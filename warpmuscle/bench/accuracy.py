"""Accuracy against speed: the moment arms of one muscle and sweep across settings of dt, substeps,
integrator, n_fibres, n_slices and surface-mesh resolution, each against the finest setting.

Every setting is a full study of that muscle and sweep (preprocess, simulate, lines) timed end to
end. Errors (cm): ``fibres_vs_finest`` is the RMS over frames of the fibres' mean moment arm
against the finest setting's; ``line_vs_own_fibres`` is the RMS error of the fibre_centroid line
against the setting's own fibres (the study's metric); ``line_vs_finest`` the same line against the
finest fibres. Moment arms by the virtual-work method (smooth, no finite-difference noise) and by
the thesis's finite differences + polynomial (``*_fd`` keys).
"""

from __future__ import annotations

import dataclasses
import time

import numpy as np

from ..sim import SimParams
from ..sim.sweep import SweepSettings

__all__ = ["SETTINGS", "run", "figure"]

# one-at-a-time variations around the base setting; "finest" combines the finest of every axis
BASE = {"dt": 1e-4, "min_substeps": 200, "integrator": "semi_implicit", "n_fibres": 100, "n_slices": 20,
        "n_around": 24, "n_along": 48}
AXES = {
    "dt": [5e-5, 2e-4],
    "min_substeps": [100, 400],
    "integrator": ["xpbd"],
    "n_fibres": [25, 49],
    "n_slices": [10, 30],
    "mesh": [(16, 32), (32, 64)],
}
FINEST = {"dt": 5e-5, "min_substeps": 400, "integrator": "semi_implicit", "n_fibres": 100, "n_slices": 30,
          "n_around": 32, "n_along": 64}


def SETTINGS(quick: bool = False) -> list[dict]:
    out = [("base", dict(BASE)), ("finest", dict(FINEST))]
    for axis, values in AXES.items():
        for v in values[:1] if quick else values:
            s = dict(BASE)
            if axis == "mesh":
                s["n_around"], s["n_along"] = v
                label = f"mesh {v[0]}x{v[1]}"
            else:
                s[axis] = v
                label = f"{axis}={v}"
            if axis == "integrator":
                s["dt"] = 1e-3  # XPBD's point: ten times the explicit step
                label = "xpbd dt=1e-3"
            out.append((label, s))
    return out


def _run_setting(setting: dict, muscle: str, sweep: str, step_deg: float, cache_dir: str):
    from ..scene import load_scene
    from ..study import StudyConfig, run_study

    over = {f"muscles.{muscle}.n_fibres": setting["n_fibres"], f"muscles.{muscle}.n_slices": setting["n_slices"],
            "builder.n_around": setting["n_around"], "builder.n_along": setting["n_along"],
            f"sweeps.{sweep}.step_deg": step_deg}
    scene = load_scene("lower_limb", over)
    cfg = StudyConfig(muscles=(muscle,), sweeps=(sweep,), thresholds_deg=(3,), cache_dir=cache_dir,
                      sim=SimParams(),
                      sweep=dataclasses.replace(SweepSettings(), dt=setting["dt"], integrator=setting["integrator"],
                                                min_substeps=setting["min_substeps"],
                                                max_substeps=max(1500, setting["min_substeps"])))
    t = time.perf_counter()
    res = run_study(scene, cfg)
    wall = time.perf_counter() - t
    a = res.analyses.get((muscle, sweep))
    fr = res.frames[(muscle, sweep)]
    if a is None:
        return {"wall_s": wall, "diverged": True, "status": fr.status}
    return {"wall_s": wall, "diverged": False, "angles": a.angles,
            "fibres_vw": a.moment_arms["fibres"]["virtual_work"].mean(axis=1),
            "fibres_fd": a.moment_arms["fibres"]["fd_poly"].mean(axis=1),
            "line_vw": a.moment_arms["fibre_centroid"]["virtual_work"][:, 0],
            "line_fd": a.moment_arms["fibre_centroid"]["fd_poly"][:, 0],
            "volume_error": float(np.abs(fr.volume / fr.rest_volume - 1).max()),
            "steps": int(fr.steps.sum())}


def _rms_cm(a, b):
    return float(100 * np.sqrt(np.mean((np.asarray(a) - np.asarray(b)) ** 2)))


def run(quick: bool = False, muscle: str = "psoas_r", sweep: str = "hip_flexion", step_deg: float = 10.0,
        cache_dir: str = ".warpmuscle_cache", log=print) -> dict:
    rows = []
    results = {}
    for label, s in SETTINGS(quick):
        t0 = time.perf_counter()
        r = _run_setting(s, muscle, sweep, step_deg, cache_dir)
        # the first run of a setting includes preprocessing; rerun once for the time from the cache
        r2 = _run_setting(s, muscle, sweep, step_deg, cache_dir)
        r["wall_s"] = r2["wall_s"]
        results[label] = r
        log(f"  {label:18s} {r['wall_s']:6.1f} s {'DIVERGED' if r['diverged'] else ''} ({time.perf_counter() - t0:.0f} s)")
    ref = results["finest"]
    for label, s in SETTINGS(quick):
        r = results[label]
        row = {"setting": label, **s, "wall_s": r["wall_s"], "diverged": r["diverged"]}
        if not r["diverged"] and not ref["diverged"]:
            row.update({
                "fibres_vs_finest_cm": _rms_cm(r["fibres_vw"], ref["fibres_vw"]),
                "fibres_vs_finest_fd_cm": _rms_cm(r["fibres_fd"], ref["fibres_fd"]),
                "line_vs_own_fibres_cm": _rms_cm(r["line_vw"], r["fibres_vw"]),
                "line_vs_finest_cm": _rms_cm(r["line_vw"], ref["fibres_vw"]),
                "volume_error": r["volume_error"], "steps": r["steps"]})
        rows.append(row)
    ok = [r for r in rows if "fibres_vs_finest_cm" in r and r["setting"] != "finest"]
    within = [r for r in ok if r["fibres_vs_finest_cm"] < 0.1]
    cheapest = min(within, key=lambda r: r["wall_s"]) if within else None
    return {"muscle": muscle, "sweep": sweep, "step_deg": step_deg, "rows": rows,
            "cheapest_within_0.1cm": cheapest["setting"] if cheapest else None,
            "reference": "finest setting: " + ", ".join(f"{k}={v}" for k, v in FINEST.items())}


def pareto(points) -> list[int]:
    """Indices of the (time, error) points on the lower-left Pareto front."""
    order = sorted(range(len(points)), key=lambda i: (points[i][0], points[i][1]))
    front, best = [], np.inf
    for i in order:
        if points[i][1] < best:
            front.append(i)
            best = points[i][1]
    return front


def figure(res: dict):
    from ..plots import _figure

    fig = _figure(figsize=(9, 6), layout="constrained")
    ax = fig.add_subplot(1, 1, 1)
    rows = [r for r in res["rows"] if "fibres_vs_finest_cm" in r and r["setting"] != "finest"]
    pts = [(r["wall_s"], max(r["fibres_vs_finest_cm"], 1e-4)) for r in rows]
    for (t, e), r in zip(pts, rows):
        ax.scatter(t, e, s=30)
        ax.annotate(r["setting"], (t, e), fontsize=7, xytext=(3, 3), textcoords="offset points")
    front = pareto(pts)
    fp = sorted(pts[i] for i in front)
    ax.plot([p[0] for p in fp], [p[1] for p in fp], "k--", lw=1, label="Pareto front")
    ax.axhline(0.1, color="r", lw=0.8, ls=":", label="0.1 cm")
    ax.set_yscale("log")
    ax.set_xlabel("Wall time of the study of this muscle and sweep (s)")
    ax.set_ylabel("Fibres' moment-arm error vs finest (cm, RMS)")
    ax.set_title(f"Accuracy against speed: {res['muscle']}, {res['sweep']} "
                 f"(cheapest within 0.1 cm: {res['cheapest_within_0.1cm']})", fontsize=10)
    ax.legend(fontsize=8)
    return fig
