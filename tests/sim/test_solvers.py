"""Simulator correctness: analytic spring, chain and contact cases, batching, divergence."""

import numpy as np
import pytest
import trimesh
import warp as wp

import warpmuscle.kernels  # noqa: F401  (quiet Warp)
from warpmuscle.geometry import capsule
from warpmuscle.sim import ModelBuilder, SimParams, SolverSemiImplicit, SolverXPBD, WorldSpec, stability_bound

NO_FACES = np.zeros((0, 3), np.int64)
NO_VERTS = np.zeros((0, 3))


def _anchor_bone(b):
    v, f = capsule(0.01, 0.005, 8, 2)
    return b.add_bone("anchor", v + [0, 0, 5.0], f)


def _spring_model(k=100.0, m=0.01, L=0.1, stretch=0.01, damping=0.0):
    b = ModelBuilder()
    bone = _anchor_bone(b)
    b.add_world(WorldSpec("spring", NO_VERTS, NO_FACES, attachments=[([0], bone, (np.eye(3), np.zeros(3)))],
                          params=SimParams(stiffness_frequency=None, stiffness_scale=k, gravity=(0, 0, 0), global_damping=0.0),
                          extra_particles=np.array([[0, 0, 0], [L + stretch, 0, 0]]), extra_springs=np.array([[0, 1]]),
                          extra_rest=np.array([L]), extra_stiffness=np.array([1.0]), particle_mass=m,
                          spring_damping_ratio=damping, node_damping_ratio=0.0))
    return b.finalize("cpu")


def _run(model, solver, steps, dt, every=1, control=None):
    s0, s1 = model.state(), model.state()
    c = control or model.control()
    out = []
    for n in range(steps):
        solver.step(s0, s1, c, dt)
        s0, s1 = s1, s0
        if n % every == 0:
            out.append((s0.particle_q.numpy().copy(), s0.particle_qd.numpy().copy()))
    return s0, out


def test_one_spring_oscillates_with_the_analytic_period():
    """A mass on a spring fixed at one end oscillates with T = 2 pi sqrt(m / k) (0.1%)."""
    k, m, L = 100.0, 0.01, 0.1
    model = _spring_model(k, m, L)
    dt = 1e-4
    _, out = _run(model, SolverSemiImplicit(model), 4000, dt)
    x = np.array([q[1, 0] for q, _ in out]) - L
    zc = np.flatnonzero((x[:-1] > 0) & (x[1:] <= 0))
    T = np.diff(zc).mean() * dt
    np.testing.assert_allclose(T, 2 * np.pi * np.sqrt(m / k), rtol=1e-3)


def test_undamped_spring_energy_stays_bounded_with_symplectic_euler():
    """Without damping, the symplectic integrator keeps the energy within 1% over 30 periods."""
    k, m, L = 100.0, 0.01, 0.1
    model = _spring_model(k, m, L)
    _, out = _run(model, SolverSemiImplicit(model), 19000, 1e-4, every=10)
    q = np.array([o[0][1] for o in out])
    v = np.array([o[1][1] for o in out])
    e = 0.5 * m * (v ** 2).sum(axis=1) + 0.5 * k * (np.linalg.norm(q, axis=1) - L) ** 2
    e0 = 0.5 * k * 0.01 ** 2
    assert np.abs(e - e0).max() < 0.01 * e0


def _chain(n=5, k=50.0, m=0.002, L=0.02, params=None):
    b = ModelBuilder()
    bone = _anchor_bone(b)
    pts = np.array([[0, 0, -L * i] for i in range(n + 1)], float)
    springs = np.array([[i, i + 1] for i in range(n)])
    p = params or SimParams(stiffness_frequency=None, stiffness_scale=k, gravity=(0, 0, -9.81), global_damping=30.0)
    b.add_world(WorldSpec("chain", NO_VERTS, NO_FACES, attachments=[([0], bone, (np.eye(3), np.zeros(3)))],
                          params=p, extra_particles=pts, extra_springs=springs, extra_rest=np.full(n, L),
                          extra_stiffness=np.ones(n), particle_mass=m, spring_damping_ratio=0.5))
    return b.finalize("cpu")


def _settle(model, solver, dt, steps):
    s0, s1 = model.state(), model.state()
    c = model.control()
    for _ in range(steps):
        solver.step(s0, s1, c, dt)
        s0, s1 = s1, s0
        solver.damp(s0, dt)
    return s0


