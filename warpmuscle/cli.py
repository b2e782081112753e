"""The ``warpmuscle`` command line."""

from __future__ import annotations

import argparse
import os

import numpy as np
import sys
import time

from . import __version__
from .errors import WarpMuscleError

__all__ = ["main", "build_parser"]


def _kv(text: str):
    key, sep, value = text.partition("=")
    if not sep or not key:
        raise argparse.ArgumentTypeError(f"expected key=value, got {text!r}")
    return key.strip().replace("-", "_"), value.strip()


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="warpmuscle", description=__doc__.strip() if __doc__ else None)
    p.add_argument("--version", action="version", version=f"warpmuscle {__version__}")
    sub = p.add_subparsers(dest="command", metavar="COMMAND")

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
    pp.add_argument("--set", dest="overrides", action="append", type=_kv, default=[], metavar="KEY=VALUE",
                    help="override any preprocessing parameter (repeatable), e.g. --set k_mesh=0.5")
    pp.add_argument("--output", "-o", default="warpmuscle_preprocess.h5", help="output HDF5 file")
    pp.add_argument("--cache-dir", help="reuse/store results in this folder (keyed by mesh and parameters)")
    pp.add_argument("--plot", help="also write a PNG of field, contours and fibres")
    pp.add_argument("--quiet", "-q", action="store_true", help="print only errors")
    pp.set_defaults(func=cmd_preprocess)

    pr = sub.add_parser("run", help="the whole study on a scene: preprocess, simulate, action lines, metrics",
                        description="Run the study on a scene and write an HDF5 file (schema: docs/hdf5.md); "
                                    "prints the metrics table.")
    pr.add_argument("--scene", default="lower_limb", help="bundled scene name or .toml path (default lower_limb)")
    pr.add_argument("--output", "-o", default="warpmuscle_results.h5", help="output HDF5 file")
    pr.add_argument("--muscles", help="comma-separated subset of muscles")
    pr.add_argument("--sweeps", help="comma-separated subset of sweeps")
    pr.add_argument("--thresholds", help="adaptive thresholds in degrees, comma-separated (default 1..10,15,20)")
    pr.add_argument("--integrator", choices=["semi_implicit", "xpbd"], help="default semi_implicit")
    pr.add_argument("--dt", type=float, help="time step [s] (default 1e-4; 1e-3 suits xpbd)")
    pr.add_argument("--device", default="cpu", help="cpu or cuda")
    pr.add_argument("--cache-dir", default=".warpmuscle_cache", help="preprocessing cache folder")
    pr.add_argument("--method", default="fd_poly", help="moment-arm method of the printed table")
    pr.add_argument("--quiet", "-q", action="store_true")
    # its command and the --set/--config/--seed/--fresh flags come from cli_sweep.add_parsers below

    rp = sub.add_parser("report", help="metrics as CSV/Markdown, a heatmap and per-muscle figures of a run or "
                                       "sweep file")
    rp.add_argument("file", help="an HDF5 file written by `warpmuscle run` or `warpmuscle sweep`")
    rp.add_argument("--out", default="report", help="output folder")
    rp.add_argument("--method", default="fd_poly", help="moment-arm method of the heatmap")
    rp.set_defaults(func=cmd_report)

    bp = sub.add_parser("bench", help="benchmarks: throughput, accuracy against speed, stability, scaling",
                        description="Run benchmarks; writes JSON (with machine, device, versions, command) and "
                                    "PNG charts to --out and prints a summary.")
    bp.add_argument("what", nargs="?", default="all",
                    choices=["throughput", "accuracy", "stability", "scaling", "endtoend", "all"])
    bp.add_argument("--out", default="bench", help="output folder")
    bp.add_argument("--quick", action="store_true", help="fewer points, for a smoke run")
    bp.add_argument("--device", default="cpu")
    bp.add_argument("--cache-dir", default=".warpmuscle_cache")
    bp.set_defaults(func=cmd_bench)

    sc = sub.add_parser("scene", help="list, describe and render scenes")
    ssub = sc.add_subparsers(dest="scene_command", metavar="ACTION")
    sl = ssub.add_parser("list", help="the bundled scenes")
    sl.set_defaults(func=cmd_scene_list)
    si = ssub.add_parser("info", help="bodies, joints, sweeps and muscles of a scene")
    si.add_argument("scene", help="a bundled scene name or a .toml path")
    si.set_defaults(func=cmd_scene_info)
    sr = ssub.add_parser("render", help="a picture of bones, muscles and attachment areas")
    sr.add_argument("scene", help="a bundled scene name or a .toml path")
    sr.add_argument("--output", "-o", default="scene.png", help="PNG file to write")
    sr.add_argument("--preprocess", action="store_true", help="also preprocess and draw contours and fibres")
    sr.add_argument("--cache-dir", default=".warpmuscle_cache", help="preprocessing cache folder")
    sr.set_defaults(func=cmd_scene_render)
    sc.set_defaults(func=lambda a: (sc.print_help(), 2)[1])

    from . import cli_sweep

    cli_sweep.add_parsers(sub)  # `sweep`, and --set/--config/--seed/--fresh (resumable) for `run`
    return p


