"""The study pipeline: moment arms against MuJoCo, a small run's HDF5 schema, and the report."""

import h5py
import numpy as np
import pytest

pytest.importorskip("mujoco")

from warpmuscle import lines as L  # noqa: E402
from warpmuscle.scene import load_scene  # noqa: E402
from warpmuscle.h5.run import write_run  # noqa: E402
from warpmuscle.study import StudyConfig, kinematics_for, run_study  # noqa: E402


@pytest.fixture(scope="module")
def leg():
    return load_scene("lower_limb")


def _path_line(scene, muscle, sweep):
    """The muscle's model path (its sites) as an action line of bone-fixed points."""
    spec = scene.muscle(muscle)
    kin = kinematics_for(scene, sweep)
    pts = scene.path_world(muscle, scene.sweep_q(sweep))  # (F, C, 3)
    bodies = list(dict.fromkeys(b for b, _ in spec.path))
    idx = np.array([bodies.index(b) for b, _ in spec.path])
    F = pts.shape[0]
    line = L.ActionLine("path", pts[:, None], np.broadcast_to(idx, (F, 1, len(idx))).copy(), bodies)
    return kin, line


def test_via_point_moment_arms_equal_mujoco(leg):
    """For every sites-only MyoSuite muscle, the moment arms of its path by finite differences,
    fixed topology and virtual work equal MuJoCo's tendon moment arms over both sweeps (1e-4 m)."""
    from tests.scenes.scenes_helpers import sites_only_crossings
    from warpmuscle.myosuite import mujoco_moment_arms

    checked = 0
    for name, sw in sites_only_crossings(leg):
        kin, line = _path_line(leg, name, sw)
        ref = mujoco_moment_arms(name, leg.sweeps[sw].joint, leg.sweeps[sw].angles, convention="opensim")
        vw = L.moment_arm_virtual_work(line, kin)[:, 0]
        ft = L.moment_arm_fixed_topology(line, kin)[:, 0]
        fd = L.moment_arm_fd(line.lengths, kin.angles)[:, 0]
        np.testing.assert_allclose(vw, ref, atol=1e-4, err_msg=f"{name} {sw} virtual work")
        np.testing.assert_allclose(ft, ref, atol=1e-4, err_msg=f"{name} {sw} fixed topology")
        # finite differences along a 5 deg sweep: second-order error, looser
        np.testing.assert_allclose(fd[1:-1], ref[1:-1], atol=1e-3, err_msg=f"{name} {sw} fd")
        checked += 1
    assert checked >= 5


@pytest.fixture(scope="module")
def small_run(tmp_path_factory):
    """A small real run: two muscles of the default scene, coarse sweeps, few fibres."""
    tmp = tmp_path_factory.mktemp("run")
    over = {"muscles.gem_r.n_fibres": 16, "muscles.bfsh_r.n_fibres": 16, "muscles.bfsh_r.n_slices": 8,
            "sweeps.hip_flexion.step_deg": 25, "sweeps.knee_flexion.step_deg": 15}
    scene = load_scene("lower_limb", over)
    cfg = StudyConfig(muscles=("gem_r", "bfsh_r"), thresholds_deg=(2, 10), cache_dir=str(tmp / "cache"))
    out = tmp / "run.h5"
    res = run_study(scene, cfg)
    write_run(out, res, scene, cfg)
    return res, out, tmp


