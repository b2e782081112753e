"""Run configuration: :class:`StudyConfig` and the dotted parameter names every entry point uses
(``warpmuscle run --set/--config``, sweep files, ``warpmuscle.run``), parsed and validated here.

Parameters are named by dotted keys in four namespaces:

``study.<field>``
    :class:`StudyConfig` fields (``thresholds_deg``, ``muscles``, ``sweeps``, ``fd_step``,
    ``poly_degree``, ``cache_dir``, ``device``, ``seed``, ``adaptive_reproject_along``,
    ``adaptive_follow_within_mm``) and ``study.scene`` (the scene name or TOML path, default
    ``lower_limb``).
``sim.<field>``
    :class:`~warpmuscle.sim.SimParams` fields (stiffnesses, damping, ...).
``sweep.<field>``
    :class:`~warpmuscle.sim.sweep.SweepSettings` fields (``integrator``, ``dt``, substeps, ...).
``scene.<dotted key>``
    overrides of the scene TOML (``scene.muscles.gem_r.n_fibres``, ``scene.builder.n_around``,
    ``scene.sweeps.hip_flexion.step_deg``), validated by the scene loader (:func:`check_scenes`).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import os
import tomllib
from dataclasses import dataclass
from pathlib import Path

from . import lines as L
from .errors import ConfigError, WarpMuscleError, suggest
from .paths import not_a_file
from .sim import SimParams
from .sim.sweep import SweepSettings

__all__ = ["StudyConfig", "RunSpec", "NAMESPACES", "param_keys", "parse_value", "parse_assignments",
           "normalize_param", "load_config_file", "read_toml", "flatten", "resolve", "identity", "digest",
           "check_scenes", "check_device", "short", "mesh_cache_dir"]

NAMESPACES = ("study", "sim", "sweep", "scene")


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
    #: the improved adaptive line (lines.AdaptiveSettings): how its via points are re-projected onto
    #: each frame's fibre-centroid line ("slices" or "nearest") and how closely it follows that line
    #: [mm] (0: the angle rules alone); docs/action_lines.md
    adaptive_reproject_along: str = "slices"
    adaptive_follow_within_mm: float = 1.0

    def adaptive(self) -> "L.AdaptiveSettings":
        """The improved adaptive line's settings of this run."""
        return L.AdaptiveSettings(thresholds_deg=tuple(self.thresholds_deg),
                                  reproject_along=self.adaptive_reproject_along,
                                  follow_within_mm=float(self.adaptive_follow_within_mm))

    def to_json(self) -> str:
        return json.dumps(dataclasses.asdict(self), sort_keys=True, default=str)


# ============================================================================ parameters

def _field_table():
    """{dotted key: (default, annotation)} of every study/sim/sweep parameter."""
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


def _model_ok(v):
    from .ladder import check_model  # the fibre-model ladder (issue 16)

    return check_model(v)