@pytest.mark.parametrize("solver_cls, rtol", [(SolverSemiImplicit, 3e-4), (SolverXPBD, 2e-3)])
def test_hanging_chain_reaches_the_analytic_equilibrium(solver_cls, rtol):
    """Spring j of a hanging chain stretches by (masses below it) m g / k (to float32 positions)."""
    n, k, m, L = 5, 50.0, 0.002, 0.02
    model = _chain(n, k, m, L)
    solver = solver_cls(model) if solver_cls is SolverSemiImplicit else solver_cls(model, iterations=50)
    s = _settle(model, solver, 2e-4 if solver_cls is SolverSemiImplicit else 2e-3, 20000 if solver_cls is SolverSemiImplicit else 3000)
    z = s.particle_q.numpy()[:, 2]
    ext = -np.diff(z) - L
    expected = (n - np.arange(n)) * m * 9.81 / k
    np.testing.assert_allclose(ext, expected, rtol=rtol)


@pytest.mark.parametrize("shape, solver_cls, collision", [
    ("sphere", SolverSemiImplicit, "mesh"), ("box", SolverSemiImplicit, "mesh"), ("sphere", SolverXPBD, "mesh"),
    ("box", SolverXPBD, "mesh"), ("box", SolverSemiImplicit, "sdf")])
def test_falling_particle_rests_on_the_bone_surface(shape, solver_cls, collision):
    """A particle dropped on a sphere- or box-shaped bone comes to rest on its surface, within the
    contact margin, and is never found inside the bone (contacts are frictionless, so it is dropped
    on the top, where it can stay); with either solver, and with the bone's narrow-band SDF (on the
    box's flat top: on the sphere's top the SDF's trilinear gradient is not exactly vertical and the
    frictionless particle slides off, as it would off any not perfectly symmetric sphere)."""
    from warpmuscle.kernels.sdf import BoneSDF

    from warpmuscle.kernels.sdf import BoneSurface, signed_distance

    if shape == "sphere":
        tm = trimesh.creation.icosphere(subdivisions=4, radius=0.05)
    else:
        tm = trimesh.creation.box(extents=(0.1, 0.1, 0.1))
    margin = 1e-3
    b = ModelBuilder()
    sdf = BoneSDF.build(tm.vertices, tm.faces, voxel=5e-4, band=3e-3,
                        region=(np.array([-0.06, -0.06, 0.03]), np.array([0.06, 0.06, 0.06]))) if collision == "sdf" else None
    bone = b.add_bone(shape, tm.vertices, tm.faces, sdf=sdf)
    p = SimParams(gravity=(0, 0, -9.81), global_damping=5.0, contact_margin=margin)
    b.add_world(WorldSpec("drop", NO_VERTS, NO_FACES, attachments=[], params=p, contact_bones=[bone],
                          extra_particles=np.array([[0.0, 0.0, 0.09]]), particle_mass=1e-3))
    model = b.finalize("cpu")
    solver = solver_cls(model)
    surf = BoneSurface(tm.vertices, tm.faces)
    s0, s1 = model.state(), model.state()
    c = model.control()
    dt = 1e-4
    worst = np.inf
    for n in range(6000):
        solver.step(s0, s1, c, dt)
        s0, s1 = s1, s0
        solver.collide(s0, c)
        if n % 20 == 0:
            d, _ = signed_distance(surf, s0.particle_q.numpy(), max_dist=1.0)
            worst = min(worst, float(d[0]))
    d, _ = signed_distance(surf, s0.particle_q.numpy(), max_dist=1.0)
    assert worst > 0.0, f"particle went {worst} m inside the {shape}"
    np.testing.assert_allclose(d[0], margin, atol=2e-4)
    assert np.linalg.norm(s0.particle_qd.numpy()[0]) < 0.05


