"""Compare the moment arms of two `warpmuscle run` files (e.g. CPU against CUDA, or before and after
a speed change): every dataset whose name ends in ``moment_arm`` present in both, per muscle-sweep
and line; prints the RMS and max difference [cm] and exits 1 if any RMS exceeds ``--tol-cm``.

Run:  python benchmarks/compare_moment_arms.py A.h5 B.h5 [--tol-cm 0.1]
"""

from __future__ import annotations

import argparse
import sys

import h5py
import numpy as np


def moment_arms(path: str) -> dict:
    out = {}
    with h5py.File(path, "r") as f:
        def visit(name, obj):
            if isinstance(obj, h5py.Dataset) and name.endswith("moment_arm"):
                a = np.asarray(obj[()], float)
                out[name] = a.mean(axis=-1) if a.ndim == 2 else a  # fibres: their mean per frame
        f.visititems(visit)
    return out


def compare(a: str, b: str, tol_cm: float) -> tuple[list, bool]:
    ma, mb = moment_arms(a), moment_arms(b)
    rows, ok = [], True
    for k in sorted(set(ma) & set(mb)):
        if ma[k].shape != mb[k].shape:
            rows.append((k, np.nan, np.nan, "shape differs"))
            ok = False
            continue
        d = (ma[k] - mb[k]) * 100.0
        rms, mx = float(np.sqrt(np.nanmean(d ** 2))), float(np.nanmax(np.abs(d)))
        bad = not rms <= tol_cm
        ok &= not bad
        rows.append((k, rms, mx, "FAIL" if bad else ""))
    if not rows:
        ok = False
    return rows, ok


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("a")
    ap.add_argument("b")
    ap.add_argument("--tol-cm", type=float, default=0.1, help="largest RMS difference allowed per dataset [cm]")
    args = ap.parse_args(argv)
    rows, ok = compare(args.a, args.b, args.tol_cm)
    print(f"{'dataset':70s} {'rms cm':>8s} {'max cm':>8s}")
    for k, rms, mx, note in rows:
        print(f"{k:70s} {rms:8.4f} {mx:8.4f} {note}")
    worst = max((r[1] for r in rows if np.isfinite(r[1])), default=np.nan)
    print(f"{len(rows)} moment-arm datasets compared; worst RMS {worst:.4f} cm; tolerance {args.tol_cm} cm RMS: "
          f"{'OK' if ok else 'EXCEEDED'}")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
