"""Convergence of the fibres, one factor at a time (``warpmuscle bench accuracy``).

Each *factor* (time step, settle tolerance, fibre count, slice count, surface mesh resolution,
stiffness scale) is varied alone over its values while every other setting stays at the default;
each row is compared with the **finest value of that factor only** (smallest dt, tightest settle
tolerance, most fibres, most slices, finest mesh, stiffest springs). The quantity is the fibres'
mean moment arm: every simulated fibre's length along the sweep, its tendon-excursion moment arm
``r = -dL/dq`` by finite differences smoothed with the thesis's 4th-degree polynomial
(:func:`warpmuscle.lines.moment_arm_fd`, :func:`warpmuscle.lines.smooth_poly`), averaged over the
fibres; a row's error is the RMS over the sweep's frames of its difference from the finest row [cm].
A factor is *converged* at a value when every muscle's error there is under 0.1 cm.

The moment arms are computed here from the fibre nodes themselves, so the study does not depend
on the action-line code. Every cell (one scene at one setting) is a simulation of all the scene's
chosen muscles through their sweeps; cells shared between factors (the all-defaults cell) run
once. Cells are written to ``<output>/accuracy_cells.json`` as they finish, keyed by the setting
and a digest of the computing code and the scenes (:func:`physics_digest`; each cell also records
the git revision it ran at), so an interrupted study resumes where it stopped and a rerun after the
simulator, the preprocessing or a scene changed starts afresh.

What each factor changes:

- ``dt``: the sweep's time step; the substep counts (minimum per frame, maximum, settle window)
  are scaled so that the *physical* times stay those of the default.
- ``settle``: a multiplier of every settle tolerance :class:`~warpmuscle.sim.sweep.SweepSettings`
  has (``settle_speed``, and ``settle_length`` where it exists); ``0.1`` is issue 11's
  "ten times tighter" check.
- ``n_fibres`` / ``n_slices``: the preprocessing of every muscle (a muscle whose scene default is
  not 20 slices gets the value scaled by its default / 20, at least 3).
- ``mesh``: generated scenes (``[builder] n_around x n_along``; a muscle whose own table names a
  finer surface, ``generator = { n_around, n_along }``, is scaled by the same ratio of its own:
  :func:`generated_resolution`); real meshes are decimated
  (``fast_simplification``) or subdivided at the midpoints (``trimesh``), a face-count ratio. Every
  spring keeps its N/m at another resolution (each muscle's ``surface_reference`` is set to the
  default surface's vertex count), so the factor changes the discretisation only; a finer surface
  steps with dt scaled by its edge length (:func:`mesh_dt_scale`), as its explicit bound is.
- ``stiffness``: a multiplier of every spring stiffness (``stiffness_frequency x sqrt(s)`` when the
  stiffness is mass-normalised, else ``stiffness_scale x s``). Not a discretisation: its row shows
  the sensitivity to a physical parameter, against the stiffest.
- ``contact``: bone contacts resolved every 4, 2 or 1 (default) substeps: the contact period alone
  at each muscle's step (the dt factor lowers it with dt). Nodes pressed against a bone sink between
  two resolutions by about (F/m) period^2, and the wrapping muscles' equilibria follow it (default
  scene at the ninth session's fixed dt 1e-4 s, 5 deg steps: every 2nd substep was 0.091 cm from
  every substep on the iliacus, every 4th 0.648 on the rectus femoris at the knee;
  benchmarks/README.md "Ninth session").
- ``direction``: the sweep run down (from its last angle, ``sweep.direction = "down"``) against the
  default, up. Not a discretisation: where a muscle can rest in more than one place the two differ
  (benchmarks/hysteresis.py, docs/simulator.md "One pose, two equilibria"), and no other factor can
  be converged on that muscle to better than this row. It is reported as that band, not as a
  convergence, and supports no default.
- ``model``: the ladder of fibre models (``sim.model`` = path, kinematic, surface, full; issue 16),
  each rung against ``full`` at the default settings. Its rows put every rung on the speed-accuracy
  chart (:func:`ladder_summary`: per scene the Pareto front of (cell wall time, worst muscle's
  error), per muscle the cheapest rung within 0.1 and 0.5 cm; the rungs are ordered by cost).
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import tempfile
import time

import numpy as np

__all__ = ["FACTORS", "factor_values", "cells_for", "own_resolution", "generated_resolution", "fibre_moment_arms",
           "convergence_table", "summary", "run", "ladder_summary", "full_band", "LADDER_TOLERANCES_CM",
           "figure", "format_table", "TOLERANCE_CM", "SETTLE_CHECK_CM"]

TOLERANCE_CM = 0.1  #: a factor is converged where every muscle is within this of its finest value
SETTLE_CHECK_CM = 0.05  #: issue 11 item 1: a 10x tighter settle tolerance moves no muscle more than this
LADDER_TOLERANCES_CM = (0.1, 0.5)  #: the model factor: the cheapest rung within each of these of full

#: factor -> (values coarse to fine, index of the default); "mesh" depends on the scene (MESH_VALUES)
FACTORS = {
    # the largest step (each world steps at most at 0.9 x its own stability bound: the default
    # 2e-4 is bound-limited for every muscle, 1.0-1.9e-4)
    "dt": ([2e-4, 1e-4, 5e-5, 2.5e-5], 0),
    "settle": ([3.0, 1.0, 0.3, 0.1], 1),
    "n_fibres": ([25, 50, 100, 200], 2),
    "n_slices": ([10, 20, 30, 40], 1),
    "mesh": (None, None),
    "stiffness": ([0.5, 1.0, 2.0, 4.0], 1),
    # bone contacts resolved every this many substeps (the contact period at the default dt; the
    # dt factor halves it with dt)
    "contact": ([4, 2, 1], 2),
    # the ladder of fibre models (warpmuscle.ladder.RUNGS, cheapest first): each rung against full
    "model": (["path", "kinematic", "surface", "full"], 3),
    # the sweep run from its last angle against the default, from its first: not a discretisation
    # but the spread of a muscle with more than one equilibrium, which every other row is read against
    "direction": (["down", "up"], 1),
}
#: generated scenes: (n_around, n_along); real meshes: face-count ratio to the original
MESH_VALUES = {"generated": ([(16, 32), (24, 48), (32, 64), (48, 96)], 1), "real": ([0.25, 0.5, 1.0, 4.0], 2)}

#: the scenes and muscles of the study; None = every muscle of the scene
STUDY = {"lhdl_hip": None, "lower_limb": None, "bp3d_leg": None}
QUICK_STUDY = {"lhdl_hip": ("psoas", "iliacus"), "lower_limb": ("psoas_r", "iliacus_r", "recfem_r")}


def _generated(scene) -> bool:
    return all(scene.muscle(m).generator is not None for m in scene.muscles)


def factor_values(factor: str, scene=None, quick: bool = False) -> tuple[list, int]:
    """(values coarse to fine, index of the default value) of ``factor`` (``scene`` for ``mesh``)."""
    if factor == "mesh":
        vals, d = MESH_VALUES["generated" if scene is None or _generated(scene) else "real"]
    else:
        vals, d = FACTORS[factor]
    vals = list(vals)
    if quick and factor != "model":  # the coarsest, the default and the finest value (every rung is kept)
        keep = sorted({0, d, len(vals) - 1})
        d = keep.index(d)
        vals = [vals[k] for k in keep]
    return vals, d


def _default_setting(scene) -> dict:
    vals, d = factor_values("mesh", scene)
    return {"dt": None, "settle": 1.0, "n_fibres": None, "n_slices": None, "mesh": vals[d], "stiffness": 1.0,
            "model": None, "contact": None, "direction": None}


def cells_for(scene, quick: bool = False) -> list[tuple[str, object, dict]]:
    """Every (factor, value, setting) of one scene; ``setting`` holds all six factors (None = the
    scene's / package's default)."""
    out = []
    for factor in FACTORS:
        vals, d = factor_values(factor, scene, quick)
        for k, v in enumerate(vals):
            s = _default_setting(scene)
            if k != d:
                s[factor] = v
            out.append((factor, v, s))
    return out


def physics_digest() -> str:
    """What decides a cell's numbers: the package's computing code (:func:`~warpmuscle.h5.common.
    code_version`, which leaves this benchmark harness out, so a cell is reused while only the
    harness changes) and the bundled scenes' TOML files (12 hex digits)."""
    from .. import scenes
    from ..h5.common import code_version, source_digest

    return source_digest([os.path.dirname(os.path.abspath(scenes.__file__))], code_version(), suffixes=(".toml",))


