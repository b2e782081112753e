"""The whole study on a scene: preprocess (cached) -> simulate every sweep in one batch per sweep ->
every action line, threshold and moment-arm method -> metrics -> HDF5 (schema: docs/hdf5.md)."""

from __future__ import annotations

import dataclasses
import json
import sys
import time
from dataclasses import dataclass, field

import numpy as np

from . import lines as L
from .h5io import atomic_h5, root_attributes, write_array
from .scene import Scene, load_scene
from .sim import SimParams
from .sim.sweep import SweepSettings
from .simulate import SweepFrames, preprocess_scene, simulate_sweep

__all__ = ["StudyConfig", "StudyResult", "run_study", "muscle_frames", "kinematics_for", "METRIC_COLUMNS"]

METRIC_COLUMNS = ("muscle", "joint", "line", "method", "rms_cm", "std_cm", "in_range", "max_jump_cm",
                  "rms_sum_cm", "n_frames", "max_via_points", "blown_up")


@dataclass(frozen=True)
class StudyConfig:
    """Everything a run depends on besides the scene (stored in the output as JSON)."""

    thresholds_deg: tuple = L.DEFAULT_THRESHOLDS_DEG
    sim: SimParams = SimParams()
    sweep: SweepSettings = SweepSettings()
    muscles: tuple | None = None  #: restrict to these muscles
    sweeps: tuple | None = None  #: restrict to these sweeps
    fd_step: float = 1e-4  #: [rad] bone displacement of the fixed-topology derivative
    poly_degree: int = 4  #: thesis smoothing
    cache_dir: str = ".warpmuscle_cache"
    device: str = "cpu"
    seed: int = 0

    def to_json(self) -> str:
        return json.dumps(dataclasses.asdict(self), sort_keys=True, default=str)


@dataclass
class StudyResult:
    """What a run produced (also written to HDF5)."""

    scene: str
    analyses: dict  #: {(muscle, sweep): LineAnalysis}
    frames: dict  #: {(muscle, sweep): SweepFrames}
    metrics: list  #: rows (see METRIC_COLUMNS)
    timings: dict = field(default_factory=dict)
    output: str | None = None

    def moment_arms(self, muscle: str, joint: str, line: str, method: str = "fd_poly"):
        """(angles [rad], moment arm [m]) of a line; ``line="fibres"`` gives (frames, n_fibres)."""
        a = self.analyses[(muscle, joint)]
        ma = a.moment_arms[line][method]
        return a.angles, (ma[:, 0] if ma.shape[1] == 1 else ma)


def kinematics_for(scene: Scene, sweep: str) -> L.Kinematics:
    sw = scene.sweeps[sweep]
    return L.Kinematics(angles=sw.angles, poses=lambda a, j=sw.joint: scene.skeleton.poses({j: a}), joint=sweep,
                        rest_angle=0.0)


def muscle_frames(scene: Scene, fibres, fr: SweepFrames) -> L.MuscleFrames:
    spec = scene.muscle(fr.muscle)
    rest_v = fibres.mesh.vertices
    return L.MuscleFrames(
        origin_body=spec.origin_body, insertion_body=spec.insertion_body, origin_centroid=fr.origin_centroid,
        insertion_centroid=fr.insertion_centroid, fibre_nodes=fr.fibre_nodes,
        rest_origin_centroid=rest_v[fibres.origin].mean(axis=0), rest_insertion_centroid=rest_v[fibres.insertion].mean(axis=0),
        rest_fibre_nodes=fibres.fibre_nodes, contour_points=fr.contour_points, template_centre=fr.template_centre,
        via_points=[(b, np.asarray(p)) for b, p in spec.via_points] or None, name=fr.muscle)


def _log(msg, quiet):
    if not quiet:
        print(msg, file=sys.stderr, flush=True)


