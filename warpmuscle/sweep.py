"""Parameter sweeps: a grid (and lists) of runs over any scene, preprocessing, solver or study
parameter, packed into as few simulations as possible, spread over worker processes or a Dask
cluster, written cell by cell into one HDF5 file that a rerun resumes (docs/sweeps.md).

Parameters are named by dotted keys in four namespaces:

``study.<field>``
    :class:`~warpmuscle.study.StudyConfig` fields (``thresholds_deg``, ``muscles``, ``sweeps``,
    ``fd_step``, ``poly_degree``, ``cache_dir``, ``device``, ``seed``) and ``study.scene`` (the scene
    name or TOML path, default ``lower_limb``).
``sim.<field>``
    :class:`~warpmuscle.sim.SimParams` fields (stiffnesses, damping, ...).
``sweep.<field>``
    :class:`~warpmuscle.sim.sweep.SweepSettings` fields (``integrator``, ``dt``, substeps, ...).
``scene.<dotted key>``
    overrides of the scene TOML (``scene.muscles.gem_r.n_fibres``, ``scene.builder.n_around``,
    ``scene.sweeps.hip_flexion.step_deg``, ``scene.defaults.n_slices``), validated by the scene loader.

Packing: cells that differ only in ``sim.*`` run as worlds of one batched simulation (up to
``options.max_batch`` variants; ``options.pack = false`` gives every SimParams its own
simulation); cells that differ only in ``study.thresholds_deg`` share the simulation and the line
analysis (one run computes all thresholds). Everything else is a separate job.
"""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import io
import itertools
import json
import math
import os
import socket
import sys
import time
import tomllib
import traceback
import uuid
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from . import progress as P
from .errors import WarpMuscleError, suggest

__all__ = ["SweepSpec", "Cell", "SweepResult", "SweepError", "SweepLocked", "OutputLock", "param_keys",
           "parse_value", "parse_assignments", "load_config_file", "load_spec", "build_cell", "sweep",
           "run_resumable", "is_sweep_file", "read_cells", "cell_moment_arms", "plot_speed_accuracy",
           "write_sweep_report", "code_version", "SPEC_TABLES", "OPTION_DEFAULTS"]

FORMAT = "warpmuscle-sweep"
NAMESPACES = ("study", "sim", "sweep", "scene")
SPEC_TABLES = NAMESPACES + ("grid", "cells", "options")
OPTION_DEFAULTS = {"pack": True, "max_batch": 8, "summary_line": "fibre_centroid", "summary_method": "fd_poly",
                   "name": ""}
DONE = ("ok", "diverged")  #: statuses a rerun keeps
_METHOD_DATASETS = {"fd": "moment_arm", "fd_poly": "moment_arm_smoothed", "fixed_topology": "moment_arm_fixed_topology",
                    "virtual_work": "moment_arm_virtual_work"}
_TEST_EXIT_ENV = "WARPMUSCLE_SWEEP_TEST_EXIT"  #: test hook: "key=value" -> a worker process matching it exits


class SweepError(WarpMuscleError):
    """A sweep specification, parameter or output file is invalid."""


class SweepLocked(SweepError):
    """Another process is writing the same output file."""


# ============================================================================ parameters

def _field_table():
    """{dotted key: (default, annotation)} of every study/sim/sweep parameter."""
    from .sim import SimParams
    from .sim.sweep import SweepSettings
    from .study import StudyConfig

    out = {}
    for ns, cls in (("sim", SimParams), ("sweep", SweepSettings), ("study", StudyConfig)):
        for f in dataclasses.fields(cls):
            if ns == "study" and f.name in ("sim", "sweep"):
                continue
            default = f.default if f.default is not dataclasses.MISSING else f.default_factory()
            out[f"{ns}.{f.name}"] = (default, str(f.type))
    out["study.scene"] = ("lower_limb", "str")
    return out


def param_keys() -> list[str]:
    """Every study, sim and sweep parameter name (scene keys are open: ``scene.<scene TOML key>``)."""
    return sorted(_field_table())


def _pos(v):
    return v > 0


def _nonneg(v):
    return v >= 0


_CHECKS = {
    "sim.density": (_pos, "must be positive"),
    "sim.stiffness_frequency": (_pos, "must be positive (or none)"),
    "sim.stiffness_scale": (_pos, "must be positive"),
    "sim.surface_stiffness": (_nonneg, "must be >= 0"),
    "sim.bending_stiffness": (_nonneg, "must be >= 0"),
    "sim.anchor_stiffness": (_nonneg, "must be >= 0"),
    "sim.volume_stiffness": (_nonneg, "must be >= 0"),
    "sim.global_damping": (_nonneg, "must be >= 0"),
    "sim.contact_margin": (_nonneg, "must be >= 0"),
    "sim.contact_band": (_nonneg, "must be >= 0"),
    "sim.fibre_pretension": (lambda v: 0 <= v < 1, "must be in [0, 1)"),
    "sim.dt_scale": (_pos, "must be positive"),
    "sim.max_speed": (_pos, "must be positive"),
    "sim.gravity": (lambda v: len(v) == 3, "must be 3 numbers"),
    "sweep.integrator": (lambda v: v in ("semi_implicit", "xpbd"), "must be 'semi_implicit' or 'xpbd'"),
    "sweep.dt": (_pos, "must be positive"),
    "sweep.min_substeps": (lambda v: v >= 1, "must be >= 1"),
    "sweep.max_substeps": (lambda v: v >= 1, "must be >= 1"),
    "sweep.settle_speed": (_pos, "must be positive"),
    "sweep.ramp_fraction": (lambda v: 0 < v <= 1, "must be in (0, 1]"),
    "sweep.contact_interval": (lambda v: v >= 1, "must be >= 1"),
    "sweep.check_interval": (lambda v: v >= 1, "must be >= 1"),
    "sweep.xpbd_iterations": (lambda v: v >= 1, "must be >= 1"),
    "sweep.approach_step_deg": (_pos, "must be positive"),
    "study.thresholds_deg": (lambda v: len(v) > 0 and all(t > 0 for t in v), "must be positive angles [deg]"),
    "study.muscles": (lambda v: len(v) > 0, "must name at least one muscle"),
    "study.sweeps": (lambda v: len(v) > 0, "must name at least one sweep"),
    "study.fd_step": (_pos, "must be positive"),
    "study.poly_degree": (_nonneg, "must be >= 0"),
    "study.device": (lambda v: v == "cpu" or v.startswith("cuda"), "must be 'cpu' or 'cuda[:N]'"),
    "study.scene": (lambda v: bool(v), "must name a scene"),
}


def parse_value(text: str):
    """A ``--set`` value: a TOML literal (``5e-5``, ``[3, 10]``, ``true``, ``"x"``), else the bare string."""
    text = text.strip()
    try:
        return tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        return text


def parse_assignments(items, where: str = "--set") -> dict:
    """``["key=value", ...]`` (or (key, value) pairs) -> {key: parsed value}; keys are checked."""
    out = {}
    for item in items or ():
        if isinstance(item, (tuple, list)):
            key, value = item
            value = parse_value(value) if isinstance(value, str) else value
        else:
            key, sep, value = str(item).partition("=")
            if not sep or not key.strip():
                raise SweepError(f"{where}: expected KEY=VALUE, got {item!r}")
            value = parse_value(value)
        key = key.strip()
        flat = _flatten(value, key) if isinstance(value, dict) else {key: value}  # key={a=1} is key.a=1
        for k, v in flat.items():
            out[k] = normalize_param(k, v, where)
    return out


def _bad(where, key, value, msg):
    return SweepError(f"{where}: {key} = {value!r}: {msg}")


def normalize_param(key: str, value, where: str):
    """Check a parameter name (nearest suggestion when unknown) and coerce its value to the field's
    type, checking its range. Scene keys keep their TOML value (the scene loader validates them)."""
    ns, _, rest = key.partition(".")
    if ns == "scene":
        if not rest:
            raise SweepError(f"{where}: '{key}' needs a scene TOML key after 'scene.' (e.g. "
                             "scene.muscles.gem_r.n_fibres)")
        return value
    table = _field_table()
    if key not in table:
        known = list(table) + ["scene.muscles.<muscle>.n_fibres", "scene.builder.n_around"]
        hint = suggest(key, known) or suggest(rest or ns, [k.split(".", 1)[1] for k in table])
        if ns not in NAMESPACES:
            hint = hint or f" (parameter names start with {', '.join(n + '.' for n in NAMESPACES)})"
        raise SweepError(f"{where}: unknown parameter '{key}'{hint}")
    default, ann = table[key]
    optional = "None" in ann
    v = _coerce(key, value, default, ann, optional, where)
    if v is not None and key in _CHECKS:
        ok, msg = _CHECKS[key]
        try:
            good = ok(v)
        except TypeError:
            good = False
        if not good:
            raise _bad(where, key, value, msg)
    return v


