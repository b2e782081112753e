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


def test_via_points_follow_the_centroid_line_and_no_pelvis_point_lies_distal_to_the_hip(sartorius):
    """At every frame each via point lies within 3.5 cm of the fibre-centroid line, and every via point
    fixed in the pelvis projects onto the line proximal to the hip centre's projection."""
    _, kin, mf, an, hip = sartorius
    ln = an.lines["adaptive_3deg"]
    names = ln.body_names
    count = ln.info["via_point_count"]
    assert count.min() >= 1
    for f in range(kin.frames):
        line = np.concatenate([mf.origin_centroid[f][None], mf.fibre_nodes[f].mean(axis=1)[1:-1],
                               mf.insertion_centroid[f][None]])
        v = ln.carriers[f, 0, 1:count[f] + 1]
        assert distance_to_polyline(line, v).max() < 0.035
        on_pelvis = np.array([names[b] == "pelvis" for b in ln.carrier_body[f, 0, 1:count[f] + 1]])
        if on_pelvis.any():
            hip_frac = _closest_fraction(line, hip[f][None])[0]
            assert _closest_fraction(line, v[on_pelvis]).max() <= hip_frac + 1e-9, f


def test_moment_arm_has_no_topology_jump(sartorius):
    """The improved line's FD moment arm never jumps by more than 0.5 cm beyond the reference's own change
    between frames."""
    _, _, _, an, _ = sartorius
    rows = {(r["line"], r["method"]): r for r in an.table()}
    for meth in ("fd", "fixed_topology"):
        assert rows[("adaptive_3deg", meth)]["max_jump_excess_cm"] < 0.5, meth
