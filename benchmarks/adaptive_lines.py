"""The adaptive lines on a scene: the goal table of issue 12, the best line per muscle and joint, the
moment-arm jumps and the cost of thresholds (tables for docs/action_lines.md).

Simulates every sweep of the scene once (or loads the frames from ``--frames``), gives each muscle its
reachable bones (``scene.reachable_bones`` with ``scene.bone_mesh``), then analyses every muscle with
the improved adaptive line as by default (re-projected onto the fibre-centroid line along the
slices, following it within 1 mm, nearly straight within min(5 deg, T), a merge at the neighbour's
place), with the thesis's fixed 5 deg straight limit instead, with the thesis's merge at the midpoint
instead, without re-projection, with the angle rules alone (no following), with the sixth session's
default (re-projection to the nearest point, angle rules alone), and with the thesis's line.

    python benchmarks/adaptive_lines.py [--scene lower_limb] [--threshold 2] [--frames /tmp/frames.pkl]
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import pickle
import time

import numpy as np

from warpmuscle import lines as L
from warpmuscle.scene import load_scene
from warpmuscle.simulate import preprocess_scene, simulate_sweep
from warpmuscle.study import kinematics_for, muscle_frames


def scene_frames(sc, cache_dir):
    """{(muscle, sweep): MuscleFrames with bones} and the simulation time."""
    fib = preprocess_scene(sc, list(sc.muscles), cache_dir=cache_dir)
    out, sim_s = {}, 0.0
    for sw in sc.sweeps:
        t = time.perf_counter()
        frames = simulate_sweep(sc, sw, fib)
        sim_s += time.perf_counter() - t
        for fr in frames:
            if fr.status["diverged"]:
                continue
            out[(fr.muscle, sw)] = muscle_frames(sc, fib[fr.muscle], fr)
    return out, sim_s


def with_bones(sc, m, mf):
    """A copy of ``mf`` carrying the muscle's reachable bones (what the study passes)."""
    reach = list(sc.reachable_bones(m))
    for b in (mf.origin_body, mf.insertion_body):
        if b not in reach and sc.bodies[b].mesh is not None:  # a body may have no mesh (bp3d_knee's pelvis)
            reach.append(b)
    kw = {f.name: getattr(mf, f.name) for f in dataclasses.fields(L.MuscleFrames) if f.init and hasattr(mf, f.name)}
    kw["bones"] = {b: (sc.bone_mesh(b).vertices, sc.bone_mesh(b).faces) for b in reach}
    return L.MuscleFrames(**kw)


