"""The benchmark harness's pieces on tiny inputs (the benchmarks themselves measure speed)."""

import numpy as np
import pytest


def test_stability_map_marks_divergence_above_the_explicit_bound():
    """On a 2 x 2 map, semi-implicit Euler diverges only where dt exceeds the explicit bound, and
    XPBD at the same dt does not."""
    pytest.importorskip("mujoco")
    from warpmuscle.bench.stability import integrator_map

    res = integrator_map(steps=80, dts=[5e-5, 2e-3], freqs=[1000.0, 3000.0], n_fibres=9, log=lambda *a: None)
    si = np.array(res["semi_implicit"])
    bound = np.array(res["explicit_bound_s"])
    assert not si[0].any() and si[1].all()
    assert (np.array(res["dts"])[1] > bound).all() and (np.array(res["dts"])[0] < bound).all()
    assert not np.array(res["xpbd"]).any()


def test_bench_command_writes_json_with_machine_facts(tmp_path):
    """`warpmuscle bench scaling --quick` writes its JSON (machine, versions, command) and chart."""
    import json

    pytest.importorskip("mujoco")
    from warpmuscle.cli import main

    from warpmuscle.bench.scaling import figure

    assert main(["bench", "scaling", "--quick", "--output", str(tmp_path), "--cache-dir", str(tmp_path / "c")]) == 0
    data = json.loads((tmp_path / "scaling.json").read_text())
    assert data["machine"]["versions"]["warp-lang"] and data["machine"]["cpu_count"]
    assert [r["muscles"] for r in data["muscles"]] == [1, 2, 4]
    assert (tmp_path / "scaling.png").is_file()
    # the chart shows what the JSON holds: one point per batch size, one bar pair per threshold count
    a1, a2 = figure(data).axes
    assert a1.get_xlabel() == "Muscles in one batch" and a1.get_ylabel() == "Simulation time per muscle (s)"
    (curve,) = a1.get_lines()
    np.testing.assert_allclose(curve.get_xdata(), [1, 2, 4])
    np.testing.assert_allclose(curve.get_ydata(), [r["per_muscle_s"] for r in data["muscles"]])
    assert len(a2.patches) == 2 * len(data["thresholds"])

    assert data["peak_memory_mb"] > 0


# ----------------------------------------------------------------------------- convergence study


def _fake_cells(errs_by_value, factor="n_fibres", values=(25, 100, 200), default=100):
    """Cells whose fibre moment arms differ from the finest by known constants [m]."""
    base = np.linspace(0.01, 0.03, 5)
    cells = []
    for v in values:
        off = errs_by_value[v]
        rows = {m: {"fibre_moment_arm_m": (base + off).tolist(), "diverged": False, "steps_per_frame": 200.0,
                    "settled_frames": 5, "frames": 5, "volume_change": 0.0, "n_fibres": 1, "n_slices": 1,
                    "surface_vertices": 1} for m in ("a/hip", "b/hip")}
        cells.append({"scene": "s", "factor": factor, "value": v, "finest": v == values[-1], "default": v == default,
                      "result": {"rows": rows, "wall_s": 1.0}})
    return cells


def test_convergence_table_rows_against_the_finest_value_only():
    """One row per value and muscle; the finest row has zero error, the others their constant
    offset (RMS of a constant = the constant), and the summary names the coarsest converged value."""
    from warpmuscle.bench.accuracy import convergence_table, summary

    cells = _fake_cells({25: 0.004, 100: 0.0005, 200: 0.0})
    rows = convergence_table(cells)
    assert len(rows) == 3 * 2
    got = {(r["value"], r["muscle_sweep"]): r["vs_finest_cm"] for r in rows}
    np.testing.assert_allclose([got[(200, "a/hip")], got[(200, "b/hip")]], 0.0, atol=1e-12)
    np.testing.assert_allclose(got[(25, "a/hip")], 0.4, rtol=1e-9)
    np.testing.assert_allclose(got[(100, "b/hip")], 0.05, rtol=1e-9)
    (s,) = summary(rows)
    assert s["default_converged"] and s["coarsest_converged"] == 100 and s["converged_anywhere"]
    # a factor converged nowhere but at its finest value says so
    (s,) = summary(convergence_table(_fake_cells({25: 0.004, 100: 0.002, 200: 0.0})))
    assert not s["default_converged"] and s["coarsest_converged"] == 200 and not s["converged_anywhere"]
    # a study stopped before the finest cell ran has no errors for that factor, and says so
    part = convergence_table([c for c in _fake_cells({25: 0.004, 100: 0.0005, 200: 0.0}) if not c["finest"]])
    assert len(part) == 4 and all(r["vs_finest_cm"] is None for r in part)
    (s,) = summary(part)
    assert not s["default_converged"] and s["coarsest_converged"] is None


