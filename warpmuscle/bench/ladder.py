"""The ladder of fibre models on the speed-accuracy chart (``warpmuscle bench ladder``, issue 16).

For every muscle and every sweep it crosses, in ``lower_limb``, the real-anatomy ``bp3d_leg``
(bundled) and (when ../shared data is present) ``lhdl_hip``, every rung of :mod:`warpmuscle.ladder` (``path``, ``kinematic``, ``surface``,
``full``) simulates that muscle alone (so each time is one muscle-sweep's), and is measured against
``full`` at the default settings: the error is the RMS over frames of the fibres' mean moment arm
(finite differences + degree-4 polynomial, the study's ``fd_poly``; OpenSim sign) against full's
[cm]. The time is the rung's simulation wall time [s]; ``lines_s`` is what the action lines and
moment arms of the same muscle-sweep take (:func:`warpmuscle.lines.analyse_muscle`, one adaptive
threshold), the yardstick of the issue's "costs about as much as the lines". Per muscle-sweep: the
Pareto set of rungs (none both cheaper and closer) and the cheapest rung within 0.1 and 0.5 cm.

``quick`` coarsens every sweep to 15 degree steps (the reference is then full on the same frames).
"""

from __future__ import annotations

import time

import numpy as np

__all__ = ["SCENES", "TOLERANCES_CM", "run", "figure", "report", "pareto"]

SCENES = ("lower_limb", "lhdl_hip", "bp3d_leg")
TOLERANCES_CM = (0.1, 0.5)


def pareto(points: dict) -> list:
    """Names of the points {name: (cost, error)} that no other point beats on both (ties kept), by cost."""
    out = []
    for n, (c, e) in points.items():
        if not any((c2 <= c and e2 <= e) and (c2 < c or e2 < e) for m, (c2, e2) in points.items() if m != n):
            out.append(n)
    return sorted(out, key=lambda n: points[n][0])


def _cheapest(errors: dict, tol: float):
    from ..ladder import RUNGS

    return next((r for r in RUNGS if errors.get(r, np.inf) <= tol), None)


def run(quick: bool = False, cache_dir: str = ".warpmuscle_cache", scenes=SCENES, muscles=None, log=print) -> dict:
    """Every rung x muscle-sweep of ``scenes`` (``muscles``: restrict to these names); see the module
    docstring. Returns {"rows": [...], "skipped": [...], "summary": {...}}."""
    from .. import lines as L
    from ..ladder import RUNGS, fibre_moment_arm
    from ..scene import SceneUnavailable, load_scene
    from ..sim import SimParams
    from ..sim.sweep import SweepSettings
    from ..simulate import preprocess_scene, simulate_sweep
    from ..study import kinematics_for, muscle_frames

    rows, skipped = [], []
    settings = SweepSettings()
    for name in scenes:
        try:
            base = load_scene(name)
            over = {f"sweeps.{s}.step_deg": 15.0 for s in base.sweeps} if quick else {}
            sc = load_scene(name, over) if over else base
        except SceneUnavailable as exc:
            skipped.append(f"{name}: {exc}")
            log(f"  skip {name}: {exc}")
            continue
        names = [m for m in sc.muscles if muscles is None or m in muscles]
        fibres = preprocess_scene(sc, names, cache_dir=cache_dir)
        for sweep in sc.sweeps:
            kin = kinematics_for(sc, sweep)
            for m in names:
                if not sc.crosses(m, sweep):
                    continue
                got, wall = {}, {}
                for rung in reversed(RUNGS):  # full first: the reference
                    t = time.perf_counter()
                    fr = simulate_sweep(sc, sweep, {m: fibres[m]}, {rung: SimParams(model=rung)}, settings)[0]
                    wall[rung] = time.perf_counter() - t
                    got[rung] = fr
                t = time.perf_counter()
                L.analyse_muscle(kin, muscle_frames(sc, fibres[m], got["full"]), thresholds_deg=(5.0,))
                lines_s = time.perf_counter() - t
                ref = fibre_moment_arm(got["full"])
                err = {r: float(np.sqrt(np.mean((fibre_moment_arm(got[r]) - ref) ** 2)) * 100) for r in RUNGS}
                err_max = {r: float(np.abs(fibre_moment_arm(got[r]) - ref).max() * 100) for r in RUNGS}
                row = {"scene": name, "muscle": m, "sweep": sweep, "frames": int(len(kin.angles)),
                       "wall_s": wall, "error_cm": err, "max_error_cm": err_max, "lines_s": lines_s,
                       "full_settled": bool(got["full"].settled.all()),
                       "full_diverged": bool(got["full"].status["diverged"]),
                       "pareto": pareto({r: (wall[r], err[r]) for r in RUNGS}),
                       **{f"cheapest_within_{tol}cm": _cheapest(err, tol) for tol in TOLERANCES_CM}}
                rows.append(row)
                log(f"  {name:10s} {m:10s} {sweep:13s} " + "  ".join(
                    f"{r} {wall[r]:6.2f} s {err[r]:5.2f} cm" for r in RUNGS)
                    + f"  lines {lines_s:5.2f} s; within 0.1: {row['cheapest_within_0.1cm']}, "
                      f"0.5: {row['cheapest_within_0.5cm']}")
    return {"rows": rows, "skipped": skipped, "quick": bool(quick), "summary": _summary(rows)}


