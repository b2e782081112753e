"""The thesis's adaptive line (warpmuscle.lines.adaptive): its merge and split rules."""

import numpy as np

from warpmuscle import lines as L

from .helpers import DEG, angle_at, hinge_kin, path_muscle, planar_rotation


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
