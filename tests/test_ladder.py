"""The ladder of fibre models (sim.model): the kinematic blend's exact cases, bones kept out, rungs that
must agree, ``auto``'s choice and every rung writing the standard run file. Small on purpose: a
capsule scene, 9 fibres x 5 slices, 4 frames."""

import dataclasses
import json
import textwrap

import h5py
import numpy as np
import pytest
import trimesh

from warpmuscle import ladder as LD
from warpmuscle.config import parse_assignments
from warpmuscle.errors import ConfigError, ParameterError
from warpmuscle.geometry import capsule
from warpmuscle.h5.run import write_run
from warpmuscle.scene import Scene, load_scene
from warpmuscle.setup import resolve_muscle
from warpmuscle.sim import SimParams
from warpmuscle.sim.sweep import SweepSettings
from warpmuscle.simulate import preprocess_scene, simulate_sweep
from warpmuscle.study import StudyConfig, run_study

SETTINGS = SweepSettings(min_substeps=150, max_substeps=1500)
SLOW = SweepSettings(min_substeps=1000, max_substeps=3000)  # the default settle tolerances
CALM = SimParams(gravity=(0.0, 0.0, 0.0), fibre_pretension=0.0)  # the rest shape is an equilibrium


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    """Two capsule bones on a hinge about y (upper, lower) and a body fixed to the lower one (tip);
    muscles: ``outer`` and ``inner`` cross the hinge on either side, ``shank`` runs lower -> tip."""
    tmp = tmp_path_factory.mktemp("ladder")
    v, f = capsule(length=200.0, radius=15.0, n_around=16, n_along=20)
    trimesh.Trimesh(v + [0, 0, 120.0], f).export(tmp / "upper.stl")
    trimesh.Trimesh(v - [0, 0, 120.0], f).export(tmp / "lower.stl")
    mv, mf = capsule(length=150.0, radius=6.0, n_around=16, n_along=24)
    trimesh.Trimesh(mv + [-23.0, 0, 0], mf).export(tmp / "inner.stl")
    trimesh.Trimesh(mv + [30.0, 0, 0], mf).export(tmp / "outer.stl")
    sv, sf = capsule(length=100.0, radius=6.0, n_around=16, n_along=20)
    trimesh.Trimesh(sv + [30.0, 0, -150.0], sf).export(tmp / "shank.stl")
    muscle = textwrap.dedent("""
        [muscles.{name}]
        mesh = "{name}.stl"
        origin = {{ body = "{o}", end = "max", distance = 10, axis = [0, 0, 1] }}
        insertion = {{ body = "{i}", end = "min", distance = 10, axis = [0, 0, 1] }}
        n_slices = 5
        n_fibres = 9
    """)
    text = textwrap.dedent("""
        [scene]
        name = "ladder_test"
        description = "two capsule bones on a hinge, a third body fixed to the lower one"
        units = "mm"
        [bodies.upper]
        mesh = "upper.stl"
        [bodies.lower]
        mesh = "lower.stl"
        parent = "upper"
        [bodies.tip]
        parent = "lower"
        [joints.hinge]
        body = "lower"
        anchor = [0, 0, 0]
        axis = [0, 1, 0]
        range_deg = [0, 90]
        [sweeps.flexion]
        joint = "hinge"
        range_deg = [0, 90]
        step_deg = 30
    """) + "".join(muscle.format(name=n, o=o, i=i) for n, o, i in
                   (("outer", "upper", "lower"), ("inner", "upper", "lower"), ("shank", "lower", "tip")))
    (tmp / "scene.toml").write_text(text)
    sc = load_scene(tmp / "scene.toml")
    fibres = preprocess_scene(sc, cache_dir=str(tmp / "cache"))
    return sc, fibres, tmp


def _bone_distance(sc, body, points):
    """(F, n) signed distance [m] of world points (F, n, 3) to ``body`` posed at each frame."""
    from warpmuscle.kernels.sdf import BoneSurface, signed_distance

    sw = sc.sweeps["flexion"]
    P = sc.skeleton.poses({sw.joint: sw.angles})[body]
    m = sc.bone_mesh(body)
    surf = BoneSurface(m.vertices, m.faces)
    local = np.einsum("fji,fnj->fni", P.R, points - P.t[:, None, :])
    d, _ = signed_distance(surf, local.reshape(-1, 3), max_dist=0.5)
    return d.reshape(points.shape[:2])


