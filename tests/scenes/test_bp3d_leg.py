"""The bp3d_leg scene: the thesis's eleven real muscles from the bundled BodyParts3D data.

The scene needs nothing outside the package; the check against the original OBJ files needs
../shared/data (skipped without). The reduced run (few fibres, coarse sweeps) checks health and
the anatomically clear moment-arm signs; the full study is a benchmark (benchmarks/README.md).
"""

import numpy as np
import pytest

from tests.conftest import shared_file
from warpmuscle.scene import attachment_report, bundled_data_dir, load_scene

MUSCLES = ["biceps_femoris_long_head", "biceps_femoris_short_head", "gracilis", "sartorius", "rectus_femoris",
           "psoas", "iliacus", "pectineus", "piriformis", "gemellus_inferior", "quadratus_femoris"]

#: (muscle, end) -> (bone(s) of the area, the landmark it must lie within 30 mm of, or None)
ANATOMY = {
    ("biceps_femoris_long_head", "origin"): (["pelvis"], "ischial_tuberosity"),
    ("biceps_femoris_long_head", "insertion"): (["fibula", "tibia"], "fibular_head"),
    ("biceps_femoris_short_head", "origin"): (["femur"], None),  # linea aspera: a line, checked below
    ("biceps_femoris_short_head", "insertion"): (["fibula", "tibia"], "fibular_head"),
    ("gracilis", "origin"): (["pelvis"], None),  # inferior pubic ramus, checked below
    ("gracilis", "insertion"): (["tibia"], None),  # medial proximal tibia, checked below
    ("sartorius", "origin"): (["pelvis"], "anterior_superior_iliac_spine"),
    ("sartorius", "insertion"): (["tibia"], None),  # medial proximal tibia, checked below
    ("rectus_femoris", "origin"): (["pelvis"], "anterior_inferior_iliac_spine"),
    ("rectus_femoris", "insertion"): (["tibia"], "tibial_tuberosity"),
    ("psoas", "origin"): ([f"lumbar_{k}" for k in range(1, 6)], None),
    ("psoas", "insertion"): (["femur"], "lesser_trochanter"),
    ("iliacus", "origin"): (["pelvis"], None),  # iliac fossa, checked below
    ("iliacus", "insertion"): (["femur"], "lesser_trochanter"),
    ("pectineus", "origin"): (["pelvis"], "pubic_tubercle"),
    ("pectineus", "insertion"): (["femur"], None),  # pectineal line, checked below
    ("piriformis", "origin"): (["sacrum"], None),
    ("piriformis", "insertion"): (["femur"], "greater_trochanter"),
    ("gemellus_inferior", "origin"): (["pelvis"], None),  # upper ischial tuberosity, checked below
    ("gemellus_inferior", "insertion"): (["femur"], "greater_trochanter"),
    ("quadratus_femoris", "origin"): (["pelvis"], "ischial_tuberosity"),
    ("quadratus_femoris", "insertion"): (["femur"], "intertrochanteric_crest"),
}


@pytest.fixture(scope="module")
def leg():
    return load_scene("bp3d_leg")


def test_bp3d_leg_needs_only_bundled_data(leg):
    """Every mesh of the scene is in the package's data folder, with its licence beside it."""
    assert "shared:" not in leg.text
    root = bundled_data_dir()
    for b in leg.bodies.values():
        assert b.mesh is not None and str(root) in b.mesh
    for m in leg.muscles.values():
        assert str(root) in m.mesh
    lic = (root / "bodyparts3d" / "LICENSE.md").read_text()
    assert "CC Attribution-Share Alike 2.1 Japan" in lic and "The Database Center for Life Science" in lic
    assert "CC BY-SA 2.1 JP" in leg.credits or "Attribution-Share Alike 2.1 Japan" in leg.credits


