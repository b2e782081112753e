"""Sweeps run down as well as up (the hysteresis check), and tethers to the kinematic blend."""

import dataclasses

import numpy as np
import pytest

import warpmuscle.kernels  # noqa: F401  (quiet Warp)
from warpmuscle.errors import ConfigError, ParameterError
from warpmuscle.kernels import softbody as K
from warpmuscle.sim import SimParams
from warpmuscle.sim.solvers import SolverSemiImplicit, world_stability_bounds
from warpmuscle.sim.sweep import SweepSettings, run_order, run_sweep

from .test_sweep_settle import _frames, _model


def test_direction_must_be_up_or_down():
    with pytest.raises(ParameterError, match="direction"):
        SweepSettings(direction="sideways")
    from warpmuscle.config import parse_assignments

    with pytest.raises(ConfigError, match="sweep.direction"):
        parse_assignments(['sweep.direction="both"'])
    with pytest.raises(ConfigError, match="sim.tether_stiffness"):
        parse_assignments(["sim.tether_stiffness=-1"])
    assert list(run_order(np.zeros(4), SweepSettings(direction="down"))) == [3, 2, 1, 0]
    assert list(run_order(np.zeros(4), SweepSettings())) == [0, 1, 2, 3]


def test_a_result_reordered_keeps_every_frame_with_its_angle():
    model = _model()
    r = run_sweep(model, _frames(model, [0, 10, 20]), SweepSettings(max_substeps=600), angles=np.array([0, 10, 20.0]))
    b = r.reordered([2, 0, 1])
    np.testing.assert_array_equal(b.angles, [20, 0, 10])
    np.testing.assert_array_equal(b.particle_q[1], r.particle_q[0])
    np.testing.assert_array_equal(b.steps, r.steps[[2, 0, 1]])
    np.testing.assert_array_equal(b.clearance[0], r.clearance[2])
    np.testing.assert_array_equal(b.rest_volume, r.rest_volume)  # not per frame: untouched


@pytest.mark.skipif(__import__("importlib").util.find_spec("mujoco") is None, reason="needs mujoco (lower_limb)")
def test_a_sweep_run_down_is_stored_in_the_sweeps_order_and_agrees_where_the_muscle_has_one_equilibrium():
    """The gemellus's hip sweep (no bone it can fall either side of: 0.001 cm up against down on the
    full study, benchmarks/hysteresis.py) run down lands within 0.02 cm of the same sweep run up,
    frame by frame in the sweep's order, although every frame was reached from the other side."""
    from warpmuscle.lines.moment_arms import moment_arm_fd, smooth_poly
    from warpmuscle.scene import load_scene
    from warpmuscle.simulate import preprocess_scene, simulate_sweep

    sc = load_scene("lower_limb", {"muscles.gem_r.n_fibres": 9, "muscles.gem_r.n_slices": 8,
                                   "sweeps.hip_flexion.step_deg": 25})
    fib = preprocess_scene(sc, ["gem_r"], cache_dir=None)
    out = {}
    for d in ("up", "down"):
        fr = simulate_sweep(sc, "hip_flexion", fib, settings=SweepSettings(direction=d))[0]
        np.testing.assert_array_equal(fr.angles, sc.sweeps["hip_flexion"].angles)
        L = np.linalg.norm(np.diff(fr.fibre_nodes, axis=1), axis=-1).sum(axis=1).mean(axis=1)
        out[d] = (fr, smooth_poly(moment_arm_fd(L, fr.angles), fr.angles))
    up, down = out["up"][0], out["down"][0]
    assert up.settled.all() and down.settled.all()
    assert not np.array_equal(up.fibre_nodes, down.fibre_nodes)  # really run the other way
    # the frame each run starts from is reached the same way (the approach), the others from opposite sides
    assert np.abs(up.fibre_nodes - down.fibre_nodes).max() < 2e-3
    assert np.abs(out["up"][1] - out["down"][1]).max() < 2e-4  # [m]: 0.02 cm


@pytest.mark.skipif(__import__("importlib").util.find_spec("mujoco") is None, reason="needs mujoco (lower_limb)")
def test_the_surface_rung_runs_down_too_and_stores_its_frames_in_the_sweeps_order():
    from warpmuscle.scene import load_scene
    from warpmuscle.simulate import preprocess_scene, simulate_sweep

    sc = load_scene("lower_limb", {"muscles.gem_r.n_fibres": 9, "muscles.gem_r.n_slices": 8,
                                   "sweeps.hip_flexion.step_deg": 40})
    fib = preprocess_scene(sc, ["gem_r"], cache_dir=None)
    run = {d: simulate_sweep(sc, "hip_flexion", fib, {"s": SimParams(model="surface")},
                             SweepSettings(direction=d))[0] for d in ("up", "down")}
    for fr in run.values():
        np.testing.assert_array_equal(fr.angles, sc.sweeps["hip_flexion"].angles)
        assert fr.stats["model"] == "surface" and fr.settled.all()
    assert not np.array_equal(run["up"].surface, run["down"].surface)  # really run the other way
    with pytest.raises(ParameterError, match="tether_stiffness needs the full model"):
        simulate_sweep(sc, "hip_flexion", fib, {"s": SimParams(model="surface", tether_stiffness=0.1)})
    # frames in the sweep's order: each frame's attached vertices sit where that frame's bones put them
    ins = fib["gem_r"].insertion
    np.testing.assert_allclose(run["down"].surface[:, ins], run["up"].surface[:, ins], atol=1e-6)


