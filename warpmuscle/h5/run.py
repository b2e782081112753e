"""Run files (``format = warpmuscle-run``): what ``warpmuscle run`` and ``warpmuscle.run`` write, and
what every completed cell of a sweep file holds. Layout: :data:`.schema.SCHEMA` ``["run"]``."""

from __future__ import annotations

import contextlib
import json
import os

import numpy as np

from .. import lines as L
from ..errors import FileKindError, WarpMuscleError
from ..paths import not_a_file
from .common import FORMAT_VERSION, atomic_h5, file_format, newer_format, root_attributes, text
from .schema import FORMATS, METHOD_DATASETS, put

__all__ = ["METRIC_COLUMNS", "write_run", "read_run_key", "write_run_group", "read_geometry", "open_run", "read_metrics", "muscle_sweeps",
           "read_muscle_sweep", "read_moment_arms"]

KIND = "run"
_MJ = "muscles/<muscle>/<sweep>"

METRIC_COLUMNS = ("muscle", "sweep", "joint", "line", "method", "rms_cm", "std_cm", "in_range", "max_jump_cm",
                  "max_jump_beyond_fibres_cm", "rms_sum_cm", "n_frames", "max_via_points", "blown_up")
_METRIC_DTYPE = np.dtype([("muscle", "S32"), ("sweep", "S32"), ("joint", "S64"), ("line", "S32"), ("method", "S24"), ("rms_cm", "f8"),
                          ("std_cm", "f8"), ("in_range", "f8"), ("max_jump_cm", "f8"), ("max_jump_beyond_fibres_cm", "f8"),
                          ("rms_sum_cm", "f8"), ("n_frames", "i4"), ("max_via_points", "i4"), ("blown_up", "i1")])


def write_run(path, result, scene, config, command=None, *, run_key: str = "", geometry: bool = False) -> None:
    """Write a :class:`~warpmuscle.study.StudyResult` of ``scene`` under ``config`` to ``path``
    (atomically: a temporary file in the same folder renamed into place); ``run_key`` identifies the
    run (scene, parameters, code version) for a later rerun into the same file; ``geometry`` also
    stores every frame's fibre nodes and surface and the bones' poses (``run --store-geometry``)."""
    with atomic_h5(path) as h5:
        write_run_group(h5, result, scene, config, command, geometry=geometry)
        h5.attrs["run_key"] = run_key


def read_run_key(path) -> str:
    """The ``run_key`` of an existing run file (``""`` when absent or unreadable)."""
    import h5py

    try:
        with h5py.File(path, "r") as h5:
            return text(h5.attrs.get("run_key", ""))
    except Exception:  # noqa: BLE001 - unreadable: no key
        return ""


#: optional per-frame arrays of SweepFrames written to ``simulation/`` when the simulator gives them
OPTIONAL_SIMULATION = ("residual", "residual_surface", "peak_speed", "clearance_surface", "clearance_fibres")
#: bones drawn for display are decimated to at most this many faces
GEOMETRY_BONE_FACES = 4000


