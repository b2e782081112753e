"""The study on a scene, once: preprocess (cached) -> simulate every sweep in one batch per sweep ->
every action line, threshold and moment-arm method -> metrics. :func:`run_study` is the one place
this happens: ``warpmuscle run``, :func:`warpmuscle.run` and every cell of ``warpmuscle sweep`` call
it; writing the result is :func:`warpmuscle.h5.run.write_run` (schema: docs/hdf5.md)."""

from __future__ import annotations

import dataclasses
import os
import time
from concurrent.futures import as_completed
from dataclasses import dataclass, field

import numpy as np

from . import lines as L
from . import progress as P
from .config import StudyConfig, digest, identity, mesh_cache_dir
from .errors import ConfigError, FileKindError, OutputError, suggest
from .h5.common import check_output_path, code_version
from .h5.lock import OutputLock, clean_temporaries
from .h5.partial import Checkpoint, partial_folder
from .h5.run import METRIC_COLUMNS, read_run_key, write_run
from .paths import check_cache_dir
from .scene import Scene, load_scene
from .simulate import SweepFrames, preprocess_scene, simulate_sweep
from .workers import process_pool

__all__ = ["StudyConfig", "StudyResult", "run_study", "muscle_frames", "kinematics_for", "format_table",
           "metric_rows", "run_to_file", "METRIC_COLUMNS"]


@dataclass
class StudyResult:
    """What a run produced (what :func:`warpmuscle.h5.run.write_run` writes)."""

    scene: str
    analyses: dict  #: {(muscle, sweep): LineAnalysis}
    frames: dict  #: {(muscle, sweep): SweepFrames}
    metrics: list  #: rows (see METRIC_COLUMNS)
    timings: dict = field(default_factory=dict)
    output: str | None = None
    resumed: tuple = ()  #: sweeps read from a checkpoint instead of simulated
    surfaces: dict = field(default_factory=dict)  #: {muscle: (faces, 3) triangles of its simulated surface}
    notes: list = field(default_factory=list)  #: what intake changed that a reader should know (dropped components)

    def moment_arms(self, muscle: str, sweep: str, line: str, method: str = "fd_poly"):
        """(angles [rad], moment arm [m]) of a line; ``line="fibres"`` gives (frames, n_fibres)."""
        a = self.analyses[(muscle, sweep)]
        ma = a.moment_arms[line][method]
        return a.angles, (ma[:, 0] if ma.shape[1] == 1 else ma)

    def status(self) -> dict:
        """What went wrong (:func:`warpmuscle.report.run_status` of the written file): diverged worlds,
        unsettled frames per muscle and sweep, frame counts."""
        diverged = {f"{m}/{s}": f.status for (m, s), f in self.frames.items() if f.status["diverged"]}
        unsettled = {f"{m}/{s}": [int(k) for k in np.flatnonzero(~np.asarray(f.settled, bool))]
                     for (m, s), f in self.frames.items() if not np.asarray(f.settled, bool).all()}
        return {"diverged": diverged, "unsettled": unsettled,
                "frames": {f"{m}/{s}": len(f.angles) for (m, s), f in self.frames.items()}}

    @property
    def diverged(self) -> list:
        """``muscle/sweep`` of every world that diverged (its lines are not computed)."""
        return [f"{m}/{s}" for (m, s), f in self.frames.items() if f.status["diverged"]]

    def with_thresholds(self, thresholds_deg) -> "StudyResult":
        """This result restricted to the adaptive lines of ``thresholds_deg`` (a subset of the run's):
        the same numbers as a run with only those thresholds."""
        analyses, rows = {}, []
        for (m, sw), a in self.analyses.items():
            a = _subset(a, thresholds_deg)
            analyses[(m, sw)] = a
            rows += metric_rows(a, sw)
        return dataclasses.replace(self, analyses=analyses, metrics=rows)


def metric_rows(a: L.LineAnalysis, sweep: str) -> list:
    """The metrics rows of one muscle and sweep (``lines.metrics_table`` with the sweep's name)."""
    return [{"muscle": r["muscle"], "sweep": sweep, **r} for r in a.table()]


