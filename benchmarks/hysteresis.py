"""Does a muscle's answer depend on the way its sweep is run? Every muscle-sweep up and down.

A quasi-static sweep settles every frame from the frame before. Where a muscle has one equilibrium
at each pose the order of the frames does not matter; where it can rest in more than one place (on
either side of a bone, caught on a ridge) the state it is found in depends on where it came from.
This benchmark runs each muscle-sweep of a scene with ``sweep.direction = "up"`` (the study's
default: from the sweep's first angle) and ``"down"`` (from its last) and prints, per muscle-sweep,
how far apart the two fibre mean moment arms are (the study's ground truth,
``warpmuscle.ladder.fibre_moment_arm``: thesis eq. 14 per fibre, 4th-order polynomial, the mean over
the fibres, OpenSim sign): RMS over the sweep and the largest difference at
one frame, the largest difference of the mean fibre length at one pose, both directions' substeps
and whether every frame settled. A difference here is not a numerical error that a finer setting
removes: both runs settle every frame to the same tolerance. It bounds how far any setting's
answer can be trusted on that muscle (docs/simulator.md, "One pose, two equilibria").

    python benchmarks/hysteresis.py [--scene lower_limb] [--scene lhdl_hip] [--workers 2]
        [--muscles a,b] [--set sim.tether_stiffness=0.1] [--output results.json] [--figure out.png]
    python benchmarks/hysteresis.py --replot results.json [results2.json ...] --figure out.png

``--figure`` draws both directions' moment arms of every muscle-sweep over ``--band`` (0.04 cm RMS);
``--replot`` draws it from earlier results without running anything.

Each (muscle, sweep, direction) runs alone in a worker process (as ``warpmuscle run`` runs a unit),
so the numbers are those of ``warpmuscle run --set sweep.direction='"down"'`` for that muscle.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time
from concurrent.futures import ProcessPoolExecutor

import numpy as np


def frame_energies(sc, sweep: str, muscle: str, fib, params, fr, settings) -> np.ndarray:
    """(frames,) potential energy [J] of each settled frame (:func:`warpmuscle.sim.potential_energy`),
    on the model the sweep was run with (built again the same way) and the frame's bone poses."""
    from warpmuscle.setup import build_scene_model, resolve_bones, resolve_muscle
    from warpmuscle.sim import potential_energy
    from warpmuscle.sim.sweep import poses_array

    model, order = build_scene_model(resolve_bones(sc), [(resolve_muscle(sc, muscle), fib, params, f"{muscle}/e")],
                                     collision=settings.collision, sdf_voxel=settings.sdf_voxel,
                                     cache_dir=settings.bone_cache)
    poses = poses_array(sc.skeleton.poses(sc.sweep_q(sweep, fr.angles)), order)
    q = np.concatenate([fr.surface, fr.fibre_nodes.reshape(len(fr.angles), -1, 3)], axis=1)
    return np.array([potential_energy(model, q[k], poses[k])["total"][0] for k in range(len(fr.angles))])


def _unit(job: tuple) -> tuple:
    """In a worker: one muscle-sweep in one direction -> (job, angles, (fibre mean moment arm [cm],
    mean fibre length [m]) per frame, substeps, settled, wall, potential energy per frame or None)."""
    import dataclasses
    import warnings

    from warpmuscle.config import parse_assignments, resolve
    from warpmuscle.ladder import fibre_moment_arm
    from warpmuscle.scene import load_scene
    from warpmuscle.simulate import preprocess_scene, simulate_sweep
    from warpmuscle.study import sweep_settings

    scene, muscle, sweep, direction, sets, cache_dir, energy = job
    warnings.simplefilter("ignore", RuntimeWarning)
    cfg = resolve(parse_assignments(list(sets))).config
    cfg = dataclasses.replace(cfg, cache_dir=cache_dir, sweep=dataclasses.replace(cfg.sweep, direction=direction))
    sc = load_scene(scene)
    fib = preprocess_scene(sc, [muscle], cache_dir=cache_dir)
    t = time.perf_counter()
    fr = simulate_sweep(sc, sweep, fib, {"default": cfg.sim}, sweep_settings(cfg))[0]
    wall = time.perf_counter() - t
    # the study's fibre mean moment arm (eq. 14 per fibre, the 4th-order fit, the mean over fibres)
    ma = 100.0 * fibre_moment_arm(fr)
    mean_length = np.linalg.norm(np.diff(fr.fibre_nodes, axis=1), axis=-1).sum(axis=1).mean(axis=1)
    e = frame_energies(sc, sweep, muscle, fib[muscle], cfg.sim, fr, sweep_settings(cfg)) if energy else None
    return job, np.asarray(fr.angles), (ma, mean_length), np.asarray(fr.steps), np.asarray(fr.settled), wall, e


