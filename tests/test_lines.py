"""Action lines, moment arms and metrics (warpmuscle.lines): analytic cases first."""

import numpy as np
import pytest

from warpmuscle import lines as L
from warpmuscle.errors import ParameterError
from warpmuscle.kinematics import Body, Joint, Skeleton, axis_angle_matrix

DEG = np.pi / 180


# ------------------------------------------------------------------------------------------
# helpers: a hinge between a fixed "ground" and a rotating "arm"
# ------------------------------------------------------------------------------------------

def hinge_poses(axis=(0.0, 0.0, 1.0), centre=(0.0, 0.0, 0.0)):
    """poses(angles) of a fixed 'ground' and an 'arm' rotating about ``axis`` through ``centre``."""
    axis, c = np.asarray(axis, float), np.asarray(centre, float)

    def poses(a):
        a = np.atleast_1d(np.asarray(a, float))
        R = axis_angle_matrix(axis, a)
        return {"ground": (np.broadcast_to(np.eye(3), (len(a), 3, 3)), np.zeros((len(a), 3))),
                "arm": (R, c - R @ c)}
    return poses


def hinge_kin(angles, **kw):
    return L.Kinematics(np.asarray(angles, float), hinge_poses(**kw), joint="hinge")


def path_muscle(kin, path, n_fibres=1, spread=0.0, seed=0):
    """MuscleFrames whose rest fibre-centroid path is ``path`` (S, 3), at rest = frame-0 pose.

    Every node is fixed in the ground (arc fraction <= 0.5) or the arm, so the muscle moves rigidly
    piecewise; fibres are the path plus small constant offsets (zero at the ends).
    """
    path = np.asarray(path, float)
    S = len(path)
    rng = np.random.default_rng(seed)
    off = rng.normal(size=(n_fibres, 3)) * spread
    off -= off.mean(axis=0)
    w = np.sin(np.pi * np.linspace(0, 1, S))[:, None, None]
    rest_nodes = path[:, None, :] + w * off[None]
    R, t = kin.frame_stack(["ground", "arm"])
    Rr, tr = kin.rest_stack(["ground", "arm"])
    frac = L.arc_fractions(path)
    arm = frac > 0.5
    local = np.where(arm[:, None, None], (rest_nodes - tr[1]) @ Rr[1], rest_nodes)
    nodes = np.where(arm[None, :, None, None], np.einsum("fij,snj->fsni", R[1], local) + t[1][:, None, None],
                     rest_nodes[None])
    O0, I0 = path[0], path[-1]
    O = np.broadcast_to(O0, (kin.frames, 3)).copy()
    I = np.einsum("fij,j->fi", R[1], (I0 - tr[1]) @ Rr[1]) + t[1]
    return L.MuscleFrames("ground", "arm", O, I, nodes, O0, I0, rest_nodes,
                          contour_points=[nodes[:, k] for k in range(S)], template_centre=nodes.mean(axis=2),
                          name="test_muscle")


def planar_rotation(v, a):
    """Rotate (3,) v about z by angles a (F,): (F, 3)."""
    return np.einsum("fij,j->fi", axis_angle_matrix([0, 0, 1.0], a), v)


# ------------------------------------------------------------------------------------------
# analytic moment arms
# ------------------------------------------------------------------------------------------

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
    line = L._single(np.stack([np.broadcast_to(P, Q.shape), Q], axis=1), [0, 1], "straight", ["ground", "arm"])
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
    line = L._single(np.stack([np.broadcast_to(P, Q.shape), Q], axis=1), [0, 1], "straight", ["ground", "arm"])
    for r in (L.moment_arm_fixed_topology(line, kin)[:, 0], L.moment_arm_virtual_work(line, kin)[:, 0]):
        np.testing.assert_allclose(np.abs(r), d * sin, atol=1e-7)