def test_screw_power_ends_and_halves():
    """D^0 = I and D^1 = D exactly; two half powers compose to D (a rotation with translation)."""
    from scipy.spatial.transform import Rotation

    R = Rotation.from_rotvec([[0.3, -1.1, 0.5]]).as_matrix()
    t = np.array([[0.02, -0.01, 0.05]])
    p = np.random.default_rng(0).normal(size=(7, 3)) * 0.1
    np.testing.assert_allclose(LD.relative_power(R, t, np.zeros(7), p)[0], p, atol=1e-15)
    np.testing.assert_allclose(LD.relative_power(R, t, np.ones(7), p)[0], p @ R[0].T + t[0], atol=1e-14)
    half = LD.relative_power(R, t, np.full(7, 0.5), p)[0]
    np.testing.assert_allclose(LD.relative_power(R, t, np.full(7, 0.5), half)[0], p @ R[0].T + t[0], atol=1e-14)


def test_screw_blend_kernel_equals_the_numpy_formula():
    """The kernel's D^w p, moved by an outer motion, against the formula in numpy (float64), with a
    rotation below the series' switch (1e-4 rad) and one above; a segment with no relative motion
    moves its points rigidly with the outer motion (to rounding)."""
    from scipy.spatial.transform import Rotation

    from warpmuscle.kernels.blend import screw_blend

    rng = np.random.default_rng(1)
    F, n = 3, 40
    phi = np.array([[0.0, 0.0, 0.0], [3e-5, -2e-5, 1e-5], [0.4, 1.3, -0.7]])
    R, t = Rotation.from_rotvec(phi).as_matrix(), rng.normal(size=(F, 3)) * 0.05
    Ro, to = Rotation.from_rotvec(rng.normal(size=(F, 3))).as_matrix(), rng.normal(size=(F, 3))
    p, w = rng.normal(size=(n, 3)) * 0.1, rng.uniform(size=n)
    seg = np.arange(n) % 2
    got = screw_blend(p, seg, w, [(Ro, to), (Ro, to)], [(R, t), None])

    def power(f, wi, x):  # exp(w log D) by the matrix exponential of the twist
        from scipy.linalg import expm, logm

        T = np.eye(4)
        T[:3, :3], T[:3, 3] = R[f], t[f]
        return (expm(wi * np.real(logm(T))) @ np.append(x, 1.0))[:3]

    for f in range(F):
        for i in range(n):
            want = Ro[f] @ (power(f, w[i], p[i]) if seg[i] == 0 else p[i]) + to[f]
            np.testing.assert_allclose(got[f, i], want, rtol=0, atol=1e-12)
    rigid = np.einsum("fij,nj->fni", Ro, p) + to[:, None]
    np.testing.assert_allclose(got[:, seg == 1], rigid[:, seg == 1], rtol=0, atol=1e-15)


def test_surface_volumes_kernel_equals_the_divergence_sum():
    """Enclosed volume per frame: a unit cube scaled by frame, and a capsule against the numpy sum."""
    from warpmuscle.kernels.blend import surface_volumes

    box = trimesh.creation.box(extents=(1.0, 2.0, 3.0))
    x = np.stack([box.vertices * s for s in (1.0, 0.5, 2.0)])
    np.testing.assert_allclose(surface_volumes(x, box.faces), [6.0, 0.75, 48.0], rtol=1e-12)
    v, f = capsule(length=100.0, radius=6.0, n_around=16, n_along=24)
    want = np.einsum("ni,ni->n", v[f[:, 0]], np.cross(v[f[:, 1]], v[f[:, 2]])).sum() / 6.0
    np.testing.assert_allclose(surface_volumes(v[None], f), [want], rtol=1e-12)