def compare(up: tuple, down: tuple) -> dict:
    """One muscle-sweep's two directions compared."""
    ang, (mu, Lu), (md, Ld) = up[1], up[2], down[2]
    if not np.allclose(ang, down[1]):
        raise RuntimeError("the two directions' frames are not at the same angles")
    d = mu - md
    k = int(np.argmax(np.abs(d)))
    dl = 1e3 * np.abs(Lu - Ld)
    return {"rms_cm": float(np.sqrt(np.mean(d ** 2))), "max_cm": float(np.abs(d).max()),
            "max_at_deg": float(np.degrees(ang[k])), "mean_length_max_diff_mm": float(dl.max()),
            "mean_length_diff_at_deg": float(np.degrees(ang[int(np.argmax(dl))])),
            "moment_arm_range_cm": float(np.ptp(mu)),
            "substeps_up": int(up[3].sum()), "substeps_down": int(down[3].sum()),
            "settled_up": bool(up[4].all()), "settled_down": bool(down[4].all()),
            "wall_up_s": float(up[5]), "wall_down_s": float(down[5]),
            "moment_arm_up_cm": mu.tolist(), "moment_arm_down_cm": md.tolist(), "angles_deg": np.degrees(ang).tolist(),
            **_energy_columns(up[6], down[6])}


ENERGY_TIE_MJ = 1.0  #: frames whose two states' energies are within this [mJ] count as one state


def _energy_columns(eu, ed) -> dict:
    """Where both runs' frame energies are known: per frame up - down [mJ], the largest difference
    and at how many frames each run's state is the lower one by more than :data:`ENERGY_TIE_MJ`."""
    if eu is None or ed is None:
        return {}
    d = 1e3 * (np.asarray(eu) - np.asarray(ed))
    k = int(np.argmax(np.abs(d)))
    return {"energy_up_minus_down_mJ": d.tolist(), "energy_largest_mJ": float(d[k]), "energy_largest_at": k,
            "lower_up": int((d < -ENERGY_TIE_MJ).sum()), "lower_down": int((d > ENERGY_TIE_MJ).sum()),
            "energy_same": int((np.abs(d) <= ENERGY_TIE_MJ).sum())}


