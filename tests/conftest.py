"""Shared fixtures: generated analytic meshes and the real meshes of ../shared/data."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

from warpmuscle.geometry import bent_tube, capsule
from warpmuscle.preprocess import clean_mesh

ROOT = Path(__file__).resolve().parents[1]
SHARED_DATA = Path(os.environ.get("WARPMUSCLE_SHARED_DATA", ROOT.parent / "shared" / "data"))


def shared_file(*parts) -> Path:
    """Path of a file in ../shared/data, or skip the test with the reason."""
    p = SHARED_DATA.joinpath(*parts)
    if not p.exists():
        pytest.skip(f"real mesh {p} is absent (../shared/data is not available here)")
    return p


@pytest.fixture(scope="session")
def capsule_mesh():
    """A capsule of radius 1 cm: a 10 cm cylinder along z with hemispherical caps."""
    v, f = capsule(length=0.10, radius=0.01, n_around=32, n_along=60, n_cap=8)
    return clean_mesh(v, f, units="m", name="capsule")


@pytest.fixture(scope="session")
def capsule_areas(capsule_mesh):
    """Origin = the bottom cap (z < -5 cm), insertion = the top cap (z > 5 cm)."""
    z = capsule_mesh.vertices[:, 2]
    return np.flatnonzero(z < -0.05 - 1e-9), np.flatnonzero(z > 0.05 + 1e-9)


@pytest.fixture(scope="session")
def bent_mesh():
    """A quarter torus segment: tube radius 1 cm on an arc of radius 6 cm, capped."""
    v, f = bent_tube(bend_radius=0.06, angle=np.pi / 2, radius=0.01, n_around=24, n_along=60)
    return clean_mesh(v, f, units="m", name="bent_tube")


@pytest.fixture(scope="session")
def bent_areas(bent_mesh):
    """Origin: vertices beyond the arc's start (y < 0); insertion: beyond its end (x < 0)."""
    v = bent_mesh.vertices
    return np.flatnonzero(v[:, 1] < -1e-9), np.flatnonzero(v[:, 0] < -1e-9)
