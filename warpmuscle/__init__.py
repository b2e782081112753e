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

def load_scene(name_or_path, overrides=None):
    """Load a bundled scene by name (``"lower_limb"``) or a scene TOML by path (see :mod:`warpmuscle.scene`)."""
    from .scene import load_scene as _load

    return _load(name_or_path, overrides)


def run(scene="lower_limb", output=None, config=None, *, quiet=True, **config_changes):
    """Run the whole study on a scene; returns a :class:`warpmuscle.study.StudyResult`.

    ``config`` is a :class:`warpmuscle.config.StudyConfig`; keyword arguments change its fields
    (``muscles=("psoas_r",)``, ``thresholds_deg=(3, 10)``...). With ``output`` the result is written
    there as ``warpmuscle run`` writes it (the same function: locked, resumable per sweep).
    ``result.moment_arms(muscle, sweep, line)`` gives angles [rad] and moment arms [m] (OpenSim sign
    r = -dL/dq).
    """
    import dataclasses

    from .config import StudyConfig
    from .study import run_study, run_to_file

    cfg = dataclasses.replace(config or StudyConfig(), **config_changes)
    if output is None:
        return run_study(scene, cfg, progress=not quiet)
    return run_to_file(scene, cfg, output, progress=not quiet)


def sweep(spec_or_path, output, workers: int = 1, scheduler=None, quiet: bool = True, *, overrides=None,
          fresh: bool = False, command=None):
    """Run a parameter sweep into ``output``; see :func:`warpmuscle.grid.sweep` (docs/sweeps.md)."""
    from .grid import sweep as _sweep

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
