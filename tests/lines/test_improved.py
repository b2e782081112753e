"""The improved adaptive line (warpmuscle.lines.improved): nearest-bone via points, symmetric rules,
the approach from rest, and moment arms that do not jump at a topology change."""

import numpy as np
import pytest

from warpmuscle import lines as L

from .helpers import DEG, box_mesh, hinge_kin, path_muscle

# a hinge about z through the origin: ground bone on the left (x < -5 mm), arm bone on the right
BONES = {"ground": box_mesh([-0.15, -0.03, -0.01], [-0.005, 0.0, 0.01]),
         "arm": box_mesh([0.005, -0.03, -0.01], [0.15, 0.0, 0.01])}


def bony_muscle(kin, path):
    m = path_muscle(kin, path)
    m.bones = BONES
    return m


@pytest.mark.parametrize("to_neighbour", [True, False])
def test_merge_gives_the_merged_point_the_nearer_bone_and_the_moment_arm_stays_continuous(to_neighbour):
    """A ground via point becomes straight as the arm turns and merges with the arm via point: the thesis
    puts the midpoint on the ground (origin side), the improved line on the arm, whose surface is nearer
    (at the arm point's place by default, at the midpoint with ``merge_to_neighbour=False``). The
    improved line's moment arm (FD of the topology-continuous length, and fixed topology) changes by
    under 4 mm at the merge (the two lines differ by the 5-deg bend the merge removes: measured 1.5-3.7
    mm); the thesis line's FD jumps by over 20 times that, and its midpoint on the wrong bone turns the
    moment arm's trend (over 1 cm off by the end)."""
    O, I = np.array([-0.1, 0.02, 0.0]), np.array([0.1, 0.02, 0.0])
    v2 = np.array([0.08, 0.03, 0.0])                   # on the arm
    v1 = 0.5 * (O + v2) + np.array([0.0, 0.008, 0.0])  # on the ground, above the line O -> v2
    ang = np.arange(0.0, 20.01, 0.5) * DEG
    kin = hinge_kin(ang)
    m = bony_muscle(kin, np.stack([O, v1, v2, I]))
    # no splits: merges only (and no points added to follow the centroid line: the rules alone)
    s = L.AdaptiveSettings(thresholds_deg=(90,), merge_to_neighbour=to_neighbour, follow_within_mm=0.0)
    imp = L.adaptive_lines(kin, m, s).lines["adaptive_90deg"]
    th = L.adaptive_lines_thesis(kin, m, s).lines["adaptive_thesis_90deg"]
    count = imp.info["via_point_count"]
    assert count[0] == 2 and count[-1] == 1
    f = int(np.flatnonzero(count == 1)[0])              # the merge frame
    assert 2 < f < kin.frames - 2
    np.testing.assert_array_equal(th.info["via_point_count"], count)  # same rules, same frame
    names = imp.body_names
    assert names[imp.carrier_body[0, 0, 1]] == "ground" and names[imp.carrier_body[0, 0, 2]] == "arm"
    assert names[imp.carrier_body[f, 0, 1]] == "arm"    # merged point: the nearer surface
    assert th.body_names[th.carrier_body[f, 0, 1]] == "ground"  # thesis: the origin-side point's bone
    ma = L.compute_moment_arms({"i": imp, "t": th}, kin, methods=("fd", "fixed_topology"))
    smooth = lambda r: np.abs(np.diff(r[:, 0], 2)).max()  # second difference: jumps, not slopes
    for meth in ("fd", "fixed_topology"):
        assert smooth(ma["i"][meth]) < 4e-3, meth
    assert smooth(ma["t"]["fd"]) > 20 * max(smooth(ma["i"]["fd"]), smooth(ma["i"]["fixed_topology"]))
    assert abs(ma["t"]["fixed_topology"][-1, 0] - ma["i"]["fixed_topology"][-1, 0]) > 0.01
    # the raw length does jump at the merge; the continuous length does not
    assert abs(np.diff(imp.lengths[:, 0])[f - 1]) > 10 * abs(np.diff(imp.fd_lengths[:, 0])[f - 1] -
                                                             np.diff(imp.fd_lengths[:, 0])[f - 2])