def _subset(a, thresholds):
    keep = {float(t) for t in thresholds}
    names = [n for n, line in a.lines.items()
             if "threshold_deg" not in line.info or float(line.info["threshold_deg"]) in keep]
    return dataclasses.replace(a, lines={n: a.lines[n] for n in names}, moment_arms={n: a.moment_arms[n] for n in names})


def kinematics_for(scene: Scene, sweep: str) -> L.Kinematics:
    """The kinematics of sweep ``sweep``: its joint's angles and the skeleton's poses (other joints
    held as the sweep says, every joint measured from the pose the meshes were captured in)."""
    sw = scene.sweeps[sweep]
    rest = scene.skeleton.poses()
    return L.Kinematics(angles=sw.angles, poses=lambda a, s=sweep: scene.skeleton.poses(scene.sweep_q(s, a)),
                        joint=sw.joint, rest_poses={b: (p.R[0], p.t[0]) for b, p in rest.items()})


def sweep_settings(config: StudyConfig):
    """The run's sweep settings, the bones' SDF cache in the run's cache folder unless set."""
    from .sim.sweep import SweepSettings

    st = config.sweep
    if st.bone_cache == SweepSettings().bone_cache and config.cache_dir:
        st = dataclasses.replace(st, bone_cache=os.path.join(config.cache_dir, "bones"))
    return st


def line_bones(scene: Scene, muscle: str) -> dict:
    """``{bone: (vertices, faces)}`` in each bone's own frame: the bones the muscle can reach, with
    its origin and insertion bones (what the lines give their bone-fixed points to, by proximity)."""
    spec = scene.muscle(muscle)
    names = dict.fromkeys([spec.origin_body, spec.insertion_body, *scene.reachable_bones(muscle)])
    return {b: (scene.bone_mesh(b).vertices, scene.bone_mesh(b).faces) for b in names
            if scene.bodies[b].mesh is not None}


def muscle_frames(scene: Scene, fibres, fr: SweepFrames) -> L.MuscleFrames:
    """What the action lines need of one simulated muscle through one sweep."""
    spec = scene.muscle(fr.muscle)
    rest_v = fibres.mesh.vertices
    return L.MuscleFrames(
        origin_body=spec.origin_body, insertion_body=spec.insertion_body, origin_centroid=fr.origin_centroid,
        insertion_centroid=fr.insertion_centroid, fibre_nodes=fr.fibre_nodes,
        rest_origin_centroid=rest_v[fibres.origin].mean(axis=0), rest_insertion_centroid=rest_v[fibres.insertion].mean(axis=0),
        rest_fibre_nodes=fibres.fibre_nodes, contour_points=fr.contour_points, template_centre=fr.template_centre,
        via_points=[(b, np.asarray(p)) for b, p in spec.via_points] or None, name=fr.muscle,
        bones=line_bones(scene, fr.muscle) or None)


#: fewest frames a sweep needs for moment arms (finite differences of lengths along the sweep)
MIN_FRAMES = 3


def check_study(sc: Scene, muscles: list, sweeps: list) -> None:
    """Refuse, before any work, a study that would give an empty or meaningless result: no sweep, no
    muscle that crosses a sweep, a sweep with too few frames, or frames outside the sweep's range."""
    if not sweeps:
        raise ConfigError(f"scene '{sc.name}' has no sweeps: nothing to simulate (add a [sweeps.<name>] table)")
    pairs = [(m, s) for s in sweeps for m in muscles if sc.crosses(m, s)]
    if not pairs:
        raise ConfigError(f"scene '{sc.name}': no muscle of {', '.join(muscles)} crosses a sweep of "
                          f"{', '.join(sweeps)} (a muscle crosses a sweep when the sweep moves its origin body "
                          "relative to its insertion body): nothing to simulate")
    for s in dict.fromkeys(s for _, s in pairs):
        sw = sc.sweeps[s]
        lo, hi = sw.range_deg
        ang = np.rad2deg(np.asarray(sw.angles, float))
        if len(ang) < MIN_FRAMES:
            raise ConfigError(f"scene '{sc.name}': sweep '{s}' has {len(ang)} frame(s) over [{lo:g}, {hi:g}] deg; "
                              f"moment arms need at least {MIN_FRAMES}: use a smaller step_deg")
        jlo, jhi = (float(x) for x in np.rad2deg(sc.skeleton.joints[sw.joint].range))
        if not np.isfinite(ang).all() or ang.min() < jlo - 1e-6 or ang.max() > jhi + 1e-6:
            raise ConfigError(f"scene '{sc.name}': sweep '{s}' would simulate {ang.min():g}..{ang.max():g} deg, "
                              f"outside joint '{sw.joint}' range [{jlo:g}, {jhi:g}] deg: choose a step_deg that "
                              "divides the sweep's range_deg")