def write_run_group(h5, result, scene, config, command=None, *, geometry: bool = False) -> None:
    """The run file's content into an open h5py File or Group (a sweep cell's group)."""
    root_attributes(h5, kind=KIND, seed=config.seed, device=config.device, command=command)
    h5.attrs["scene"] = scene.name
    h5.attrs["scene_text"] = scene.text
    h5.attrs["config"] = config.to_json()
    h5.attrs["sign_convention"] = L.SIGN_CONVENTION  # (it says what the thesis reported, once)
    h5.attrs["timings"] = json.dumps(result.timings)
    h5.attrs["moment_arm_methods"] = json.dumps({
        "moment_arm": "thesis: finite differences dl/dq along the sweep (raw)",
        "moment_arm_smoothed": f"thesis 'Poly': moment_arm fitted by a degree-{config.poly_degree} polynomial",
        "moment_arm_fixed_topology": "dl/dq with the frame's points fixed in their bones, bones moved by +-h"})
    g_m = h5.create_group("muscles")
    for (muscle, sweep), a in result.analyses.items():
        g = g_m.require_group(muscle).create_group(sweep)
        fr = result.frames[(muscle, sweep)]
        put(g, KIND, f"{_MJ}/angle", a.angles)
        g.attrs["joint"] = fr.joint
        gl = g.create_group("lines")
        for name, line in a.lines.items():
            ma = a.moment_arms[name]
            if name == "fibres":
                gf = g.create_group("fibres")
                put(gf, KIND, f"{_MJ}/fibres/length", line.lengths)
                for method, ds in METHOD_DATASETS.items():
                    put(gf, KIND, f"{_MJ}/fibres/{ds}", ma[method])
                continue
            gg = gl.create_group(name)
            put(gg, KIND, f"{_MJ}/lines/<line>/length", line.lengths[:, 0])
            for method, ds in METHOD_DATASETS.items():
                put(gg, KIND, f"{_MJ}/lines/<line>/{ds}", ma[method][:, 0])
            if "via_point_count" in line.info:
                put(gg, KIND, f"{_MJ}/lines/<line>/via_point_count", np.asarray(line.info["via_point_count"]))
                gg.attrs["blown_up"] = bool(line.info.get("blown_up", False))
        gs = g.create_group("simulation")
        put(gs, KIND, f"{_MJ}/simulation/steps", fr.steps)
        put(gs, KIND, f"{_MJ}/simulation/settled", fr.settled.astype(np.int8))
        put(gs, KIND, f"{_MJ}/simulation/volume", fr.volume)
        for name in OPTIONAL_SIMULATION:
            value = getattr(fr, name, None)
            if value is not None:
                put(gs, KIND, f"{_MJ}/simulation/{name}", np.asarray(value, np.float64))
        gs.attrs["rest_volume_m3"] = fr.rest_volume
        gs.attrs["status"] = json.dumps(fr.status)
        gs.attrs["contact_bones"] = json.dumps(fr.contact_bones)
        gs.attrs["stats"] = json.dumps(fr.stats)
        gs.attrs["model"] = fr.stats.get("model", "full")  # the fibre-model rung (docs/ladder.md)
        gs.attrs["model_probe"] = json.dumps(fr.stats.get("model_probe", {}))
        if geometry:
            _write_geometry(g.create_group("geometry"), fr, result, scene)
    diverged = {f"{m}/{s}": fr.status for (m, s), fr in result.frames.items() if fr.status["diverged"]}
    h5.attrs["diverged"] = json.dumps(diverged)
    _write_metrics(h5, result.metrics)


def _f32(group, path, data):
    """A float32 dataset, always gzip+shuffle (geometry is large and smooth)."""
    from .schema import entry

    e = entry(KIND, path)
    ds = group.create_dataset(e.name, data=np.asarray(data, np.float32), compression="gzip", compression_opts=4,
                              shuffle=True, chunks=True)
    ds.attrs["unit"] = e.unit
    ds.attrs["dims"] = list(e.dims)
    return ds


def _write_geometry(g, fr, result, scene) -> None:
    """Per-frame fibre nodes and surface, the surface's faces, and the bones near the muscle with
    their poses at every frame (float32, compressed)."""
    _f32(g, f"{_MJ}/geometry/fibre_nodes", fr.fibre_nodes)
    _f32(g, f"{_MJ}/geometry/surface_vertices", fr.surface)
    faces = result.surfaces.get(fr.muscle)
    if faces is not None:
        put(g, KIND, f"{_MJ}/geometry/surface_faces", np.asarray(faces, np.int64))
    spec = scene.muscle(fr.muscle)
    bodies = list(dict.fromkeys([spec.origin_body, spec.insertion_body, *fr.contact_bones]))
    poses = scene.skeleton.poses({fr.joint: np.asarray(fr.angles, float)})
    gb = g.create_group("bones")
    for body in bodies:
        if body not in scene.bodies or scene.bodies[body].mesh is None:
            continue
        try:
            mesh = scene.bone_mesh(body)
        except WarpMuscleError:
            continue
        v, f = _decimated(mesh.vertices, mesh.faces, GEOMETRY_BONE_FACES)
        gg = gb.create_group(body)
        _f32(gg, f"{_MJ}/geometry/bones/<body>/vertices", v)
        put(gg, KIND, f"{_MJ}/geometry/bones/<body>/faces", f.astype(np.int64))
        put(gg, KIND, f"{_MJ}/geometry/bones/<body>/rotation", poses[body].R)
        put(gg, KIND, f"{_MJ}/geometry/bones/<body>/translation", poses[body].t)


def _decimated(v, f, max_faces):
    if len(f) <= max_faces:
        return np.asarray(v), np.asarray(f)
    import trimesh

    d = trimesh.Trimesh(v, f, process=False).simplify_quadric_decimation(face_count=max_faces)
    return np.asarray(d.vertices), np.asarray(d.faces)