def _example_worlds(variants):
    import warpmuscle as wm
    from warpmuscle.examples import EXAMPLE_ATTACHMENTS as A
    from warpmuscle.preprocess import PreprocessParams, select_vertices

    mesh = wm.example_muscle(16, 24)
    res = wm.preprocess(mesh, A["origin"], A["insertion"], PreprocessParams(n_fibres=16, n_slices=6))
    o = select_vertices(mesh, A["origin"])
    i = select_vertices(mesh, A["insertion"])
    b = ModelBuilder()
    v, f = capsule(0.05, 0.01, 12, 4)
    b0 = b.add_bone("top", v + [0, 0, 0.3], f)
    b1 = b.add_bone("bottom", v - [0, 0, 0.1], f)
    ident = (np.eye(3), np.zeros(3))
    spec = WorldSpec("example", mesh.vertices, mesh.faces, attachments=[(o, b0, ident), (i, b1, ident)], fibres=res)
    return b, spec, variants


def _build(variants):
    b, spec, variants = _example_worlds(variants)
    b.replicate(spec, variants)
    return b.finalize("cpu")


def _moving_control(model, t):
    """Bottom bone rotated about x through the origin by t radians (a hinge sweep)."""
    from scipy.spatial.transform import Rotation

    c = model.control()
    prev = np.tile([0, 0, 0, 0, 0, 0, 1.0], (2, 1))
    nxt = prev.copy()
    nxt[1, 3:] = Rotation.from_rotvec([t, 0, 0]).as_quat()
    c.set_poses(prev, nxt)
    return c


VARIANTS = [SimParams(), SimParams(stiffness_frequency=2000.0), SimParams(volume_stiffness=5e4, global_damping=10.0)]


def _steps(model, steps=300):
    solver = SolverSemiImplicit(model)
    c = _moving_control(model, 0.3)
    s0, s1 = model.state(), model.state()
    for n in range(steps):
        c.alpha = min(1.0, (n + 1) / 200)
        solver.step(s0, s1, c, 1e-4)
        s0, s1 = s1, s0
        solver.damp(s0, 1e-4)
    return s0.particle_q.numpy(), solver


def test_batched_equals_looped_bit_for_bit():
    """N variant worlds in one batch give exactly the numbers of N separate runs, on the CPU, and a
    rerun gives identical results."""
    batched = _build(VARIANTS)
    qb, _ = _steps(batched)
    for k, p in enumerate(VARIANTS):
        single = _build([p])
        qs, _ = _steps(single)
        a, b = batched.particle_world_start[k], batched.particle_world_start[k + 1]
        np.testing.assert_array_equal(qb[a:b], qs)
    qb2, _ = _steps(_build(VARIANTS))
    np.testing.assert_array_equal(qb, qb2)


@pytest.mark.parametrize("carry", [True, False])
def test_advance_equals_step_carry_and_damping_bit_for_bit(carry):
    """The semi-implicit solver's one-pass substep (``advance``: integration, the warm start's carry
    and global damping in one kernel) gives exactly the three passes one after the other, through
    the bones' ramp and past it, with mass scaling on, bone-attached particles and one world
    settled (skipped by both)."""
    from warpmuscle.kernels import softbody as K
    from warpmuscle.sim.solvers import _Solver, scale_inertia

    model = _build(VARIANTS)
    assert scale_inertia(model, 0.9)["scaled"][0] > 0
    disp = np.random.default_rng(3).normal(0.0, 1e-3, (model.particle_count, 3))
    out = []
    for one_pass in (True, False):
        solver = SolverSemiImplicit(model)
        c = _moving_control(model, 0.3)
        solver.set_carry(disp if carry else None)
        if not carry:
            solver.particle_carry = None
        status = solver.world_status.numpy()
        status[1] = K.STATUS_SETTLED
        solver.world_status.assign(status)
        s0, s1 = model.state(), model.state()
        for _ in range(150):
            solver.ramp(c, 100)
            if one_pass:
                solver.advance(s0, s1, c, 1e-4, 100)
            else:
                _Solver.advance(solver, s0, s1, c, 1e-4, 100)  # step, carry, damp: three passes
            s0, s1 = s1, s0
        out.append((s0.particle_q.numpy(), s0.particle_qd.numpy()))
    (qa, va), (qb, vb) = out
    np.testing.assert_array_equal(qa, qb)
    np.testing.assert_array_equal(va, vb)
    a, b = model.particle_world_start[1], model.particle_world_start[2]
    np.testing.assert_array_equal(qa[a:b], model.particle_q0.numpy()[a:b])  # the settled world stood still
    moved = np.abs(qa - model.particle_q0.numpy()).max()
    assert moved > 1e-4, moved