def run_study(scene, config: StudyConfig = StudyConfig(), *, variants: dict | None = None, checkpoint=None,
              progress: bool = False):
    """Run the study on ``scene`` (a Scene, or a bundled name / TOML path).

    ``variants`` ({label: SimParams}) simulates each muscle once per variant, all in one batch per
    sweep (a world each), and returns {label: StudyResult}; without it the one variant is
    ``config.sim`` and the return value one :class:`StudyResult`. ``checkpoint`` (e.g.
    :class:`warpmuscle.h5.partial.Checkpoint`: ``load(sweep)`` -> (frames, timings) or None,
    ``save(sweep, frames, timings)``) keeps each simulated sweep so that an interrupted run resumes
    where it stopped. ``progress`` draws progress bars on a terminal.
    """
    t0 = time.perf_counter()
    sc = scene if isinstance(scene, Scene) else load_scene(scene, mesh_cache=mesh_cache_dir(config))
    muscles = list(config.muscles or sc.muscles)
    for m in muscles:
        sc.muscle(m)  # clear error for unknown names
    sweeps = list(config.sweeps or sc.sweeps)
    for s in sweeps:
        if s not in sc.sweeps:
            raise ConfigError(f"scene '{sc.name}' has no sweep '{s}'{suggest(s, sc.sweeps)}")
    check_study(sc, muscles, sweeps)
    single = variants is None
    variants = {"default": config.sim} if single else dict(variants)
    if config.cache_dir:
        sc.use_mesh_cache(mesh_cache_dir(config))
    cb, bar = P.callback("preprocess", "muscle", quiet=not progress)
    try:
        t = time.perf_counter()
        fibres = preprocess_scene(sc, muscles, cache_dir=config.cache_dir, progress=cb)
        shared = {"preprocess_s": time.perf_counter() - t}
    finally:
        bar.close()
    surfaces = {m: fibres[m].mesh.faces for m in muscles}
    notes = [f"{m}: its mesh had {len(r.components)} connected components; keep_largest kept the largest "
             f"({r.faces} faces) and dropped {r.component_faces_dropped} faces"
             for m in muscles if (r := fibres[m].mesh.report).component_faces_dropped]
    out = {label: StudyResult(scene=sc.name, analyses={}, frames={}, metrics=[], timings=dict(shared),
                              surfaces=surfaces, notes=list(notes)) for label in variants}
    resumed = []
    for sw in sweeps:
        unit = f"{sw}|{'+'.join(m for m in muscles if sc.crosses(m, sw))}" if getattr(
            checkpoint, "by_muscles", False) else sw
        got = checkpoint.load(unit) if checkpoint is not None else None
        if got is None:
            t = time.perf_counter()
            cb, bar = P.callback(f"simulate {sw}", "frame", quiet=not progress)
            try:
                frames = simulate_sweep(sc, sw, {m: fibres[m] for m in muscles}, variants, sweep_settings(config),
                                        device=config.device, progress=cb)
            finally:
                bar.close()
            sim_t = {f"simulate_{sw}_s": time.perf_counter() - t}
            if checkpoint is not None:
                checkpoint.save(unit, frames, sim_t)
        else:
            frames, sim_t = got
            resumed.append(sw)
        kin = kinematics_for(sc, sw)
        for label, res in out.items():
            t = time.perf_counter()
            for fr in sorted(frames, key=lambda f: muscles.index(f.muscle)):  # muscle order, whatever the rungs
                if fr.variant != label:
                    continue
                res.frames[(fr.muscle, sw)] = fr
                if fr.status["diverged"]:
                    continue
                a = L.analyse_muscle(kin, muscle_frames(sc, fibres[fr.muscle], fr), adaptive=config.adaptive(),
                                     h=config.fd_step, degree=config.poly_degree)
                res.analyses[(fr.muscle, sw)] = a
                res.metrics += metric_rows(a, sw)
            res.timings.update(sim_t)
            res.timings[f"lines_{sw}_s"] = time.perf_counter() - t
    for res in out.values():
        res.timings["total_s"] = time.perf_counter() - t0
        res.resumed = tuple(resumed)
    return out["default"] if single else out


