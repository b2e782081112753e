"""The sweep loop: settling measured on what the study uses, captured blocks, clearance per frame."""

import warnings

import numpy as np
import pytest
import trimesh
from scipy.spatial.transform import Rotation

import warpmuscle.kernels  # noqa: F401  (quiet Warp)
from warpmuscle.errors import ParameterError
from warpmuscle.sim import ModelBuilder, SimParams, WorldSpec
from warpmuscle.sim.sweep import SweepLoop, SweepSettings, run_sweep

from .test_solvers import _example_worlds


def _model(params=None, extra_bone=None):
    b, spec, _ = _example_worlds([])
    spec.params = params or SimParams()
    if extra_bone is not None:
        v, f = extra_bone
        spec.contact_bones = [b.add_bone("obstacle", v, f)]
    b.add_world(spec)
    return b.finalize("cpu")


def _frames(model, degrees):
    """(frames, bones, 7): the bottom bone turned about x through the origin, the others at rest."""
    out = np.tile([0, 0, 0, 0, 0, 0, 1.0], (len(degrees), model.bone_count, 1))
    out[:, 1, 3:] = Rotation.from_rotvec(np.outer(np.deg2rad(degrees), [1, 0, 0])).as_quat()
    return out


def _fibre_lengths(model, q):
    nv = int(model.surface_count[0])
    seg = model.fibre_segment_indices.numpy()
    fib = model.fibre_segment_fibre.numpy()
    return np.bincount(fib, weights=np.linalg.norm(q[seg[:, 1]] - q[seg[:, 0]], axis=1)), nv


def test_settled_frames_have_small_residual_and_stay_put():
    """A frame flagged settled has its last window's residuals under the tolerances, and stepping on
    another 1000 substeps changes no fibre's length by more than 20 x the window tolerance."""
    st = SweepSettings(max_substeps=3000)
    model = _model()
    r = run_sweep(model, _frames(model, [0, 5, 10]), st)
    assert r.settled.all(), r.residual
    assert (r.residual < st.settle_length).all() and (r.peak_speed < st.settle_speed).all()
    # never in a window that holds part of the bones' move (they arrive after the ramp)
    assert (r.steps >= st.ramp + st.check_interval).all()
    # independent check: keep stepping at the last pose and measure how much the fibres still move
    loop = SweepLoop(model, st)
    prev = _frames(model, [0])[0]
    for pose in _frames(model, [0, 5, 10]):
        loop.frame(prev, pose)
        prev = pose
    L0, _ = _fibre_lengths(model, loop.s0.particle_q.numpy())
    for _ in range(10):
        loop.block()
    L1, _ = _fibre_lengths(model, loop.s0.particle_q.numpy())
    window_tol = st.settle_length * st.check_interval * r.world_dt[0]  # a window of the world's own steps
    assert np.abs(L1 - L0).max() < 20 * window_tol, np.abs(L1 - L0).max()


def test_a_tightened_frame_is_held_to_the_plain_tolerance_at_its_last_test():
    """A frame held to a tolerance it cannot meet (``tolerance_scale`` 1e-9) steps its whole
    ``max_substeps`` and is then judged as every other frame is, at ``settle_length``: settled, with
    its residual under the plain tolerance, where the plain rule stops it sooner; at dt/2 after the
    budget the plain tolerance holds too; a frame that meets neither stays unsettled."""
    deg = [0.0, 5.0]
    for refine in (0, 8000):
        st = SweepSettings(max_substeps=1000, refine_substeps=refine)
        got = {}
        for scale in (1.0, 1e-9):
            model = _model()
            loop = SweepLoop(model, st)
            frames = _frames(model, deg)
            loop.frame(frames[0], frames[0])
            got[scale] = loop.frame(frames[0], frames[1], tolerance_scale=scale)
        assert got[1.0][1] and got[1.0][0] < 1000, got
        assert got[1e-9] == (1000, True), got  # the whole budget, then the plain test passes
    st = SweepSettings(min_substeps=100, max_substeps=100, check_interval=100, refine_substeps=8000)
    got = {}
    for scale in (1.0, 1e-9):  # the one window holds the bones' move: both go on at dt/2
        model = _model()
        loop = SweepLoop(model, st)
        frames = _frames(model, [0.0, 20.0])
        loop.frame(frames[0], frames[0])
        got[scale] = loop.frame(frames[0], frames[1], tolerance_scale=scale)
    assert got[1e-9] == got[1.0] and got[1.0][1] and 100 < got[1.0][0] < 100 + 8000, got
    st = SweepSettings(min_substeps=100, max_substeps=100, check_interval=100, refine_substeps=0)
    loop = SweepLoop(_model(), st)
    assert loop.frame(frames[0], frames[1], tolerance_scale=1e-9) == (100, False)  # the window holds the move


def test_too_few_substeps_leave_frames_unsettled():
    """With a budget of one window, the window holds the bones' move, so no frame can be settled,
    and the residual says why (a fibre length changing faster than the tolerance)."""
    st = SweepSettings(min_substeps=100, max_substeps=100, check_interval=100, refine_substeps=0)
    model = _model()
    r = run_sweep(model, _frames(model, [0, 10, 20]), st)
    assert not r.settled[1:].any()
    assert (r.steps == 100).all()
    assert (r.residual[1:] > st.settle_length).all()