def test_an_active_set_padded_to_every_element_is_not_the_whole_set(monkeypatch):
    """The substep kernels skip the active list where the set holds every element in order; a set
    of fewer worlds padded up to as many entries (its size series can reach the total) still reads
    the list, and its captured-graph key differs from the whole set's: the force pass of such a set
    leaves the dropped world's springs out, as the list says."""
    from warpmuscle.kernels import softbody as K

    model = _build(VARIANTS)
    act = K.ActiveSet(model)
    whole = act.key
    assert all(act.full[k] for k in act.KINDS)
    monkeypatch.setattr(K.ActiveSet, "_size", staticmethod(lambda n, total: total))  # padded to the total
    assert act.select(np.array([True, False, True]))
    assert act.count["spring"] == act.total["spring"] and act.full["spring"] == 0 and act.key != whole
    s = model.state()
    q = s.particle_q.numpy()
    q[:, 0] *= 1.01  # every spring stretched
    s.particle_q.assign(q)
    ws = wp.zeros(model.world_count, dtype=wp.int32)
    f_list, f_all = wp.zeros_like(s.particle_f), wp.zeros_like(s.particle_f)
    K.launch_eval_spring_forces(model, s, f_list, ws, active=act)
    K.launch_eval_spring_forces(model, s, f_all, ws)
    a, b = model.particle_world_start[1], model.particle_world_start[2]
    fl, fa = f_list.numpy(), f_all.numpy()
    assert np.abs(fa[a:b]).max() > 0 and np.abs(fl[a:b]).max() == 0  # the dropped world: no force
    keep = np.r_[0:a, b:model.particle_count]
    np.testing.assert_array_equal(fl[keep], fa[keep])
    assert act.select(np.ones(3, bool)) and act.key == whole and act.full["spring"] == 1


def test_spring_parameter_columns_are_views_the_force_pass_reads():
    """``Model.spring_rest`` / ``spring_stiffness`` / ``spring_damping`` are the columns of the one
    ``spring_params`` array the kernels read: their values are the built ones, and a write through
    one (doubling k) doubles the spring's force rather than being lost in a copy."""
    k, L, stretch = 100.0, 0.1, 0.01
    model = _spring_model(k=k, L=L, stretch=stretch)
    np.testing.assert_allclose(model.spring_rest.numpy(), [L])
    np.testing.assert_allclose(model.spring_stiffness.numpy(), [k], rtol=1e-6)
    np.testing.assert_array_equal(model.spring_params.numpy().reshape(-1, 3)[:, 2], model.spring_damping.numpy())
    solver = SolverSemiImplicit(model)

    def force():
        s = model.state()
        solver._forces(s, model.control())
        return s.particle_f.numpy()[1, 0]

    np.testing.assert_allclose(force(), -k * stretch, rtol=1e-4)
    model.spring_stiffness.assign(np.array([2 * k], np.float32))
    np.testing.assert_allclose(model.spring_params.numpy().reshape(-1, 3)[0, 1], 2 * k)
    np.testing.assert_allclose(force(), -2 * k * stretch, rtol=1e-4)


def test_a_world_with_too_large_a_step_diverges_alone():
    """A world stepping with 60x the time step is flagged diverged, with its step and reason; its
    neighbours finish normally and match their own separate runs."""
    bad = SimParams(dt_scale=60.0)
    model = _build([VARIANTS[0], bad, VARIANTS[1]])
    solver = SolverSemiImplicit(model)
    c = _moving_control(model, 0.3)
    s0, s1 = model.state(), model.state()
    for n in range(300):
        c.alpha = min(1.0, (n + 1) / 200)
        solver.step(s0, s1, c, 1e-4)
        s0, s1 = s1, s0
        solver.damp(s0, 1e-4)
        if n % 10 == 0:
            solver.check_divergence(s0)
    st = solver.status()
    assert [w["diverged"] for w in st] == [False, True, False]
    assert st[1]["status"] in ("NaN or inf", "runaway velocity") and st[1]["step"] is not None
    q = s0.particle_q.numpy()
    for k, p in ((0, VARIANTS[0]), (2, VARIANTS[1])):
        qs, _ = _steps(_build([p]))
        a, b = model.particle_world_start[k], model.particle_world_start[k + 1]
        np.testing.assert_array_equal(q[a:b], qs)


