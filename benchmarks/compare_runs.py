"""Are two run files the same, dataset for dataset? Every dataset under ``muscles/`` of A is compared
with B's by ``np.array_equal`` (NaN equal to NaN); prints how many differ and the largest absolute
differences. The check that a speed change left the results bit for bit as they were.

    python benchmarks/compare_runs.py A.h5 B.h5      # exit status 1 if any dataset differs or is missing
"""

from __future__ import annotations

import argparse


def compare(a_path: str, b_path: str) -> dict:
    import h5py
    import numpy as np

    out = {"datasets": 0, "differ": [], "missing": []}
    with h5py.File(a_path, "r") as a, h5py.File(b_path, "r") as b:
        def visit(name, obj):
            if not isinstance(obj, h5py.Dataset):
                return
            path = f"muscles/{name}"
            if path not in b:
                out["missing"].append(path)
                return
            x, y = obj[()], b[path][()]
            out["datasets"] += 1
            floats = getattr(x, "dtype", None) is not None and x.dtype.kind == "f"
            if not np.array_equal(x, y, equal_nan=floats):
                big = float(np.nanmax(np.abs(x - y))) if floats and np.shape(x) == np.shape(y) else float("nan")
                out["differ"].append((big, path))

        a["muscles"].visititems(visit)
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("a")
    ap.add_argument("b")
    args = ap.parse_args(argv)
    r = compare(args.a, args.b)
    print(f"{r['datasets']} datasets, {len(r['differ'])} differ, {len(r['missing'])} missing from {args.b}")
    for big, path in sorted(r["differ"], key=lambda t: -t[0] if t[0] == t[0] else 0)[:10]:
        print(f"  {path}: largest |difference| {big:.3g}")
    for path in r["missing"][:10]:
        print(f"  missing: {path}")
    return 1 if r["differ"] or r["missing"] else 0


if __name__ == "__main__":
    raise SystemExit(main())