@pytest.mark.parametrize("to_neighbour", [False, True])
def test_improved_rules_are_symmetric_under_reversing_the_line(to_neighbour):
    """Reversing the line (origin <-> insertion, via points reversed) gives the reversed result, with
    the merged point at the pair's midpoint or at the neighbour's place (the improved line's default)."""
    rng = np.random.default_rng(2)
    s = np.linspace(0, 1, 9)[1:-1]
    W = np.stack([-0.1 + 0.2 * s, 0.03 * np.sin(np.pi * s) + rng.normal(scale=0.003, size=7), 0 * s], -1)
    W[3] = 0.45 * W[2] + 0.55 * W[4]                   # one straight point in the middle
    O, I = np.array([-0.1, 0, 0.0]), np.array([0.1, 0, 0.0])
    start = L.via_point_angles(O, W, I) + rng.normal(scale=4 * DEG, size=7)
    near = lambda p: (np.asarray(p)[:, 0] > 0).astype(int)
    a = L.apply_improved_rules(W, near(W), start, O, I, 3 * DEG, near, merge_to_neighbour=to_neighbour)
    b = L.apply_improved_rules(W[::-1], near(W[::-1]), start[::-1], I, O, 3 * DEG, near,
                               merge_to_neighbour=to_neighbour)
    assert a["merges"] >= 1 and a["splits"] >= 1
    np.testing.assert_allclose(a["world"], b["world"][::-1], atol=1e-15)
    np.testing.assert_array_equal(a["body"], b["body"][::-1])
    # the thesis rules are not symmetric here (first rule from the origin, origin-side bone)
    c = L.apply_adaptive_rules(W, near(W), start, O, I, 3 * DEG)
    d = L.apply_adaptive_rules(W[::-1], near(W[::-1]), start[::-1], I, O, 3 * DEG)
    assert len(c["world"]) != len(d["world"]) or not np.allclose(c["world"], d["world"][::-1])


def test_rules_run_through_the_approach_from_rest():
    """A nearly straight muscle (angles 177-179 deg) and a sweep starting 40 deg from rest: the thesis line
    skips the rules at frame 0, so every merge due lands at frame 1; the improved line applies them from
    the rest pose on (reported at frame 0), and frame 1 gets at most one rule."""
    s = np.linspace(0, 1, 9)
    path = np.stack([-0.1 + 0.2 * s, 0.02 + 0.004 * np.sin(np.pi * s), 0 * s], -1)
    ang = np.arange(40.0, 60.01, 2.0) * DEG
    kin = hinge_kin(ang)
    m = bony_muscle(kin, path)
    st = L.AdaptiveSettings(thresholds_deg=(3,), follow_within_mm=0.0)  # the angle rules alone
    th = L.adaptive_lines_thesis(kin, m, st)
    imp = L.adaptive_lines(kin, m, st)
    assert th.merges[0, 0] == 0 and th.merges[0, 1] >= 3
    assert imp.merges[0, 0] >= 3 and imp.merges[0, 1] + imp.splits[0, 1] <= 1
    # with from_rest=False the improved line starts at frame 0 like the thesis line
    late = L.adaptive_lines(kin, m, L.AdaptiveSettings(thresholds_deg=(3,), from_rest=False, follow_within_mm=0.0))
    assert late.merges[0, 0] == 0 and late.merges[0, 1] >= 3


def _hinged_arch():
    """A hinge swept 0..30 deg and an arched muscle across it, (kin, muscle, slice parameter s)."""
    kin = hinge_kin(np.arange(0.0, 30.01, 2.0) * DEG)
    s = np.linspace(0, 1, 9)
    return kin, bony_muscle(kin, np.stack([-0.1 + 0.2 * s, 0.02 + 0.02 * np.sin(np.pi * s), 0 * s], -1)), s