def _key(scene_name, setting, muscles, step_deg, revision) -> str:
    return json.dumps({"scene": scene_name, "setting": {k: v for k, v in setting.items()}, "muscles": muscles,
                       "step_deg": step_deg, "revision": revision}, sort_keys=True, default=str)


# ----------------------------------------------------------------------------- the quantity


def fibre_moment_arms(fibre_nodes, angles) -> np.ndarray:
    """Mean over fibres of each fibre's tendon-excursion moment arm [m], (F,).

    ``fibre_nodes`` (F, S, n_fibres, 3) [m]; each fibre's length is its polyline through its S
    nodes; ``r = -dL/dq`` by finite differences, smoothed with a 4th-degree polynomial in the
    angle (the thesis's "Poly"), then averaged over the fibres."""
    from ..lines import moment_arm_fd, smooth_poly

    nodes = np.asarray(fibre_nodes, float)
    lengths = np.linalg.norm(np.diff(nodes, axis=1), axis=-1).sum(axis=1)  # (F, n_fibres)
    return smooth_poly(moment_arm_fd(lengths, angles), angles).mean(axis=1)


def _rms_cm(a, b) -> float:
    return float(100 * np.sqrt(np.nanmean((np.asarray(a, float) - np.asarray(b, float)) ** 2)))


# ----------------------------------------------------------------------------- one cell


def mesh_dt_scale(default, value) -> float:
    """The time step's factor at surface resolution ``value`` against the scene's ``default``: the
    edge length's ratio where the surface is finer (1 where it is not). With every spring keeping
    its N/m (``surface_reference``) a vertex's mass falls as the edge length squared, so the explicit
    bound 2 / omega falls as the edge length (at 4x the faces of the default, half the dt). The dt
    factor is measured on its own (halving dt moves the fibres far less than the mesh rows show)."""
    if isinstance(default, (list, tuple)):  # generated: (n_around, n_along)
        return float(min(1.0, default[0] / value[0], default[1] / value[1]))
    return float(min(1.0, np.sqrt(float(default) / float(value))))  # real: a face-count ratio