_WORKER_SCENE: dict = {}  #: in a worker process: the last run's scene, by the run's key


def _worker_scene(payload: dict):
    """The scene a worker runs units of, once per run and process (a worker runs many units):
    unpickled from ``payload["scene_blob"]`` (the parent's loaded scene, with the muscle meshes it
    cleared of the bones: bp3d_leg takes 6.4 s to load, 0.001 s to unpickle) or, where the scene
    does not pickle (a builder's local functions), loaded again from its name and overrides. Kept
    under the run's key (scene text, configuration and code version)."""
    import pickle

    key = payload["key"]
    if key not in _WORKER_SCENE:
        _WORKER_SCENE.clear()
        blob = payload.get("scene_blob")
        _WORKER_SCENE[key] = pickle.loads(blob) if blob is not None else \
            load_scene(payload["scene"], payload["scene_overrides"] or None, mesh_cache=mesh_cache_dir(payload["config"]))
    return _WORKER_SCENE[key]


def _scene_blob(sc: Scene):
    """``sc`` pickled for the workers, or None where it does not pickle."""
    import pickle

    try:
        return pickle.dumps(sc)
    except (pickle.PicklingError, AttributeError, TypeError):  # e.g. lower_limb's builder closures
        return None


def _warm_worker(payload: dict) -> None:
    """In a worker process, while the parent preprocesses: Warp initialised and, where the scene is
    loaded again by name in each worker (``payload["load_scene"]``: it does not pickle), the scene
    loaded, so that the worker's first unit starts simulating at once. A scene that pickles comes
    with the units, preprocessed."""
    import warp as wp

    wp.init()
    if payload["load_scene"]:
        _worker_scene({**payload, "scene_blob": None})


def _unit_job(payload: dict) -> StudyResult:
    """In a worker process: the study of one (sweep, muscle) unit, checkpointed like a whole run's
    sweep."""
    sc = _worker_scene(payload)
    ck = Checkpoint(payload["folder"], payload["key"], by_muscles=True)
    sw, m = payload["unit"]
    return run_study(sc, dataclasses.replace(payload["config"], sweeps=(sw,), muscles=(m,)), checkpoint=ck)


def _canonical(res: StudyResult, sc: Scene, muscles: list, sweeps: list) -> StudyResult:
    """``res`` with frames, analyses and metric rows in sweep order, then muscle order: the order one
    process gives, whatever the parts were."""
    def key(k):
        m, sw = k
        return (sweeps.index(sw), muscles.index(m))

    res.frames = {k: res.frames[k] for k in sorted(res.frames, key=key)}
    res.analyses = {k: res.analyses[k] for k in sorted(res.analyses, key=key)}
    res.metrics = sorted(res.metrics, key=lambda r: key((r["muscle"], r["sweep"])))  # stable: rows keep their order
    return res


