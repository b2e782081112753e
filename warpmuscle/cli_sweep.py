"""Command line of parameter sweeps: ``warpmuscle sweep`` and the ``--set/--config/--seed/--fresh``
flags of ``warpmuscle run`` (which becomes resumable per sweep).

``warpmuscle.cli`` calls :func:`add_parsers` with its subparsers; ``python -m warpmuscle.cli_sweep``
runs the whole ``warpmuscle`` command line with these parsers added (whether or not cli.py has
wired them in yet).
"""

from __future__ import annotations

import argparse
import sys
import time

from .errors import WarpMuscleError

__all__ = ["add_parsers", "cmd_run", "cmd_sweep", "run_params", "main"]


def _positive_int(text: str) -> int:
    try:
        n = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be an integer, got {text!r}") from None
    if n < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1, got {n}")
    return n


def add_parsers(sub) -> None:
    """Register ``sweep`` on the subparsers ``sub`` and add ``--set``, ``--config``, ``--seed`` and
    ``--fresh`` to its existing ``run`` parser (whose command then runs :func:`cmd_run`)."""
    run = sub.choices.get("run")
    if run is not None:
        run.add_argument("--set", dest="assignments", action="append", default=[],
                         metavar="KEY=VALUE",
                         help="override any scene, solver or study parameter (repeatable; values are TOML "
                              "literals): sim.stiffness_frequency=2000, sweep.dt=5e-5, sweep.integrator=xpbd, "
                              "study.thresholds_deg=[3,10], scene.muscles.psoas_r.n_slices=10, "
                              "scene.builder.n_around=16 (docs/sweeps.md)")
        run.add_argument("--config", metavar="FILE.toml",
                         help="parameters as TOML tables [study], [sim], [sweep], [scene...] (same keys as --set; "
                              "--set and the other flags override it)")
        run.add_argument("--seed", type=int, help="random seed stored with the results (study.seed)")
        run.add_argument("--fresh", action="store_true",
                         help="ignore the partial results of an interrupted run of the same command")
        # defaults that tell "not given" from "given", so --config values are not overridden by them
        run.set_defaults(func=cmd_run, scene=None, device=None, cache_dir=None)
    sp = sub.add_parser(
        "sweep", help="a grid of runs over any parameter, in parallel, into one resumable HDF5 file",
        description="Run every cell of a sweep TOML (docs/sweeps.md) and write one HDF5 file with a group per "
                    "cell and a /cells table. Rerunning the same command resumes: completed cells are kept. "
                    "Exit status 1 when any cell failed or diverged.")
    sp.add_argument("spec", metavar="SWEEP.toml", help="the sweep file (see scenes/sweeps/example_sweep.toml)")
    sp.add_argument("--output", "-o", required=True, help="output HDF5 file (resumed when it exists)")
    sp.add_argument("--workers", "-j", type=_positive_int, default=1,
                    help="worker processes (one per core; Warp CPU kernels use one thread); 1 runs in this process")
    sp.add_argument("--scheduler", metavar="ADDRESS",
                    help="run the cells on a Dask distributed cluster: a scheduler address (tcp://host:8786) or "
                         "'local' for an embedded LocalCluster of --workers processes")
    sp.add_argument("--set", dest="assignments", action="append", default=[], metavar="KEY=VALUE",
                    help="override a base parameter of every cell (repeatable)")
    sp.add_argument("--fresh", action="store_true", help="recompute every cell (replaces the output's cells)")
    sp.add_argument("--quiet", "-q", action="store_true", help="no progress bars")
    sp.set_defaults(func=cmd_sweep)


def _command():
    return ["warpmuscle"] + sys.argv[1:]


def run_params(args) -> dict:
    """The dotted parameters of a ``run`` command line: --config, then the classic flags, then --set."""
    from .sweep import load_config_file, normalize_param, parse_assignments

    params = {}
    if getattr(args, "config", None):
        params.update(load_config_file(args.config))
    flags = {}
    if args.thresholds:
        try:
            flags["study.thresholds_deg"] = [float(t) for t in args.thresholds.split(",")]
        except ValueError:
            raise WarpMuscleError(f"--thresholds must be numbers, got {args.thresholds!r}") from None
    for flag, key in (("scene", "study.scene"), ("muscles", "study.muscles"), ("sweeps", "study.sweeps"),
                      ("integrator", "sweep.integrator"), ("dt", "sweep.dt"), ("device", "study.device"),
                      ("cache_dir", "study.cache_dir")):
        if getattr(args, flag, None):
            flags[key] = getattr(args, flag)
    if getattr(args, "seed", None) is not None:
        flags["study.seed"] = args.seed
    for k, v in flags.items():
        params[k] = normalize_param(k, v, "--" + k.split(".")[1].replace("_deg", "").replace("_", "-"))
    params.update(parse_assignments(getattr(args, "assignments", []), "--set"))
    return params


def cmd_run(args) -> int:
    """``warpmuscle run`` with --set/--config/--seed, resumable per sweep (results as before)."""
    from .study import format_table
    from .sweep import _check_output, build_cell, run_resumable

    params = run_params(args)
    _check_output(args.output)
    cell = build_cell(params, "warpmuscle run")
    from .sweep import _check_scenes

    _check_scenes([cell], "warpmuscle run", name_cells=False)
    t0 = time.perf_counter()
    res, resumed = run_resumable(cell.scene, args.output, cell.config, scene_overrides=cell.scene_overrides,
                                 quiet=args.quiet, command=_command(), fresh=getattr(args, "fresh", False))
    wall = time.perf_counter() - t0
    if not args.quiet:
        print(format_table(res.metrics, args.method))
    frames = sum(len(f.angles) for f in res.frames.values())
    div = [f"{m}/{s}" for (m, s), f in res.frames.items() if f.status["diverged"]]
    print(f"wrote {args.output}: {len(res.analyses)} muscle-sweeps, {frames} muscle-frames in {wall:.1f} s "
          f"({frames / max(wall, 1e-9):.1f} muscle-frames/s)"
          + (f"; resumed {', '.join(resumed)} from an interrupted run" if resumed else "")
          + (f"; DIVERGED: {', '.join(div)}" if div else ""))
    return 1 if div else 0


def cmd_sweep(args) -> int:
    from .sweep import parse_assignments, sweep

    over = parse_assignments(args.assignments, "--set")
    res = sweep(args.spec, args.output, workers=args.workers, scheduler=args.scheduler, quiet=args.quiet,
                overrides=over, fresh=args.fresh, command=_command())
    print(res.summary())
    return res.exit_code


def main(argv=None) -> int:
    """The ``warpmuscle`` command line (``python -m warpmuscle.cli_sweep`` runs the same as ``warpmuscle``)."""
    from .cli import main as _main

    return _main(argv)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