def sweep_settings(base, setting: dict):
    """``base`` SweepSettings with the setting's dt (substep counts scaled to keep physical times),
    contact interval (the settle window kept whole intervals) and settle multiplier applied to every
    settle tolerance field it has."""
    kw = {}
    ci = getattr(base, "contact_interval", 1)
    if setting.get("contact") is not None and int(setting["contact"]) != ci:
        ci = kw["contact_interval"] = int(setting["contact"])
    step = math.lcm(2, ci)  # a window is even and whole contact intervals
    dt = setting.get("dt")
    if dt is not None and dt != base.dt:
        r = base.dt / dt
        kw["dt"] = dt
        kw["min_substeps"] = max(1, int(round(base.min_substeps * r)))
        window = max(step, int(round(base.check_interval * r / step)) * step)
        kw["check_interval"] = window
        kw["max_substeps"] = max(kw["min_substeps"], int(round(base.max_substeps * r)))
    elif "contact_interval" in kw and base.check_interval % step:
        kw["check_interval"] = max(step, int(round(base.check_interval / step)) * step)
    if setting.get("direction") is not None and setting["direction"] != base.direction:
        kw["direction"] = setting["direction"]
    f = setting.get("settle", 1.0)
    if f != 1.0:
        for name in ("settle_speed", "settle_length", "settle_residual"):
            if hasattr(base, name) and getattr(base, name) is not None:
                kw[name] = getattr(base, name) * f
    return dataclasses.replace(base, **kw)


def sim_params(base, setting: dict):
    """``base`` SimParams with every spring's stiffness multiplied by the setting's ``stiffness``,
    and the setting's fibre model rung (``model``; None keeps ``base``'s)."""
    if setting.get("model") is not None:
        base = dataclasses.replace(base, model=setting["model"])
    s = setting.get("stiffness", 1.0)
    if s == 1.0:
        return base
    if getattr(base, "stiffness_frequency", None) is not None:
        return dataclasses.replace(base, stiffness_frequency=base.stiffness_frequency * float(np.sqrt(s)))
    return dataclasses.replace(base, stiffness_scale=base.stiffness_scale * s)


class _Scenes:
    """The scene at each mesh resolution (bones shared), loaded once."""

    def __init__(self, name, step_deg, workdir):
        self.name, self.step_deg, self.workdir = name, step_deg, workdir
        self._cache = {}

    def _overrides(self, scene0=None):
        from ..scene import load_scene

        base = scene0 or load_scene(self.name)
        return {f"sweeps.{s}.step_deg": self.step_deg for s in base.sweeps} if self.step_deg else {}

    def get(self, mesh):
        from ..preprocess.mesh import UNITS
        from ..scene import load_scene

        key = json.dumps(mesh)
        if key in self._cache:
            return self._cache[key]
        over = self._overrides()
        base = _load_base(self)
        vals, d = factor_values("mesh", base)
        # the same muscles at another resolution: every spring keeps its N/m (the unit held at the
        # default surface's vertex count), so the factor changes the discretisation, not the stiffness
        # (a muscle's own ``surface_reference`` where its table names one: a muscle whose default
        # surface is finer than the scene's keeps the N/m of the scene's resolution)
        ref = {f"muscles.{m}.surface_reference":
               base.muscle(m).surface_reference or len(base.muscle_mesh(m).vertices) for m in base.muscles}
        if mesh == vals[d]:
            sc = base
        elif _generated(base):
            sc = load_scene(self.name, {**over, **ref, "builder.n_around": int(mesh[0]),
                                        "builder.n_along": int(mesh[1]), **generated_resolution(base, mesh)})
        else:
            extra = dict(ref)
            for m in base.muscles:
                path = os.path.join(self.workdir, f"{self.name}_{m}_mesh{mesh:g}.stl")
                # written in the muscle's own units, so its lengths (clear_bones, the attachment
                # rules' distances and radii) keep their meaning (with "m" they read as metres)
                _write_resampled(base.muscle_mesh(m), float(mesh), path, UNITS[base.muscle(m).units])
                extra[f"muscles.{m}.mesh"] = path
            sc = load_scene(self.name, {**over, **extra})
            # the bones are the same files: reuse the loaded ones
            if hasattr(base, "_bone_cache") and hasattr(sc, "_bone_cache"):
                sc._bone_cache.update(base._bone_cache)
        self._cache[key] = sc
        return sc


def own_resolution(base) -> dict:
    """{muscle: (n_around, n_along)} of every generated muscle of ``base`` (its own table's, else
    the builder's, which is the mesh factor's default value)."""
    vals, d = factor_values("mesh", base)
    return {m: (int(base.muscle(m).generator.get("n_around", vals[d][0])),
                int(base.muscle(m).generator.get("n_along", vals[d][1]))) for m in base.muscles}


def generated_resolution(base, mesh) -> dict:
    """Scene overrides that put every generated muscle of ``base`` at the mesh factor's value
    ``mesh`` (n_around, n_along) scaled by the muscle's own default against the builder's: a muscle
    at the builder's resolution gets ``mesh`` itself, one whose table names a finer surface (the
    default scene's sartorius, 48 x 192 of the builder's 24 x 48) the same ratio of its own, so
    every row of the factor halves or doubles each muscle's own edge lengths."""
    vals, d = factor_values("mesh", base)
    a0, l0 = vals[d]
    return {f"muscles.{m}.generator": {"n_around": max(6, int(round(a * mesh[0] / a0))),
                                       "n_along": max(8, int(round(l * mesh[1] / l0)))}
            for m, (a, l) in own_resolution(base).items()}