def test_kinematic_rest_references_are_cached_and_change_nothing(scene, tmp_path):
    """The projection's rest references kept in the bone cache: the second call reads them, and
    every output equals a call that searches them afresh (and one with the cache cold)."""
    sc, fibres, _ = scene
    setup, fib = resolve_muscle(sc, "inner"), fibres["inner"]
    fresh = LD.kinematic_frames(sc, "flexion", setup, fib, SimParams(), "inner/default")
    cold = LD.kinematic_frames(sc, "flexion", setup, fib, SimParams(), "inner/default", cache_dir=tmp_path)
    files = sorted(p.name for p in tmp_path.iterdir())
    assert len(files) == 2 and all(f.startswith("kinematic-rest-") for f in files)  # surface, inner nodes
    warm = LD.kinematic_frames(sc, "flexion", setup, fib, SimParams(), "inner/default", cache_dir=tmp_path)
    assert sorted(p.name for p in tmp_path.iterdir()) == files
    for fr in (cold, warm):
        assert fr.stats["projected_point_frames"] == fresh.stats["projected_point_frames"] > 0
        assert np.array_equal(fr.surface, fresh.surface) and np.array_equal(fr.fibre_nodes, fresh.fibre_nodes)
    # the warm call reads the file: references claiming every point far from the bones skip them all
    for name in files:
        with np.load(tmp_path / name) as z:
            d = dict(z)
        np.savez(tmp_path / name, key=d["key"], d=np.full_like(d["d"], 1.0))
    tampered = LD.kinematic_frames(sc, "flexion", setup, fib, SimParams(), "inner/default", cache_dir=tmp_path)
    assert tampered.stats["projected_point_frames"] < fresh.stats["projected_point_frames"]


def test_kinematic_is_exactly_rigid_on_one_moving_body(scene):
    """Origin and insertion on the same moving body: every node and vertex moves rigidly with it."""
    sc, fibres, _ = scene
    setup = dataclasses.replace(resolve_muscle(sc, "shank"), insertion_body="lower")
    fib = fibres["shank"]
    fr = LD.kinematic_frames(sc, "flexion", setup, fib, SimParams(), "shank/default")
    sw = sc.sweeps["flexion"]
    P, P0 = sc.skeleton.poses({sw.joint: sw.angles})["lower"], sc.skeleton.poses()["lower"]
    rigid = lambda x: P.apply(P0.inverse_apply(x[None])[0])  # noqa: E731
    assert np.ptp(np.rad2deg(sw.angles)) == pytest.approx(90.0)
    np.testing.assert_allclose(fr.fibre_nodes, rigid(fib.fibre_nodes.reshape(-1, 3)).reshape(fr.fibre_nodes.shape),
                               rtol=0, atol=1e-12)
    np.testing.assert_allclose(fr.surface, rigid(fib.mesh.vertices), rtol=0, atol=1e-12)
    np.testing.assert_allclose(fr.volume, fib.mesh.volume(), rtol=1e-9)


def test_kinematic_keeps_nodes_outside_bones(scene):
    """On the inside of the bend the blend alone drives nodes into the bones; the rung projects
    every free vertex and inner fibre node back out to the contact margin."""
    sc, fibres, _ = scene
    setup, fib = resolve_muscle(sc, "inner"), fibres["inner"]
    sw = sc.sweeps["flexion"]
    poses, rest = sc.skeleton.poses({sw.joint: sw.angles}), sc.skeleton.poses()
    ctl = LD._controls(setup, fib, rest, sc.skeleton)
    motions = {b: LD.body_motion(poses, rest, b) for b in ("upper", "lower")}
    raw = LD.blend_points(fib.mesh.vertices, fib.field.values, ctl, motions)
    assert min(_bone_distance(sc, b, raw).min() for b in ("upper", "lower")) < 0  # the case is real
    fr = LD.kinematic_frames(sc, "flexion", setup, fib, SimParams(), "inner/default")
    assert fr.stats["projected_point_frames"] > 0
    free = np.setdiff1d(np.arange(len(fib.mesh.vertices)), np.concatenate([fib.origin, fib.insertion]))
    inner_nodes = fr.fibre_nodes[:, 1:-1].reshape(len(sw.angles), -1, 3)
    margin = SimParams().contact_margin
    for b in ("upper", "lower"):
        assert _bone_distance(sc, b, fr.surface[:, free]).min() > 0.5 * margin
        assert _bone_distance(sc, b, inner_nodes).min() > 0.5 * margin


def _project_every_point(points, surfaces, poses, margin, passes=6):
    """The reference for project_out: each frame, every point queried against every bone (5 cm
    search), then again the points just moved, until none moves."""
    for f in range(points.shape[0]):
        x, last = points[f], np.ones(points.shape[1], bool)
        for _ in range(passes):
            now = np.zeros_like(last)
            for body, surf in surfaces.items():
                R, t = poses[body].R[f], poses[body].t[f]
                local = (x - t) @ R
                idx = np.flatnonzero(last)
                d, c = LD._distance(surf, local[idx], 0.05)
                bad = d < margin - 1e-7
                ni, c, d = idx[bad], c[bad], d[bad]
                u = local[ni] - c
                u /= np.maximum(np.linalg.norm(u, axis=1, keepdims=True), 1e-300)
                u[d < 0] *= -1
                x[ni] = (c + margin * u) @ R.T + t
                now[ni] = True
            if not now.any():
                break
            last = now