def test_stability_bound_warns_with_numbers():
    """A time step above the explicit bound of the stiffest spring warns, naming both numbers."""
    model = _spring_model(k=1e4, m=1e-4)
    rep = stability_bound(model, 1e-2)
    assert not rep.stable
    np.testing.assert_allclose(rep.dt_max, 2 / np.sqrt(2 * 1e4 / 1e-4), rtol=1e-6)
    with pytest.warns(RuntimeWarning, match="exceeds the explicit stability bound"):
        SolverSemiImplicit(model).check_stability(1e-2)


@pytest.mark.cuda
def test_cuda_matches_cpu():
    """The same model stepped on CUDA gives the CPU's positions to float32 round-off."""
    if wp.get_cuda_device_count() == 0:
        pytest.skip("no CUDA device")
    b, spec, v = _example_worlds(VARIANTS[:2])
    b.replicate(spec, v)
    cpu = b.finalize("cpu")
    gpu = b.finalize("cuda:0")
    qc, _ = _steps(cpu, 100)
    qg, _ = _steps(gpu, 100)
    np.testing.assert_allclose(qg, qc, atol=1e-5)


def _closed_world(params, scale=1.0):
    """A closed icosphere surface (radius 2 cm) whose particles all move freely, rest volume at
    radius 2 cm; the start scaled by ``scale`` (no bones, no gravity, no springs)."""
    tm = trimesh.creation.icosphere(subdivisions=2, radius=0.02)
    b = ModelBuilder()
    b.add_world(WorldSpec("ball", tm.vertices, tm.faces, attachments=[], params=params))
    model = b.finalize("cpu")
    start = (model.particle_q0.numpy() * scale).astype(np.float32)
    return model, start, float(tm.volume)


def test_xpbd_volume_constraint_restores_the_rest_volume():
    """A closed surface squeezed to 0.8 of its radius (about half its volume) returns to its rest
    volume within 0.1% after a few XPBD steps with springs switched off: the hard volume constraint
    alone does it, and the corrections move the particles outwards (radially)."""
    p = SimParams(gravity=(0, 0, 0), surface_stiffness=1e-6, bending_stiffness=1e-6, global_damping=0.0)
    model, start, v0 = _closed_world(p, 0.8)
    solver = SolverXPBD(model, iterations=10)
    s0, s1 = model.state(), model.state()
    s0.particle_q.assign(start)
    c = model.control()
    np.testing.assert_allclose(solver.volume(s0)[0], 0.8 ** 3 * model.world_rest_volume.numpy()[0], rtol=1e-4)
    for _ in range(5):
        solver.step(s0, s1, c, 1e-3)
        s0, s1 = s1, s0
    vol = solver.volume(s0)[0]
    np.testing.assert_allclose(vol, model.world_rest_volume.numpy()[0], rtol=1e-3)
    np.testing.assert_allclose(model.world_rest_volume.numpy()[0], v0, rtol=1e-5)
    r = np.linalg.norm(s0.particle_q.numpy(), axis=1)
    assert (r > 0.8 * 0.02 * 1.05).all(), r.min()


def test_xpbd_world_over_its_speed_limit_is_flagged_alone():
    """With XPBD, a world whose divergence limit (max_speed) is below the speed its sweep needs is
    flagged 'runaway velocity' with its step and then frozen, while its neighbours finish exactly as
    their own separate runs."""
    slow = SimParams(max_speed=1e-4)
    variants = [VARIANTS[0], slow, VARIANTS[1]]

    def run(model):
        solver = SolverXPBD(model, iterations=4)
        c = _moving_control(model, 0.3)
        s0, s1 = model.state(), model.state()
        for n in range(60):
            c.alpha = min(1.0, (n + 1) / 40)
            solver.step(s0, s1, c, 1e-4)
            s0, s1 = s1, s0
            solver.damp(s0, 1e-4)
            if n % 10 == 9:
                solver.check_divergence(s0)
        return s0.particle_q.numpy(), solver

    q, solver = run(_build(variants))
    st = solver.status()
    assert [w["diverged"] for w in st] == [False, True, False]
    assert st[1]["status"] == "runaway velocity" and st[1]["step"] is not None
    assert list(solver.alive()) == [True, False, True]
    model = _build(variants)
    for k in (0, 2):
        qs, _ = run(_build([variants[k]]))
        a, b = model.particle_world_start[k], model.particle_world_start[k + 1]
        np.testing.assert_array_equal(q[a:b], qs)