def test_quick_values_are_coarsest_default_finest():
    """--quick keeps each factor's coarsest, default and finest value (the default stays marked);
    of the model ladder it keeps every rung (the rungs are cheap, full is the shared default cell)."""
    from warpmuscle.bench.accuracy import FACTORS, factor_values
    from warpmuscle.ladder import RUNGS

    for f in FACTORS:
        full, d = factor_values(f)
        quick, dq = factor_values(f, quick=True)
        if f == "model":
            assert quick == full == list(RUNGS) and quick[dq] == "full"
            continue
        assert quick == [full[k] for k in sorted({0, d, len(full) - 1})] and quick[dq] == full[d]


def test_contact_factor_changes_the_contact_period_alone():
    """The ``contact`` factor resolves bone contacts every 4, 2 or 1 (default) substeps at the
    default dt, the settle window kept a whole number of contact intervals and buffer swaps; with the
    dt factor the substep counts scale as before, with the contact interval the cell's."""
    from warpmuscle.bench.accuracy import _default_setting, _fmt_value, cells_for, sweep_settings
    from warpmuscle.scene import load_scene
    from warpmuscle.sim.sweep import SweepSettings

    base = SweepSettings()
    assert base.contact_interval == 1
    for ci in (2, 4):
        st = sweep_settings(base, {"contact": ci})
        assert (st.contact_interval, st.dt, st.check_interval, st.min_substeps) == (ci, base.dt, 100, 100)
    odd = sweep_settings(base, {"contact": 3})
    assert odd.contact_interval == 3 and odd.check_interval % 6 == 0 and abs(odd.check_interval - 100) <= 3
    both = sweep_settings(base, {"contact": 2, "dt": 5e-5})  # a quarter of the default (largest) dt
    assert (both.contact_interval, both.dt, both.check_interval, both.min_substeps, both.max_substeps) == \
        (2, 5e-5, 400, 400, 12000)
    assert sweep_settings(base, {"contact": None}) == base == sweep_settings(base, {"contact": 1})
    scene = load_scene("lower_limb")
    cells = [(v, s) for f, v, s in cells_for(scene, quick=True) if f == "contact"]
    assert [v for v, _ in cells] == [4, 1]  # coarsest and default (the default is the finest)
    assert [s["contact"] for _, s in cells] == [4, None] and cells[1][1] == _default_setting(scene)
    assert _fmt_value("contact", 1) == "every 1"


def test_direction_factor_runs_the_sweep_down_and_is_reported_as_a_band():
    """The ``direction`` factor's one other cell runs the sweep down (the default cell is up); its
    rows are printed as the band no other factor converges below, and it supports no default."""
    from warpmuscle.bench.accuracy import cells_for, format_table, summary, sweep_settings
    from warpmuscle.scene import load_scene
    from warpmuscle.sim.sweep import SweepSettings

    base = SweepSettings()
    assert sweep_settings(base, {"direction": "down"}).direction == "down"
    assert sweep_settings(base, {"direction": None}) == base == sweep_settings(base, {"direction": "up"})
    cells = [(v, s) for f, v, s in cells_for(load_scene("lower_limb"), quick=True) if f == "direction"]
    assert [v for v, _ in cells] == ["down", "up"] and [s["direction"] for _, s in cells] == ["down", None]
    rows = [{"scene": "x", "factor": "direction", "value": v, "muscle_sweep": ms, "vs_finest_cm": e,
             "default": v == "up", "finest": v == "up", "wall_s": 1.0, "steps_per_frame": 400, "diverged": False}
            for v, ms, e in (("down", "a knee", 0.84), ("down", "b hip", 0.01), ("up", "a knee", 0.0), ("up", "b hip", 0.0))]
    res = {"scenes": ["x"], "rows": rows, "summary": summary(rows), "step_deg": {"x": 5}, "ladder": {},
           "settle_check": {"max_cm": None}, "supported_defaults": {}}
    text = format_table(res)
    assert "run down moves the worst muscle by 0.840 cm" in text and "NOT converged" not in text


def test_mesh_table_names_the_muscles_that_run_their_own_surface():
    """The mesh rows' values are the builder's resolution; a muscle whose own table names another
    (lower_limb's sartorius, short head and iliacus) is scaled by the row's ratio, and the printed
    table says which run their own, so a reader does not take "24x48" for every muscle's surface."""
    from warpmuscle.bench.accuracy import format_table, own_resolution, summary
    from warpmuscle.scene import load_scene

    own = {m: list(r) for m, r in own_resolution(load_scene("lower_limb")).items() if r != (24, 48)}
    assert own == {"sart_r": [48, 192], "bfsh_r": [24, 96], "iliacus_r": [32, 64]}
    rows = [{"scene": "x", "factor": "mesh", "value": v, "muscle_sweep": "a knee", "vs_finest_cm": e,
             "default": v == [24, 48], "finest": v == [48, 96], "wall_s": 1.0, "steps_per_frame": 400,
             "diverged": False} for v, e in (([24, 48], 0.05), ([48, 96], 0.0))]
    res = {"scenes": ["x"], "rows": rows, "summary": summary(rows), "step_deg": {"x": 5}, "ladder": {},
           "settle_check": {"max_cm": None}, "supported_defaults": {}}
    assert "by default" not in format_table(res)
    text = format_table({**res, "own_resolution": {"x": own}})
    assert "by default bfsh_r runs 24x96, iliacus_r runs 32x64, sart_r runs 48x192" in text