def test_polyline_around_a_fixed_via_point_methods_agree():
    """Origin and via point on the ground, insertion on the arm: FD, fixed topology, virtual work agree to 1e-5 m."""
    ang = np.linspace(0, 90, 181) * DEG
    kin = hinge_kin(ang, centre=(0.0, 0.0, 0.0))
    O, V, I0 = np.array([-0.15, 0.0, 0.0]), np.array([-0.02, 0.03, 0.0]), np.array([0.12, 0.02, 0.0])
    I = planar_rotation(I0, ang)
    pts = np.stack([np.broadcast_to(O, I.shape), np.broadcast_to(V, I.shape), I], axis=1)
    line = L._single(pts, [0, 0, 1], "via", ["ground", "arm"])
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
# ------------------------------------------------------------------------------------------

def test_bezier_sampling_length_error_is_under_a_micrometre():
    """The chosen uniform sampling's length is within 1e-6 m of a 2^18-segment sampling, for curvy cubics and quadratics."""
    rng = np.random.default_rng(3)
    for d in (2, 3):
        ctrl = rng.normal(scale=0.08, size=(20, d + 1, 3))  # 20 strongly curved curves, ~10-30 cm long
        n = L.bezier_segments(ctrl, tol=1e-6)
        fine = L._bezier_curve_lengths(ctrl, 1 << 18)
        err = np.abs(L._bezier_curve_lengths(ctrl, n) - fine)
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
        fine = L._bezier_curve_lengths(ln.carriers[:, 0], 1 << 17)
        assert np.abs(ln.lengths[:, 0] - fine).max() < 1e-6


def test_bezier_fit_recovers_the_control_points_of_a_sampled_bezier():
    """Points sampled at uneven parameters of a known quadratic / cubic are fitted back to its control points (1e-7 m)."""
    rng = np.random.default_rng(1)
    u = np.sort(np.concatenate([[0.0, 1.0], rng.uniform(0.02, 0.98, 15)]))
    for P in (np.array([[0, 0, 0], [0.05, 0.06, 0.01], [0.15, 0.0, 0.02]]),
              np.array([[0, 0, 0], [0.04, 0.05, 0.0], [0.10, -0.03, 0.01], [0.16, 0.01, 0.0]])):
        X = L.bernstein_matrix(len(P) - 1, u) @ P
        np.testing.assert_allclose(L.fit_bezier_controls(X, len(P) - 1), P, atol=1e-7)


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
# ------------------------------------------------------------------------------------------

def angle_at(a, p, b):
    """Angle [rad] at p between p->a and p->b."""
    u, v = a - p, b - p
    return np.arccos(np.clip(u @ v / np.linalg.norm(u) / np.linalg.norm(v), -1, 1))


def test_nearly_straight_via_point_merges_with_its_neighbour_at_their_midpoint():
    """A via point at 178 deg merges with the next one into their midpoint, on the origin-side point's bone."""
    O, I = np.array([-0.1, 0.0, 0]), np.array([0.1, 0.0, 0])
    v2 = np.array([0.0, 0.03, 0])
    v1 = 0.5 * (O + v2) + np.array([0.0, 0.0004, 0])   # almost on the line O -> v2
    v3 = np.array([0.05, 0.0, 0])
    W = np.stack([v1, v2, v3])
    ang = L.via_point_angles(O, W, I)
    assert ang[0] > 175 * DEG and 5 * DEG < ang[1] < 175 * DEG
    out = L.apply_adaptive_rules(W, [0, 1, 1], ang, O, I, 20 * DEG)
    assert out["merges"] >= 1 and out["splits"] == 0
    np.testing.assert_allclose(out["world"][0], 0.5 * (v1 + v2), atol=1e-15)
    assert out["body"][0] == 0          # bones differ: the origin-side one's bone
    np.testing.assert_allclose(out["start"][0], L.via_point_angles(O, out["world"], I)[0])
    # the last via point merges with the previous one
    W = np.stack([np.array([-0.03, 0.04, 0]), np.array([0.05, 0.02, 0]), np.array([0.075, 0.01, 0])])
    ang = L.via_point_angles(O, W, I)
    assert ang[2] > 175 * DEG and (ang[:2] < 175 * DEG).all()
    out = L.apply_adaptive_rules(W, [0, 1, 1], ang, O, I, 20 * DEG)
    assert len(out["world"]) == 2
    np.testing.assert_allclose(out["world"][1], 0.5 * (W[1] + W[2]), atol=1e-15)
    assert out["body"][1] == 1


