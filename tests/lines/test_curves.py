"""Bezier curves and via-point lines (warpmuscle.lines.bezier, warpmuscle.lines.curves)."""

import numpy as np
import pytest

from warpmuscle import lines as L
from warpmuscle.kinematics import axis_angle_matrix
from warpmuscle.lines.bezier import _bezier_curve_lengths

from .helpers import DEG, hinge_kin, path_muscle, planar_rotation


def test_bezier_sampling_length_error_is_under_a_micrometre():
    """The chosen uniform sampling's length is within 1e-6 m of a 2^18-segment sampling, for curvy cubics and quadratics."""
    rng = np.random.default_rng(3)
    for d in (2, 3):
        ctrl = rng.normal(scale=0.08, size=(20, d + 1, 3))  # 20 strongly curved curves, ~10-30 cm long
        n = L.bezier_segments(ctrl, tol=1e-6)
        fine = _bezier_curve_lengths(ctrl, 1 << 18)
        err = np.abs(_bezier_curve_lengths(ctrl, n) - fine)
        assert err.max() < 1e-6, (d, n, err.max())
        assert n < (1 << 16)


def test_bezier_line_in_the_pipeline_meets_the_length_tolerance():
    """The quadratic and cubic lines of a sweep have lengths within 1e-6 m of a much finer sampling at every frame."""
    ang = np.linspace(0, 90, 31) * DEG
    kin = hinge_kin(ang)
    s = np.linspace(0, 1, 9)
    path = np.stack([-0.12 + 0.24 * s, 0.04 * np.sin(np.pi * s), 0 * s], -1)
    m = path_muscle(kin, path)
    lines, _ = L.compute_action_lines(kin, m, lines=["quadratic", "cubic"])
    for ln in lines.values():
        fine = _bezier_curve_lengths(ln.carriers[:, 0], 1 << 17)
        assert np.abs(ln.lengths[:, 0] - fine).max() < 1e-6


def test_bezier_fit_recovers_the_control_points_of_a_densely_sampled_bezier():
    """Points sampled at uneven parameters of a known quadratic / cubic are fitted back to its control
    points (within 0.05 mm: the path polyline's chords sag below the curve by under 2 um); a straight,
    evenly sampled path gives the straight line exactly."""
    rng = np.random.default_rng(1)
    u = np.sort(np.concatenate([[0.0, 1.0], rng.uniform(0.0, 1.0, 199)]))
    for P in (np.array([[0, 0, 0], [0.05, 0.06, 0.01], [0.15, 0.0, 0.02]]),
              np.array([[0, 0, 0], [0.04, 0.05, 0.0], [0.10, -0.03, 0.01], [0.16, 0.01, 0.0]])):
        X = L.bernstein_matrix(len(P) - 1, u) @ P
        got = L.fit_bezier_controls(X, len(P) - 1)
        np.testing.assert_array_equal(got[[0, -1]], X[[0, -1]])
        np.testing.assert_allclose(got, P, atol=5e-5)
    line = np.linspace([0.0, 0.0, 0.0], [0.1, 0.02, -0.03], 11)
    for d in (2, 3):
        np.testing.assert_allclose(L.bernstein_matrix(d, np.linspace(0, 1, 201)) @ L.fit_bezier_controls(line, d),
                                   np.linspace(line[0], line[-1], 201), atol=1e-9)
    # a path of too few points for the degree (here its two ends, away from the origin): the chord
    two = np.array([[0.3, 0.2, 0.1], [0.4, 0.25, 0.1]])
    for d in (2, 3):
        np.testing.assert_allclose(L.fit_bezier_controls(two, d), np.linspace(two[0], two[1], d + 1), atol=1e-12)


def test_bezier_fit_is_a_minimum_of_the_two_sided_distance_and_beats_the_chord_fit():
    """On a curved path of few uneven points, moving any free control point by 0.1 mm raises the
    two-sided residual (path -> curve plus curve -> path), and the fit is nearer the path than the
    least squares at chord-length parameters it starts from."""
    from warpmuscle.lines.bezier import _chord_least_squares

    rng = np.random.default_rng(4)
    s = np.sort(np.concatenate([[0.0, 1.0], rng.uniform(0.05, 0.95, 7)]))
    X = np.stack([0.2 * s, 0.05 * np.sin(2.5 * s) + 0.01 * s ** 3, 0.01 * np.cos(3 * s)], -1)
    for d in (2, 3):
        P = L.fit_bezier_controls(X, d)
        best = (L.bezier_path_residuals(P, X) ** 2).sum()
        assert best < (L.bezier_path_residuals(_chord_least_squares(X, d), X) ** 2).sum()
        for _ in range(20):
            Q = P.copy()
            Q[1:-1] += 1e-4 * rng.normal(size=(d - 1, 3))
            assert (L.bezier_path_residuals(Q, X) ** 2).sum() > best


def test_a_remembered_bezier_fit_is_handed_out_as_a_copy():
    """The fit is remembered per path (a study fits each rest path once); changing what one call
    returned changes neither the next call's answer nor the answer for an equal path."""
    X = np.asarray(_GEMELLUS_REST_PATH_MM) / 1e3
    a = L.fit_bezier_controls(X, 3)
    keep = a.copy()
    a[1:-1] += 1.0
    np.testing.assert_array_equal(L.fit_bezier_controls(X, 3), keep)
    np.testing.assert_array_equal(L.fit_bezier_controls(X.copy(), 3), keep)


