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

__all__ = [
    "__version__",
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
