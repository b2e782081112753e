"""Where one substep of a sweep goes, kernel by kernel, on one muscle of a scene in a state of its
sweep (settled at the sweep's first two frames, every world stepping again): each stage of
``SweepLoop``'s substep replayed from a captured graph of 10 launches (as ``warpmuscle run`` replays
them), the blocks of all stages interleaved, best of ``--repeats``; the bone contacts also with a
bone moved at every call (as while the bones ramp to a new frame: the per-bone tests run for every
particle), and the whole substep. One process, one core.

    python benchmarks/substep_kernels.py [--scene lower_limb] --muscle sart_r [--repeats 15]

To compare two versions of the code, run it from each in turn (``PYTHONPATH`` to a worktree, as
benchmarks/time_lines.py says); the stages keep their names across the twenty-fourth session's
changes except the particle update (``integrate_semi_implicit`` + ``apply_carry`` +
``apply_global_damping`` before, ``advance_semi_implicit`` after).
"""

from __future__ import annotations

import argparse
import time


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--scene", default="lower_limb")
    ap.add_argument("--muscle", default="sart_r")
    ap.add_argument("--repeats", type=int, default=15)
    ap.add_argument("--cache-dir", default=".warpmuscle_cache")
    args = ap.parse_args(argv)

    import numpy as np
    import warp as wp

    from warpmuscle.errors import ParameterError
    from warpmuscle.kernels import softbody as K
    from warpmuscle.scene import load_scene
    from warpmuscle.setup import build_scene_model, resolve_bones, resolve_muscle
    from warpmuscle.sim import SimParams
    from warpmuscle.sim.sweep import SweepLoop, SweepSettings, poses_array
    from warpmuscle.simulate import preprocess_scene

    sc = load_scene(args.scene)
    if args.muscle not in sc.muscles:
        raise ParameterError(f"scene {args.scene!r} has no muscle {args.muscle!r}; it has {', '.join(sc.muscles)}")
    st = SweepSettings()
    fib = preprocess_scene(sc, [args.muscle], cache_dir=args.cache_dir)
    model, order = build_scene_model(resolve_bones(sc), [(resolve_muscle(sc, args.muscle), fib[args.muscle],
                                                          SimParams(), args.muscle)],
                                     device="cpu", collision=st.collision, sdf_voxel=st.sdf_voxel,
                                     cache_dir=f"{args.cache_dir}/bones")
    sweep = next(s for s in sc.sweeps if sc.crosses(args.muscle, s))
    # the rest pose (0 deg), 5 deg, and 0.001 deg further (a bone moved at every contact call)
    poses = poses_array(sc.skeleton.poses(sc.sweep_q(sweep, np.array([0.0, 5.0, 5.001]))), order)
    loop = SweepLoop(model, st)
    sol, s0, s1, c = loop.solver, loop.s0, loop.s1, loop.control
    loop.frame(poses[0], poses[0])
    loop.frame(poses[0], poses[1])
    sol.begin_frame()
    sol.set_active((s0, s1))
    c.set_poses(poses[1], poses[2])
    c.alpha = 1.0
    dt = loop._modes[0][1]  # (each world steps dt x its dt_scale: loop.world_dt)
    sol.set_carry(np.zeros((model.particle_count, 3), np.float32))
    sol.bones(c)
    act, ws = sol.active, sol.world_status

    def moving_contacts():
        for a in (0.0, 1.0):  # the bone 0.001 deg apart at each call: every per-bone test runs
            c.bone_alpha.fill_(a)
            sol.collide(s0, c)

    stages = {
        "eval_bone_transforms": lambda: sol.bones(c),
        "eval_spring_forces": lambda: K.launch_eval_spring_forces(model, s0, s0.particle_f, ws, active=act),
        "eval_anchor_forces": lambda: K.launch_eval_anchor_forces(model, s0, ws, sol.bone_X, s0.particle_f, active=act),
        "eval_world_volume": lambda: K.launch_eval_world_volume(model, s0.particle_q, sol.world_volume, active=act),
        "eval_pressure_forces": lambda: K.launch_eval_pressure_forces(model, s0, sol.world_volume, ws, s0.particle_f,
                                                                      active=act),
        "particle update": (lambda: K.launch_advance_semi_implicit(
            model, s0, s1, ws, sol.substep, sol.bone_X, dt, st.ramp, sol.particle_carry, sol.damping_factor(dt),
            active=act)) if hasattr(K, "launch_advance_semi_implicit") else (lambda: (
                K.launch_integrate_semi_implicit(model, s0, s1, ws, sol.bone_X, dt, active=act),
                sol.carry(s1, st.ramp), sol.damp(s1, dt))),
        "solve_bone_contacts (bones still)": lambda: sol.collide(s0, c),
        "solve_bone_contacts (a bone moved)": moving_contacts,
        "whole substep": lambda: loop._substeps(0, loop.unit),
    }
    per_call = {"solve_bone_contacts (a bone moved)": 2, "whole substep": loop.unit}
    graphs = {}
    for k, fn in stages.items():
        fn()
        with wp.ScopedCapture(device="cpu") as cap:
            for _ in range(10):
                fn()
        graphs[k] = cap.graph
    best = dict.fromkeys(stages, float("inf"))
    for _ in range(args.repeats):
        for k, g in graphs.items():
            t = time.perf_counter()
            wp.capture_launch(g)
            best[k] = min(best[k], (time.perf_counter() - t) / (10 * per_call.get(k, 1)))
    if not np.isfinite(s0.particle_q.numpy()).all():
        raise RuntimeError("the timed state is not finite: the numbers would not describe a sweep")
    print(f"{args.scene} {args.muscle} ({sweep}): {model.particle_count} particles, {model.spring_count} springs, "
          f"{model.tri_indices.shape[0]} triangles, its step {loop.world_dt[0]:.3g} s; captured, best of "
          f"{args.repeats} blocks of 10")
    for k, v in best.items():
        print(f"  {k:36s} {1e6 * v:8.1f} us")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
