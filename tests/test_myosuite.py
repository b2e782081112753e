"""The MyoSuite leg converted to warpmuscle kinematics agrees with MuJoCo's own computations."""

from __future__ import annotations

import numpy as np
import pytest

mujoco = pytest.importorskip("mujoco")
pytest.importorskip("myo_sim")

from warpmuscle import myosuite as ms  # noqa: E402
from warpmuscle.errors import WarpMuscleError  # noqa: E402

HIP = np.deg2rad(np.linspace(-30.0, 95.0, 26))
KNEE = np.deg2rad(np.linspace(0.0, 90.0, 19))
SWEEPS = {"hip_flexion_r": HIP, "knee_angle_r": KNEE}
LEG_BODIES = ("pelvis", "femur_r", "tibia_r", "patella_r")


@pytest.fixture(scope="module")
def leg():
    return ms.load_leg("r")


@pytest.fixture(scope="module")
def model():
    return ms.load_mujoco_model()


def test_model_file_compiles_and_has_fixed_pelvis(leg, model):
    """model_path() is a loadable MJCF whose pelvis has no joint, and every leg joint has qpos0 = 0."""
    m = mujoco.MjModel.from_xml_path(str(ms.model_path()))
    assert m.nq == model.nq and m.ntendon == model.ntendon
    assert model.body_jntnum[model.body("pelvis").id] == 0
    assert set(leg.skeleton.bodies) == set(LEG_BODIES)
    assert leg.coordinates == ["hip_flexion_r", "hip_adduction_r", "hip_rotation_r", "knee_angle_r"]
    assert all(v == 0.0 for v in leg.qpos0.values())
    coupled = [j for j in leg.skeleton.joints.values() if j.coupled_to]
    assert len(coupled) == 7 and all(j.coupled_to == "knee_angle_r" for j in coupled)


@pytest.mark.parametrize("joint", list(SWEEPS))
def test_body_poses_match_mujoco(leg, joint):
    """Skeleton rotations and translations equal MuJoCo's xmat/xpos for the four bodies to 1e-9."""
    q = {joint: SWEEPS[joint]}
    ours, theirs = leg.skeleton.poses(q), ms.mujoco_poses(leg, q)
    for b in LEG_BODIES:
        np.testing.assert_allclose(ours[b].R, theirs[b].R, rtol=0, atol=1e-9, err_msg=b)
        np.testing.assert_allclose(ours[b].t, theirs[b].t, rtol=0, atol=1e-9, err_msg=b)


def test_combined_pose_matches_mujoco(leg):
    """Hip flexion, adduction, rotation and knee flexion together still give MuJoCo's poses to 1e-9."""
    n = 7
    q = {"hip_flexion_r": np.linspace(-0.4, 1.5, n), "hip_adduction_r": np.linspace(-0.5, 0.3, n),
         "hip_rotation_r": np.linspace(0.5, -0.5, n), "knee_angle_r": np.linspace(0.0, 1.9, n)}
    ours, theirs = leg.skeleton.poses(q), ms.mujoco_poses(leg, q)
    for b in LEG_BODIES:
        np.testing.assert_allclose(ours[b].R, theirs[b].R, rtol=0, atol=1e-9, err_msg=b)
        np.testing.assert_allclose(ours[b].t, theirs[b].t, rtol=0, atol=1e-9, err_msg=b)


def test_positive_knee_angle_is_flexion(leg, model):
    """knee_angle_r > 0 swings the tibia backwards: its distal end moves posterior (-x of the femur frame)."""
    poses = leg.skeleton.poses({"knee_angle_r": np.deg2rad([0.0, 90.0])})
    fem, tib = poses["femur_r"], poses["tibia_r"]
    ankle_tib = np.array([[-0.01, -0.4, 0.0]])  # talus_r origin in the tibia frame
    ankle_in_femur = fem.inverse_apply(tib.apply(ankle_tib))[:, 0]
    assert ankle_in_femur[0, 0] == pytest.approx(0.0, abs=0.03)
    assert ankle_in_femur[1, 0] < -0.35  # at 90 deg the ankle lies 0.4 m behind the knee
    assert tuple(model.jnt_range[model.joint("knee_angle_r").id]) == pytest.approx((0.0, np.deg2rad(120.0)), abs=1e-5)