def test_run_writes_the_documented_schema(small_run):
    """The run file has the root attributes, every documented group and dataset, units and dims."""
    res, out, _ = small_run
    with h5py.File(out) as h5:
        for a in ("format", "format_version", "package_versions", "git_revision", "created_utc", "command_line",
                  "device", "seed", "scene_text", "config", "sign_convention"):
            assert a in h5.attrs, a
        assert h5.attrs["format"] == "warpmuscle-run"
        assert set(h5["muscles"]) == {"gem_r", "bfsh_r"}
        assert set(h5["muscles/gem_r"]) == {"hip_flexion"} and set(h5["muscles/bfsh_r"]) == {"knee_flexion"}
        g = h5["muscles/bfsh_r/knee_flexion"]
        F = len(g["angle"])
        assert F == 7 and g["angle"].attrs["unit"] == "rad"
        for line in [t for t in L.LINE_TYPES if t != "fibres"] + ["adaptive_2deg", "adaptive_10deg",
                                                                   "adaptive_thesis_2deg", "adaptive_thesis_10deg"]:
            for ds in ("length", "moment_arm", "moment_arm_smoothed", "moment_arm_fixed_topology"):
                assert g[f"lines/{line}/{ds}"].shape == (F,), (line, ds)
                assert g[f"lines/{line}/{ds}"].attrs["unit"] == "m"
        assert g["lines/adaptive_thesis_2deg/via_point_count"].shape == (F,)
        assert g["fibres/length"].shape == (F, 16) and g["fibres/moment_arm"].shape == (F, 16)
        assert g.attrs["joint"] == "knee_angle_r" and h5.attrs["format_version"] == "2"
        assert g["simulation/volume"].attrs["unit"] == "m^3"
        m = h5["metrics"][()]
        for c in ("muscle", "sweep", "joint", "line", "rms_cm", "std_cm", "in_range", "max_jump_cm",
                  "max_jump_beyond_fibres_cm"):
            assert c in m.dtype.names
        # the jump beyond the fibres' own change is measured for every line and method of a run
        assert np.isfinite(m["max_jump_beyond_fibres_cm"]).all()
        assert {(r["sweep"], r["joint"]) for r in m} == {(b"hip_flexion", b"hip_flexion_r"),
                                                         (b"knee_flexion", b"knee_angle_r")}
        assert len(m) == 2 * 11 * 3  # 2 muscle-sweeps x (7 lines + 2 thresholds x 2 adaptive lines) x 3 methods
        visit = []
        h5.visititems(lambda n, o: visit.append((n, o)) if isinstance(o, h5py.Dataset) else None)
        for n, o in visit:
            assert "unit" in o.attrs, n


def test_run_result_api_and_physics(small_run):
    """The Python result gives angles and moment arms; the simulated worlds stayed healthy."""
    res, _, _ = small_run
    ang, ma = res.moment_arms("bfsh_r", "knee_flexion", "straight")
    assert ang.shape == ma.shape == (7,) and np.isfinite(ma).all()
    ang, fib = res.moment_arms("bfsh_r", "knee_flexion", "fibres")
    assert fib.shape == (7, 16)
    for fr in res.frames.values():
        assert not fr.status["diverged"]
        assert np.abs(fr.volume / fr.rest_volume - 1).max() < 0.05


def test_report_writes_tables_and_figures(small_run):
    """`report` writes CSV and Markdown metrics, the RMS heatmap and one figure per muscle and joint."""
    from warpmuscle.cli import main

    _, out, tmp = small_run
    rep = tmp / "report"
    # the coarse test run leaves frames unsettled: report says so and exits 1 unless allowed
    assert main(["report", str(out), "--output", str(rep), "--allow-unsettled"]) == 0
    names = {p.name for p in rep.iterdir()}
    assert {"metrics.csv", "metrics.md", "rms_heatmap_fd_poly.png", "gem_r_hip_flexion.png",
            "bfsh_r_knee_flexion.png"} <= names
    assert len((rep / "metrics.csv").read_text().splitlines()) == 1 + 66  # 2 x 11 lines x 3 methods
    assert main(["report", str(tmp / "nope.h5"), "--output", str(rep)]) == 2
    assert "max_jump_beyond_fibres_cm" in (rep / "metrics.md").read_text()


def test_report_reads_a_run_file_without_the_newer_metric_column(small_run, tmp_path):
    """A run file written before `max_jump_beyond_fibres_cm` existed still reports (the column as NaN)."""
    import shutil

    from warpmuscle.cli import main
    from warpmuscle.h5.run import read_metrics

    _, out, _ = small_run
    old = tmp_path / "old.h5"
    shutil.copy(out, old)
    with h5py.File(old, "r+") as h5:
        m = h5["metrics"][()]
        names = [n for n in m.dtype.names if n != "max_jump_beyond_fibres_cm"]
        attrs = dict(h5["metrics"].attrs)
        del h5["metrics"]
        h5.create_dataset("metrics", data=m[names])
        h5["metrics"].attrs.update(attrs)
    with h5py.File(old) as h5:
        rows = read_metrics(h5)
    assert rows and all(np.isnan(r["max_jump_beyond_fibres_cm"]) for r in rows)
    assert main(["report", str(old), "--output", str(tmp_path / "rep"), "--allow-unsettled"]) == 0


