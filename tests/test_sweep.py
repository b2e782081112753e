"""Parameter sweeps: packing, parallel = sequential, Dask = processes, resume after SIGKILL, failures,
worker deaths, the lock, `run --set/--config/--seed` and clear errors. Every cell is tiny: the
default scene's gem_r alone, 9 fibres, the hip sweep in 25 deg steps (6 frames), few substeps."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import h5py
import numpy as np
import pytest

pytest.importorskip("mujoco")

from warpmuscle import config as C  # noqa: E402
from warpmuscle import grid as G  # noqa: E402
from warpmuscle import report as R  # noqa: E402
from warpmuscle.cli import main  # noqa: E402
from warpmuscle.errors import ConfigError, GridError, OutputLocked, WarpMuscleError  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]


def _base(cache) -> str:
    return f"""
[study]
muscles = ["gem_r"]
thresholds_deg = [5]
cache_dir = "{cache}"

[scene.muscles.gem_r]
n_fibres = 9

[scene.sweeps.hip_flexion]
step_deg = 25

[sweep]
min_substeps = 60
max_substeps = 200
"""


GRID = """
[grid]
"sim.stiffness_frequency" = [1000, 1500]
"sweep.dt" = [1e-4, 8e-5, 6e-5]
"study.thresholds_deg" = [[5], [5, 10]]
"""


@pytest.fixture(scope="module")
def work(tmp_path_factory):
    return tmp_path_factory.mktemp("sweep")


@pytest.fixture(scope="module")
def spec(work):
    """12 cells in 3 simulations (per dt: 2 stiffness variants as worlds, 2 threshold sets shared)."""
    p = work / "grid.toml"
    p.write_text(_base(work / "cache") + GRID)
    return p


@pytest.fixture(scope="module")
def reference(spec, work):
    """The sweep run cell after cell in this process (workers=1)."""
    out = work / "sequential.h5"
    res = G.sweep(spec, out, workers=1)
    assert res.exit_code == 0, res.summary()
    return out, res


def _cells(path) -> dict:
    """{cell id: {dataset path: array}} of every completed cell."""
    out = {}
    with h5py.File(path, "r") as h5:
        for cid, g in h5["cell"].items():
            d = {}
            g.visititems(lambda n, o: d.__setitem__(n, o[()]) if isinstance(o, h5py.Dataset) else None)
            out[cid] = d
    return out


def _assert_same(a, b) -> None:
    A, B = _cells(a), _cells(b)
    assert A.keys() == B.keys()
    for cid in A:
        assert A[cid].keys() == B[cid].keys(), cid
        for name, x in A[cid].items():
            y = B[cid][name]
            if x.dtype.names:
                assert x.tobytes() == y.tobytes(), (cid, name)
            else:
                np.testing.assert_array_equal(x, y, err_msg=f"{cid} {name}")


def _run_ids(path) -> dict:
    with h5py.File(path, "r") as h5:
        return {cid: g.attrs["run_id"] for cid, g in h5["cell"].items() if g.attrs["status"] in ("ok", "diverged")}


def test_packing_and_the_file_layout(reference):
    """12 cells become 3 simulations of 2 worlds; thresholds share a run; /cells lists every cell
    with its parameters; each cell group holds the run-file content."""
    out, res = reference
    assert res.computed == 12 and res.resumed == 0 and len(res.cells) == 12
    rows = G.read_cells(out)
    assert [r["status"] for r in rows] == ["ok"] * 12
    assert all(r["batch_size"] == 4 and r["wall_time_s"] > 0 and np.isfinite(r["summary_rms_cm"]) for r in rows)
    with h5py.File(out, "r") as h5:
        assert G.is_grid_file(h5) and h5.attrs["format"] == "warpmuscle-sweep"
        assert "spec" in h5.attrs and "code_version" in h5.attrs
        by_params = {}
        for cid, g in h5["cell"].items():
            p = __import__("json").loads(g.attrs["params"])
            by_params[(p["sim.stiffness_frequency"], p["sweep.dt"], tuple(p["study.thresholds_deg"]))] = g
            assert {"metrics", "muscles"} <= set(g) and "config" in g.attrs
            lines = set(g["muscles/gem_r/hip_flexion/lines"])
            assert ("adaptive_thesis_10deg" in lines) == (len(p["study.thresholds_deg"]) == 2)
            assert len(g["muscles/gem_r/hip_flexion/angle"]) == 6
        one, two = by_params[(1000.0, 1e-4, (5.0,))], by_params[(1000.0, 1e-4, (5.0, 10.0))]
        np.testing.assert_array_equal(one["muscles/gem_r/hip_flexion/lines/adaptive_thesis_5deg/moment_arm"][()],
                                      two["muscles/gem_r/hip_flexion/lines/adaptive_thesis_5deg/moment_arm"][()])
        assert one.attrs["batch"] == two.attrs["batch"]  # one simulation for both
        assert by_params[(1500.0, 1e-4, (5.0,))].attrs["batch"] == one.attrs["batch"]  # stiffness packed
        assert by_params[(1000.0, 8e-5, (5.0,))].attrs["batch"] != one.attrs["batch"]  # dt is not


def test_two_workers_equal_one(reference, spec, work):
    """The same cells over 2 spawned worker processes give identical numbers."""
    out = work / "parallel.h5"
    res = G.sweep(spec, out, workers=2)
    assert res.exit_code == 0, res.summary()
    _assert_same(reference[0], out)


def test_dask_local_cluster_equals_processes(reference, spec, work):
    """The Dask path (an in-process LocalCluster) gives the same numbers."""
    distributed = pytest.importorskip("distributed")
    import logging

    out = work / "dask.h5"
    with distributed.LocalCluster(n_workers=1, threads_per_worker=1, processes=False, dashboard_address=None,
                                  silence_logs=logging.ERROR) as cluster:
        res = G.sweep(spec, out, scheduler=cluster)
    assert res.exit_code == 0, res.summary()
    _assert_same(reference[0], out)


def test_sigkill_then_rerun_resumes(reference, spec, work):
    """Kill the sweep (SIGKILL) after its first simulation was written: the file is readable, and the
    rerun keeps those cells (not recomputed), computes the rest, equals an uninterrupted run."""
    out = work / "killed.h5"
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    proc = subprocess.Popen([sys.executable, "-m", "warpmuscle.cli", "sweep", str(spec), "-o", str(out), "-q"],
                            env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    done = []
    deadline = time.time() + 60
    try:
        while time.time() < deadline and proc.poll() is None:
            if out.exists():
                try:
                    done = [r for r in G.read_cells(out) if r["status"] == "ok"]
                except Exception:  # noqa: BLE001 - polling a file being renamed into place
                    done = []
                if done:
                    break
            time.sleep(0.02)
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait()
    assert done, f"the sweep wrote no cell in time: {proc.stderr.read().decode()[-2000:]}"
    assert len(done) < 12, "the sweep finished before it was killed"
    before = _run_ids(out)  # readable after the kill
    assert len(before) in (4, 8) and set(before) == {r["id"] for r in done}
    res = G.sweep(spec, out, workers=1)
    assert res.exit_code == 0 and res.resumed == len(before) and res.computed == 12 - len(before)
    assert res.took_over_lock == proc.pid  # the killed run's lock was stale
    after = _run_ids(out)
    assert all(after[cid] == rid for cid, rid in before.items())  # not recomputed
    assert len(set(after.values())) == 2
    _assert_same(reference[0], out)
    assert not list(work.glob(".killed.h5.*.tmp")) and not (work / "killed.h5.lock").exists()
    again = G.sweep(spec, out)  # a third run computes nothing
    assert again.computed == 0 and again.resumed == 12


def test_a_failing_cell_is_recorded_and_the_rest_complete(work, capsys):
    """A value only the preprocessing rejects fails its cell; the sweep goes on; exit status 1."""
    p = work / "fail.toml"
    # (k_max equal to k_min: the harmonic field's range is empty, found when the muscle is preprocessed)
    p.write_text(_base(work / "cache") + '\n[grid]\n"scene.muscles.gem_r.k_max" = [2.0, 1.0]\n')
    out = work / "fail.h5"
    assert main(["sweep", str(p), "-o", str(out), "-q"]) == 1
    text = capsys.readouterr().out
    assert "1 ok, 1 failed" in text and "FAILED" in text and "k_max" in text
    rows = {r["params"]["scene.muscles.gem_r.k_max"]: r for r in G.read_cells(out)}
    assert rows[2.0]["status"] == "ok" and rows[1.0]["status"] == "failed"
    assert "k_max (1.0) must be greater than k_min" in rows[1.0]["error"]
    with h5py.File(out, "r") as h5:
        assert "muscles" in h5["cell"][rows[2.0]["id"]]
        assert "Traceback" in h5["cell"][rows[1.0]["id"]].attrs["traceback"]


def test_a_dying_worker_is_retried_once_then_failed(work, monkeypatch):
    """A worker process that dies (the job function is replaced by one that calls os._exit in a
    worker for one cell) has its cell retried once, alone, then recorded as failed; the other cell
    completes."""
    from tests import grid_faults
    from warpmuscle.grid import execute

    p = work / "die.toml"
    p.write_text(_base(work / "cache") + '\n[options]\npack = false\n\n[grid]\n"sim.stiffness_frequency" = [1000, 1500]\n')
    monkeypatch.setattr(execute, "run_job", grid_faults.run_job_dying_at_stiffness_1000)
    res = G.sweep(p, work / "die.h5", workers=2)
    st = {r["params"]["sim.stiffness_frequency"]: r for r in res.cells}
    assert st[1500.0]["status"] == "ok"
    assert st[1000.0]["status"] == "failed" and "died 2 times" in st[1000.0]["error"]
    assert res.exit_code == 1 and "FAILED" in res.summary()
    with h5py.File(work / "die.h5", "r") as h5:
        assert h5["cell"][st[1000.0]["id"]].attrs["attempts"] == 2


def test_the_lock_refuses_a_second_writer(spec, work):
    """While one process holds the output, a second is refused (and a dead holder's lock taken over)."""
    out = work / "locked.h5"
    with G.OutputLock(out):
        with pytest.raises(OutputLocked, match=f"PID {os.getpid()}"):
            G.sweep(spec, out)
        assert main(["sweep", str(spec), "-o", str(out)]) == 2
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    Path(str(out) + ".lock").write_text(f"{dead.pid} somehost\n")
    with G.OutputLock(out) as lock:
        assert lock.took_over == dead.pid
    assert not Path(str(out) + ".lock").exists()


@pytest.mark.parametrize("args, message", [
    (["run", "--set", "sim.stifness_frequency=2000"], "did you mean 'sim.stiffness_frequency'"),
    (["run", "--set", "swep.dt=1e-4"], "did you mean 'sweep.dt'"),
    (["run", "--set", "sweep.dt=-1"], "sweep.dt = -1: must be positive"),
    (["run", "--set", "sweep.integrator=xpdb"], "must be 'semi_implicit' or 'xpbd'"),
    (["run", "--set", "study.scene=nope"], "unknown scene 'nope'"),
    (["run", "--set", "scene.muscles.gem_rr.n_fibres=9"], "no muscle 'gem_rr' (did you mean 'gem_r'?)"),
    (["run", "--set", "scene.muscles.gem_r.n_fibre=9"], "did you mean 'n_fibres'"),
    (["run", "--set", "sweep.min_substeps=500", "--set", "sweep.max_substeps=100"], "min_substeps"),
    (["run", "--set", "nokey"], "expected KEY=VALUE"),
    (["run", "--config", "/nonexistent/c.toml"], "config file not found"),
    (["run", "--output", "/nonexistent/dir/x.h5"], "does not exist"),
    (["sweep", "/nonexistent/s.toml", "-o", "x.h5"], "sweep file not found"),
])
def test_bad_input_is_one_clear_line(args, message, capsys):
    """Unknown names get the nearest suggestion; bad values, files and outputs are named."""
    assert main(args) == 2
    err = capsys.readouterr().err
    assert message in err and "Traceback" not in err


@pytest.mark.parametrize("text, message", [
    ("[grd]\n", "unknown table 'grd' (did you mean 'grid'?)"),
    ('[grid]\n"sweep.dt" = 1e-4\n', "must be a non-empty list"),
    ('[grid]\n"sim.densty" = [1000.0]\n', "did you mean 'sim.density'"),
    ('[grid]\n"sim.fibre_pretension" = [0.1, 1.5]\n', "sim.fibre_pretension = 1.5: must be in [0, 1)"),
    ('[options]\nmax_bach = 2\n', "did you mean 'max_batch'"),
    ('[grid]\n"study.muscles" = [["gem_r"], ["gemr"]]\n', "no muscle 'gemr'"),
])
def test_bad_sweep_files_name_file_key_and_value(work, text, message):
    p = work / "bad.toml"
    p.write_text(text)
    with pytest.raises(ConfigError) as e:
        G.load_spec(p)
    assert message in str(e.value) and str(p) in str(e.value)


def test_run_with_set_config_seed_resumes_per_sweep(work, capsys, monkeypatch):
    """`run --config/--set/--seed` writes the usual run file (same numbers as run_study); a run
    interrupted after its first sweep resumes from that sweep's checkpoint (an HDF5 file, no pickle)."""
    from warpmuscle import study
    from warpmuscle.scene import load_scene

    cfg = work / "run.toml"
    cfg.write_text(_base(work / "cache").replace('muscles = ["gem_r"]', 'muscles = ["gem_r"]\nsweeps = ["hip_flexion", "knee_flexion"]'))
    out = work / "run.h5"
    args = ["run", "--config", str(cfg), "--set", "sim.stiffness_frequency=1200", "--seed", "7", "-o", str(out), "-q",
            "--allow-unsettled"]
    real = study.simulate_sweep
    calls = []

    def interrupted(scene, sweep, *a, **k):
        if sweep == "knee_flexion":
            raise KeyboardInterrupt
        return real(scene, sweep, *a, **k)

    monkeypatch.setattr(study, "simulate_sweep", interrupted)
    assert main(args) == 130
    parts = list((work / ".run.h5.partial").iterdir())
    assert len(parts) == 1 and parts[0].suffix == ".h5" and not out.exists()
    with h5py.File(parts[0], "r") as h5:
        assert h5.attrs["format"] == "warpmuscle-partial" and h5.attrs["sweep"] == "hip_flexion"

    def counting(scene, sweep, *a, **k):
        calls.append(sweep)
        return real(scene, sweep, *a, **k)

    monkeypatch.setattr(study, "simulate_sweep", counting)
    capsys.readouterr()
    assert main(args) == 0
    assert calls == ["knee_flexion"] and "resumed hip_flexion" in capsys.readouterr().out
    assert not (work / ".run.h5.partial").exists()
    cell = G.build_cell(C.load_config_file(cfg) | {"sim.stiffness_frequency": 1200.0, "study.seed": 7})
    ref = study.run_study(load_scene("lower_limb", cell.scene_overrides), cell.config)
    with h5py.File(out, "r") as h5:
        assert h5.attrs["format"] == "warpmuscle-run" and h5.attrs["seed"] == 7
        assert '"stiffness_frequency": 1200.0' in h5.attrs["config"]
        assert set(h5["muscles/gem_r"]) == {"hip_flexion"}  # gem_r does not cross the knee
        g = h5["muscles/gem_r/hip_flexion"]  # the sweep read back from its checkpoint: the same numbers
        np.testing.assert_array_equal(g["fibres/moment_arm_smoothed"][()],
                                      ref.analyses[("gem_r", "hip_flexion")].moment_arms["fibres"]["fd_poly"])
        np.testing.assert_array_equal(g["lines/adaptive_thesis_5deg/moment_arm"][()],
                                      ref.analyses[("gem_r", "hip_flexion")].moment_arms["adaptive_thesis_5deg"]["fd"][:, 0])
        assert len(h5["metrics"]) == len(ref.metrics)


def test_speed_accuracy_plot_and_report(reference, work, tmp_path):
    """The speed-accuracy figure plots one point per cell at (wall time, error against the finest
    cell), marks the Pareto front and the reference; the sweep report writes its files."""
    out, _ = reference
    rows = G.read_cells(out)
    fig = R.speed_accuracy(out)
    ax, side = fig.axes
    assert {"Pareto front", "reference"} <= {t.get_text() for t in ax.get_legend().get_texts()}
    assert "(ref)" in side.texts[0].get_text() and "Pareto front" in side.texts[0].get_text()
    assert ax.get_xlabel() == "wall time per cell [s]"
    cells = ax.collections[0].get_offsets()  # the first scatter: every completed cell
    assert len(cells) == 12
    np.testing.assert_allclose(np.sort(cells[:, 0]), np.sort([r["wall_time_s"] for r in rows]))
    (star,) = [c for c in ax.collections if c.get_label() == "reference"]
    assert star.get_offsets()[0][1] == 0.0  # the reference's error against itself
    line = G.OPTION_DEFAULTS["summary_line"]
    fig2 = R.speed_accuracy(out, reference="fibres", line=line)
    err = np.sort(fig2.axes[0].collections[0].get_offsets()[:, 1])
    np.testing.assert_allclose(err, np.sort([r["summary_rms_cm"] for r in rows]))  # the /cells summary column
    files = R.write_sweep_report(out, str(tmp_path / "rep"))
    assert [os.path.basename(f) for f in files] == ["cells.csv", "cells.md", "speed_accuracy.png"]
    assert len((tmp_path / "rep" / "cells.csv").read_text().splitlines()) == 13
    t = np.array([1.0, 2.0, 3.0, 4.0])
    assert R.pareto_front(t, np.array([5.0, 6.0, 1.0, 2.0])) == [0, 2]
    assert not G.is_grid_file(str(tmp_path / "rep" / "cells.csv"))


def test_the_package_sweep_function_runs_the_grid(tmp_path):
    """``wm.sweep(...)`` is the grid runner: a missing sweep file is a clear error."""
    import warpmuscle

    with pytest.raises(ConfigError, match="sweep file not found"):
        warpmuscle.sweep(tmp_path / "missing.toml", tmp_path / "x.h5")


def test_set_values_parse_as_toml_literals():
    assert C.parse_assignments(["sweep.dt=5e-5", "sweep.integrator=xpbd", "study.thresholds_deg=[3,10]",
                                "scene.builder.n_around=16", "sim.stiffness_frequency=none",
                                "study.muscles=gem_r,psoas_r"]) == {
        "sweep.dt": 5e-5, "sweep.integrator": "xpbd", "study.thresholds_deg": (3.0, 10.0),
        "scene.builder.n_around": 16, "sim.stiffness_frequency": None, "study.muscles": ("gem_r", "psoas_r")}


def test_example_sweep_file_parses():
    spec = G.load_spec(ROOT / "scenes" / "sweeps" / "example_sweep.toml")
    assert len(spec.cells) >= 4
    jobs = G.plan(spec.cells, {c.id for c in spec.cells}, spec.options)
    assert len(jobs) < len(spec.cells)  # something is packed


def test_sweep_refuses_a_foreign_output_and_set_on_a_varied_key(spec, work):
    foreign = work / "foreign.h5"
    with h5py.File(foreign, "w") as h5:
        h5.attrs["format"] = "warpmuscle-run"
    with pytest.raises(WarpMuscleError, match="not a warpmuscle sweep file"):
        G.sweep(spec, foreign, fresh=True)
    with pytest.raises(GridError, match="would win over --set"):
        G.load_spec(spec, {"sweep.dt": 1e-4})


def test_report_on_a_sweep_over_the_fibre_model_compares_every_rung_with_full(tmp_path):
    """`report` on a sweep over sim.model writes ladder.md: per muscle-sweep each rung's difference
    from the full cell (full itself 0), the Pareto front of (wall time, difference) and the cheapest
    rung within 0.1 and 0.5 cm, the numbers equal to the ones computed from the cells' moment arms."""
    p = tmp_path / "ladder.toml"
    p.write_text(_base(tmp_path / "cache") + '\n[grid]\n"sim.model" = ["path", "kinematic", "full"]\n')
    out = tmp_path / "ladder.h5"
    G.sweep(p, out, workers=1)
    comp = R.ladder_comparison(out)
    assert comp and {(c["muscle"], c["sweep"]) for c in comp} == {("gem_r", "hip_flexion")}
    c = comp[0]
    assert set(c["rungs"]) == {"path", "kinematic", "full"} and c["rungs"]["full"][1] == 0.0
    assert c["rungs"]["path"][1] > 0 and c["rungs"]["kinematic"][1] > 0
    cheap = c["cheapest_within_0.5_cm"]
    assert cheap in c["rungs"] and c["rungs"][cheap][1] <= 0.5
    assert all(c["rungs"][k][0] >= c["rungs"][cheap][0] for k in c["rungs"] if c["rungs"][k][1] <= 0.5)
    assert "full" in c["pareto"] or c["rungs"]["full"][0] > min(v[0] for v in c["rungs"].values())
    files = R.write_sweep_report(str(out), str(tmp_path / "rep"))
    md = (tmp_path / "rep" / "ladder.md").read_text()
    assert any(f.endswith("ladder.md") for f in files) and "| gem_r | hip_flexion |" in md and "0.000" in md