@pytest.mark.realdata
@pytest.mark.parametrize("part", ["femur_r", "psoas_major_r", "sartorius_r", "sacrum"])
def test_bundled_meshes_equal_the_original_obj(part):
    """A bundled archive, cleaned, is the original OBJ cleaned (positions to float32 rounding)."""
    from warpmuscle.preprocess import load_mesh
    from warpmuscle.scene import read_mesh

    a = load_mesh(shared_file("bodyparts3d", f"{part}.obj"), units="mm", keep_largest=True, require_closed=False)
    b = read_mesh(bundled_data_dir() / "bodyparts3d" / f"{part}.npz", units="mm", keep_largest=True,
                  require_closed=False)
    np.testing.assert_array_equal(a.faces, b.faces)
    np.testing.assert_allclose(a.vertices, b.vertices, atol=1e-7)  # 0.1 um
    assert a.report.components == b.report.components and a.report.euler_number == b.report.euler_number


def test_bp3d_leg_structure(leg):
    """Eleven muscles, the thesis's sweeps, hip from the femoral head (with its acetabulum check),
    knee from the condyles, patella coupled, fibula/sacrum/vertebrae fixed."""
    assert sorted(leg.muscles) == sorted(MUSCLES)
    assert leg.sweeps["hip_flexion"].range_deg == pytest.approx((-30.0, 95.0))
    assert leg.sweeps["knee_flexion"].range_deg == pytest.approx((0.0, 90.0))
    hip = leg.fits["joints.hip_flexion.anchor"]
    assert hip["fit"] == "femoral_head" and 0.02 < hip["radius_m"] < 0.026 and hip["rms_m"] < 1e-3
    assert hip["acetabulum_distance_m"] < 0.005  # the socket's centre agrees with the head's
    assert leg.skeleton.joints["patella_flexion"].coupled_to == "knee_flexion"
    assert set(leg.bodies_moved_by("knee_flexion")) == {"tibia", "fibula", "patella"}
    assert {"femur", "tibia", "fibula", "patella"} <= leg.bodies_moved_by("hip_flexion")
    for m in MUSCLES:
        crossed = {sw for sw in leg.sweeps if leg.crosses(m, sw)}
        expect = {"biceps_femoris_long_head": {"hip_flexion", "knee_flexion"},
                  "biceps_femoris_short_head": {"knee_flexion"}, "gracilis": {"hip_flexion", "knee_flexion"},
                  "sartorius": {"hip_flexion", "knee_flexion"}, "rectus_femoris": {"hip_flexion", "knee_flexion"}}
        assert crossed == expect.get(m, {"hip_flexion"}), m


def test_bp3d_leg_meshes_start_outside_the_bones(leg):
    """Slivers dropped, overlaps resolved at rest: no muscle vertex starts inside a bone."""
    from warpmuscle.geometry import bone_surfaces
    from warpmuscle.kernels.sdf import signed_distance
    from warpmuscle.scene import _rest_bones

    surfaces = bone_surfaces(_rest_bones(leg))
    for m in MUSCLES:
        mesh = leg.muscle_mesh(m)
        assert mesh.report.watertight, m
        assert leg.cleared[m]["vertices_moved"] > 0  # real data overlaps its bones
        d = np.min([signed_distance(s, mesh.vertices, max_dist=0.05)[0] for s in surfaces], axis=0)
        assert d.min() > 0.0004, (m, d.min())
    sliver = {m: leg.muscle_mesh(m).report.components for m in MUSCLES}
    assert len(sliver["iliacus"]) > 1 and len(sliver["sartorius"]) > 1  # README: slivers beside them