def _write_resampled(mesh, ratio: float, path: str, unit: float = 1.0) -> None:
    """Write ``mesh`` [m] with about ``ratio`` x its faces: decimated (ratio < 1) or midpoint-
    subdivided (ratio 4, 16, ...) as STL, in units of ``unit`` metres (1e-3: millimetres)."""
    import trimesh

    V, F = np.asarray(mesh.vertices, float), np.asarray(mesh.faces, np.int64)
    if ratio < 1:
        import fast_simplification

        V, F = fast_simplification.simplify(V.astype(np.float32), F.astype(np.int32), target_reduction=1 - ratio)
        V, F = np.asarray(V, float), np.asarray(F, np.int64)
    else:
        while ratio >= 4 - 1e-9:
            V, F = trimesh.remesh.subdivide(V, F)
            ratio /= 4
    trimesh.Trimesh(V / unit, F, process=True).export(path)


def _fibres(scene, muscles, setting, cache_dir):
    from ..setup import preprocess_setup, resolve_muscle

    out = {}
    for m in muscles:
        su = resolve_muscle(scene, m)
        p = su.params
        kw = {}
        if setting.get("n_fibres") is not None:
            kw["n_fibres"] = int(setting["n_fibres"])
        if setting.get("n_slices") is not None:
            kw["n_slices"] = max(3, int(round(setting["n_slices"] * p.n_slices / 20)))
        out[m] = preprocess_setup(su, dataclasses.replace(p, **kw) if kw else p, cache_dir=cache_dir)
    return out


def run_cell(scene, muscles, setting: dict, cache_dir: str, sweep_base=None, sim_base=None) -> dict:
    """Simulate ``muscles`` of ``scene`` through every sweep they cross at ``setting``; returns
    {"wall_s", "settings", "rows": {"muscle/sweep": {...}}} with the fibre mean moment arm [m] per frame."""
    from ..sim import SimParams
    from ..sim.sweep import SweepSettings
    from ..simulate import simulate_sweep

    t0 = time.perf_counter()
    settings = sweep_settings(sweep_base or SweepSettings(), setting)
    params = sim_params(sim_base or SimParams(), setting)
    fibres = _fibres(scene, muscles, setting, cache_dir)
    pre_s = time.perf_counter() - t0
    rows = {}
    for sw in scene.sweeps:
        crossing = {m: f for m, f in fibres.items() if scene.crosses(m, sw)}
        if not crossing:
            continue
        for fr in simulate_sweep(scene, sw, crossing, {"default": params}, settings):
            f = fibres[fr.muscle]
            row = {"angles_deg": np.rad2deg(fr.angles).tolist(), "diverged": bool(fr.status["diverged"]),
                   "n_fibres": int(f.n_fibres), "n_slices": int(f.n_slices),
                   "surface_vertices": int(fr.surface.shape[1]),
                   "steps_per_frame": float(np.mean(fr.steps)), "settled_frames": int(np.sum(fr.settled)),
                   "frames": int(len(fr.angles)),
                   "volume_change": float(np.max(np.abs(fr.volume / fr.rest_volume - 1)))}
            for name in ("residual", "clearance_fibres"):
                v = getattr(fr, name, None)
                if v is not None:
                    row[f"max_{name}" if name == "residual" else f"min_{name}"] = \
                        float(np.max(v) if name == "residual" else np.min(v))
            row["fibre_moment_arm_m"] = (None if row["diverged"]
                                         else fibre_moment_arms(fr.fibre_nodes, fr.angles).tolist())
            rows[f"{fr.muscle}/{sw}"] = row
    return {"wall_s": time.perf_counter() - t0, "preprocess_s": pre_s,
            "settings": {"dt": settings.dt, "min_substeps": settings.min_substeps,
                         "max_substeps": settings.max_substeps, "check_interval": settings.check_interval,
                         **{k: getattr(settings, k) for k in ("settle_speed", "settle_length") if hasattr(settings, k)},
                         "stiffness_frequency": params.stiffness_frequency, "stiffness_scale": params.stiffness_scale},
            "rows": rows}


# ----------------------------------------------------------------------------- the table


def convergence_table(cells: list[dict]) -> list[dict]:
    """One row per (scene, factor, value, muscle/sweep): the RMS difference [cm] of the fibre mean
    moment arm from the same factor's finest value. ``cells``: dicts with scene, factor, value,
    finest (bool), default (bool), result (from :func:`run_cell`)."""
    out = []
    groups = {}
    for c in cells:
        groups.setdefault((c["scene"], c["factor"]), []).append(c)
    for (scene, factor), cs in groups.items():
        fin = next((c for c in cs if c["finest"]), None)
        for c in cs:
            for ms, r in c["result"]["rows"].items():
                ref = fin["result"]["rows"].get(ms) if fin is not None else None
                ok = (ref is not None and r["fibre_moment_arm_m"] is not None
                      and ref["fibre_moment_arm_m"] is not None)
                out.append({"scene": scene, "factor": factor, "value": c["value"], "default": c["default"],
                            "finest": c["finest"], "muscle_sweep": ms,
                            "vs_finest_cm": _rms_cm(r["fibre_moment_arm_m"], ref["fibre_moment_arm_m"]) if ok else None,
                            "diverged": r["diverged"], "wall_s": c["result"]["wall_s"],
                            "steps_per_frame": r["steps_per_frame"], "settled_frames": r["settled_frames"],
                            "frames": r["frames"], "volume_change": r["volume_change"],
                            "n_fibres": r["n_fibres"], "n_slices": r["n_slices"],
                            "surface_vertices": r["surface_vertices"]})
    return out