def jumps_beyond_fibres(a, T) -> dict:
    """Largest frame-to-frame jump [cm] beyond the fibres' own raw finite differences
    (``max_jump_beyond_fibres_cm`` of the metrics rows) of the improved adaptive line (fd and fixed
    topology) and of the fibre-centroid line; the improved line's (fd) beyond the fibre-centroid
    line's own change (what its via points and topology add to a line without any); and the jump of
    the fibres' raw mean against their smoothed reference (how much the ground truth itself scatters
    from frame to frame)."""
    rows = {(r["line"], r["method"]): r for r in a.table()}
    name = L.adaptive_line_name(T)
    ma = a.moment_arms["fibres"]
    raw = L.line_metrics(np.asarray(ma["fd"]).mean(axis=1), ma["fd_poly"])
    fd = np.asarray(a.moment_arms[name]["fd"]).reshape(-1)
    centroid = np.asarray(a.moment_arms["fibre_centroid"]["fd"]).reshape(-1)
    return {"fd_beyond_fibres": rows[(name, "fd")]["max_jump_beyond_fibres_cm"],
            "fd_beyond_centroid": float(100 * np.nanmax(np.abs(np.diff(fd - centroid)))),
            "fixed_topology_beyond_fibres": rows[(name, "fixed_topology")]["max_jump_beyond_fibres_cm"],
            "centroid_beyond_fibres": rows[("fibre_centroid", "fd")]["max_jump_beyond_fibres_cm"],
            "fibres_raw_excess": 100 * raw["max_jump_excess"]}


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--scene", default="lower_limb")
    ap.add_argument("--threshold", type=float, default=2.0, help="the one threshold of the goal table [deg]")
    ap.add_argument("--frames", help="pickle of the simulated frames: read if present, else written")
    ap.add_argument("--cache-dir", default=".warpmuscle_cache")
    args = ap.parse_args()
    sc = load_scene(args.scene)
    if args.frames and os.path.exists(args.frames):
        d = pickle.load(open(args.frames, "rb"))
        frames, sim_s = d["muscle_frames"], d.get("simulation_s", float("nan"))
    else:
        frames, sim_s = scene_frames(sc, args.cache_dir)
        if args.frames:
            pickle.dump({"scene": args.scene, "muscle_frames": frames, "simulation_s": sim_s}, open(args.frames, "wb"))
    variants = {"default": L.AdaptiveSettings(),
                "straight limit 5 deg (thesis)": L.AdaptiveSettings(straight_within_threshold=False),
                "merge at the midpoint (thesis)": L.AdaptiveSettings(merge_to_neighbour=False),
                "bones only (no re-projection)": L.AdaptiveSettings(reproject=False),
                "angle rules alone (follow_within_mm 0)": L.AdaptiveSettings(follow_within_mm=0.0),
                "re-projection to the nearest point, angle rules alone (sixth session's default)":
                    L.AdaptiveSettings(reproject_along="nearest", follow_within_mm=0.0)}
    rows = {v: [] for v in variants}
    lines_s = {v: 0.0 for v in variants}
    beyond = {}  # (muscle, joint): jumps beyond the fibres' own frame-to-frame change
    frames = {k: with_bones(sc, k[0], mf) for k, mf in frames.items()}
    for (m, sw), mf in frames.items():
        kin = kinematics_for(sc, sw)
        for v, settings in variants.items():
            t = time.perf_counter()
            a = L.analyse_muscle(kin, mf, adaptive=settings)
            lines_s[v] += time.perf_counter() - t
            rows[v] += a.table()
            if v == "default":
                beyond.setdefault((m, kin.joint), {}).update(jumps_beyond_fibres(a, args.threshold))
            elif v.startswith("re-projection to the nearest point"):
                j = jumps_beyond_fibres(a, args.threshold)
                beyond.setdefault((m, kin.joint), {}).update(
                    {"before_fd_beyond_fibres": j["fd_beyond_fibres"],
                     "before_fd_beyond_centroid": j["fd_beyond_centroid"]})
    T = args.threshold
    print(f"# scene {args.scene}: {len(frames)} muscle-joint pairs; simulation {sim_s:.1f} s; "
          f"lines (all lines, 12 thresholds x 2 adaptive lines, 3 methods) {lines_s['default']:.1f} s\n")
    for v in variants:
        c = L.goal_count(rows[v])
        print(f"pairs meeting the goal, improved line, {v}: "
              + ", ".join(f"{t:g} deg {k}/{n}" for t, (k, n) in c.items()))
    c = L.goal_count(rows["default"], thesis=True)
    print("pairs meeting the goal, thesis line: " + ", ".join(f"{t:g} deg {k}/{n}" for t, (k, n) in c.items()))
    g = L.goal_table(rows["default"], T)
    print(f"\n## goal table at {T:g} deg (fd_poly RMS against the fibres, cm)\n")
    print(L.format_markdown(g))
    print(f"\n{sum(r['meets'] for r in g)} of {len(g)} pairs; median gap {np.median([r['gap_cm'] for r in g]):.3f} cm\n")
    cand = list(L.COMMON_LINES) + list(L.DEFORMABLE_LINES) + [L.adaptive_line_name(T), L.adaptive_line_name(T, True)]
    print(f"## best line per muscle and joint (fd_poly RMS, cm; candidates: {', '.join(cand)})\n")
    muscles, joints, cells = L.best_line_grid(rows["default"], lines=cand)
    grid = [{"muscle": m, **{j: (f"{cells[(m, j)][0]} {cells[(m, j)][1]:.3f}" if (m, j) in cells else "")
                             for j in joints}} for m in muscles]
    print(L.format_markdown(grid))
    print(f"\n## moment-arm jumps of adaptive_{T:g}deg (cm): largest frame-to-frame change, and of its error\n")
    name = L.adaptive_line_name(T)
    jr = {}
    for r in rows["default"]:
        if r["line"] == name and r["method"] in ("fd", "fixed_topology"):
            d = jr.setdefault((r["muscle"], r["joint"]), {"muscle": r["muscle"], "joint": r["joint"]})
            d[f"{r['method']}_jump"] = r["max_jump_cm"]
            d[f"{r['method']}_excess"] = r["max_jump_excess_cm"]
    for key, d in jr.items():
        d.update(beyond.get(key, {}))
    print(L.format_markdown(list(jr.values()), digits=2))
    print("\n(beyond_fibres: largest frame-to-frame change of the line's moment arm minus the fibres' mean "
          "finite-difference moment arm, i.e. beyond the fibres' own change, frame by frame; fibres_raw: "
          "the same of the fibres' raw mean against their smoothed reference; centroid: the fibre-centroid "
          "line's, which has no topology; fd_beyond_centroid: the line's beyond the fibre-centroid line's "
          "own change, i.e. what its via points and their topology add; before_*: the same with the sixth "
          "session's default, re-projection to the nearest point and the angle rules alone)")
    # the cost of thresholds, on one muscle
    (m, sw), mf = next(iter(frames.items()))
    kin = kinematics_for(sc, sw)
    print(f"\n## cost of thresholds ({m}, {sw}; seconds, best of 3)\n")
    out = []
    for n in (1, 12, 24):
        th = tuple(np.linspace(1, 24, n)) if n > 1 else (3.0,)
        row = {"thresholds": n}
        for which in ("adaptive", "adaptive_thesis"):
            best = np.inf
            for _ in range(3):
                t = time.perf_counter()
                L.compute_action_lines(kin, mf, thresholds_deg=th, lines=[which])
                best = min(best, time.perf_counter() - t)
            row[which + "_s"] = best
        out.append(row)
    print(L.format_markdown(out))


if __name__ == "__main__":
    main()