def test_model_factor_is_the_ladder_on_the_speed_accuracy_chart():
    """The model factor's rows against full: per muscle the cheapest rung within 0.1 and 0.5 cm, per
    scene the Pareto front of (cell wall time, worst error); a rung both slower and worse than
    another is off the front. The setting hands the rung to SimParams.model."""
    from warpmuscle.bench.accuracy import convergence_table, ladder_summary, sim_params
    from warpmuscle.sim import SimParams

    assert sim_params(SimParams(), {"model": "kinematic"}).model == "kinematic"
    assert sim_params(SimParams(), {"model": None}).model == SimParams().model
    # offsets [m] per rung and muscle: a needs full; b is within 0.5 cm from kinematic, 0.1 from surface
    offs = {"path": {"a/hip": 0.02, "b/hip": 0.008}, "kinematic": {"a/hip": 0.01, "b/hip": 0.004},
            "surface": {"a/hip": 0.03, "b/hip": 0.0005}, "full": {"a/hip": 0.0, "b/hip": 0.0}}
    walls = {"path": 0.1, "kinematic": 0.5, "surface": 5.0, "full": 20.0}
    base = np.linspace(0.01, 0.03, 5)
    cells = []
    for v in offs:
        rows = {m: {"fibre_moment_arm_m": (base + offs[v][m]).tolist(), "diverged": False, "steps_per_frame": 1.0,
                    "settled_frames": 5, "frames": 5, "volume_change": 0.0, "n_fibres": 1, "n_slices": 1,
                    "surface_vertices": 1} for m in offs[v]}
        cells.append({"scene": "s", "factor": "model", "value": v, "finest": v == "full", "default": v == "full",
                      "result": {"rows": rows, "wall_s": walls[v]}})
    lad = ladder_summary(convergence_table(cells))["s"]
    assert lad["muscles"]["a/hip"]["cheapest_within_0.1_cm"] == "full"
    assert lad["muscles"]["a/hip"]["cheapest_within_0.5_cm"] == "full"
    assert lad["muscles"]["b/hip"]["cheapest_within_0.5_cm"] == "kinematic"
    assert lad["muscles"]["b/hip"]["cheapest_within_0.1_cm"] == "surface"
    # worst errors: path 2 cm, kinematic 1, surface 3 (slower and worse than kinematic), full 0
    assert lad["points"]["surface"] == (5.0, pytest.approx(3.0))
    assert lad["pareto"] == ["path", "kinematic", "full"]
    assert "full_band_cm" not in lad["muscles"]["a/hip"]  # no direction or settle cells: no band
    # full against itself: a run down 1.2 cm apart for a (more than one equilibrium), 0.05 for b;
    # the 10x settle check 0.3 cm for a: the band is the larger, and a rung within it is named
    for factor, v, fin, dflt, m in (("direction", "down", False, False, {"a/hip": 0.012, "b/hip": 0.0005}),
                                    ("direction", "up", True, True, {"a/hip": 0.0, "b/hip": 0.0}),
                                    ("settle", 1.0, False, True, {"a/hip": 0.003}),
                                    ("settle", 0.1, True, False, {"a/hip": 0.0})):
        rows = {k: {"fibre_moment_arm_m": (base + o).tolist(), "diverged": False, "steps_per_frame": 1.0,
                    "settled_frames": 5, "frames": 5, "volume_change": 0.0, "n_fibres": 1, "n_slices": 1,
                    "surface_vertices": 1} for k, o in m.items()}
        cells.append({"scene": "s", "factor": factor, "value": v, "finest": fin, "default": dflt,
                      "result": {"rows": rows, "wall_s": 1.0}})
    table = convergence_table(cells)
    lad = ladder_summary(table)["s"]
    a, b = lad["muscles"]["a/hip"], lad["muscles"]["b/hip"]
    assert a["full_band_cm"] == {"direction": pytest.approx(1.2), "settle_10x": pytest.approx(0.3)}
    assert a["cheapest_within_full_band"] == "kinematic"  # 1.0 cm against full's own 1.2
    assert b["full_band_cm"] == {"direction": pytest.approx(0.05)} and b["cheapest_within_full_band"] == "surface"
    from warpmuscle.bench.accuracy import format_table, summary

    text = format_table({"scenes": ["s"], "rows": table, "summary": summary(table), "step_deg": {"s": 5},
                         "ladder": {"s": lad}, "settle_check": {"max_cm": None}, "supported_defaults": {}})
    assert "full's own band direction 1.200, settle 10x 0.300 cm, within it: kinematic" in text
    # the figure: a panel per factor that ran (not eight empty ones), full's worst band drawn dashed
    from warpmuscle.bench.accuracy import figure

    fig = figure({"summary": summary(table), "ladder": {"s": lad}})
    shown = [ax for ax in fig.axes if ax.get_visible()]
    assert sorted(ax.get_title().split(" ")[0] for ax in shown) == ["direction", "model", "settle"]
    model_ax = next(ax for ax in shown if ax.get_title().startswith("model"))
    assert any(ln.get_linestyle() == "--" and ln.get_ydata()[0] == pytest.approx(1.2) for ln in model_ax.lines)


