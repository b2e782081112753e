"""Preprocessing speed: the whole pipeline on a ~10k-vertex muscle with 100 fibres x 20 slices.

Run:  python benchmarks/benchmark_preprocess.py [--repeat 7] [--json out.json]

Prints the best-of-N time per stage (field, contours, matching + morphing, network) for the
generated 10k-vertex example muscle and, when ../shared/data is present, for the real meshes. The
issue's target is under 1 s for the whole preprocessing of the 10k-vertex muscle on this machine;
Kohout & Kukacka (2014) report under 170 ms for 64 fibres on a 10k-triangle muscle (C++/VTK).
Written in the scikit-image benchmark shape (a class with params, setup and time_*) so that asv can
also run it, and as a script that prints a table.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np

import warpmuscle as wm
from warpmuscle.preprocess import PreprocessParams, load_mesh, preprocess

SHARED = Path(__file__).resolve().parents[2] / "shared" / "data"


def cases():
    """(name, mesh thunk, origin, insertion) for every benchmarked muscle."""
    out = [("example 10k", lambda: wm.example_muscle(72, 138),
            {"end": "max", "distance": 0.006, "axis": [0, 0, 1]}, {"end": "min", "distance": 0.006, "axis": [0, 0, 1]})]
    if (SHARED / "lhdl" / "LHDL_R_psoas.stl").exists():
        out.append(("LHDL psoas", lambda: load_mesh(SHARED / "lhdl/LHDL_R_psoas.stl", units="mm", keep_largest=True),
                    {"end": "max", "distance": 15, "units": "mm", "axis": [0, 0, 1]},
                    {"end": "min", "distance": 10, "units": "mm", "axis": [0, 0, 1]}))
    if (SHARED / "bodyparts3d" / "rectus_femoris_r.obj").exists():
        out.append(("BP3D rectus femoris",
                    lambda: load_mesh(SHARED / "bodyparts3d/rectus_femoris_r.obj", units="mm", keep_largest=True),
                    {"end": "max", "distance": 10, "units": "mm", "axis": [0, 0, 1]},
                    {"end": "min", "distance": 25, "units": "mm", "axis": [0, 0, 1]}))
    return out


class PreprocessSuite:
    """asv-style suite: one parameter, the muscle."""

    params = [c[0] for c in cases()]
    param_names = ["muscle"]

    def setup(self, name):
        case = {c[0]: c for c in cases()}[name]
        self.mesh, self.o, self.i = case[1](), case[2], case[3]

    def time_preprocess(self, name):
        preprocess(self.mesh, self.o, self.i, PreprocessParams(n_fibres=100, n_slices=20))


def run(repeat: int):
    rows = []
    for name, make, o, i in cases():
        t = time.perf_counter()
        mesh = make()
        t_load = time.perf_counter() - t
        best = None
        for _ in range(repeat):
            t = time.perf_counter()
            res = preprocess(mesh, o, i, PreprocessParams(n_fibres=100, n_slices=20))
            total = time.perf_counter() - t
            if best is None or total < best[0]:
                best = (total, dict(res.timings))
        rows.append({"muscle": name, "vertices": mesh.vertex_count, "faces": len(mesh.faces),
                     "load_s": t_load, "total_s": best[0], **{f"{k}_s": v for k, v in best[1].items()},
                     "outside": int(res.outside.sum())})
    return rows


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=7)
    ap.add_argument("--json", help="write the figures here")
    args = ap.parse_args(argv)
    rows = run(args.repeat)
    stages = ["attachments", "field", "contours", "match_morph", "network"]
    head = f"{'muscle':22s} {'verts':>6s} {'faces':>6s} " + " ".join(f"{s:>11s}" for s in stages) + f" {'total':>8s}"
    print(f"preprocessing, 100 fibres x 20 slices, best of {args.repeat} (ms); {platform.processor() or platform.machine()}, "
          f"{os.cpu_count()} cores, Python {platform.python_version()}, numpy {np.__version__}")
    print(head)
    for r in rows:
        print(f"{r['muscle']:22s} {r['vertices']:6d} {r['faces']:6d} "
              + " ".join(f"{r[s + '_s'] * 1e3:11.1f}" for s in stages) + f" {r['total_s'] * 1e3:8.1f}")
    target = rows[0]["total_s"]
    print(f"target: whole preprocessing of the 10k-vertex muscle under 1 s -> {target * 1e3:.0f} ms "
          f"({'met' if target < 1.0 else 'NOT met'}); Kohout & Kukacka 2014: < 170 ms (64 fibres, 10k triangles)")
    if args.json:
        Path(args.json).write_text(json.dumps({"command": " ".join(sys.argv), "rows": rows,
                                               "machine": platform.platform()}, indent=2))


if __name__ == "__main__":
    main()