def test_lone_straight_via_point_is_kept():
    """A single via point has no via-point neighbour and is not merged away."""
    O, I = np.array([-0.1, 0.0, 0]), np.array([0.1, 0.0, 0])
    out = L.apply_adaptive_rules([[0.0, 1e-5, 0]], [0], [np.pi], O, I, 5 * DEG)
    assert len(out["world"]) == 1 and out["merges"] == 0


def test_angle_change_over_threshold_splits_at_segment_midpoints_on_the_same_bone():
    """In a sweep, a via point whose angle moved more than T is replaced by its segments' midpoints on its own bone."""
    ang = np.array([0.0, 12.0]) * DEG
    kin = hinge_kin(ang)
    path = np.array([[-0.1, 0, 0], [-0.05, 0.05, 0], [0.05, 0.05, 0], [0.1, 0, 0]])  # two 90-deg corners
    m = path_muscle(kin, path)
    res = L.adaptive_lines(kin, m, L.AdaptiveSettings(thresholds_deg=(5,)))
    ln = res.lines["adaptive_5deg"]
    np.testing.assert_array_equal(ln.carrier_body[0, 0, :4], [0, 0, 1, 1])  # first half ground, second half arm
    np.testing.assert_array_equal(res.via_point_count[0], [2, 4])
    assert res.splits[0, 1] == 2 and res.merges[0, 1] == 0
    # frame 1: via points on the ground stay, those on the arm turned by 12 deg
    O, I = m.origin_centroid[1], m.insertion_centroid[1]
    v1 = path[1]
    v2 = planar_rotation(path[2], ang[1:])[0]
    m2 = 0.5 * (v1 + v2)  # rules apply one at a time from the origin: v2's prev is then m2, not v1
    expect = np.stack([0.5 * (O + v1), m2, 0.5 * (m2 + v2), 0.5 * (v2 + I)])
    pts = ln.carriers[1, 0, 1:5]
    np.testing.assert_allclose(pts, expect, atol=1e-15)
    np.testing.assert_array_equal(ln.carrier_body[1, 0, 1:5], [0, 0, 1, 1])


def test_split_compares_with_the_starting_angle_not_the_previous_frame():
    """Per-frame changes stay under T; the split comes at the first frame where the change since creation exceeds T."""
    ang = np.arange(0, 20.01, 0.5) * DEG
    kin = hinge_kin(ang)
    path = np.array([[-0.1, 0, 0], [-0.02, 0.04, 0], [0.1, 0, 0]])  # one via point, on the ground
    m = path_muscle(kin, path)
    T = 3.0
    res = L.adaptive_lines(kin, m, L.AdaptiveSettings(thresholds_deg=(T,)))
    I = m.insertion_centroid
    a = np.array([angle_at(path[0], path[1], I[f]) for f in range(kin.frames)])
    assert np.abs(np.diff(a)).max() < T * DEG
    expected = int(np.flatnonzero(np.abs(a - a[0]) > T * DEG)[0])
    first = int(np.flatnonzero(res.splits[0])[0])
    assert first == expected > 1
    assert (res.via_point_count[0, :first] == 1).all() and res.via_point_count[0, first] == 2


