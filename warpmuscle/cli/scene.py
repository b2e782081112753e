"""``warpmuscle scene list | info | render``: the bundled scenes, a scene's contents, a picture of it."""

from __future__ import annotations

import numpy as np

from ..paths import check_cache_dir
from ..plots import save_figure
from .common import check_figure_path

__all__ = ["add_parser", "handle_list", "handle_info", "handle_render"]


def add_parser(sub) -> None:
    sc = sub.add_parser("scene", help="list, describe and render scenes")
    ssub = sc.add_subparsers(dest="scene_command", metavar="ACTION")
    cache_help = ("cache folder (what is worked out from the bones is kept in its meshes/, as "
                  "`warpmuscle run` does; default .warpmuscle_cache)")
    sl = ssub.add_parser("list", help="the bundled scenes")
    sl.add_argument("--cache-dir", default=None, help=cache_help)
    sl.set_defaults(func=handle_list)
    si = ssub.add_parser("info", help="bodies, joints, sweeps and muscles of a scene")
    si.add_argument("scene", help="a bundled scene name or a .toml path")
    si.add_argument("--cache-dir", default=None, help=cache_help)
    si.set_defaults(func=handle_info)
    sr = ssub.add_parser("render", help="a picture of bones, muscles and attachment areas")
    sr.add_argument("scene", help="a bundled scene name or a .toml path")
    sr.add_argument("--output", "-o", default="scene.png", help="PNG file to write")
    sr.add_argument("--preprocess", action="store_true", help="also preprocess and draw contours and fibres")
    sr.add_argument("--cache-dir", default=".warpmuscle_cache", help="preprocessing cache folder (and " + cache_help + ")")
    sr.set_defaults(func=handle_render)
    sc.set_defaults(func=lambda a: (sc.print_help(), 2)[1])


def _mesh_cache(args, given: bool | None = None):
    """The mesh cache under ``--cache-dir``: a folder the user named is checked (a clear error for a
    bad one); the default is used where it can be (a read-only working folder just means no cache:
    the scene is worked out again)."""
    import os

    folder = args.cache_dir
    if given is None:
        given = folder is not None
    if given:
        check_cache_dir(folder)
    return os.path.join(folder or ".warpmuscle_cache", "meshes")


def handle_list(args) -> int:
    from ..scene import SceneError, list_scenes, load_scene

    cache = _mesh_cache(args)
    for name in list_scenes():
        try:
            s = load_scene(name, mesh_cache=cache)
            print(f"{name:14s} {s.description}  [{len(s.muscles)} muscles, sweeps: {', '.join(s.sweeps)}]")
        except SceneError as exc:
            print(f"{name:14s} unavailable here: {exc}")
    return 0


def handle_info(args) -> int:
    from ..scene import attachment_ids, load_scene

    s = load_scene(args.scene, mesh_cache=_mesh_cache(args))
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
    from ..scene import scene_report_lines

    print("\n".join(scene_report_lines(s)))
    return 0


def handle_render(args) -> int:
    from ..plots import plot_scene
    from ..scene import load_scene
    from ..setup import preprocess_setup, resolve_muscle

    check_figure_path(args.output)
    if args.preprocess:
        check_cache_dir(args.cache_dir)
    s = load_scene(args.scene, mesh_cache=_mesh_cache(args, given=args.preprocess))
    pre = None
    if args.preprocess:
        pre = {}
        for name in s.muscles:
            pre[name] = preprocess_setup(resolve_muscle(s, name), cache_dir=args.cache_dir)
    save_figure(plot_scene(s, pre), args.output, dpi=110)
    print(f"wrote {args.output}")
    return 0
