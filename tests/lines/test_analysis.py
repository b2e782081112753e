"""A whole muscle through every line, method and threshold; metrics (warpmuscle.lines.analysis)."""

import numpy as np
import pytest

from warpmuscle import lines as L
from warpmuscle.errors import ParameterError

from .helpers import DEG, hinge_kin, path_muscle


@pytest.fixture(scope="module")
def analysis():
    """A bent muscle of 16 fibres over a 0..80 deg hinge sweep, every line, method and threshold."""
    ang = np.arange(0, 80.01, 1.0) * DEG
    kin = hinge_kin(ang, centre=(0.03, -0.02, 0.0))  # off-centre: arm nodes never sweep through ground nodes
    s = np.linspace(0, 1, 8)  # arc fractions stay well away from 0.5: attachment never flips
    path = np.stack([-0.12 + 0.24 * s, 0.03 * np.sin(np.pi * s), 0 * s], -1)
    m = path_muscle(kin, path, n_fibres=16, spread=0.003)
    return kin, m, L.analyse_muscle(kin, m)


def test_every_line_type_is_computed_with_the_right_shapes(analysis):
    """All line types and the thesis line's thresholds exist (no bones: no improved line); lengths are
    (F, B) with B = n_fibres for the fibres."""
    kin, m, an = analysis
    names = list(L.LINE_TYPES) + [f"adaptive_thesis_{T}deg" for T in L.DEFAULT_THRESHOLDS_DEG]
    assert list(an.lines) == names
    for name, ln in an.lines.items():
        assert ln.lengths.shape == (kin.frames, 16 if name == "fibres" else 1)
        for meth in L.MOMENT_ARM_METHODS:
            assert an.moment_arms[name][meth].shape == ln.lengths.shape
    assert an.adaptive is None
    assert an.adaptive_thesis.via_point_count.shape == (len(L.DEFAULT_THRESHOLDS_DEG), kin.frames)
    assert (an.adaptive_thesis.via_point_count[:, 0] == m.slices - 2).all()


def test_rigidly_moving_lines_give_the_same_moment_arm_by_all_methods(analysis):
    """Lines whose points move with their bones (all but adaptive here) agree across FD, fixed topology and virtual work."""
    kin, m, an = analysis
    for name in L.LINE_TYPES:
        d = an.moment_arms[name]
        vw = L.moment_arm_virtual_work(an.lines[name], kin)
        np.testing.assert_allclose(d["fixed_topology"], vw, atol=1e-8)
        np.testing.assert_allclose(d["fd"], vw, atol=1e-4)  # FD error O(dq^2), dq = 1 deg


def test_batched_fibres_equal_one_fibre_at_a_time(analysis):
    """The fibres' batched moment arms equal those of each fibre as its own line."""
    kin, m, an = analysis
    fib = an.lines["fibres"]
    for j in (0, 7, 15):
        one = L.ActionLine("one", fib.carriers[:, j:j + 1], fib.carrier_body[:, j:j + 1], fib.body_names)
        np.testing.assert_allclose(L.moment_arm_fixed_topology(one, kin)[:, 0], an.moment_arms["fibres"]["fixed_topology"][:, j],
                                   atol=1e-15)


def test_table_has_the_columns_and_one_row_per_line_and_method(analysis):
    """The metrics table has the required columns, in cm, for every non-reference line and method, each
    scored against the fibres' smoothed finite-difference moment arm whatever the line's method."""
    kin, m, an = analysis
    rows = an.table()
    cols = {"muscle", "joint", "line", "method", "rms_cm", "std_cm", "in_range", "max_jump_cm"}
    assert all(cols <= set(r) for r in rows)
    assert len(rows) == (len(an.lines) - 1) * len(L.MOMENT_ARM_METHODS)
    for method in L.MOMENT_ARM_METHODS:
        r = next(r for r in rows if r["line"] == "straight" and r["method"] == method)
        ref = L.line_metrics(an.moment_arms["straight"][method][:, 0], an.moment_arms["fibres"]["fd_poly"])
        assert r["muscle"] == "test_muscle" and r["joint"] == "hinge"
        np.testing.assert_allclose([r["rms_cm"], r["rms_sum_cm"]], [100 * ref["rms"], 100 * ref["rms_sum"]])
    assert "max_via_points" in next(r for r in rows if r["line"].startswith("adaptive"))


# ------------------------------------------------------------------------------------------
# metrics, smoothing and sign
# ------------------------------------------------------------------------------------------

def test_metrics_on_synthetic_data():
    """Known errors give the known RMS, std, sum-form RMS, in-range fraction and max jump."""
    F = 10
    base = np.linspace(0.01, 0.02, F)
    fibres = base[:, None] + np.array([-0.002, 0.0, 0.002])       # mean = base, range +-2 mm
    err = np.array([0.001, -0.001] * 5)                            # +-1 mm: rms 1 mm, std 1 mm
    err[3] = 0.004                                                 # one frame out of range
    line = base + err
    m = L.line_metrics(line, fibres)
    np.testing.assert_allclose(m["rms"], np.sqrt(np.mean(err ** 2)), rtol=1e-12)
    np.testing.assert_allclose(m["std"], np.std(err), rtol=1e-12)
    np.testing.assert_allclose(m["rms_sum"], np.sqrt(np.sum(err ** 2)), rtol=1e-12)
    np.testing.assert_allclose(m["rms_sum"], np.sqrt(F) * m["rms"], rtol=1e-12)
    assert m["in_range"] == pytest.approx(0.9)
    np.testing.assert_allclose(m["max_jump"], np.abs(np.diff(line)).max(), rtol=1e-12)
    np.testing.assert_allclose(m["max_jump"], (0.004 - 0.001) + (base[3] - base[2]), rtol=1e-12)
    np.testing.assert_allclose(m["max_jump_excess"], 0.004 - 0.001, rtol=1e-12)  # the error's own jump, no slope
    assert np.isnan(m["max_jump_beyond_fibres"])  # no raw fibre moment arms given
    # beyond the fibres' own raw change: scatter of the raw fibres that the line shares is no jump
    scatter = np.array([0.0, 0.002] * 5)
    m = L.line_metrics(base + scatter, fibres, raw_fibre_moment_arms=fibres + scatter[:, None])
    assert m["max_jump_excess"] == pytest.approx(0.002, rel=1e-9)
    assert m["max_jump_beyond_fibres"] == pytest.approx(0.0, abs=1e-15)
    m = L.line_metrics(line, fibres, raw_fibre_moment_arms=fibres + scatter[:, None])
    np.testing.assert_allclose(m["max_jump_beyond_fibres"], np.abs(np.diff(err - scatter)).max(), rtol=1e-12)
    # constant error: rms = offset, std = 0
    m = L.line_metrics(base + 0.003, fibres)
    np.testing.assert_allclose([m["rms"], m["std"], m["in_range"]], [0.003, 0.0, 0.0], atol=1e-15)


def test_kinematics_reports_an_unknown_body():
    """A line on a body the poses do not give fails with the body's name."""
    kin = hinge_kin([0.0, 0.1])
    with pytest.raises(ParameterError, match="femur"):
        kin.frame_stack(["ground", "femur"])
