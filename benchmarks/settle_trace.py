"""How far from its own equilibrium does the settle test stop a frame? Traced window by window.

The study's check of the settle tolerance (issue 11 item 1) compares a whole run with one 10x
tighter. That difference has two parts: where the test stops each frame short of the equilibrium
it is heading for, and where the next frames go from a slightly different start (a muscle that can
rest in more than one place follows its path: benchmarks/hysteresis.py). This benchmark measures
the first part alone. It runs a muscle-sweep with a tolerance no frame can meet, so every frame
runs ``--windows`` settle windows from the same start, and records every window's fibre lengths and
residuals; then, for each settle rule (the default's tolerances and tighter ones), it finds the
window where the rule would have stopped each frame and compares the fibre mean moment arm
(thesis eq. 14 on the mean fibre length, 4th-order polynomial) at those windows with the one at
each frame's last window: RMS over the sweep [cm], and the substeps the rule would have used.

    python benchmarks/settle_trace.py [--scene lower_limb] --muscle iliacus_r --sweep hip_flexion
        [--windows 30] [--output trace.json]

It wraps ``SweepLoop.block`` to read the solver's window residuals after each window (the same
loop ``warpmuscle run`` uses; nothing else changes).
"""

from __future__ import annotations

import argparse
import dataclasses
import json

import numpy as np


def trace(scene: str, muscle: str, sweep: str, windows: int, cache_dir: str) -> dict:
    """Every window of every frame of the muscle-sweep run ``windows`` windows per frame."""
    import warpmuscle.sim.sweep as SW
    from warpmuscle.scene import load_scene
    from warpmuscle.simulate import preprocess_scene, simulate_sweep

    frames: list = []
    block, frame = SW.SweepLoop.block, SW.SweepLoop.frame

    def frame_traced(self, prev, pose, tolerance_scale=1.0):
        frames.append([])
        return frame(self, prev, pose, tolerance_scale)

    def block_traced(self, fine=0):
        block(self, fine)
        rep = self.solver.settle_report()  # the window just ended (no world settles: every one is reported)
        frames[-1].append((self.solver.fibre_length.numpy().copy(), float(rep["residual"][0]),
                           float(rep["window_speed"][0]), self.window))

    st = dataclasses.replace(SW.SweepSettings(), settle_length=1e-12, settle_speed=1e-12, refine_substeps=0,
                             max_substeps=windows * SW.SweepSettings().check_interval)
    SW.SweepLoop.block, SW.SweepLoop.frame = block_traced, frame_traced
    try:
        sc = load_scene(scene)
        fib = preprocess_scene(sc, [muscle], cache_dir=cache_dir)
        fr = simulate_sweep(sc, sweep, fib, settings=st)[0]
    finally:
        SW.SweepLoop.block, SW.SweepLoop.frame = block, frame
    frames = frames[-len(fr.angles):]  # the sweep's frames (after the approach)
    return {"angles": np.asarray(fr.angles),
            "lengths": np.array([[w[0] for w in f] for f in frames]),  # (frames, windows, fibres) [m]
            "fibre_rate": np.array([[w[1] for w in f] for f in frames]),  # (frames, windows) [m/s]
            "speed": np.array([[w[2] for w in f] for f in frames]),
            "window": int(frames[0][0][3])}


def stops(t: dict, tol_length, tol_speed: float) -> tuple[np.ndarray, int]:
    """(the window each frame would stop at under the rule, from the second window on as the sweep
    tests, since the bones move during the first; the last window where it never would, and how
    many frames never would). ``tol_length``: one value or one per frame (``settle_leverage``)."""
    tol = np.broadcast_to(np.asarray(tol_length, float), (len(t["fibre_rate"]),))[:, None]
    ok = (t["fibre_rate"] < tol) & (t["speed"] < tol_speed)
    ok[:, 0] = False
    last = ok.shape[1] - 1
    return np.array([int(np.argmax(r)) if r.any() else last for r in ok]), int((~ok.any(axis=1)).sum())