def test_projection_skips_queries_but_moves_points_as_a_full_search(scene):
    """project_out queries only the points that can have come within the margin of a bone (known
    distances carried frame to frame, searches no wider than needed) and moves exactly the points,
    to exactly the places, that querying every point against every bone at every pass gives."""
    sc, fibres, _ = scene
    setup, fib = resolve_muscle(sc, "inner"), fibres["inner"]
    sw = sc.sweeps["flexion"]
    angles = np.linspace(0.0, sw.angles[-1], 10)
    poses, rest = sc.skeleton.poses({sw.joint: angles}), sc.skeleton.poses()
    ctl = LD._controls(setup, fib, rest, sc.skeleton)
    motions = {b: LD.body_motion(poses, rest, b) for b in ("upper", "lower")}
    raw = LD.blend_points(fib.mesh.vertices, fib.field.values, ctl, motions)
    bones = LD._bone_surfaces(sc, ("upper", "lower"))
    margin = SimParams().contact_margin
    want = raw.copy()
    _project_every_point(want, bones, poses, margin)
    counts = {}
    got = raw.copy()
    moved = LD.project_out(got, fib.mesh.vertices, bones, poses, rest, margin, counts=counts)
    assert moved > 0 and not np.array_equal(got, raw)  # the case is real
    # the kernel moves points in float32 (as every bone query), the reference transforms in float64:
    # the same points move, to the same places, except where a point is equally near two faces (this
    # scene is mirror-symmetric, so some points lie on the plane between two closest points): those
    # go to the other one, at the same clearance; and where the passes end with a point still pushed
    # from bone to bone (the inner bend's gap), which the kernel then clears sideways: never closer
    np.testing.assert_array_equal((got != raw).any(axis=2), (want != raw).any(axis=2))
    off = np.abs(got - want).max(axis=2) > 2e-6
    assert off.mean() < 0.005, off.sum()

    def clearance(x):
        out = np.full(x.shape[:2], np.inf)
        for body, surf in bones.items():
            local = np.einsum("fji,fnj->fni", poses[body].R, x - poses[body].t[:, None, :])
            out = np.minimum(out, LD._distance(surf, local.reshape(-1, 3), 0.05)[0].reshape(x.shape[:2]))
        return out

    assert (clearance(got)[off] >= clearance(want)[off] - 2e-6).all()
    assert clearance(got).min() > clearance(want).min()  # the wedged points are the case
    # the same kernel with every point searched 5 cm at every pass: the skipping is exact
    every = raw.copy()
    LD.project_out(every, fib.mesh.vertices, bones, poses, rest, margin, search=0.05, skip=False)
    np.testing.assert_array_equal(got, every)
    # what a full search costs: every point against both bones in the first pass of every frame
    assert counts["queries"] < 0.5 * len(angles) * raw.shape[1] * 2


def test_projection_pushes_out_a_point_inside_a_bone_at_rest_that_rides_with_it(scene):
    """A point inside a bone at rest (segmentations overlap) and carried rigidly with it has not
    moved against the bone, yet it must be pushed out at every frame: a known distance inside the
    margin is no reason to skip (the projection kept such points inside before: 4450 node-frames of
    bp3d_leg's rectus femoris, up to 13.9 mm inside the femur)."""
    sc, _, _ = scene
    sw = sc.sweeps["flexion"]
    angles = np.linspace(0.0, sw.angles[-1], 5)
    poses, rest = sc.skeleton.poses({sw.joint: angles}), sc.skeleton.poses()
    bones = LD._bone_surfaces(sc, ("upper", "lower"))
    margin = SimParams().contact_margin
    R, t = LD.body_motion(poses, rest, "lower")  # the lower bone's world motion from rest
    # 9-15 mm deep; the first on the bone's axis, where Warp's face-normal sign says "outside"
    # (docs/ladder.md: such answers are asked again with the ray-cast sign)
    p0 = np.array([[0.0, 0.0, -0.12], [0.005, 0.0, -0.10], [0.0, 0.006, -0.15]])
    assert (_bone_distance(sc, "lower", np.broadcast_to(p0, (len(sw.angles), 3, 3)).copy())[0] < -0.008).all()
    pts = np.einsum("fij,nj->fni", R, p0) + t[:, None, :]
    moved = LD.project_out(pts, p0, {"lower": bones["lower"]}, poses, rest, margin)
    assert moved == pts.shape[0] * pts.shape[1]
    local = np.einsum("fji,fnj->fni", poses["lower"].R, pts - poses["lower"].t[:, None, :])
    d = LD._distance(bones["lower"], local.reshape(-1, 3), 0.05)[0]
    np.testing.assert_allclose(d, margin, atol=1e-6)


