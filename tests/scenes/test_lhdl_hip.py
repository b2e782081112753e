"""The LHDL hip on real meshes: psoas and iliacus fibres are hip flexors (reduced run; skipped
without ../shared/data). Published data (OpenSim gait2392 and Rajagopal; Blemker & Delp 2005;
Modenese & Kohout 2020 on these meshes) have both as flexors over -10..60 deg."""

import numpy as np
import pytest

from tests.conftest import shared_file

pytestmark = pytest.mark.realdata


@pytest.fixture(scope="module")
def lhdl_run(tmp_path_factory):
    """psoas and iliacus with 16 fibres (the scene's 20 slices), hip flexion -10..60 deg in 10 deg
    steps. Not fewer slices: with 10 the psoas's network cuts the corner over the pelvic brim and
    its fibres turn extensors below 30 deg (measured 2026-12-16: -2.59 cm at -10 deg with 100
    fibres, -0.38 with 16; with 20 slices +1.89 with 16 fibres, +1.80 with the default 100)."""
    from warpmuscle.scene import load_scene
    from warpmuscle.study import StudyConfig, run_study

    shared_file("lhdl", "LHDL_R_psoas.stl")
    tmp = tmp_path_factory.mktemp("lhdl")
    over = {"sweeps.hip_flexion.range_deg": [-10, 60], "sweeps.hip_flexion.step_deg": 10}
    for m in ("psoas", "iliacus"):
        over[f"muscles.{m}.n_fibres"] = 16
    scene = load_scene("lhdl_hip", over)
    return run_study(scene, StudyConfig(thresholds_deg=(5,), cache_dir=str(tmp / "cache")))


def _median_fibre_moment_arm(res, muscle):
    angles, ma = res.moment_arms(muscle, "hip_flexion", "fibres")
    return np.rad2deg(angles), np.median(ma, axis=1)


def test_iliacus_fibres_are_hip_flexors_at_every_pose(lhdl_run):
    """Inserted at the lesser trochanter, the iliacus's fibre median moment arm is > 0 (OpenSim
    sign) at every pose from -10 to 60 deg (it was an extensor at 50-70 deg when the insertion was
    the femoral head and neck patch)."""
    deg, med = _median_fibre_moment_arm(lhdl_run, "iliacus")
    np.testing.assert_allclose(deg, np.arange(-10, 61, 10))
    assert (med > 0).all(), dict(zip(deg, med))


def test_psoas_fibres_are_hip_flexors_from_neutral(lhdl_run):
    """The psoas's fibre median moment arm is > 0 at every pose from 0 to 60 deg."""
    deg, med = _median_fibre_moment_arm(lhdl_run, "psoas")
    assert (med[deg >= 0] > 0).all(), dict(zip(deg, med))


def test_psoas_fibres_are_hip_flexors_in_extension(lhdl_run):
    """The psoas's fibre median moment arm is > 0 at -10 deg (hip extension)."""
    deg, med = _median_fibre_moment_arm(lhdl_run, "psoas")
    assert med[deg == -10][0] > 0, dict(zip(deg, med))


def test_lhdl_frames_are_healthy(lhdl_run):
    """Every world of the reduced run is healthy and keeps its volume within 5%."""
    for fr in lhdl_run.frames.values():
        assert not fr.status["diverged"]
        assert np.abs(fr.volume / fr.rest_volume - 1).max() < 0.05
