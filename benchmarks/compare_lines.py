"""Does the study's answer (which line is best) survive a change that should not matter? Two run files compared.

For two `warpmuscle run` files of the same scene (e.g. the study run up and with
``--set sweep.direction='"down"'``, or before and after a change), per muscle-joint pair: the best
line of each and its error, the line whose error changed most, and the improved adaptive line's
goal (at most the best common line's error, thesis Section 6; ``lines.goal_table``) in each, with
the pairs where it turns; then the goal counts at every threshold. Errors: RMS against the fibres'
tendon excursion, ``fd_poly`` (the study's default method), cm.

    python benchmarks/compare_lines.py A.h5 B.h5 [--method fd_poly] [--threshold 1]
"""

from __future__ import annotations

import argparse

import numpy as np

from warpmuscle import lines as L
from warpmuscle.errors import WarpMuscleError
from warpmuscle.h5.run import open_run, read_metrics


def by_pair(rows: list, method: str) -> dict:
    """{(muscle, joint): {line: RMS error [cm]}} of the finite rows of ``method``."""
    out = {}
    for r in rows:
        if r["method"] == method and np.isfinite(r["rms_cm"]):
            out.setdefault((r["muscle"], r["joint"]), {})[r["line"]] = float(r["rms_cm"])
    return out


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("a")
    ap.add_argument("b")
    ap.add_argument("--method", default="fd_poly")
    ap.add_argument("--threshold", type=float, default=L.GOAL_THRESHOLD_DEG, help="the goal's adaptive threshold [deg]")
    args = ap.parse_args()
    rows = {}
    for name in (args.a, args.b):
        try:
            with open_run(name) as f:  # a clear error for a missing file or one that is not a run file
                rows[name] = read_metrics(f)
        except WarpMuscleError as exc:
            raise SystemExit(f"compare_lines: {exc}") from None
    A, B = (by_pair(rows[n], args.method) for n in (args.a, args.b))
    best = {n: L.best_line_grid(rows[n], args.method)[2] for n in (args.a, args.b)}  # as `report` picks them
    ga = {(g["muscle"], g["joint"]): g for g in L.goal_table(rows[args.a], args.threshold, args.method)}
    gb = {(g["muscle"], g["joint"]): g for g in L.goal_table(rows[args.b], args.threshold, args.method)}
    print(f"A = {args.a}, B = {args.b}; {args.method}, RMS error against the fibres [cm]\n")
    print(f"| pair | best line A | best line B | largest change of a line's error (line) | improved adaptive "
          f"{args.threshold:g} deg - best common, A / B | goal A / B |")
    print("|---|---|---|---|---|---|")
    same = turned = 0
    for k in sorted(set(A) & set(B)):
        (ba, ea), (bb, eb) = best[args.a][k], best[args.b][k]
        same += ba == bb
        change = {n: abs(A[k][n] - B[k][n]) for n in A[k] if n in B[k]}
        worst = max(change, key=change.get)
        goal = ""
        if k in ga and k in gb:
            t = ga[k]["meets"] != gb[k]["meets"]
            turned += t
            goal = (f"{ga[k]['gap_cm']:+.3f} / {gb[k]['gap_cm']:+.3f} | {'yes' if ga[k]['meets'] else 'no'} / "
                    f"{'yes' if gb[k]['meets'] else 'no'}{' (turns)' if t else ''}")
        print(f"| {k[0]} {k[1]} | {ba} {ea:.3f} | {bb} {eb:.3f} | {change[worst]:.3f} ({worst}) | {goal} |")
    print(f"\nthe same best line: {same} of {len(set(A) & set(B))} pairs; the goal turns on {turned}")
    ca, cb = L.goal_count(rows[args.a], method=args.method), L.goal_count(rows[args.b], method=args.method)
    print("goal counts (pairs where the improved adaptive line is at most the best common line), A / B: " + ", ".join(
        f"{T:g} deg {ca[T][0]}/{ca[T][1]} | {cb[T][0]}/{cb[T][1]}" for T in sorted(set(ca) & set(cb))))


if __name__ == "__main__":
    main()