def test_accuracy_cells_are_keyed_by_the_computing_code(monkeypatch):
    """A cell is reused only under the same computing code (the package's code version, which
    leaves the harness out) and the same scene files: another code version gives another digest."""
    from warpmuscle.bench.accuracy import physics_digest
    from warpmuscle.h5 import common

    d = physics_digest()
    assert len(d) == 12 and physics_digest() == d
    monkeypatch.setattr(common, "code_version", lambda: "0.1.0+edited")
    assert physics_digest() != d


def test_fibre_moment_arm_is_the_tendon_excursion_of_each_fibre():
    """Fibres wrapped on pulleys of radius R about the joint axis (S nodes on the circle, the last
    turning with the joint): the mean moment arm equals -dL/dq of the analytic polyline length
    (r = -dL/dq, OpenSim sign: lengthening with q gives a negative moment arm)."""
    from warpmuscle.bench.accuracy import fibre_moment_arms

    q = np.deg2rad(np.linspace(-30, 90, 26))
    S, theta0 = 6, np.deg2rad(60)
    radius = np.array([0.02, 0.05])
    nodes = np.zeros((len(q), S, 2, 3))
    want = []
    for k, r in enumerate(radius):
        phi = (theta0 + q)[:, None] * np.arange(S)[None] / (S - 1)  # nodes spread evenly along the wrap
        nodes[:, :, k] = np.stack([r * np.cos(phi), r * np.sin(phi), 0 * phi], axis=-1)
        want.append(-r * np.cos((theta0 + q) / (2 * (S - 1))))  # L = (S-1) 2 r sin((theta0+q)/(2(S-1)))
    np.testing.assert_allclose(fibre_moment_arms(nodes, q), np.mean(want, axis=0), atol=2e-5)


def test_factor_settings_keep_physical_times_and_scale_every_tolerance():
    """Halving dt doubles the substep counts (same physical times); the settle multiplier scales
    every settle tolerance; the stiffness multiplier scales every spring stiffness."""
    import dataclasses

    from warpmuscle.bench.accuracy import sim_params, sweep_settings
    from warpmuscle.sim import SimParams
    from warpmuscle.sim.sweep import SweepSettings

    b = SweepSettings()
    s = sweep_settings(b, {"dt": b.dt / 2})
    assert s.dt == b.dt / 2 and s.min_substeps == 2 * b.min_substeps and s.max_substeps == 2 * b.max_substeps
    assert s.check_interval * s.dt == pytest.approx(b.check_interval * b.dt)
    t = sweep_settings(b, {"settle": 0.1})
    for name in ("settle_speed", "settle_length"):
        if hasattr(b, name):
            assert getattr(t, name) == pytest.approx(0.1 * getattr(b, name))
    assert t.dt == b.dt and t.min_substeps == b.min_substeps
    p = sim_params(SimParams(), {"stiffness": 4.0})
    assert p.stiffness_frequency == pytest.approx(2 * SimParams().stiffness_frequency)
    q = sim_params(dataclasses.replace(SimParams(), stiffness_frequency=None), {"stiffness": 4.0})
    assert q.stiffness_scale == pytest.approx(4 * SimParams().stiffness_scale)


def test_accuracy_run_tiny_one_factor_resumes_from_its_cells(tmp_path):
    """A real tiny study (one muscle, 3 frames, the stiffness factor): one row per value, the
    finest (stiffest) row exactly zero, the others not; a rerun reuses every stored cell."""
    pytest.importorskip("mujoco")
    from warpmuscle.bench.accuracy import format_table, run

    kw = dict(quick=True, scenes={"lower_limb": ("psoas_r",)}, step_deg=60.0, output=str(tmp_path),
              cache_dir=str(tmp_path / "c"), factors=["stiffness"])
    res = run(log=lambda *a: None, **kw)
    rows = res["rows"]
    assert [r["value"] for r in rows] == [0.5, 1.0, 4.0]
    assert rows[-1]["finest"] and rows[-1]["vs_finest_cm"] == 0.0
    assert all(r["vs_finest_cm"] > 0 for r in rows[:-1])
    assert "stiffness" in format_table(res)
    log = []
    again = run(log=log.append, **kw)
    assert all("reused" in line for line in log) and len(log) == 3
    assert [r["vs_finest_cm"] for r in again["rows"]] == [r["vs_finest_cm"] for r in rows]