def run_study(scene, output: str | None = None, config: StudyConfig = StudyConfig(), *, quiet: bool = False,
              command=None) -> StudyResult:
    """Run the study on ``scene`` (a Scene or a name/path) and write ``output`` (HDF5) if given."""
    t0 = time.perf_counter()
    sc = scene if isinstance(scene, Scene) else load_scene(scene)
    muscles = list(config.muscles or sc.muscles)
    for m in muscles:
        sc.muscle(m)  # clear error for unknown names
    timings = {}
    t = time.perf_counter()
    fibres = preprocess_scene(sc, muscles, cache_dir=config.cache_dir,
                              progress=None if quiet else lambda k, n, m: _log(f"preprocess {k}/{n} {m}", quiet))
    timings["preprocess_s"] = time.perf_counter() - t
    frames, analyses, rows = {}, {}, []
    sweeps = list(config.sweeps or sc.sweeps)
    for sw in sweeps:
        t = time.perf_counter()
        n = len(sc.sweeps[sw].angles)
        prog = None if quiet else (lambda k, tot, sw=sw: _log(f"simulate {sw}: frame {k}/{tot}", quiet)
                                   if k in (1, tot) or k % 10 == 0 else None)
        out = simulate_sweep(sc, sw, {m: fibres[m] for m in muscles}, {"default": config.sim}, config.sweep,
                             device=config.device, progress=prog)
        timings[f"simulate_{sw}_s"] = time.perf_counter() - t
        _log(f"simulate {sw}: {len(out)} muscles x {n} frames in {timings[f'simulate_{sw}_s']:.1f} s", quiet)
        t = time.perf_counter()
        kin = kinematics_for(sc, sw)
        for fr in out:
            frames[(fr.muscle, sw)] = fr
            if fr.status["diverged"]:
                _log(f"  {fr.muscle}: diverged ({fr.status['status']} at step {fr.status['step']}); lines skipped", quiet)
                continue
            a = L.analyse_muscle(kin, muscle_frames(sc, fibres[fr.muscle], fr), thresholds_deg=config.thresholds_deg,
                                 h=config.fd_step, degree=config.poly_degree)
            analyses[(fr.muscle, sw)] = a
            rows += a.table()
        timings[f"lines_{sw}_s"] = time.perf_counter() - t
    timings["total_s"] = time.perf_counter() - t0
    res = StudyResult(scene=sc.name, analyses=analyses, frames=frames, metrics=rows, timings=timings, output=output)
    if output:
        write_study(res, sc, config, output, command=command)
    return res