def test_unsettled_frames_go_on_at_half_dt_and_settle():
    """A frame still unsettled when the budget is used goes on at dt/2 (windows of the same time):
    the same too-small budget as above now ends settled, with substeps beyond the budget, residuals
    under the tolerances, and captured and uncaptured refinement agree bit for bit."""
    model = _model()
    frames = _frames(model, [0, 10, 20])
    st = SweepSettings(min_substeps=100, max_substeps=100, check_interval=100, refine_substeps=4000)
    r = run_sweep(model, frames, st)
    assert r.settled.all(), r.residual
    assert (r.steps[1:] > st.max_substeps).all() and (r.steps <= st.max_substeps + st.refine_substeps).all()
    assert (r.residual < st.settle_length).all() and (r.peak_speed < st.settle_speed).all()
    u = run_sweep(model, frames, SweepSettings(min_substeps=100, max_substeps=100, check_interval=100,
                                               refine_substeps=4000, capture=False))
    np.testing.assert_array_equal(r.particle_q, u.particle_q)
    np.testing.assert_array_equal(r.steps, u.steps)


def test_frames_unsettled_at_half_dt_go_on_at_a_quarter():
    """With a refinement budget of one dt/2 window the frames end unsettled after 300 substeps at one
    level of refinement; with two levels (the default) they go on at dt/4 (windows of 400 substeps,
    the same 10 ms) for up to the same budget again; out-of-range levels are refused."""
    model = _model()
    frames = _frames(model, [0, 10, 20])
    # at a fixed dt 1e-4 (each world at its own bound settles this example within the budget), the
    # largest fibre's rate bounded (the default; under "rms" its frames settle in one dt/2 window)
    kw = dict(dt=1e-4, dt_bound_fraction=0.0, min_substeps=100, max_substeps=100, check_interval=100,
              refine_substeps=200, settle_fibres="max", settle_tests=1)
    one = run_sweep(model, frames, SweepSettings(refine_levels=1, **kw))
    two = run_sweep(model, frames, SweepSettings(**kw))
    late = ~one.settled[:, 0]
    assert late[1:].all() and (one.steps[late] == 300).all()
    assert (two.steps[late] > 300).all() and ((two.steps[late] - 300) % 400 == 0).all()
    assert (two.settled[late, 0] | (two.steps[late] == 700)).all()
    for bad in (-1, 5, 1.5):
        with pytest.raises(ParameterError, match="refine_levels"):
            SweepSettings(refine_levels=bad)


def test_refinement_leaves_frames_that_settle_in_budget_alone():
    """Refinement only continues frames that did not settle: a sweep that settles within its budget
    is bit for bit the same with refinement on or off."""
    model = _model()
    frames = _frames(model, [0, 5, 10])
    on = run_sweep(model, frames, SweepSettings(max_substeps=3000))
    off = run_sweep(model, frames, SweepSettings(max_substeps=3000, refine_substeps=0))
    assert on.settled.all()
    np.testing.assert_array_equal(on.particle_q, off.particle_q)
    np.testing.assert_array_equal(on.steps, off.steps)


@pytest.mark.parametrize("contact_interval, check_interval", [(2, 100), (3, 60)])
def test_captured_blocks_equal_uncaptured_bit_for_bit(contact_interval, check_interval):
    """Replaying each window from captured graphs (a unit of substeps replayed window / unit times,
    then the window's end) gives exactly the positions, steps and residuals of launching it kernel
    by kernel, also where a contact interval is odd (the unit is then 6 substeps, so the state
    buffers are back in place after each)."""
    model = _model()
    frames = _frames(model, [0, 4, 8])
    kw = dict(max_substeps=800, contact_interval=contact_interval, check_interval=check_interval)
    a = run_sweep(model, frames, SweepSettings(capture=True, **kw))
    b = run_sweep(model, frames, SweepSettings(capture=False, **kw))
    np.testing.assert_array_equal(a.particle_q, b.particle_q)
    np.testing.assert_array_equal(a.steps, b.steps)
    np.testing.assert_array_equal(a.residual, b.residual)