def cmd_report(args) -> int:
    from .report import write_report

    files = write_report(args.file, args.out, method=args.method)
    print(f"wrote {len(files)} files to {args.out}/: " + ", ".join(os.path.basename(f) for f in files[:6])
          + (" ..." if len(files) > 6 else ""))
    return 0


def cmd_bench(args) -> int:
    from .bench import machine_info, save_json

    os.makedirs(args.out, exist_ok=True)
    kinds = (["throughput", "accuracy", "stability", "scaling", "endtoend"] if args.what == "all"
             else [args.what])
    log = print
    for kind in kinds:
        t0 = time.perf_counter()
        print(f"== {kind}")
        if kind == "throughput":
            from .bench import throughput as T

            res = T.run(quick=args.quick, device=args.device, log=lambda *a, **k: None)
            print(T.report(res))
            if hasattr(T, "figure"):
                T.figure(res).savefig(os.path.join(args.out, "throughput.png"), dpi=110)
        elif kind == "accuracy":
            from .bench import accuracy as A

            res = A.run(quick=args.quick, cache_dir=args.cache_dir, log=log)
            for r in res["rows"]:
                print(f"  {r['setting']:18s} {r['wall_s']:6.1f} s  fibres vs finest "
                      f"{r.get('fibres_vs_finest_cm', float('nan')):7.3f} cm  line vs own fibres "
                      f"{r.get('line_vs_own_fibres_cm', float('nan')):7.3f} cm")
            print(f"  cheapest setting within 0.1 cm of the finest: {res['cheapest_within_0.1cm']}")
            A.figure(res).savefig(os.path.join(args.out, "accuracy_pareto.png"), dpi=110)
        elif kind == "stability":
            from .bench import stability as S
            from .study import StudyConfig, run_study

            res = S.integrator_map(quick=args.quick, log=log)
            S.figure_map(res).savefig(os.path.join(args.out, "stability_map.png"), dpi=110)
            study = run_study("lower_limb", None, StudyConfig(muscles=("psoas_r", "pect_r"), sweeps=("hip_flexion",),
                                                              cache_dir=args.cache_dir), quiet=True)
            res["adaptive"] = S.adaptive_blowup(study)
            S.figure_adaptive(res["adaptive"]).savefig(os.path.join(args.out, "adaptive_blowup.png"), dpi=110)
            for r in res["adaptive"]["rows"]:
                print(f"  {r['muscle']:10s} T={r['threshold_deg']:4g} deg: up to {r['max_via_points']:4d} via points"
                      f"{' (BLOWN UP)' if r['blown_up'] else ''}; max jump FD {r['max_jump_fd_cm']:7.2f} cm, "
                      f"fixed topology {r['max_jump_fixed_topology_cm']:6.2f} cm, virtual work "
                      f"{r['max_jump_virtual_work_cm']:6.2f} cm")
        elif kind == "scaling":
            from .bench import scaling as C

            res = C.run(quick=args.quick, cache_dir=args.cache_dir, log=log)
            C.figure(res).savefig(os.path.join(args.out, "scaling.png"), dpi=110)
        else:
            from .bench import endtoend as E

            res = E.run(quick=args.quick, cache_dir=args.cache_dir, log=log)
            E.figure(res).savefig(os.path.join(args.out, "endtoend.png"), dpi=110)
        res = {"kind": kind, "machine": machine_info(args.device), "wall_s": time.perf_counter() - t0, **res}
        save_json(res, os.path.join(args.out, f"{kind}.json"))
        print(f"   ({kind}: {res['wall_s']:.0f} s; wrote {args.out}/{kind}.json)")
    return 0


def cmd_scene_list(args) -> int:
    from .scene import SceneError, list_scenes, load_scene

    for name in list_scenes():
        try:
            s = load_scene(name)
            print(f"{name:14s} {s.description}  [{len(s.muscles)} muscles, sweeps: {', '.join(s.sweeps)}]")
        except SceneError as exc:
            print(f"{name:14s} unavailable here: {exc}")
    return 0


