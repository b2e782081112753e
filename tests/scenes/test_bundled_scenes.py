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
    """Eleven muscles, hip flexion -30..95 deg and knee flexion 0..90 deg, thesis overrides (but the
    quadratus femoris's slice count)."""
    s = lower_limb
    assert len(s.muscles) == 11
    assert s.sweeps["hip_flexion"].range_deg == pytest.approx((-30.0, 95.0))
    assert s.sweeps["knee_flexion"].range_deg == pytest.approx((0.0, 90.0))
    assert s.muscle("quad_fem_r").params.n_slices == 20  # not the thesis's 5: converged at 20 (docs/simulator.md)
    assert s.muscle("gem_r").params.n_slices == 6 and s.muscle("gem_r").params.mesh_connections == 12
    assert s.muscle("psoas_r").params.n_fibres == 100 and s.muscle("pect_r").params.n_slices == 20
    # converged finer than the thesis's network and the builder's surface (docs/simulator.md)
    for m, res in (("sart_r", (48, 192)), ("bfsh_r", (24, 96)), ("psoas_r", (24, 48)), ("iliacus_r", (32, 64))):
        g = s.muscle(m).generator
        assert (g["n_around"], g["n_along"], s.muscle(m).params.n_slices) == (*res, 40), m
        assert s.muscle(m).network_reference == (100, 20), m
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


def test_fusiform_centre_line_goes_through_the_via_points():
    """The smoothing alone cuts a knee-like corner by more than the tube's radius; the centre line is
    then put through the interior path points it left outside the tube (``outside=0``: through every
    one); a path whose via points lie inside the smoothed tube is unchanged."""
    from warpmuscle.geometry import fusiform_profile

    path = np.array([[0.0, 0.0, 0.0], [0.0, 0.0, -0.40], [0.03, 0.0, -0.46], [0.035, 0.0, -0.52]])
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(path, axis=0), axis=1))])

    def miss(c):
        a, ab = c[:-1], np.diff(c, axis=0)
        out = []
        for p in path[1:-1]:
            t = np.clip(((p - a) * ab).sum(1) / (ab * ab).sum(1), 0, 1)
            out.append(np.linalg.norm(a + t[:, None] * ab - p, axis=1).min())
        return np.array(out)

    c, r = fusiform_profile(path, max_radius=0.01, n_along=48)
    exact, _ = fusiform_profile(path, max_radius=0.01, n_along=48, outside=0.0)
    cut, _ = fusiform_profile(path, max_radius=0.01, n_along=48, through_path=False)
    r_via = np.interp(s[1:-1], np.linspace(0, s[-1], 49), r)
    assert np.all(miss(cut) > r_via)  # the smoothing alone leaves the via points outside the tube
    assert miss(c).max() < 1e-5
    assert miss(exact).max() < 1e-5
    for line in (c, exact):
        np.testing.assert_allclose(line[[0, -1]], path[[0, -1]])  # the ends are the path's ends
        assert np.linalg.norm(np.diff(line, axis=0), axis=1).max() < 2 * s[-1] / 48  # no sample jumps
    straight = np.array([[0.0, 0.0, 0.0], [0.0, 0.001, -0.2], [0.0, 0.0, -0.4]])
    np.testing.assert_array_equal(fusiform_profile(straight, max_radius=0.01)[0],
                                  fusiform_profile(straight, max_radius=0.01, through_path=False)[0])


def test_a_finer_tube_is_the_same_line_not_a_less_smoothed_one():
    """With ``smoothing_reference`` the passes scale with the sampling's square, so a knee-like
    corner sampled at 48, 96 and 192 intervals is smoothed to (a discretisation of) the same line;
    the same 20 passes at 192 intervals left the corner 4x sharper (the default scene's sartorius:
    5.3 mm from its 48-section line before the twenty-second session, 1.0 mm since)."""
    from scipy.spatial import cKDTree

    from warpmuscle.geometry import fusiform_profile

    path = np.array([[0.0, 0.0, 0.0], [0.0, 0.0, -0.40], [0.03, 0.0, -0.46], [0.035, 0.0, -0.52]])

    def dense(c):
        t = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(c, axis=0), axis=1))])
        u = np.linspace(0, t[-1], 4000)
        return cKDTree(np.stack([np.interp(u, t, c[:, k]) for k in range(3)], axis=1))

    ref = dense(fusiform_profile(path, max_radius=0.01, n_along=48, through_path=False)[0])
    for n in (96, 192):
        same = fusiform_profile(path, max_radius=0.01, n_along=n, through_path=False, smoothing_reference=48)[0]
        sharper = fusiform_profile(path, max_radius=0.01, n_along=n, through_path=False)[0]
        assert ref.query(same)[0].max() < 0.5e-3, n  # measured 0.12 mm
        assert ref.query(sharper)[0].max() > 2.5e-3, n  # 3.1 and 4.7 mm
    np.testing.assert_array_equal(fusiform_profile(path, max_radius=0.01, n_along=48, smoothing_reference=48)[0],
                                  fusiform_profile(path, max_radius=0.01, n_along=48)[0])