def test_bp3d_leg_attachment_report(leg):
    """Every muscle's origin and insertion area lies on the bone anatomy names, at an end of the
    muscle, and within 30 mm of the landmark it attaches at (where the scene knows one)."""
    rows = {(r["muscle"], r["end"]): r for r in attachment_report(leg)}
    marks = leg.landmarks()
    assert set(rows) == set(ANATOMY)
    for key, (bones, landmark) in ANATOMY.items():
        r = rows[key]
        assert r["bones"] == bones, key
        assert r["vertices"] >= 10 and r["area_m2"] > 5e-5, key
        assert r["from_end_fraction"] < 0.25, key
        assert not any("not at an end" in w for w in r["warnings"]), key
        if landmark is not None:
            d = np.linalg.norm(np.asarray(r["centroid_m"]) - marks[landmark]["pos"])
            assert d < 0.03, (key, landmark, d)
    c = {k: np.asarray(r["centroid_m"]) for k, r in rows.items()}
    lt, la = marks["lesser_trochanter"]["pos"], marks["linea_aspera"]["pos"]
    tt = marks["tibial_tuberosity"]["pos"]
    # pectineal line: between the lesser trochanter and the linea aspera, on the femur's back
    assert la[2] < c[("pectineus", "insertion")][2] < lt[2]
    # the biceps short head arises from the distal linea aspera: below the femur's middle
    assert c[("biceps_femoris_short_head", "origin")][2] < la[2]
    # gracilis and sartorius insert medial of the tibial tuberosity, on the proximal tibia
    for m in ("gracilis", "sartorius"):
        assert c[(m, "insertion")][0] > tt[0] + 0.01 and c[(m, "insertion")][2] > tt[2] - 0.06
    # gracilis arises from the pubis: medial and anterior of the hip joint
    hip = marks["femoral_head_centre"]["pos"]
    assert c[("gracilis", "origin")][0] > hip[0] + 0.04
    # iliacus arises high on the ilium (the iliac fossa), gemellus from the ischium (below the hip)
    assert c[("iliacus", "origin")][2] > hip[2] + 0.08
    assert c[("gemellus_inferior", "origin")][2] < hip[2]


def test_bp3d_leg_via_points_follow_a_rule(leg):
    """Via points come from the centre-line rule, each fixed to a body of the scene: the psoas
    turns around the pelvic brim and the femoral head; the muscles crossing hip and knee run along
    the femur and get a via point fixed to it; the piriformis runs along the hip bone."""
    for m in MUSCLES:
        facts = leg.via_rule[m]
        assert facts["rule"] == "centre-line corners near a bone"
        assert len(leg.muscle(m).via_points) == sum(c["via_point"] for c in facts["corners"]) + len(facts["runs"])
        for body, pos in leg.muscle(m).via_points:
            assert body in leg.bodies and np.isfinite(pos).all()
    assert len(leg.muscle("psoas").via_points) >= 2
    assert {"pelvis", "femur"} <= {b for b, _ in leg.muscle("psoas").via_points}
    for m in ("biceps_femoris_long_head", "gracilis", "sartorius", "rectus_femoris"):
        assert "femur" in [b for b, _ in leg.muscle(m).via_points], m
    assert [b for b, _ in leg.muscle("piriformis").via_points] == ["pelvis"]


@pytest.fixture(scope="module")
def small_run(tmp_path_factory):
    """All eleven muscles, 8 fibres, 6 slices (5 for quadratus femoris), hip flexion -30..95 deg in
    25 deg steps, knee flexion 0..90 deg in 30 deg steps; the default physics (the volume mode of
    the small muscles capped by sim.volume_frequency: at 5e5 Pa uncapped the inferior gemellus,
    quadratus femoris and sartorius diverged within 50 substeps)."""
    from warpmuscle.study import StudyConfig, run_study

    tmp = tmp_path_factory.mktemp("bp3d")
    over = {"defaults.n_fibres": 8, "defaults.n_slices": 6, "muscles.quadratus_femoris.n_slices": 5,
            "sweeps.hip_flexion.step_deg": 25, "sweeps.knee_flexion.step_deg": 30}
    scene = load_scene("bp3d_leg", over)
    cfg = StudyConfig(thresholds_deg=(5,), cache_dir=str(tmp / "cache"))
    return run_study(scene, cfg)


def _mean_fibre_moment_arm(res, muscle, sweep):
    _, ma = res.moment_arms(muscle, sweep, "fibres")
    return float(np.median(ma, axis=1).mean())


def test_bp3d_leg_reduced_run_is_healthy(small_run):
    """Every muscle crossing a sweep ran it: no world diverged, volume kept within 8%."""
    assert len(small_run.frames) == 15  # 10 muscles cross the hip, 5 the knee
    for key, fr in small_run.frames.items():
        assert not fr.status["diverged"], key
        assert np.abs(fr.volume / fr.rest_volume - 1).max() < 0.08, key
        assert key in small_run.analyses