def cmd_scene_info(args) -> int:
    from .scene import attachment_ids, load_scene

    s = load_scene(args.scene)
    print(f"scene {s.name}: {s.description}")
    print(f"  file: {s.path}")
    print("bodies:")
    for name, b in s.bodies.items():
        if b.mesh:
            m = s.bone_mesh(name)
            print(f"  {name:12s} parent={b.parent or '-':10s} {m.vertex_count:6d} vertices  {m.report.summary()}")
            if name in s.repairs:
                print(f"  {'':12s} repaired: {s.repairs[name].get('summary', s.repairs[name])}")
        else:
            print(f"  {name:12s} parent={b.parent or '-':10s} (no mesh)")
    print("joints:")
    for j in s.skeleton.joints.values():
        rng = "" if not np.isfinite(j.range[0]) else (
            f" range [{np.rad2deg(j.range[0]):.0f}, {np.rad2deg(j.range[1]):.0f}] deg" if j.type == "hinge"
            else f" range [{j.range[0]:.3f}, {j.range[1]:.3f}] m")
        coupled = (f" coupled to {j.coupled_to} (poly {[round(float(c), 6) for c in j.polynomial]})"
                   if j.coupled_to else "")
        print(f"  {j.name:30s} {j.type:5s} on {j.body:10s} axis {np.round(j.axis, 4).tolist()}{rng}{coupled}")
    for where, fit in s.fits.items():
        if fit["fit"] == "femoral_head":
            extra = (f"; {fit['landmark_distance_m'] * 1e3:.2f} mm from the dataset landmark"
                     if "landmark_distance_m" in fit else "")
            extra += f"; fit rms {fit['rms_m'] * 1e3:.2f} mm" if fit.get("rms_m") is not None else ""
            extra += (f"; acetabulum sphere centre {fit['acetabulum_distance_m'] * 1e3:.2f} mm from it"
                      if "acetabulum_distance_m" in fit else "")
            print(f"  fit {where}: femoral head sphere centre {np.round(np.array(fit['centre_m']) * 1e3, 2).tolist()} mm, "
                  f"radius {fit['radius_m'] * 1e3:.2f} mm{extra}")
        else:
            print(f"  fit {where}: knee axis through the condyle centres, point "
                  f"{np.round(np.array(fit['point_m']) * 1e3, 2).tolist()} mm, axis {np.round(fit['axis'], 4).tolist()}")
    print("sweeps:")
    for sw in s.sweeps.values():
        lo, hi = sw.range_deg
        print(f"  {sw.name:14s} {sw.joint} {lo:g}..{hi:g} deg, {len(sw.angles)} frames")
    print("muscles:")
    for name, m in s.muscles.items():
        mesh = s.muscle_mesh(name)
        o, i = attachment_ids(s, name)
        if name in s.repairs:
            print(f"  {name:14s} repaired: {s.repairs[name].get('summary', s.repairs[name])}")
        if name in s.generated:
            g = s.generated[name]
            print(f"  {name:14s} generated {g['kind']} surface, volume {g.get('volume', 0) * 1e6:.1f} cm3, "
                  f"{g['vertices_moved_out_of_bones']} vertices moved out of bones (at most "
                  f"{g['largest_move_m'] * 1e3:.1f} mm), centre line moved up to {g['centre_line_largest_move_m'] * 1e3:.1f} mm, "
                  f"{g['sections_thinned']} sections thinned to fit")
        crossing = [sw for sw in s.sweeps if s.crosses(name, sw)]
        reach = s.reachable_bones(name)
        print(f"  {name:14s} {mesh.vertex_count:6d} vertices, origin {m.origin_body} ({len(o)} vertices), "
              f"insertion {m.insertion_body} ({len(i)} vertices); n_slices={m.params.n_slices}, "
              f"n_fibres={m.params.n_fibres}, mesh_connections={m.params.mesh_connections}")
        print(f"  {'':14s} crosses: {', '.join(crossing) or 'none'}; may touch: {', '.join(reach) or 'none'}"
              + (f"; path from {m.source} ({len(m.path)} points)" if m.path else ""))
    from .scene import scene_report_lines

    print("\n".join(scene_report_lines(s)))
    return 0


def cmd_scene_render(args) -> int:
    from .plots import plot_scene
    from .preprocess import preprocess
    from .scene import attachment_ids, load_scene

    s = load_scene(args.scene)
    pre = None
    if args.preprocess:
        pre = {}
        for name, m in s.muscles.items():
            o, i = attachment_ids(s, name)
            pre[name] = preprocess(s.muscle_mesh(name), {"ids": o}, {"ids": i}, m.params, cache_dir=args.cache_dir)
    _check_writable(args.output)
    plot_scene(s, pre).savefig(args.output, dpi=110)
    print(f"wrote {args.output}")
    return 0


def cmd_preprocess(args) -> int:
    from .preprocess import PreprocessParams, load_mesh, parse_selection, preprocess, save_preprocessed

    t0 = time.perf_counter()
    if args.example:
        if args.mesh:
            raise WarpMuscleError("give either MESH or --example, not both")
        from .examples import EXAMPLE_ATTACHMENTS, example_muscle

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
    _check_writable(args.output)
    res = preprocess(mesh, origin, insertion, params, cache_dir=args.cache_dir)
    save_preprocessed(res, args.output)
    if args.plot:
        from .plots import plot_preprocessed

        plot_preprocessed(res).savefig(args.plot, dpi=110)
    if not args.quiet:
        _print_summary(res, args, time.perf_counter() - t0)
    return 0


def _check_writable(path: str) -> None:
    from .h5io import check_output_path

    check_output_path(path)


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


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    try:
        return int(args.func(args) or 0)
    except WarpMuscleError as exc:
        print(f"warpmuscle: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("warpmuscle: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
