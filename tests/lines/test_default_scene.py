"""The improved adaptive line on the default scene's sartorius, hip flexion (simulated once, ~20 s)."""

import numpy as np
import pytest

from warpmuscle import lines as L
from warpmuscle.lines.geometry import _closest_fraction, distance_to_polyline
from warpmuscle.scene import load_scene
from warpmuscle.simulate import preprocess_scene, simulate_sweep
from warpmuscle.study import kinematics_for, muscle_frames


@pytest.fixture(scope="module")
def sartorius(tmp_path_factory):
    """Sartorius through the hip sweep, with its reachable bones, every line at 3 deg."""
    sc = load_scene("lower_limb")
    fib = preprocess_scene(sc, ["sart_r"], cache_dir=str(tmp_path_factory.mktemp("cache")))
    fr = simulate_sweep(sc, "hip_flexion", fib)[0]
    mf = muscle_frames(sc, fib["sart_r"], fr)
    mf.bones = {b: (sc.bone_mesh(b).vertices, sc.bone_mesh(b).faces) for b in sc.reachable_bones("sart_r")}
    kin = kinematics_for(sc, "hip_flexion")
    an = L.analyse_muscle(kin, mf, thresholds_deg=(3,))
    joint = sc.skeleton.joints[sc.sweeps["hip_flexion"].joint]
    R, t = kin.frame_stack([joint.body])
    hip = np.einsum("fij,j->fi", R[0], joint.anchor) + t[0]
    return sc, kin, mf, an, hip


def test_improved_line_is_within_a_centimetre_where_the_thesis_line_fails(sartorius):
    """adaptive_3deg RMS error against the fibres under 1 cm; the thesis's rules at 3 deg over 10 cm."""
    _, _, _, an, _ = sartorius
    rows = {(r["line"], r["method"]): r for r in an.table()}
    assert rows[("adaptive_3deg", "fd_poly")]["rms_cm"] < 1.0
    assert rows[("adaptive_thesis_3deg", "fd_poly")]["rms_cm"] > 10.0


def _pelvis_points_beyond_the_hip(kin, mf, ln, hip):
    """Frames where a via point of ``ln`` fixed in the pelvis lies on the line distal to the hip (see
    below), and the largest distance of any via point from the fibre-centroid line [m]."""
    names, count = ln.body_names, ln.info["via_point_count"]
    bad, far = [], 0.0
    for f in range(kin.frames):
        line = np.concatenate([mf.origin_centroid[f][None], mf.fibre_nodes[f].mean(axis=1)[1:-1],
                               mf.insertion_centroid[f][None]])
        v = ln.carriers[f, 0, 1:count[f] + 1]
        far = max(far, distance_to_polyline(line, v).max()) if len(v) else far
        on_pelvis = np.array([names[b] == "pelvis" for b in ln.carrier_body[f, 0, 1:count[f] + 1]], bool)
        if on_pelvis.any():
            hip_frac = max(_closest_fraction(line, hip[f][None])[0],
                           np.linalg.norm(hip[f] - line[0]) / L.polyline_lengths(line))
            if _closest_fraction(line, v[on_pelvis]).max() > hip_frac + 1e-9:
                bad.append(f)
    return bad, far


def test_via_points_follow_the_centroid_line_and_no_pelvis_point_lies_distal_to_the_hip(sartorius):
    """At every frame each via point lies within 3.5 cm of the fibre-centroid line, and every via point
    fixed in the pelvis lies on the line proximal to the hip: before the hip centre's projection onto
    the line, or (in deep flexion the line leaves the origin away from the hip, and the hip centre
    projects onto the origin itself) no farther along the line than the hip centre is from the
    origin. The thesis's line fails both (pelvis points out to 0.97 of the length)."""
    _, kin, mf, an, hip = sartorius
    ln = an.lines["adaptive_3deg"]
    assert ln.info["via_point_count"].min() >= 1
    bad, far = _pelvis_points_beyond_the_hip(kin, mf, ln, hip)
    assert bad == [] and far < 0.035
    bad, far = _pelvis_points_beyond_the_hip(kin, mf, an.lines["adaptive_thesis_3deg"], hip)
    assert len(bad) > kin.frames // 2 and far > 0.035


def test_moment_arm_has_no_topology_jump(sartorius):
    """The improved line's FD moment arm never jumps by more than 0.5 cm beyond the reference's own change
    between frames, nor beyond the fibre-centroid line's (which has no topology: what merges and
    splits add), nor beyond the fibres' raw mean; the thesis's line jumps by more."""
    _, _, _, an, _ = sartorius
    rows = {(r["line"], r["method"]): r for r in an.table()}
    for meth in ("fd", "fixed_topology"):
        assert rows[("adaptive_3deg", meth)]["max_jump_excess_cm"] < 0.5, meth
    assert rows[("adaptive_3deg", "fd")]["max_jump_beyond_fibres_cm"] < 0.5
    centroid = np.asarray(an.moment_arms["fibre_centroid"]["fd"]).reshape(-1)

    def beyond_centroid(name):
        return 100 * np.nanmax(np.abs(np.diff(np.asarray(an.moment_arms[name]["fd"]).reshape(-1) - centroid)))

    assert beyond_centroid("adaptive_3deg") < 0.5 < beyond_centroid("adaptive_thesis_3deg")