def _coerce(key, value, default, ann, optional, where):
    if value is None or (isinstance(value, str) and value.lower() in ("none", "null") and optional):
        if optional:
            return None
        raise _bad(where, key, value, "must not be none")
    kind = ("bool" if isinstance(default, bool) else "int" if isinstance(default, int)
            else "float" if isinstance(default, float) or ann.startswith("float") else "str" if isinstance(default, str)
            else "tuple" if isinstance(default, tuple) or "tuple" in ann else "any")
    if kind == "bool":
        if isinstance(value, bool):
            return value
        if isinstance(value, str) and value.lower() in ("true", "false", "yes", "no", "on", "off", "1", "0"):
            return value.lower() in ("true", "yes", "on", "1")
        raise _bad(where, key, value, "must be true or false")
    if kind == "int":
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not float(value).is_integer():
            raise _bad(where, key, value, "must be an integer")
        return int(value)
    if kind == "float":
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise _bad(where, key, value, "must be a number")
        if not math.isfinite(value):
            raise _bad(where, key, value, "must be finite")
        return float(value)
    if kind == "str":
        if not isinstance(value, str):
            raise _bad(where, key, value, "must be a string")
        return value
    if kind == "tuple":
        names = key in ("study.muscles", "study.sweeps")
        if isinstance(value, str):
            value = [s.strip() for s in value.split(",") if s.strip()] if names else value
        if isinstance(value, (int, float)) and not isinstance(value, bool) and not names:
            value = [value]
        if not isinstance(value, (list, tuple)):
            raise _bad(where, key, value, "must be a list")
        if names:
            if not all(isinstance(s, str) for s in value):
                raise _bad(where, key, value, "must be a list of names")
            return tuple(value)
        if not all(isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x) for x in value):
            raise _bad(where, key, value, "must be a list of numbers")
        return tuple(float(x) for x in value)
    return value


def _flatten(d: dict, prefix: str = "") -> dict:
    out = {}
    for k, v in d.items():
        key = f"{prefix}.{k}" if prefix else str(k)
        if isinstance(v, dict):
            out.update(_flatten(v, key))
        else:
            out[key] = v
    return out


def _read_toml(path, what: str) -> tuple[dict, str]:
    p = Path(os.fspath(path))
    if not p.is_file():
        raise SweepError(f"{p}: {what} not found")
    text = p.read_text()
    try:
        return tomllib.loads(text), text
    except tomllib.TOMLDecodeError as exc:
        raise SweepError(f"{p}: not valid TOML: {exc}") from None


def load_config_file(path) -> dict:
    """A ``--config`` file: tables ``[study]``, ``[sim]``, ``[sweep]``, ``[scene...]`` (the same keys as
    ``--set``) -> {dotted key: value}. A ``[grid]`` or ``[[cells]]`` belongs to ``warpmuscle sweep``."""
    data, _ = _read_toml(path, "config file")
    for k in data:
        if k in ("grid", "cells"):
            raise SweepError(f"{path}: [{k}] describes a sweep; run it with `warpmuscle sweep {path}`")
        if k not in NAMESPACES:
            raise SweepError(f"{path}: unknown table '{k}'{suggest(k, NAMESPACES)}; tables: {', '.join(NAMESPACES)}")
    return {k: normalize_param(k, v, f"{path} [{k.split('.')[0]}]") for k, v in _flatten(data).items()}


# ============================================================================ cells

@dataclass(frozen=True)
class Cell:
    """One point of a sweep: a full run configuration."""

    index: int
    id: str  #: 12 hex digits of the SHA-256 of :attr:`identity`
    params: dict  #: every explicit parameter (base + varied), dotted keys
    varied: dict  #: the parameters from [grid] / [[cells]]
    scene: str
    scene_overrides: dict  #: dotted scene TOML keys (without the ``scene.`` prefix)
    config: object  #: StudyConfig

    @property
    def identity(self) -> dict:
        return _identity(self.scene, self.scene_overrides, self.config)

    def batch_key(self) -> str:
        """Cells with the same key can share one simulation (they differ in sim.* / thresholds only)."""
        ident = self.identity
        ident["config"].pop("sim")
        ident["config"].pop("thresholds_deg")
        return _digest(ident)


def _identity(scene, overrides, config) -> dict:
    cfg = dataclasses.asdict(config)
    cfg.pop("cache_dir", None)  # where the cache is changes nothing
    return {"scene": scene, "scene_overrides": dict(sorted(overrides.items())), "config": cfg}


def _digest(obj) -> str:
    return hashlib.sha256(json.dumps(obj, sort_keys=True, default=str).encode()).hexdigest()[:12]


def build_cell(params: dict, where: str = "parameters", index: int = 0, varied=None, base_dir=None) -> Cell:
    """A :class:`Cell` from normalized dotted parameters."""
    from .sim import SimParams
    from .sim.sweep import SweepSettings
    from .study import StudyConfig

    sim, swp, study, over = {}, {}, {}, {}
    scene = "lower_limb"
    for k, v in params.items():
        ns, _, name = k.partition(".")
        if ns == "scene":
            over[name] = v
        elif k == "study.scene":
            scene = v
        elif ns == "sim":
            sim[name] = v
        elif ns == "sweep":
            swp[name] = v
        else:
            study[name] = v
    if base_dir is not None and (scene.endswith(".toml") or os.sep in scene):
        cand = Path(base_dir) / scene
        if not Path(scene).is_absolute() and cand.is_file():
            scene = str(cand.resolve())
    try:
        settings = SweepSettings(**{**dataclasses.asdict(SweepSettings()), **swp})
    except (WarpMuscleError, TypeError) as exc:
        shown = {f"sweep.{k}": v for k, v in swp.items()}
        raise SweepError(f"{where}: {shown}: {exc}") from None
    cfg = StudyConfig(**study, sim=SimParams().replace(**sim), sweep=settings)
    cfg = dataclasses.replace(cfg, thresholds_deg=tuple(float(t) for t in cfg.thresholds_deg))
    ident = _identity(scene, over, cfg)
    return Cell(index=index, id=_digest(ident), params=dict(params), varied=dict(varied or {}), scene=scene,
                scene_overrides=over, config=cfg)


@dataclass
class SweepSpec:
    """A parsed sweep file (or dict): the base parameters, the grid, the listed cells, the options."""

    cells: list
    base: dict
    grid: dict
    cases: list
    options: dict
    source: str  #: the file, or "<dict>"
    text: str  #: the file's text (stored in the output)
    base_dir: str | None = None


def load_spec(spec, overrides=None) -> SweepSpec:
    """Parse a sweep TOML file (path) or a dict of the same tables; ``overrides`` (dotted keys, e.g.
    from ``--set``) change the base. Every key and value is checked, every scene variant loaded once."""
    if isinstance(spec, SweepSpec):
        return spec
    if isinstance(spec, dict):
        data, text, src, base_dir = spec, json.dumps(spec, sort_keys=True, default=str), "<dict>", None
    else:
        data, text = _read_toml(spec, "sweep file")
        src, base_dir = str(spec), str(Path(os.fspath(spec)).resolve().parent)
    for k in data:
        if k not in SPEC_TABLES:
            raise SweepError(f"{src}: unknown table '{k}'{suggest(k, SPEC_TABLES)}; tables: {', '.join(SPEC_TABLES)}")
    base = {}
    for ns in NAMESPACES:
        if ns in data:
            if not isinstance(data[ns], dict):
                raise SweepError(f"{src}: '{ns}' must be a table")
            for k, v in _flatten(data[ns], ns).items():
                base[k] = normalize_param(k, v, f"{src} [{ns}]")
    if overrides:
        for k, v in overrides.items():
            base[k] = normalize_param(k, v, "--set")
    grid = {}
    for k, vals in _flatten(data.get("grid", {})).items():
        where = f"{src} [grid]"
        if not isinstance(vals, list) or not vals:
            raise SweepError(f"{where}: {k} = {vals!r}: a grid entry must be a non-empty list of values")
        grid[k] = [normalize_param(k, v, where) for v in vals]
    cases = []
    raw_cases = data.get("cells", [])
    if not isinstance(raw_cases, list) or not all(isinstance(c, dict) for c in raw_cases):
        raise SweepError(f"{src}: 'cells' must be an array of tables ([[cells]])")
    for n, c in enumerate(raw_cases):
        cases.append({k: normalize_param(k, v, f"{src} [[cells]] #{n + 1}") for k, v in _flatten(c).items()})
    for k in overrides or {}:
        if k in grid or any(k in c for c in cases):
            raise SweepError(f"--set {k}: {src} varies it in [grid] or [[cells]], which would win over --set; "
                             "change the sweep file instead")
    options = dict(OPTION_DEFAULTS)
    for k, v in data.get("options", {}).items():
        if k not in OPTION_DEFAULTS:
            raise SweepError(f"{src} [options]: unknown option '{k}'{suggest(k, OPTION_DEFAULTS)}")
        options[k] = v
    _check_options(options, src)
    cells, seen = [], {}
    points = [dict(zip(grid, combo)) for combo in itertools.product(*grid.values())] if grid else [{}]
    for point in points:
        for case in cases or [{}]:
            varied = {**point, **case}
            where = f"{src}: cell {len(cells) + 1} ({_short(varied) or 'base'})"
            cell = build_cell({**base, **varied}, where, len(cells), varied, base_dir)
            if cell.id in seen:
                raise SweepError(f"{src}: cells {seen[cell.id] + 1} and {len(cells) + 1} are the same run "
                                 f"({_short(varied) or 'base'})")
            seen[cell.id] = len(cells)
            cells.append(cell)
    _check_scenes(cells, src)
    return SweepSpec(cells=cells, base=base, grid=grid, cases=cases, options=options, source=src, text=text,
                     base_dir=base_dir)