@pytest.mark.parametrize("collision", ["mesh", "sdf"])
def test_a_particle_in_a_crevice_between_two_bones_ends_outside_both(collision):
    """Two boxes 0.6 mm apart (less than one 1 mm margin): a particle 0.2 mm inside the first is
    pushed out of it to the margin, 0.4 mm inside the second; the second then pushed it 0.4 mm back
    into the first (bp3d_knee's rectus femoris between patella and femur: -1.2 mm). The extra
    rounds for a particle two bones pushed (aiming at 0.5, then 0.25 mm) end with it outside both."""
    from warpmuscle.kernels.sdf import BoneSDF, BoneSurface, signed_distance

    a = trimesh.creation.box(extents=(0.02, 0.02, 0.02))
    va, vb = a.vertices - [0.0103, 0, 0], a.vertices + [0.0103, 0, 0]  # faces at x = -0.3 and +0.3 mm
    b = ModelBuilder()
    ids = []
    for name, v in (("a", va), ("b", vb)):
        sdf = None
        if collision == "sdf":
            sdf = BoneSDF.build(v, a.faces, voxel=2.5e-4, band=3e-3,
                                region=(np.array([-0.005, -0.005, -0.005]), np.array([0.005, 0.005, 0.005])))
        ids.append(b.add_bone(name, v, a.faces, sdf=sdf))
    p = SimParams(contact_margin=1e-3)
    b.add_world(WorldSpec("crevice", NO_VERTS, NO_FACES, attachments=[], params=p, contact_bones=ids,
                          extra_particles=np.array([[-0.0005, 0.0, 0.0]]), particle_mass=1e-3))
    model = b.finalize("cpu")
    solver = SolverSemiImplicit(model)
    s, c = model.state(), model.control()
    solver.collide(s, c)
    x = s.particle_q.numpy()
    for v in (va, vb):
        d, _ = signed_distance(BoneSurface(v, a.faces), x, max_dist=0.05)
        assert d[0] > 1e-4, (collision, d[0])  # 0.25 and 0.35 mm


def test_an_anchored_particle_is_collided_with_other_bones_not_with_its_own():
    """An attachment's one-ring neighbours follow zero-length springs to their bone, and their targets
    may lie inside it (segmentation overlap), so the contacts leave that bone to the anchor; every
    other bone still pushes them out (bp3d_knee: a vertex anchored to the tibia was 0.9 mm inside the
    patella). A muscle anchored on a ball it sits inside, with a second ball across one anchored
    vertex: the contact moves that vertex out of the second ball and leaves the first alone."""
    import warpmuscle as wm
    from warpmuscle.examples import EXAMPLE_ATTACHMENTS as A
    from warpmuscle.kernels.sdf import BoneSurface, signed_distance
    from warpmuscle.preprocess import select_vertices

    mesh = wm.example_muscle(16, 24)
    o = select_vertices(mesh, A["origin"])
    i = select_vertices(mesh, A["insertion"])
    c = mesh.vertices[i].mean(axis=0)
    other = trimesh.creation.icosphere(subdivisions=3, radius=2e-3)
    ident = (np.eye(3), np.zeros(3))

    def centre(k):  # the ball off the vertex (at a sphere's exact centre the normal sign is undefined)
        return mesh.vertices[k] + [4e-4, 2e-4, -3e-4]

    def build(radius, k=None):
        b = ModelBuilder()
        v, f = capsule(0.05, 0.01, 12, 4)
        b0 = b.add_bone("top", v + [0, 0, 0.3], f)
        ball = trimesh.creation.icosphere(subdivisions=3, radius=radius)
        b1 = b.add_bone("own", ball.vertices + c, ball.faces)
        spec = WorldSpec("m", mesh.vertices, mesh.faces, attachments=[(o, b0, ident), (i, b1, ident)])
        if k is not None:
            spec.contact_bones = [b1, b.add_bone("other", other.vertices + centre(k), other.faces)]
        b.add_world(spec)
        return b.finalize("cpu"), b1, (ball.vertices + c, ball.faces)

    model, b1, _ = build(0.01)
    ap, ab = model.anchor_particle.numpy(), model.anchor_bone.numpy()
    anchored = ap[ab == b1]
    k = int(anchored[0])  # one anchored vertex of the insertion
    # the insertion's bone: a ball with every vertex anchored to it 2 mm or more inside
    R = np.linalg.norm(mesh.vertices[anchored] - c, axis=1).max() + 2e-3
    model, b1, own = build(R, k)
    ov = other.vertices + centre(k)
    assert model.particle_attach_bone.numpy()[k] == b1
    solver = SolverSemiImplicit(model)
    s, ctl = model.state(), model.control()
    inside_own = signed_distance(BoneSurface(*own), s.particle_q.numpy()[:len(mesh.vertices)], max_dist=0.05)[0]
    solver.collide(s, ctl)
    x = s.particle_q.numpy()[:len(mesh.vertices)]
    d_other = signed_distance(BoneSurface(ov, other.faces), x[k:k + 1], max_dist=0.05)[0]
    assert d_other[0] > 5e-4, d_other
    # its own bone does not push it (nor any attached or anchored vertex inside it)
    far = anchored[np.linalg.norm(mesh.vertices[anchored] - centre(k), axis=1) > 4e-3]
    assert (inside_own[far] < -1.5e-3).all()
    np.testing.assert_array_equal(x[far], mesh.vertices[far].astype(np.float32))