def test_run_refuses_unknown_muscles_and_sweeps(capsys):
    """Unknown muscle or sweep names are one clear error with a suggestion."""
    from warpmuscle.cli import main

    assert main(["run", "--muscles", "psoas", "--output", "/tmp/x.h5"]) == 2
    assert "did you mean 'psoas_r'" in capsys.readouterr().err
    assert main(["run", "--sweeps", "hip", "--output", "/tmp/x.h5"]) == 2
    assert "no sweep 'hip'" in capsys.readouterr().err


def test_python_api_mirrors_the_command(tmp_path):
    """`wm.load_scene` + `wm.run` give a result whose moment arms are numpy arrays per frame."""
    import warpmuscle as wm

    scene = wm.load_scene("lower_limb", {"muscles.gem_r.n_fibres": 9, "sweeps.hip_flexion.step_deg": 25})
    res = wm.run(scene, output=str(tmp_path / "api.h5"), muscles=("gem_r",), thresholds_deg=(5,),
                 cache_dir=str(tmp_path / "c"))
    ang, r = res.moment_arms("gem_r", "hip_flexion", "adaptive_thesis_5deg", method="fixed_topology")
    assert isinstance(r, np.ndarray) and r.shape == ang.shape == (6,)
    assert (tmp_path / "api.h5").exists()


def _datasets(path) -> dict:
    out = {}
    with h5py.File(path, "r") as h5:
        h5.visititems(lambda n, o: out.__setitem__(n, o[()]) if isinstance(o, h5py.Dataset) else None)
    return out


def test_cli_run_and_api_run_write_the_same_datasets(tmp_path):
    """`warpmuscle run` and `wm.run` with the same inputs write datasets equal bit for bit (one
    study function behind both)."""
    import warpmuscle as wm
    from warpmuscle.cli import main

    over = {"muscles.gem_r.n_fibres": 9, "sweeps.hip_flexion.step_deg": 25}
    cache = str(tmp_path / "c")
    cli_out, api_out = tmp_path / "cli.h5", tmp_path / "api.h5"
    args = ["run", "--muscles", "gem_r", "--thresholds", "3,5", "--cache-dir", cache, "-o", str(cli_out), "-q",
            "--allow-unsettled"]
    assert main(args + [f"--set=scene.{k}={v}" for k, v in over.items()]) == 0
    wm.run(wm.load_scene("lower_limb", over), output=str(api_out), muscles=("gem_r",), thresholds_deg=(3.0, 5.0),
           cache_dir=cache)
    a, b = _datasets(cli_out), _datasets(api_out)
    assert a.keys() == b.keys() and "muscles/gem_r/hip_flexion/fibres/moment_arm" in a
    for name in a:
        assert a[name].dtype == b[name].dtype and a[name].tobytes() == b[name].tobytes(), name


def test_the_improved_lines_settings_are_study_parameters(tmp_path, capsys):
    """``study.adaptive_follow_within_mm`` and ``study.adaptive_reproject_along`` reach the improved
    adaptive line of a run (a sweep can grid over them): the sixth session's line (nearest point,
    angle rules alone) on the same simulation changes the improved line's datasets and nothing
    simulated; bad values are refused by name (exit 2)."""
    from warpmuscle.cli import main

    cache = str(tmp_path / "c")
    common = ["run", "--muscles", "psoas_r", "--thresholds", "3", "--cache-dir", cache, "-q", "--allow-unsettled",
              "--set", "scene.muscles.psoas_r.n_fibres=9", "--set", "scene.sweeps.hip_flexion.step_deg=25"]
    new, old = tmp_path / "new.h5", tmp_path / "old.h5"
    assert main(common + ["-o", str(new)]) == 0
    assert main(common + ["-o", str(old), "--set", "study.adaptive_follow_within_mm=0",
                          "--set", "study.adaptive_reproject_along=\"nearest\""]) == 0
    a, b = _datasets(new), _datasets(old)
    assert a.keys() == b.keys()
    differ = {n for n in a if a[n].tobytes() != b[n].tobytes()}
    assert any("/lines/adaptive_3deg/" in n for n in differ)
    assert not any("/fibres/" in n or "/simulation/" in n or "adaptive_thesis" in n for n in differ)
    for bad in ("study.adaptive_follow_within_mm=-1", "study.adaptive_reproject_along=\"closest\""):
        assert main(common + ["-o", str(tmp_path / "bad.h5"), "--set", bad]) == 2
        assert bad.split("=")[0] in capsys.readouterr().err