def _check_options(o, src):
    from . import lines as L

    where = f"{src} [options]"
    if not isinstance(o["pack"], bool):
        raise SweepError(f"{where}: pack = {o['pack']!r}: must be true or false")
    if isinstance(o["max_batch"], bool) or not isinstance(o["max_batch"], int) or o["max_batch"] < 1:
        raise SweepError(f"{where}: max_batch = {o['max_batch']!r}: must be an integer >= 1")
    if o["summary_method"] not in L.MOMENT_ARM_METHODS:
        raise SweepError(f"{where}: summary_method = {o['summary_method']!r}: must be one of "
                         f"{', '.join(L.MOMENT_ARM_METHODS)}{suggest(str(o['summary_method']), L.MOMENT_ARM_METHODS)}")
    line = o["summary_line"]
    if not isinstance(line, str) or not (line in L.LINE_TYPES and line != "fibres" or line.startswith("adaptive_")):
        known = [t for t in L.LINE_TYPES if t != "fibres"] + ["adaptive_<T>deg"]
        raise SweepError(f"{where}: summary_line = {line!r}: must be one of {', '.join(known)}"
                         f"{suggest(str(line), known)}")


def _short(params: dict) -> str:
    return ", ".join(f"{k}={_fmt(v)}" for k, v in params.items())


def _fmt(v):
    if isinstance(v, tuple):
        v = list(v)
    return json.dumps(v) if not isinstance(v, str) else v


def _check_scenes(cells, src, name_cells: bool = True) -> None:
    """Load each distinct scene variant once: unknown scenes, muscles, sweeps and scene keys fail
    here, before anything runs, with the cell and key named."""
    from .scene import SceneError, load_scene

    bases, done = {}, {}
    for cell in cells:
        where = f"{src}: cell {cell.index + 1} ({_short(cell.varied) or 'base'})" if name_cells else src
        if cell.scene not in bases:
            try:
                bases[cell.scene] = load_scene(cell.scene)
            except SceneError as exc:
                raise SweepError(f"{where}: study.scene = {cell.scene!r}: {exc}") from None
        base = bases[cell.scene]
        over = cell.scene_overrides
        for k in over:
            parts = k.split(".")
            if len(parts) >= 3 and parts[0] in ("muscles", "sweeps"):
                known = base.muscles if parts[0] == "muscles" else base.sweeps
                defines = ({"mesh", "generator"} if parts[0] == "muscles" else {"joint"})
                new = any(o.split(".")[:2] == parts[:2] and o.split(".")[2] in defines for o in over)
                if parts[1] not in known and not new:
                    what = "muscle" if parts[0] == "muscles" else "sweep"
                    raise SweepError(f"{where}: scene.{k}: scene '{base.name}' has no {what} '{parts[1]}'"
                                     f"{suggest(parts[1], known)}")
        key = (cell.scene, json.dumps(over, sort_keys=True, default=str))
        if key not in done:
            try:
                done[key] = load_scene(cell.scene, over) if over else base
            except SceneError as exc:
                shown = ", ".join(f"scene.{k}={_fmt(v)}" for k, v in over.items())
                raise SweepError(f"{where}: {shown}: {exc}") from None
        sc = done[key]
        cfg = cell.config
        for m in cfg.muscles or ():
            if m not in sc.muscles:
                raise SweepError(f"{where}: study.muscles: scene '{sc.name}' has no muscle '{m}'{suggest(m, sc.muscles)}")
        for s in cfg.sweeps or ():
            if s not in sc.sweeps:
                raise SweepError(f"{where}: study.sweeps: scene '{sc.name}' has no sweep '{s}'{suggest(s, sc.sweeps)}")


# ============================================================================ jobs

@dataclass
class _Job:
    id: str
    cells: list  #: the cells to compute (pending)
    variants: list  #: [(label, SimParams)]: the whole batch, completed cells' variants included
    config: object  #: batch StudyConfig (its sim/thresholds unused)
    scene: str
    scene_overrides: dict
    batch: list = field(default_factory=list)  #: ids of every cell of the batch (spec order)
    deaths: int = 0
    solo: bool = False


def _plan(cells: list, pending: set, options: dict) -> list:
    """Group cells into simulations (see the module docstring); a job's batch is fixed by the whole
    spec, so a resumed job simulates exactly the batch an uninterrupted run would have."""
    groups = {}
    for c in cells:
        groups.setdefault(c.batch_key(), []).append(c)
    jobs = []
    for key, members in groups.items():
        sims = list(dict.fromkeys(c.config.sim for c in members))
        size = options["max_batch"] if options["pack"] else 1
        for k in range(0, len(sims), size):
            chunk = sims[k:k + size]
            todo = [c for c in members if c.config.sim in chunk and c.id in pending]
            if not todo:
                continue
            variants = [(f"v{n}", s) for n, s in enumerate(chunk)]
            first = members[0]
            jobs.append(_Job(id=_digest([key, [dataclasses.asdict(s) for s in chunk]]), cells=todo, variants=variants,
                             config=first.config, scene=first.scene, scene_overrides=first.scene_overrides,
                             batch=[c.id for c in members if c.config.sim in chunk]))
    return jobs


def _payload(job: _Job, ctx: dict, progress: bool) -> dict:
    label = {s: lab for lab, s in job.variants}
    return {"job": job.id, "scene": job.scene, "scene_overrides": job.scene_overrides, "config": job.config,
            "variants": job.variants,
            "cells": [{"id": c.id, "variant": label[c.config.sim], "config": c.config, "params": c.params}
                      for c in job.cells],
            "progress": progress, **ctx}


def _test_exit_hook(payload) -> None:
    """Test-only: ``WARPMUSCLE_SWEEP_TEST_EXIT=key=value`` makes a worker *process* running a matching
    cell exit at once (simulating a crash); never acts in the main process."""
    import multiprocessing

    spec = os.environ.get(_TEST_EXIT_ENV)
    if not spec or multiprocessing.parent_process() is None:
        return
    key, _, val = spec.partition("=")
    want = parse_value(val)
    for c in payload["cells"]:
        if key in c["params"] and c["params"][key] == want:
            os._exit(70)


def _simulate_all(sc, cfg, fibres, muscles, sweeps, variants, bars=False):
    """{sweep: [SweepFrames]} for every variant, and timings."""
    from .simulate import simulate_sweep

    out, timings = {}, {}
    for sw in sweeps:
        t = time.perf_counter()
        cb, b = P.callback(f"simulate {sw}", "frame", quiet=not bars)
        try:
            out[sw] = simulate_sweep(sc, sw, {m: fibres[m] for m in muscles}, dict(variants), cfg.sweep,
                                     device=cfg.device, progress=cb)
        finally:
            b.close()
        timings[f"simulate_{sw}_s"] = time.perf_counter() - t
    return out, timings


def _analyse(sc, fibres, sw, frames, cfg, thresholds):
    """Like run_study's line step for one sweep: {(muscle, sweep): SweepFrames}, {..: LineAnalysis}, rows."""
    from . import lines as L
    from .study import kinematics_for, muscle_frames

    kin = kinematics_for(sc, sw)
    fr_out, an, rows = {}, {}, []
    for fr in frames:
        fr_out[(fr.muscle, sw)] = fr
        if fr.status["diverged"]:
            continue
        a = L.analyse_muscle(kin, muscle_frames(sc, fibres[fr.muscle], fr), thresholds_deg=thresholds,
                             h=cfg.fd_step, degree=cfg.poly_degree)
        an[(fr.muscle, sw)] = a
        rows += a.table()
    return fr_out, an, rows


