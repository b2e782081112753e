"""``warpmuscle report``: tables and figures of a run or sweep file."""

from __future__ import annotations

import os

__all__ = ["add_parser", "handle"]


def add_parser(sub) -> None:
    rp = sub.add_parser("report", help="metrics as CSV/Markdown, a heatmap and per-muscle figures of a run or "
                                       "sweep file")
    rp.add_argument("file", help="an HDF5 file written by `warpmuscle run` or `warpmuscle sweep`")
    rp.add_argument("--output", "-o", default="report", help="output folder")
    rp.add_argument("--method", default="fd_poly", help="moment-arm method of the heatmap")
    rp.set_defaults(func=handle)


def handle(args) -> int:
    from ..report import write_report

    files = write_report(args.file, args.output, method=args.method)
    print(f"wrote {len(files)} files to {args.output}/: " + ", ".join(os.path.basename(f) for f in files[:6])
          + (" ..." if len(files) > 6 else ""))
    return 0
