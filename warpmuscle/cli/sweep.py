"""``warpmuscle sweep``: every cell of a sweep file, in parallel, into one resumable HDF5 file."""

from __future__ import annotations

from .common import command_line, positive_int

__all__ = ["add_parser", "handle"]


def add_parser(sub) -> None:
    sp = sub.add_parser(
        "sweep", help="a grid of runs over any parameter, in parallel, into one resumable HDF5 file",
        description="Run every cell of a sweep TOML (docs/sweeps.md) and write one HDF5 file with a group per "
                    "cell and a /cells table. Rerunning the same command resumes: completed cells are kept. "
                    "Exit status 1 when any cell failed or diverged.")
    sp.add_argument("spec", metavar="SWEEP.toml", help="the sweep file (see scenes/sweeps/example_sweep.toml)")
    sp.add_argument("--output", "-o", required=True, help="output HDF5 file (resumed when it exists)")
    sp.add_argument("--workers", "-j", type=positive_int, default=1,
                    help="worker processes (one per core; Warp CPU kernels use one thread); 1 runs in this process")
    sp.add_argument("--scheduler", metavar="ADDRESS",
                    help="run the cells on a Dask distributed cluster: a scheduler address (tcp://host:8786) or "
                         "'local' for an embedded LocalCluster of --workers processes")
    sp.add_argument("--set", dest="assignments", action="append", default=[], metavar="KEY=VALUE",
                    help="override a base parameter of every cell (repeatable)")
    sp.add_argument("--fresh", action="store_true", help="recompute every cell (replaces the output's cells)")
    sp.add_argument("--quiet", "-q", action="store_true", help="no progress bars")
    sp.set_defaults(func=handle)


def handle(args) -> int:
    from ..config import parse_assignments
    from ..grid import sweep

    over = parse_assignments(args.assignments, "--set")
    res = sweep(args.spec, args.output, workers=args.workers, scheduler=args.scheduler, quiet=args.quiet,
                overrides=over, fresh=args.fresh, command=command_line())
    print(res.summary())
    return res.exit_code