def _summary(rows) -> dict:
    from ..ladder import RUNGS

    if not rows:
        return {}
    tot = {r: float(sum(x["wall_s"][r] for x in rows)) for r in RUNGS}
    mean_err = {r: float(np.mean([x["error_cm"][r] for x in rows])) for r in RUNGS}
    speedup = {r: float(np.median([x["wall_s"]["full"] / max(x["wall_s"][r], 1e-12) for x in rows])) for r in RUNGS}
    picks = {f"within_{tol}cm": {r: sum(x[f"cheapest_within_{tol}cm"] == r for x in rows) for r in RUNGS}
             for tol in TOLERANCES_CM}
    return {"total_wall_s": tot, "mean_error_cm": mean_err, "median_speedup_vs_full": speedup,
            "total_lines_s": float(sum(x["lines_s"] for x in rows)), "cheapest_counts": picks,
            "pareto_of_totals": pareto({r: (tot[r], mean_err[r]) for r in RUNGS})}


def report(res: dict) -> str:
    """The result as text: per muscle-sweep, then the totals."""
    from ..ladder import RUNGS

    out = [f"{'scene':10s} {'muscle':10s} {'sweep':13s} " + " ".join(f"{r + ' s':>9s} {r + ' cm':>10s}" for r in RUNGS)
           + f" {'lines s':>8s}  cheapest <=0.1 / <=0.5 cm"]
    for x in res["rows"]:
        out.append(f"{x['scene']:10s} {x['muscle']:10s} {x['sweep']:13s} "
                   + " ".join(f"{x['wall_s'][r]:9.2f} {x['error_cm'][r]:10.2f}" for r in RUNGS)
                   + f" {x['lines_s']:8.2f}  {x['cheapest_within_0.1cm']} / {x['cheapest_within_0.5cm']}")
    s = res.get("summary") or {}
    if s:
        out.append("totals [s]: " + ", ".join(f"{r} {s['total_wall_s'][r]:.1f}" for r in RUNGS)
                   + f"; lines {s['total_lines_s']:.1f}")
        out.append("mean error against full [cm]: " + ", ".join(f"{r} {s['mean_error_cm'][r]:.2f}" for r in RUNGS))
        out.append("median speed-up over full: " + ", ".join(f"{r} {s['median_speedup_vs_full'][r]:.0f}x"
                                                            for r in RUNGS))
        for k, v in s["cheapest_counts"].items():
            out.append(f"cheapest rung {k.replace('_', ' ')}: " + ", ".join(f"{r} {n}" for r, n in v.items()))
        out.append(f"Pareto front of the totals: {' -> '.join(s['pareto_of_totals'])}")
    for sk in res.get("skipped", []):
        out.append(f"skipped {sk}")
    return "\n".join(out)


def figure(res: dict):
    """Speed-accuracy chart: every rung x muscle-sweep (time per muscle-sweep vs error against full),
    each muscle-sweep's Pareto set joined, the rungs' totals' front in black."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from ..ladder import RUNGS

    fig, ax = plt.subplots(figsize=(7.5, 5))
    colours = dict(zip(RUNGS, ("tab:green", "tab:blue", "tab:orange", "tab:red")))
    floor = 1e-3  # full's own error is zero: drawn at the floor of the log axis
    for x in res["rows"]:
        pts = {r: (x["wall_s"][r], max(x["error_cm"][r], floor)) for r in RUNGS}
        front = x["pareto"]
        ax.plot([pts[r][0] for r in front], [pts[r][1] for r in front], "-", color="0.8", lw=0.8, zorder=1)
    for r in RUNGS:
        xs = [x["wall_s"][r] for x in res["rows"]]
        ys = [max(x["error_cm"][r], floor) for x in res["rows"]]
        ax.scatter(xs, ys, color=colours[r], label=r, s=22, zorder=2)
    s = res.get("summary") or {}
    if s:
        n = max(len(res["rows"]), 1)
        fr = s["pareto_of_totals"]
        ax.plot([s["total_wall_s"][r] / n for r in fr], [max(s["mean_error_cm"][r], floor) for r in fr], "k--",
                lw=1.2, label="front of the means", zorder=3)
    for tol in TOLERANCES_CM:
        ax.axhline(tol, color="0.5", lw=0.6, ls=":")
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("Simulation time per muscle-sweep (s)")
    ax.set_ylabel("Fibre moment-arm error against full, RMS (cm)")
    ax.set_title("Ladder of fibre models: speed against accuracy")
    ax.legend(fontsize=8)
    fig.tight_layout()
    return fig