def test_real_mesh_scene_runs_end_to_end(tmp_path):
    """The BodyParts3D knee scene (real meshes, a pelvis body without a mesh) runs through the
    whole study with healthy worlds and no fibre node more than 0.5 mm inside a bone at any frame
    (its rectus femoris overlaps the patella and lies in the crevice between patella and femur: -1.4
    mm before the overlaps were cleared at rest and wedged particles resolved); skipped without
    ../shared/data."""
    from warpmuscle.scene import SceneUnavailable

    over = {"muscles.rectus_femoris.n_fibres": 16, "muscles.rectus_femoris.n_slices": 8,
            "sweeps.knee_flexion.step_deg": 30, "sweeps.hip_flexion.step_deg": 40}
    try:
        scene = load_scene("bp3d_knee", over)
    except SceneUnavailable as exc:
        pytest.skip(str(exc))
    res = run_study(scene, StudyConfig(thresholds_deg=(5,), cache_dir=str(tmp_path / "c")))
    assert set(res.analyses) == {("rectus_femoris", "knee_flexion"), ("rectus_femoris", "hip_flexion")}
    for key, fr in res.frames.items():
        assert not fr.status["diverged"] and np.abs(fr.volume / fr.rest_volume - 1).max() < 0.05
        assert fr.clearance_fibres.min() > -5e-4, (key, fr.clearance_fibres)
    _, knee = res.moment_arms("rectus_femoris", "knee_flexion", "fibres")
    assert (knee.mean(axis=1) < 0).all()  # a knee extensor: negative flexion moment arm (OpenSim sign)


def test_the_spectral_step_keeps_bp3d_legs_quadratus_femoris_stable(tmp_path):
    """``sweep.stability_bound = "spectral"`` on the muscle that diverged with the rest state's
    tension in the bound (bp3d_leg's quadratus femoris, NaN at substep 16.1k of its hip sweep): with
    the springs' geometric stiffness at its ceiling the whole sweep runs, every frame settles, no
    particle ends a frame inside a bone, and it steps further than Gershgorin's bound allows
    (bundled data only)."""
    import json

    import h5py

    from warpmuscle.cli import main
    from warpmuscle.sim.solvers import spectral_stability_bounds, world_stability_bounds

    out = tmp_path / "qf.h5"
    assert main(["run", "--scene", "bp3d_leg", "--muscles", "quadratus_femoris", "--sweeps", "hip_flexion",
                 "--thresholds", "5", "-j", "1", "-q", "--cache-dir", str(tmp_path / "c"),
                 "--set", 'sweep.stability_bound="spectral"', "-o", str(out)]) == 0
    with h5py.File(out) as f:
        sim = f["muscles/quadratus_femoris/hip_flexion/simulation"]
        assert json.loads(sim.attrs["status"])["status"] == "ok"
        assert sim["settled"][()].all() and len(sim["settled"][()]) == 26
        assert sim["clearance_fibres"][()].min() > 0.0 and sim["clearance_surface"][()].min() > 0.0  # out of the bones
        dt = json.loads(sim.attrs["stats"])["dt_s"]
    # the same muscle's model: Gershgorin's step is smaller
    from warpmuscle.scene import load_scene
    from warpmuscle.setup import build_scene_model, resolve_bones, resolve_muscle
    from warpmuscle.sim import SimParams
    from warpmuscle.sim.sweep import SweepLoop, SweepSettings
    from warpmuscle.simulate import preprocess_scene

    sc = load_scene("bp3d_leg")
    fib = preprocess_scene(sc, ["quadratus_femoris"], cache_dir=str(tmp_path / "c"))
    model, _ = build_scene_model(resolve_bones(sc), [(resolve_muscle(sc, "quadratus_femoris"),
                                                      fib["quadratus_femoris"], SimParams(), "qf")],
                                 device="cpu", collision="mesh")
    SweepLoop(model, SweepSettings())  # its mass scaling, as the run had it
    gersh, spec = float(world_stability_bounds(model)[0]), float(spectral_stability_bounds(model)[0])
    assert dt == pytest.approx(min(2e-4, 0.9 * spec), rel=1e-5) and dt > 1.05 * 0.9 * gersh