def _stiff_link_chain(n=5, k=50.0, k_stiff=2000.0, m=0.002, L=0.02):
    """A hanging chain whose third spring is ``k_stiff / k`` times stiffer: its two nodes alone set
    the explicit bound."""
    b = ModelBuilder()
    bone = _anchor_bone(b)
    pts = np.array([[0, 0, -L * i] for i in range(n + 1)], float)
    springs = np.array([[i, i + 1] for i in range(n)])
    coef = np.ones(n)
    coef[2] = k_stiff / k
    p = SimParams(stiffness_frequency=None, stiffness_scale=k, gravity=(0, 0, -9.81), global_damping=30.0)
    b.add_world(WorldSpec("chain", NO_VERTS, NO_FACES, attachments=[([0], bone, (np.eye(3), np.zeros(3)))],
                          params=p, extra_particles=pts, extra_springs=springs, extra_rest=np.full(n, L),
                          extra_stiffness=coef, particle_mass=m, spring_damping_ratio=0.0))
    return b.finalize("cpu")


def test_mass_scaling_raises_the_bound_and_keeps_the_equilibrium():
    """Mass scaling gives the two nodes of the stiff link more inertia, so the chain's bound is set
    by the others; the chain stepped at 0.9 x that bound (above the physical masses' bound) comes to
    rest at the same analytic equilibrium (gravity pulls on the physical masses), while the same
    step without scaling diverges."""
    from warpmuscle.sim.solvers import scale_inertia, world_stability_bounds

    n, k, m, L = 5, 50.0, 0.002, 0.02
    model = _stiff_link_chain(n, k, 2000.0, m, L)
    plain = float(world_stability_bounds(model)[0])
    info = scale_inertia(model, 0.5)  # the stiffest 2 of 5 free nodes
    scaled = float(world_stability_bounds(model)[0])
    assert info["scaled"] == [2] and info["largest"][0] > 10 and scaled > 3 * plain
    gs = model.particle_gravity_scale.numpy()
    inv = model.particle_inv_inertia.numpy()
    assert np.sum(gs < 1) == 2 and np.all(gs[gs < 1] * (1 / inv[gs < 1]) == pytest.approx(m, rel=1e-5))
    dt = 0.9 * scaled
    z = _settle(model, SolverSemiImplicit(model), dt, int(4.0 / dt)).particle_q.numpy()[:, 2]
    ext = -np.diff(z) - L
    expected = (n - np.arange(n)) * m * 9.81 / (k * np.where(np.arange(n) == 2, 40.0, 1.0))
    np.testing.assert_allclose(ext, expected, rtol=3e-4, atol=2e-8)
    scale_inertia(model, 1.0)  # back to the physical masses: the same step diverges
    assert model.particle_inv_inertia is None and model.particle_gravity_scale is None
    q = _settle(model, SolverSemiImplicit(model), dt, 2000).particle_q.numpy()
    assert not (np.isfinite(q).all() and np.abs(q[1:, 2] + L * np.arange(1, n + 1)).max() < 0.01)