def test_generated_tubes_hold_their_via_points(lower_limb):
    """Every via point of a generated muscle lies inside its tube or within 1.5 mm of its surface
    (where the bones' clearance pushed the tube off it: the gracilis's tibia via point and the rectus
    femoris's on the patella, 0.4 and 1.2 mm), so the ring
    that holds the muscle there is a section of the tube; the smoothed profile alone left the
    sartorius's tibia via points 11-14 mm outside its 4-5 mm tendon."""
    import trimesh

    s = lower_limb
    checked = 0
    for name, spec in s.muscles.items():
        if not spec.generator or len(spec.path) < 3:
            continue
        m = s.muscle_mesh(name)
        tm = trimesh.Trimesh(m.vertices, m.faces)
        vias = s.path_world(name)[0][1:-1]
        _, d, _ = trimesh.proximity.closest_point(tm, vias)
        assert np.all(tm.contains(vias) | (d < 1.5e-3)), f"{name}: via points {d * 1e3} mm from the surface"
        checked += len(vias)
    assert checked >= 10
    old = load_scene("lower_limb", {"builder.through_via_points": False})  # the builder's option
    assert old.muscles["sart_r"].generator["through_path"] is False
    m = old.muscle_mesh("sart_r")
    tm = trimesh.Trimesh(m.vertices, m.faces)
    vias = s.path_world("sart_r")[0][1:-1]
    _, d, _ = trimesh.proximity.closest_point(tm, vias)
    assert (~tm.contains(vias) & (d > 5e-3)).any()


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


def test_the_rectus_femoris_is_held_through_the_patella_by_its_whole_section(lower_limb, tmp_path):
    """The quadriceps tendon carries the patella (a sesamoid bone): the generated rectus femoris's
    rings on the patella hold the fibres of a slice that passes through each ring, not only the
    surface nearest the via point; no other muscle of the scene holds fibres anywhere between its
    ends, and a via point on the femur or tibia holds the surface alone."""
    from warpmuscle.setup import held_slices, preprocess_setup, resolve_muscle

    for name in lower_limb.muscles:
        su = resolve_muscle(lower_limb, name)
        bodies = {su.holds[k][1] for k in su.section_holds}
        assert bodies == ({"patella_r"} if name == "recfem_r" else set()), name
    su = resolve_muscle(lower_limb, "recfem_r")
    assert len(su.section_holds) == 3 and len(su.holds) == 3
    assert lower_limb.muscle("recfem_r").sesamoid_bodies == ("patella_r",)
    # the muscle's own key overrides the builder's option (one field for generated and real muscles)
    off = resolve_muscle(load_scene("lower_limb", {"muscles.recfem_r.sesamoid_bodies": []}), "recfem_r")
    assert off.section_holds == () and len(off.holds) == 3
    fib = preprocess_setup(su, su.params.replace(n_fibres=9), cache_dir=str(tmp_path))
    held = held_slices(su, fib)
    assert {b for _, b in held} == {"patella_r"} and 1 <= len(held) <= 3
    u = np.asarray(fib.field.values)
    for k in su.section_holds:  # each ring's mean field value is a slice's exactly
        ring_u = u[su.holds[k][0]].mean()
        assert np.min(np.abs(fib.slice_values - ring_u)) < 0.02 * np.ptp(fib.slice_values)
    assert any(np.isclose(fib.slice_values, u[su.holds[k][0]].mean(), rtol=0, atol=1e-12).any()
               for k in su.section_holds)


def _rectus_knee_fibre_moment_arm(tmp_path, sesamoids):
    from warpmuscle.study import StudyConfig, run_study

    s = load_scene("lower_limb", {"builder.sesamoid_bodies": sesamoids, "muscles.recfem_r.n_fibres": 25,
                                  "sweeps.knee_flexion.step_deg": 15})
    res = run_study(s, StudyConfig(thresholds_deg=(5,), cache_dir=str(tmp_path / "cache"), muscles=("recfem_r",),
                                   sweeps=("knee_flexion",)))
    angles, ma = res.moment_arms("recfem_r", "knee_flexion", "fibres")
    assert res.frames[("recfem_r", "knee_flexion")].settled.all()
    return np.asarray(angles), np.nanmean(ma, axis=1)