def summary(rows: list[dict]) -> list[dict]:
    """Per (scene, factor): the worst muscle's error at each value, whether the default is
    converged, and the coarsest value from which every finer value is within TOLERANCE_CM."""
    out = []
    groups = {}
    for r in rows:
        groups.setdefault((r["scene"], r["factor"]), []).append(r)
    for (scene, factor), rs in groups.items():
        values = []
        for r in rs:
            if not any(v == r["value"] for v in values):
                values.append(r["value"])
        worst = {}
        for v in values:
            errs = [r["vs_finest_cm"] for r in rs if r["value"] == v]
            worst[json.dumps(v)] = (None if any(e is None for e in errs) else max(errs))
        default = next((r["value"] for r in rs if r["default"]), None)
        wd = worst.get(json.dumps(default))
        supported = None
        for k in range(len(values)):
            tail = [worst[json.dumps(v)] for v in values[k:]]
            if all(e is not None and e < TOLERANCE_CM for e in tail):
                supported = values[k]
                break
        finer = [v for v in values if default in values and values.index(v) > values.index(default)]
        out.append({"scene": scene, "factor": factor, "values": values, "worst_cm": worst, "default": default,
                    "default_worst_cm": wd, "default_converged": wd is not None and wd < TOLERANCE_CM,
                    "coarsest_converged": supported,
                    "finest": values[-1], "converged_anywhere": supported is not None and supported != values[-1],
                    "finer_than_default": finer})
    return out


def settle_check(rows: list[dict]) -> dict:
    """Issue 11 item 1: the default settle tolerance against ten times tighter, per muscle [cm]."""
    per = {f"{r['scene']}:{r['muscle_sweep']}": r["vs_finest_cm"] for r in rows
           if r["factor"] == "settle" and r["default"]}
    has_tight = any(r["factor"] == "settle" and r["finest"] and r["value"] == 0.1 for r in rows)
    vals = [v for v in per.values() if v is not None]
    # the check means something only if the tolerance changed how long frames ran
    steps = {}
    for r in rows:
        if r["factor"] == "settle":
            steps.setdefault(r["value"], []).append(r["steps_per_frame"])
    spans = {v: float(np.mean(s)) for v, s in steps.items()}
    vacuous = len(spans) > 1 and np.ptp(list(spans.values())) == 0
    return {"tighter_by": 10 if has_tight else None, "per_muscle_cm": per, "max_cm": max(vals) if vals else None,
            "limit_cm": SETTLE_CHECK_CM, "steps_per_frame_by_value": spans, "vacuous": bool(vacuous),
            "passed": bool(vals) and has_tight and not vacuous and max(vals) <= SETTLE_CHECK_CM}


def ladder_summary(rows: list[dict]) -> dict:
    """The ``model`` factor's rows as the speed-accuracy chart of the ladder, per scene: each rung's
    cell wall time [s] and worst muscle's error against full [cm], the Pareto front (no rung both
    cheaper and closer), and per muscle-sweep the cheapest rung within each of
    :data:`LADDER_TOLERANCES_CM` (rungs ordered by cost, path first)."""
    from .ladder import pareto

    out = {}
    for scene in sorted({r["scene"] for r in rows if r["factor"] == "model"}):
        rs = [r for r in rows if r["factor"] == "model" and r["scene"] == scene]
        rungs = [v for v in FACTORS["model"][0] if any(r["value"] == v for r in rs)]
        points = {}
        for v in rungs:
            errs = [r["vs_finest_cm"] for r in rs if r["value"] == v]
            if errs and all(e is not None for e in errs):
                points[v] = (float(next(r["wall_s"] for r in rs if r["value"] == v)), float(max(errs)))
        per = {}
        for ms in sorted({r["muscle_sweep"] for r in rs}):
            err = {r["value"]: r["vs_finest_cm"] for r in rs if r["muscle_sweep"] == ms}
            per[ms] = {"errors_cm": err} | {
                f"cheapest_within_{t:g}_cm": next((v for v in rungs if err.get(v) is not None and err[v] <= t), None)
                for t in LADDER_TOLERANCES_CM}
            band = full_band(rows, scene, ms)
            if band:
                b = max(band.values())
                per[ms] |= {"full_band_cm": band, "cheapest_within_full_band": next(
                    (v for v in rungs if err.get(v) is not None and err[v] <= b), None)}
        out[scene] = {"rungs": rungs, "points": points, "pareto": pareto(points), "muscles": per}
    return out


def full_band(rows: list[dict], scene: str, muscle_sweep: str) -> dict:
    """How far ``full`` at the defaults is from itself [cm], where the run measured it: the same
    sweep run down (``direction`` factor: a muscle with more than one equilibrium) and the settle
    tolerance 10x tighter (``settle`` factor, the default against the finest). A rung closer to
    full than that is as close as full's own answer is defined; {} if neither factor ran."""
    out = {}
    for factor, key, pick in (("direction", "direction", lambda r: r["value"] == "down"),
                              ("settle", "settle_10x", lambda r: r["default"])):
        v = [r["vs_finest_cm"] for r in rows if r["factor"] == factor and r["scene"] == scene
             and r["muscle_sweep"] == muscle_sweep and pick(r) and r["vs_finest_cm"] is not None]
        if v:
            out[key] = float(v[0])
    return out