def _merge(parts: list) -> StudyResult:
    """Per-unit results as one (order: see :func:`_canonical`)."""
    first = parts[0]
    out = StudyResult(scene=first.scene, analyses={}, frames={}, metrics=[], timings={}, surfaces={})
    resumed = []
    for r in parts:
        out.analyses.update(r.analyses)
        out.frames.update(r.frames)
        out.metrics += r.metrics
        out.surfaces.update(r.surfaces)
        out.notes += [n for n in r.notes if n not in out.notes]
        resumed += [s for s in r.resumed if s not in resumed]
        for k, v in r.timings.items():
            out.timings[k] = out.timings.get(k, 0.0) + v if k in ("preprocess_s", "total_s") or k.startswith(
                ("simulate_", "lines_")) else v
    out.resumed = tuple(resumed)
    return out


def work_units(sc: Scene, fibres: dict, muscles: list, sweeps: list) -> list:
    """The run's (sweep, muscle) units, costliest first by the estimate frames x particles (ties in
    sweep, then muscle order). The workers take them in this order, each the next one as soon as it
    is free (list scheduling, longest first), so an estimate that is off (substeps per frame vary
    by muscle: on bp3d_leg the rectus femoris at the hip costs 42 s, the biceps femoris long head
    26 s, for about the same estimate) is made up by the short units at the end instead of leaving
    one process idle. A settled world is frozen until the next frame (warpmuscle.sim.sweep), so a
    muscle's numbers do not depend on what it is batched with: any split gives the numbers of one
    process."""
    units = []
    for sw in sweeps:
        frames = len(sc.sweeps[sw].angles)
        for m in muscles:
            if sc.crosses(m, sw):
                f = fibres[m]
                units.append((frames * (len(f.mesh.vertices) + f.n_slices * f.n_fibres), sw, m))
    return [(sw, m) for _, sw, m in sorted(units, key=lambda u: (-u[0], sweeps.index(u[1]), muscles.index(u[2])))]


def _run_parallel(sc: Scene, config: StudyConfig, source: tuple, checkpoint, workers: int, progress: bool):
    """The study spread over ``workers`` processes, one (sweep, muscle) unit at a time, costliest
    first, each worker taking the next unit when it is free (:func:`work_units`): the numbers equal
    one process's (tested bit for bit); the preprocessing cache is filled here first, then only read
    by the workers (and its files are written atomically anyway)."""
    muscles = list(config.muscles or sc.muscles)
    sweeps = [s for s in (config.sweeps or sc.sweeps) if any(sc.crosses(m, s) for m in muscles)]
    t0 = time.perf_counter()
    if config.cache_dir:
        sc.use_mesh_cache(mesh_cache_dir(config))
    base = {"scene": source[0], "scene_overrides": source[1], "key": checkpoint.key,
            "folder": str(checkpoint.folder), "config": config}
    # the workers start (spawned: Python, the package and Warp, about 1.5 s each) and, where the
    # scene does not pickle, load it, while this process preprocesses; the units go after
    n = min(workers, sum(sc.crosses(m, s) for s in sweeps for m in muscles))
    pool = process_pool(n)
    bar = None
    try:
        warm = {**base, "load_scene": _scene_blob(sc) is None}
        for _ in range(n):
            pool.submit(_warm_worker, warm)
        cb, bar = P.callback("preprocess", "muscle", quiet=not progress)
        try:
            fibres = preprocess_scene(sc, muscles, cache_dir=config.cache_dir, progress=cb)
        finally:
            bar.close()
        units = work_units(sc, fibres, muscles, sweeps)
        blob = _scene_blob(sc)  # the loaded scene, so that no worker loads it again
        jobs = [{**base, "scene_blob": blob, "unit": u} for u in units]
        bar = P.bar(len(jobs), "parts", "part", quiet=not progress)
        futures = [pool.submit(_unit_job, j) for j in jobs]  # taken in this order by whichever worker is free
        for f in as_completed(futures):  # the bar as they finish; the first failure raises here
            f.result()
            bar.update(1)
        parts = [f.result() for f in futures]  # merged in one order, whichever worker ran what
    finally:
        if bar is not None:
            bar.close()
        pool.shutdown(wait=True, cancel_futures=True)
    res = _canonical(_merge(parts), sc, muscles, sweeps)
    res.timings["total_s"] = time.perf_counter() - t0
    return res