@pytest.mark.parametrize("muscle, sweep, sign", [
    ("psoas", "hip_flexion", 1), ("iliacus", "hip_flexion", 1), ("rectus_femoris", "hip_flexion", 1),
    ("sartorius", "hip_flexion", 1), ("pectineus", "hip_flexion", 1),
    ("biceps_femoris_long_head", "hip_flexion", -1),
    ("biceps_femoris_long_head", "knee_flexion", 1), ("biceps_femoris_short_head", "knee_flexion", 1),
    ("gracilis", "knee_flexion", 1),
    pytest.param("sartorius", "knee_flexion", 1, marks=pytest.mark.xfail(
        strict=True, reason="in the BodyParts3D standing pose the sartorius runs 12-21 mm anterior of the "
        "fitted knee flexion axis at the joint line and in front of the medial epicondyle (the data's: "
        "test_bp3d_leg_sartorius_lies_in_front_of_the_medial_epicondyle), so its fibres extend the knee "
        "from 0 to about 40 deg")),
    ("rectus_femoris", "knee_flexion", -1),
])
def test_bp3d_leg_anatomical_signs(small_run, muscle, sweep, sign):
    """The clear cases have the anatomical sign (OpenSim convention, positive = flexion): the
    fibres' median moment arm, averaged over the sweep."""
    assert sign * _mean_fibre_moment_arm(small_run, muscle, sweep) > 0


def test_bp3d_leg_sartorius_lies_in_front_of_the_medial_epicondyle(leg):
    """Why the sartorius's knee sign fails (the xfail above): in this data set the muscle itself lies
    in front of the femur's medial epicondyle (its most medial point in the distal 4 cm) at that
    height, independent of any fitted axis, where in the body its tendon passes behind it; the
    biceps femoris long head lies behind it (+y is posterior)."""
    v = leg.bone_mesh("femur").vertices
    low = v[:, 2] < v[:, 2].min() + 0.04
    epi = v[low][np.argmax(v[low, 0])]  # +x is medial for this right leg

    def band(muscle):
        mv = leg.muscle_mesh(muscle).vertices
        return mv[np.abs(mv[:, 2] - epi[2]) < 0.01, 1] - epi[1]

    assert band("sartorius").max() < -0.010  # every vertex at least 1 cm in front
    assert band("gracilis").mean() < 0
    assert band("biceps_femoris_long_head").min() > 0


@pytest.mark.parametrize("muscle", ["sartorius", "iliacus", "gracilis"])
def test_bp3d_leg_handles_are_handled_by_the_contour_stage(leg, muscle):
    """The muscles with handles (sartorius genus 6, iliacus and gracilis 4) preprocess into closed
    contours at every slice and finite fibres, most of their points inside their contours."""
    from warpmuscle.preprocess import PreprocessParams
    from warpmuscle.preprocess.pipeline import preprocess_ids
    from warpmuscle.scene import attachment_ids

    mesh = leg.muscle_mesh(muscle)
    assert mesh.report.genus >= 4
    o, i = attachment_ids(leg, muscle)
    res = preprocess_ids(mesh, o, i, PreprocessParams(n_fibres=16, n_slices=10))
    assert len(res.field.interior_extrema) == 0
    for k in range(res.n_slices):
        assert res.contour_offsets[k + 1] - res.contour_offsets[k] >= 4
    assert np.isfinite(res.fibre_nodes).all()
    assert res.outside.mean() < 0.3


