"""Where methods fail.

1. Integrator maps over (dt, stiffness): a muscle (the default scene's psoas with its fibres) is
   stepped while the femur turns 10 deg; every (dt, stiffness) pair is one world of one batch
   (semi-implicit Euler: the per-world time step ``dt_scale``; XPBD: one batch per dt). A cell is
   marked diverged when the world is flagged (NaN/inf or runaway speed). The analytic explicit
   bound dt = 2 / omega_max (Gershgorin, per world) is drawn on the map.
2. The adaptive line: via-point count against threshold and what the moment arm does, by the
   thesis's finite differences and by the fixed-topology method (largest jump
   between frames), for the muscles of a study.
"""

from __future__ import annotations

import numpy as np

from ..sim import SimParams, SolverSemiImplicit, SolverXPBD, stability_bound

__all__ = ["integrator_map", "adaptive_blowup", "figure_map", "figure_adaptive"]

DTS = [2.5e-5, 5e-5, 1e-4, 2e-4, 4e-4, 8e-4, 1.6e-3]
FREQS = [500.0, 1000.0, 1500.0, 3000.0, 6000.0]


def _psoas_model(params_list, n_fibres: int = 25):
    from ..scene import load_scene
    from ..setup import build_scene_model, preprocess_setup, resolve_bones, resolve_muscle
    from ..sim.sweep import poses_array

    s = load_scene("lower_limb")
    m = resolve_muscle(s, "psoas_r")
    res = preprocess_setup(m, m.params.replace(n_fibres=n_fibres))
    model, order = build_scene_model(resolve_bones(s), [(m, res, p, f"w{k}") for k, p in enumerate(params_list)])
    poses = poses_array(s.skeleton.poses({"hip_flexion_r": np.deg2rad([0.0, 10.0])}), order)
    return model, poses


def _drive(model, solver, poses, dt: float, steps: int):
    c = model.control()
    c.set_poses(poses[0], poses[1])
    s0, s1 = model.state(), model.state()
    for n in range(steps):
        c.alpha = min(1.0, (n + 1) / (0.5 * steps))
        solver.step(s0, s1, c, dt)
        s0, s1 = s1, s0
        solver.damp(s0, dt)
        if n % 2 == 0:
            solver.collide(s0, c)
        if n % 10 == 0:
            solver.check_divergence(s0)
    solver.check_divergence(s0)
    return [w["diverged"] for w in solver.status()]


def integrator_map(quick: bool = False, steps: int = 400, log=print, dts=None, freqs=None, n_fibres: int = 25) -> dict:
    dts = list(dts or (DTS[1:6] if quick else DTS))
    freqs = list(freqs or (FREQS[:4] if quick else FREQS))
    base = dts[0]
    out = {"dts": dts, "frequencies": freqs, "steps": steps}
    # semi-implicit: one batch, dt per world through dt_scale
    params = [SimParams(stiffness_frequency=f, dt_scale=dt / base) for dt in dts for f in freqs]
    model, poses = _psoas_model(params, n_fibres)
    div = _drive(model, SolverSemiImplicit(model), poses, base, steps)
    out["semi_implicit"] = np.array(div).reshape(len(dts), len(freqs)).tolist()
    bound = [[stability_bound(model, base, world=k * len(freqs) + j).dt_max * (dts[k] / base)
              for j in range(len(freqs))] for k in range(len(dts))]
    # dt_max from stability_bound includes the world's dt_scale; undo it to get the bound itself
    out["explicit_bound_s"] = [float(np.mean([bound[k][j] for k in range(len(dts))])) for j in range(len(freqs))]
    log(f"  semi-implicit map: {sum(div)} of {len(div)} cells diverged")
    # XPBD: one batch per dt (its dt enters the compliance)
    xp = []
    for dt in dts:
        m2, p2 = _psoas_model([SimParams(stiffness_frequency=f) for f in freqs], n_fibres)
        xp.append(_drive(m2, SolverXPBD(m2, iterations=8), p2, dt, steps))
    out["xpbd"] = xp
    log(f"  xpbd map: {int(np.sum(xp))} of {np.size(xp)} cells diverged")
    return out