def test_split_then_merge_regains_the_original_line():
    """A mild corner split into near-straight children merges back: the via point, bone and line are regained."""
    O, I = np.array([-0.1, 0.0, 0]), np.array([0.1, 0.0, 0])
    p = np.array([0.0, 0.1 * np.tan(4 * DEG), 0])     # 8-deg turn: angle 172 deg
    cur = L.via_point_angles(O, p[None], I)[0]
    assert abs(cur - 172 * DEG) < 1e-9
    start = [cur - 10 * DEG]                            # it was sharper when created: change 10 > T = 5
    local = {}

    def to_local(x, b):
        local["p"] = x.copy()
        return x - 1.0                                  # any invertible map of this frame's bone
    out = L.apply_adaptive_rules(p[None], [1], start, O, I, 5 * DEG, split_parents={}, to_local=to_local,
                                 to_world=lambda x, b: x + 1.0)
    assert out["splits"] == 1 and out["merges"] == 1    # split, then the children (176 deg) merged
    np.testing.assert_allclose(out["world"], p[None], atol=1e-15)
    np.testing.assert_array_equal(out["body"], [1])
    np.testing.assert_allclose(out["start"], [cur])     # re-created now: no further split
    np.testing.assert_allclose(L.polyline_lengths(np.vstack([O, out["world"], I])),
                               L.polyline_lengths(np.vstack([O, p, I])), atol=1e-15)
    # the thesis' midpoint merge regains the via-point count and bone, at (A + 2p + B) / 4
    out = L.apply_adaptive_rules(p[None], [1], start, O, I, 5 * DEG)
    assert out["splits"] == 1 and out["merges"] == 1
    np.testing.assert_allclose(out["world"], ((O + 2 * p + I) / 4)[None], atol=1e-15)
    np.testing.assert_array_equal(out["body"], [1])


def test_split_then_merge_in_a_sweep_restores_the_bone_fixed_point():
    """Over a sweep: a split at frame 1, its children merge at frame 2; the split point comes back in its bone."""
    O0, I0 = np.array([-0.1, 0.0, 0]), np.array([0.1, 0.0, 0])
    p = np.array([-0.03, 0.02, 0])                    # on the ground (first half by arc length)
    ang = np.array([0.0, 8.0, 10.0]) * DEG            # frame 1: angle at p changes by ~6 deg > T
    kin = hinge_kin(ang)                              # frame 2: the child next to the arm turns < 5 deg
    m = path_muscle(kin, np.stack([O0, p, I0]))
    for restore in (True, False):
        res = L.adaptive_lines(kin, m, L.AdaptiveSettings(thresholds_deg=(4,), merge_restores_split=restore))
        np.testing.assert_array_equal(res.splits[0], [0, 1, 0])
        np.testing.assert_array_equal(res.merges[0], [0, 0, 1])
        np.testing.assert_array_equal(res.via_point_count[0], [1, 2, 1])
        ln = res.lines["adaptive_4deg"]
        assert ln.carrier_body[2, 0, 1] == 0          # the bone is regained either way
        I1 = m.insertion_centroid[1]
        want = p if restore else (O0 + 2 * p + I1) / 4  # exact / thesis midpoint of the two children
        np.testing.assert_allclose(ln.carriers[2, 0, 1], want, atol=1e-15)


def test_via_point_blow_up_is_capped_and_flagged():
    """With merging switched off and T = 0.5 deg, splits pile up to max_via_points; the run stops growing and flags it."""
    ang = np.arange(0, 60.01, 1.0) * DEG
    kin = hinge_kin(ang)
    path = np.array([[-0.1, 0, 0], [-0.04, 0.03, 0], [0.04, 0.03, 0], [0.1, 0, 0]])
    m = path_muscle(kin, path)
    s = L.AdaptiveSettings(thresholds_deg=(0.5, 30), merge_below_deg=0.0, merge_above_deg=180.0, max_via_points=20)
    res = L.adaptive_lines(kin, m, s)
    assert res.blown_up.tolist() == [True, False]
    assert res.via_point_count.max() <= 20 and res.via_point_count[0].max() == 20
    assert 0 < res.blowup_frame[0] < kin.frames - 1 and res.blowup_frame[1] == -1
    assert res.lines["adaptive_0.5deg"].info["blown_up"]
    # frozen after the blow-up: the count stays put
    assert (res.via_point_count[0, res.blowup_frame[0]:] == 20).all()
    # the per-frame rule cap flags too
    out = L.apply_adaptive_rules(path[1:3], [0, 1], [0.0, 0.0], path[0], path[3], 1 * DEG, max_ops=1)
    assert out["blown_up"] and out["ops"] == 1