def _assert_via_points_on_the_centroid_line(kin, m, res, name="adaptive_4deg"):
    from warpmuscle.lines.geometry import distance_to_polyline

    ln = res.lines[name]
    for f in range(kin.frames):
        n = res.via_point_count[0, f]
        line = np.concatenate([m.origin_centroid[f][None], m.fibre_nodes[f].mean(axis=1)[1:-1],
                               m.insertion_centroid[f][None]])
        assert distance_to_polyline(line, ln.carriers[f, 0, 1:n + 1]).max() < 1e-12
    return ln


def test_reprojection_keeps_via_points_on_the_centroid_line_with_their_bones():
    """With reproject=True every via point, new ones included, lies on that frame's fibre-centroid line."""
    kin, m, _ = _hinged_arch()
    res = L.adaptive_lines(kin, m, L.AdaptiveSettings(thresholds_deg=(4,), reproject=True))
    assert _assert_via_points_on_the_centroid_line(kin, m, res).info["reprojected"]


def test_slice_parameters_put_a_point_between_the_same_two_points_of_a_moved_line():
    """closest_parameters / points_at_parameters: a point found on a polyline keeps its place between
    the same two vertices when the polyline moves (the "slices" re-projection), where the nearest
    point of the moved line would slide along it."""
    from warpmuscle.lines.geometry import closest_parameters, closest_points_on_polyline, points_at_parameters

    line = np.array([[0.0, 0, 0], [1.0, 0, 0], [2.0, 0, 0], [3.0, 0, 0]])
    q = np.array([[0.25, 0.1, 0], [1.5, -0.2, 0], [2.9, 0, 0]])
    u = closest_parameters(line, q)
    np.testing.assert_allclose(u, [0.25, 1.5, 2.9])
    bent = line.copy()
    bent[2] = [2.0, 1.0, 0.0]  # the third vertex lifted
    p = points_at_parameters(bent, u)
    np.testing.assert_allclose(p[1], 0.5 * (bent[1] + bent[2]))  # half way between vertices 1 and 2
    assert np.linalg.norm(closest_points_on_polyline(bent, points_at_parameters(line, u))[1] - p[1]) > 0.1
    # order is kept (running maximum) and the ends are clamped
    np.testing.assert_allclose(closest_parameters(line, np.array([[2.0, 0, 0], [1.0, 0, 0]])), [2.0, 2.0])
    np.testing.assert_allclose(points_at_parameters(line, [-1.0, 5.0]), line[[0, -1]])


def test_slices_reprojection_follows_the_line_and_stays_on_it():
    """reproject_along = "slices": every via point lies on each frame's fibre-centroid line too, and
    an unknown choice is refused by name."""
    kin, m, s = _hinged_arch()
    # the belly bulges and slides towards the arm as the joint turns (not rigid with either bone)
    f = np.linspace(0, 1, kin.frames)[:, None, None]
    bulge = np.sin(np.pi * s)[None, :, None] * f
    m.fibre_nodes = m.fibre_nodes + (bulge * np.array([0.01, 0.008, 0.0]))[:, :, None, :]
    res = L.adaptive_lines(kin, m, L.AdaptiveSettings(thresholds_deg=(4,), reproject_along="slices", follow_within_mm=0.0))
    ln = _assert_via_points_on_the_centroid_line(kin, m, res)
    # ...and is not the nearest-point re-projection: the points ride with the line's vertices
    near = L.adaptive_lines(kin, m, L.AdaptiveSettings(thresholds_deg=(4,), reproject_along="nearest",
                                                       follow_within_mm=0.0)).lines["adaptive_4deg"]
    assert not np.allclose(near.carriers, ln.carriers, equal_nan=True)
    from warpmuscle.errors import ParameterError

    with pytest.raises(ParameterError, match="reproject_along"):
        L.AdaptiveSettings(reproject_along="closest")