def test_mesh_factor_resamples_a_millimetre_scene_keeping_its_lengths_and_springs(tmp_path):
    """The mesh factor on a real scene in millimetres (bp3d_knee, bundled): the resampled muscle is
    written in the muscle's own units, so its clearance and attachment rules keep their lengths (it
    was written in metres with the units overridden, so ``clear_bones = 0.5`` read as 0.5 m and the
    lhdl_hip rows failed to load); the muscle keeps its springs' N/m at the default surface's vertex
    count, and a finer surface steps with dt scaled by its edge length."""
    from warpmuscle.bench.accuracy import _Scenes, mesh_dt_scale
    from warpmuscle.setup import resolve_muscle

    S = _Scenes("bp3d_knee", None, str(tmp_path))
    base = S.get(1.0)
    coarse = S.get(0.25)
    for m in base.muscles:
        b, c = resolve_muscle(base, m), resolve_muscle(coarse, m)
        assert 0.15 < len(c.mesh.vertices) / len(b.mesh.vertices) < 0.4, m
        assert c.surface_reference == len(b.mesh.vertices) and b.surface_reference is None
        np.testing.assert_allclose(c.mesh.vertices.min(axis=0), b.mesh.vertices.min(axis=0), atol=3e-3)
        np.testing.assert_allclose(c.mesh.vertices.max(axis=0), b.mesh.vertices.max(axis=0), atol=3e-3)
        for ids_c, ids_b in ((c.origin_ids, b.origin_ids), (c.insertion_ids, b.insertion_ids)):
            area_c = c.mesh.vertices[ids_c].mean(axis=0)
            assert len(ids_c) and np.linalg.norm(area_c - b.mesh.vertices[ids_b].mean(axis=0)) < 5e-3, m
    assert mesh_dt_scale(1.0, 4.0) == pytest.approx(0.5) and mesh_dt_scale(1.0, 0.25) == 1.0
    assert mesh_dt_scale((24, 48), (48, 96)) == pytest.approx(0.5) and mesh_dt_scale((24, 48), (16, 32)) == 1.0


# ----------------------------------------------------------------------------- peers


def test_peers_warpmuscle_side_matches_its_own_model():
    """The tiny peer job in warpmuscle: every frame done, volume kept, and the parameters handed
    to PyBullet are the model's own spring stiffness and damping."""
    from warpmuscle.bench.peers import matched_parameters, tiny_job, warp_sweep

    job = tiny_job()
    w = warp_sweep(job)
    model = w.pop("model")
    m = matched_parameters(model)
    kind = np.asarray(model.spring_kind)
    np.testing.assert_allclose(m["surface_stiffness_N_per_m"], model.spring_stiffness.numpy()[kind == 0], rtol=1e-6)
    np.testing.assert_allclose(m["mass_kg"], model.particle_mass.numpy().sum(), rtol=1e-6)
    assert w["frames"] == 2 and not w["exploded"] and w["volume_change_max"] < 0.01


def test_peers_finds_a_stable_dt_below_an_exploding_one():
    """On the tiny job PyBullet explodes at 1e-3 s and the search returns the next smaller dt,
    whose sweep completes."""
    pytest.importorskip("pybullet")
    from warpmuscle.bench.peers import find_stable_dt, matched_parameters, pybullet_sweep, tiny_job, warp_sweep

    job = tiny_job()
    m = matched_parameters(warp_sweep(job).pop("model"))
    dt, tried = find_stable_dt(job, m, candidates=(1e-3, 5e-4), log=lambda *a: None)
    assert [t["dt_s"] for t in tried] == [1e-3, 5e-4]
    assert tried[0]["exploded"] and tried[0]["why"]
    assert dt == 5e-4 and not tried[1]["exploded"] and tried[1]["complete"]
    assert tried[1]["frames_done"] == 2 and tried[1]["volume_change_max"] is not None
    assert tried[1]["anchor_error_max_m"] < 1e-5  # the anchored vertices follow the turned body
    mv = pybullet_sweep(job, m, 1e-4, moving_steps=10)
    assert mv["moving_step_s"] > 0 and mv["moving_steps"] == 10 and mv["frames_done"] == 0


