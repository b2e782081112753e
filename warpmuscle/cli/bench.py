"""``warpmuscle bench``: benchmarks (throughput, accuracy against speed, stability, scaling, end to
end), each a row of :data:`BENCHMARKS`: a function that runs it, prints its summary, writes its
figures into the output folder and returns its results (saved as JSON with the machine)."""

from __future__ import annotations

import os
import time

__all__ = ["add_parser", "handle", "BENCHMARKS"]


def _throughput(args, log):
    from ..bench import throughput as T

    res = T.run(quick=args.quick, device=args.device, log=lambda *a, **k: None)
    print(T.report(res))
    if hasattr(T, "figure"):
        T.figure(res).savefig(os.path.join(args.output, "throughput.png"), dpi=110)
    return res


def _accuracy(args, log):
    from ..bench import accuracy as A

    res = A.run(quick=args.quick, cache_dir=args.cache_dir, log=log)
    for r in res["rows"]:
        print(f"  {r['setting']:18s} {r['wall_s']:6.1f} s  fibres vs finest "
              f"{r.get('fibres_vs_finest_cm', float('nan')):7.3f} cm  line vs own fibres "
              f"{r.get('line_vs_own_fibres_cm', float('nan')):7.3f} cm")
    print(f"  cheapest setting within 0.1 cm of the finest: {res['cheapest_within_0.1cm']}")
    A.figure(res).savefig(os.path.join(args.output, "accuracy_pareto.png"), dpi=110)
    return res


def _stability(args, log):
    from ..bench import stability as S
    from ..study import StudyConfig, run_study

    res = S.integrator_map(quick=args.quick, log=log)
    S.figure_map(res).savefig(os.path.join(args.output, "stability_map.png"), dpi=110)
    study = run_study("lower_limb", StudyConfig(muscles=("psoas_r", "pect_r"), sweeps=("hip_flexion",),
                                                cache_dir=args.cache_dir))
    res["adaptive"] = S.adaptive_blowup(study)
    S.figure_adaptive(res["adaptive"]).savefig(os.path.join(args.output, "adaptive_blowup.png"), dpi=110)
    for r in res["adaptive"]["rows"]:
        print(f"  {r['muscle']:10s} T={r['threshold_deg']:4g} deg: up to {r['max_via_points']:4d} via points"
              f"{' (BLOWN UP)' if r['blown_up'] else ''}; max jump FD {r['max_jump_fd_cm']:7.2f} cm, "
              f"fixed topology {r['max_jump_fixed_topology_cm']:6.2f} cm, virtual work "
              f"{r['max_jump_virtual_work_cm']:6.2f} cm")
    return res


def _scaling(args, log):
    from ..bench import scaling as C

    res = C.run(quick=args.quick, cache_dir=args.cache_dir, log=log)
    C.figure(res).savefig(os.path.join(args.output, "scaling.png"), dpi=110)
    return res


def _endtoend(args, log):
    from ..bench import endtoend as E

    res = E.run(quick=args.quick, cache_dir=args.cache_dir, log=log)
    E.figure(res).savefig(os.path.join(args.output, "endtoend.png"), dpi=110)
    return res


#: name -> function(args, log) -> results dict; ``all`` runs them in this order
BENCHMARKS = {"throughput": _throughput, "accuracy": _accuracy, "stability": _stability, "scaling": _scaling,
              "endtoend": _endtoend}


def add_parser(sub) -> None:
    bp = sub.add_parser("bench", help="benchmarks: throughput, accuracy against speed, stability, scaling",
                        description="Run benchmarks; writes JSON (with machine, device, versions, command) and "
                                    "PNG charts to --output and prints a summary.")
    bp.add_argument("what", nargs="?", default="all", choices=[*BENCHMARKS, "all"])
    bp.add_argument("--output", "-o", default="bench", help="output folder")
    bp.add_argument("--quick", action="store_true", help="fewer points, for a smoke run")
    bp.add_argument("--device", default="cpu")
    bp.add_argument("--cache-dir", default=".warpmuscle_cache")
    bp.set_defaults(func=handle)


def handle(args) -> int:
    from ..bench import machine_info, save_json

    os.makedirs(args.output, exist_ok=True)
    kinds = list(BENCHMARKS) if args.what == "all" else [args.what]
    for kind in kinds:
        t0 = time.perf_counter()
        print(f"== {kind}")
        res = BENCHMARKS[kind](args, print)
        res = {"kind": kind, "machine": machine_info(args.device), "wall_s": time.perf_counter() - t0, **res}
        save_json(res, os.path.join(args.output, f"{kind}.json"))
        print(f"   ({kind}: {res['wall_s']:.0f} s; wrote {args.output}/{kind}.json)")
    return 0
