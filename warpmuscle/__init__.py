"""warpmuscle: batched musculoskeletal simulation with NVIDIA Warp.

Muscle surface meshes become fibres (harmonic field, contours, template morphing), fibres and
surfaces are simulated as mass-spring systems against moving bones, and every kind of action line
is measured against the fibres' moment arms.
"""

__version__ = "0.1.0"

from .errors import WarpMuscleError
from .examples import example_muscle
from .preprocess import (
    Mesh,
    MuscleFibres,
    PreprocessParams,
    clean_mesh,
    load_mesh,
    load_preprocessed,
    preprocess,
    preprocess_ids,
    save_preprocessed,
)

def _check_path(value, what: str, fn: str, optional: bool = False) -> None:
    from .paths import check_path_arg

    check_path_arg(value, fn, what, optional=optional)


def load_scene(name_or_path, overrides=None):
    """Load a bundled scene by name (``"lower_limb"``) or a scene TOML by path (see :mod:`warpmuscle.scene`)."""
    from .errors import ParameterError
    from .scene import load_scene as _load

    _check_path(name_or_path, "the scene (a bundled name or a .toml path)", "load_scene")
    if overrides is not None and not isinstance(overrides, dict):
        raise ParameterError(f"load_scene: overrides must be a dict of scene TOML keys, got {type(overrides).__name__}")
    return _load(name_or_path, overrides)


def run(scene="lower_limb", output=None, config=None, *, quiet=True, fresh=False, workers=1, **config_changes):
    """Run the whole study on a scene; returns a :class:`warpmuscle.study.StudyResult`.

    ``config`` is a :class:`warpmuscle.config.StudyConfig`; keyword arguments change its fields
    (``muscles=("psoas_r",)``, ``thresholds_deg=(3, 10)``...). With ``output`` the result is written
    there as ``warpmuscle run`` writes it (the same function: locked, resumable per sweep; an
    existing run file of another run is replaced only with ``fresh=True``; ``workers`` > 1 spreads
    the sweeps over processes, which needs the usual ``if __name__ == "__main__":`` guard).
    ``result.moment_arms(muscle, sweep, line)`` gives angles [rad] and moment arms [m] (OpenSim sign
    r = -dL/dq).
    """
    import dataclasses

    from .config import StudyConfig, _field_table, check_device, normalize_param
    from .errors import ConfigError, ParameterError, suggest
    from .scene import Scene
    from .sim import SimParams
    from .sim.sweep import SweepSettings
    from .study import run_study, run_to_file

    if not isinstance(scene, Scene):
        _check_path(scene, "scene (a bundled name, a .toml path or a loaded Scene)", "warpmuscle.run")
    _check_path(output, "output", "warpmuscle.run", optional=True)
    if config is not None and not isinstance(config, StudyConfig):
        raise ParameterError(f"warpmuscle.run: config must be a StudyConfig, got {type(config).__name__}")
    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
        raise ParameterError(f"warpmuscle.run: workers must be an integer >= 1, got {workers!r}")
    # keyword changes are checked as `warpmuscle run --set study.KEY=...` checks them
    table, changes = _field_table(), {}
    for k, v in config_changes.items():
        if k in ("sim", "sweep"):
            want = SimParams if k == "sim" else SweepSettings
            if not isinstance(v, want):
                raise ParameterError(f"warpmuscle.run: {k} must be a {want.__name__}, got {type(v).__name__}")
            changes[k] = v
        elif f"study.{k}" in table and k != "scene":
            changes[k] = normalize_param(f"study.{k}", v, "warpmuscle.run")
        else:
            fields = [f.name for f in dataclasses.fields(StudyConfig)]
            raise ConfigError(f"warpmuscle.run: unknown keyword '{k}'{suggest(k, fields)} (StudyConfig fields: "
                              f"{', '.join(fields)}; sim and sweep parameters go in sim=SimParams(...), "
                              "sweep=SweepSettings(...))")
    cfg = dataclasses.replace(config or StudyConfig(), **changes)
    check_device(cfg.device, "warpmuscle.run")
    if output is None:
        return run_study(scene, cfg, progress=not quiet)
    return run_to_file(scene, cfg, output, fresh=fresh, progress=not quiet, workers=workers)


def sweep(spec_or_path, output, workers: int = 1, scheduler=None, quiet: bool = True, *, overrides=None,
          fresh: bool = False, command=None):
    """Run a parameter sweep into ``output``; see :func:`warpmuscle.grid.sweep` (docs/sweeps.md)."""
    from .errors import ParameterError
    from .grid import sweep as _sweep

    if not isinstance(spec_or_path, dict):
        _check_path(spec_or_path, "the sweep (a sweep TOML path or a dict of its tables)", "warpmuscle.sweep")
    _check_path(output, "output", "warpmuscle.sweep")
    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
        raise ParameterError(f"warpmuscle.sweep: workers must be an integer >= 1, got {workers!r}")

    return _sweep(spec_or_path, output, workers, scheduler, quiet, overrides=overrides, fresh=fresh, command=command)


__all__ = [
    "__version__",
    "load_scene",
    "run",
    "sweep",
    "WarpMuscleError",
    "Mesh",
    "MuscleFibres",
    "PreprocessParams",
    "clean_mesh",
    "example_muscle",
    "load_mesh",
    "load_preprocessed",
    "preprocess",
    "preprocess_ids",
    "save_preprocessed",
]