def test_mujoco_peer_has_warpmuscle_springs_damping_and_finds_a_stable_dt(tmp_path, monkeypatch):
    """The tiny peer job in MuJoCo: one flex edge per warpmuscle surface and bending spring (a
    repeated pair kept as its own edge), three joints per free vertex, warpmuscle's global damping
    as exactly -rate m v on a moving vertex, the insertion vertices carried exactly by the femur;
    1e-3 s explodes and the search returns 5e-4 s, whose frames settle. Without the damping the
    body crushes at 5e-4 s, which counts as failed, not stable."""
    mujoco = pytest.importorskip("mujoco")
    from warpmuscle.bench.peers import (_mujoco_xml, find_stable_dt, matched_parameters, mujoco_sweep, spring_pairs,
                                        tiny_job, warp_sweep)

    job = tiny_job()
    model = warp_sweep(job).pop("model")
    m, springs = matched_parameters(model), spring_pairs(model)
    doubled = {k: np.concatenate([v, v[:3]]) for k, v in springs.items()}  # three pairs twice

    def sweep(job, matched, dt, settings, max_speed, **kw):
        return mujoco_sweep(job, matched, doubled, dt, settings, max_speed, **kw)

    from warpmuscle.sim.sweep import SweepSettings, fixed_step

    settings = fixed_step(SweepSettings(), model)  # the package's step on this job, as bench peers uses
    dt, tried = find_stable_dt(job, m, settings, candidates=(1e-3, 5e-4), log=lambda *a: None, sweep=sweep)
    assert [t["dt_s"] for t in tried] == [1e-3, 5e-4] and dt == 5e-4
    # exploded: a node too fast or non-finite, whichever the check meets first at the job's step
    assert tried[0]["exploded"] and any(k in tried[0]["why"] for k in ("speed", "non-finite")), tried[0]["why"]
    ok = tried[1]
    assert ok["edges"] == sum(len(v) for v in doubled.values()) == model.spring_count + 6
    free = len(job.vertices) - len(set(job.origin_ids) | set(job.insertion_ids))
    assert ok["dofs"] == 3 * free and ok["complete"] and ok["settled_frames"] == 2
    assert ok["anchor_error_max_m"] < 1e-9
    # the damping: a vertex moving at v feels -rate m v (its springs at rest, the others still)
    xml, _ = _mujoco_xml(job, m, springs, 1e-4, "implicitfast")
    mm = mujoco.MjModel.from_xml_string(xml)
    d = mujoco.MjData(mm)
    d.qvel[:3] = [0.2, -0.1, 0.05]
    mujoco.mj_forward(mm, d)
    mass = m["mass_kg"] / len(job.vertices)
    np.testing.assert_allclose(d.qfrc_fluid[:3], -m["global_damping_per_s"] * mass * d.qvel[:3], rtol=1e-6)
    undamped = mujoco_sweep(job, {**m, "global_damping_per_s": 0.0}, springs, 5e-4)
    assert undamped["exploded"] and "collapsed" in undamped["why"]
    # MuJoCo's own alarm (accelerations blown up: it resets the state) counts as exploding, and its
    # warning is kept in the result instead of a MUJOCO_LOG.TXT in the working folder
    monkeypatch.chdir(tmp_path)
    blown = mujoco_sweep(job, {**m, "global_damping_per_s": 0.0}, springs, 1e-3, integrator="Euler")
    assert blown["exploded"] and blown["why"] == "non-finite node" and "QACC" in blown["warnings"][0]
    assert not (tmp_path / "MUJOCO_LOG.TXT").exists()


def test_warpmuscle_settings_at_another_dt_keep_the_physical_times():
    """The peers' dt search runs warpmuscle with its settle rule's physical times kept: minimum,
    maximum and window scaled, the window whole contact intervals."""
    from warpmuscle.bench.peers import settings_at
    from warpmuscle.sim.sweep import SweepSettings

    base = SweepSettings()
    st = settings_at(base, 2.5e-4)
    assert st.dt == 2.5e-4 and st.min_substeps * st.dt == pytest.approx(base.min_substeps * base.dt)
    assert st.max_substeps * st.dt == pytest.approx(base.max_substeps * base.dt)
    assert st.check_interval * st.dt == pytest.approx(base.check_interval * base.dt)
    odd = settings_at(SweepSettings(contact_interval=3, check_interval=102), 1.7e-4)
    assert odd.check_interval % 6 == 0 and odd.contact_interval == 3


def test_bench_command_table_has_peers():
    """`warpmuscle bench peers` is a row of the bench command table."""
    from warpmuscle.cli.bench import BENCHMARKS

    assert "peers" in BENCHMARKS and "accuracy" in BENCHMARKS


def test_settle_check_is_not_passed_when_the_tolerance_changed_nothing():
    """Issue 11's 10x-tighter check passes only if frames actually ran longer under the tighter
    tolerance: equal substeps everywhere (the settle test never decided) is reported as vacuous."""
    from warpmuscle.bench.accuracy import convergence_table, settle_check

    cells = _fake_cells({3.0: 0.0, 1.0: 0.0001, 0.1: 0.0}, factor="settle", values=(3.0, 1.0, 0.1), default=1.0)
    sc = settle_check(convergence_table(cells))
    assert sc["vacuous"] and not sc["passed"] and sc["max_cm"] == pytest.approx(0.01)
    for c in cells:
        for r in c["result"]["rows"].values():
            r["steps_per_frame"] = {3.0: 150.0, 1.0: 200.0, 0.1: 400.0}[c["value"]]
    sc = settle_check(convergence_table(cells))
    assert not sc["vacuous"] and sc["passed"]