def test_improved_line_needs_bones():
    """Without MuscleFrames.bones the improved line is skipped by the analysis and refused when asked."""
    import pytest

    from warpmuscle.errors import ParameterError

    kin = hinge_kin(np.arange(0, 10.01, 5) * DEG)
    m = path_muscle(kin, [[-0.1, 0, 0], [0, 0.02, 0], [0.1, 0, 0]])
    with pytest.raises(ParameterError, match="bones"):
        L.adaptive_lines(kin, m)
    lines, res = L.compute_action_lines(kin, m)
    assert res["adaptive"] is None and res["adaptive_thesis"] is not None
    assert not any(L.adaptive_threshold(n) and not L.adaptive_threshold(n)[1] for n in lines)


def test_bends_larger_than_the_threshold_are_kept():
    """An arc whose seven via points bend by 2 deg each: at a 1-deg threshold the improved line keeps
    every one (a point is nearly straight only under min(5 deg, T)) and follows the arc, where the
    thesis's fixed 5-deg straight limit merges them down (and a split of a point bent by between T
    and 5 deg would be merged again at the next pose)."""
    ang = np.arange(0.0, 10.01, 2.0) * DEG
    kin = hinge_kin(ang)
    turn = (np.arange(8) - 3.5) * 2.0 * DEG  # the directions of the 8 segments: 2 deg apart
    steps = 0.025 * np.stack([np.cos(turn), np.sin(turn), 0 * turn], -1)
    path = np.array([-0.1, 0.02, 0.0]) + np.concatenate([np.zeros((1, 3)), np.cumsum(steps, axis=0)])
    assert np.allclose(180 - np.degrees(L.via_point_angles(path[0], path[1:-1], path[-1])), 2.0)
    m = bony_muscle(kin, path)
    new = L.adaptive_lines(kin, m, L.AdaptiveSettings(thresholds_deg=(1,), follow_within_mm=0.0)).lines["adaptive_1deg"]
    old = L.adaptive_lines(kin, m, L.AdaptiveSettings(thresholds_deg=(1,), straight_within_threshold=False,
                                                      follow_within_mm=0.0)
                           ).lines["adaptive_1deg"]
    assert new.info["via_point_count"][0] == 7
    assert old.info["via_point_count"].max() < 7
    arc = L.polyline_lengths(np.concatenate([m.origin_centroid[0][None], m.fibre_nodes[0].mean(axis=1)[1:-1],
                                             m.insertion_centroid[0][None]]))
    assert abs(new.lengths[0, 0] - arc) < 0.1 * abs(old.lengths[0, 0] - arc)


def test_a_merge_keeps_the_neighbour_on_its_bend():
    """Two via points: one nearly straight, one at a 20-deg bend near the insertion (a split's two
    children on the biceps femoris at the knee). Merging them at their midpoint (the thesis) moves the
    one point left off the bend; at the neighbour's place (default) it stays on it, and the line keeps
    the bent path's length."""
    O, I = np.array([-0.1, 0.0, 0.0]), np.array([0.1, 0.0, 0.0])
    bend = np.array([0.06, 0.02, 0.0])
    straight = O + 0.4 * (bend - O)  # on the segment O -> bend: angle 180 deg
    W = np.stack([straight, bend])
    start = L.via_point_angles(O, W, I)
    near = lambda p: np.zeros(len(p), int)  # noqa: E731
    out = {}
    for mtn in (True, False):
        out[mtn] = L.apply_improved_rules(W, np.zeros(2, int), start, O, I, 1 * DEG, near,
                                          merge_above=np.pi - 1 * DEG, merge_to_neighbour=mtn)
        assert out[mtn]["merges"] == 1 and len(out[mtn]["world"]) == 1
    np.testing.assert_allclose(out[True]["world"][0], bend)
    assert np.linalg.norm(out[False]["world"][0] - bend) > 0.02
    path = L.polyline_lengths(np.stack([O, bend, I]))
    length = lambda w: L.polyline_lengths(np.concatenate([O[None], w, I[None]]))  # noqa: E731
    assert abs(length(out[True]["world"]) - path) < 1e-12 < abs(length(out[False]["world"]) - path)


