"""Why the slice count does not converge: the fibres' geometry at several slice counts, without
dynamics (benchmarks/README.md, "Eighteenth session"; issue 11 item 2).

Two questions, per muscle of a scene and per slice count (the ``n_slices`` factor of
``warpmuscle bench accuracy``: the count for a muscle written with 20 slices; each muscle scales it
by its own count / 20):

1. *At rest*, does the fibres' mean length converge as the slices get finer, and does the centre
   line's? A fibre's polyline through finer samples of one smooth curve can only get longer, by
   less each time (O(h^2)); a fibre whose length grows by the same each doubling has jumps between
   consecutive slices. Printed: mean fibre length, the centre line's (through each slice's mean
   fibre node), and the largest excess of one segment over the centre line's (a jump) [mm].
2. *Through the sweep*, on the ``kinematic`` rung (the bones move the fibres; no dynamics), how
   far the fibre mean moment arm at each count is from the finest count's (RMS [cm]), with each
   fibre's length measured as its polyline (the study's) and as a natural cubic spline through the
   same nodes (chord-length parameter): what a smoother length would gain.

    python benchmarks/slice_geometry.py --scene lower_limb --counts 20,40,80 --rest-counts 20,40,80,160 \\
        --output benchmarks/results/slice_geometry_lower_limb.json
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time

import numpy as np
from scipy.interpolate import CubicSpline

from warpmuscle.bench.accuracy import _fibres
from warpmuscle.lines import moment_arm_fd, smooth_poly
from warpmuscle.scene import load_scene
from warpmuscle.sim import SimParams
from warpmuscle.sim.sweep import SweepSettings
from warpmuscle.simulate import simulate_sweep


def _ints(text):
    return [int(x) for x in text.split(",") if x.strip()]


def polyline_lengths(nodes) -> np.ndarray:
    """(..., S, n, 3) fibre nodes -> (..., n) polyline lengths."""
    return np.linalg.norm(np.diff(nodes, axis=-3), axis=-1).sum(axis=-2)


def spline_lengths(nodes, sub: int = 8) -> np.ndarray:
    """(F, S, n, 3) -> (F, n): the length of a natural cubic spline through each fibre's nodes
    (chord-length parameter), sampled ``sub`` times per segment."""
    F, S, n, _ = nodes.shape
    t = np.concatenate([np.zeros((F, 1, n)), np.cumsum(np.linalg.norm(np.diff(nodes, axis=1), axis=-1), axis=1)],
                       axis=1)
    out = np.empty((F, n))
    for f in range(F):
        for k in range(n):
            tt = np.linspace(0.0, t[f, -1, k], (S - 1) * sub + 1)
            out[f, k] = np.linalg.norm(np.diff(CubicSpline(t[f, :, k], nodes[f, :, k], bc_type="natural")(tt), axis=0),
                                       axis=-1).sum()
    return out


def rest_geometry(nodes) -> dict:
    """Mean fibre length, centre line length and the largest one-segment excess [m] of (S, n, 3)."""
    seg = np.linalg.norm(np.diff(nodes, axis=0), axis=-1)  # (S-1, n)
    centre = nodes.mean(axis=1)
    cseg = np.linalg.norm(np.diff(centre, axis=0), axis=-1)
    return {"slices": int(nodes.shape[0]), "fibre_length_m": float(seg.sum(0).mean()),
            "fibre_length_max_m": float(seg.sum(0).max()), "centre_line_m": float(cseg.sum()),
            "largest_segment_excess_m": float((seg.mean(1) - cseg).max())}


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--scene", default="lower_limb")
    ap.add_argument("--muscles", default="", help="comma-separated (default every muscle)")
    ap.add_argument("--counts", default="20,40,80", help="slice counts for the sweep, coarse to fine")
    ap.add_argument("--rest-counts", default="20,40,80,160", help="slice counts for the rest geometry")
    ap.add_argument("--cache-dir", default=".warpmuscle_cache")
    ap.add_argument("--output", default=None, help="JSON file")
    args = ap.parse_args()
    t0 = time.perf_counter()
    sc = load_scene(args.scene)
    muscles = [m for m in args.muscles.split(",") if m] or list(sc.muscles)
    counts, rest_counts = _ints(args.counts), _ints(args.rest_counts)
    rest = {m: [] for m in muscles}
    for n in rest_counts:
        fib = _fibres(sc, muscles, {"n_slices": n}, args.cache_dir)
        for m in muscles:
            rest[m].append({"count": n, **rest_geometry(np.asarray(fib[m].fibre_nodes, float))})
    print(f"{args.scene}: rest geometry per slice count [mm] (fibre mean length / centre line / largest "
          "one-segment excess over the centre line's)")
    for m in muscles:
        print(f"  {m:28s} " + "   ".join(
            f"{r['slices']:3d}: {1e3 * r['fibre_length_m']:6.1f} / {1e3 * r['centre_line_m']:6.1f} / "
            f"{1e3 * r['largest_segment_excess_m']:4.2f}" for r in rest[m]))
    params = dataclasses.replace(SimParams(), model="kinematic")
    arms = {}
    for n in counts:
        fib = _fibres(sc, muscles, {"n_slices": n}, args.cache_dir)
        for sw in sc.sweeps:
            crossing = {m: f for m, f in fib.items() if sc.crosses(m, sw)}
            if not crossing:
                continue
            for fr in simulate_sweep(sc, sw, crossing, {"default": params}, SweepSettings()):
                nodes = np.asarray(fr.fibre_nodes, float)
                a = {kind: smooth_poly(moment_arm_fd(L, fr.angles), fr.angles).mean(axis=1).tolist()
                     for kind, L in (("polyline", polyline_lengths(nodes)), ("spline", spline_lengths(nodes)))}
                arms.setdefault(f"{fr.muscle}/{sw}", {})[n] = a
    fin = counts[-1]
    rms = {}
    print(f"kinematic rung, fibre mean moment arm against {fin} slices, RMS over the sweep [cm] "
          "(polyline length / spline length)")
    for ms, by in arms.items():
        rms[ms] = {n: {k: float(100 * np.sqrt(np.mean((np.asarray(by[n][k]) - np.asarray(by[fin][k])) ** 2)))
                       for k in ("polyline", "spline")} for n in counts[:-1]}
        print(f"  {ms:28s} " + "   ".join(f"{n} vs {fin}: {rms[ms][n]['polyline']:.3f} / {rms[ms][n]['spline']:.3f}"
                                           for n in counts[:-1]))
    print(f"({time.perf_counter() - t0:.0f} s)")
    if args.output:
        with open(args.output, "w") as fh:
            json.dump({"scene": args.scene, "counts": counts, "rest_counts": rest_counts, "rest": rest,
                       "moment_arm_rms_cm": rms, "moment_arms_m": arms}, fh, indent=1)


if __name__ == "__main__":
    main()