def test_wrapping_classification(leg):
    """Four of the eight MyoSuite tendons wrap (bfsh, grac, iliacus, recfem); bflh, psoas, piri, sart are sites only."""
    wraps = {n: mp.wrap_geoms for n, mp in leg.muscles.items() if mp.source == "myosuite"}
    assert sorted(wraps) == sorted(f"{b}_r" for b in ms.MYOSUITE_MUSCLES)
    assert {n for n, w in wraps.items() if w} == {"bfsh_r", "grac_r", "iliacus_r", "recfem_r"}
    assert wraps["recfem_r"] == ("KnExt_at_fem_wrap_r",)


@pytest.mark.parametrize("joint", list(SWEEPS))
def test_sites_only_polyline_equals_mujoco_ten_length(leg, joint):
    """For every sites-only tendon, our polyline through the sites equals MuJoCo's ten_length within 1e-6 m."""
    q = {joint: SWEEPS[joint]}
    checked = 0
    for name, mp in leg.muscles.items():
        if mp.source != "myosuite" or not mp.sites_only:
            continue
        ours = ms.polyline_length(ms.site_path_world(leg, mp, q))
        theirs = ms.mujoco_tendon_lengths(name, joint, SWEEPS[joint])
        np.testing.assert_allclose(ours, theirs, rtol=0, atol=1e-6, err_msg=f"{name} over {joint}")
        checked += 1
    assert checked == 4


def test_wrapping_engages_where_expected(leg):
    """Iliacus wraps its brim sphere in hip extension (MuJoCo longer than the polyline); recfem's wrap never engages in the sweeps."""
    def gap(name, joint):
        ours = ms.polyline_length(ms.site_path_world(leg, name, {joint: SWEEPS[joint]}))
        return ms.mujoco_tendon_lengths(name, joint, SWEEPS[joint]) - ours

    g = gap("iliacus_r", "hip_flexion_r")
    assert np.all(g >= -1e-9) and g[0] > 5e-3  # ~1 cm longer at -30 deg
    assert abs(g[-1]) < 1e-9  # free of the sphere at 95 deg flexion
    for joint in SWEEPS:  # KnExt_at_fem_wrap_r is inactive with the other dofs at 0
        assert np.max(np.abs(gap("recfem_r", joint))) < 1e-9


def test_moment_arms_are_length_derivatives(leg):
    """mujoco_moment_arms (total derivative along the knee coupling) equals the finite-difference dL/dq."""
    q, h = np.deg2rad(np.array([10.0, 45.0, 80.0])), 1e-6
    for tendon, joint in (("sart_r", "knee_angle_r"), ("bflh_r", "knee_angle_r"), ("psoas_r", "hip_flexion_r")):
        fd = (ms.mujoco_tendon_lengths(tendon, joint, q + h) - ms.mujoco_tendon_lengths(tendon, joint, q - h)) / (2 * h)
        ma = ms.mujoco_moment_arms(tendon, joint, q)
        np.testing.assert_allclose(ma, fd, rtol=0, atol=1e-6, err_msg=tendon)
        np.testing.assert_allclose(ms.mujoco_moment_arms(tendon, joint, q, convention="opensim"), -ma)
    # hamstrings shorten in knee flexion: dL/dq < 0, OpenSim moment arm > 0 (flexor)
    assert np.all(ms.mujoco_moment_arms("bflh_r", "knee_angle_r", q) < 0)


def test_mesh_vertices_match_mujoco_mesh_vert(leg, model):
    """STL vertices placed by BoneMesh coincide with MuJoCo's recentred mesh_vert moved by the geom pose (1e-6 m)."""
    from scipy.spatial import cKDTree

    files = {bm.geom: bm for bms in leg.meshes.values() for bm in bms}
    assert {f.file.name for f in files.values()} == {"r_pelvis.stl", "r_femur.stl", "r_tibia.stl",
                                                     "r_fibula.stl", "r_patella.stl"}
    for geom, bm in files.items():
        g = model.geom(geom).id
        mid = model.geom_dataid[g]
        adr, n = model.mesh_vertadr[mid], model.mesh_vertnum[mid]
        vert = model.mesh_vert[adr:adr + n].astype(float)
        # recentred: the mesh frame is not the body frame
        assert np.linalg.norm(model.mesh_pos[mid]) > 1e-3
        R = np.zeros(9)
        mujoco.mju_quat2Mat(R, model.geom_quat[g])
        theirs = vert @ R.reshape(3, 3).T + model.geom_pos[g]
        ours, _ = bm.load()
        d1, _ = cKDTree(theirs).query(ours)
        d2, _ = cKDTree(ours).query(theirs)
        assert max(d1.max(), d2.max()) < 1e-6, geom
        np.testing.assert_allclose(bm.R, np.eye(3), atol=1e-12)  # the STL is already in the body frame
        np.testing.assert_allclose(bm.t, 0.0, atol=1e-12)
        np.testing.assert_array_equal(bm.geom_pos, model.geom_pos[g])