def test_peers_run_and_report_on_the_tiny_job():
    """The whole peers comparison on the tiny job: PyBullet's 1/240 s row, the search, the ratios
    and the printed report (with the matched stiffness)."""
    pytest.importorskip("pybullet")
    from warpmuscle.bench.peers import format_report, run, tiny_job

    res = run(job=tiny_job(), candidates=(1e-3, 5e-4, 2.5e-4), moving_steps=10, log=lambda *a: None)
    assert res["pybullet_1_240"]["exploded"] and res["pybullet_stable_dt_s"] == 5e-4
    assert res["ratio_per_sweep"] > 0 and res["ratio_per_step_equal_dt"] > 0 and res["warpmuscle_moving_steps"] > 0
    text = format_report(res)
    assert f"{res['matched']['surface_stiffness_N_per_m']:.4g} N/m" in text and "EXPLODED" in text
    if res.get("mujoco_available"):  # the second peer: its rows, its search and its ratios
        assert [t["engine"] for t in res["mujoco_tried"]] == ["mujoco"] * 2 and res["mujoco_stable_dt_s"] == 5e-4
        assert res["ratio_per_sweep_mujoco"] > 0 and res["ratio_per_step_equal_dt_mujoco"] > 0
        assert "faster than MuJoCo per sweep" in text and "1-D flex" in text
    # warpmuscle's own largest stable dt, found the same way, and the every-engine-at-its-best ratios
    assert res["warpmuscle_stable_dt_s"] == 2.5e-4 and res["warpmuscle_best"]["settled_frames"] == 2
    assert [t["dt_s"] for t in res["warpmuscle_tried"]] == [1e-3, 5e-4, 2.5e-4]
    assert res["ratio_per_sweep_pybullet_best_dt"] > 0 and "at its largest stable dt" in text


def _settle_check(name="settle_check"):
    import importlib.util
    from pathlib import Path

    p = Path(__file__).resolve().parents[1] / "benchmarks" / f"{name}.py"
    spec = importlib.util.spec_from_file_location(name, p)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_the_settle_trace_runs_the_sweeps_loop_and_applies_each_frames_tolerance(tmp_path):
    """benchmarks/settle_trace.py wraps the loop ``warpmuscle run`` uses (its frames take a
    tolerance scale): every frame of a muscle-sweep runs the given windows and is recorded, and a
    rule's per-frame length tolerance stops a frame where a single value would not."""
    st = _settle_check("settle_trace")
    t = st.trace("lower_limb", "gem_r", "hip_flexion", 2, str(tmp_path / "cache"))
    F = len(t["angles"])
    assert t["lengths"].shape[:2] == (F, 2) and t["fibre_rate"].shape == (F, 2) and t["window"] == 100
    fake = {"fibre_rate": np.array([[1.0, 0.5, 0.2], [1.0, 0.5, 0.2]]), "speed": np.zeros((2, 3))}
    np.testing.assert_array_equal(st.stops(fake, 0.6, 1.0)[0], [1, 1])
    stop, never = st.stops(fake, np.array([0.6, 0.3]), 1.0)  # the second frame held tighter
    np.testing.assert_array_equal(stop, [1, 2])
    assert never == 0 and st.stops(fake, np.array([0.6, 0.1]), 1.0)[1] == 1


def test_the_settle_check_tightens_the_given_tolerances_and_compares_fibre_mean_moment_arms(tmp_path):
    import h5py

    sc = _settle_check()
    tight = sc._tight(["sweep.settle_length=1e-3", "sweep.settle_tests=2"], 10)
    assert "sweep.settle_tests=2" in tight and "sweep.max_substeps=6000" in tight
    assert "sweep.settle_length=0.0001" in tight and "sweep.settle_speed=0.005" in tight
    assert not any(t == "sweep.settle_length=1e-3" for t in tight)
    assert "sweep.max_substeps=40000" in sc._tight([], 10, 40000)  # --reference-substeps
    files = []
    for k, shift in enumerate((0.0, 0.001)):  # 0.1 cm at one frame of four
        f = tmp_path / f"r{k}.h5"
        with h5py.File(f, "w") as h5:
            ma = np.full((4, 3), 0.02)
            ma[2] += shift
            h5["muscles/m/hip/fibres/moment_arm_smoothed"] = ma
            h5["muscles/m/hip/simulation/steps"] = np.full(4, 100 * (k + 1))
        files.append(str(f))
    (row,) = sc.compare(*files)
    assert row["at_frame"] == 2 and row["substeps"] == 400 and row["substeps_tight"] == 800
    np.testing.assert_allclose([row["max_cm"], row["rms_cm"]], [0.1, 0.05], rtol=1e-9)