def test_run_on_one_or_two_workers_writes_the_same_datasets(tmp_path):
    """`warpmuscle run --workers 2` (the hip sweep's muscles split between two processes, the knee
    sweep in one of them) equals one process bit for bit, and shares the preprocessing cache."""
    from warpmuscle.cli import main

    cache = str(tmp_path / "c")
    common = ["run", "--muscles", "gem_r,quad_fem_r,bfsh_r", "--thresholds", "5", "--cache-dir", cache, "-q",
              "--allow-unsettled", "--set", "scene.muscles.gem_r.n_fibres=9", "--set", "scene.muscles.bfsh_r.n_fibres=9",
              "--set", "scene.muscles.quad_fem_r.n_fibres=9",
              "--set", "scene.muscles.bfsh_r.n_slices=6", "--set", "scene.sweeps.hip_flexion.step_deg=25",
              "--set", "scene.sweeps.knee_flexion.step_deg=30"]
    one, two = tmp_path / "one.h5", tmp_path / "two.h5"
    assert main(common + ["--workers", "1", "-o", str(one)]) == 0
    assert main(common + ["--workers", "2", "-o", str(two)]) == 0
    a, b = _datasets(one), _datasets(two)
    assert a.keys() == b.keys() and {"muscles/gem_r/hip_flexion/angle", "muscles/bfsh_r/knee_flexion/angle"} <= set(a)
    for name in a:
        assert a[name].dtype == b[name].dtype and a[name].tobytes() == b[name].tobytes(), name
    assert len(list((tmp_path / "c").glob("*.h5"))) == 3  # one cache file per muscle, shared by both runs


def test_parallel_units_are_every_sweep_muscle_pair_once_costliest_first(leg):
    """The workers of a parallel run take (sweep, muscle) units one at a time in this order (list
    scheduling, longest first): every pair the scene simulates exactly once, by falling estimated
    cost (frames x particles), ties in sweep and muscle order."""
    from types import SimpleNamespace

    from warpmuscle.study import work_units

    muscles = list(leg.muscles)
    sizes = {m: 100 * (1 + (i * 3) % 4) for i, m in enumerate(muscles)}  # with ties
    fib = {m: SimpleNamespace(mesh=SimpleNamespace(vertices=np.zeros((sizes[m], 3))), n_slices=2, n_fibres=3)
           for m in muscles}
    units = work_units(leg, fib, muscles, list(leg.sweeps))
    expected = [(s, m) for s in leg.sweeps for m in muscles if leg.crosses(m, s)]
    assert len(units) == len(set(units)) == len(expected) and set(units) == set(expected)
    cost = [len(leg.sweeps[s].angles) * (sizes[m] + 6) for s, m in units]
    assert cost == sorted(cost, reverse=True)
    assert len(set(cost)) < len(cost)  # some ties, kept in sweep then muscle order:
    for a, b in zip(units, units[1:]):
        if cost[units.index(a)] == cost[units.index(b)]:
            key = lambda u: (list(leg.sweeps).index(u[0]), muscles.index(u[1]))  # noqa: E731
            assert key(a) < key(b)


def test_a_warmed_worker_holds_the_scene_its_units_would_load():
    """While the parent preprocesses, each worker of a parallel run is warmed up: a scene that does
    not pickle (lower_limb's builder closures) is loaded there under the run's key, the one its
    units then find instead of loading it again; one that pickles comes with the units, so
    the warm-up leaves it alone."""
    import warpmuscle.study as S

    base = {"scene": "lower_limb", "scene_overrides": None, "key": "warm-test", "config": StudyConfig()}
    S._WORKER_SCENE.clear()
    try:
        S._warm_worker({**base, "load_scene": False})
        assert S._WORKER_SCENE == {}
        S._warm_worker({**base, "load_scene": True})
        sc = S._WORKER_SCENE["warm-test"]
        assert sc.name == "lower_limb" and S._worker_scene({**base, "scene_blob": None}) is sc
    finally:
        S._WORKER_SCENE.clear()
