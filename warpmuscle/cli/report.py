"""``warpmuscle report``: tables and figures of a run or sweep file."""

from __future__ import annotations

import os

__all__ = ["add_parser", "handle"]


def add_parser(sub) -> None:
    rp = sub.add_parser("report", help="metrics as CSV/Markdown, a heatmap and per-muscle figures of a run or "
                                       "sweep file",
                        description="Tables and figures of a run or sweep file. Exit status 1 when the run "
                                    "diverged or has frames that did not settle (named on stdout).")
    rp.add_argument("file", help="an HDF5 file written by `warpmuscle run` or `warpmuscle sweep`")
    rp.add_argument("--output", "-o", default="report", help="output folder")
    rp.add_argument("--method", default="fd_poly", help="moment-arm method of the heatmap")
    rp.add_argument("--allow-unsettled", action="store_true",
                    help="exit 0 when the only problem is frames that did not settle within the substep budget (they are still named on stdout and in the file); diverged worlds still exit 1")
    rp.add_argument("--frame", type=int,
                    help="with a run stored by `run --store-geometry`: the frame drawn in 3D with bones and "
                         "fibres (negative counts from the end; default the middle frame)")
    rp.set_defaults(func=handle)


def handle(args) -> int:
    """Exit status 0; 1 when the run it reports diverged or has unsettled frames (said on stdout; unsettled
    frames alone exit 0 with --allow-unsettled)."""
    from ..h5.grid import is_grid_file
    from ..h5.run import open_run
    from ..report import exit_status, run_status, status_lines, write_report

    files = write_report(args.file, args.output, method=args.method, frame=args.frame)
    print(f"wrote {len(files)} files to {args.output}/: " + ", ".join(os.path.basename(f) for f in files[:6])
          + (" ..." if len(files) > 6 else ""))
    if is_grid_file(args.file):
        return 0
    with open_run(args.file) as h5:
        status = run_status(h5)
    for line in status_lines(status):
        print(line)
    return exit_status(status, allow_unsettled=args.allow_unsettled)