def evaluate(t: dict, stop: np.ndarray) -> tuple[float, int, float]:
    """(fibre mean moment arm RMS against each frame's last window [cm], substeps, largest mean
    fibre length difference [mm])."""
    from warpmuscle.lines.moment_arms import moment_arm_fd, smooth_poly

    ang, L = t["angles"], t["lengths"]
    at = L[np.arange(len(ang)), stop].mean(axis=-1)
    end = L[:, -1].mean(axis=-1)
    ma = lambda x: 100.0 * smooth_poly(moment_arm_fd(x, ang), ang)  # noqa: E731
    return (float(np.sqrt(np.mean((ma(at) - ma(end)) ** 2))), int((stop + 1).sum() * t["window"]),
            float(1e3 * np.abs(at - end).max()))


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--scene", default="lower_limb")
    ap.add_argument("--muscle", required=True)
    ap.add_argument("--sweep", required=True)
    ap.add_argument("--windows", type=int, default=30, help="settle windows run at every frame")
    ap.add_argument("--cache-dir", default=".warpmuscle_cache")
    ap.add_argument("--output", help="write the table to this JSON file")
    args = ap.parse_args()
    from warpmuscle.errors import WarpMuscleError
    from warpmuscle.sim.sweep import SweepSettings, settle_scales
    from warpmuscle.scene import load_scene

    try:
        sc = load_scene(args.scene)
        sc.muscle(args.muscle)
        if args.sweep not in sc.sweeps or not sc.crosses(args.muscle, args.sweep):
            raise SystemExit(f"settle_trace: muscle '{args.muscle}' does not cross a sweep '{args.sweep}' of "
                             f"{args.scene} (sweeps: {', '.join(sc.sweeps)})")
    except WarpMuscleError as exc:
        raise SystemExit(f"settle_trace: {exc}") from None
    if args.windows < 2:
        raise SystemExit("settle_trace: --windows must be >= 2 (the bones move during the first)")
    t = trace(args.scene, args.muscle, args.sweep, args.windows, args.cache_dir)
    d = SweepSettings()
    # each frame's length tolerance as the sweep sets it: the default holds the end frames tighter
    # (settle_leverage), the plain rule every frame at settle_length
    lev = settle_scales(t["angles"], d)
    rules = [("default", 1.0, lev), ("plain (settle_leverage 1)", 1.0, 1.0), ("tolerances / 2", 0.5, lev),
             ("tolerances / 10", 0.1, lev)]
    print(f"\n{args.scene} {args.muscle} {args.sweep}: {len(t['angles'])} frames x {args.windows} windows of "
          f"{t['window']} substeps; each rule against every frame's last window\n")
    print("| rule (settle_length, settle_speed) | fibre mean moment arm RMS [cm] | largest mean fibre length "
          "difference [mm] | substeps the rule uses | frames it never stops |")
    print("|---|---|---|---|---|")
    out = []
    for name, f, scale in rules:
        s, never = stops(t, f * d.settle_length * np.asarray(scale), f * d.settle_speed)
        e, n, dl = evaluate(t, s)
        out.append({"rule": name, "settle_length": f * d.settle_length, "settle_speed": f * d.settle_speed,
                    "rms_cm": e, "substeps": n, "mean_length_max_diff_mm": dl, "never_stops": never})
        print(f"| {name} ({f * d.settle_length:g} m/s, {f * d.settle_speed:g} m/s) | {e:.4f} | {dl:.4f} | {n} | {never} |")
    still = np.degrees(t["angles"][t["fibre_rate"][:, -1] > d.settle_length])
    shown = ", ".join(f"{a:.0f}" for a in still) or "none"
    print(f"\nframes whose fibres still move faster than the default tolerance at their last window: {shown} deg")
    if args.output:
        with open(args.output, "w") as fh:
            json.dump({"command": f"python benchmarks/settle_trace.py --scene {args.scene} --muscle {args.muscle} "
                                  f"--sweep {args.sweep} --windows {args.windows}", "rules": out}, fh, indent=1)


if __name__ == "__main__":
    main()
