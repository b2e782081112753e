"""``warpmuscle bench``: benchmarks (throughput, accuracy against speed, stability, scaling, end to
end), each a row of :data:`BENCHMARKS`: a function that runs it, prints its summary, writes its
figures into the output folder and returns its results (saved as JSON with the machine)."""

from __future__ import annotations

import os
import time

from ..errors import WarpMuscleError
from ..paths import check_output_folder
from ..plots import save_figure
from ..report import write_text_file

__all__ = ["add_parser", "handle", "BENCHMARKS"]


def _throughput(args, log):
    from ..bench import throughput as T

    res = T.run(quick=args.quick, device=args.device, log=lambda *a, **k: None)
    print(T.report(res))
    if hasattr(T, "figure"):
        save_figure(T.figure(res), os.path.join(args.output, "throughput.png"), dpi=110)
    return res


def _scene_args(args):
    """``--scene NAME[:MUSCLE,...]`` (repeatable) as {scene: muscles or None}, or None when not given."""
    if not args.scene:
        return None
    scenes = {}
    for item in args.scene:
        name, _, muscles = item.partition(":")
        scenes[name] = tuple(m for m in muscles.split(",") if m) or None
    return scenes


def _accuracy(args, log):
    from ..bench import accuracy as A

    scenes = _scene_args(args)
    factors = [f.strip() for f in args.factors.split(",") if f.strip()] if args.factors is not None else None
    if factors is not None:
        from ..errors import suggest

        bad = [f for f in factors if f not in A.FACTORS]
        if bad or not factors:
            raise WarpMuscleError(f"--factors {args.factors!r}: " + (
                f"unknown factor '{bad[0]}'{suggest(bad[0], list(A.FACTORS))}" if bad else "is empty")
                + f"; factors: {', '.join(A.FACTORS)}")
    res = A.run(quick=args.quick, scenes=scenes, step_deg=args.step_deg, output=args.output,
                cache_dir=args.cache_dir, factors=factors, max_minutes=args.max_minutes, log=log)
    print(A.format_table(res))
    save_figure(A.figure(res), os.path.join(args.output, "accuracy_convergence.png"), dpi=110)
    return res


def _stability(args, log):
    from ..bench import stability as S
    from ..study import StudyConfig, run_study

    res = S.integrator_map(quick=args.quick, log=log)
    save_figure(S.figure_map(res), os.path.join(args.output, "stability_map.png"), dpi=110)
    study = run_study("lower_limb", StudyConfig(muscles=("psoas_r", "pect_r"), sweeps=("hip_flexion",),
                                                cache_dir=args.cache_dir))
    res["adaptive"] = S.adaptive_blowup(study)
    save_figure(S.figure_adaptive(res["adaptive"]), os.path.join(args.output, "adaptive_blowup.png"), dpi=110)
    for r in res["adaptive"]["rows"]:
        print(f"  {r['muscle']:10s} T={r['threshold_deg']:4g} deg: up to {r['max_via_points']:4d} via points"
              f"{' (BLOWN UP)' if r['blown_up'] else ''}; max jump FD {r['max_jump_fd_cm']:7.2f} cm, "
              f"fixed topology {r['max_jump_fixed_topology_cm']:6.2f} cm")
    return res


def _scaling(args, log):
    from ..bench import scaling as C

    res = C.run(quick=args.quick, cache_dir=args.cache_dir, log=log)
    save_figure(C.figure(res), os.path.join(args.output, "scaling.png"), dpi=110)
    return res


def _endtoend(args, log):
    from ..bench import endtoend as E

    res = E.run(quick=args.quick, cache_dir=args.cache_dir, log=log)
    save_figure(E.figure(res), os.path.join(args.output, "endtoend.png"), dpi=110)
    return res


