"""Contour matching (eq. 4-5) and mean value coordinate morphing (eq. 6)."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from warpmuscle.errors import ContourError
from warpmuscle.preprocess import arc_parameters, match_contour, mean_value_coordinates, morph_points
from warpmuscle.preprocess.morph import points_in_polygon
from warpmuscle.preprocess.templates import SQUARE


def _on_square_boundary(p, tol=1e-12):
    x, y = p[:, 0], p[:, 1]
    inside = (x > -tol) & (x < 1 + tol) & (y > -tol) & (y < 1 + tol)
    edge = (np.abs(x) < tol) | (np.abs(x - 1) < tol) | (np.abs(y) < tol) | (np.abs(y - 1) < tol)
    return inside & edge


def test_arc_parameters_of_a_square():
    """Eq. 4 on a unit square: 0, 1/4, 1/2, 3/4."""
    np.testing.assert_allclose(arc_parameters(SQUARE), [0, 0.25, 0.5, 0.75])


def test_matching_a_subdivided_square_to_the_template_is_exact():
    """A contour that is the template square with extra points maps every point onto itself."""
    t = np.linspace(0, 4, 17)[:-1]
    pts = np.array([SQUARE[int(k)] + (k % 1) * (SQUARE[(int(k) + 1) % 4] - SQUARE[int(k)]) for k in t])
    m = match_contour(pts, SQUARE)
    np.testing.assert_array_equal(m.corners, [0, 4, 8, 12])
    np.testing.assert_allclose(m.template_points, pts, atol=1e-12)


def test_corners_snap_to_the_nearest_parameter():
    """Each corner Q_j is matched to the closer (in eq. 4 parameter) of the two contour vertices
    around tQ_j."""
    rng = np.random.default_rng(4)
    for _ in range(20):
        a = np.sort(rng.uniform(0, 2 * np.pi, 13))
        a -= a[0]
        contour = np.stack([np.cos(a), np.sin(a)], axis=1)
        m = match_contour(contour, SQUARE)
        np.testing.assert_allclose(m.template_points[m.corners], SQUARE)
        for j in range(1, 4):
            gap = np.abs(m.t_contour - m.t_template[j])
            assert gap[m.corners[j]] <= np.sort(gap)[0] + 1e-12


@settings(max_examples=60, deadline=None)
@given(st.lists(st.floats(0.05, 5.0), min_size=4, max_size=40))
def test_matching_is_monotone_and_on_the_template(seglens):
    """For any spacing of contour points, partners lie on the template boundary, corners are
    distinct and increasing, and partners advance around the template in order."""
    seg = np.asarray(seglens)
    ang = 2 * np.pi * np.concatenate([[0], np.cumsum(seg[:-1])]) / seg.sum()
    contour = np.stack([np.cos(ang), np.sin(ang)], axis=1)
    m = match_contour(contour, SQUARE)
    assert (np.diff(m.corners) > 0).all() and m.corners[0] == 0 and m.corners[-1] < len(contour)
    assert _on_square_boundary(m.template_points).all()
    tq = np.array([_square_param(p) for p in m.template_points])
    assert (np.diff(tq) >= -1e-12).all()


def _square_param(p):
    x, y = p
    if abs(y) < 1e-12:
        return 0.25 * x
    if abs(x - 1) < 1e-12:
        return 0.25 + 0.25 * y
    if abs(y - 1) < 1e-12:
        return 0.5 + 0.25 * (1 - x)
    return 0.75 + 0.25 * (1 - y)


def test_matching_needs_enough_points():
    """A three-point contour cannot match four corners."""
    with pytest.raises(ContourError, match="subdivide"):
        match_contour(np.eye(3)[:, :2], SQUARE)


CONCAVE = np.array([[0, 0], [2, 0], [2, 2], [1, 0.8], [0, 2]], float)


@pytest.mark.parametrize("poly", [SQUARE, CONCAVE], ids=["square", "concave"])
def test_mvc_partition_of_unity_and_linear_precision(poly):
    """Mean value coordinates sum to one and reproduce the point (Hormann & Floater 2006)."""
    rng = np.random.default_rng(1)
    pts = rng.uniform(poly.min(axis=0), poly.max(axis=0), size=(200, 2))
    pts = pts[points_in_polygon(poly, pts)]
    lam = mean_value_coordinates(poly, pts)
    np.testing.assert_allclose(lam.sum(axis=1), 1, atol=1e-12)
    np.testing.assert_allclose(lam @ poly, pts, atol=1e-12)


def test_mvc_on_vertices_and_edges():
    """On a vertex the weight is 1 there; on an edge it is the linear interpolation."""
    lam = mean_value_coordinates(SQUARE, np.array([[1.0, 0.0], [0.5, 0.0], [1.0, 0.25]]))
    np.testing.assert_allclose(lam[0], [0, 1, 0, 0])
    np.testing.assert_allclose(lam[1], [0.5, 0.5, 0, 0])
    np.testing.assert_allclose(lam[2], [0, 0.75, 0.25, 0])


def test_morph_into_a_moved_scaled_square_is_exact():
    """Morphing into the template square scaled by 3, rotated and moved in 3D maps every fibre point
    by the same similarity (eq. 6 with the eq. 5 correspondences)."""
    t = np.linspace(0, 4, 21)[:-1]
    q = np.array([SQUARE[int(k)] + (k % 1) * (SQUARE[(int(k) + 1) % 4] - SQUARE[int(k)]) for k in t])
    c, s = np.cos(0.4), np.sin(0.4)
    R = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]) @ np.array([[1, 0, 0], [0, 0, -1], [0, 1, 0]])

    def similarity(uv):
        return (3 * np.column_stack([uv, np.zeros(len(uv))])) @ R.T + [0.1, -0.2, 0.3]

    P = similarity(q)
    m = match_contour(P, SQUARE)
    x = np.random.default_rng(2).uniform(0.05, 0.95, size=(50, 2))
    F = morph_points(mean_value_coordinates(m.template_points, x), P)
    np.testing.assert_allclose(F, similarity(x), atol=1e-12)


def test_points_in_polygon():
    """Even-odd test on the concave polygon: the notch is outside."""
    inside = points_in_polygon(CONCAVE, np.array([[0.5, 0.5], [1.0, 1.5], [1.5, 0.5]]))
    np.testing.assert_array_equal(inside, [True, False, True])