def test_all_rungs_agree_for_a_muscle_that_does_not_cross(scene, monkeypatch):
    """A muscle whose ends ride on bodies the hinge moves together: path and kinematic move it
    exactly rigidly (zero fibre moment arm); the two simulated rungs agree with them up to how far a
    quasi-statically settled soft body creeps (measured: 3-6 mm, under 0.2 cm of moment arm)."""
    sc, fibres, _ = scene
    assert not sc.crosses("shank", "flexion")
    setup, fib = resolve_muscle(sc, "shank"), fibres["shank"]
    got = {"path": LD.path_frames(sc, "flexion", setup, fib, CALM, "shank/x"),
           "kinematic": LD.kinematic_frames(sc, "flexion", setup, fib, CALM, "shank/x"),
           "surface": LD.surface_frames(sc, "flexion", [(setup, fib, CALM, "shank/x")], SLOW)[0]}
    monkeypatch.setattr(Scene, "crosses", lambda self, m, s: True)  # simulate_sweep skips it otherwise
    got["full"] = simulate_sweep(sc, "flexion", {"shank": fib}, {"x": CALM}, SLOW)[0]
    assert got["full"].settled.all() and got["surface"].settled.all()
    for rung, fr in got.items():
        assert fr.stats.get("model", "full") == rung
        np.testing.assert_allclose(LD.fibre_moment_arm(fr), 0.0, atol=1e-9 if rung in ("path", "kinematic") else 3e-3,
                                   err_msg=rung)
    for rung in ("surface", "full"):
        np.testing.assert_allclose(got[rung].fibre_nodes, got["kinematic"].fibre_nodes, atol=1e-2, err_msg=rung)
        np.testing.assert_allclose(got[rung].fibre_nodes[0], got["kinematic"].fibre_nodes[0], atol=1e-6, err_msg=rung)


@pytest.fixture(scope="module")
def ladder_runs(scene):
    """One study of ``outer`` with every rung (and ``auto:0``) as a variant, written to run files."""
    sc, _, tmp = scene
    models = {r: SimParams(model=r) for r in LD.RUNGS}
    models["auto0"] = SimParams(model="auto:0")
    cfg = StudyConfig(muscles=("outer",), sweeps=("flexion",), thresholds_deg=(5.0,), sweep=SETTINGS,
                      cache_dir=str(tmp / "cache"))
    res = run_study(sc, cfg, variants=models)
    paths = {}
    for label, r in res.items():
        paths[label] = tmp / f"run_{label}.h5"
        write_run(paths[label], r, sc, dataclasses.replace(cfg, sim=models[label]))
    return res, paths


def _datasets(path):
    out = set()
    with h5py.File(path, "r") as h5:
        h5.visititems(lambda name, obj: out.add(name) if isinstance(obj, h5py.Dataset) else None)
    return out


def test_auto_with_zero_tolerance_picks_full(ladder_runs):
    """``auto:0`` accepts no cheaper rung (each misses full on the probe) and says so in the file."""
    res, paths = ladder_runs
    fr = res["auto0"].frames[("outer", "flexion")]
    probe = fr.stats["model_probe"]
    assert fr.stats["model"] == "full" and probe["tolerance_cm"] == 0.0
    assert all(probe["error_cm"][r] > 0 for r in ("path", "kinematic", "surface"))
    with h5py.File(paths["auto0"], "r") as h5:
        g = h5["muscles/outer/flexion/simulation"]
        assert g.attrs["model"] == "full" and json.loads(g.attrs["model_probe"])["tolerance_cm"] == 0.0
    # the choice is full's own numbers: the same as the plain full variant
    np.testing.assert_allclose(fr.fibre_nodes, res["full"].frames[("outer", "flexion")].fibre_nodes, atol=1e-12)
    assert "auto chose full" in LD.summary(res["auto0"].frames)