def test_gait2392_piriformis_femur_point_is_myosuite_site(leg):
    """gait2392's piriformis femoral point (-0.0148, -0.0036, 0.0437) is MyoSuite's piri-P3_r exactly (same femur_r frame)."""
    piri = leg.muscles["piri_r"].points
    assert piri[-1].body == "femur_r"
    np.testing.assert_array_equal(piri[-1].pos, ms.GAIT2392_PIRIFORMIS[-1][2])
    # the pelvis points were redefined in Rajagopal's model (MyoSuite's source): several cm apart
    assert np.linalg.norm(piri[0].pos - np.array(ms.GAIT2392_PIRIFORMIS[0][2])) > 0.03


# measured distance from MyoSuite's bone mesh surfaces [m]: gem_r-P1 0.0155, pect_r-P1 0.0044,
# quad_fem_r-P1 0.0017 (pelvis); gem_r-P2 0.0020, pect_r-P2 0.0013, quad_fem_r-P2 0.0020 (femur).
# The gemellus origin (ischial spine) is 1.5 cm off MyoSuite's low-resolution r_pelvis mesh.
GAIT2392_TOLERANCE = {"gem_r-P1": 0.02}


def test_gait2392_points_lie_on_bone_meshes(leg):
    """The added muscles' origins lie on the pelvis mesh and insertions on the femur mesh (1 cm; gem origin 2 cm)."""
    trimesh = pytest.importorskip("trimesh")
    meshes = {b: trimesh.Trimesh(*leg.meshes[b][0].load(), process=False) for b in ("pelvis", "femur_r")}
    for name in ms.GAIT2392_MUSCLES:
        mp = leg.muscles[name]
        assert mp.source == "gait2392" and mp.sites_only and mp.tendon is None
        assert [p.body for p in mp.points] == ["pelvis", "femur_r"]
        for p in mp.points:
            _, d, _ = trimesh.proximity.closest_point(meshes[p.body], p.pos[None])
            assert d[0] < GAIT2392_TOLERANCE.get(p.name, 0.01), f"{p.name}: {d[0] * 1000:.1f} mm from the {p.body} mesh"


def test_muscle_parameters_and_volume(leg):
    """F_max and L_opt are read for all eleven muscles, and volume() is F_max * L_opt / 0.25 MPa."""
    assert len(leg.muscles) == 11
    for mp in leg.muscles.values():
        assert mp.f_max > 0 and 0.01 < mp.l_opt < 0.5 and mp.params_source
        assert mp.volume() == pytest.approx(mp.f_max * mp.l_opt / 0.25e6)
    assert leg.muscles["sart_r"].f_max == pytest.approx(245.514)
    assert leg.muscles["pect_r"].f_max == 266.0 and leg.muscles["pect_r"].l_opt == 0.1


def test_left_leg_mirrors_right(leg):
    """The left leg converts too: its sites-only piriformis length equals MuJoCo's, and equals the right one's."""
    left = ms.load_leg("l")
    ours = ms.polyline_length(ms.site_path_world(left, "piri", {"hip_flexion_l": HIP}))
    np.testing.assert_allclose(ours, ms.mujoco_tendon_lengths("piri_l", "hip_flexion_l", HIP, side="l"), atol=1e-6)
    right = ms.polyline_length(ms.site_path_world(leg, "piri", {"hip_flexion_r": HIP}))
    np.testing.assert_allclose(ours, right, atol=1e-6)
    np.testing.assert_allclose(left.muscles["gem_l"].points[0].pos * [1, 1, -1], leg.muscles["gem_r"].points[0].pos)


def test_errors_name_the_problem(leg):
    """Unknown muscles, tendons and joints raise WarpMuscleError with a suggestion."""
    with pytest.raises(WarpMuscleError, match="did you mean"):
        leg.muscle("pirri_r")
    with pytest.raises(WarpMuscleError, match="hip_flexion_r"):
        ms.mujoco_tendon_lengths("piri_r", "hip_flexion", [0.0])
    with pytest.raises(WarpMuscleError, match="no MuJoCo tendon"):
        ms.mujoco_tendon_lengths("gem_r", "hip_flexion_r", [0.0])
    with pytest.raises(WarpMuscleError):
        ms.load_leg("x")