def figure(rows: dict, path: str, band: float = 0.04) -> str:
    """Up and down fibre mean moment arms [cm] against the angle, one panel per muscle-sweep whose
    RMS difference exceeds ``band`` [cm], largest first; written to ``path``."""
    from warpmuscle.plots import _figure, save_figure

    keep = sorted(((k, r) for k, r in rows.items() if r["rms_cm"] > band), key=lambda kv: -kv[1]["rms_cm"])
    if not keep:
        raise SystemExit(f"no muscle-sweep differs by more than {band} cm: nothing to draw")
    cols = min(3, len(keep))
    nrow = (len(keep) + cols - 1) // cols
    fig = _figure(figsize=(4.2 * cols, 3.0 * nrow), constrained_layout=True)
    for k, (key, r) in enumerate(keep):
        ax = fig.add_subplot(nrow, cols, k + 1)
        a = r["angles_deg"]
        ax.plot(a, r["moment_arm_up_cm"], "-o", ms=3, label="up (the study's)")
        ax.plot(a, r["moment_arm_down_cm"], "-s", ms=3, label="down")
        ax.set_title(f"{key}: {r['rms_cm']:.2f} cm RMS", fontsize=9)
        ax.set_xlabel("joint angle [deg]")
        ax.set_ylabel("fibre mean moment arm [cm]")
        ax.grid(alpha=0.3)
        if k == 0:
            ax.legend(fontsize=8)
    fig.suptitle("The same muscle-sweep run up and down (every frame settled both ways)", fontsize=10)
    return save_figure(fig, path, dpi=110)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--scene", action="append", help="scene name (repeatable; default lower_limb)")
    ap.add_argument("--muscles", help="comma-separated muscles (default: all of each scene)")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="a configuration override as for warpmuscle run (e.g. sim.tether_stiffness=0.1)")
    ap.add_argument("--workers", type=int, default=os.cpu_count() or 1)
    ap.add_argument("--cache-dir", default=".warpmuscle_cache")
    ap.add_argument("--output", help="write every number (and both moment-arm curves) to this JSON file")
    ap.add_argument("--energy", action="store_true",
                    help="also compare the two runs' states by potential energy, frame by frame (which one is lower)")
    ap.add_argument("--figure", help="draw the muscle-sweeps over --band to this PNG")
    ap.add_argument("--band", type=float, default=0.04, help="[cm] RMS difference a muscle-sweep is drawn above")
    ap.add_argument("--replot", nargs="+", metavar="JSON", help="draw --figure from these results; run nothing")
    args = ap.parse_args()
    if args.replot:
        if not args.figure:
            raise SystemExit("--replot needs --figure")
        rows = {}
        for path in args.replot:
            with open(path) as fh:
                rows.update(json.load(fh)["rows"])
        print(f"wrote {figure(rows, args.figure, args.band)}")
        return
    from warpmuscle.config import parse_assignments
    from warpmuscle.scene import load_scene

    from warpmuscle.errors import WarpMuscleError

    try:
        parse_assignments(args.set)  # a bad key or value is refused here, before any run
        for name in args.scene or ["lower_limb"]:
            load_scene(name)
    except WarpMuscleError as exc:
        raise SystemExit(f"hysteresis: {exc}") from None
    sets = tuple(args.set)
    jobs = []
    scenes = {name: load_scene(name) for name in args.scene or ["lower_limb"]}
    unknown = [m for m in (args.muscles.split(",") if args.muscles else []) if not any(m in sc.muscles for sc in scenes.values())]
    if unknown:
        raise SystemExit(f"hysteresis: no muscle {', '.join(map(repr, unknown))} in "
                         f"{', '.join(scenes)} (muscles: {', '.join(m for sc in scenes.values() for m in sc.muscles)})")
    for name, sc in scenes.items():
        muscles = args.muscles.split(",") if args.muscles else list(sc.muscles)
        for m in muscles:
            for s in sc.sweeps:
                if m in sc.muscles and sc.crosses(m, s):
                    jobs += [(name, m, s, d, sets, args.cache_dir, args.energy) for d in ("up", "down")]
    if not jobs:
        raise SystemExit("no muscle-sweep to run (check --scene and --muscles)")
    t0 = time.perf_counter()
    got = {}
    with ProcessPoolExecutor(max_workers=max(1, args.workers)) as pool:
        for r in pool.map(_unit, sorted(jobs, key=lambda j: j[1] not in ("iliacus_r", "psoas_r"))):
            got[r[0][:4]] = r
            print(f"  {r[0][0]} {r[0][1]} {r[0][2]} {r[0][3]}: {r[5]:.1f} s, {r[3].sum()} substeps", flush=True)
    rows = {}
    for (scene, m, s, d) in got:
        if d == "up":
            rows[(scene, m, s)] = compare(got[(scene, m, s, "up")], got[(scene, m, s, "down")])
    print(f"\nsettings: {', '.join(args.set) or 'defaults'}; {len(jobs)} runs in {time.perf_counter() - t0:.0f} s "
          f"on {args.workers} workers\n")
    head = ("| scene | muscle | sweep | up - down RMS [cm] | largest [cm] (at deg) | mean fibre length, largest "
            "difference [mm] (at deg) | moment-arm range [cm] | substeps up / down | all settled |")
    if args.energy:
        head += (f" energy up - down, largest [mJ] (at deg) | frames where up / down is the lower state "
                 f"(/ within {ENERGY_TIE_MJ:g} mJ) |")
    print(head)
    print("|" + "---|" * (head.count("|") - 1))
    for (scene, m, s), r in sorted(rows.items(), key=lambda kv: -kv[1]["rms_cm"]):
        line = (f"| {scene} | {m} | {s} | {r['rms_cm']:.3f} | {r['max_cm']:.3f} ({r['max_at_deg']:.0f}) | "
                f"{r['mean_length_max_diff_mm']:.2f} ({r['mean_length_diff_at_deg']:.0f}) | {r['moment_arm_range_cm']:.2f} | "
                f"{r['substeps_up']} / {r['substeps_down']} | {'yes' if r['settled_up'] and r['settled_down'] else 'NO'} |")
        if args.energy:
            line += (f" {r['energy_largest_mJ']:+.1f} ({r['angles_deg'][r['energy_largest_at']]:.0f}) | "
                     f"{r['lower_up']} / {r['lower_down']} / {r['energy_same']} |")
        print(line)
    over = [k for k, r in rows.items() if r["rms_cm"] > 0.1]
    print(f"\nover 0.1 cm RMS: {len(over)} of {len(rows)}" + (f" ({', '.join(f'{m} {s}' for _, m, s in over)})" if over else ""))
    if args.output:
        with open(args.output, "w") as fh:
            json.dump({"command": "python benchmarks/hysteresis.py " + " ".join(
                [f"--scene {s}" for s in args.scene or ["lower_limb"]] + [f"--set {s}" for s in args.set]),
                "machine": f"{platform.machine()} {os.cpu_count()} cores, {platform.python_version()}",
                "rows": {f"{k[0]}/{k[1]}/{k[2]}": v for k, v in rows.items()}}, fh, indent=1)
        print(f"wrote {args.output}")
    if args.figure:
        print(f"wrote {figure({f'{k[0]}/{k[1]}/{k[2]}': v for k, v in rows.items()}, args.figure, args.band)}")


if __name__ == "__main__":
    main()