def _fmt_value(factor, v):
    if factor == "mesh":
        return f"{v[0]}x{v[1]}" if isinstance(v, (list, tuple)) else f"x{v:g} faces"
    if factor == "dt":
        return f"{v:.3g} s"
    if factor in ("settle", "stiffness"):
        return f"x{v:g}"
    if factor == "contact":
        return f"every {v}"
    return str(v)


def format_table(res: dict) -> str:
    """The convergence table as text: per scene and factor, each value's error per muscle and the worst."""
    lines = []
    for scene in res["scenes"]:
        rows = [r for r in res["rows"] if r["scene"] == scene]
        ms = sorted({r["muscle_sweep"] for r in rows})
        lines.append(f"{scene} (fibre mean moment arm, RMS over the sweep vs the factor's finest value, cm; "
                     f"step {res['step_deg'][scene]} deg)")
        head = f"  {'factor':10s} {'value':>12s} {'wall s':>7s} {'steps':>6s}  " + " ".join(f"{m[:14]:>14s}" for m in ms) + "   worst"
        lines.append(head)
        for s in [s for s in res["summary"] if s["scene"] == scene]:
            for v in s["values"]:
                rv = [r for r in rows if r["factor"] == s["factor"] and r["value"] == v]
                if not rv:
                    continue
                by = {r["muscle_sweep"]: r for r in rv}
                errs = " ".join(f"{by[m]['vs_finest_cm']:14.3f}" if m in by and by[m]["vs_finest_cm"] is not None
                                else f"{'DIVERGED' if m in by and by[m]['diverged'] else '-':>14s}" for m in ms)
                w = s["worst_cm"][json.dumps(v)]
                tag = (" default" if v == s["default"] else "") + (" finest" if v == s["finest"] else "")
                lines.append(f"  {s['factor']:10s} {_fmt_value(s['factor'], v):>12s} {rv[0]['wall_s']:7.1f} "
                             f"{np.mean([r['steps_per_frame'] for r in rv]):6.0f}  {errs}   "
                             + ("-" if w is None else f"{w:.3f}") + tag)
            own = res.get("own_resolution", {}).get(scene)
            if s["factor"] == "mesh" and own:
                lines.append("  (mesh values are the builder's; by default " + ", ".join(
                    f"{m} runs {a}x{n}" for m, (a, n) in sorted(own.items()))
                    + ", and each row scales them by the same ratio)")
        lines.append("")
    for scene, lad in res.get("ladder", {}).items():
        lines.append(f"{scene}: the ladder of fibre models against full (cell wall s, worst muscle cm): "
                     + ", ".join(f"{v} {c:.1f} s / {e:.3f} cm" for v, (c, e) in lad["points"].items())
                     + f"; Pareto front: {', '.join(lad['pareto'])}")
        for ms, p in lad["muscles"].items():
            band = ""
            if p.get("full_band_cm"):
                band = ("; full's own band " + ", ".join(f"{k.replace('_', ' ')} {v:.3f}" for k, v in
                                                          p["full_band_cm"].items())
                        + f" cm, within it: {p['cheapest_within_full_band'] or '-'}")
            lines.append(f"  {ms:28s} cheapest rung " + ", ".join(
                f"within {t:g} cm: {p[f'cheapest_within_{t:g}_cm'] or '-'}" for t in LADDER_TOLERANCES_CM) + band)
        lines.append("")
    lines.append(f"converged within {TOLERANCE_CM} cm of the finest value (every muscle):")
    for s in res["summary"]:
        if s["factor"] == "direction":
            wd = "-" if s["worst_cm"].get(json.dumps("down")) is None else f"{s['worst_cm'][json.dumps('down')]:.3f}"
            lines.append(f"  {s['scene']:10s} {'direction':10s} run down moves the worst muscle by {wd} cm: the "
                         "band no other factor converges below (not a convergence)")
            continue
        c = s["coarsest_converged"]
        wd = "-" if s["default_worst_cm"] is None else f"{s['default_worst_cm']:.3f}"
        verdict = "default converged" if s["default_converged"] else f"default NOT converged ({wd} cm)"
        sup = (f"supports {_fmt_value(s['factor'], c)}" if c is not None and c != s["finest"] else
               "no coarser value is converged (only the finest itself)")
        if s.get("vacuous"):
            verdict, sup = "zero errors only because no tolerance ever ended a frame", "NOT SHOWN"
        lines.append(f"  {s['scene']:10s} {s['factor']:10s} {verdict}; {sup}")
    sc = res["settle_check"]
    if sc["max_cm"] is not None:
        verdict = ("NOT SHOWN: every settle tolerance ran the same substeps per frame "
                   f"({', '.join(f'x{v:g}: {n:.0f}' for v, n in sc['steps_per_frame_by_value'].items())}), "
                   "so the settle test never decided when a frame ended" if sc["vacuous"] else
                   ("PASSED" if sc["passed"] else "FAILED"))
        lines.append(f"settle tolerance 10x tighter moves the fibre mean moment arm by at most {sc['max_cm']:.3f} cm "
                     f"(limit {SETTLE_CHECK_CM} cm): {verdict}")
    for u in res.get("unavailable", []):
        lines.append(f"SKIPPED scene {u}")
    if res.get("not_run"):
        lines.append(f"NOT RUN (time budget; rerun the same command to go on): {', '.join(res['not_run'])}")
    lines.append("defaults these numbers support (coarsest value within the tolerance; '-' = none of the values "
                 "tried but the finest itself): " + ", ".join(
                     f"{k}={'-' if v is None else _fmt_value(k.split(':')[1], v)}"
                     for k, v in res["supported_defaults"].items()))
    return "\n".join(lines)