def test_mass_scaling_steps_as_the_numpy_reference():
    """The semi-implicit step with scaled inertia equals its plain-numpy reference (which reads the
    same inverse inertia and gravity scale)."""
    from warpmuscle.bench.numpy_ref import numpy_check
    from warpmuscle.sim.solvers import scale_inertia

    model = _stiff_link_chain()
    scale_inertia(model, 0.5)
    r = numpy_check(model, 1e-4, steps=20)
    assert r["ok"] and r["moved_m"] > 1e-6, r


def test_mass_scaling_rejects_a_quantile_out_of_range():
    from warpmuscle.errors import ParameterError
    from warpmuscle.sim.solvers import scale_inertia
    from warpmuscle.sim.sweep import SweepSettings

    with pytest.raises(ParameterError, match="mass_scaling must be in"):
        SweepSettings(mass_scaling=0.0)
    with pytest.raises(ParameterError, match="mass_scaling must be in"):
        SweepSettings(mass_scaling=1.5)
    with pytest.raises(ParameterError, match="quantile must be in"):
        scale_inertia(_stiff_link_chain(), -0.1)


@pytest.mark.parametrize("damping", [0.0, 0.3])
def test_the_spectral_bound_is_the_chains_own_stability_limit(damping):
    """A chain hanging from its top node, no gravity (no tension): its stiffest mode is the
    fixed-free chain's, lambda = 4 k / m sin^2((2n - 1) pi / (4n + 2)), and its springs' damping
    (the same Laplacian) pairs with that very mode, so the spectral bound, h^2 lambda = 4 - 2 h mu,
    is semi-implicit Euler's exact limit here: the chain stepped at 0.98 of it stays bounded, at
    1.03 of it blows up. Gershgorin's row sums are tight on a straight undamped chain; with damping
    its separate spring and damping bounds (the smaller of the two) lie above the true limit."""
    from warpmuscle.sim.solvers import spectral_stability_bounds, world_stability_bounds

    n, k, m, L = 12, 50.0, 0.002, 0.02
    b = ModelBuilder()
    bone = _anchor_bone(b)
    p = SimParams(stiffness_frequency=None, stiffness_scale=k, gravity=(0, 0, 0), global_damping=0.0)
    b.add_world(WorldSpec("chain", NO_VERTS, NO_FACES, attachments=[([0], bone, (np.eye(3), np.zeros(3)))],
                          params=p, extra_particles=np.array([[0, 0, -L * i] for i in range(n + 1)], float),
                          extra_springs=np.array([[i, i + 1] for i in range(n)]), extra_rest=np.full(n, L),
                          extra_stiffness=np.ones(n), particle_mass=m, spring_damping_ratio=damping,
                          node_damping_ratio=0.0))
    model = b.finalize("cpu")
    lam = 4 * k / m * np.sin((2 * n - 1) * np.pi / (4 * n + 2)) ** 2
    c = float(model.spring_damping.numpy()[0])
    mu = c / k * lam
    exact = (np.sqrt(mu * mu + 4 * lam) - mu) / lam
    h = float(spectral_stability_bounds(model)[0])
    assert (c > 0) == (damping > 0)
    assert h == pytest.approx(exact, rel=1e-4)
    gershgorin = float(world_stability_bounds(model)[0])
    if damping:  # its separate spring and damping bounds miss their pairing: above the true limit
        assert gershgorin > 1.2 * h
    else:  # a straight chain is Gershgorin's tight case
        assert 0.98 * h < gershgorin <= h

    def amplitude(dt, steps=3000):
        s0, s1 = model.state(), model.state()
        q = s0.particle_q.numpy()
        q[1:, 2] += 1e-4 * np.sin(np.arange(1, n + 1) * 2.0)  # every mode a little
        s0.particle_q.assign(q)
        solver, ctl = SolverSemiImplicit(model), model.control()
        for _ in range(steps):
            solver.step(s0, s1, ctl, dt)
            s0, s1 = s1, s0
        d = s0.particle_q.numpy()[1:, 2] + L * np.arange(1, n + 1)
        return float(np.abs(d).max()) if np.isfinite(d).all() else np.inf

    assert amplitude(0.98 * h) < 2e-3
    assert amplitude(1.03 * h) > 1e-1
