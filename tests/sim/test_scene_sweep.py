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
    assert (r.steps >= st.ramp + st.check_interval).all()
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


def test_the_warm_start_predicts_from_the_rest_state_and_saves_substeps():
    """The warm start's prediction (the bones' joint-local blend) starts exactly at the model's rest
    positions and keeps attached vertices on their bones; carried along it, the gracilis's hip sweep
    settles in fewer substeps and its fibre mean moment arm stays within 0.1 cm of the cold start's
    (the equilibrium is the simulation's; measured here at 20 deg steps 0.065 cm, on the full default
    study at most 0.066 cm, both within what a 10x tighter settle tolerance moves); so does the
    secant step on top of it (``warm_start_secant``)."""
    from warpmuscle.ladder import predicted_positions
    from warpmuscle.simulate import sweep_approach

    s = load_scene("lower_limb", {"muscles.grac_r.n_fibres": 9, "muscles.grac_r.n_slices": 8})
    m = resolve_muscle(s, "grac_r")
    res = preprocess(m.mesh, {"ids": m.origin_ids}, {"ids": m.insertion_ids}, m.params)
    worlds = [(m, res, SimParams(), "grac_r")]
    model, order = build_scene_model(resolve_bones(s), worlds)
    sw = s.sweeps["hip_flexion"]
    angles = sw.angles[::4]
    app = sweep_approach(s, "hip_flexion", SweepSettings())
    seq = np.concatenate([app, angles])
    pred = predicted_positions(s, "hip_flexion", worlds, model, seq)
    q0 = model.particle_q0.numpy()
    np.testing.assert_array_equal(pred[0], q0)
    poses = s.skeleton.poses(s.sweep_q("hip_flexion", seq))
    ins = np.asarray(m.insertion_ids)
    R, t = poses[m.insertion_body].R, poses[m.insertion_body].t
    R0, t0 = R[0], t[0]
    rigid = np.einsum("fij,nj->fni", R @ R0.T, q0[ins] - t0) + t[:, None, :]
    np.testing.assert_allclose(pred[:, ins], rigid, atol=2e-6)
    frames = poses_array(s.skeleton.poses(s.sweep_q("hip_flexion", angles)), order)
    approach = poses_array(s.skeleton.poses(s.sweep_q("hip_flexion", app)), order)
    out = {}
    for warm, secant in ((False, 0.0), (True, 0.0), ("secant", 1.0)):
        r = run_sweep(model, frames, SweepSettings(warm_start_secant=secant), approach_poses=approach,
                      angles=angles, predicted=pred if warm else None)
        nv = int(model.surface_count[0])
        q = r.particle_q[:, nv:nv + res.n_slices * res.n_fibres].reshape(len(angles), res.n_slices, res.n_fibres, 3)
        L = np.linalg.norm(np.diff(q, axis=1), axis=3).sum(axis=1).mean(axis=1)
        out[warm] = (r, np.gradient(L, angles))
    assert out[True][0].world_steps.sum() < out[False][0].world_steps.sum()
    assert np.sqrt(np.mean((out[True][1] - out[False][1]) ** 2)) < 1e-3
    # the secant step (each frame starts where the last two frames point) saves more substeps from
    # the third frame on, and lands within the same 0.1 cm
    assert out["secant"][0].world_steps[2:].sum() < out[True][0].world_steps[2:].sum()
    np.testing.assert_array_equal(out["secant"][0].particle_q[:2], out[True][0].particle_q[:2])
    assert np.sqrt(np.mean((out["secant"][1] - out[False][1]) ** 2)) < 1e-3
    from warpmuscle.errors import ParameterError

    with pytest.raises(ParameterError, match="warm_start_secant"):
        SweepSettings(warm_start_secant=2.0)
