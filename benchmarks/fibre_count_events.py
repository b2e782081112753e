"""One muscle-sweep at several fibre counts: where the fibre mean moment arm differs between counts,
and why (benchmarks/README.md, "Fibres up to 400": the sartorius at the knee, the rectus femoris at
the knee, the psoas).

Each count re-discretises the muscle of the scene as written (an override of ``n_fibres`` keeps the
network's reference counts). Prints per count: wall time, substeps, whether every frame settled, the
fibres' mean length change from the first frame [mm], the raw finite-difference moment arm of the
mean length [cm], the smoothed fibre mean moment arm (the study's ``fd_poly``) [cm] and its RMS
difference from the finest count's; and per count, for the slices and frames asked, the share of a
slice's fibre nodes within 1.5 mm of each bone the muscle can reach (where the bundle rests).

    python benchmarks/fibre_count_events.py --muscle sart_r --sweep knee_flexion --counts 100,200,400 \\
        --slices 15,16,17 --frames 8,12,18
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from warpmuscle import ladder
from warpmuscle.bench.accuracy import fibre_moment_arms
from warpmuscle.lines import moment_arm_fd
from warpmuscle.scene import load_scene
from warpmuscle.setup import resolve_muscle
from warpmuscle.simulate import preprocess_scene, simulate_sweep

NEAR_M = 1.5e-3  #: a node this close to a bone counts as resting on it


def _ints(text):
    return [int(x) for x in text.split(",") if x.strip()]


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--scene", default="lower_limb")
    ap.add_argument("--muscle", required=True)
    ap.add_argument("--sweep", required=True)
    ap.add_argument("--counts", default="100,200,400", help="fibre counts, coarse to fine")
    ap.add_argument("--slices", default="", help="slices whose nodes' bone contact is reported")
    ap.add_argument("--frames", default="", help="frames of that report")
    ap.add_argument("--cache-dir", default=".warpmuscle_cache")
    args = ap.parse_args()
    counts, slices, frames = _ints(args.counts), _ints(args.slices), _ints(args.frames)
    out = {}
    for n in counts:
        sc = load_scene(args.scene, {f"muscles.{args.muscle}.n_fibres": n})
        fib = preprocess_scene(sc, [args.muscle], cache_dir=args.cache_dir)
        t = time.perf_counter()
        fr = simulate_sweep(sc, args.sweep, fib)[0]
        wall = time.perf_counter() - t
        L = np.linalg.norm(np.diff(fr.fibre_nodes, axis=1), axis=-1).sum(axis=1).mean(axis=1)  # (F,)
        out[n] = {"fr": fr, "sc": sc, "wall": wall, "L": L, "raw": moment_arm_fd(L[:, None], fr.angles)[:, 0],
                  "ma": fibre_moment_arms(fr.fibre_nodes, fr.angles)}
    angles = np.rad2deg(out[counts[0]]["fr"].angles)
    print(f"# {args.scene} {args.muscle} {args.sweep}; frames at {np.round(angles, 1).tolist()} deg")
    finest = out[counts[-1]]["ma"]
    for n, o in out.items():
        fr = o["fr"]
        rms = 100 * np.sqrt(np.mean((o["ma"] - finest) ** 2))
        print(f"\n{n} fibres: {o['wall']:.1f} s, {int(fr.steps.sum())} substeps, every frame settled: "
              f"{bool(fr.settled.all())}; RMS from {counts[-1]} fibres {rms:.3f} cm")
        print("  mean length change [mm]  ", np.round(1000 * (o["L"] - o["L"][0]), 2).tolist())
        print("  raw FD of mean length [cm]", np.round(100 * o["raw"], 2).tolist())
        print("  fibre mean moment arm [cm]", np.round(100 * o["ma"], 2).tolist())
    if not (slices and frames):
        return
    for n, o in out.items():
        sc, fr = o["sc"], o["fr"]
        bones = ladder._bone_surfaces(sc, resolve_muscle(sc, args.muscle).reachable_bones)
        _, _, poses, _ = ladder._sweep_poses(sc, args.sweep)
        print(f"\n{n} fibres: share of each slice's nodes within {NEAR_M * 1000:g} mm of "
              + ", ".join(bones) + " (slice: shares)")
        for f in frames:
            cells = []
            for s in slices:
                pts = fr.fibre_nodes[f, s]
                share = []
                for b, surf in bones.items():
                    R, t = poses[b].R[f], poses[b].t[f]
                    d, _ = ladder._distance(surf, (pts - t) @ R, 0.05)
                    share.append(float((d < NEAR_M).mean()))
                cells.append(f"{s}: " + "/".join(f"{v:.2f}" for v in share))
            print(f"  frame {f} ({angles[f]:g} deg)  " + "  ".join(cells))


if __name__ == "__main__":
    main()