def run_to_file(scene, config: StudyConfig, output, *, scene_name=None, scene_overrides=None, fresh: bool = False,
                command=None, progress: bool = False, store_geometry: bool = False, workers: int = 1) -> StudyResult:
    """:func:`run_study` written to ``output`` (a run file), resumable: the output is locked against a
    second writer, each simulated sweep is checkpointed in ``.<output>.partial/`` and a rerun with
    the same scene, configuration and code version reuses those sweeps (``fresh`` ignores them); the
    checkpoints are removed once ``output`` is written. What ``warpmuscle run`` and
    :func:`warpmuscle.run` do. ``scene_name``/``scene_overrides``: how ``scene`` was loaded (part of
    the run's identity; default the scene's own name). ``store_geometry`` also writes every frame's
    fibre nodes, surface and bone poses (docs/hdf5.md). ``workers`` > 1 simulates the (sweep,
    muscle) units in that many processes, costliest first, each worker taking the next unit when
    it is free (identical numbers: a settled world stops where it would stop alone); it needs a scene that
    the workers can load again (a name or path, or ``scene_name``), else the run stays in this
    process."""
    output = os.fspath(output)
    check_output_path(output, kind="run")  # refuses to replace anything but a run file
    check_cache_dir(config.cache_dir)
    sc = scene if isinstance(scene, Scene) else load_scene(scene, scene_overrides or None,
                                                           mesh_cache=mesh_cache_dir(config))
    ident = identity(scene_name or (scene if isinstance(scene, str) else sc.name), dict(scene_overrides or {}), config)
    key = digest([ident, sc.text, code_version()])
    with OutputLock(output):
        clean_temporaries(output)
        if not fresh and os.path.exists(output) and read_run_key(output) != key:
            raise FileKindError(f"{output}: holds the results of another run (another scene, parameters or code "
                                "version); rerun with --fresh (fresh=True) to replace it, or choose another --output")
        checkpoint = Checkpoint(partial_folder(output), key)
        if fresh:
            checkpoint.clear()
        source = (scene_name, scene_overrides) if scene_name else (scene, None) if isinstance(scene, str) else None
        check_study(sc, list(config.muscles or sc.muscles), list(config.sweeps or sc.sweeps))
        n_units = sum(sc.crosses(m, s) for m in (config.muscles or sc.muscles) for s in (config.sweeps or sc.sweeps))
        if workers > 1 and source is not None and n_units > 1:
            res = _run_parallel(sc, config, source, checkpoint, workers, progress)
        else:
            res = run_study(sc, config, checkpoint=checkpoint, progress=progress)
        res.output = output
        try:
            write_run(output, res, sc, config, command=command, run_key=key, geometry=store_geometry)
        except OutputError as exc:
            kept = f"; the {len(sweeps_of(res))} simulated sweeps are kept in {checkpoint.folder}: rerun the same " \
                   "command to write the file without simulating again"
            raise OutputError(str(exc) + kept) from None
        checkpoint.clear()
    return res


def sweeps_of(res: StudyResult) -> list:
    return list(dict.fromkeys(s for _, s in res.frames))


def format_table(rows, method: str = "fd_poly") -> str:
    """The metrics as a text table (one method), like the thesis's Figures 18 and 20."""
    sel = [r for r in rows if r["method"] == method]
    head = f"{'muscle':12s} {'sweep':13s} {'line':18s} {'rms cm':>8s} {'std cm':>8s} {'in range':>9s} {'max jump':>9s}"
    out = [f"moment-arm errors ({method}) against the fibres' tendon-excursion moment arm (OpenSim sign r = -dL/dq)", head, "-" * len(head)]
    for r in sel:
        out.append(f"{r['muscle']:12s} {r['sweep']:13s} {r['line']:18s} {r['rms_cm']:8.2f} {r['std_cm']:8.2f} "
                   f"{r['in_range']:9.2f} {r['max_jump_cm']:9.2f}")
    return "\n".join(out)
