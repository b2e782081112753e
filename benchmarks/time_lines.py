"""Wall time of the study's line stage alone (every action line and moment arm of every muscle-sweep
of a scene, at the study's thresholds), on frames of the `kinematic` rung made beforehand, so the
simulation's time and noise stay out of it. One process, one core.

To compare two versions of the code side by side, run it from each in turn, alternating, on an
otherwise idle machine (benchmarks/README.md, "Twelfth session"):

    git worktree add /tmp/old <rev>        # then link kernels/, scenes/, data/ into /tmp/old/warpmuscle
    for v in old new old new; do PYTHONPATH=$([ $v = old ] && echo /tmp/old) \\
        python benchmarks/time_lines.py --scene lower_limb; done
"""

from __future__ import annotations

import argparse
import time


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--scene", default="lower_limb")
    ap.add_argument("--cache-dir", default=".warpmuscle_cache")
    ap.add_argument("--repeat", type=int, default=1, help="time the whole stage this many times (best is printed)")
    args = ap.parse_args(argv)

    from warpmuscle import lines as L
    from warpmuscle.scene import load_scene
    from warpmuscle.sim import SimParams
    from warpmuscle.sim.sweep import SweepSettings
    from warpmuscle.simulate import preprocess_scene, simulate_sweep
    from warpmuscle.study import StudyConfig, kinematics_for, muscle_frames

    sc = load_scene(args.scene)
    thresholds = StudyConfig().thresholds_deg
    fibres = preprocess_scene(sc, list(sc.muscles), cache_dir=args.cache_dir)
    jobs = []
    for sweep in sc.sweeps:
        kin = kinematics_for(sc, sweep)
        for m in sc.muscles:
            if sc.crosses(m, sweep):
                fr = simulate_sweep(sc, sweep, {m: fibres[m]}, {"kinematic": SimParams(model="kinematic")},
                                    SweepSettings())[0]
                jobs.append((f"{m}/{sweep}", kin, muscle_frames(sc, fibres[m], fr)))
    best, per = None, {}
    for _ in range(max(1, args.repeat)):
        t_all = time.perf_counter()
        for name, kin, mf in jobs:
            t = time.perf_counter()
            L.analyse_muscle(kin, mf, thresholds_deg=thresholds)
            per[name] = min(per.get(name, float("inf")), time.perf_counter() - t)
        wall = time.perf_counter() - t_all
        best = wall if best is None else min(best, wall)
    for name, s in sorted(per.items(), key=lambda kv: -kv[1]):
        print(f"  {name:32s} {s:6.2f} s")
    print(f"{args.scene}: the line stage of {len(jobs)} muscle-sweeps in {best:.2f} s "
          f"({len(thresholds)} thresholds, best of {max(1, args.repeat)})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