def _subset(a, thresholds):
    """A LineAnalysis restricted to the adaptive lines of ``thresholds``."""
    keep = {float(t) for t in thresholds}
    names = [n for n, line in a.lines.items()
             if "threshold_deg" not in line.info or float(line.info["threshold_deg"]) in keep]
    return dataclasses.replace(a, lines={n: a.lines[n] for n in names}, moment_arms={n: a.moment_arms[n] for n in names})


def _summary_rms(rows, line, method) -> float:
    v = [r["rms_cm"] for r in rows if r["line"] == line and r["method"] == method and np.isfinite(r["rms_cm"])]
    return float(np.sqrt(np.mean(np.square(v)))) if v else float("nan")


def _failure(cell_id, exc, wall=0.0, tb=None) -> dict:
    msg = f"{type(exc).__name__}: {exc}" if isinstance(exc, BaseException) else str(exc)
    return {"id": cell_id, "status": "failed", "error": msg, "traceback": tb or "", "wall_time_s": wall, "h5": None,
            "summary_rms_cm": float("nan"), "muscle_frames": 0, "batch_wall_time_s": wall, "pid": os.getpid(),
            "host": socket.gethostname()}


def run_job(payload: dict) -> list:
    """Compute one job (a batch of cells) and return per cell a dict with its status and, when it
    completed, its results as the bytes of a ``warpmuscle-run`` HDF5 file. Runs in a worker process
    (or the main one); never raises for a cell's error: the error is the cell's result."""
    _test_exit_hook(payload)
    from .scene import load_scene
    from .simulate import preprocess_scene
    from .study import StudyResult, write_study

    t0 = time.perf_counter()
    bars = payload.get("progress", False)
    cells = payload["cells"]
    cfg = payload["config"]
    try:
        sc = load_scene(payload["scene"], payload["scene_overrides"] or None)
        muscles = list(cfg.muscles or sc.muscles)
        for m in muscles:
            sc.muscle(m)
        cb, b = P.callback("preprocess", "muscle", quiet=not bars)
        try:
            t = time.perf_counter()
            fibres = preprocess_scene(sc, muscles, cache_dir=cfg.cache_dir, progress=cb)
            t_pre = time.perf_counter() - t
        finally:
            b.close()
        sweeps = list(cfg.sweeps or sc.sweeps)
        sims, sim_t = _simulate_all(sc, cfg, fibres, muscles, sweeps, payload["variants"], bars)
    except Exception as exc:  # the whole batch failed: every cell of it did
        wall = time.perf_counter() - t0
        tb = traceback.format_exc()
        return [_failure(c["id"], exc, wall, tb) for c in cells]
    shared = time.perf_counter() - t0
    n_var = len(payload["variants"])
    by_variant = {}
    for c in cells:
        by_variant.setdefault(c["variant"], []).append(c)
    out = []
    for label, members in by_variant.items():
        t_var = time.perf_counter()
        union = tuple(sorted({t for c in members for t in c["config"].thresholds_deg}))
        try:
            per_sweep = {}
            for sw in sweeps:
                t = time.perf_counter()
                frames = [fr for fr in sims[sw] if fr.variant == label]
                per_sweep[sw] = (*_analyse(sc, fibres, sw, frames, cfg, union), time.perf_counter() - t)
        except Exception as exc:
            tb = traceback.format_exc()
            out += [_failure(c["id"], exc, time.perf_counter() - t_var + shared / n_var, tb) for c in members]
            continue
        analysis_share = (time.perf_counter() - t_var) / len(members)
        for c in members:
            t_cell = time.perf_counter()
            try:
                ccfg = c["config"]
                frames, analyses, rows, timings = {}, {}, [], {"preprocess_s": t_pre}
                for sw in sweeps:
                    fr, an, _, t_lines = per_sweep[sw]
                    frames.update(fr)
                    for k, a in an.items():
                        a = _subset(a, ccfg.thresholds_deg)
                        analyses[k] = a
                        rows += a.table()
                    timings[f"simulate_{sw}_s"] = sim_t[f"simulate_{sw}_s"]
                    timings[f"lines_{sw}_s"] = t_lines
                timings["total_s"] = shared / n_var + analysis_share
                res = StudyResult(scene=sc.name, analyses=analyses, frames=frames, metrics=rows, timings=timings)
                diverged = sorted(f"{m}/{s}" for (m, s), f in frames.items() if f.status["diverged"])
                with contextlib.ExitStack() as stack:
                    import tempfile

                    tmp = stack.enter_context(tempfile.TemporaryDirectory(prefix="warpmuscle-cell-"))
                    path = os.path.join(tmp, "cell.h5")
                    write_study(res, sc, ccfg, path, command=payload.get("command"))
                    with open(path, "rb") as fh:
                        data = fh.read()
                wall = shared / n_var + analysis_share + (time.perf_counter() - t_cell)
                out.append({"id": c["id"], "status": "diverged" if diverged else "ok",
                            "error": ("diverged: " + ", ".join(diverged)) if diverged else "", "traceback": "",
                            "wall_time_s": wall, "h5": data, "batch_wall_time_s": shared,
                            "summary_rms_cm": _summary_rms(rows, payload["summary_line"], payload["summary_method"]),
                            "muscle_frames": int(sum(len(f.angles) for f in frames.values())),
                            "pid": os.getpid(), "host": socket.gethostname()})
            except Exception as exc:
                out.append(_failure(c["id"], exc, time.perf_counter() - t_cell, traceback.format_exc()))
    return out


# ============================================================================ output file

def code_version() -> str:
    """``warpmuscle.__version__ + "+" + git revision``: completed cells are reused only under the same."""
    from . import __version__
    from .h5io import git_revision

    return f"{__version__}+{git_revision()}"


def _pid_alive(pid: int) -> bool:
    if pid <= 0:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    except OSError:
        return False
    return True


class OutputLock:
    """``<output>.lock`` next to the output, holding the writer's PID (and host). A second writer is
    refused; a lock left by a dead process is taken over. Exclusion is by ``flock`` on the lock file
    (released by the kernel when its holder dies, even by SIGKILL); without ``fcntl`` by the PID."""

    def __init__(self, output):
        self.output = os.fspath(output)
        self.path = self.output + ".lock"
        self.fd = None
        self.took_over = None  #: PID of a dead holder whose lock was taken over

    def _refuse(self, info):
        pid = info.split()[0] if info.split() else "?"
        host = info.split()[1] if len(info.split()) > 1 else "?"
        return SweepLocked(f"{self.output}: another warpmuscle process (PID {pid} on {host}) is writing this file "
                           f"(lock {self.path}); wait for it to finish, or choose another --output")

    def acquire(self) -> "OutputLock":
        try:
            import fcntl
        except ImportError:  # pragma: no cover - not POSIX
            fcntl = None
        me = f"{os.getpid()} {socket.gethostname()} {time.strftime('%Y-%m-%dT%H:%M:%S')}\n"
        for _ in range(20):
            if fcntl is None:  # pragma: no cover
                try:
                    fd = os.open(self.path, os.O_CREAT | os.O_EXCL | os.O_RDWR, 0o644)
                except FileExistsError:
                    info = Path(self.path).read_text(errors="replace")
                    pid = int(info.split()[0]) if info.split() and info.split()[0].isdigit() else -1
                    if _pid_alive(pid):
                        raise self._refuse(info) from None
                    self.took_over = pid
                    with contextlib.suppress(OSError):
                        os.unlink(self.path)
                    continue
            else:
                try:
                    fd = os.open(self.path, os.O_CREAT | os.O_RDWR, 0o644)
                except OSError as exc:
                    raise SweepError(f"{self.output}: cannot create the lock file {self.path}: {exc}") from None
                try:
                    fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
                except OSError:
                    info = os.pread(fd, 200, 0).decode(errors="replace")
                    os.close(fd)
                    raise self._refuse(info) from None
                try:
                    same = os.fstat(fd).st_ino == os.stat(self.path).st_ino
                except FileNotFoundError:
                    same = False
                if not same:  # the previous holder removed it while we waited: start over
                    os.close(fd)
                    continue
                old = os.pread(fd, 200, 0).decode(errors="replace").split()
                if old and old[0].isdigit() and int(old[0]) != os.getpid():
                    self.took_over = int(old[0])
            os.ftruncate(fd, 0)
            os.pwrite(fd, me.encode(), 0)
            os.fsync(fd)
            self.fd = fd
            return self
        raise SweepLocked(f"{self.output}: could not take the lock {self.path}")

    def release(self) -> None:
        if self.fd is None:
            return
        with contextlib.suppress(OSError):
            if os.fstat(self.fd).st_ino == os.stat(self.path).st_ino:
                os.unlink(self.path)
        os.close(self.fd)
        self.fd = None

    def __enter__(self):
        return self.acquire()

    def __exit__(self, *exc):
        self.release()
        return False