# ----------------------------------------------------------------------------- the run


def run(quick: bool = False, scenes: dict | None = None, step_deg: dict | float | None = None,
        output: str = "bench", cache_dir: str = ".warpmuscle_cache", sweep_base=None, sim_base=None,
        factors=None, max_minutes: float | None = None, log=print) -> dict:
    """The convergence study. ``scenes`` {name: muscles or None}; ``step_deg`` the sweep step per
    scene (default: 20 with ``quick``, else the scene's own); ``sweep_base`` / ``sim_base`` the
    SweepSettings / SimParams every factor varies around (default: the package's). Cells are
    saved to ``<output>/accuracy_cells.json`` as they finish and reused on a rerun while the
    physics sources are unchanged."""
    from ..h5.common import git_revision

    scenes = dict(scenes or (QUICK_STUDY if quick else STUDY))
    if not isinstance(step_deg, dict):
        step_deg = {s: (step_deg if step_deg is not None else (20.0 if quick else None)) for s in scenes}
    rev = git_revision()
    digest = physics_digest()
    os.makedirs(output, exist_ok=True)
    store_path = os.path.join(output, "accuracy_cells.json")
    store = {}
    if os.path.exists(store_path):
        try:
            with open(store_path) as fh:
                store = json.load(fh)
        except (OSError, ValueError):
            store = {}
    workdir = tempfile.mkdtemp(prefix="wm_accuracy_")
    from ..scene import SceneUnavailable

    cells, skipped, unavailable, own_res = [], [], [], {}
    t_run = time.perf_counter()
    for name, muscles in scenes.items():
        S = _Scenes(name, step_deg[name], workdir)
        try:
            base = _load_base(S)
        except SceneUnavailable as exc:  # e.g. lhdl_hip without ../shared/data
            unavailable.append(f"{name}: {exc}")
            log(f"  {name} skipped: {exc}")
            continue
        muscles = list(muscles or base.muscles)
        if _generated(base):  # muscles whose own surface is not the builder's (the mesh rows scale them)
            vals, d = factor_values("mesh", base)
            own_res[name] = {m: list(r) for m, r in own_resolution(base).items()
                             if m in muscles and r != tuple(vals[d])}
        step_deg[name] = step_deg[name] or {s: float(np.rad2deg(np.ptp(w.angles) / max(1, len(w.angles) - 1)))
                                            for s, w in base.sweeps.items()}
        plan = list(enumerate(c for c in cells_for(base, quick) if factors is None or c[0] in factors))
        # run the all-defaults cell first: it loads the scene's bones and fills the caches, so no
        # other cell's wall time carries that one-time cost (the ladder's cheap rungs would look
        # dear); the cells are listed in the plan's order (coarse to fine) all the same
        default = _default_setting(base)
        plan.sort(key=lambda kc: kc[1][2] != default)
        vals_of = {f: factor_values(f, base, quick) for f in FACTORS}
        first = len(cells)
        for order, (factor, value, setting) in plan:
            key = _key(name, setting, muscles, step_deg[name], digest)
            vals, d = vals_of[factor]
            if key in store:
                res = store[key]
                how = "reused"
            elif max_minutes is not None and time.perf_counter() - t_run > 60 * max_minutes:
                skipped.append(f"{name}:{factor}={_fmt_value(factor, value)}")
                continue
            else:
                sc = S.get(setting["mesh"])
                run_setting = setting
                scale = mesh_dt_scale(default["mesh"], setting["mesh"])
                if setting["dt"] is None and scale < 1.0:  # a finer surface steps with a proportionally smaller dt
                    from ..sim.sweep import SweepSettings

                    run_setting = {**setting, "dt": (sweep_base or SweepSettings()).dt * scale}
                res = run_cell(sc, muscles, run_setting, cache_dir, sweep_base, sim_base)
                res["revision"] = rev
                res["physics_digest"] = digest
                store[key] = res
                _atomic_json(store, store_path)
                how = f"{res['wall_s']:.0f} s"
            cells.append({"scene": name, "factor": factor, "value": value, "finest": value == vals[-1],
                          "default": value == vals[d], "result": res, "order": order})
            log(f"  {name} {factor}={_fmt_value(factor, value)}: {how} "
                f"(total {time.perf_counter() - t_run:.0f} s)")
        cells[first:] = sorted(cells[first:], key=lambda c: c.pop("order"))
    rows = convergence_table(cells)
    summ = summary(rows)
    sc = settle_check(rows)
    supported = {}
    for f in [f for f in FACTORS if f != "direction"]:  # the direction is a band, not a setting to choose
        for s in [s for s in summ if s["factor"] == f]:
            if f == "settle" and sc["vacuous"]:
                s["vacuous"] = True  # zero errors because no tolerance ever ended a frame
            ok = s["converged_anywhere"] and not s.get("vacuous")
            supported[f"{s['scene']}:{f}"] = s["coarsest_converged"] if ok else None
    for name in [n for n in scenes if any(u.startswith(n + ":") for u in unavailable)]:
        scenes.pop(name)
    return {"quick": quick, "scenes": list(scenes), "unavailable": unavailable, "muscles": {n: list(m or []) for n, m in scenes.items()},
            "step_deg": step_deg, "revision": rev, "physics_digest": digest,
            "cell_revisions": sorted({c["result"].get("revision", "?") for c in cells}), "tolerance_cm": TOLERANCE_CM, "rows": rows, "summary": summ,
            "settle_check": sc, "supported_defaults": supported, "ladder": ladder_summary(rows),
            "cells": [{k: c[k] for k in ("scene", "factor", "value", "finest", "default")} | {
                "settings": c["result"]["settings"], "wall_s": c["result"]["wall_s"]} for c in cells],
            "cells_file": store_path, "not_run": skipped, "complete": not skipped,
            "own_resolution": {n: r for n, r in own_res.items() if r}}