def test_all_thresholds_in_one_pass_equal_separate_runs():
    """Thresholds batched in one pass over the frames give the same via points as one run per threshold."""
    ang = np.arange(0, 60.01, 1.0) * DEG
    kin = hinge_kin(ang)
    s = np.linspace(0, 1, 8)
    m = path_muscle(kin, np.stack([-0.1 + 0.2 * s, 0.05 * np.sin(np.pi * s) + 0.01 * np.sin(5 * s), 0 * s], -1))
    both = L.adaptive_lines(kin, m, L.AdaptiveSettings(thresholds_deg=(2, 7)))
    for k, T in enumerate((2, 7)):
        one = L.adaptive_lines(kin, m, L.AdaptiveSettings(thresholds_deg=(T,)))
        np.testing.assert_array_equal(both.via_point_count[k], one.via_point_count[0])
        a, b = both.lines[f"adaptive_{T}deg"], one.lines[f"adaptive_{T}deg"]
        np.testing.assert_array_equal(a.carriers, b.carriers)
    assert (np.diff(both.via_point_count, axis=1) != 0).any()  # topology does change in this sweep


def test_fixed_topology_and_virtual_work_stay_smooth_where_fd_spikes():
    """When the adaptive line changes topology mid-sweep, FD jumps by over 10x the largest jump of the other two."""
    ang = np.arange(0, 60.01, 0.5) * DEG
    kin = hinge_kin(ang)
    path = np.array([[-0.10, 0, 0], [-0.04, 0.03, 0], [0.04, 0.03, 0], [0.10, 0, 0]])
    m = path_muscle(kin, path)
    res = L.adaptive_lines(kin, m, L.AdaptiveSettings(thresholds_deg=(3,)))
    ln = res.lines["adaptive_3deg"]
    changes = np.flatnonzero(np.diff(res.via_point_count[0]))
    assert len(changes) >= 3 and 0 < changes[0] < kin.frames - 2
    fd = L.moment_arm_fd(ln.lengths, ang)[:, 0]
    ft = L.moment_arm_fixed_topology(ln, kin)[:, 0]
    vw = L.moment_arm_virtual_work(ln, kin)[:, 0]
    np.testing.assert_allclose(ft, vw, atol=1e-8)
    jump = lambda r: np.abs(np.diff(r)).max()
    assert jump(fd) > 10 * jump(vw) and jump(fd) > 10 * jump(ft)
    # a split on the ground side leaves the crossing segment's line unchanged: no jump at all there
    split_only = np.flatnonzero((res.splits[0] > 0) & (res.merges[0] == 0))
    assert len(split_only)
    smooth = np.abs(np.diff(vw))[split_only - 1]
    assert smooth.max() < 5e-4 and jump(fd) > 5e-3


# ------------------------------------------------------------------------------------------
# whole muscle
# ------------------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def analysis():
    """A bent muscle of 16 fibres over a 0..80 deg hinge sweep, every line, method and threshold."""
    ang = np.arange(0, 80.01, 1.0) * DEG
    kin = hinge_kin(ang, centre=(0.03, -0.02, 0.0))  # off-centre: arm nodes never sweep through ground nodes
    s = np.linspace(0, 1, 8)  # arc fractions stay well away from 0.5: attachment never flips
    path = np.stack([-0.12 + 0.24 * s, 0.03 * np.sin(np.pi * s), 0 * s], -1)
    m = path_muscle(kin, path, n_fibres=16, spread=0.003)
    return kin, m, L.analyse_muscle(kin, m)


def test_every_line_type_is_computed_with_the_right_shapes(analysis):
    """All line types and adaptive thresholds exist; lengths are (F, B) with B = n_fibres for the fibres."""
    kin, m, an = analysis
    names = list(L.LINE_TYPES) + [f"adaptive_{T}deg" for T in L.DEFAULT_THRESHOLDS_DEG]
    assert list(an.lines) == names
    for name, ln in an.lines.items():
        assert ln.lengths.shape == (kin.frames, 16 if name == "fibres" else 1)
        for meth in L.MOMENT_ARM_METHODS:
            assert an.moment_arms[name][meth].shape == ln.lengths.shape
    assert an.adaptive.via_point_count.shape == (len(L.DEFAULT_THRESHOLDS_DEG), kin.frames)
    assert (an.adaptive.via_point_count[:, 0] == m.slices - 2).all()


