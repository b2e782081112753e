"""The benchmark harness's pieces on tiny inputs (the benchmarks themselves measure speed)."""

import numpy as np
import pytest

pytest.importorskip("mujoco")


def test_stability_map_marks_divergence_above_the_explicit_bound():
    """On a 2 x 2 map, semi-implicit Euler diverges only where dt exceeds the explicit bound, and
    XPBD at the same dt does not."""
    from warpmuscle.bench.stability import integrator_map

    res = integrator_map(steps=80, dts=[5e-5, 2e-3], freqs=[1000.0, 3000.0], n_fibres=9, log=lambda *a: None)
    si = np.array(res["semi_implicit"])
    bound = np.array(res["explicit_bound_s"])
    assert not si[0].any() and si[1].all()
    assert (np.array(res["dts"])[1] > bound).all() and (np.array(res["dts"])[0] < bound).all()
    assert not np.array(res["xpbd"]).any()


def test_pareto_front():
    """The Pareto front keeps the points no other point beats in both time and error."""
    from warpmuscle.bench.accuracy import pareto

    pts = [(1, 5), (2, 3), (3, 4), (4, 1), (5, 2)]
    assert sorted(pareto(pts)) == [0, 1, 3]


def test_bench_command_writes_json_with_machine_facts(tmp_path):
    """`warpmuscle bench scaling --quick` writes its JSON (machine, versions, command) and chart."""
    import json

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
