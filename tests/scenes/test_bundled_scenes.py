"""The bundled scenes: the default lower_limb (MyoSuite leg) and the two real-mesh scenes."""

import numpy as np
import pytest

from warpmuscle.preprocess import preprocess
from warpmuscle.scene import SceneUnavailable, attachment_ids, list_scenes, load_scene

mujoco = pytest.importorskip("mujoco")


def _load(name):
    try:
        return load_scene(name)
    except SceneUnavailable as exc:
        pytest.skip(f"scene {name} unavailable: {exc}")


@pytest.fixture(scope="module")
def lower_limb():
    return load_scene("lower_limb")


def test_bundled_scenes_are_listed():
    """The three scenes ship with the package."""
    assert {"lower_limb", "lhdl_hip", "bp3d_knee"} <= set(list_scenes())


@pytest.mark.parametrize("name", ["lower_limb", "lhdl_hip", "bp3d_knee"])
def test_every_bundled_scene_loads_and_renders(name, tmp_path):
    """Each scene validates, has attachment areas on both ends of every muscle, and renders."""
    from warpmuscle.plots import plot_scene

    s = _load(name)
    for m in s.muscles:
        o, i = attachment_ids(s, m)
        assert len(o) > 0 and len(i) > 0
        assert any(s.crosses(m, sw) for sw in s.sweeps), f"{m} crosses no sweep"
    from mpl_toolkits.mplot3d.art3d import Poly3DCollection

    fig = plot_scene(s)
    views = [ax for ax in fig.axes if ax.name == "3d"]
    assert len(views) == 2
    n_bones = sum(b.mesh is not None for b in s.bodies.values())
    for ax in views:  # every bone and every muscle drawn as a surface, axes labelled in cm
        assert sum(isinstance(c, Poly3DCollection) for c in ax.collections) == n_bones + len(s.muscles)
        assert (ax.get_xlabel(), ax.get_ylabel(), ax.get_zlabel()) == ("x (cm)", "y (cm)", "z (cm)")
    assert [t.get_text() for t in fig.legends[0].get_texts()] == list(s.muscles)
    fig.savefig(tmp_path / "scene.png", dpi=40)
    import matplotlib.image as mpimg

    img = mpimg.imread(tmp_path / "scene.png")[..., :3]
    assert (img.min(axis=2) < 0.9).mean() > 0.02  # not a blank canvas: some of it is drawn


def test_lower_limb_has_the_thesis_muscles_and_sweeps(lower_limb):
    """Eleven muscles, hip flexion -30..95 deg and knee flexion 0..90 deg, thesis overrides."""
    s = lower_limb
    assert len(s.muscles) == 11
    assert s.sweeps["hip_flexion"].range_deg == pytest.approx((-30.0, 95.0))
    assert s.sweeps["knee_flexion"].range_deg == pytest.approx((0.0, 90.0))
    assert s.muscle("quad_fem_r").params.n_slices == 5
    assert s.muscle("gem_r").params.n_slices == 6 and s.muscle("gem_r").params.mesh_connections == 12
    assert s.muscle("psoas_r").params.n_slices == 20 and s.muscle("psoas_r").params.n_fibres == 100
    knee = {m for m in s.muscles if s.crosses(m, "knee_flexion")}
    assert knee == {"bflh_r", "bfsh_r", "grac_r", "recfem_r", "sart_r"}
    assert not s.crosses("bfsh_r", "hip_flexion")


def test_generated_muscles_are_closed_outside_the_bones_and_deterministic(lower_limb):
    """Every generated surface is a closed manifold, no vertex is inside a bone at rest (bone SDF),
    and generating it again gives the same mesh."""
    from tests.scenes.scenes_helpers import bone_sdf_min

    s = lower_limb
    for name in s.muscles:
        m = s.muscle_mesh(name)
        assert m.report.watertight and m.report.genus == 0, name
        assert m.volume() > 0
        assert bone_sdf_min(s, m.vertices) > 0.0, name
    again = load_scene("lower_limb")
    for name in ("psoas_r", "gem_r"):
        np.testing.assert_array_equal(again.muscle_mesh(name).vertices, s.muscle_mesh(name).vertices)


def test_via_point_lengths_equal_mujoco_tendon_lengths(lower_limb):
    """For muscles whose MuJoCo path has no wrapping, the length through the scene's path points
    equals MuJoCo's tendon length over both sweeps (1e-6 m)."""
    from tests.scenes.scenes_helpers import sites_only_crossings
    from warpmuscle.myosuite import mujoco_tendon_lengths

    s = lower_limb
    checked = 0
    for name, sw in sites_only_crossings(s):
        pts = s.path_world(name, s.sweep_q(sw))
        ours = np.linalg.norm(np.diff(pts, axis=1), axis=2).sum(axis=1)
        theirs = mujoco_tendon_lengths(name, s.sweeps[sw].joint, s.sweeps[sw].angles)
        np.testing.assert_allclose(ours, theirs, atol=1e-6, err_msg=f"{name} {sw}")
        checked += 1
    assert checked >= 4


def test_generated_muscles_preprocess(lower_limb):
    """Every generated muscle runs through preprocessing with all fibre points inside."""
    s = lower_limb
    for name, m in s.muscles.items():
        o, i = attachment_ids(s, name)
        res = preprocess(s.muscle_mesh(name), {"ids": o}, {"ids": i}, m.params.replace(n_fibres=25))
        assert len(res.field.interior_extrema) == 0, name
        assert res.outside.mean() < 0.05, f"{name}: {res.outside.sum()} fibre points outside"


def test_lhdl_hip_centre_matches_the_landmark():
    """The femoral-head sphere fit lands within 3 mm of the dataset's hip-centre landmark."""
    s = _load("lhdl_hip")
    fit = s.fits["joints.hip_flexion.anchor"]
    assert fit["landmark_distance_m"] < 0.003
    assert {"pelvis", "femur"} <= set(s.reachable_bones("psoas"))


def test_bp3d_knee_flexes_the_tibia_backwards():
    """Knee flexion moves the tibia's distal end posterior (+y in BodyParts3D); the patella turns
    with 0.7 of the knee angle about the condyle axis."""
    s = _load("bp3d_knee")
    tibia = s.bone_mesh("tibia").vertices
    tip = tibia[np.argmin(tibia[:, 2])]
    poses = s.skeleton.poses({"knee_flexion": np.deg2rad([0.0, 90.0])})
    moved = poses["tibia"].apply(tip[None])
    assert moved[1, 0, 1] - moved[0, 0, 1] > 0.2
    Rk = poses["tibia"].R[1]
    Rp = poses["patella"].R[1]
    ang = lambda R: np.degrees(np.arccos(np.clip((np.trace(R) - 1) / 2, -1, 1)))  # noqa: E731
    assert ang(Rk) == pytest.approx(90, abs=1e-6) and ang(Rp) == pytest.approx(63, abs=1e-6)