def _check_output(output: str) -> None:
    from .h5io import check_output_path

    check_output_path(output, SweepError)


def _clean_temporaries(output: str) -> None:
    """Temporary files of an interrupted write (only ever ours: we hold the lock)."""
    folder = Path(os.path.abspath(output)).parent
    for p in folder.glob("." + Path(output).name + ".*.tmp"):
        with contextlib.suppress(OSError):
            p.unlink()


def is_sweep_file(h5) -> bool:
    """Whether ``h5`` (an open h5py File/Group or a path) is a sweep file (``format = warpmuscle-sweep``)."""
    if isinstance(h5, (str, os.PathLike)):
        import h5py

        try:
            with h5py.File(h5, "r") as f:
                return is_sweep_file(f)
        except OSError:
            return False
    fmt = h5.attrs.get("format")
    if isinstance(fmt, bytes):
        fmt = fmt.decode()
    return fmt == FORMAT


def _existing_cells(output: str) -> dict:
    """{cell id: attributes} of the cells in an existing sweep file (refuses any other file)."""
    import h5py

    if not os.path.exists(output):
        return {}
    try:
        h5 = h5py.File(output, "r")
    except OSError as exc:
        raise SweepError(f"{output}: exists and is not a readable HDF5 file ({exc}); choose another --output "
                         "or remove it") from None
    with h5:
        if not is_sweep_file(h5):
            raise SweepError(f"{output}: exists and is not a warpmuscle sweep file (format "
                             f"{h5.attrs.get('format')!r}); choose another --output or remove it")
        return {cid: dict(g.attrs) for cid, g in h5.get("cell", {}).items()}


def _cells_dtype():
    import h5py

    s = h5py.string_dtype()
    return np.dtype([("index", "i4"), ("id", "S12"), ("status", "S10"), ("wall_time_s", "f8"),
                     ("summary_rms_cm", "f8"), ("batch_size", "i4"), ("in_spec", "i1"), ("params", s),
                     ("error", s), ("computed_utc", "S25")])


class _Writer:
    """Rewrites the output through a temporary file renamed into place after every job."""

    def __init__(self, output, spec: SweepSpec, command, fresh: bool, version: str):
        self.output, self.spec, self.command, self.version = output, spec, command, version
        self.fresh = fresh
        self.first_created = None
        self.rows = {}  # id -> table row dict
        if not fresh and os.path.exists(output):
            import h5py

            with h5py.File(output, "r") as h5:
                self.first_created = h5.attrs.get("first_created_utc")
                for cid, g in h5.get("cell", {}).items():
                    a = g.attrs
                    self.rows[cid] = {"id": cid, "status": _s(a.get("status", "")),
                                      "wall_time_s": float(a.get("wall_time_s", np.nan)),
                                      "summary_rms_cm": float(a.get("summary_rms_cm", np.nan)),
                                      "batch_size": int(a.get("batch_size", 0)), "params": _s(a.get("params", "{}")),
                                      "error": _s(a.get("error", "")), "computed_utc": _s(a.get("computed_utc", ""))}
        self.in_spec = {c.id: c for c in spec.cells}
        for c in spec.cells:
            self.rows.setdefault(c.id, {"id": c.id, "status": "pending", "wall_time_s": np.nan,
                                        "summary_rms_cm": np.nan, "batch_size": 0, "params": _json(c.params),
                                        "error": "", "computed_utc": ""})
        self.has_data = {cid for cid, r in self.rows.items() if r["status"] != "pending"}

    def commit(self, results: list, cells: dict, meta: dict) -> None:
        import datetime as _dt

        import h5py

        from .h5io import atomic_h5, root_attributes

        now = _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds")
        new = {r["id"]: r for r in results}
        old = None
        if os.path.exists(self.output) and not self.fresh:
            old = h5py.File(self.output, "r")
        try:
            with atomic_h5(self.output) as h5:
                device = self.spec.cells[0].config.device if self.spec.cells else "cpu"
                root_attributes(h5, kind="sweep", seed=self.spec.base.get("study.seed"), device=device,
                                command=self.command)
                h5.attrs["first_created_utc"] = self.first_created or now
                h5.attrs["spec"] = self.spec.text
                h5.attrs["spec_source"] = self.spec.source
                h5.attrs["base"] = _json(self.spec.base)
                h5.attrs["grid"] = _json(self.spec.grid)
                h5.attrs["options"] = _json(self.spec.options)
                h5.attrs["code_version"] = self.version
                grp = h5.create_group("cell")
                if old is not None and "cell" in old:
                    for cid in old["cell"]:
                        if cid not in new:
                            h5.copy(old["cell"][cid], grp, name=cid)
                for cid, r in new.items():
                    g = grp.create_group(cid)
                    if r.get("h5"):
                        with h5py.File(io.BytesIO(r["h5"]), "r") as src:
                            for k, v in src.attrs.items():
                                g.attrs[k] = v
                            for k in src:
                                h5.copy(src[k], g, name=k)
                    cell = cells[cid]
                    batch = meta.get("batch", {}).get(cid, [])
                    attrs = {"cell_id": cid, "index": cell.index, "params": _json(cell.params),
                             "varied": _json(cell.varied), "identity": _json(cell.identity), "scene_name": cell.scene,
                             "scene_overrides": _json(cell.scene_overrides), "config": cell.config.to_json(),
                             "status": r["status"], "error": r["error"], "traceback": r.get("traceback", ""),
                             "wall_time_s": float(r["wall_time_s"]),
                             "batch_wall_time_s": float(r.get("batch_wall_time_s", np.nan)),
                             "summary_rms_cm": float(r["summary_rms_cm"]),
                             "summary_line": self.spec.options["summary_line"],
                             "summary_method": self.spec.options["summary_method"],
                             "muscle_frames": int(r.get("muscle_frames", 0)), "code_version": self.version,
                             "computed_utc": now, "run_id": meta["run_id"], "compute_pid": int(r.get("pid", -1)),
                             "compute_host": str(r.get("host", "")),
                             "attempts": int(meta.get("attempts", {}).get(cid, 1)),
                             "batch": json.dumps(batch), "batch_size": len(batch) or 1}
                    for k, v in attrs.items():
                        g.attrs[k] = v
                    self.rows[cid] = {"id": cid, "status": r["status"], "wall_time_s": float(r["wall_time_s"]),
                                      "summary_rms_cm": float(r["summary_rms_cm"]), "batch_size": attrs["batch_size"],
                                      "params": attrs["params"], "error": r["error"], "computed_utc": now}
                    self.has_data.add(cid)
                self._table(h5)
        finally:
            if old is not None:
                old.close()
        self.fresh = False
        with contextlib.suppress(OSError):  # mkstemp made it 0600: give it the usual permissions
            mask = os.umask(0)
            os.umask(mask)
            os.chmod(self.output, 0o666 & ~mask)

    def _table(self, h5):
        order = [c.id for c in self.spec.cells] + sorted(cid for cid in self.rows if cid not in self.in_spec)
        arr = np.zeros(len(order), _cells_dtype())
        for k, cid in enumerate(order):
            r = self.rows[cid]
            cell = self.in_spec.get(cid)
            arr[k] = (cell.index if cell else -1, cid.encode(), r["status"].encode(), r["wall_time_s"],
                      r["summary_rms_cm"], r["batch_size"], 1 if cell else 0, r["params"], r["error"],
                      r["computed_utc"].encode())
        ds = h5.create_dataset("cells", data=arr)
        ds.attrs["dims"] = ["cell"]
        ds.attrs["unit"] = "s (wall_time_s); cm (summary_rms_cm)"
        ds.attrs["summary"] = (f"summary_rms_cm: root mean square over muscles and joints of the metrics' rms_cm of line "
                               f"'{self.spec.options['summary_line']}' by method '{self.spec.options['summary_method']}' "
                               "(against the fibres)")
        ds.attrs["statuses"] = "ok | diverged | failed | pending"


def _s(v):
    return v.decode() if isinstance(v, bytes) else str(v)


def _json(obj) -> str:
    return json.dumps(obj, sort_keys=True, default=str)


# ============================================================================ executing