def test_bezier_fit_rejects_a_bad_path_with_a_clear_error():
    """A path of the wrong shape, one point or a NaN, or degree 0, is a ParameterError naming the problem."""
    from warpmuscle.errors import ParameterError

    good = np.linspace([0.0, 0.0, 0.0], [0.1, 0.0, 0.0], 5)
    bad = good.copy()
    bad[2, 1] = np.nan
    for path, d in ((good[:, :2], 2), (good[:1], 2), (bad, 3), (good, 0)):
        with pytest.raises(ParameterError, match="Bezier"):
            L.fit_bezier_controls(path, d)


def test_bezier_control_points_are_fixed_in_the_nearer_bone():
    """Cubic control points: the first projects on the origin half of the rest path (ground), the second on the arm."""
    ang = np.linspace(0, 30, 7) * DEG
    kin = hinge_kin(ang)
    s = np.linspace(0, 1, 11)
    m = path_muscle(kin, np.stack([-0.1 + 0.2 * s, 0.03 * np.sin(np.pi * s), 0 * s], -1))
    lines, _ = L.compute_action_lines(kin, m, lines=["cubic", "quadratic"])
    np.testing.assert_array_equal(lines["cubic"].carrier_body[0, 0], [0, 0, 1, 1])
    # the arm's control point turns with the arm
    R = axis_angle_matrix([0, 0, 1.0], ang)
    np.testing.assert_allclose(lines["cubic"].carriers[:, 0, 2], R @ lines["cubic"].carriers[0, 0, 2], atol=1e-12)


def test_scene_via_points_are_fixed_in_their_bones_and_automatic_ones_at_thirds():
    """Scene via points move with their named bodies; automatic ones sit at 1/3 and 2/3 of the rest path."""
    ang = np.linspace(0, 40, 5) * DEG
    kin = hinge_kin(ang)
    s = np.linspace(0, 1, 7)
    path = np.stack([-0.1 + 0.2 * s, 0.03 * np.sin(np.pi * s), 0 * s], -1)
    m = path_muscle(kin, path)
    auto = L.compute_action_lines(kin, m, lines=["via_points"])[0]["via_points"]
    L0 = L.polyline_lengths(path)
    for j, frac in ((1, 1 / 3), (2, 2 / 3)):
        v = auto.carriers[0, 0, j]
        along = L.polyline_lengths(np.vstack([path[path[:, 0] < v[0]], v]))
        np.testing.assert_allclose(along / L0, frac, atol=1e-12)
    np.testing.assert_array_equal(auto.carrier_body[0, 0], [0, 0, 1, 1])
    m.via_points = [("ground", [-0.02, 0.03, 0.0]), ("arm", [0.03, 0.03, 0.0])]
    given = L.compute_action_lines(kin, m, lines=["via_points"])[0]["via_points"]
    np.testing.assert_allclose(given.carriers[:, 0, 1], np.broadcast_to([-0.02, 0.03, 0.0], (5, 3)), atol=1e-15)
    np.testing.assert_allclose(given.carriers[:, 0, 2], planar_rotation(np.array([0.03, 0.03, 0.0]), ang), atol=1e-15)


# ------------------------------------------------------------------------------------------
# adaptive line


def test_cross3_and_norm3_give_numpys_floats():
    """The lines' cheap cross product and norm equal np.cross and np.linalg.norm bit for bit."""
    from warpmuscle.lines.geometry import cross3, norm3

    rng = np.random.default_rng(11)
    for shape in [(3,), (1, 3), (7, 3), (4, 5, 3)]:
        a, b = rng.normal(size=shape), rng.normal(size=shape)
        np.testing.assert_array_equal(cross3(a, b), np.cross(a, b))
        np.testing.assert_array_equal(norm3(a), np.linalg.norm(a, axis=-1))
    a = rng.normal(size=(6, 3))[:, ::-1]  # a strided view
    np.testing.assert_array_equal(cross3(a, a[::-1]), np.cross(a, a[::-1]))


# The default scene's inferior gemellus: its rest fibre-centroid path (origin centroid, 4 slice
# centroids, insertion centroid) [mm, from the first point], as the quadratic and cubic lines fit it.
_GEMELLUS_REST_PATH_MM = [[0.0, 0.0, 0.0], [-4.07, -3.48, 0.02], [-13.13, -11.08, 0.08],
                          [-28.31, -31.18, -1.22], [-39.82, -41.92, 1.85], [-49.33, -45.31, 2.1]]


@pytest.mark.parametrize("degree", [2, 3])
def test_bezier_fit_of_a_real_rest_path_does_not_depend_on_the_iteration_cap(degree):
    """The quadratic and cubic lines' control points are a property of the rest path, not of how long
    the fit may run (the twelfth session's one-sided fit of this 6-point path ran its cubic control
    points from 1.9 / 2.6 cm off the path at 500 iterations to 21 / 96 cm at 50,000): ten times the
    evaluation budget gives the same control points, they stay within half the path's size of it,
    and the curve never leaves the path polyline by more than 3 mm (the quadratic 2.3 mm, the cubic 1.0;
    the one-sided fit 3.1 and 6.5 at 500 iterations, 14 and 46 at 5000)."""
    from warpmuscle.lines.bezier import _to_polyline

    X = np.asarray(_GEMELLUS_REST_PATH_MM) / 1e3
    a = L.fit_bezier_controls(X, degree, max_evaluations=2000)
    b = L.fit_bezier_controls(X, degree, max_evaluations=20000)
    assert np.abs(a - b).max() < 1e-9
    size = np.linalg.norm(X[-1] - X[0])
    assert all(np.linalg.norm(X - p, axis=1).min() < 0.5 * size for p in a[1:-1])
    curve = L.bernstein_matrix(degree, np.linspace(0, 1, 1001)) @ a
    assert np.linalg.norm(_to_polyline(curve, X), axis=1).max() < 3e-3
