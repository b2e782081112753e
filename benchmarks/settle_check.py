"""Is every frame settled enough? A scene at its settle tolerances against the same at 10x tighter.

Issue 11 item 1: tightening the settle tolerances 10x must move no muscle's fibre mean moment arm
(the study's ground truth: thesis eq. 14 per fibre, 4th-order polynomial, the mean over the fibres)
by more than 0.05 cm, RMS over the sweep. This runs ``warpmuscle run`` twice per scene, as given and
with ``sweep.settle_length`` and ``sweep.settle_speed`` divided by ``--factor`` (and
``sweep.max_substeps`` raised to ``--reference-substeps``, 6000 by default, as the earlier
measurements did), and prints per muscle-sweep the RMS and largest difference, at which frame, and
both runs' substeps; the tight run's unsettled frames are named (its frames at the budget are the
reference's own limit: a frame it leaves moving starts its next frames from another place, so
where it names frames, rerun with a larger ``--reference-substeps``).

    python benchmarks/settle_check.py [--scene lower_limb] [--scene lhdl_hip] [--workers 2]
        [--muscles a,b] [--set sweep.settle_tests=2] [--factor 10] [--aim 0.05]
        [--reference-substeps 6000] [--folder settle_check] [--output results.json]

``--set`` goes to both runs (the rule being checked); the run files stay in ``--folder``, so a
second call with the same arguments reuses them (``warpmuscle run`` resumes a finished run file).
Exit status 1 when a muscle-sweep is over ``--aim``.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import time

import numpy as np

DEFAULTS = {"sweep.settle_length": 2.0e-3, "sweep.settle_speed": 0.05}


def fibre_moment_arms(path: str) -> dict:
    """{(muscle, sweep): (fibre mean moment arm (frames,) [m], substeps)} of a run file."""
    import h5py

    out = {}
    with h5py.File(path, "r") as f:
        for m in f["muscles"]:
            for s in f["muscles"][m]:
                g = f["muscles"][m][s]
                if "fibres" in g:
                    out[(m, s)] = (np.nanmean(g["fibres/moment_arm_smoothed"][()], axis=1),
                                   int(g["simulation/steps"][()].sum()))
    return out


def compare(base: str, tight: str) -> list[dict]:
    """Per muscle-sweep in both files: RMS and largest difference [cm], the frame, both substeps."""
    a, b = fibre_moment_arms(base), fibre_moment_arms(tight)
    rows = []
    for k in sorted(set(a) & set(b)):
        d = (a[k][0] - b[k][0]) * 100
        rows.append({"muscle": k[0], "sweep": k[1], "rms_cm": float(np.sqrt(np.mean(d ** 2))),
                     "max_cm": float(np.abs(d).max()), "at_frame": int(np.abs(d).argmax()),
                     "substeps": a[k][1], "substeps_tight": b[k][1]})
    return sorted(rows, key=lambda r: -r["rms_cm"])


def _tight(assignments: list, factor: float, budget: int = 6000) -> list:
    """``--set`` items with the settle tolerances (given or default) divided by ``factor`` and the
    substep budget per frame ``budget``."""
    from warpmuscle.config import parse_assignments

    given = parse_assignments(assignments, "--set")
    out = [a for a in assignments if a.split("=", 1)[0].strip() not in DEFAULTS]
    for key, default in DEFAULTS.items():
        out.append(f"{key}={float(given.get(key, default)) / factor!r}")
    out.append(f"sweep.max_substeps={int(budget)}")
    return out


def _run(scene: str, muscles, assignments: list, output: str, workers: int) -> str:
    cmd = [sys.executable, "-m", "warpmuscle.cli", "run", "-q", "-j", str(workers), "--scene", scene,
           "--allow-unsettled", "-o", output]
    if muscles:
        cmd += ["--muscles", muscles]
    for a in assignments:
        cmd += ["--set", a]
    p = subprocess.run(cmd, capture_output=True, text=True)
    if p.returncode not in (0, 1):  # 1: a diverged world (named below), still written
        raise SystemExit(f"settle_check: `{' '.join(cmd)}` failed:\n{p.stderr.strip().splitlines()[-1]}")
    return p.stdout


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--scene", action="append", help="scene name or path (repeatable; default lower_limb)")
    ap.add_argument("--muscles", help="comma-separated subset")
    ap.add_argument("--set", dest="assignments", action="append", default=[], metavar="KEY=VALUE",
                    help="a setting of the rule being checked (both runs)")
    ap.add_argument("--factor", type=float, default=10.0, help="how much tighter the reference is (default 10)")
    ap.add_argument("--aim", type=float, default=0.05, help="[cm] largest RMS difference allowed (default 0.05)")
    ap.add_argument("--reference-substeps", type=int, default=6000,
                    help="the tight run's substep budget per frame before its refinements (default 6000)")
    ap.add_argument("--workers", "-j", type=int, default=os.cpu_count() or 1)
    ap.add_argument("--folder", default="settle_check", help="where the run files are kept")
    ap.add_argument("--output", help="results JSON")
    args = ap.parse_args()
    if not args.factor > 1:
        raise SystemExit(f"settle_check: --factor {args.factor}: must be above 1")
    if not args.aim > 0 or args.workers < 1 or args.reference_substeps < 1:
        raise SystemExit("settle_check: --aim must be positive, --workers and --reference-substeps at least 1")
    from warpmuscle.config import parse_assignments
    from warpmuscle.errors import WarpMuscleError

    try:
        parse_assignments(args.assignments, "--set")
        tight = _tight(args.assignments, args.factor, args.reference_substeps)
    except WarpMuscleError as exc:
        raise SystemExit(f"settle_check: {exc}") from None
    os.makedirs(args.folder, exist_ok=True)
    t0, results, over = time.perf_counter(), {}, False
    for scene in args.scene or ["lower_limb"]:
        tag = os.path.splitext(os.path.basename(scene))[0]
        files = [os.path.join(args.folder, f"{tag}_{kind}.h5") for kind in ("base", "tight")]
        notes = [_run(scene, args.muscles, a, f, args.workers) for a, f in zip((args.assignments, tight), files)]
        rows = compare(*files)
        results[scene] = {"rows": rows, "tight_unsettled": [ln for ln in notes[1].splitlines()
                                                            if ln.startswith("UNSETTLED")]}
        print(f"== {scene}: fibre mean moment arm, {' '.join(args.assignments) or 'defaults'} against "
              f"{args.factor:g}x tighter (RMS over the sweep; aim {args.aim} cm)")
        print(f"  {'muscle':26s} {'sweep':13s} {'rms cm':>7s} {'max cm':>7s} frame {'substeps':>9s} {'tight':>9s}")
        for r in rows:
            flag = "  OVER" if r["rms_cm"] > args.aim else ""
            over |= bool(flag)
            print(f"  {r['muscle']:26s} {r['sweep']:13s} {r['rms_cm']:7.4f} {r['max_cm']:7.4f} {r['at_frame']:5d} "
                  f"{r['substeps']:9d} {r['substeps_tight']:9d}{flag}")
        print(f"  substeps {sum(r['substeps'] for r in rows)} / {sum(r['substeps_tight'] for r in rows)}")
        for ln in results[scene]["tight_unsettled"]:
            print(f"  reference: {ln}")
    if args.output:
        with open(args.output, "w") as fh:
            json.dump({"results": results, "set": args.assignments, "factor": args.factor, "aim_cm": args.aim,
                       "reference_substeps": args.reference_substeps,
                       "wall_s": time.perf_counter() - t0, "machine": platform.processor() or platform.machine(),
                       "command": " ".join(sys.argv)}, fh, indent=1)
    return 1 if over else 0


if __name__ == "__main__":
    sys.exit(main())
