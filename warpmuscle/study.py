"""The study on a scene, once: preprocess (cached) -> simulate every sweep in one batch per sweep ->
every action line, threshold and moment-arm method -> metrics. :func:`run_study` is the one place
this happens: ``warpmuscle run``, :func:`warpmuscle.run` and every cell of ``warpmuscle sweep`` call
it; writing the result is :func:`warpmuscle.h5.run.write_run` (schema: docs/hdf5.md)."""

from __future__ import annotations

import dataclasses
import os
import time
from dataclasses import dataclass, field

import numpy as np

from . import lines as L
from . import progress as P
from .config import StudyConfig, digest, identity
from .errors import ConfigError, suggest
from .h5.common import check_output_path, code_version
from .h5.lock import OutputLock, clean_temporaries
from .h5.partial import Checkpoint, partial_folder
from .h5.run import METRIC_COLUMNS, write_run
from .scene import Scene, load_scene
from .simulate import SweepFrames, preprocess_scene, simulate_sweep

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

    def moment_arms(self, muscle: str, sweep: str, line: str, method: str = "fd_poly"):
        """(angles [rad], moment arm [m]) of a line; ``line="fibres"`` gives (frames, n_fibres)."""
        a = self.analyses[(muscle, sweep)]
        ma = a.moment_arms[line][method]
        return a.angles, (ma[:, 0] if ma.shape[1] == 1 else ma)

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
    """The kinematics of sweep ``sweep``: its joint's angles and the skeleton's poses."""
    sw = scene.sweeps[sweep]
    return L.Kinematics(angles=sw.angles, poses=lambda a, j=sw.joint: scene.skeleton.poses({j: a}), joint=sw.joint,
                        rest_angle=0.0)


def muscle_frames(scene: Scene, fibres, fr: SweepFrames) -> L.MuscleFrames:
    """What the action lines need of one simulated muscle through one sweep."""
    spec = scene.muscle(fr.muscle)
    rest_v = fibres.mesh.vertices
    return L.MuscleFrames(
        origin_body=spec.origin_body, insertion_body=spec.insertion_body, origin_centroid=fr.origin_centroid,
        insertion_centroid=fr.insertion_centroid, fibre_nodes=fr.fibre_nodes,
        rest_origin_centroid=rest_v[fibres.origin].mean(axis=0), rest_insertion_centroid=rest_v[fibres.insertion].mean(axis=0),
        rest_fibre_nodes=fibres.fibre_nodes, contour_points=fr.contour_points, template_centre=fr.template_centre,
        via_points=[(b, np.asarray(p)) for b, p in spec.via_points] or None, name=fr.muscle)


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
    sc = scene if isinstance(scene, Scene) else load_scene(scene)
    muscles = list(config.muscles or sc.muscles)
    for m in muscles:
        sc.muscle(m)  # clear error for unknown names
    sweeps = list(config.sweeps or sc.sweeps)
    for s in sweeps:
        if s not in sc.sweeps:
            raise ConfigError(f"scene '{sc.name}' has no sweep '{s}'{suggest(s, sc.sweeps)}")
    single = variants is None
    variants = {"default": config.sim} if single else dict(variants)
    cb, bar = P.callback("preprocess", "muscle", quiet=not progress)
    try:
        t = time.perf_counter()
        fibres = preprocess_scene(sc, muscles, cache_dir=config.cache_dir, progress=cb)
        shared = {"preprocess_s": time.perf_counter() - t}
    finally:
        bar.close()
    out = {label: StudyResult(scene=sc.name, analyses={}, frames={}, metrics=[], timings=dict(shared))
           for label in variants}
    resumed = []
    for sw in sweeps:
        got = checkpoint.load(sw) if checkpoint is not None else None
        if got is None:
            t = time.perf_counter()
            cb, bar = P.callback(f"simulate {sw}", "frame", quiet=not progress)
            try:
                frames = simulate_sweep(sc, sw, {m: fibres[m] for m in muscles}, variants, config.sweep,
                                        device=config.device, progress=cb)
            finally:
                bar.close()
            sim_t = {f"simulate_{sw}_s": time.perf_counter() - t}
            if checkpoint is not None:
                checkpoint.save(sw, frames, sim_t)
        else:
            frames, sim_t = got
            resumed.append(sw)
        kin = kinematics_for(sc, sw)
        for label, res in out.items():
            t = time.perf_counter()
            for fr in frames:
                if fr.variant != label:
                    continue
                res.frames[(fr.muscle, sw)] = fr
                if fr.status["diverged"]:
                    continue
                a = L.analyse_muscle(kin, muscle_frames(sc, fibres[fr.muscle], fr), thresholds_deg=config.thresholds_deg,
                                     h=config.fd_step, degree=config.poly_degree)
                res.analyses[(fr.muscle, sw)] = a
                res.metrics += metric_rows(a, sw)
            res.timings.update(sim_t)
            res.timings[f"lines_{sw}_s"] = time.perf_counter() - t
    for res in out.values():
        res.timings["total_s"] = time.perf_counter() - t0
        res.resumed = tuple(resumed)
    return out["default"] if single else out


def run_to_file(scene, config: StudyConfig, output, *, scene_name=None, scene_overrides=None, fresh: bool = False,
                command=None, progress: bool = False) -> StudyResult:
    """:func:`run_study` written to ``output`` (a run file), resumable: the output is locked against a
    second writer, each simulated sweep is checkpointed in ``.<output>.partial/`` and a rerun with
    the same scene, configuration and code version reuses those sweeps (``fresh`` ignores them); the
    checkpoints are removed once ``output`` is written. What ``warpmuscle run`` and
    :func:`warpmuscle.run` do. ``scene_name``/``scene_overrides``: how ``scene`` was loaded (part of
    the run's identity; default the scene's own name)."""
    output = os.fspath(output)
    check_output_path(output)
    sc = scene if isinstance(scene, Scene) else load_scene(scene, scene_overrides or None)
    ident = identity(scene_name or (scene if isinstance(scene, str) else sc.name), dict(scene_overrides or {}), config)
    key = digest([ident, sc.text, code_version()])
    with OutputLock(output):
        clean_temporaries(output)
        checkpoint = Checkpoint(partial_folder(output), key)
        if fresh:
            checkpoint.clear()
        res = run_study(sc, config, checkpoint=checkpoint, progress=progress)
        res.output = output
        write_run(output, res, sc, config, command=command)
        checkpoint.clear()
    return res


def format_table(rows, method: str = "fd_poly") -> str:
    """The metrics as a text table (one method), like the thesis's Figures 18 and 20."""
    sel = [r for r in rows if r["method"] == method]
    head = f"{'muscle':12s} {'sweep':13s} {'line':18s} {'rms cm':>8s} {'std cm':>8s} {'in range':>9s} {'max jump':>9s}"
    out = [f"moment-arm errors against the fibres' mean ({method}; OpenSim sign r = -dL/dq)", head, "-" * len(head)]
    for r in sel:
        out.append(f"{r['muscle']:12s} {r['sweep']:13s} {r['line']:18s} {r['rms_cm']:8.2f} {r['std_cm']:8.2f} "
                   f"{r['in_range']:9.2f} {r['max_jump_cm']:9.2f}")
    return "\n".join(out)