def write_study(res: StudyResult, scene: Scene, config: StudyConfig, path: str, command=None) -> None:
    """Write a study to HDF5 (docs/hdf5.md, format ``warpmuscle-run``)."""
    import h5py

    with atomic_h5(path) as h5:
        root_attributes(h5, kind="run", seed=config.seed, device=config.device, command=command)
        h5.attrs["scene"] = scene.name
        h5.attrs["scene_text"] = scene.text
        h5.attrs["config"] = config.to_json()
        h5.attrs["sign_convention"] = L.SIGN_CONVENTION + "; the thesis reported +dl/dtheta in cm"
        h5.attrs["timings"] = json.dumps(res.timings)
        h5.attrs["moment_arm_methods"] = json.dumps({
            "moment_arm": "thesis: finite differences dl/dq along the sweep (raw)",
            "moment_arm_smoothed": f"thesis 'Poly': moment_arm fitted by a degree-{config.poly_degree} polynomial",
            "moment_arm_fixed_topology": "dl/dq with the frame's points fixed in their bones, bones moved by +-h",
            "moment_arm_virtual_work": "sum over points of unit tension . point velocity (OpenSim's approach)"})
        g_m = h5.create_group("muscles")
        for (muscle, sweep), a in res.analyses.items():
            g = g_m.require_group(muscle).create_group(sweep)
            fr = res.frames[(muscle, sweep)]
            write_array(g, "angle", a.angles, "rad", ["frame"])
            g.attrs["joint"] = fr.joint
            gl = g.create_group("lines")
            for name, line in a.lines.items():
                ma = a.moment_arms[name]
                if name == "fibres":
                    gf = g.create_group("fibers")
                    write_array(gf, "length", line.lengths, "m", ["frame", "fibre"])
                    write_array(gf, "moment_arm", ma["fd"], "m", ["frame", "fibre"])
                    write_array(gf, "moment_arm_smoothed", ma["fd_poly"], "m", ["frame", "fibre"])
                    write_array(gf, "moment_arm_fixed_topology", ma["fixed_topology"], "m", ["frame", "fibre"])
                    write_array(gf, "moment_arm_virtual_work", ma["virtual_work"], "m", ["frame", "fibre"])
                    continue
                gg = gl.create_group(name)
                write_array(gg, "length", line.lengths[:, 0], "m", ["frame"])
                write_array(gg, "moment_arm", ma["fd"][:, 0], "m", ["frame"])
                write_array(gg, "moment_arm_smoothed", ma["fd_poly"][:, 0], "m", ["frame"])
                write_array(gg, "moment_arm_fixed_topology", ma["fixed_topology"][:, 0], "m", ["frame"])
                write_array(gg, "moment_arm_virtual_work", ma["virtual_work"][:, 0], "m", ["frame"])
                if "via_point_count" in line.info:
                    write_array(gg, "via_point_count", np.asarray(line.info["via_point_count"]), "1", ["frame"])
                    gg.attrs["blown_up"] = bool(line.info.get("blown_up", False))
            gs = g.create_group("simulation")
            write_array(gs, "steps", fr.steps, "1", ["frame"])
            write_array(gs, "settled", fr.settled.astype(np.int8), "1", ["frame"])
            write_array(gs, "volume", fr.volume, "m^3", ["frame"])
            gs.attrs["rest_volume_m3"] = fr.rest_volume
            gs.attrs["status"] = json.dumps(fr.status)
            gs.attrs["contact_bones"] = json.dumps(fr.contact_bones)
            gs.attrs["stats"] = json.dumps(fr.stats)
        diverged = {f"{m}/{s}": fr.status for (m, s), fr in res.frames.items() if fr.status["diverged"]}
        h5.attrs["diverged"] = json.dumps(diverged)
        write_metrics(h5, res.metrics)


def write_metrics(h5, rows) -> None:
    """The metrics table as a compound dataset ``/metrics`` (one row per muscle, joint, line, method)."""
    dt = np.dtype([("muscle", "S32"), ("joint", "S32"), ("line", "S32"), ("method", "S24"), ("rms_cm", "f8"),
                   ("std_cm", "f8"), ("in_range", "f8"), ("max_jump_cm", "f8"), ("rms_sum_cm", "f8"),
                   ("n_frames", "i4"), ("max_via_points", "i4"), ("blown_up", "i1")])
    arr = np.zeros(len(rows), dt)
    for k, r in enumerate(rows):
        for c in METRIC_COLUMNS:
            v = r.get(c, -1 if c in ("max_via_points", "blown_up") else np.nan)
            arr[k][c] = v.encode() if isinstance(v, str) else v
    ds = h5.create_dataset("metrics", data=arr)
    ds.attrs["unit"] = "cm (rms_cm, std_cm, max_jump_cm, rms_sum_cm); fraction (in_range)"
    ds.attrs["dims"] = ["row"]
    ds.attrs["reference"] = ("the fibres: each line's moment arm against the mean of the fibres' moment arms by the "
                             "same method; in_range: fraction of frames within the fibres' [min, max]; rms_sum_cm: "
                             "the thesis's root of the summed squares")


def format_table(rows, method: str = "fd_poly") -> str:
    """The metrics as a text table (one method), like the thesis's Figures 18 and 20."""
    sel = [r for r in rows if r["method"] == method]
    head = f"{'muscle':12s} {'joint':13s} {'line':18s} {'rms cm':>8s} {'std cm':>8s} {'in range':>9s} {'max jump':>9s}"
    out = [f"moment-arm errors against the fibres' mean ({method}; OpenSim sign r = -dL/dq)", head, "-" * len(head)]
    for r in sel:
        out.append(f"{r['muscle']:12s} {r['joint']:13s} {r['line']:18s} {r['rms_cm']:8.2f} {r['std_cm']:8.2f} "
                   f"{r['in_range']:9.2f} {r['max_jump_cm']:9.2f}")
    return "\n".join(out)