def _tethered_model(k):
    return _model(SimParams(tether_stiffness=k))


def test_without_tether_stiffness_no_tether_is_made_or_launched():
    model = _model()
    sol = SolverSemiImplicit(model)
    assert not sol.tethered
    sol.set_tether(np.zeros((model.particle_count, 3)), np.zeros((model.particle_count, 3)))
    assert sol.tether_from is None  # nothing allocated, so the substep launches no tether kernel


def test_a_tethered_model_needs_its_targets_and_the_semi_implicit_solver():
    from warpmuscle.sim.solvers import SolverXPBD

    model = _tethered_model(0.1)
    with pytest.raises(ParameterError, match="semi_implicit"):
        SolverXPBD(model)
    with pytest.raises(ParameterError, match="tether"):
        run_sweep(model, _frames(model, [0, 5]), SweepSettings(max_substeps=200))
    with pytest.raises(ParameterError, match="tether targets for 1 poses"):
        run_sweep(model, _frames(model, [0, 5]), SweepSettings(max_substeps=200),
                  tether=np.zeros((1, model.particle_count, 3)))


def test_the_tether_force_pulls_each_free_particle_to_its_target_between_the_frames_poses():
    """F_i = k (target_i - x_i) on every free particle, target = (1 - alpha) from + alpha to, with
    k = tether_stiffness x the world's stiffness unit; nothing on particles fixed to a bone."""
    import warp as wp

    model = _tethered_model(0.25)
    sol = SolverSemiImplicit(model)
    n = model.particle_count
    rng = np.random.default_rng(3)
    a, b = rng.normal(0, 0.01, (n, 3)), rng.normal(0, 0.01, (n, 3))
    sol.set_tether(a, b)
    state = model.state()
    control = model.control()
    control.alpha = 0.3
    state.particle_f.zero_()
    K.launch_eval_tether_forces(model, state, sol.world_status, control.bone_alpha, sol.tether_from, sol.tether_to,
                                state.particle_f)
    f = state.particle_f.numpy()
    k = 0.25 * float(model.world_stiffness_scale.numpy()[0])
    x = model.particle_q0.numpy()
    free = model.particle_inv_mass.numpy() > 0
    want = k * ((0.7 * a + 0.3 * b).astype(np.float32) - x)
    np.testing.assert_allclose(f[free], want[free], rtol=1e-4, atol=1e-6 * k)
    assert not np.any(f[~free])
    assert (~free).any()
    # a frozen or diverged world is not pulled
    sol.world_status.assign(np.array([K.STATUS_SETTLED], np.int32))
    state.particle_f.zero_()
    K.launch_eval_tether_forces(model, state, sol.world_status, control.bone_alpha, sol.tether_from, sol.tether_to,
                                state.particle_f)
    assert not np.any(state.particle_f.numpy())
    wp.synchronize()


def test_tethers_enter_the_stability_bound_and_hold_a_sweep_near_its_targets():
    """The explicit bound counts the tether as an anchor (so the bound-limited step stays stable); a
    sweep held by stiff tethers at the rest positions ends nearer them than the free sweep does."""
    free, held = _model(), _tethered_model(2.0)
    assert world_stability_bounds(held)[0] < world_stability_bounds(free)[0]
    frames = _frames(free, [0, 20])
    st = SweepSettings(max_substeps=2000)
    q0 = free.particle_q0.numpy()
    rest = np.broadcast_to(q0, (2,) + q0.shape)
    r_free = run_sweep(free, frames, st)
    r_held = run_sweep(held, frames, st, tether=rest)
    assert r_held.settled.all() and not any(s["diverged"] for s in r_held.status)
    mask = free.particle_inv_mass.numpy() > 0
    d_free = np.linalg.norm(r_free.particle_q[-1][mask] - q0[mask], axis=1).mean()
    d_held = np.linalg.norm(r_held.particle_q[-1][mask] - q0[mask], axis=1).mean()
    assert d_held < 0.5 * d_free, (d_held, d_free)


