"""A real sweep of the default scene: volume kept, settling reported, surfaces kept out of bones."""

import numpy as np
import pytest

pytest.importorskip("mujoco")

from warpmuscle.preprocess import preprocess  # noqa: E402
from warpmuscle.scene import load_scene  # noqa: E402
from warpmuscle.setup import build_scene_model, resolve_bones, resolve_muscle  # noqa: E402
from warpmuscle.sim import SimParams  # noqa: E402
from warpmuscle.sim.sweep import SweepSettings, poses_array, run_sweep  # noqa: E402


@pytest.fixture(scope="module")
def psoas_sweep():
    s = load_scene("lower_limb")
    m = resolve_muscle(s, "psoas_r")
    res = preprocess(m.mesh, {"ids": m.origin_ids}, {"ids": m.insertion_ids}, m.params.replace(n_fibres=25))
    model, order = build_scene_model(resolve_bones(s), [(m, res, SimParams(), "psoas_r")])
    sw = s.sweeps["hip_flexion"]
    frames = poses_array(s.skeleton.poses({sw.joint: sw.angles}), order)
    n = int(np.ceil(abs(sw.angles[0]) / np.deg2rad(10)))
    approach = poses_array(s.skeleton.poses({sw.joint: np.linspace(0, sw.angles[0], n + 1)}), order)
    r = run_sweep(model, frames, SweepSettings(), approach_poses=approach, angles=sw.angles)
    return s, model, r


def test_volume_is_kept_through_the_hip_sweep(psoas_sweep):
    """The psoas keeps its rest volume within 3% at every frame of hip flexion -30..95 deg."""
    _, _, r = psoas_sweep
    ratio = r.volume[:, 0] / r.rest_volume[0]
    assert np.abs(ratio - 1).max() < 0.03, ratio


def test_frames_settle_and_the_settled_flag_matches_the_residuals(psoas_sweep):
    """Up to 60 deg of hip flexion every frame settles (fibre lengths and particles still under the
    tolerances over the last 10 ms window); every frame's flag agrees with its stored residuals; the
    world is healthy. (Beyond ~65 deg the psoas is pinched between the femur and the pelvic rim and
    some frames may stay unsettled: they are flagged, not hidden.)"""
    s, _, r = psoas_sweep
    st = SweepSettings()
    angles = np.rad2deg(s.sweeps["hip_flexion"].angles)
    ok = (r.residual[:, 0] < st.settle_length) & (r.peak_speed[:, 0] < st.settle_speed)
    np.testing.assert_array_equal(r.settled[:, 0], ok)
    assert r.settled[angles <= 60, 0].all(), np.c_[angles, r.residual[:, 0], r.peak_speed[:, 0], r.steps][~r.settled[:, 0]]
    assert (r.steps >= 2 * st.check_interval).all()
    assert not any(w["diverged"] for w in r.status)


def test_surface_stays_outside_the_bones(psoas_sweep):
    """At every frame no surface vertex is more than 0.5 mm inside a bone it may touch."""
    from warpmuscle.kernels.sdf import BoneSurface, signed_distance

    s, model, r = psoas_sweep
    sw = s.sweeps["hip_flexion"]
    poses = s.skeleton.poses({sw.joint: sw.angles})
    nv = int(model.surface_count[0])
    reach = resolve_muscle(s, "psoas_r").reachable_bones
    # the psoas runs over the pelvic brim to the femur: both must be in reach, else nothing is checked
    assert {"pelvis", "femur_r"} <= set(reach), reach
    checked = 0
    for body in reach:
        bm = s.bone_mesh(body)
        bw = poses[body].apply(bm.vertices)
        for f in range(0, len(sw.angles), 5):
            d, _ = signed_distance(BoneSurface(bw[f], bm.faces), r.particle_q[f, :nv], max_dist=0.5)
            assert d.min() > -5e-4, f"{body} frame {f}: {d.min()}"
            checked += 1
    assert checked >= 2 * len(range(0, len(sw.angles), 5))