def test_the_rectus_femoris_extends_the_knee_as_mujocos_tendon_does(tmp_path):
    """Through knee flexion 0..90 deg the generated rectus femoris's fibres (mean moment arm) stay
    within 0.7-1.4x of MuJoCo's exact tendon moment arm of the same muscle at every frame (the
    MyoSuite path through the patella, -4.4 .. -2.5 cm). Held at the patella by a surface patch
    alone (no sesamoid bodies) its fibres slid off the patella laterally and fell to about a tenth
    of it at 60 deg (checked here: the old rule fails)."""
    from warpmuscle import myosuite as ms

    pytest.importorskip("myo_sim")
    angles, ours = _rectus_knee_fibre_moment_arm(tmp_path / "new", ["patella_r"])
    ref = ms.mujoco_moment_arms("recfem_r", "knee_angle_r", angles, convention="opensim")
    assert np.all(ref < -0.02)  # an extensor (OpenSim sign) at every frame
    ratio = ours / ref
    assert np.all((ratio > 0.7) & (ratio < 1.4)), (np.round(ours * 100, 2), np.round(ref * 100, 2))
    _, old = _rectus_knee_fibre_moment_arm(tmp_path / "old", [])
    assert np.min(old / ref) < 0.5


def test_a_finer_default_surface_keeps_the_springs_of_the_builders(lower_limb):
    """The sartorius, the short head and the iliacus run a finer surface than the builder's 24 x 48: their
    ``surface_reference`` is the vertex count of the same muscle at the builder's resolution, so the
    springs keep that surface's N/m (the mesh factor's rule) and the finer surface re-discretises
    the same muscle; the bench's mesh factor scales their own resolution."""
    from warpmuscle.bench.accuracy import generated_resolution
    from warpmuscle.scene import load_scene

    coarse = load_scene("lower_limb", {f"muscles.{m}.generator": {"n_around": 24, "n_along": 48}
                                       for m in ("sart_r", "bfsh_r", "iliacus_r")})
    for m in ("sart_r", "bfsh_r", "iliacus_r"):
        assert lower_limb.muscle(m).surface_reference == len(coarse.muscle_mesh(m).vertices), m
        assert len(lower_limb.muscle_mesh(m).vertices) > 1.5 * len(coarse.muscle_mesh(m).vertices), m
    assert lower_limb.muscle("psoas_r").surface_reference is None
    over = generated_resolution(lower_limb, (48, 96))
    assert over["muscles.sart_r.generator"] == {"n_around": 96, "n_along": 384}
    assert over["muscles.bfsh_r.generator"] == {"n_around": 48, "n_along": 192}
    assert over["muscles.psoas_r.generator"] == {"n_around": 48, "n_along": 96}
    assert generated_resolution(lower_limb, (24, 48))["muscles.sart_r.generator"] == {"n_around": 48, "n_along": 192}


@pytest.mark.parametrize("name", ["lower_limb", "bp3d_knee"])
def test_reach_boxes_from_the_bones_hulls_equal_those_of_every_vertex(name):
    """``Scene.reachable_bones`` carries only each bone's convex-hull vertices through the sweeps:
    their bounding box at every frame is the one of all the mesh's vertices, float for float (a
    rigid motion's extremes lie on the hull), at a fraction of the points."""
    s = load_scene(name)
    checked = 0
    for body, b in s.bodies.items():
        if b.mesh is None:
            continue
        v, h = s.bone_mesh(body).vertices, s._hull_vertices(body)
        assert len(h) < len(v)
        for sw in s.sweeps:
            pose = s.skeleton.poses(s.sweep_q(sw))[body]
            full, hull = pose.apply(v), pose.apply(h)
            np.testing.assert_array_equal(full.min(axis=1), hull.min(axis=1))
            np.testing.assert_array_equal(full.max(axis=1), hull.max(axis=1))
            checked += 1
    assert checked >= 4


def test_a_generated_muscle_read_from_the_mesh_cache_is_the_one_made(tmp_path, monkeypatch):
    """lower_limb's tubes are kept in the mesh cache: the second scene reads them (without making
    them again), and gets the surface, its intake report and the generator's facts (attachment
    radii among them) of the first, float for float; another generator option is another entry."""
    import warpmuscle.scene as S

    made = load_scene("lower_limb", mesh_cache=tmp_path)
    want = {m: made.muscle_mesh(m) for m in ("gem_r", "sart_r")}
    assert len(list(tmp_path.glob("generated-*.npz"))) == 2
    read = load_scene("lower_limb", mesh_cache=tmp_path)
    generate = S.generate_muscle_mesh

    def not_again(scene, spec):
        raise AssertionError(f"{spec.name} made again instead of read from the cache")

    monkeypatch.setattr(S, "generate_muscle_mesh", not_again)
    for m, a in want.items():
        b = read.muscle_mesh(m)
        assert b.vertices.tobytes() == a.vertices.tobytes() and b.faces.tobytes() == a.faces.tobytes()
        assert b.report == a.report and b.name == a.name
        assert read.generated[m] == made.generated[m]
        assert [type(v) for v in read.generated[m].values()] == [type(v) for v in made.generated[m].values()]
    monkeypatch.setattr(S, "generate_muscle_mesh", generate)
    other = load_scene("lower_limb", {"muscles.gem_r.generator.clearance": 0.002}, mesh_cache=tmp_path)
    assert other.muscle_mesh("gem_r").vertices.tobytes() != want["gem_r"].vertices.tobytes()
    assert len(list(tmp_path.glob("generated-*.npz"))) == 3