def test_follow_line_adds_centroid_points_until_every_segment_is_within_the_tolerance():
    """follow_line (the improved line's ``follow_within_mm``): a quarter circle of 40 vertices with
    one via point kept where it is (its bone and starting angle too); the points added are vertices
    of the line, each in the bone the rule gives, and afterwards no vertex of the line is farther
    than the tolerance from the via-point line; a tolerance the arc never exceeds adds nothing, and
    the via-point cap holds."""
    from warpmuscle.lines.geometry import distance_to_polyline
    from warpmuscle.lines.improved import follow_line

    phi = np.linspace(0, np.pi / 2, 40)
    line = 0.1 * np.stack([np.cos(phi), np.sin(phi), 0 * phi], -1)
    world, body, start = line[[30]], np.array([7]), np.array([1.234])
    near = lambda p: np.full(len(p), 3)  # noqa: E731
    for tol in (1e-3, 2e-4):
        w, b, st, added = follow_line(line, world, body, start, tol, near, 1000)
        assert added == len(w) - 1 > 0
        k = int(np.flatnonzero(np.all(w == line[30], axis=1))[0])  # the kept point, in its place
        assert b[k] == 7 and st[k] == 1.234 and (np.delete(b, k) == 3).all()
        assert min(np.linalg.norm(line - p, axis=1).min() for p in w) < 1e-15  # vertices of the line
        u = [int(np.argmin(np.linalg.norm(line - p, axis=1))) for p in w]
        assert u == sorted(u)  # in order along the line
        poly = np.concatenate([line[:1], w, line[-1:]])
        assert distance_to_polyline(poly, line).max() <= tol
        np.testing.assert_allclose(np.delete(st, k), np.delete(L.via_point_angles(line[0], w, line[-1]), k))
    sag = 0.1 * (1 - np.cos(phi[30] / 2))  # the most the arc strays from the chord origin -> kept point
    w, b, st, added = follow_line(line, world, body, start, 1.01 * sag, near, 1000)
    assert added == 0 and np.array_equal(w, world) and np.array_equal(b, body)
    w, _, _, added = follow_line(line, world, body, start, 1e-6, near, 5)
    assert len(w) == 5 and added == 4


def test_the_improved_line_follows_the_centroid_line_within_the_tolerance():
    """With ``follow_within_mm`` (default 1 mm) the improved line's via points at every frame leave no
    fibre-centroid point more than that from the line they make, where the angle rules alone leave
    the arched muscle's bend cut by more (and the moment arm then follows the centroid line's)."""
    from warpmuscle.lines.geometry import distance_to_polyline

    kin, m, _ = _hinged_arch()
    out = {}
    for tol in (0.0, 1.0):
        res = L.adaptive_lines(kin, m, L.AdaptiveSettings(thresholds_deg=(20,), follow_within_mm=tol))
        ln, worst = res.lines["adaptive_20deg"], 0.0
        for f in range(kin.frames):
            n = res.via_point_count[0, f]
            line = np.concatenate([m.origin_centroid[f][None], m.fibre_nodes[f].mean(axis=1)[1:-1],
                                   m.insertion_centroid[f][None]])
            worst = max(worst, distance_to_polyline(ln.carriers[f, 0, :n + 2], line).max())
        out[tol] = worst
    assert out[1.0] <= 1e-3 < out[0.0]
    with pytest.raises(Exception, match="follow_within_mm"):
        L.AdaptiveSettings(follow_within_mm=-1.0)