def read_geometry(h5, muscle: str, sweep: str) -> dict | None:
    """The stored geometry of one muscle and sweep (None when the run did not store it):
    ``{"fibre_nodes" (F, S, n, 3), "surface_vertices" (F, V, 3), "surface_faces", "angle",
    "bones": {body: {"vertices", "faces", "rotation" (F, 3, 3), "translation" (F, 3)}}}`` [m]."""
    g = h5["muscles"][muscle][sweep]
    if "geometry" not in g:
        return None
    geo = g["geometry"]
    out = {k: geo[k][()] for k in ("fibre_nodes", "surface_vertices", "surface_faces") if k in geo}
    out["angle"] = g["angle"][()]
    out["bones"] = {b: {k: gb[k][()] for k in gb} for b, gb in geo.get("bones", {}).items()}
    return out


def _write_metrics(h5, rows) -> None:
    arr = np.zeros(len(rows), _METRIC_DTYPE)
    for k, r in enumerate(rows):
        for c in METRIC_COLUMNS:
            v = r.get(c, -1 if c in ("max_via_points", "blown_up") else np.nan)
            arr[k][c] = v.encode() if isinstance(v, str) else v
    ds = put(h5, KIND, "metrics", arr)
    ds.attrs["reference"] = ("every line and method against one reference, the fibres' tendon-excursion moment arm "
                             "(each fibre's finite differences smoothed by the degree-4 polynomial, mean over fibres); "
                             "rms_cm: root mean square over frames; rms_sum_cm: the thesis's root-sum-square; "
                             "in_range: fraction of frames within the fibres' [min, max]; max_jump_beyond_fibres_cm: "
                             "largest frame-to-frame change of the line's moment arm minus the fibres' raw finite "
                             "differences (beyond the fibres' own change)")


@contextlib.contextmanager
def open_run(path):
    """Open a run file for reading, refusing anything else with a clear error."""
    import h5py

    path = os.fspath(path)
    if not os.path.isfile(path):
        raise WarpMuscleError(f"{path}: {not_a_file(path)}")
    try:
        h5 = h5py.File(path, "r")
    except OSError as exc:
        raise WarpMuscleError(f"{path}: not a readable HDF5 file ({exc})") from None
    with h5:
        fmt = file_format(h5)
        if fmt != FORMATS[KIND]:
            raise FileKindError(f"{path}: not a warpmuscle run file (format {fmt!r})")
        if (v := newer_format(h5)) is not None:
            raise FileKindError(f"{path}: written by a newer warpmuscle (format version {v}; this one reads up to "
                                f"{FORMAT_VERSION}): update warpmuscle to read it")
        yield h5


def read_metrics(h5) -> list[dict]:
    """The ``metrics`` table of a run file or cell group as dicts."""
    arr = h5["metrics"][()]
    # files written before a column existed read it as missing (NaN), not as an error
    missing = {c: np.nan for c in ("max_jump_beyond_fibres_cm",) if c not in arr.dtype.names}
    return [{**missing, **{n: (text(r[n]) if isinstance(r[n], bytes) else r[n].item()) for n in arr.dtype.names}}
            for r in arr]


def muscle_sweeps(h5) -> list[tuple]:
    """(muscle, sweep) pairs of a run file or cell group, in file order."""
    return [(m, j) for m in h5.get("muscles", {}) for j in h5["muscles"][m]]


def read_muscle_sweep(h5, muscle: str, sweep: str) -> dict:
    """One muscle and sweep as plain arrays: ``{"angle", "joint", "fibres": {dataset: (F, n)}, "lines":
    {line: {dataset: (F,)}}}`` [rad, m]."""
    g = h5["muscles"][muscle][sweep]
    lines = {n: {k: v[()] for k, v in gl.items()} for n, gl in g["lines"].items()}
    return {"angle": g["angle"][()], "fibres": {k: v[()] for k, v in g["fibres"].items()}, "lines": lines,
            "joint": text(g.attrs.get("joint", ""))}


def read_moment_arms(h5, line: str = "fibres", method: str = "fd_poly") -> dict:
    """{(muscle, sweep): (angles [rad], moment arm [m])} of a run file or cell group; ``line="fibres"``
    gives the fibres' mean moment arm."""
    ds = METHOD_DATASETS[method]
    out = {}
    for m, j in muscle_sweeps(h5):
        g = h5["muscles"][m][j]
        if line == "fibres":
            if "fibres" not in g:
                continue
            ma = np.nanmean(g["fibres"][ds][()], axis=1)
        else:
            if line not in g.get("lines", {}):
                continue
            ma = g["lines"][line][ds][()]
        out[(m, j)] = (g["angle"][()], ma)
    return out