def adaptive_blowup(study_result) -> dict:
    """Via-point counts and moment-arm jumps per threshold from a StudyResult."""
    rows = []
    for (muscle, sweep), a in study_result.analyses.items():
        for res in (a.adaptive, a.adaptive_thesis):  # the improved line (with bones) and the thesis's
            if res is None:
                continue
            for k, T in enumerate(res.thresholds_deg):
                name = list(res.lines)[k]
                ma = a.moment_arms[name]
                jumps = {m: float(100 * np.nanmax(np.abs(np.diff(ma[m][:, 0])))) for m in ("fd", "fixed_topology")}
                rows.append({"muscle": muscle, "sweep": sweep, "line": name, "threshold_deg": float(T),
                             "max_via_points": int(res.via_point_count[k].max()), "blown_up": bool(res.blown_up[k]),
                             **{f"max_jump_{m}_cm": v for m, v in jumps.items()}})
    return {"rows": rows}


def figure_map(res: dict):
    from ..plots import _figure

    fig = _figure(figsize=(11, 4.5), layout="constrained")
    dts, freqs = np.array(res["dts"]), np.array(res["frequencies"])
    for k, name in enumerate(("semi_implicit", "xpbd")):
        ax = fig.add_subplot(1, 2, k + 1)
        M = np.array(res[name], float)
        ax.pcolormesh(np.arange(len(freqs) + 1), np.arange(len(dts) + 1), M, cmap="RdYlGn_r", vmin=0, vmax=1,
                      edgecolors="w", linewidth=1)
        ax.set_xticks(np.arange(len(freqs)) + 0.5, [f"{f:g}" for f in freqs])
        ax.set_yticks(np.arange(len(dts)) + 0.5, [f"{d:.1e}" for d in dts])
        ax.set_xlabel("Stiffness frequency omega0 (rad/s)")
        ax.set_ylabel("Time step dt (s)")
        ax.set_title(f"{name}: red = diverged", fontsize=10)
        if name == "semi_implicit":
            b = np.array(res["explicit_bound_s"])
            y = np.interp(np.log(b), np.log(dts), np.arange(len(dts))) + 0.5
            ax.plot(np.arange(len(freqs)) + 0.5, y, "k--", lw=1.5, label="explicit bound 2/omega_max")
            ax.legend(fontsize=8, loc="upper right")
    return fig


def figure_adaptive(res: dict):
    from ..plots import _figure

    fig = _figure(figsize=(12, 4.5), layout="constrained")
    ax1, ax2 = fig.subplots(1, 2)
    by = {}
    for r in res["rows"]:
        kind = "thesis" if "thesis" in r.get("line", "thesis") else "improved"
        by.setdefault((r["muscle"], r["sweep"], kind), []).append(r)
    for (m, s, kind), rows in by.items():
        T = [r["threshold_deg"] for r in rows]
        ax1.plot(T, [r["max_via_points"] for r in rows], "o-", label=f"{m} / {s} ({kind})")
        ax2.plot(T, [r["max_jump_fd_cm"] for r in rows], "o-", label=f"{m} / {s} ({kind}) FD")
        ax2.plot(T, [r["max_jump_fixed_topology_cm"] for r in rows], "x--", color=ax2.lines[-1].get_color())
    ax1.set_yscale("log")
    ax1.set_xlabel("Adaptive threshold (deg)")
    ax1.set_ylabel("Largest via-point count over the sweep")
    ax1.legend(fontsize=7)
    ax2.set_yscale("log")
    ax2.set_xlabel("Adaptive threshold (deg)")
    ax2.set_ylabel("Largest moment-arm jump between frames (cm)")
    ax2.set_title("solid: thesis finite differences, dashed: fixed topology", fontsize=9)
    ax2.legend(fontsize=7)
    return fig