@dataclass
class SweepResult:
    """What a sweep did (the output file holds the results)."""

    output: str
    cells: list  #: rows: {"index", "id", "params", "status", "wall_time_s", "summary_rms_cm", "error", "resumed"}
    computed: int
    resumed: int
    wall_time_s: float
    muscle_frames: int = 0
    took_over_lock: int | None = None

    @property
    def failed(self) -> list:
        return [r for r in self.cells if r["status"] == "failed"]

    @property
    def diverged(self) -> list:
        return [r for r in self.cells if r["status"] == "diverged"]

    @property
    def ok(self) -> bool:
        return not self.failed and not self.diverged and all(r["status"] == "ok" for r in self.cells)

    @property
    def exit_code(self) -> int:
        """0 when every cell is ok, 1 when any failed or diverged."""
        return 0 if self.ok else 1

    def summary(self) -> str:
        """The final line (counts, wall time, throughput) and one line per failed or diverged cell."""
        counts = {s: sum(r["status"] == s for r in self.cells) for s in ("ok", "diverged", "failed", "pending")}
        parts = ", ".join(f"{v} {k}" for k, v in counts.items() if v)
        rate = self.computed / self.wall_time_s if self.wall_time_s > 0 else 0.0
        mf = (f", {self.muscle_frames / self.wall_time_s:.1f} muscle-frames/s"
              if self.muscle_frames and self.wall_time_s > 0 else "")
        lines = [f"wrote {self.output}: {len(self.cells)} cells ({parts}); computed {self.computed} in "
                 f"{self.wall_time_s:.1f} s ({rate:.2f} cells/s{mf}); {self.resumed} kept from the file"]
        for r in self.failed:
            lines.append(f"  FAILED   cell {r['index'] + 1} {r['id']} ({_short(r['varied']) or 'base'}): "
                         f"{r['error'].splitlines()[0] if r['error'] else ''}")
        for r in self.diverged:
            lines.append(f"  DIVERGED cell {r['index'] + 1} {r['id']} ({_short(r['varied']) or 'base'}): {r['error']}")
        return "\n".join(lines)


def _worker_init(parent_pid: int) -> None:
    """Worker processes: quiet Warp, and exit when the parent dies (a killed sweep leaves no orphans)."""
    import threading

    with contextlib.suppress(Exception):
        import warp as wp

        wp.config.quiet = True

    def watch():
        while True:
            time.sleep(0.5)
            if os.getppid() != parent_pid:
                os._exit(0)

    threading.Thread(target=watch, daemon=True, name="warpmuscle-parent-watch").start()


def _run_inprocess(jobs, payload, on_done, quiet):
    for job in jobs:
        on_done(job, run_job(payload(job, not quiet)))


def _run_pool(jobs, workers, payload, on_done, on_died):
    import collections
    import multiprocessing
    from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
    from concurrent.futures.process import BrokenProcessPool

    ctx = multiprocessing.get_context("spawn")

    def pool(n):
        return ProcessPoolExecutor(max_workers=n, mp_context=ctx, initializer=_worker_init, initargs=(os.getpid(),))

    queue = collections.deque(jobs)
    ex = pool(workers)
    inflight = {}
    try:
        while queue or inflight:
            while queue and len(inflight) < workers:
                if inflight and (queue[0].solo or any(j.solo for j in inflight.values())):
                    break
                job = queue.popleft()
                inflight[ex.submit(run_job, payload(job, False))] = job
            done, _ = wait(list(inflight), return_when=FIRST_COMPLETED)
            broken = []
            for fut in done:
                job = inflight.pop(fut)
                try:
                    res = fut.result()
                except BrokenProcessPool:
                    broken.append(job)
                    continue
                except Exception as exc:  # e.g. a result that cannot be pickled
                    res = [_failure(c.id, exc, 0.0, traceback.format_exc()) for c in job.cells]
                on_done(job, res)
            if broken:
                # the pool is dead: every job still in it died with it (or finished just before)
                wait(list(inflight))
                for fut, job in list(inflight.items()):
                    try:
                        on_done(job, fut.result())
                    except BrokenProcessPool:
                        broken.append(job)
                    except Exception as exc:
                        on_done(job, [_failure(c.id, exc, 0.0, traceback.format_exc()) for c in job.cells])
                inflight.clear()
                ex.shutdown(wait=True, cancel_futures=True)
                for job in reversed(broken):
                    job.deaths += 1
                    if job.deaths >= 2:
                        on_died(job)
                    else:  # retried once, alone, so that a second death is surely its own
                        job.solo = True
                        queue.appendleft(job)
                ex = pool(workers)
    finally:
        ex.shutdown(wait=True, cancel_futures=True)


def _run_dask(jobs, scheduler, workers, payload, on_done, on_died):
    try:
        import dask
        import distributed
    except ImportError:
        raise SweepError("--scheduler needs Dask: pip install 'warpmuscle[dask]' (dask[distributed])") from None
    import logging

    owned = []
    try:
        if isinstance(scheduler, distributed.Client):
            client = scheduler
        else:
            with dask.config.set({"distributed.scheduler.allowed-failures": 1}):
                if scheduler == "local":
                    cluster = distributed.LocalCluster(n_workers=workers, threads_per_worker=1, processes=True,
                                                       dashboard_address=None, silence_logs=logging.ERROR)
                    owned.append(cluster)
                    client = distributed.Client(cluster)
                elif hasattr(scheduler, "scheduler_address"):
                    client = distributed.Client(scheduler)
                else:
                    addr = str(scheduler)
                    if "://" not in addr and ":" not in addr:
                        raise SweepError(f"--scheduler {addr}: give a scheduler address (tcp://host:8786) or "
                                         f"'local'{suggest(addr, ['local'])}")
                    try:
                        client = distributed.Client(addr, timeout="15s")
                    except (OSError, TimeoutError) as exc:
                        raise SweepError(f"--scheduler {scheduler}: cannot reach the Dask scheduler ({exc})") from None
            owned.insert(0, client)
        futs = {client.submit(run_job, payload(j, False), key=f"warpmuscle-job-{j.id}-{uuid.uuid4().hex[:8]}",
                              pure=False): j for j in jobs}
        for fut in distributed.as_completed(list(futs)):
            job = futs[fut]
            try:
                res = fut.result()
            except distributed.KilledWorker:
                job.deaths = 2
                on_died(job)
                continue
            except Exception as exc:
                res = [_failure(c.id, exc, 0.0, traceback.format_exc()) for c in job.cells]
            on_done(job, res)
    finally:
        for o in owned:
            with contextlib.suppress(Exception):
                o.close()


def sweep(spec_or_path, output, workers: int = 1, scheduler=None, quiet: bool = True, *, overrides=None,
          fresh: bool = False, command=None) -> SweepResult:
    """Run a sweep (a TOML path, a dict of the same tables, or a :class:`SweepSpec`) into ``output``.

    ``workers`` processes compute cells in parallel (1: in this process); ``scheduler`` runs them on
    Dask instead: ``"local"`` (an embedded LocalCluster of ``workers`` processes), a scheduler address,
    a ``distributed.Client`` or a cluster object. Every job's cells are written as it completes;
    rerunning resumes (cells already in ``output`` with the same parameters and code version are
    kept; ``fresh=True`` recomputes everything). ``overrides`` ({dotted key: value}) change the base.
    """
    t0 = time.perf_counter()
    output = os.fspath(output)
    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
        raise SweepError(f"--workers = {workers!r}: must be an integer >= 1")
    spec = load_spec(spec_or_path, overrides)
    _check_output(output)
    command = command if command is not None else ["warpmuscle.sweep", str(spec.source), "--output", output]
    version = code_version()
    run_id = uuid.uuid4().hex[:12]
    with OutputLock(output) as lock:
        _clean_temporaries(output)
        existing = _existing_cells(output)  # refuses to replace anything but a sweep file, even with fresh
        if fresh:
            existing = {}
        done = {cid for cid, a in existing.items() if _s(a.get("status", "")) in DONE
                and _s(a.get("code_version", "")) == version}
        cells = {c.id: c for c in spec.cells}
        pending = {cid for cid in cells if cid not in done}
        jobs = _plan(spec.cells, pending, spec.options)
        writer = _Writer(output, spec, command, fresh, version)
        created = not os.path.exists(output)
        writer.commit([], cells, {"run_id": run_id})  # the file lists every cell (pending ones too) from the start
        ctx = {"command": command, "run_id": run_id, "summary_line": spec.options["summary_line"],
               "summary_method": spec.options["summary_method"]}
        n_todo = sum(len(j.cells) for j in jobs)
        bar = P.bar(n_todo, "cells", "cell", quiet=quiet)
        stats = {"frames": 0, "computed": 0}
        batch_of = {c.id: j.batch for j in jobs for c in j.cells}

        def payload(job, bars):
            return _payload(job, ctx, bars)

        def on_done(job, results, attempts=None):
            attempts = {c.id: job.deaths + 1 if attempts is None else attempts for c in job.cells}
            writer.commit(results, cells, {"run_id": run_id, "attempts": attempts, "batch": batch_of})
            stats["frames"] += sum(r.get("muscle_frames", 0) for r in results)
            stats["computed"] += len(results)
            bad = [r for r in results if r["status"] != "ok"]
            bar.update(len(results))
            for r in bad:
                first = r["error"].splitlines()[0] if r["error"] else ""
                bar.write(f"cell {cells[r['id']].index + 1} {r['id']}: {r['status']}: {first}")

        def on_died(job):
            msg = (f"the worker process died {job.deaths} times running this cell's batch "
                   f"({len(job.cells)} cells); recorded as failed")
            on_done(job, [_failure(c.id, msg) for c in job.cells], attempts=job.deaths)

        try:
            if scheduler is not None:
                _run_dask(jobs, scheduler, workers, payload, on_done, on_died)
            elif workers == 1 or not jobs:
                _run_inprocess(jobs, payload, on_done, quiet)
            else:
                _run_pool(jobs, min(workers, max(len(jobs), 1)), payload, on_done, on_died)
        except BaseException:
            if created and stats["computed"] == 0:  # e.g. no scheduler: leave no empty file behind
                with contextlib.suppress(OSError):
                    os.unlink(output)
            raise
        finally:
            bar.close()
        rows = []
        for c in spec.cells:
            r = writer.rows[c.id]
            rows.append({"index": c.index, "id": c.id, "params": c.params, "varied": c.varied, "status": r["status"],
                         "wall_time_s": r["wall_time_s"], "summary_rms_cm": r["summary_rms_cm"], "error": r["error"],
                         "resumed": c.id in done})
        return SweepResult(output=output, cells=rows, computed=stats["computed"], resumed=len(done & set(cells)),
                           wall_time_s=time.perf_counter() - t0, muscle_frames=stats["frames"],
                           took_over_lock=lock.took_over)


