"""``warpmuscle preprocess``: one muscle mesh -> harmonic field -> contours -> fibres -> network."""

from __future__ import annotations

import time

from ..errors import WarpMuscleError
from .common import check_writable, key_value

__all__ = ["add_parser", "handle"]


def add_parser(sub) -> None:
    pp = sub.add_parser("preprocess", help="muscle mesh -> harmonic field -> contours -> fibres -> network",
                        description="Preprocess one muscle mesh and write the result (an HDF5 file that is "
                                    "also a valid preprocessing cache).")
    pp.add_argument("mesh", nargs="?", help="muscle mesh (OBJ, STL, PLY or OFF)")
    pp.add_argument("--example", action="store_true", help="use the bundled generated example muscle")
    pp.add_argument("--units", choices=["mm", "m"], help="units of the mesh file (required with MESH)")
    pp.add_argument("--origin", help="origin area: ids:0,1,2 | ids:@FILE | point:X,Y,Z:R | bone:PATH:D | end:min|max:D "
                                     "(lengths in --units)")
    pp.add_argument("--insertion", help="insertion area, same forms as --origin")
    pp.add_argument("--keep-largest", action="store_true", help="keep the largest connected component")
    pp.add_argument("--n-fibres", type=int, help="number of fibres (default 100)")
    pp.add_argument("--n-slices", type=int, help="number of slices (default 20)")
    pp.add_argument("--template", help="fibre template: parallel (default) or fanned")
    pp.add_argument("--set", dest="overrides", action="append", type=key_value, default=[], metavar="KEY=VALUE",
                    help="override any preprocessing parameter (repeatable), e.g. --set k_mesh=0.5")
    pp.add_argument("--output", "-o", default="warpmuscle_preprocess.h5", help="output HDF5 file")
    pp.add_argument("--cache-dir", help="reuse/store results in this folder (keyed by mesh and parameters)")
    pp.add_argument("--plot", help="also write a PNG of field, contours and fibres")
    pp.add_argument("--quiet", "-q", action="store_true", help="print only errors")
    pp.set_defaults(func=handle)


def handle(args) -> int:
    from ..preprocess import PreprocessParams, load_mesh, parse_selection, preprocess, save_preprocessed

    t0 = time.perf_counter()
    if args.example:
        if args.mesh:
            raise WarpMuscleError("give either MESH or --example, not both")
        from ..examples import EXAMPLE_ATTACHMENTS, example_muscle

        mesh = example_muscle()
        origin = parse_selection(args.origin, units=args.units or "m") if args.origin else EXAMPLE_ATTACHMENTS["origin"]
        insertion = (parse_selection(args.insertion, units=args.units or "m") if args.insertion
                     else EXAMPLE_ATTACHMENTS["insertion"])
    else:
        if not args.mesh:
            raise WarpMuscleError("preprocess needs a MESH file (or --example)")
        missing = [f for f in ("units", "origin", "insertion") if getattr(args, f) is None]
        if missing:
            raise WarpMuscleError(f"{args.mesh}: missing --{', --'.join(missing)}")
        mesh = load_mesh(args.mesh, units=args.units, keep_largest=args.keep_largest)
        origin = parse_selection(args.origin, units=args.units)
        insertion = parse_selection(args.insertion, units=args.units)
    values = dict(args.overrides)
    for name in ("n_fibres", "n_slices", "template"):
        if getattr(args, name) is not None:
            values[name] = getattr(args, name)
    params = PreprocessParams.from_dict(values, where="--set")
    check_writable(args.output)
    res = preprocess(mesh, origin, insertion, params, cache_dir=args.cache_dir)
    save_preprocessed(res, args.output)
    if args.plot:
        from ..plots import plot_preprocessed

        plot_preprocessed(res).savefig(args.plot, dpi=110)
    if not args.quiet:
        _print_summary(res, args, time.perf_counter() - t0)
    return 0


def _print_summary(res, args, wall: float) -> None:
    s = res.summary()
    rep = res.mesh.report
    print(f"muscle        {s['muscle']}  ({rep.source})")
    print(f"mesh          {rep.summary()}")
    print(f"attachments   origin {s['origin_vertices']} vertices, insertion {s['insertion_vertices']} vertices")
    print(f"field         {res.field.weights} weights, {s['clamped_angles']} angles clamped, "
          f"{s['interior_extrema']} interior extrema")
    print(f"contours      {s['slices']} slices, {s['contour_points']} points, "
          f"{s['branching_slices']} slices with several loops, {s['subdivided_points']} points added by subdivision")
    print(f"fibres        {s['fibres']} ({res.params.template} template), "
          f"{s['fibre_points_outside']} of {s['slices'] * s['fibres']} fibre points outside their contour")
    print(f"network       {s['nodes']} nodes, {s['springs']} springs, {s['mesh_springs']} mesh springs")
    if res.from_cache:
        print("timings       loaded from cache")
    else:
        print("timings       " + ", ".join(f"{k} {v * 1e3:.1f} ms" for k, v in res.timings.items()))
    print(f"wrote         {args.output}" + (f" and {args.plot}" if args.plot else ""))
    print(f"done in {wall:.2f} s")