def test_a_tethered_scene_sweep_gets_its_targets_with_or_without_the_warm_start():
    """Through simulate_sweep the targets are the kinematic blend (the warm start's prediction), made
    whether or not the warm start is on: the tether moves the equilibrium (against the untethered
    sweep), the warm start only the way there (tethered with and without it agree within 1 mm)."""
    pytest.importorskip("mujoco")
    from warpmuscle.scene import load_scene
    from warpmuscle.simulate import preprocess_scene, simulate_sweep

    sc = load_scene("lower_limb", {"muscles.gem_r.n_fibres": 9, "muscles.gem_r.n_slices": 8,
                                   "sweeps.hip_flexion.step_deg": 40})
    fib = preprocess_scene(sc, ["gem_r"], cache_dir=None)
    runs = {}
    for warm in (True, False):
        st = dataclasses.replace(SweepSettings(), warm_start=warm)
        runs[warm] = simulate_sweep(sc, "hip_flexion", fib, {"default": SimParams(tether_stiffness=0.5)}, st)[0]
        assert runs[warm].settled.all()
    plain = simulate_sweep(sc, "hip_flexion", fib, settings=SweepSettings())[0]
    # the tether moves the equilibrium (towards the blend), the warm start only the way there
    assert np.abs(runs[True].fibre_nodes - plain.fibre_nodes).max() > 1e-4
    assert np.abs(runs[True].fibre_nodes - runs[False].fibre_nodes).max() < 1e-3


def test_the_potential_energy_is_the_one_the_simulators_forces_are_the_gradient_of():
    """Term by term, -dE/dx by central differences equals the force kernel of that term (springs,
    anchors with the bones turned, pressure with the volume 6% off its rest), at zero velocities (no
    damping); gravity's term is -m g . x; a bad state is refused."""
    from scipy.spatial.transform import Rotation

    from warpmuscle.sim.builder import SPRING_KINDS
    from warpmuscle.sim.energy import ENERGY_TERMS, potential_energy

    model = _model()
    sol = SolverSemiImplicit(model)
    rng = np.random.default_rng(7)
    q = model.particle_q0.numpy().astype(float)
    free = np.flatnonzero(model.particle_inv_mass.numpy() > 0)
    c = q.mean(axis=0)
    q[free] = c + 1.02 * (q[free] - c) + rng.normal(0, 5e-4, (len(free), 3))
    q = q.astype(np.float32).astype(float)  # the state the kernels see
    pose = np.tile([0, 0, 0, 0, 0, 0, 1.0], (model.bone_count, 1))
    pose[1, :3] = [0.002, -0.001, 0.003]
    pose[1, 3:] = Rotation.from_rotvec([0.2, 0.05, 0.0]).as_quat()
    control = model.control()
    control.set_poses(pose, pose)
    state = model.state()
    state.particle_q.assign(q.astype(np.float32))
    sol.bones(control)

    def kernel_force(term):
        state.particle_f.zero_()
        if term == "springs":
            K.launch_eval_spring_forces(model, state, state.particle_f, sol.world_status)
        elif term == "anchors":
            K.launch_eval_anchor_forces(model, state, sol.world_status, sol.bone_X, state.particle_f)
        else:
            K.launch_eval_world_volume(model, state.particle_q, sol.world_volume)
            K.launch_eval_pressure_forces(model, state, sol.world_volume, sol.world_status, state.particle_f)
        return state.particle_f.numpy().astype(float)

    names = {"springs": tuple(SPRING_KINDS), "anchors": ("anchors",), "volume": ("volume",)}
    ab = model.anchor_bone.numpy()
    anchored = np.concatenate([model.anchor_particle.numpy()[ab == b][:2] for b in (0, 1)])  # both bones
    assert len(anchored) == 4
    v0 = float(model.world_rest_volume.numpy()[0])
    assert abs(potential_energy(model, q, pose)["volume"][0]) > 0  # the volume is off its rest
    h = 1e-7
    for term, keys in names.items():
        f = kernel_force(term)
        scale = np.abs(f).max()
        assert scale > 0, term
        probe = np.concatenate([rng.choice(free, 5, replace=False), anchored])
        for i in probe:
            for d in range(3):
                a, b = q.copy(), q.copy()
                a[i, d] += h
                b[i, d] -= h
                ea, eb = potential_energy(model, a, pose), potential_energy(model, b, pose)
                grad = sum(float(ea[k][0] - eb[k][0]) for k in keys) / (2 * h)
                assert abs(-grad - f[i, d]) < 1e-3 * scale, (term, i, d, -grad, f[i, d])
    e = potential_energy(model, q, pose)
    assert set(e) == set(ENERGY_TERMS) | {"total"} and e["total"].shape == (1,) and v0 > 0
    g = model.world_gravity.numpy()[0]
    np.testing.assert_allclose(e["gravity"][0], -(model.particle_mass.numpy() * (q @ g)).sum(), rtol=1e-9)
    with pytest.raises(ParameterError, match="finite"):
        potential_energy(model, np.full_like(q, np.nan), pose)
    with pytest.raises(ParameterError, match="bone_poses"):
        potential_energy(model, q, pose[:1])