def test_a_fibre_through_a_bone_is_caught_by_the_clearance():
    """A sphere bone placed across the muscle's belly: without fibre contacts its fibre nodes are
    found inside (clearance_fibres < -0.5 mm, as an independent signed distance also says); with them
    the free nodes are pushed out."""
    from warpmuscle.kernels.sdf import BoneSurface, signed_distance

    sphere = trimesh.creation.icosphere(subdivisions=3, radius=0.006)
    st = SweepSettings(max_substeps=400)
    model0 = _model()
    nv = int(model0.surface_count[0])
    # where the middle slice's fibre nodes come to rest without the obstacle
    q_end = run_sweep(model0, _frames(model0, [0, 2]), st).particle_q[-1][nv:]
    S = len(q_end) // 16
    centre = q_end.reshape(S, 16, 3)[S // 2].mean(axis=0)
    bone = (sphere.vertices + centre, sphere.faces)
    out = {}
    for collide in (False, True):
        model = _model(SimParams(collide_fibres=collide), extra_bone=bone)
        r = run_sweep(model, _frames(model, [0, 2]), st)
        out[collide] = r
        if not collide:
            q = r.particle_q[-1][nv:]
            d, _ = signed_distance(BoneSurface(*bone), q, max_dist=0.05)
            np.testing.assert_allclose(r.clearance[-1, 0, 1], min(d.min(), st.clearance_max), atol=1e-6)
    assert out[False].clearance[:, 0, 1].min() < -5e-4
    free = model.particle_bone.numpy()[nv:] < 0
    assert free.all()
    assert out[True].clearance[-1, 0, 1] > -5e-4


def test_a_world_stops_where_it_would_stop_alone():
    """A settled world is frozen for the rest of its frame: in a batch with a slow-settling world
    (global damping 10/s), the default world's positions, substeps and residuals equal those of the
    default world run alone, bit for bit, and it used fewer substeps than the batch."""
    from .test_solvers import _example_worlds

    frames_deg = [0, 5, 10]
    st = SweepSettings(max_substeps=2000)
    alone = _model()
    r1 = run_sweep(alone, _frames(alone, frames_deg), st)
    b, spec, _ = _example_worlds([])
    b.replicate(spec, [SimParams(), SimParams(global_damping=10.0)])
    batch = b.finalize("cpu")
    r2 = run_sweep(batch, _frames(batch, frames_deg), st)
    np.testing.assert_array_equal(r2.world(batch, 0), r1.world(alone, 0))
    np.testing.assert_array_equal(r2.world_steps[:, 0], r1.world_steps[:, 0])
    np.testing.assert_array_equal(r2.residual[:, 0], r1.residual[:, 0])
    assert (r2.world_steps[:, 0] < r2.world_steps[:, 1]).any(), r2.world_steps
    # without freezing the fast world steps on with the slow one, and ends elsewhere
    r3 = run_sweep(batch, _frames(batch, frames_deg), SweepSettings(max_substeps=2000, freeze_settled=False))
    assert (r3.world_steps[:, 0] == r3.world_steps[:, 1]).all()
    assert not np.array_equal(r3.world(batch, 0), r1.world(alone, 0))


def _small_muscle_model(scale, params):
    """The example muscle shrunk by ``scale`` (surface and fibre nodes), both ends on bones."""
    import warpmuscle as wm
    from warpmuscle.examples import EXAMPLE_ATTACHMENTS as A
    from warpmuscle.preprocess import PreprocessParams, select_vertices

    mesh = wm.example_muscle(16, 24)
    res = wm.preprocess(mesh, A["origin"], A["insertion"], PreprocessParams(n_fibres=16, n_slices=6))
    b = ModelBuilder()
    top = b.add_bone("top", None, None)
    bottom = b.add_bone("bottom", None, None)
    ident = (np.eye(3), np.zeros(3))
    att = [(select_vertices(mesh, A["origin"]), top, ident), (select_vertices(mesh, A["insertion"]), bottom, ident)]
    b.add_world(WorldSpec("small", mesh.vertices * scale, mesh.faces, attachments=att, fibres=res, params=params,
                          fibre_nodes=np.asarray(res.network.nodes) * scale))
    return b.finalize("cpu")


def test_the_volume_mode_of_a_small_muscle_is_capped_and_stays_stable():
    """A small muscle (the example shrunk 7x) under 5e5 Pa has a volume mode faster than the explicit
    step allows (omega_p > 2/dt): uncapped it diverges within 2000 substeps; with the default cap
    (volume_frequency 1e4 rad/s) its stiffness is lowered to put omega_p exactly at the cap, the
    stability bound includes it, and it stays healthy. At the default step (0.9 x each world's own
    bound, which includes the volume mode) the uncapped one is healthy too."""
    from warpmuscle.sim.builder import volume_frequency
    from warpmuscle.sim.solvers import stability_bound

    def omega(model):
        q = model.particle_q0.numpy().astype(float)
        return volume_frequency(float(model.world_volume_stiffness.numpy()[0]), q, model.tri_indices.numpy(),
                                model.particle_mass.numpy().astype(float), model.particle_inv_mass.numpy(),
                                float(model.world_rest_volume.numpy()[0]))

    free = _small_muscle_model(1 / 7, SimParams(volume_frequency=None))
    capped = _small_muscle_model(1 / 7, SimParams())
    assert omega(free) > 2 / 1e-4 and float(free.world_volume_stiffness.numpy()[0]) == 5e5
    assert float(capped.world_volume_stiffness.numpy()[0]) < 5e5
    assert omega(capped) == pytest.approx(1e4, rel=1e-4)
    assert not stability_bound(free, 1e-4).stable and stability_bound(capped, 1e-4).stable
    poses = np.tile([0, 0, 0, 0, 0, 0, 1.0], (2, 2, 1))
    st = SweepSettings(dt=1e-4, dt_bound_fraction=0.0, max_substeps=2000)
    with pytest.warns(RuntimeWarning, match="stability bound"):
        r_free = run_sweep(free, poses, st)
    r_cap = run_sweep(capped, poses, st)
    assert r_free.status[0]["diverged"] and not r_cap.status[0]["diverged"], (r_free.status, r_cap.status)
    free_own = _small_muscle_model(1 / 7, SimParams(volume_frequency=None))
    r_own = run_sweep(free_own, poses, SweepSettings(max_substeps=2000))
    assert not r_own.status[0]["diverged"] and r_own.world_dt[0] < 2 / omega(free_own), r_own.status
    # a muscle whose volume mode is under the cap keeps its stiffness exactly
    assert float(_small_muscle_model(1.0, SimParams()).world_volume_stiffness.numpy()[0]) == 5e5


def _belly_sphere():
    """A 6 mm sphere obstacle and the centre of the example muscle's belly after a short sweep."""
    sphere = trimesh.creation.icosphere(subdivisions=3, radius=0.006)
    model0 = _model()
    nv = int(model0.surface_count[0])
    q_end = run_sweep(model0, _frames(model0, [0, 2]), SweepSettings(max_substeps=400)).particle_q[-1][nv:]
    return sphere, q_end.reshape(-1, 16, 3)[len(q_end) // 32].mean(axis=0)


def test_skipping_the_contact_queries_of_free_particles_changes_nothing():
    """A sphere bone against the muscle's belly and a hip-like sweep: with the contact step skipping
    particles that cannot have reached a bone since their last query (the default), positions,
    substeps and residuals equal those of querying every particle every time, bit for bit; and the
    skipping was used (particles remembered as free of the bone by more than the margin)."""
    from warpmuscle.sim.solvers import make_solver

    sphere, centre = _belly_sphere()
    bone = (sphere.vertices + centre + [0.004, 0, 0], sphere.faces)
    st = SweepSettings(max_substeps=1500)
    out = {}
    for skip in (False, True):
        model = _model(SimParams(), extra_bone=bone)
        solver = make_solver(model, "semi_implicit")
        solver.contact_skip = skip
        out[skip] = (run_sweep(model, _frames(model, [0, 4, 8]), st, solver=solver), solver)
    a, b = out[False][0], out[True][0]
    assert a.contacts.sum() > 0  # the bone was touched
    np.testing.assert_array_equal(a.particle_q, b.particle_q)
    np.testing.assert_array_equal(a.world_steps, b.world_steps)
    np.testing.assert_array_equal(a.residual, b.residual)
    free = out[True][1].particle_contact_free[1].numpy()  # (particle, contact bone)
    margin = SimParams().contact_margin
    assert (free > 2 * margin).mean() > 0.5, np.percentile(free, [10, 50, 90])


def test_a_bone_moved_without_a_new_frame_is_still_queried():
    """The contact step's memory is valid only while the bones stay put: a bone moved into the
    particles by a new pose (alpha already 1, no begin_frame) pushes them out on the next contact
    step exactly as with the skipping off."""
    from warpmuscle.sim.solvers import make_solver

    sphere = trimesh.creation.icosphere(subdivisions=3, radius=0.006)
    model0 = _model()
    nv = int(model0.surface_count[0])
    centre = model0.particle_q0.numpy()[nv:].mean(axis=0)
    bone = (sphere.vertices + centre + [0.03, 0, 0], sphere.faces)  # well clear of the muscle
    out = {}
    for skip in (False, True):
        model = _model(SimParams(), extra_bone=bone)
        solver = make_solver(model, "semi_implicit")
        solver.contact_skip = skip
        s, c = model.state(), model.control()
        rest = np.tile([0, 0, 0, 0, 0, 0, 1.0], (model.bone_count, 1))
        c.set_poses(rest, rest)
        c.alpha = 1.0
        solver.collide(s, c)
        solver.collide(s, c)  # the particles are now remembered as free of the obstacle
        moved = rest.copy()
        moved[2, :3] = [-0.03, 0, 0]  # the obstacle onto the muscle's belly
        c.set_poses(moved, moved)
        solver.collide(s, c)
        out[skip] = (s.particle_q.numpy().copy(), solver.contact_counts().sum())
    assert out[False][1] > 0
    np.testing.assert_array_equal(out[True][0], out[False][0])
    assert out[True][1] == out[False][1]


def test_clearance_does_not_count_an_attachment_inside_its_own_bone():
    """Attached vertices lie where the segmentation put the muscle's end, often inside the bone they
    are fixed (or anchored) to (bp3d_knee's rectus femoris: -5.3 mm): they move with it, so the
    clearance measures them against the other bones only. A bone built as a ball around the insertion vertices: they
    are 1.5 mm or more inside it, yet the stored clearance is what the free particles have."""
    import warpmuscle as wm
    from warpmuscle.examples import EXAMPLE_ATTACHMENTS as A
    from warpmuscle.kernels.sdf import BoneSurface, signed_distance
    from warpmuscle.preprocess import PreprocessParams, select_vertices

    mesh = wm.example_muscle(16, 24)
    res = wm.preprocess(mesh, A["origin"], A["insertion"], PreprocessParams(n_fibres=16, n_slices=6))
    o = select_vertices(mesh, A["origin"])
    i = select_vertices(mesh, A["insertion"])
    c = mesh.vertices[i].mean(axis=0)
    R = np.linalg.norm(mesh.vertices[i] - c, axis=1).max() + 2e-3
    ball = trimesh.creation.icosphere(subdivisions=3, radius=R)
    bv, bf = ball.vertices + c, ball.faces
    from warpmuscle.geometry import capsule

    b = ModelBuilder()
    v, f = capsule(0.05, 0.01, 12, 4)
    b0 = b.add_bone("top", v + [0, 0, 0.3], f)
    b1 = b.add_bone("ball", bv, bf)
    ident = (np.eye(3), np.zeros(3))
    spec = WorldSpec("example", mesh.vertices, mesh.faces, attachments=[(o, b0, ident), (i, b1, ident)], fibres=res)
    spec.contact_bones = [b1]
    b.add_world(spec)
    model = b.finalize("cpu")
    d_att, _ = signed_distance(BoneSurface(bv, bf), mesh.vertices[i], max_dist=0.05)
    assert d_att.max() < -1.5e-3  # every attached vertex well inside its own bone
    r = run_sweep(model, np.tile([0, 0, 0, 0, 0, 0, 1.0], (1, model.bone_count, 1)), SweepSettings(max_substeps=400))
    q = r.particle_q[-1]
    nv = int(model.surface_count[0])
    # measured: the vertices neither fixed nor anchored (one-ring neighbours) to the ball
    free = model.particle_bone.numpy()[:nv] < 0
    ap, ab = model.anchor_particle.numpy(), model.anchor_bone.numpy()
    free[ap[(ab == b1) & (ap < nv)]] = False
    d_free, _ = signed_distance(BoneSurface(bv, bf), q[:nv][free], max_dist=SweepSettings().clearance_max)
    np.testing.assert_allclose(r.clearance[-1, 0, 0], min(d_free.min(), SweepSettings().clearance_max), atol=1e-6)
    assert r.clearance[-1, 0, 0] > d_att.max()


def test_visiting_only_the_stepping_worlds_changes_nothing():
    """Worlds that settle at different substeps (three stiffnesses in one batch): with the frozen
    worlds' elements left out of the substep kernels (``SweepSettings.compact``, the default) every
    position, substep count and residual is bit for bit the one of visiting (and skipping) them."""
    from .test_solvers import _build

    model = _build([SimParams(stiffness_frequency=f) for f in (300.0, 600.0, 1200.0)])
    frames = _frames(model, [0, 6, 12])
    out = {}
    for compact in (True, False):
        out[compact] = run_sweep(model, frames, SweepSettings(compact=compact, max_substeps=2000))
    a, b = out[True], out[False]
    assert (a.world_steps.max(axis=1) > a.world_steps.min(axis=1)).any(), a.world_steps  # frozen at different times
    np.testing.assert_array_equal(a.particle_q, b.particle_q)
    np.testing.assert_array_equal(a.world_steps, b.world_steps)
    np.testing.assert_array_equal(a.residual, b.residual)
    np.testing.assert_array_equal(a.volume, b.volume)


def test_each_world_steps_at_a_fraction_of_its_own_stability_bound():
    """With ``dt_bound_fraction`` a world steps at min(dt x its dt_scale, fraction x its explicit
    bound): a stiffer world takes smaller steps than a softer one in the same batch, no step
    exceeds the bound, the steps are in the result, and the sweep is stable and settles."""
    from warpmuscle.sim.solvers import world_stability_bounds

    from .test_solvers import _build

    model = _build([SimParams(), SimParams(stiffness_frequency=2000.0), SimParams(dt_scale=0.5)])
    bounds = world_stability_bounds(model)
    st = SweepSettings(dt=4e-4, dt_bound_fraction=0.9, max_substeps=3000, mass_scaling=1.0)
    r = run_sweep(model, _frames(model, [0, 5]), st)
    want = np.minimum(st.dt * np.array([1.0, 1.0, 0.5]), 0.9 * bounds)
    np.testing.assert_allclose(r.world_dt, want, rtol=1e-6)
    assert r.world_dt[1] < r.world_dt[0]  # the stiffer world: a smaller step
    assert (r.world_dt < bounds).all() and r.settled.all()
    assert all(s["status"] == "ok" for s in r.status), r.status
    assert r.inertia["scaled"] == [0, 0, 0]


def test_the_spectral_bound_steps_each_world_further_and_still_settles(monkeypatch):
    """``stability_bound = "spectral"``: each world of a batch at 0.9 x its own spectral bound
    (larger than Gershgorin's, which bounds it from above), stable, settled, the bounds computed
    once per sweep (the stability report reads the loop's); an unknown bound is refused by name."""
    import warpmuscle.sim.solvers as solvers
    from warpmuscle.errors import ParameterError
    from warpmuscle.sim.solvers import spectral_stability_bounds, world_stability_bounds

    from .test_solvers import _build

    model = _build([SimParams(), SimParams(stiffness_frequency=2000.0)])
    gersh, spec = world_stability_bounds(model), spectral_stability_bounds(model)
    assert (spec > gersh).all()
    st = SweepSettings(dt=4e-4, dt_bound_fraction=0.9, max_substeps=3000, mass_scaling=1.0, stability_bound="spectral")
    calls = []
    monkeypatch.setattr(solvers, "spectral_stability_bounds", lambda m: calls.append(1) or spectral_stability_bounds(m))
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no "exceeds the explicit stability bound": it is the spectral one
        r = run_sweep(model, _frames(model, [0, 5]), st)
    assert len(calls) == 1
    monkeypatch.undo()
    np.testing.assert_allclose(r.world_dt, np.minimum(st.dt, 0.9 * spec), rtol=1e-5)
    assert r.stability.kind == "spectral" and r.stability.stable
    np.testing.assert_array_equal(spectral_stability_bounds(model), spec)  # the same every time
    assert (r.world_dt > 0.9 * gersh).all() and r.settled.all()
    assert all(s["status"] == "ok" for s in r.status), r.status
    with pytest.raises(ParameterError, match="stability_bound must be 'spectral' or 'gershgorin'"):
        SweepSettings(stability_bound="eigen")


def test_mass_scaling_lets_a_world_step_further_to_the_same_equilibrium():
    """With mass scaling (``sweep.mass_scaling``, 0.99 by default) each world's stiffest 1% of
    particles get the inertia that lifts their bound to the rest's: the worlds step further (the
    result says how many particles were scaled and by how much) and rest where the physical masses
    do (within the settle tolerance's reach, 0.1 mm)."""
    from warpmuscle.sim.solvers import world_stability_bounds

    from .test_solvers import _build

    params = [SimParams(), SimParams(stiffness_frequency=2000.0)]
    runs = {}
    for q in (1.0, 0.9):
        model = _build(params)
        plain = world_stability_bounds(model)
        st = SweepSettings(dt=4e-4, dt_bound_fraction=0.9, max_substeps=3000, mass_scaling=q)
        runs[q] = (run_sweep(model, _frames(model, [0, 5, 10]), st), plain, world_stability_bounds(model))
    (a, plain, _), (b, _, scaled) = runs[1.0], runs[0.9]
    assert (scaled > 1.05 * plain).all() and (b.world_dt > a.world_dt).all()
    np.testing.assert_allclose(b.world_dt, np.minimum(4e-4, 0.9 * scaled), rtol=1e-6)
    assert all(n > 0 for n in b.inertia["scaled"]) and min(b.inertia["largest"]) > 1.0
    assert a.settled.all() and b.settled.all()
    assert np.abs(b.particle_q - a.particle_q).max() < 1e-4


def test_a_worlds_own_step_sets_its_damping_and_its_settle_window():
    """A world stepping at dt x s (here s = 0.5) is damped over its own step, exp(-rate dt s), and
    its settle window lasts window x dt x s: the same displacement over one window is twice as fast."""
    from warpmuscle.sim.solvers import make_solver

    from .test_solvers import _build

    model = _build([SimParams(global_damping=50.0), SimParams(global_damping=50.0, dt_scale=0.5)])
    solver = make_solver(model, "semi_implicit")
    rate = model.world_global_damping.numpy().astype(float)
    rate = np.broadcast_to(rate, 2)
    f = solver.damping_factor(1e-4).numpy()
    np.testing.assert_allclose(f, np.exp(-rate * 1e-4 * np.array([1.0, 0.5])), rtol=1e-6)
    s, c = model.state(), model.control()
    solver.begin_window(s)
    q = s.particle_q.numpy()
    q[:, 0] += 1e-4
    s.particle_q.assign(q)
    solver.end_window(s, c, 100 * 1e-4, 1.0, 1.0, freeze=False)
    rep = solver.settle_report()
    sp = rep["residual_surface"]
    np.testing.assert_allclose(sp, [1e-4 / (100 * 1e-4), 1e-4 / (100 * 1e-4 * 0.5)], rtol=1e-4)  # float32


def test_bones_far_from_a_particle_are_not_queried_and_nothing_changes():
    """Two obstacles: a sphere pressed into the muscle's belly and a second one that moves every
    frame but stays clear of the muscle. Positions, substeps and residuals equal those of querying
    every bone for every particle, bit for bit; particles resting on the sphere remember the far
    obstacle as far (its queries skipped bone by bone, in its own frame, while it moves)."""
    from warpmuscle.sim.solvers import make_solver

    sphere, centre = _belly_sphere()
    near = (sphere.vertices + centre + [0.004, 0, 0], sphere.faces)
    far = (sphere.vertices + centre + [0.05, 0, 0], sphere.faces)
    out = {}
    for skip in (False, True):
        b, spec, _ = _example_worlds([])
        spec.contact_bones = [b.add_bone("near", *near), b.add_bone("far", *far)]
        b.add_world(spec)
        model = b.finalize("cpu")
        frames = _frames(model, [0, 4, 8])
        # the far obstacle turns about the muscle's axis every frame (a moving bone that stays clear)
        frames[:, 3, 3:] = Rotation.from_rotvec(np.outer(np.deg2rad([0, 20, 40]), [0, 0, 1])).as_quat()
        solver = make_solver(model, "semi_implicit")
        solver.contact_skip = skip
        out[skip] = (run_sweep(model, frames, SweepSettings(max_substeps=1500), solver=solver), solver)
    a, b_ = out[False][0], out[True][0]
    assert a.contacts.sum() > 0
    np.testing.assert_array_equal(a.particle_q, b_.particle_q)
    np.testing.assert_array_equal(a.world_steps, b_.world_steps)
    np.testing.assert_array_equal(a.residual, b_.residual)
    free = out[True][1].particle_contact_free[1].numpy()  # (particle, contact bone): near, far
    margin = SimParams().contact_margin
    model = out[True][1].model
    queried = (model.particle_collide.numpy() != 0) & (model.particle_bone.numpy() < 0)
    resting = queried & (free[:, 0] == -1.0)  # pushed by the near sphere at the last contact step
    assert resting.sum() > 0
    assert (free[resting, 1] > 2 * margin).all(), free[resting, 1].min()


@pytest.mark.parametrize("rms", [True, False])
def test_the_fibre_residual_is_the_rms_or_the_largest_of_the_worlds_fibre_rates(rms):
    """Two worlds (the second at half the step), fibre nodes moved by random amounts: the window's
    fibre residual of each world is the root mean square (``settle_fibres = "rms"``) or the largest
    (``"max"``, the default) of its fibres' length changes over the window time, measured here from
    the fibre lengths in numpy; the world whose one fibre moves most is not held by it under "rms"."""
    from warpmuscle.sim.solvers import make_solver

    from .test_solvers import _build

    model = _build([SimParams(), SimParams(dt_scale=0.5)])
    solver = make_solver(model, "semi_implicit")
    s, c = model.state(), model.control()
    q0 = s.particle_q.numpy().astype(np.float64)
    solver.begin_window(s)
    rng = np.random.default_rng(7)
    q = q0 + rng.normal(scale=2e-5, size=q0.shape)
    kind = model.particle_kind.numpy()
    fibre_nodes = np.flatnonzero(kind != 0)
    q[fibre_nodes[:3]] += [3e-4, 0.0, 0.0]  # a few nodes of one fibre moved far more than the rest
    s.particle_q.assign(q.astype(np.float32))
    window = 100 * 1e-4
    solver.end_window(s, c, window, 1.0, 1.0, freeze=False, rms=rms)
    got = solver.settle_report()["residual"]
    seg = model.fibre_segment_indices.numpy()
    fib = model.fibre_segment_fibre.numpy()
    L = lambda x: np.bincount(fib, weights=np.linalg.norm(x[seg[:, 1]] - x[seg[:, 0]], axis=1))
    d = np.abs(L(q.astype(np.float32).astype(np.float64)) - L(q0))
    start = np.asarray(model.fibre_world_start)
    scale = np.broadcast_to(model.world_dt_scale.numpy().astype(float), model.world_count)
    for w in range(model.world_count):
        dw = d[start[w]:start[w + 1]]
        want = (np.sqrt(np.mean(dw ** 2)) if rms else dw.max()) / (window * scale[w])
        np.testing.assert_allclose(got[w], want, rtol=2e-3)
    if rms:  # the outlier fibre alone would exceed what the rms reports
        dw = d[start[0]:start[1]]
        assert dw.max() / window > 2 * got[0]


def test_settle_fibres_must_be_rms_or_max():
    with pytest.raises(ParameterError, match="settle_fibres"):
        SweepSettings(settle_fibres="mean")


def test_frame_leverage_is_each_frames_weight_in_the_smoothed_moment_arm():
    """Measured the long way: a small change of one frame's length moves the smoothed
    finite-difference moment arm (the study's fd_poly) by leverage x the median frame's share; the
    two frames at each end of a uniform sweep weigh several times any other."""
    from warpmuscle.lines import frame_leverage, moment_arm_fd, smooth_poly

    a = np.deg2rad(np.arange(0.0, 91.0, 5.0))
    L = 0.3 + 0.02 * np.sin(a) + np.random.default_rng(1).normal(0, 1e-4, len(a))
    ma = smooth_poly(moment_arm_fd(L, a), a)
    eps = 1e-6
    resp = np.array([np.sqrt(np.mean((smooth_poly(moment_arm_fd(L + eps * np.eye(len(a))[k], a), a) - ma) ** 2)) / eps
                     for k in range(len(a))])
    lev = frame_leverage(a)
    np.testing.assert_allclose(lev, resp / np.median(resp), rtol=1e-5)
    assert lev[[0, 1, -2, -1]].min() > 5 and lev[2:-2].max() < 2, lev
    np.testing.assert_allclose(frame_leverage(a[::-1]), lev[::-1], rtol=1e-9)  # a sweep run down


def test_settle_leverage_holds_each_frame_to_its_share_of_the_length_tolerance():
    """With ``settle_leverage`` every frame's last window is under its own fibre length tolerance
    (tighter at the ends), where the plain rule stops the end frames above it, and the end frames
    step longer for it; the speed tolerance is every frame's (tolerances at which this example's
    frames stop near them)."""
    from warpmuscle.sim.sweep import settle_scales

    deg = np.arange(0.0, 41.0, 5.0)
    tol = {"settle_length": 2e-5, "settle_speed": 0.05, "max_substeps": 3000}
    st = SweepSettings(**tol, settle_leverage=True)
    scale = settle_scales(np.deg2rad(deg), st)
    assert scale[[0, 1, -2, -1]].max() < 0.4 and (scale[2:-2] == 1.0).all(), scale
    np.testing.assert_array_equal(settle_scales(np.deg2rad(deg), SweepSettings(settle_leverage=1)), 1.0)
    np.testing.assert_array_equal(settle_scales(np.deg2rad(deg), SweepSettings(settle_leverage=False)), 1.0)
    model = _model()
    r = run_sweep(model, _frames(model, deg), st, angles=np.deg2rad(deg))
    plain = run_sweep(_model(), _frames(model, deg), SweepSettings(**tol, settle_leverage=1), angles=np.deg2rad(deg))
    assert r.settled.all() and plain.settled.all()
    for res in (r, plain):
        assert (res.residual[:, 0] < st.settle_length).all() and (res.peak_speed[:, 0] < st.settle_speed).all()
    assert (r.residual[:, 0] < scale * st.settle_length).all(), (r.residual[:, 0], scale * st.settle_length)
    ends = [0, 1, -2, -1]
    assert not (plain.residual[ends, 0] < scale[ends] * st.settle_length).all()  # the plain rule stops them above
    assert (r.steps[ends] >= plain.steps[ends]).all() and r.steps[ends].sum() > plain.steps[ends].sum()


def test_the_default_holds_the_end_frames_at_most_three_times_tighter():
    """The default ``settle_leverage`` 3 caps each frame's leverage at 3: the two frames at each
    end of a sweep (leverage 10-15) at a third of ``settle_length``, their neighbours at their own
    leverage (1.5-2.3), the rest at the plain tolerance; True is the whole leverage, 1 and False
    the plain rule."""
    from warpmuscle.lines import frame_leverage
    from warpmuscle.sim.sweep import settle_scales

    for deg in (np.arange(0.0, 91.0, 5.0), np.arange(-30.0, 96.0, 5.0)):
        a = np.deg2rad(deg)
        lev = np.maximum(1.0, frame_leverage(a))
        got = settle_scales(a, SweepSettings())
        assert SweepSettings().settle_leverage == 3
        np.testing.assert_allclose(got[[0, 1, -2, -1]], 1 / 3)
        np.testing.assert_allclose(got[2:-2], 1 / lev[2:-2])
        assert 0.4 < got[2] < 0.7 and (got[4:-4] > 0.95).all(), got
        np.testing.assert_allclose(settle_scales(a, SweepSettings(settle_leverage=True)), 1 / lev)
        np.testing.assert_allclose(settle_scales(a, SweepSettings(settle_leverage=2)), 1 / np.minimum(2, lev))


def test_settle_leverage_must_be_a_number_of_at_least_one_or_a_switch():
    from warpmuscle.config import parse_assignments
    from warpmuscle.errors import ConfigError

    for bad in ("yes", 0.5, 0, -3, float("nan"), [3], None):
        with pytest.raises(ParameterError, match="settle_leverage must be a number >= 1"):
            SweepSettings(settle_leverage=bad)
    with pytest.raises(ConfigError, match="sweep.settle_leverage.*must be a number or true/false"):
        parse_assignments(["sweep.settle_leverage=maybe"])
    assert parse_assignments(["sweep.settle_leverage=true"]) == {"sweep.settle_leverage": True}
    assert parse_assignments(["sweep.settle_leverage=2"]) == {"sweep.settle_leverage": 2.0}


def test_a_sliding_settle_window_tests_every_stride_over_the_whole_window():
    """Two settle tests per 100-substep window: a test every 50 substeps, each measured over
    the last 100 (the residual a settled frame reports is its fibres' length change since 100
    substeps before, per window time), and the frame stops no later than under one test per window
    (the same measurement at every time both test)."""
    frames = None
    got = {}
    for stride in (0, 50):
        model = _model()
        frames = _frames(model, [0, 5])
        loop = SweepLoop(model, SweepSettings(max_substeps=3000, settle_tests=2 if stride else 1))
        n, ok = loop.frame(frames[0], frames[1])
        assert ok
        got[stride] = (n, loop, _fibre_lengths(model, loop.s0.particle_q.numpy())[0])
    n_plain, n_slide = got[0][0], got[50][0]
    assert n_slide % 50 == 0 and n_slide <= n_plain and n_slide >= 150, (n_slide, n_plain)
    # the same frame stepped to 100 substeps before the sliding test that settled it (a budget it cannot settle in)
    model = _model()
    early = SweepLoop(model, SweepSettings(max_substeps=n_slide - 100, refine_substeps=0, settle_tests=2))
    _, ok = early.frame(frames[0], frames[1])
    assert not ok
    L_before = _fibre_lengths(model, early.s0.particle_q.numpy())[0]
    loop, L_after = got[50][1], got[50][2]
    want = np.abs(L_after - L_before).max() / (100 * loop.world_dt[0])
    np.testing.assert_allclose(loop.solver.settle_report()["residual"][0], want, rtol=2e-3)


def test_settle_tests_split_the_window_into_whole_units():
    with pytest.raises(ParameterError, match="settle_tests = 3"):
        SweepSettings(settle_tests=3)  # 100 / 3
    with pytest.raises(ParameterError, match="settle_tests = 2"):
        SweepSettings(check_interval=50, settle_tests=2)  # 25 substeps: odd
    with pytest.raises(ParameterError, match="settle_tests = 2"):
        SweepSettings(check_interval=60, contact_interval=4, settle_tests=2)  # 30: not a multiple of 4
    with pytest.raises(ParameterError, match="settle_tests must be"):
        SweepSettings(settle_tests=0)
    assert SweepSettings(check_interval=120, contact_interval=3, settle_tests=2).settle_tests == 2