# ============================================================================ `warpmuscle run`, resumable

def run_resumable(scene, output, config, *, scene_overrides=None, quiet: bool = False, command=None,
                  fresh: bool = False):
    """``warpmuscle run``: the study on a scene, written to ``output`` like :func:`run_study`, resumable
    per sweep: each sweep's results go to ``.<output>.partial/<sweep>.pkl`` as it completes, a rerun
    with the same scene, configuration and code version reuses them, and the folder is removed once
    ``output`` is written. Progress bars for preprocessing and frames. Returns (StudyResult, resumed sweeps)."""
    import pickle
    import shutil

    from .scene import load_scene
    from .simulate import preprocess_scene
    from .study import StudyResult, write_study

    output = os.fspath(output)
    _check_output(output)
    t0 = time.perf_counter()
    sc = load_scene(scene, scene_overrides or None)
    muscles = list(config.muscles or sc.muscles)
    for m in muscles:
        sc.muscle(m)
    sweeps = list(config.sweeps or sc.sweeps)
    for s in sweeps:
        if s not in sc.sweeps:
            raise SweepError(f"scene '{sc.name}' has no sweep '{s}'{suggest(s, sc.sweeps)}")
    key = _digest([_identity(str(scene), dict(scene_overrides or {}), config), code_version()])
    parts = Path(os.path.abspath(output)).parent / f".{Path(output).name}.partial"
    resumed = []
    with OutputLock(output):
        _clean_temporaries(output)
        if fresh and parts.exists():
            shutil.rmtree(parts, ignore_errors=True)
        cb, b = P.callback("preprocess", "muscle", quiet=quiet)
        try:
            t = time.perf_counter()
            fibres = preprocess_scene(sc, muscles, cache_dir=config.cache_dir, progress=cb)
            timings = {"preprocess_s": time.perf_counter() - t}
        finally:
            b.close()
        frames, analyses, rows = {}, {}, []
        for sw in sweeps:
            part = parts / f"{sw}.pkl"
            got = None
            if part.is_file():
                with contextlib.suppress(Exception):
                    with open(part, "rb") as fh:
                        d = pickle.load(fh)
                    if d.get("key") == key:
                        got = d
            if got is None:
                sims, sim_t = _simulate_all(sc, config, fibres, muscles, [sw], {"default": config.sim}, not quiet)
                t = time.perf_counter()
                fr, an, rw = _analyse(sc, fibres, sw, sims[sw], config, config.thresholds_deg)
                got = {"key": key, "frames": fr, "analyses": an, "rows": rw,
                       "timings": {**sim_t, f"lines_{sw}_s": time.perf_counter() - t}}
                parts.mkdir(exist_ok=True)
                tmp = part.with_suffix(f".{os.getpid()}.tmp")
                with open(tmp, "wb") as fh:
                    pickle.dump(got, fh, protocol=pickle.HIGHEST_PROTOCOL)
                os.replace(tmp, part)
            else:
                resumed.append(sw)
            frames.update(got["frames"])
            analyses.update(got["analyses"])
            rows += got["rows"]
            timings.update(got["timings"])
        timings["total_s"] = time.perf_counter() - t0
        res = StudyResult(scene=sc.name, analyses=analyses, frames=frames, metrics=rows, timings=timings, output=output)
        write_study(res, sc, config, output, command=command)
        shutil.rmtree(parts, ignore_errors=True)
    return res, resumed


# ============================================================================ reading and plots

def _open(sweep_file):
    import h5py

    if isinstance(sweep_file, (str, os.PathLike)):
        if not os.path.isfile(sweep_file):
            raise SweepError(f"{sweep_file}: file not found")
        try:
            h5 = h5py.File(sweep_file, "r")
        except OSError as exc:
            raise SweepError(f"{sweep_file}: not a readable HDF5 file ({exc})") from None
        if not is_sweep_file(h5):
            h5.close()
            raise SweepError(f"{sweep_file}: not a warpmuscle sweep file")
        return h5, True
    return sweep_file, False


def read_cells(sweep_file) -> list[dict]:
    """The ``/cells`` table as dicts (``params`` decoded from JSON)."""
    h5, own = _open(sweep_file)
    try:
        out = []
        for r in h5["cells"][()]:
            d = {n: (_s(r[n]) if isinstance(r[n], (bytes, str)) else r[n].item()) for n in r.dtype.names}
            d["params"] = json.loads(d["params"]) if d["params"] else {}
            out.append(d)
        return out
    finally:
        if own:
            h5.close()


def cell_moment_arms(group, line: str = "fibres", method: str = "fd_poly") -> dict:
    """{(muscle, joint): (angles [rad], moment arm [m])} of a cell group; ``line="fibres"`` gives the
    fibres' mean moment arm."""
    ds = _METHOD_DATASETS[method]
    out = {}
    for m in group.get("muscles", {}):
        for j in group["muscles"][m]:
            g = group["muscles"][m][j]
            if line == "fibres":
                if "fibers" not in g:
                    continue
                ma = np.nanmean(g["fibers"][ds][()], axis=1)
            else:
                if line not in g.get("lines", {}):
                    continue
                ma = g["lines"][line][ds][()]
            out[(m, j)] = (g["angle"][()], ma)
    return out


def _errors(h5, rows, reference, line, method):
    """Per cell (by id): moment-arm error [cm] and which cell is the reference."""
    ok = [r for r in rows if r["status"] == "ok" and r["id"] in h5["cell"]]
    if reference == "fibres":
        if line == "fibres":
            raise SweepError("reference='fibres' compares a line with the fibres: choose line= another line")
        err = {}
        for r in ok:
            g = h5["cell"][r["id"]]
            table = g["metrics"][()] if "metrics" in g else []
            met = [x for x in table if _s(x["line"]) == line and _s(x["method"]) == method]
            v = [float(x["rms_cm"]) for x in met if np.isfinite(x["rms_cm"])]
            err[r["id"]] = float(np.sqrt(np.mean(np.square(v)))) if v else np.nan
        return err, None
    if reference in (None, "finest"):
        if not ok:
            return {}, None
        ref = _finest(ok)
    else:
        ref = str(reference)
        if ref not in h5["cell"]:
            raise SweepError(f"reference cell '{ref}' is not in the file{suggest(ref, list(h5['cell']))}")
    ref_ma = cell_moment_arms(h5["cell"][ref], line, method)
    err = {}
    for r in ok:
        ma = cell_moment_arms(h5["cell"][r["id"]], line, method)
        sq = []
        for k, (a_ref, m_ref) in ref_ma.items():
            if k not in ma:
                continue
            a, m = ma[k]
            v = m if (len(a) == len(a_ref) and np.allclose(a, a_ref)) else np.interp(a_ref, a, m)
            sq.append(np.square((v - m_ref) * 100.0))
        err[r["id"]] = float(np.sqrt(np.nanmean(np.concatenate(sq)))) if sq else np.nan
    return err, ref