def _load_base(S: _Scenes):
    from ..scene import load_scene

    if "base" not in S._cache:
        S._cache["base"] = load_scene(S.name, S._overrides())
    return S._cache["base"]


def _atomic_json(obj, path):
    from . import save_json

    tmp = path + ".tmp"
    save_json(obj, tmp)
    os.replace(tmp, path)


def figure(res: dict):
    """One panel per factor the run measured: the worst muscle's error against the factor's value
    (coarse to fine, the finest itself left out: zero by definition), one curve per scene, with the
    0.1 cm line; the model factor as the ladder's speed-accuracy chart."""
    from ..plots import _figure

    ran = [f for f in FACTORS if any(s["factor"] == f for s in res["summary"]) or (f == "model" and res.get("ladder"))]
    ran = ran or list(FACTORS)  # nothing ran: the empty panels say which factors there are
    cols = min(4, len(ran))
    rows = -(-len(ran) // cols)
    fig = _figure(figsize=(4 * cols, 3.5 * rows), layout="constrained")
    axes = np.atleast_1d(fig.subplots(rows, cols)).ravel()
    for ax in axes[len(ran):]:
        ax.set_visible(False)
    for ax, f in zip(axes, ran):
        if f == "model":
            _ladder_panel(ax, res.get("ladder", {}))
            continue
        labels = {}
        for s in [s for s in res["summary"] if s["factor"] == f]:
            vals = s["values"][:-1]
            ys = [s["worst_cm"][json.dumps(v)] for v in vals]
            ax.plot(range(len(vals)), [np.nan if y is None or y <= 0 else y for y in ys], "o-",
                    label=f"{s['scene']} (finest {_fmt_value(f, s['finest'])})")
            if ys and all(y == 0 for y in ys):
                ax.text(0.5, 0.6 - 0.1 * len(ax.texts), f"{s['scene']}: every value exactly 0",
                        transform=ax.transAxes, ha="center", fontsize=8)
            for k, v in enumerate(vals):
                labels.setdefault(k, [])
                if _fmt_value(f, v) not in labels[k]:
                    labels[k].append(_fmt_value(f, v))
        ax.set_xticks(list(labels), [" / ".join(v) for v in labels.values()], fontsize=7)
        ax.axhline(TOLERANCE_CM, color="r", lw=0.8, ls=":", label=f"{TOLERANCE_CM} cm")
        ax.set_yscale("log")
        ax.set_title(f, fontsize=10)
        ax.set_ylabel("worst muscle vs finest (cm, RMS)", fontsize=8)
        ax.legend(fontsize=7)
    fig.suptitle("Convergence one factor at a time: the fibres' mean moment arm against the factor's finest value",
                 fontsize=11)
    return fig


def _ladder_panel(ax, ladder: dict) -> None:
    """The model factor as a speed-accuracy chart: each rung at (cell wall time, worst muscle's error
    against full), one curve per scene, the Pareto front drawn bold; dashed, the largest of full's
    own bands over the scene's muscles (:func:`full_band`) where the run measured them."""
    for scene, lad in ladder.items():
        pts = lad["points"]
        xs = [pts[v][0] for v in pts]
        ys = [max(pts[v][1], 1e-4) for v in pts]  # full itself is 0 against full: drawn at the floor
        (h,) = ax.plot(xs, ys, "o:", label=scene)
        front = lad["pareto"]
        ax.plot([pts[v][0] for v in front], [max(pts[v][1], 1e-4) for v in front], "-", color=h.get_color(), lw=2)
        bands = [max(p["full_band_cm"].values()) for p in lad["muscles"].values() if p.get("full_band_cm")]
        if bands:  # full against itself (run down, settle 10x): the worst muscle's
            ax.axhline(max(bands), color=h.get_color(), lw=0.8, ls="--", label=f"{scene}: full's own band, worst")
        for v, x, y in zip(pts, xs, ys):
            ax.annotate(v, (x, y), fontsize=7, xytext=(3, 3), textcoords="offset points")
    ax.axhline(TOLERANCE_CM, color="r", lw=0.8, ls=":", label=f"{TOLERANCE_CM} cm")
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("cell wall time (s)", fontsize=8)
    ax.set_ylabel("worst muscle vs full (cm, RMS)", fontsize=8)
    ax.set_title("model (ladder; bold: Pareto front)", fontsize=10)
    if ladder:
        ax.legend(fontsize=7)
