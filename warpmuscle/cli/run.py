"""``warpmuscle run``: the whole study on a scene (preprocess, simulate, action lines, metrics) into
one run file, resumable per sweep (:func:`warpmuscle.study.run_to_file`)."""

from __future__ import annotations

import time

from ..errors import WarpMuscleError
from .common import check_method, command_line, positive_int

__all__ = ["add_parser", "handle", "run_params"]


def add_parser(sub) -> None:
    pr = sub.add_parser("run", help="the whole study on a scene: preprocess, simulate, action lines, metrics",
                        description="Run the study on a scene and write an HDF5 file (schema: docs/hdf5.md); "
                                    "prints the metrics table. An interrupted run resumes per sweep when rerun. "
                                    "Exit status 0; 1 when a world diverged or a frame did not settle (each named); "
                                    "2 for bad input (docs/errors.md).")
    # defaults None tell "not given" from "given", so --config values are not overridden by them
    pr.add_argument("--scene", help="bundled scene name or .toml path (default lower_limb)")
    pr.add_argument("--output", "-o", default="warpmuscle_results.h5", help="output HDF5 file")
    pr.add_argument("--muscles", help="comma-separated subset of muscles")
    pr.add_argument("--sweeps", help="comma-separated subset of sweeps")
    pr.add_argument("--thresholds", help="adaptive thresholds in degrees, comma-separated (default 1..10,15,20)")
    pr.add_argument("--integrator", choices=["semi_implicit", "xpbd"], help="default semi_implicit")
    pr.add_argument("--dt", type=float, help="the largest time step [s] (default 2e-4: each muscle steps at min(dt, 0.9 x its own "
                    "explicit stability bound), sweep.dt_bound_fraction; 0 there for one fixed dt; 1e-3 suits xpbd)")
    pr.add_argument("--device", help="cpu (default) or cuda")
    pr.add_argument("--cache-dir", help="preprocessing cache folder (default .warpmuscle_cache)")
    pr.add_argument("--method", default="fd_poly", help="moment-arm method of the printed table")
    pr.add_argument("--set", dest="assignments", action="append", default=[], metavar="KEY=VALUE",
                    help="override any scene, solver or study parameter (repeatable; values are TOML "
                         "literals): sim.stiffness_frequency=2000, sweep.dt=5e-5, sweep.integrator=xpbd, "
                         "study.thresholds_deg=[3,10], scene.muscles.psoas_r.n_slices=10, "
                         "scene.builder.n_around=16 (docs/sweeps.md)")
    pr.add_argument("--config", metavar="FILE.toml",
                    help="parameters as TOML tables [study], [sim], [sweep], [scene...] (same keys as --set; "
                         "--set and the other flags override it)")
    pr.add_argument("--seed", type=int, help="random seed stored with the results (study.seed)")
    pr.add_argument("--fresh", action="store_true",
                    help="start over: ignore the checkpoints of an interrupted run, and replace an existing run "
                         "file of another run")
    pr.add_argument("--workers", "-j", type=positive_int, default=None,
                    help="processes the sweeps are spread over (default: the cores this process may use; each "
                         "sweep is one batch either way, so the numbers do not depend on it)")
    pr.add_argument("--allow-unsettled", action="store_true",
                    help="exit 0 when the only problem is frames that did not settle within the substep budget (they are still named on stdout and in the file); diverged worlds still exit 1")
    pr.add_argument("--store-geometry", action="store_true",
                    help="also store every frame's fibre nodes, muscle surface and bone poses (float32, "
                         "compressed), for `warpmuscle report --frame`")
    pr.add_argument("--quiet", "-q", action="store_true")
    pr.set_defaults(func=handle)


def run_params(args) -> dict:
    """The dotted parameters of a ``run`` command line: --config, then the classic flags, then --set."""
    from ..config import load_config_file, normalize_param, parse_assignments

    params = {}
    if getattr(args, "config", None):
        params.update(load_config_file(args.config))
    flags = {}
    for flag in ("thresholds", "muscles", "sweeps", "scene", "cache_dir", "device"):
        # an empty value (e.g. an unset shell variable) is refused: leaving it out means "all"
        if getattr(args, flag, None) is not None and not str(getattr(args, flag)).strip(" ,"):
            raise WarpMuscleError(f"--{flag.replace('_', '-')} is empty (leave the flag out for the default)")
    if getattr(args, "thresholds", None) is not None:
        try:
            flags["study.thresholds_deg"] = [float(t) for t in args.thresholds.split(",") if t.strip()]
        except ValueError:
            raise WarpMuscleError(f"--thresholds must be numbers, got {args.thresholds!r}") from None
    for flag, key in (("scene", "study.scene"), ("muscles", "study.muscles"), ("sweeps", "study.sweeps"),
                      ("integrator", "sweep.integrator"), ("dt", "sweep.dt"), ("device", "study.device"),
                      ("cache_dir", "study.cache_dir")):
        if getattr(args, flag, None) is not None:  # (--dt 0 is checked, not dropped)
            flags[key] = getattr(args, flag)
    if getattr(args, "seed", None) is not None:
        flags["study.seed"] = args.seed
    for k, v in flags.items():
        params[k] = normalize_param(k, v, "--" + k.split(".")[1].replace("_deg", "").replace("_", "-"))
    params.update(parse_assignments(getattr(args, "assignments", []), "--set"))
    return params


def handle(args) -> int:
    import json

    from ..config import check_scenes, resolve
    from ..report import exit_status, status_lines
    from ..workers import default_workers
    from ..paths import check_output_path
    from ..study import format_table, run_to_file

    params = run_params(args)
    check_output_path(args.output, kind="run")
    check_method(args.method)
    run = resolve(params, "warpmuscle run")
    scenes = check_scenes([run], ["warpmuscle run"])
    scene = scenes[(run.scene, json.dumps(run.scene_overrides, sort_keys=True, default=str))]
    t0 = time.perf_counter()
    res = run_to_file(scene, run.config, args.output, scene_name=run.scene, scene_overrides=run.scene_overrides,
                      fresh=args.fresh, command=command_line(), progress=not args.quiet,
                      store_geometry=args.store_geometry, workers=args.workers or default_workers())
    wall = time.perf_counter() - t0
    if not args.quiet:
        print(format_table(res.metrics, args.method))
    from ..ladder import summary  # the fibre models used (sim.model, docs/ladder.md)

    if summary(res.frames):
        print(summary(res.frames))
    frames = sum(len(f.angles) for f in res.frames.values())
    print(f"wrote {args.output}: {len(res.analyses)} muscle-sweeps, {frames} muscle-frames in {wall:.1f} s "
          f"({frames / max(wall, 1e-9):.1f} muscle-frames/s)"
          + (f"; resumed {', '.join(res.resumed)} from an interrupted run" if res.resumed else ""))
    for note in res.notes:
        print(f"note: {note}")
    status = res.status()
    for line in status_lines(status):
        print(line)
    return exit_status(status, allow_unsettled=args.allow_unsettled)
