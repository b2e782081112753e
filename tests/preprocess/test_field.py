"""Harmonic field (eq. 1-3): analytic behaviour on a capsule, robustness, extrema."""

import numpy as np
import pytest

from warpmuscle.errors import FieldError
from warpmuscle.preprocess import clean_mesh, cotangent_weights, edge_topology, harmonic_field
from warpmuscle.geometry import capsule


def test_capsule_field_is_monotone_and_linear_along_the_axis(capsule_mesh, capsule_areas):
    """Between the caps the field is a linear function of z (the analytic solution), within 1%."""
    o, i = capsule_areas
    fld = harmonic_field(capsule_mesh, o, i, 1.0, 2.0)
    z = capsule_mesh.vertices[:, 2]
    mid = np.abs(z) < 0.04
    # rings of the cylinder: the field is constant around each ring and increases with z
    zs = np.unique(np.round(z[mid], 9))
    means = np.array([fld.values[mid][np.isclose(z[mid], zz)].mean() for zz in zs])
    assert (np.diff(means) > 0).all()
    fit = np.polyfit(z[mid], fld.values[mid], 1)
    resid = fld.values[mid] - np.polyval(fit, z[mid])
    assert np.abs(resid).max() < 0.01 * (fld.k_max - fld.k_min)
    assert len(fld.interior_extrema) == 0


def test_field_respects_dirichlet_values_and_bounds(capsule_mesh, capsule_areas):
    """u = k_min on the origin, k_max on the insertion, and k_min < u < k_max elsewhere."""
    o, i = capsule_areas
    fld = harmonic_field(capsule_mesh, o, i, 1.0, 5.0)
    np.testing.assert_array_equal(fld.values[o], 1.0)
    np.testing.assert_array_equal(fld.values[i], 5.0)
    free = np.setdiff1d(np.arange(capsule_mesh.vertex_count), np.concatenate([o, i]))
    assert (fld.values[free] > 1.0).all() and (fld.values[free] < 5.0).all()


def test_bent_tube_has_no_interior_extrema(bent_mesh, bent_areas):
    """On a torus segment the field has no interior local extrema."""
    fld = harmonic_field(bent_mesh, *bent_areas)
    assert len(fld.interior_extrema) == 0


def test_obtuse_and_degenerate_triangles_do_not_break_the_field(capsule_mesh, capsule_areas):
    """Vertices jittered into obtuse triangles plus near-slivers: clamped weights stay positive,
    the solve succeeds and the maximum principle holds."""
    rng = np.random.default_rng(0)
    v = capsule_mesh.vertices + rng.normal(scale=0.0015, size=capsule_mesh.vertices.shape)
    # collapse one vertex almost onto its neighbour: slivers with huge cotangents
    f = capsule_mesh.faces
    v[f[100, 0]] = v[f[100, 1]] + 1e-9
    m = clean_mesh(v, f, units="m", name="jittered")
    o, i = capsule_areas
    _, r, clamped = cotangent_weights(m.vertices, m.faces)
    assert (r > 0).all() and clamped > 0
    fld = harmonic_field(m, o, i)
    assert np.isfinite(fld.values).all()
    assert len(fld.interior_extrema) == 0
    _, r_raw, _ = cotangent_weights(m.vertices, m.faces, scheme="cotan")
    assert (r_raw < 0).any()  # the unclamped thesis weights would be negative here


def test_uniform_weights_and_bad_arguments(capsule_mesh, capsule_areas):
    """The graph Laplacian also works; bad k values and schemes are refused."""
    o, i = capsule_areas
    fld = harmonic_field(capsule_mesh, o, i, weights="uniform")
    assert len(fld.interior_extrema) == 0
    with pytest.raises(FieldError, match="k_max"):
        harmonic_field(capsule_mesh, o, i, 2.0, 1.0)
    with pytest.raises(FieldError, match="unknown weight scheme"):
        harmonic_field(capsule_mesh, o, i, weights="magic")


def test_cotangent_weights_of_an_equilateral_mesh():
    """Interior edges of a regular triangulation get r = cot(60 deg) = 1/sqrt(3)."""
    v, f = capsule(n_around=6, n_along=2)
    edges, fe, _ = edge_topology(f)
    tri = np.array([[0, 0, 0], [1, 0, 0], [0.5, np.sqrt(3) / 2, 0], [1.5, np.sqrt(3) / 2, 0]])
    ft = np.array([[0, 1, 2], [1, 3, 2]])
    e, r, _ = cotangent_weights(tri, ft)
    shared = np.flatnonzero((e == [1, 2]).all(axis=1))[0]
    np.testing.assert_allclose(r[shared], 1 / np.sqrt(3), rtol=1e-12)
    outer = np.flatnonzero((e == [0, 1]).all(axis=1))[0]
    np.testing.assert_allclose(r[outer], 0.5 / np.sqrt(3), rtol=1e-12)