_FINER_SMALLER = ("sweep.dt", "sim.dt_scale", "sweep.settle_speed", "sweep.approach_step_deg", "step_deg")
_FINER_LARGER = ("sweep.min_substeps", "sweep.max_substeps", "sweep.xpbd_iterations", "n_fibres", "n_slices",
                 "n_around", "n_along")


def _finest(rows) -> str:
    """The finest completed cell: the best summed rank over the resolution parameters the cells vary
    (smaller dt, step_deg, settle_speed; more substeps, iterations, fibres, slices, surface points),
    ties (and sweeps varying none of them) broken by the longest wall time."""
    keys = [k for k in _varied_keys([r["params"] for r in rows]) if all(k in r["params"] for r in rows)]
    score = np.zeros(len(rows))
    for k in keys:
        smaller = k in _FINER_SMALLER or k.endswith(_FINER_SMALLER[-1])
        larger = k in _FINER_LARGER or k.split(".")[-1] in _FINER_LARGER
        vals = [r["params"][k] for r in rows]
        if not (smaller or larger) or not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in vals):
            continue
        v = np.asarray(vals, float)
        uniq = np.unique(v)
        rank = np.searchsorted(uniq, v)  # 0 = smallest
        score += rank if smaller else (len(uniq) - 1 - rank)
    best = np.flatnonzero(score == score.min())
    return rows[max(best, key=lambda i: rows[i]["wall_time_s"])]["id"]


def pareto_front(times, errors) -> list[int]:
    """Indices of the points no other point beats in both time and error (sorted by time)."""
    idx = [i for i in np.argsort(times, kind="stable") if np.isfinite(errors[i]) and np.isfinite(times[i])]
    front, best = [], np.inf
    for i in idx:
        if errors[i] < best:
            front.append(int(i))
            best = errors[i]
    return front


def plot_speed_accuracy(sweep_file, reference: str = "finest", line: str = "fibres", method: str = "fd_poly"):
    """Wall time per cell against its moment-arm error, the Pareto front marked (a matplotlib Figure).

    ``reference="finest"``: the RMS difference [cm] of ``line``'s moment arms (default the fibres'
    mean) from the same in the finest cell (see :func:`_finest`; or give a cell id), over every
    muscle, joint and frame (interpolated at the reference's angles where the frames differ). ``reference="fibres"``: the metrics' rms_cm of ``line``
    against the fibres.
    """
    from matplotlib.figure import Figure

    h5, own = _open(sweep_file)
    try:
        rows = read_cells(h5)
        err, ref = _errors(h5, rows, reference, line, method)
    finally:
        if own:
            h5.close()
    pts = [r for r in rows if r["id"] in err]
    varied = _varied_keys([r["params"] for r in rows])
    fig = Figure(figsize=(10.0, 5.2), layout="constrained")
    ax, side = fig.subplots(1, 2, width_ratios=[3, 2])
    side.axis("off")
    t = np.array([r["wall_time_s"] for r in pts], float)
    e = np.array([err[r["id"]] for r in pts], float)
    ax.scatter(t, e, s=28, color="tab:blue", zorder=3, label="cell (number = cell #)")
    front = pareto_front(t, e) if len(pts) else []
    if front:
        ax.step(t[front], e[front], where="post", color="tab:red", lw=1.2, zorder=2)
        ax.scatter(t[front], e[front], s=80, facecolors="none", edgecolors="tab:red", lw=1.5, zorder=4,
                   label="Pareto front")
    if ref is not None and ref in [r["id"] for r in pts]:
        k = [r["id"] for r in pts].index(ref)
        ax.scatter([t[k]], [e[k]], marker="*", s=160, color="gold", edgecolors="k", zorder=5, label="reference")
    # cells on the same spot (e.g. differing only in thresholds) share one label: "1,2"
    spots = []  # groups of points at the same error and within 3 % of the time axis
    span = float(np.nanmax(t) - np.nanmin(t)) if len(t) else 0.0
    for k in range(len(pts)):
        for g in spots:
            if e[g[0]] == e[k] and abs(t[g[0]] - t[k]) <= 0.03 * span + 1e-12:
                g.append(k)
                break
        else:
            spots.append([k])
    for ks in spots:
        ax.annotate(",".join(str(pts[k]["index"] + 1) for k in ks), (t[ks[0]], e[ks[0]]), textcoords="offset points",
                    xytext=(4, 4), fontsize=7)
    if len(t) and np.nanmin(t) > 0 and np.nanmax(t) / np.nanmin(t) > 10:
        ax.set_xscale("log")
    ax.set_xlabel("wall time per cell [s]")
    what = "fibres' mean moment arm" if line == "fibres" else f"{line} moment arm"
    ax.set_ylabel(f"RMS error of the {what} [cm]" if reference != "fibres" else f"RMS of {line} vs fibres [cm]")
    failed = sum(r["status"] in ("failed", "diverged") for r in rows)
    pend = sum(r["status"] == "pending" for r in rows)
    ref_txt = "the fibres" if reference == "fibres" else f"cell {ref}"
    ax.set_title(f"speed vs accuracy ({method}; reference {ref_txt})"
                 + (f"; {failed} failed/diverged" if failed else "") + (f"; {pend} pending" if pend else ""),
                 fontsize=9)
    ax.grid(True, alpha=0.3)
    if pts:
        ax.legend(fontsize=8)
    # the Pareto cells' parameters (what is worth running), then the rest up to what fits
    lines = ["Pareto front (fastest first):"]
    order = list(front) + [k for k in range(len(pts)) if k not in front]
    for n, k in enumerate(order):
        if n == len(front):
            lines.append("other cells:")
        r = pts[k]
        desc = ", ".join(f"{key.split('.')[-1]}={_fmt(r['params'].get(key))}" for key in varied) or r["id"]
        text = f"#{r['index'] + 1}{' (ref)' if r['id'] == ref else ''}: {desc}"
        lines.append(text if len(text) <= 64 else text[:61] + "...")
        if len(lines) >= 30 and n + 1 < len(order):
            lines.append(f"... ({len(order) - n - 1} more in cells.csv)")
            break
    txt = side.text(0.0, 1.0, "\n".join(lines), va="top", ha="left", fontsize=6.5, family="monospace",
                    transform=side.transAxes, clip_on=False)
    txt.set_in_layout(False)
    return fig


def _varied_keys(params_list) -> list:
    keys = list(dict.fromkeys(k for p in params_list for k in p))
    return [k for k in keys if len({json.dumps(p.get(k), sort_keys=True, default=str) for p in params_list}) > 1]


def write_sweep_report(sweep_file, out: str, method: str = "fd_poly") -> list[str]:
    """``warpmuscle report`` on a sweep file: ``cells.csv``, ``cells.md`` and ``speed_accuracy.png``
    in folder ``out``; returns their paths."""
    import csv

    rows = read_cells(sweep_file)
    os.makedirs(out, exist_ok=True)
    varied = _varied_keys([r["params"] for r in rows])
    files = []
    p = os.path.join(out, "cells.csv")
    cols = ["index", "id", "status", "wall_time_s", "summary_rms_cm", "batch_size"] + varied + ["error"]
    with open(p, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(cols)
        for r in rows:
            w.writerow([r["index"], r["id"], r["status"], r["wall_time_s"], r["summary_rms_cm"], r["batch_size"]]
                       + [_fmt(r["params"].get(k)) for k in varied] + [r["error"].splitlines()[0] if r["error"] else ""])
    files.append(p)
    p = os.path.join(out, "cells.md")
    with open(p, "w") as fh:
        fh.write(f"# Sweep {os.path.basename(os.fspath(sweep_file))}\n\n")
        show = ["#", "id", "status", "wall s", "summary rms cm"] + [k for k in varied]
        fh.write("| " + " | ".join(show) + " |\n|" + "---|" * len(show) + "\n")
        for r in rows:
            fh.write("| " + " | ".join([str(r["index"] + 1), r["id"], r["status"], f"{r['wall_time_s']:.2f}",
                                        f"{r['summary_rms_cm']:.3f}"] + [_fmt(r["params"].get(k)) for k in varied]) + " |\n")
    files.append(p)
    p = os.path.join(out, "speed_accuracy.png")
    plot_speed_accuracy(sweep_file, method=method).savefig(p, dpi=110)
    files.append(p)
    return files


class _CallableModule(type(sys)):
    """``warpmuscle.sweep`` is this module and, called, :func:`sweep`: ``wm.sweep(spec, output)``
    works whether ``warpmuscle.sweep`` names the module or the function."""

    def __call__(self, *args, **kwargs):
        return sweep(*args, **kwargs)


sys.modules[__name__].__class__ = _CallableModule
