"""The bundled example muscle: a generated, curved fusiform muscle (no data file needed)."""

from __future__ import annotations

import numpy as np

from .geometry import fusiform_muscle
from .preprocess.mesh import Mesh, clean_mesh

__all__ = ["example_muscle", "EXAMPLE_ATTACHMENTS"]

#: Origin and insertion selections of the example muscle (its two ends, 6 mm deep).
EXAMPLE_ATTACHMENTS = {
    "origin": {"end": "max", "distance": 0.006, "axis": [0.0, 0.0, 1.0]},
    "insertion": {"end": "min", "distance": 0.006, "axis": [0.0, 0.0, 1.0]},
}


def example_muscle(n_around: int = 48, n_along: int = 96) -> Mesh:
    """A 24 cm fusiform muscle of 200 cm^3 bent in a gentle arc, like a rectus femoris.

    The origin is at the top (+z), the insertion at the bottom. The default resolution gives
    about 4.7k vertices; ``n_around=72, n_along=138`` gives about 10k.
    """
    path = np.array([[0.0, 0.0, 0.24], [0.012, 0.0, 0.16], [0.012, 0.004, 0.08], [0.0, 0.0, 0.0]])
    v, f = fusiform_muscle(path, volume=200e-6, n_around=n_around, n_along=n_along)
    return clean_mesh(v, f, units="m", name="example_fusiform", source="generated example muscle")
