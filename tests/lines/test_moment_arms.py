"""Moment arms (warpmuscle.lines.moment_arms): analytic cases first."""

import numpy as np

from warpmuscle import lines as L
from warpmuscle.kinematics import Body, Joint, Skeleton, axis_angle_matrix
from warpmuscle.lines.curves import _single

from .helpers import DEG, hinge_kin, hinge_poses, path_muscle, planar_rotation


def test_straight_line_moment_arm_is_the_perpendicular_distance_to_the_axis():
    """Straight line ground->arm about a hinge: all three methods give r = -a.((Q-c) x e), |r| = distance, 1e-6 m."""
    c = np.array([0.01, -0.02, 0.0])
    skel = Skeleton([Body("ground"), Body("arm", parent="ground")],
                    [Joint("hinge", "arm", axis=[0, 0, 1.0], anchor=c)])
    ang = np.linspace(-30, 60, 301) * DEG
    kin = L.Kinematics(ang, lambda a: skel.poses({"hinge": a}), joint="hinge")
    P = np.array([-0.12, 0.03, 0.02])          # on the ground
    Q0 = np.array([0.10, 0.015, 0.02])         # on the arm (same z: the line is perpendicular to the axis)
    Q = planar_rotation(Q0 - c, ang) + c
    e = (Q - P) / np.linalg.norm(Q - P, axis=1, keepdims=True)
    r_exact = -np.cross(Q - c, e)[:, 2]
    dist = np.abs(np.cross(c - P, e)[:, 2])     # perpendicular distance from the axis to the line
    np.testing.assert_allclose(np.abs(r_exact), dist, atol=1e-12)
    line = _single(np.stack([np.broadcast_to(P, Q.shape), Q], axis=1), [0, 1], "straight", ["ground", "arm"])
    for r in (L.moment_arm_fd(line.lengths, ang)[:, 0], L.moment_arm_fixed_topology(line, kin)[:, 0],
              L.moment_arm_virtual_work(line, kin)[:, 0]):
        np.testing.assert_allclose(r, r_exact, atol=1e-6)
    assert (r_exact > 0.01).all()  # a real lever arm, not a trivially small one


def test_oblique_straight_line_moment_arm_is_distance_times_sine():
    """A line skew to the axis: r equals the common-perpendicular distance times sin(line, axis), 1e-7 m."""
    ang = np.linspace(0, 40, 81) * DEG
    kin = hinge_kin(ang)
    P = np.array([-0.1, 0.02, -0.03])
    Q = planar_rotation(np.array([0.09, 0.01, 0.04]), ang)
    e = (Q - P) / np.linalg.norm(Q - P, axis=1, keepdims=True)
    a = np.array([0, 0, 1.0])
    n = np.cross(a, e)
    d = np.abs((P * n).sum(1)) / np.linalg.norm(n, axis=1)  # distance between the axis and the line
    sin = np.linalg.norm(n, axis=1)
    line = _single(np.stack([np.broadcast_to(P, Q.shape), Q], axis=1), [0, 1], "straight", ["ground", "arm"])
    for r in (L.moment_arm_fixed_topology(line, kin)[:, 0], L.moment_arm_virtual_work(line, kin)[:, 0]):
        np.testing.assert_allclose(np.abs(r), d * sin, atol=1e-7)


def test_polyline_around_a_fixed_via_point_methods_agree():
    """Origin and via point on the ground, insertion on the arm: FD, fixed topology, virtual work agree to 1e-5 m."""
    ang = np.linspace(0, 90, 181) * DEG
    kin = hinge_kin(ang, centre=(0.0, 0.0, 0.0))
    O, V, I0 = np.array([-0.15, 0.0, 0.0]), np.array([-0.02, 0.03, 0.0]), np.array([0.12, 0.02, 0.0])
    I = planar_rotation(I0, ang)
    pts = np.stack([np.broadcast_to(O, I.shape), np.broadcast_to(V, I.shape), I], axis=1)
    line = _single(pts, [0, 0, 1], "via", ["ground", "arm"])
    fd = L.moment_arm_fd(line.lengths, ang)[:, 0]
    ft = L.moment_arm_fixed_topology(line, kin)[:, 0]
    vw = L.moment_arm_virtual_work(line, kin)[:, 0]
    np.testing.assert_allclose(fd, vw, atol=1e-5)
    np.testing.assert_allclose(ft, vw, atol=1e-8)
    # only the crossing segment V -> I acts on the arm: r = -z.(I x e_VI)
    e = (I - V) / np.linalg.norm(I - V, axis=1, keepdims=True)
    np.testing.assert_allclose(vw, -np.cross(I, e)[:, 2], atol=1e-9)


def test_analytic_pose_derivative_matches_finite_difference_pose_derivative():
    """Virtual work with an analytic dR/dq, dt/dq equals the default central-difference one to 1e-9 m."""
    ang = np.linspace(0, 50, 26) * DEG
    c = np.array([0.0, 0.01, 0.0])

    def deriv(a):
        K = np.array([[0, -1.0, 0], [1.0, 0, 0], [0, 0, 0]])
        R = axis_angle_matrix([0, 0, 1.0], a)
        dR = K @ R
        return {"ground": (np.zeros((len(a), 3, 3)), np.zeros((len(a), 3))), "arm": (dR, -dR @ c)}

    k1 = hinge_kin(ang, centre=c)
    k2 = L.Kinematics(ang, hinge_poses(centre=c), pose_derivatives=deriv)
    m = path_muscle(k1, [[-0.1, 0, 0], [-0.03, 0.02, 0], [0.03, 0.02, 0], [0.1, 0, 0]], n_fibres=4, spread=0.003)
    lines, _ = L.compute_action_lines(k1, m, lines=["fibres", "cubic"])
    for ln in lines.values():
        np.testing.assert_allclose(L.moment_arm_virtual_work(ln, k1), L.moment_arm_virtual_work(ln, k2), atol=1e-9)


# ------------------------------------------------------------------------------------------
# Bezier curves


def test_smooth_poly_reproduces_a_quartic_and_skips_nan_frames():
    """A 4th-degree polynomial is fitted exactly (1e-12); NaN frames are left out of the fit."""
    a = np.linspace(-30, 95, 60) * DEG
    y = 0.01 + 0.02 * a - 0.01 * a ** 2 + 0.003 * a ** 3 - 0.001 * a ** 4
    Y = np.stack([y, 2 * y], axis=1)
    Y[5, 1] = np.nan
    out = L.smooth_poly(Y, a, 4)
    np.testing.assert_allclose(out[:, 0], y, atol=1e-12)
    np.testing.assert_allclose(out[:, 1], 2 * y, atol=1e-12)


def test_sign_convention_is_opensims():
    """Lengthening with the angle gives a negative moment arm (r = -dL/dq), and the constant says so."""
    a = np.linspace(0, 1, 11)
    np.testing.assert_allclose(L.moment_arm_fd(0.1 + 0.02 * a, a), -0.02, atol=1e-15)
    assert "-dL/dq" in L.SIGN_CONVENTION