def _ladder(args, log):
    from ..bench import ladder as LB

    chosen = _scene_args(args)
    if chosen is None:
        res = LB.run(quick=args.quick, cache_dir=args.cache_dir, log=log)
    else:
        muscles = [m for ms in chosen.values() if ms for m in ms] or None
        res = LB.run(quick=args.quick, cache_dir=args.cache_dir, scenes=tuple(chosen), muscles=muscles, log=log)
    print(LB.report(res))
    save_figure(LB.figure(res), os.path.join(args.output, "ladder_pareto.png"), dpi=110)
    return res


def _peers(args, log):
    from ..bench import peers as PE

    res = PE.run(quick=args.quick, step_deg=args.step_deg, cache_dir=args.cache_dir, log=log)
    print(PE.format_report(res))
    return res


#: name -> function(args, log) -> results dict; ``all`` runs them in this order
BENCHMARKS = {"throughput": _throughput, "accuracy": _accuracy, "stability": _stability, "scaling": _scaling,
              "endtoend": _endtoend, "ladder": _ladder, "peers": _peers}


def peak_memory_mb() -> float:
    """Peak resident memory of this process so far [MB] (``getrusage`` ru_maxrss; Linux reports kB)."""
    import resource
    import sys

    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return rss / (1024 * 1024) if sys.platform == "darwin" else rss / 1024


def add_parser(sub) -> None:
    bp = sub.add_parser("bench", help="benchmarks: throughput, convergence, stability, scaling, end to end, peers",
                        description="Run benchmarks; writes JSON (with machine, device, versions, command) and "
                                    "PNG charts to --output and prints a summary.")
    bp.add_argument("what", nargs="?", default="all", choices=[*BENCHMARKS, "all"])
    bp.add_argument("--output", "-o", default="bench", help="output folder")
    bp.add_argument("--quick", action="store_true", help="fewer points, for a smoke run")
    bp.add_argument("--device", default="cpu")
    bp.add_argument("--cache-dir", default=".warpmuscle_cache")
    bp.add_argument("--scene", action="append", metavar="NAME[:MUSCLE,...]",
                    help="accuracy/ladder/peers: a scene (and its muscles) to study; repeatable "
                         "(accuracy default: lhdl_hip, lower_limb and bp3d_leg, all muscles; --quick: a few)")
    bp.add_argument("--step-deg", type=float, default=None,
                    help="accuracy, peers: sweep step [deg] (default: accuracy 20 and peers 25 with --quick, "
                         "else the scene's)")
    bp.add_argument("--max-minutes", type=float, default=None,
                    help="accuracy: start no new cell after this many minutes (done cells are kept in "
                         "<output>/accuracy_cells.json; the same command goes on from there)")
    bp.add_argument("--factors", default=None,
                    help="accuracy: comma-separated subset of dt,settle,n_fibres,n_slices,mesh,stiffness,contact,model,direction")
    bp.set_defaults(func=handle)


def handle(args) -> int:
    from ..bench import machine_info, save_json

    from ..config import check_device, normalize_param

    args.device = normalize_param("study.device", args.device, "--device")
    check_device(args.device, "--device")
    if getattr(args, "max_minutes", None) is not None and not args.max_minutes > 0:
        raise WarpMuscleError(f"--max-minutes {args.max_minutes}: must be positive")
    if getattr(args, "step_deg", None) is not None and not args.step_deg > 0:
        raise WarpMuscleError(f"--step-deg {args.step_deg}: must be positive (degrees between frames)")
    check_output_folder(args.output)
    os.makedirs(args.output, exist_ok=True)
    kinds = list(BENCHMARKS) if args.what == "all" else [args.what]
    for kind in kinds:
        t0 = time.perf_counter()
        print(f"== {kind}")
        res = BENCHMARKS[kind](args, print)
        res = {"kind": kind, "machine": machine_info(args.device), "wall_s": time.perf_counter() - t0,
               "peak_memory_mb": peak_memory_mb(), **res}
        write_text_file(os.path.join(args.output, f"{kind}.json"), lambda p: save_json(res, p))
        print(f"   ({kind}: {res['wall_s']:.0f} s, peak memory of the process so far {res['peak_memory_mb']:.0f} MB; "
              f"wrote {args.output}/{kind}.json)")
    return 0
