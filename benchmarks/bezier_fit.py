"""How near the quadratic and cubic lines' rest curves lie to the path they are fitted to.

The quadratic and cubic action lines take their control points from a Bezier fit to each muscle's
rest fibre-centroid path (origin centroid, interior slice centroids, insertion centroid). This
benchmark fits every muscle of a scene by the fit the lines use (``L.fit_bezier_controls``: the
curve nearest the path both ways) and by the linear least squares at chord-length parameters it
starts from, and prints per fit the two-sided RMS distance (sqrt of the mean squared distance path
-> curve plus curve -> path, with 1024 curve samples), the curve's farthest point from the path
polyline, how far the control points lie from the path, and the time. It needs only the
preprocessing (no simulation), so it measures the fit, not the moment-arm comparison the lines are
scored by.

    python benchmarks/bezier_fit.py [--scene lower_limb] [--scene lhdl_hip] [--scene bp3d_leg]
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from warpmuscle import lines as L
from warpmuscle.lines.bezier import _chord_least_squares, _to_polyline
from warpmuscle.scene import load_scene
from warpmuscle.simulate import preprocess_scene


def rest_path(fib) -> np.ndarray:
    """The rest fibre-centroid path the lines fit (as ``lines.curves._rest_centroid_path``)."""
    v = fib.mesh.vertices
    c = fib.fibre_nodes.mean(axis=1)
    return np.concatenate([v[fib.origin].mean(axis=0)[None], c[1:-1], v[fib.insertion].mean(axis=0)[None]])


def quality(P, X) -> tuple[float, float, float]:
    """(two-sided RMS [mm], farthest curve point from the path [mm], farthest control point from the path [mm])."""
    rms = float(np.sqrt((L.bezier_path_residuals(P, X, 1024) ** 2).sum()))
    c = L.bernstein_matrix(len(P) - 1, np.linspace(0.0, 1.0, 4001)) @ P
    far = float(np.linalg.norm(_to_polyline(c, X), axis=1).max())
    ctrl = max(float(np.linalg.norm(X - p, axis=1).min()) for p in P[1:-1])
    return 1e3 * rms, 1e3 * far, 1e3 * ctrl


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--scene", action="append", help="scene name (repeatable; default lower_limb)")
    ap.add_argument("--cache-dir", default=".warpmuscle_cache")
    args = ap.parse_args()
    for name in args.scene or ["lower_limb"]:
        sc = load_scene(name)
        fib = preprocess_scene(sc, list(sc.muscles), cache_dir=args.cache_dir)
        print(f"\n## {name}: two-sided RMS / farthest curve point / farthest control point [mm]; fit time\n")
        print("| muscle | points | degree | chord least squares | the lines' fit | fit s |")
        print("|---|---|---|---|---|---|")
        tot = {"chord": [], "fit": []}
        for m, f in fib.items():
            X = rest_path(f)
            for d in (2, 3):
                a = quality(_chord_least_squares(X, d), X)
                L.bezier._fit_cached.cache_clear()
                t = time.perf_counter()
                P = L.fit_bezier_controls(X, d)
                s = time.perf_counter() - t
                b = quality(P, X)
                tot["chord"].append(a[0])
                tot["fit"].append(b[0])
                print(f"| {m} | {len(X)} | {d} | {a[0]:.2f} / {a[1]:.1f} / {a[2]:.1f} | "
                      f"{b[0]:.2f} / {b[1]:.1f} / {b[2]:.1f} | {s:.3f} |")
        print(f"\nmean two-sided RMS over {len(tot['fit'])} fits: chord least squares {np.mean(tot['chord']):.2f} mm, "
              f"the lines' fit {np.mean(tot['fit']):.2f} mm")


if __name__ == "__main__":
    main()