_CHECKS = {
    "sim.density": (_pos, "must be positive"),
    "sim.stiffness_frequency": (_pos, "must be positive (or none)"),
    "sim.stiffness_scale": (_pos, "must be positive"),
    "sim.surface_stiffness": (_nonneg, "must be >= 0"),
    "sim.bending_stiffness": (_nonneg, "must be >= 0"),
    "sim.anchor_stiffness": (_nonneg, "must be >= 0"),
    "sim.volume_stiffness": (_nonneg, "must be >= 0"),
    "sim.volume_frequency": (lambda v: v is None or v > 0, "must be positive (or none)"),
    "sim.global_damping": (_nonneg, "must be >= 0"),
    "sim.contact_margin": (_nonneg, "must be >= 0"),
    "sim.contact_band": (_nonneg, "must be >= 0"),
    "sim.fibre_pretension": (lambda v: 0 <= v < 1, "must be in [0, 1)"),
    "sim.tether_stiffness": (_nonneg, "must be >= 0 (0: no tethers)"),
    "sim.dt_scale": (_pos, "must be positive"),
    "sim.max_speed": (_pos, "must be positive"),
    "sim.gravity": (lambda v: len(v) == 3, "must be 3 numbers"),
    "sim.model": (_model_ok,
                  "must be path, kinematic, surface, full or auto[:tolerance_cm], or 'muscle=rung, ..., default'"),
    "sim.network_scaling": (lambda v: v in ("continuum", "particle"), "must be 'continuum' or 'particle'"),
    "sweep.integrator": (lambda v: v in ("semi_implicit", "xpbd"), "must be 'semi_implicit' or 'xpbd'"),
    "sweep.dt": (lambda v: v >= 1e-7, "must be positive and at least 1e-7 s (smaller steps underflow the damping "
                 "and the settle rates)"),
    "sweep.dt_bound_fraction": (lambda v: 0 <= v < 1, "must be in [0, 1) (0: off, 0.9: each world at 90% of its explicit stability bound)"),
    "sweep.mass_scaling": (lambda v: 0 < v <= 1, "must be in (0, 1] (the quantile of a world's particles' explicit "
                           "bounds its step is set by; 0.99: all but the stiffest 1%; 1: the physical masses)"),
    "sweep.warm_start_secant": (lambda v: 0 <= v <= 1, "must be in [0, 1] (0: off, 1: the full secant step)"),
    "sweep.min_substeps": (lambda v: v >= 1, "must be >= 1"),
    "sweep.max_substeps": (lambda v: v >= 1, "must be >= 1"),
    "sweep.settle_speed": (_pos, "must be positive"),
    "sweep.settle_fibres": (lambda v: v in ("rms", "max"), "must be 'rms' or 'max'"),
    "sweep.stability_bound": (lambda v: v in ("spectral", "gershgorin"), "must be 'spectral' or 'gershgorin'"),
    "sweep.direction": (lambda v: v in ("up", "down"), "must be 'up' (from the first angle) or 'down' (from the last)"),
    "sweep.ramp_fraction": (lambda v: 0 < v <= 1, "must be in (0, 1]"),
    "sweep.contact_interval": (lambda v: v >= 1, "must be >= 1"),
    "sweep.check_interval": (lambda v: v >= 1, "must be >= 1"),
    "sweep.xpbd_iterations": (lambda v: v >= 1, "must be >= 1"),
    "sweep.approach_step_deg": (_pos, "must be positive"),
    "study.thresholds_deg": (lambda v: len(v) > 0 and all(0 < t <= 180 for t in v), "must be angles in (0, 180] deg"),
    "study.muscles": (lambda v: len(v) > 0, "must name at least one muscle"),
    "study.sweeps": (lambda v: len(v) > 0, "must name at least one sweep"),
    "study.fd_step": (_pos, "must be positive"),
    "study.poly_degree": (_nonneg, "must be >= 0"),
    "study.device": (lambda v: v == "cpu" or v == "cuda" or (v.startswith("cuda:") and v[5:].isdigit()),
                     "must be 'cpu', 'cuda' or 'cuda:N'"),
    "study.seed": (lambda v: 0 <= v < 2 ** 63, "must be an integer in [0, 2^63)"),
    "study.scene": (lambda v: bool(v), "must name a scene"),
    "study.adaptive_reproject_along": (lambda v: v in ("slices", "nearest"), "must be 'slices' or 'nearest'"),
    "study.adaptive_follow_within_mm": (lambda v: math.isfinite(v) and v >= 0, "must be a length >= 0 [mm]"),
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
                raise ConfigError(f"{where}: expected KEY=VALUE, got {item!r}")
            value = parse_value(value)
        key = key.strip()
        flat = flatten(value, key) if isinstance(value, dict) else {key: value}  # key={a=1} is key.a=1
        for k, v in flat.items():
            out[k] = normalize_param(k, v, where)
    return out


def _bad(where, key, value, msg):
    return ConfigError(f"{where}: {key} = {value!r}: {msg}")


def normalize_param(key: str, value, where: str):
    """Check a parameter name (nearest suggestion when unknown) and coerce its value to the field's
    type, checking its range. Scene keys keep their TOML value (the scene loader validates them)."""
    ns, _, rest = key.partition(".")
    if ns == "scene":
        if not rest:
            raise ConfigError(f"{where}: '{key}' needs a scene TOML key after 'scene.' (e.g. "
                             "scene.muscles.gem_r.n_fibres)")
        return value
    table = _field_table()
    if key not in table:
        known = list(table) + ["scene.muscles.<muscle>.n_fibres", "scene.builder.n_around"]
        hint = suggest(key, known) or suggest(rest or ns, [k.split(".", 1)[1] for k in table])
        if ns not in NAMESPACES:
            hint = hint or f" (parameter names start with {', '.join(n + '.' for n in NAMESPACES)})"
        raise ConfigError(f"{where}: unknown parameter '{key}'{hint}")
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
        if "bool" in ann and isinstance(value, bool):  # a number or a switch (sweep.settle_leverage)
            return value
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise _bad(where, key, value, "must be a number or true/false" if "bool" in ann else "must be a number")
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


def flatten(d: dict, prefix: str = "") -> dict:
    out = {}
    for k, v in d.items():
        key = f"{prefix}.{k}" if prefix else str(k)
        if isinstance(v, dict):
            out.update(flatten(v, key))
        else:
            out[key] = v
    return out


def read_toml(path, what: str) -> tuple[dict, str]:
    p = Path(os.fspath(path))
    if not p.is_file():
        raise ConfigError(f"{p}: {not_a_file(p, what)}")
    try:
        raw = p.read_bytes()
    except OSError as exc:
        raise ConfigError(f"{p}: cannot read the {what}: {exc.strerror}") from None
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        line = raw[:exc.start].count(b"\n") + 1
        raise ConfigError(f"{p}: not UTF-8 text (byte {exc.start}, line {line}: {raw[exc.start:exc.start + 1]!r}); "
                          f"a {what} is TOML, which is UTF-8") from None
    try:
        return tomllib.loads(text), text
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{p}: not valid TOML: {exc}") from None
    except RecursionError:
        raise ConfigError(f"{p}: not valid TOML for warpmuscle: tables or arrays nested too deeply") from None


def load_config_file(path) -> dict:
    """A ``--config`` file: tables ``[study]``, ``[sim]``, ``[sweep]``, ``[scene...]`` (the same keys as
    ``--set``) -> {dotted key: value}. A ``[grid]`` or ``[[cells]]`` belongs to ``warpmuscle sweep``."""
    data, _ = read_toml(path, "config file")
    for k in data:
        if k in ("grid", "cells"):
            raise ConfigError(f"{path}: [{k}] describes a sweep; run it with `warpmuscle sweep {path}`")
        if k not in NAMESPACES:
            raise ConfigError(f"{path}: unknown table '{k}'{suggest(k, NAMESPACES)}; tables: {', '.join(NAMESPACES)}")
    return {k: normalize_param(k, v, f"{path} [{k.split('.')[0]}]") for k, v in flatten(data).items()}


# ============================================================================ one run

@dataclass(frozen=True)
class RunSpec:
    """One run resolved from dotted parameters: the scene, its overrides and the StudyConfig."""

    scene: str
    scene_overrides: dict
    config: StudyConfig
    params: dict  #: the explicit parameters it came from

    @property
    def identity(self) -> dict:
        return identity(self.scene, self.scene_overrides, self.config)


def identity(scene, overrides, config) -> dict:
    """What a run's numbers depend on: scene, overrides, the whole config except ``cache_dir``."""
    cfg = dataclasses.asdict(config)
    cfg.pop("cache_dir", None)  # where the cache is changes nothing
    return {"scene": str(scene), "scene_overrides": dict(sorted(overrides.items())), "config": cfg}


def digest(obj) -> str:
    """12 hex digits of the SHA-256 of ``obj`` as sorted JSON."""
    return hashlib.sha256(json.dumps(obj, sort_keys=True, default=str).encode()).hexdigest()[:12]


def resolve(params: dict, where: str = "parameters", base_dir=None) -> RunSpec:
    """A :class:`RunSpec` from normalized dotted parameters (``base_dir``: where a relative scene
    path in a sweep file is looked up)."""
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
        raise ConfigError(f"{where}: {shown}: {exc}") from None
    cfg = StudyConfig(**study, sim=SimParams().replace(**sim), sweep=settings)
    cfg = dataclasses.replace(cfg, thresholds_deg=tuple(float(t) for t in cfg.thresholds_deg))
    return RunSpec(scene=scene, scene_overrides=over, config=cfg, params=dict(params))


def short(params: dict) -> str:
    """``key=value, ...`` of some parameters (for messages)."""
    return ", ".join(f"{k}={_fmt(v)}" for k, v in params.items())


def _fmt(v):
    if isinstance(v, tuple):
        v = list(v)
    return json.dumps(v) if not isinstance(v, str) else v


def mesh_cache_dir(config):
    """The scene's mesh cache folder of a run's StudyConfig (what :func:`warpmuscle.study.run_study` uses)."""
    cache = getattr(config, "cache_dir", None)
    return os.path.join(cache, "meshes") if cache else None


def check_scenes(runs, labels=None) -> dict:
    """Load each distinct scene variant of ``runs`` (RunSpec-like: ``scene``, ``scene_overrides``,
    ``config``) once: unknown scenes, muscles, sweeps and scene keys fail here, before anything runs,
    with ``labels[k]`` (where the run came from) in the message. Returns {(scene, overrides JSON): Scene}."""
    from .scene import SceneError, load_scene

    for n, run in enumerate(runs):
        check_device(run.config.device, labels[n] if labels else "parameters")
    bases, done = {}, {}
    for n, run in enumerate(runs):
        where = labels[n] if labels else "parameters"
        if run.scene not in bases:
            try:
                bases[run.scene] = load_scene(run.scene, mesh_cache=mesh_cache_dir(run.config))
            except SceneError as exc:
                raise ConfigError(f"{where}: study.scene = {run.scene!r}: {exc}") from None
        base = bases[run.scene]
        over = run.scene_overrides
        for k in over:
            parts = k.split(".")
            if len(parts) >= 3 and parts[0] in ("muscles", "sweeps"):
                known = base.muscles if parts[0] == "muscles" else base.sweeps
                defines = ({"mesh", "generator"} if parts[0] == "muscles" else {"joint"})
                new = any(o.split(".")[:2] == parts[:2] and o.split(".")[2] in defines for o in over)
                if parts[1] not in known and not new:
                    what = "muscle" if parts[0] == "muscles" else "sweep"
                    raise ConfigError(f"{where}: scene.{k}: scene '{base.name}' has no {what} '{parts[1]}'"
                                      f"{suggest(parts[1], known)}")
        key = (run.scene, json.dumps(over, sort_keys=True, default=str))
        if key not in done:
            try:
                done[key] = load_scene(run.scene, over, mesh_cache=mesh_cache_dir(run.config)) if over else base
            except SceneError as exc:
                shown = ", ".join(f"scene.{k}={_fmt(v)}" for k, v in over.items())
                raise ConfigError(f"{where}: {shown}: {exc}") from None
        sc = done[key]
        cfg = run.config
        for m in cfg.muscles or ():
            if m not in sc.muscles:
                raise ConfigError(f"{where}: study.muscles: scene '{sc.name}' has no muscle '{m}'{suggest(m, sc.muscles)}")
        for s in cfg.sweeps or ():
            if s not in sc.sweeps:
                raise ConfigError(f"{where}: study.sweeps: scene '{sc.name}' has no sweep '{s}'{suggest(s, sc.sweeps)}")
    return done


def check_device(device: str, where: str = "parameters") -> None:
    """A CUDA device must exist before any work is done on it."""
    if not device.startswith("cuda"):
        return
    import warp as wp

    wp.config.quiet = True
    wp.init()
    count = wp.get_cuda_device_count()
    want = int(device[5:]) if device.startswith("cuda:") else 0
    if count == 0:
        raise ConfigError(f"{where}: study.device = {device!r}: this machine has no CUDA device Warp can use; "
                          "use --device cpu")
    if want >= count:
        raise ConfigError(f"{where}: study.device = {device!r}: this machine has {count} CUDA device(s) "
                          f"(cuda:0..cuda:{count - 1})")