def test_body_contact_counts_fibre_nodes_near_a_body_in_its_own_frame(tmp_path):
    """benchmarks/body_contact.py: the nodes within the distance of the body's surface, measured in
    the body's frame (a body moved with the nodes keeps them), and a missing body named."""
    import h5py
    import trimesh

    bc = _settle_check("body_contact")
    box = trimesh.creation.box(extents=(0.02, 0.02, 0.02))
    f = tmp_path / "run.h5"
    R = np.stack([np.eye(3), np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])])
    t = np.array([[0.0, 0.0, 0.0], [0.1, 0.0, 0.0]])
    local = np.array([[[0.012, 0.0, 0.0], [0.0, 0.0, 0.013]], [[0.05, 0.0, 0.0], [0.0, 0.05, 0.0]]])  # (S, n, 3)
    nodes = np.stack([local, np.einsum("ij,snj->sni", R[1], local) + t[1]])  # frame 1: moved with the body
    nodes[1, 0, 0] += 0.03  # ...but one node left behind
    with h5py.File(f, "w") as h5:
        g = h5.create_group("muscles/m/knee")
        g["angle"] = np.array([0.0, 0.5])
        g["fibres/length"] = np.full((2, 2), 0.1)
        g["geometry/fibre_nodes"] = nodes
        b = g.create_group("geometry/bones/pat")
        b["vertices"], b["faces"], b["rotation"], b["translation"] = box.vertices, box.faces, R, t
    rows = bc.contact_rows(str(f), "m", "knee", "pat", within_mm=4)
    assert [r["nodes_within"] for r in rows] == [2, 1] and rows[0]["slices"] == [0]
    with pytest.raises(SystemExit, match="no body 'patella'.*pat"):
        bc.contact_rows(str(f), "m", "knee", "patella")


def test_the_run_timeline_times_each_phase_of_a_real_run(tmp_path, capsys):
    """benchmarks/run_timeline.py runs ``warpmuscle run`` with its phases wrapped in every process:
    the scene load, preprocessing, sweep, lines and file writing of a small run are on its clock,
    summed per phase, with when the first sweep started; a run that fails is passed through."""
    tl = _settle_check("run_timeline")
    out = tmp_path / "t.h5"
    assert tl.main(["--", "--muscles", "gem_r", "--sweeps", "hip_flexion", "--thresholds", "5", "-q", "-j", "1",
                    "--allow-unsettled", "--cache-dir", str(tmp_path / "c"), "--set", "scene.muscles.gem_r.n_fibres=9",
                    "--set", "scene.sweeps.hip_flexion.step_deg=45", "-o", str(out)]) == 0
    text = capsys.readouterr().out
    assert out.is_file() and "exit 0" in text
    for phase in ("load_scene", "preprocess_scene", "build_scene_model", "run_sweep", "analyse_muscle", "write_run"):
        assert f"parent    {phase} (" in text and f"  {phase} " in text.split("summed over processes")[1]
    assert "the first sweep started" in text
    assert tl.main(["--scene", "no_such_scene", "-o", str(tmp_path / "x.h5")]) == 2
    assert "no_such_scene" in capsys.readouterr().err


def test_the_sweep_kernel_profile_times_each_kernel_of_a_real_run(tmp_path, capsys):
    """benchmarks/sweep_kernels.py runs ``warpmuscle run`` in-process, uncaptured, each launch
    timed apart from its argument packing: the substep kernels are listed with their launches (one
    spring pass and one particle update per substep), per substep, and the run file is the one the
    captured run writes; a run that fails is passed through with its exit status."""
    sk = _settle_check("sweep_kernels")
    args = ["--muscles", "gem_r", "--sweeps", "hip_flexion", "--thresholds", "5", "-q", "--allow-unsettled",
            "--cache-dir", str(tmp_path / "c"), "--set", "scene.muscles.gem_r.n_fibres=9",
            "--set", "scene.sweeps.hip_flexion.step_deg=45"]
    assert sk.main(["--", *args, "-o", str(tmp_path / "k.h5")]) == 0
    text = capsys.readouterr().out
    head, table = text.split("us/substep")
    n = int(head.split(" substeps")[0].rsplit(" ", 1)[1])
    assert n > 0
    rows = {line.split()[0]: line.split() for line in table.strip().splitlines()}
    for kernel in ("eval_spring_forces_all", "advance_semi_implicit", "solve_bone_contacts", "count_substep"):
        assert kernel in rows, kernel
    assert int(rows["advance_semi_implicit"][1]) == n and int(rows["eval_spring_forces_all"][1]) == n
    assert 0.0 < float(rows["eval_spring_forces_all"][5]) < 1e5  # us per substep
    from warpmuscle.cli import main as cli

    assert cli(["run", *args, "-j", "1", "-o", str(tmp_path / "c.h5")]) == 0
    cr = _settle_check("compare_runs")
    assert cr.main([str(tmp_path / "c.h5"), str(tmp_path / "k.h5")]) == 0
    capsys.readouterr()
    assert sk.main(["--", "--scene", "no_such_scene", "-o", str(tmp_path / "x.h5")]) == 2
    assert "no_such_scene" in capsys.readouterr().err