def test_rigidly_moving_lines_give_the_same_moment_arm_by_all_methods(analysis):
    """Lines whose points move with their bones (all but adaptive here) agree across FD, fixed topology and virtual work."""
    kin, m, an = analysis
    for name in L.LINE_TYPES:
        d = an.moment_arms[name]
        np.testing.assert_allclose(d["fixed_topology"], d["virtual_work"], atol=1e-8)
        np.testing.assert_allclose(d["fd"], d["virtual_work"], atol=1e-4)  # FD error O(dq^2), dq = 1 deg


def test_batched_fibres_equal_one_fibre_at_a_time(analysis):
    """The fibres' batched moment arms equal those of each fibre as its own line."""
    kin, m, an = analysis
    fib = an.lines["fibres"]
    for j in (0, 7, 15):
        one = L.ActionLine("one", fib.carriers[:, j:j + 1], fib.carrier_body[:, j:j + 1], fib.body_names)
        np.testing.assert_allclose(L.moment_arm_virtual_work(one, kin)[:, 0], an.moment_arms["fibres"]["virtual_work"][:, j],
                                   atol=1e-15)


def test_table_has_the_columns_and_one_row_per_line_and_method(analysis):
    """The metrics table has the required columns, in cm, for every non-reference line and method."""
    kin, m, an = analysis
    rows = an.table()
    cols = {"muscle", "joint", "line", "method", "rms_cm", "std_cm", "in_range", "max_jump_cm"}
    assert all(cols <= set(r) for r in rows)
    assert len(rows) == (len(an.lines) - 1) * len(L.MOMENT_ARM_METHODS)
    r = next(r for r in rows if r["line"] == "straight" and r["method"] == "virtual_work")
    ref = L.line_metrics(an.moment_arms["straight"]["virtual_work"][:, 0], an.moment_arms["fibres"]["virtual_work"])
    assert r["muscle"] == "test_muscle" and r["joint"] == "hinge"
    np.testing.assert_allclose(r["rms_cm"], 100 * ref["rms"])
    assert "max_via_points" in next(r for r in rows if r["line"].startswith("adaptive"))


# ------------------------------------------------------------------------------------------
# metrics, smoothing and sign
# ------------------------------------------------------------------------------------------

def test_metrics_on_synthetic_data():
    """Known errors give the known RMS, std, sum-form RMS, in-range fraction and max jump."""
    F = 10
    base = np.linspace(0.01, 0.02, F)
    fibres = base[:, None] + np.array([-0.002, 0.0, 0.002])       # mean = base, range +-2 mm
    err = np.array([0.001, -0.001] * 5)                            # +-1 mm: rms 1 mm, std 1 mm
    err[3] = 0.004                                                 # one frame out of range
    line = base + err
    m = L.line_metrics(line, fibres)
    np.testing.assert_allclose(m["rms"], np.sqrt(np.mean(err ** 2)), rtol=1e-12)
    np.testing.assert_allclose(m["std"], np.std(err), rtol=1e-12)
    np.testing.assert_allclose(m["rms_sum"], np.sqrt(np.sum(err ** 2)), rtol=1e-12)
    np.testing.assert_allclose(m["rms_sum"], np.sqrt(F) * m["rms"], rtol=1e-12)
    assert m["in_range"] == pytest.approx(0.9)
    np.testing.assert_allclose(m["max_jump"], np.abs(np.diff(line)).max(), rtol=1e-12)
    np.testing.assert_allclose(m["max_jump"], (0.004 - 0.001) + (base[3] - base[2]), rtol=1e-12)
    # constant error: rms = offset, std = 0
    m = L.line_metrics(base + 0.003, fibres)
    np.testing.assert_allclose([m["rms"], m["std"], m["in_range"]], [0.003, 0.0, 0.0], atol=1e-15)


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


def test_kinematics_reports_an_unknown_body():
    """A line on a body the poses do not give fails with the body's name."""
    kin = hinge_kin([0.0, 0.1])
    with pytest.raises(ParameterError, match="femur"):
        kin.frame_stack(["ground", "femur"])