def test_every_rung_writes_the_standard_run_file(ladder_runs):
    """Each rung's run file holds exactly full's datasets and metrics rows, and names its rung."""
    res, paths = ladder_runs
    want = _datasets(paths["full"])
    assert "muscles/outer/flexion/fibres/moment_arm_smoothed" in want
    rows = {(r["line"], r["method"]) for r in res["full"].metrics}
    for rung in LD.RUNGS:
        assert _datasets(paths[rung]) == want, rung
        assert {(r["line"], r["method"]) for r in res[rung].metrics} == rows, rung
        with h5py.File(paths[rung], "r") as h5:
            assert h5["muscles/outer/flexion/simulation"].attrs["model"] == rung
    # the rungs are different models: the path's fibres are one line, the others have a spread
    spread = {r: np.ptp(res[r].analyses[("outer", "flexion")].lines["fibres"].lengths, axis=1).max() for r in LD.RUNGS}
    assert spread["path"] < 1e-12 < min(spread[r] for r in ("kinematic", "surface", "full"))


def test_model_values_are_checked_with_suggestions(scene):
    """Typos in sim.model fail early with the nearest name; per-muscle entries name real muscles."""
    with pytest.raises(ParameterError, match="did you mean 'kinematic'"):
        LD.parse_model("kinematc")
    with pytest.raises(ParameterError, match="only 'auto' takes a tolerance"):
        LD.parse_model("path:0.1")
    assert LD.parse_model("outer=kinematic, auto:0.5") == (("auto", 0.5), {"outer": ("kinematic", None)})
    assert LD.rung_of(SimParams(model="outer=path, surface"), "inner") == ("surface", None)
    with pytest.raises(ConfigError, match="sim.model"):
        parse_assignments(["sim.model=ful"])
    sc, fibres, _ = scene
    with pytest.raises(ParameterError, match="did you mean 'outer'"):
        simulate_sweep(sc, "flexion", {"outer": fibres["outer"]}, {"x": SimParams(model="outr=path")}, SETTINGS)


def test_bench_ladder_charts_every_rung(scene):
    """``bench ladder`` on the capsule scene: full is its own reference (0 cm), the fronts hold the
    cheapest rung and full, the cheapest-within answers are rungs, and the chart shows four rungs."""
    from warpmuscle.bench import ladder as LB

    sc, _, tmp = scene
    res = LB.run(scenes=(str(sc.path),), muscles=("outer",), cache_dir=str(tmp / "cache"), log=lambda *a: None)
    (row,) = res["rows"]
    assert row["error_cm"]["full"] == 0.0 and row["pareto"][-1] == "full"
    assert row["pareto"][0] == min(LD.RUNGS, key=lambda r: row["wall_s"][r])
    assert row["cheapest_within_0.5cm"] in LD.RUNGS and row["cheapest_within_0.1cm"] in LD.RUNGS
    assert LB.pareto({"a": (1, 2), "b": (2, 1), "c": (3, 3)}) == ["a", "b"]
    fig = LB.figure(res)
    assert len(fig.axes[0].collections) == len(LD.RUNGS)
    assert "Pareto front of the totals" in LB.report(res)


def test_a_parallel_run_sends_its_loaded_scene_and_equals_one_process(scene, tmp_path):
    """A scene that pickles (this TOML scene, bp3d_leg) reaches the workers as the parent loaded it
    (bp3d_leg: 6.4 s to load, 0.001 s to unpickle), one that does not (lower_limb's builder
    closures) is loaded again; either way two workers write the datasets of one process bit for bit."""
    from warpmuscle.study import _scene_blob, run_to_file

    sc, _, tmp = scene
    assert _scene_blob(sc) is not None and _scene_blob(load_scene("lower_limb")) is None
    cfg = StudyConfig(thresholds_deg=(5.0,), cache_dir=str(tmp / "cache"), sweep=SETTINGS)
    out = {}
    for n in (1, 2):
        path = tmp_path / f"w{n}.h5"
        run_to_file(str(tmp / "scene.toml"), cfg, path, workers=n)
        with h5py.File(path, "r") as h5:
            d = {}
            h5.visititems(lambda k, o: d.__setitem__(k, o[()]) if isinstance(o, h5py.Dataset) else None)
        out[n] = d
    assert out[1].keys() == out[2].keys() and any(k.endswith("fibres/moment_arm") for k in out[1])
    for k in out[1]:
        assert np.asarray(out[1][k]).tobytes() == np.asarray(out[2][k]).tobytes(), k