def test_bp3d_leg_fibres_do_not_lengthen_with_the_slice_count(leg):
    """On a real mesh the fibres' rest length grows with the slice count no faster than the centre
    line's (a polyline through finer samples of one curve): each contour starts where it faces the
    transported reference by its first Fourier mode. The rule it replaced (the farthest contour
    point along the reference, which snaps from point to point) gave the short head's fibres 7 mm
    more from 20 to 40 slices against 0.4 mm of centre line; the test checks that it still fails."""
    import dataclasses

    from warpmuscle.preprocess import preprocess
    from warpmuscle.setup import resolve_muscle

    su = resolve_muscle(leg, "biceps_femoris_short_head")

    def growth(start):
        out = []
        for n in (20, 40):
            f = preprocess(su.mesh, {"ids": su.origin_ids}, {"ids": su.insertion_ids},
                           dataclasses.replace(su.params, n_slices=n, contour_start=start), cache_dir=None)
            nodes = np.asarray(f.fibre_nodes, float)
            fibre = np.linalg.norm(np.diff(nodes, axis=0), axis=-1).sum(axis=0).mean()
            centre = np.linalg.norm(np.diff(nodes.mean(axis=1), axis=0), axis=-1).sum()
            out.append((fibre, centre))
        (f20, c20), (f40, c40) = out
        return (f40 - f20) - (c40 - c20)

    assert growth("first_mode") < 2e-3
    assert growth("support") > 4e-3


def test_bp3d_leg_rectus_femoris_is_held_by_the_patella_with_its_fibres(leg, tmp_path):
    """The quadriceps tendon carries the patella: the real rectus femoris's surface within 3 mm of
    the patella at rest (no attachment vertex) is held to it, a slice passes through that patch and
    its fibre nodes are anchored to the patella in the built model; no other muscle holds anything."""
    from warpmuscle.preprocess import Mesh
    from warpmuscle.preprocess.attachments import distance_to_surface
    from warpmuscle.setup import build_scene_model, held_slices, preprocess_setup, resolve_bones, resolve_muscle

    for name in leg.muscles:
        su = resolve_muscle(leg, name)
        assert bool(su.holds) == (name == "rectus_femoris"), name
    su = resolve_muscle(leg, "rectus_femoris")
    (ring, body), = su.holds
    assert body == "patella" and su.section_holds == (0,) and len(ring) > 50
    assert not np.intersect1d(ring, np.r_[su.origin_ids, su.insertion_ids]).size
    rest = leg.skeleton.poses()
    bm = leg.bone_mesh("patella")
    bone = Mesh(rest["patella"].apply(bm.vertices)[0], bm.faces, "patella", bm.report)
    assert distance_to_surface(bone, su.mesh.vertices[ring]).max() <= 3e-3 + 1e-9
    fib = preprocess_setup(su, su.params.replace(n_fibres=9, n_slices=8), cache_dir=str(tmp_path))
    (k, b), = held_slices(su, fib)
    assert b == "patella" and 1 <= k <= fib.n_slices - 2
    assert np.isclose(fib.slice_values[k], fib.field.values[ring].mean(), rtol=0, atol=1e-12)
    bones = resolve_bones(leg)
    model, order = build_scene_model(bones, [(su, fib, None, "rf")])
    nodes = len(su.mesh.vertices) + k * fib.n_fibres + np.arange(fib.n_fibres)
    part, bone_of = model.anchor_particle.numpy(), model.anchor_bone.numpy()
    held = np.isin(part, nodes)
    assert held.sum() == fib.n_fibres and set(bone_of[held]) == {order.index("patella")}
    # the section's hold is as strong at any fibre count: the reference count's share per node
    k_anchor = model.anchor_stiffness.numpy()
    ref = su.network_reference[0]
    assert ref != fib.n_fibres
    np.testing.assert_allclose(k_anchor[held], k_anchor[~held][0] * ref / fib.n_fibres, rtol=1e-6)
    np.testing.assert_allclose(k_anchor[~held], k_anchor[~held][0], rtol=0)


def test_a_sesamoid_body_is_checked_by_name():
    """An unknown body, a body without a mesh, or the muscle's own origin or insertion body is
    refused with the muscle and the key named."""
    from warpmuscle.scene import SceneError

    with pytest.raises(SceneError, match=r"muscles\.rectus_femoris\.sesamoid_bodies.*unknown body 'patela'.*patella"):
        load_scene("bp3d_leg", {"muscles.rectus_femoris.sesamoid_bodies": ["patela"]})
    with pytest.raises(SceneError, match=r"muscles\.rectus_femoris\.sesamoid_bodies.*'tibia' is the muscle's origin "
                                         r"or insertion body"):
        load_scene("bp3d_leg", {"muscles.rectus_femoris.sesamoid_bodies": ["tibia"]})
