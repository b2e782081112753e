"""Warp kernels of the batched mass-spring soft body (thesis eq. 7-11) and its constraints, each with
its host launcher (``launch_<kernel>``, as Newton's ``kernels_particle.py`` pairs them).

All kernels run over the flat arrays of every world ("muscle x variant") at once; the world of an
element comes from ``*_world`` arrays, and a world whose ``world_status`` is non-zero (diverged) is
skipped, so it stops while the others go on.

Indexing rule (one for every per-world *parameter* array ``world_*`` of the Model): it is read as
``arr[w % arr.shape[0]]`` (:func:`row`, which skips the integer division where the array has one row
or one per world), so one row serves all worlds and one row per world varies it. Offsets
(``world_contact_start``) and the solver's per-world state (``world_status``, ``world_volume``, ...)
always have one row per world and are read ``arr[w]``.

Parameter groups: ``# Model:`` topology and parameters (fields of the Model, same names);
``# State in:`` particle state (``particle_q`` [m], ``particle_qd`` [m/s], ``particle_f`` [N]) and
the solver's per-world state; ``# Control:`` what changes per step (bone poses, ``alpha``, ``dt``,
the step index); ``# Solver:`` the solver's own settings; ``# Out:`` what the kernel writes, named
``*_out`` (arrays also read are said to be "read and written"). Launchers pass every argument by
name (:func:`warpmuscle.kernels.launch.launch`).

Bone poses are ``wp.transform`` (position, quaternion); inside a frame change the bones move
smoothly from ``pose_prev`` to ``pose_next`` (linear position, slerp rotation) by ``alpha``;
:func:`eval_bone_transforms` evaluates that once per bone and step, and the other kernels read ``bone_X``.
"""

from __future__ import annotations

import weakref

import numpy as np
import warp as wp

from .launch import launch

wp.set_module_options({"enable_backward": False})

STATUS_OK = 0
STATUS_NAN = 1
STATUS_VELOCITY = 2
#: a live world settled in this frame: frozen (every stepping kernel skips it, as it skips a diverged
#: world) until the next frame begins (:func:`begin_frame` makes it STATUS_OK again)
STATUS_SETTLED = 3
CONTACT_PASSES = wp.constant(3)  #: projections per particle and bone in solve_bone_contacts
#: rounds over the bones in solve_bone_contacts for a particle pushed by two or more bones (a crevice
#: narrower than two margins: moving out of one bone took it into the other); round r aims at
#: margin / 2**r, so the last round leaves it outside both wherever the gap is open at all
CONTACT_ROUNDS = wp.constant(4)


# ----------------------------------------------------------------------------- active elements


class ActiveSet:
    """The elements (particles, springs, triangles, anchors) of the worlds that are stepping, as
    index arrays the per-element kernels of a substep read (``i = active[tid]``, -1 = none).

    A settled world is frozen until its next frame, but its elements would still be visited (and
    skipped) by every kernel of every substep: with nine of ten worlds of a batch frozen a substep
    cost twice the one world alone (measured on the default scene's hip batch). :meth:`select`
    lists only the stepping worlds' elements, in their order (so every sum is taken in the same
    order: results are bit for bit those of the full launch), padded with -1 up to a size from a
    short geometric series (so a captured block is reused until the set shrinks past a size, not
    re-captured at every change). :attr:`key` names the sizes and which kinds are whole (one captured
    graph per key: a set padded up to every element's count is not the whole set)."""

    KINDS = ("particle", "spring", "tri", "anchor")

    def __init__(self, model):
        m = model
        pw = m.particle_world.numpy()
        self.world_of = {"particle": pw,
                         "spring": pw[m.spring_indices.numpy()[:, 0]] if m.spring_count else np.zeros(0, np.int32),
                         "tri": m.tri_world.numpy() if m.tri_indices.shape[0] else np.zeros(0, np.int32),
                         "anchor": pw[m.anchor_particle.numpy()] if m.anchor_particle.shape[0] else np.zeros(0, np.int32)}
        self.total = {k: len(v) for k, v in self.world_of.items()}
        self.index = {k: wp.array(np.arange(n, dtype=np.int32) if n else np.full(1, -1, np.int32),
                                  dtype=wp.int32, device=m.device) for k, n in self.total.items()}
        self.count = dict(self.total)
        #: per kind 1 where the set holds every element, in order (the kernels then skip the list)
        self.full = {k: 1 for k in self.KINDS}
        self.mask = np.ones(m.world_count, bool)

    @staticmethod
    def _size(n: int, total: int) -> int:
        if n >= total:
            return total
        size = 64
        while size < n:
            size = int(np.ceil(size * 1.25))
        return min(size, total)

    def select(self, mask) -> bool:
        """Make the stepping set the worlds of ``mask`` (world_count,) bool; True if it changed."""
        mask = np.asarray(mask, bool)
        if np.array_equal(mask, self.mask):
            return False
        self.mask = mask.copy()
        for k in self.KINDS:
            idx = np.flatnonzero(mask[self.world_of[k]]).astype(np.int32)
            n = self._size(len(idx), self.total[k])
            buf = np.full(max(self.total[k], 1), -1, np.int32)
            buf[:len(idx)] = idx
            self.index[k].assign(buf)
            self.count[k] = n
            self.full[k] = int(len(idx) == self.total[k])  # every element: the list is 0, 1, 2, ...
        return True

    @property
    def key(self) -> tuple:
        return tuple(self.count[k] for k in self.KINDS) + tuple(self.full[k] for k in self.KINDS)


_PER_MODEL: dict = {}  #: (id(model), what) -> (weak reference to the model, the value made for it)


def per_model(model, what: str, make):
    """``make(model)``, made once per model and kept while the model lives (a sweep grid builds many
    models: nothing outlives its model)."""
    key = (id(model), what)
    got = _PER_MODEL.get(key)
    if got is None or got[0]() is not model:
        got = (weakref.ref(model), make(model))
        _PER_MODEL[key] = got
        weakref.finalize(model, _PER_MODEL.pop, key, None)
    return got[1]


def full_set(model) -> ActiveSet:
    """Every element of ``model`` (one per model, :func:`per_model`)."""
    return per_model(model, "full set", ActiveSet)


@wp.func
def row(w: int, n: int):
    """``w % n``, the row of world ``w`` in a per-world array of ``n`` rows (the indexing rule above),
    without the integer division (tens of cycles per element on the CPU) where ``n`` is 1 or more
    than ``w``."""
    if n == 1:
        return 0
    if w < n:
        return w
    return w % n


@wp.func
def element(active: wp.array(dtype=wp.int32), full: int, t: int):
    """The element thread ``t`` visits: its own index where the :class:`ActiveSet` holds every
    element (``full`` != 0: the list would be 0, 1, 2, ...; one load per element saved), else the
    ``t``-th of the list (-1: none)."""
    if full != 0:
        return t
    return active[t]


@wp.func
def interp_pose(prev: wp.transform, nxt: wp.transform, alpha: float):
    p = wp.lerp(wp.transform_get_translation(prev), wp.transform_get_translation(nxt), alpha)
    q = wp.quat_slerp(wp.transform_get_rotation(prev), wp.transform_get_rotation(nxt), alpha)
    return wp.transform(p, q)


@wp.func
def tri_signed_volume(x0: wp.vec3, x1: wp.vec3, x2: wp.vec3):
    """x0 . (x1 x x2) / 6 [m^3]: the triangle's share of the enclosed volume (divergence theorem)."""
    return wp.dot(x0, wp.cross(x1, x2)) / 6.0


@wp.func
def tri_volume_gradient(x0: wp.vec3, x1: wp.vec3, x2: wp.vec3):
    """6 x the gradient of :func:`tri_signed_volume` with respect to x0, x1, x2 [m^2]:
    (x1 x x2, x2 x x0, x0 x x1)."""
    return wp.cross(x1, x2), wp.cross(x2, x0), wp.cross(x0, x1)


@wp.func
def tri_area_normal(x0: wp.vec3, x1: wp.vec3, x2: wp.vec3):
    """(x1 - x0) x (x2 - x0) [m^2]: twice the area along the outward normal; the sum of the three
    rows of :func:`tri_volume_gradient`."""
    return wp.cross(x1 - x0, x2 - x0)


# ----------------------------------------------------------------------------- bones


@wp.kernel
def eval_bone_transforms(
    # Control:
    bone_pose_prev: wp.array(dtype=wp.transform),
    bone_pose_next: wp.array(dtype=wp.transform),
    bone_alpha: wp.array(dtype=float),
    # Out:
    bone_X_out: wp.array(dtype=wp.transform),
    bone_X_inv_out: wp.array(dtype=wp.transform),
):
    """Each bone's pose for this step, interp(prev, next, alpha) with alpha = ``bone_alpha[0]`` (on the
    device, so captured substeps need no host), and its inverse (once per bone)."""
    b = wp.tid()
    X = interp_pose(bone_pose_prev[b], bone_pose_next[b], bone_alpha[0])
    bone_X_out[b] = X
    bone_X_inv_out[b] = wp.transform_inverse(X)


def launch_eval_bone_transforms(model, control, bone_X_out, bone_X_inv_out):
    """Bone poses of this step from ``control`` (pose_prev, pose_next, alpha) into ``bone_X_out``."""
    launch(eval_bone_transforms, model.bone_count, model.device,
           bone_pose_prev=control.pose_prev, bone_pose_next=control.pose_next, bone_alpha=control.bone_alpha,
           bone_X_out=bone_X_out, bone_X_inv_out=bone_X_inv_out)


@wp.func
def ramp_alpha(n: int, ramp: int):
    """Bone interpolation parameter of substep n (0-based) of a frame whose bones arrive after
    ``ramp`` substeps: smoothstep s = t^2 (3 - 2 t), t = min(1, (n + 1) / ramp), so the bones
    start and stop without a jump in velocity."""
    t = wp.min(1.0, float(n + 1) / float(ramp))
    return t * t * (3.0 - 2.0 * t)


@wp.kernel
def count_substep(
    # Out (read and written):
    substep_out: wp.array(dtype=wp.int32),
):
    """One thread: one more substep, in the frame (``substep_out[0]``) and in all (``[1]``)."""
    substep_out[0] = substep_out[0] + 1
    substep_out[1] = substep_out[1] + 1


@wp.kernel
def eval_ramp_alpha(
    # State in:
    substep: wp.array(dtype=wp.int32),
    # Control:
    ramp: int,
    # Out:
    bone_alpha_out: wp.array(dtype=float),
):
    """One thread: the bones' alpha for the frame's next substep, :func:`ramp_alpha` (substep[0], ramp)."""
    bone_alpha_out[0] = ramp_alpha(substep[0], ramp)


@wp.kernel
def begin_frame(
    # Out (read and written):
    substep_out: wp.array(dtype=wp.int32),
    world_status_out: wp.array(dtype=wp.int32),
):
    """A new frame starts at substep 0 (thread 0) and every world settled in the last frame steps
    again (one thread per world)."""
    w = wp.tid()
    if w == 0:
        substep_out[0] = 0
    if world_status_out[w] == STATUS_SETTLED:
        world_status_out[w] = STATUS_OK


def launch_count_substep(model, substep_out):
    launch(count_substep, 1, model.device, substep_out=substep_out)


def launch_eval_ramp_alpha(model, substep, ramp, bone_alpha_out):
    launch(eval_ramp_alpha, 1, model.device, substep=substep, ramp=int(ramp), bone_alpha_out=bone_alpha_out)


def launch_begin_frame(model, substep_out, world_status_out):
    launch(begin_frame, model.world_count, model.device, substep_out=substep_out, world_status_out=world_status_out)


# ----------------------------------------------------------------------------- forces


@wp.func
def add_spring_force(
    s: int,
    spring_indices: wp.array(dtype=wp.vec2i),
    spring_params: wp.array(dtype=wp.vec3),
    spring_world: wp.array(dtype=wp.int32),
    particle_q: wp.array(dtype=wp.vec3),
    particle_qd: wp.array(dtype=wp.vec3),
    world_status: wp.array(dtype=wp.int32),
    particle_f_out: wp.array(dtype=wp.vec3),
):
    """Spring ``s``'s force into ``particle_f_out`` (:func:`eval_spring_forces`)."""
    if world_status[spring_world[s]] != 0:
        return
    ij = spring_indices[s]
    i = ij[0]
    j = ij[1]
    d = particle_q[j] - particle_q[i]
    l = wp.length(d)
    if l < 1.0e-12:
        return
    par = spring_params[s]  # l0, k, c
    k = par[1]
    fs = d * (k * (l - par[0]) / l) + (particle_qd[j] - particle_qd[i]) * par[2]
    wp.atomic_add(particle_f_out, i, fs)
    wp.atomic_sub(particle_f_out, j, fs)


@wp.kernel
def eval_spring_forces(
    active: wp.array(dtype=wp.int32),
    # Model:
    spring_indices: wp.array(dtype=wp.vec2i),
    spring_params: wp.array(dtype=wp.vec3),
    spring_world: wp.array(dtype=wp.int32),
    # State in:
    particle_q: wp.array(dtype=wp.vec3),
    particle_qd: wp.array(dtype=wp.vec3),
    world_status: wp.array(dtype=wp.int32),
    # Out:
    particle_f_out: wp.array(dtype=wp.vec3),
):
    """F = k (|l| - l0) l/|l| + c (v_j - v_i) on i, the opposite on j (eq. 7 and 10) [N]; ``k`` [N/m]
    per spring; springs of a world that is not stepping (diverged or settled) are skipped. A spring's
    two indices and its (l0, k, c) are one vector load each (as three float arrays and a 2-D index
    array, the pass took 1.4x as long on the CPU: benchmarks/README.md, twenty-fourth session)."""
    s = active[wp.tid()]
    if s >= 0:
        add_spring_force(s, spring_indices, spring_params, spring_world, particle_q, particle_qd, world_status,
                         particle_f_out)


@wp.kernel
def eval_spring_forces_all(
    # Model:
    spring_indices: wp.array(dtype=wp.vec2i),
    spring_params: wp.array(dtype=wp.vec3),
    spring_world: wp.array(dtype=wp.int32),
    # State in:
    particle_q: wp.array(dtype=wp.vec3),
    particle_qd: wp.array(dtype=wp.vec3),
    world_status: wp.array(dtype=wp.int32),
    # Out:
    particle_f_out: wp.array(dtype=wp.vec3),
):
    """:func:`eval_spring_forces` over every spring, without the active list (the one pass of a
    substep where the list's load and branch cost 10%; the same sums in the same order)."""
    add_spring_force(wp.tid(), spring_indices, spring_params, spring_world, particle_q, particle_qd, world_status,
                     particle_f_out)


def launch_eval_spring_forces(model, state, particle_f_out, world_status, active=None):
    """Add the force of every spring of a stepping world to ``particle_f_out`` [N] (``active``: the
    :class:`ActiveSet` to visit, default every element)."""
    m = model
    act = active or full_set(m)
    args = dict(spring_indices=m.spring_indices, spring_params=m.spring_params, spring_world=m.spring_world,
                particle_q=state.particle_q, particle_qd=state.particle_qd, world_status=world_status,
                particle_f_out=particle_f_out)
    if act.full["spring"]:
        launch(eval_spring_forces_all, act.count["spring"], m.device, **args)
    else:
        launch(eval_spring_forces, act.count["spring"], m.device, active=act.index["spring"], **args)


@wp.kernel
def eval_anchor_forces(
    active: wp.array(dtype=wp.int32),
    full: int,
    # Model:
    anchor_particle: wp.array(dtype=wp.int32),
    anchor_bone: wp.array(dtype=wp.int32),
    anchor_local: wp.array(dtype=wp.vec3),
    anchor_stiffness: wp.array(dtype=float),
    particle_world: wp.array(dtype=wp.int32),
    # State in:
    particle_q: wp.array(dtype=wp.vec3),
    world_status: wp.array(dtype=wp.int32),
    # Control:
    bone_X: wp.array(dtype=wp.transform),
    # Out:
    particle_f_out: wp.array(dtype=wp.vec3),
):
    """Zero-length spring from a particle to its bone-fixed target: F = k (target - x) [N]."""
    a = element(active, full, wp.tid())
    if a < 0:
        return
    i = anchor_particle[a]
    if world_status[particle_world[i]] != 0:
        return
    b = anchor_bone[a]
    X = bone_X[b]
    target = wp.transform_point(X, anchor_local[a])
    wp.atomic_add(particle_f_out, i, (target - particle_q[i]) * anchor_stiffness[a])


def launch_eval_anchor_forces(model, state, world_status, bone_X, particle_f_out, active=None):
    """Add every anchor's force (towards its bone target at poses ``bone_X``) to ``particle_f_out``."""
    m = model
    if m.anchor_particle.shape[0] == 0:
        return
    act = active or full_set(m)
    launch(eval_anchor_forces, act.count["anchor"], m.device, active=act.index["anchor"], full=act.full["anchor"],
           anchor_particle=m.anchor_particle, anchor_bone=m.anchor_bone, anchor_local=m.anchor_local,
           anchor_stiffness=m.anchor_stiffness, particle_world=m.particle_world, particle_q=state.particle_q,
           world_status=world_status, bone_X=bone_X, particle_f_out=particle_f_out)


@wp.kernel
def eval_tether_forces(
    active: wp.array(dtype=wp.int32),
    full: int,
    # Model:
    particle_world: wp.array(dtype=wp.int32),
    particle_inv_mass: wp.array(dtype=float),
    world_tether_stiffness: wp.array(dtype=float),
    # State in:
    particle_q: wp.array(dtype=wp.vec3),
    world_status: wp.array(dtype=wp.int32),
    # Control:
    bone_alpha: wp.array(dtype=float),
    tether_from: wp.array(dtype=wp.vec3),
    tether_to: wp.array(dtype=wp.vec3),
    # Out:
    particle_f_out: wp.array(dtype=wp.vec3),
):
    """Zero-length spring from a free particle to its tether target, which moves from ``tether_from``
    to ``tether_to`` with the bones (alpha): F = k_w (target - x) [N] with its world's k_w."""
    i = element(active, full, wp.tid())
    if i < 0:
        return
    w = particle_world[i]
    k = world_tether_stiffness[row(w, world_tether_stiffness.shape[0])]
    if k == 0.0 or world_status[w] != 0 or particle_inv_mass[i] == 0.0:
        return
    a = bone_alpha[0]
    target = tether_from[i] * (1.0 - a) + tether_to[i] * a
    wp.atomic_add(particle_f_out, i, (target - particle_q[i]) * k)


def launch_eval_tether_forces(model, state, world_status, bone_alpha, tether_from, tether_to, particle_f_out,
                              active=None):
    """Add every free particle's tether force (towards its target between ``tether_from`` and
    ``tether_to`` at the bones' alpha) to ``particle_f_out`` (nothing in a world without tethers)."""
    m = model
    act = active or full_set(m)
    launch(eval_tether_forces, act.count["particle"], m.device, active=act.index["particle"], full=act.full["particle"],
           particle_world=m.particle_world, particle_inv_mass=m.particle_inv_mass,
           world_tether_stiffness=m.world_tether_stiffness, particle_q=state.particle_q, world_status=world_status,
           bone_alpha=bone_alpha, tether_from=tether_from, tether_to=tether_to, particle_f_out=particle_f_out)


@wp.kernel
def eval_world_volume(
    active: wp.array(dtype=wp.int32),
    full: int,
    # Model:
    tri_indices: wp.array(dtype=wp.vec3i),
    tri_world: wp.array(dtype=wp.int32),
    # State in:
    particle_q: wp.array(dtype=wp.vec3),
    # Out:
    world_volume_out: wp.array(dtype=float),
):
    """V_w = sum over the world's surface triangles of x0 . (x1 x x2) / 6 [m^3] (accumulated: zero
    ``world_volume_out`` first)."""
    t = element(active, full, wp.tid())
    if t < 0:
        return
    tri = tri_indices[t]
    x0 = particle_q[tri[0]]
    x1 = particle_q[tri[1]]
    x2 = particle_q[tri[2]]
    wp.atomic_add(world_volume_out, tri_world[t], tri_signed_volume(x0, x1, x2))


def launch_eval_world_volume(model, particle_q, world_volume_out, active=None):
    """(world_count,) enclosed volume of each world's surface into ``world_volume_out`` (zeroed here;
    with ``active``, of its worlds only, the others 0)."""
    m = model
    world_volume_out.zero_()
    if m.tri_indices.shape[0] == 0:
        return
    act = active or full_set(m)
    launch(eval_world_volume, act.count["tri"], m.device, active=act.index["tri"], full=act.full["tri"],
           tri_indices=m.tri_indices, tri_world=m.tri_world, particle_q=particle_q, world_volume_out=world_volume_out)


@wp.kernel
def eval_pressure_forces(
    active: wp.array(dtype=wp.int32),
    full: int,
    # Model:
    tri_indices: wp.array(dtype=wp.vec3i),
    tri_world: wp.array(dtype=wp.int32),
    world_rest_volume: wp.array(dtype=float),
    world_volume_stiffness: wp.array(dtype=float),
    # State in:
    particle_q: wp.array(dtype=wp.vec3),
    world_volume: wp.array(dtype=float),
    world_status: wp.array(dtype=wp.int32),
    # Out:
    particle_f_out: wp.array(dtype=wp.vec3),
):
    """Pressure p = K (V0 - V) / V0 [Pa] pushing each triangle along its area normal, a third per
    vertex: f = p (x1 - x0) x (x2 - x0) / 6 [N] (the triangle's volume gradient, shared equally by
    its vertices; summed over the surface it is the gradient of the volume energy)."""
    t = element(active, full, wp.tid())
    if t < 0:
        return
    w = tri_world[t]
    if world_status[w] != 0:
        return
    v0 = world_rest_volume[row(w, world_rest_volume.shape[0])]
    p = world_volume_stiffness[row(w, world_volume_stiffness.shape[0])] * (v0 - world_volume[w]) / v0
    tri = tri_indices[t]
    i0 = tri[0]
    i1 = tri[1]
    i2 = tri[2]
    n = tri_area_normal(particle_q[i0], particle_q[i1], particle_q[i2]) * (p / 6.0)
    wp.atomic_add(particle_f_out, i0, n)
    wp.atomic_add(particle_f_out, i1, n)
    wp.atomic_add(particle_f_out, i2, n)


def launch_eval_pressure_forces(model, state, world_volume, world_status, particle_f_out, active=None):
    """Add the volume pressure force (from the volumes ``world_volume``) to ``particle_f_out``."""
    m = model
    if m.tri_indices.shape[0] == 0:
        return
    act = active or full_set(m)
    launch(eval_pressure_forces, act.count["tri"], m.device, active=act.index["tri"], full=act.full["tri"],
           tri_indices=m.tri_indices, tri_world=m.tri_world, world_rest_volume=m.world_rest_volume,
           world_volume_stiffness=m.world_volume_stiffness, particle_q=state.particle_q, world_volume=world_volume,
           world_status=world_status, particle_f_out=particle_f_out)


# ----------------------------------------------------------------------------- semi-implicit Euler


def inertia_arrays(model) -> tuple:
    """(inverse inertia, gravity scale) of every particle, as the semi-implicit step reads them:
    ``particle_inv_inertia`` and ``particle_gravity_scale``, or without mass scaling the inverse masses
    and ones (made once and kept on the model)."""
    m = model
    if m.particle_gravity_scale is None:
        m.particle_gravity_scale = wp.ones(m.particle_count, dtype=float, device=m.device)
    inv = m.particle_inv_inertia if m.particle_inv_inertia is not None else m.particle_inv_mass
    return inv, m.particle_gravity_scale


@wp.kernel
def advance_semi_implicit(
    active: wp.array(dtype=wp.int32),
    full: int,
    # Model:
    particle_inv_inertia: wp.array(dtype=float),
    particle_gravity_scale: wp.array(dtype=float),
    particle_world: wp.array(dtype=wp.int32),
    particle_bone: wp.array(dtype=wp.int32),
    particle_local: wp.array(dtype=wp.vec3),
    world_gravity: wp.array(dtype=wp.vec3),
    world_node_damping: wp.array(dtype=float),
    world_dt_scale: wp.array(dtype=float),
    # State in:
    particle_q: wp.array(dtype=wp.vec3),
    particle_qd: wp.array(dtype=wp.vec3),
    particle_f: wp.array(dtype=wp.vec3),
    world_status: wp.array(dtype=wp.int32),
    substep: wp.array(dtype=wp.int32),
    # Control:
    bone_X: wp.array(dtype=wp.transform),
    dt: float,
    ramp: int,
    carry: int,
    particle_carry: wp.array(dtype=wp.vec3),
    world_damping_factor: wp.array(dtype=float),
    # Out:
    particle_q_out: wp.array(dtype=wp.vec3),
    particle_qd_out: wp.array(dtype=wp.vec3),
):
    """Symplectic Euler: v' = v + dt (f/m + g - c_d v / m) (eq. 8, 9, 11), x' = x + dt v'; bone-attached
    particles follow their bone rigidly, their velocity the finite difference. A world's step is
    dt x world_dt_scale [s]. ``m`` is the particle's inertia (its mass unless mass scaling raised
    it); gravity's pull stays its own mass's: g x mass / inertia (``particle_gravity_scale``).

    In the same pass (a sweep's substep, :meth:`SolverSemiImplicit.advance`): with ``carry`` != 0
    the free particle is carried by its share of the frame's predicted displacement, as
    :func:`apply_carry` does after the step (read before :func:`count_substep`, so the frame's
    substep is ``substep[0] + 1`` of ``apply_carry``'s), and every velocity is multiplied by its
    world's global damping factor, as :func:`apply_global_damping` does; bit for bit the three
    passes one after the other (tested), in one pass over the particles instead of three. The plain
    step (:func:`launch_integrate_semi_implicit`) is this kernel without carry and with factor 1."""
    i = element(active, full, wp.tid())
    if i < 0:
        return
    w = particle_world[i]
    if world_status[w] != 0:
        particle_q_out[i] = particle_q[i]
        particle_qd_out[i] = particle_qd[i]
        return
    h = dt * world_dt_scale[row(w, world_dt_scale.shape[0])]
    factor = world_damping_factor[row(w, world_damping_factor.shape[0])]
    b = particle_bone[i]
    if b >= 0:
        x = wp.transform_point(bone_X[b], particle_local[i])
        particle_qd_out[i] = ((x - particle_q[i]) / h) * factor
        particle_q_out[i] = x
        return
    im = particle_inv_inertia[i]
    c = world_node_damping[row(w, world_node_damping.shape[0])]
    g = world_gravity[row(w, world_gravity.shape[0])]
    gs = particle_gravity_scale[i]
    if gs != 1.0:  # (a branch, not g * gs: an unscaled particle steps exactly as without scaling)
        g = g * gs
    v = particle_qd[i] + h * (particle_f[i] * im + g - particle_qd[i] * (c * im))
    x = particle_q[i] + h * v
    if carry != 0:
        s = substep[0] + 1  # the count after this substep, as apply_carry reads it
        da = ramp_alpha(s - 1, ramp) - ramp_alpha(s - 2, ramp)
        if da != 0.0:
            x = x + particle_carry[i] * da
    particle_q_out[i] = x
    particle_qd_out[i] = v * factor


def launch_integrate_semi_implicit(model, state_in, state_out, world_status, bone_X, dt, active=None):
    """One symplectic Euler step from ``state_in`` (forces in ``state_in.particle_f``) to ``state_out``
    (with ``active``, of its worlds only: the others' particles in ``state_out`` are left as they are):
    :func:`advance_semi_implicit` without carry and with damping factor 1 (v x 1 is v, bit for bit)."""
    one, counter = per_model(model, "plain step", lambda m: (wp.ones(1, dtype=float, device=m.device),
                                                              wp.zeros(2, dtype=wp.int32, device=m.device)))
    launch_advance_semi_implicit(model, state_in, state_out, world_status, counter, bone_X, dt, 1, None, one,
                                 active=active)


def launch_advance_semi_implicit(model, state_in, state_out, world_status, substep, bone_X, dt, ramp: int,
                                 particle_carry, world_damping_factor, active=None):
    """The symplectic step of :func:`launch_integrate_semi_implicit`, then what
    :func:`launch_apply_carry` (with ``particle_carry``; None: none) and
    :func:`launch_apply_global_damping` (``world_damping_factor``) do to ``state_out``, in one launch
    (the same result bit for bit)."""
    m = model
    act = active or full_set(m)
    inv_inertia, gravity_scale = inertia_arrays(m)
    launch(advance_semi_implicit, act.count["particle"], m.device, active=act.index["particle"],
           full=act.full["particle"],
           particle_inv_inertia=inv_inertia, particle_gravity_scale=gravity_scale,
           particle_world=m.particle_world, particle_bone=m.particle_bone,
           particle_local=m.particle_local, world_gravity=m.world_gravity, world_node_damping=m.world_node_damping,
           world_dt_scale=m.world_dt_scale, particle_q=state_in.particle_q, particle_qd=state_in.particle_qd,
           particle_f=state_in.particle_f, world_status=world_status, substep=substep, bone_X=bone_X,
           dt=float(dt), ramp=int(ramp), carry=int(particle_carry is not None),
           particle_carry=particle_carry if particle_carry is not None else state_in.particle_f,
           world_damping_factor=world_damping_factor,
           particle_q_out=state_out.particle_q, particle_qd_out=state_out.particle_qd)


# ----------------------------------------------------------------------------- contacts, damping, divergence


@wp.func
def without_inward(v: wp.vec3, n: wp.vec3):
    """The velocity ``v`` without its component into the surface of outward normal ``n``."""
    vn = wp.dot(v, n)
    if vn < 0.0:
        return v - n * vn
    return v


@wp.kernel
def solve_bone_contacts(
    active: wp.array(dtype=wp.int32),
    full: int,
    # Model:
    particle_world: wp.array(dtype=wp.int32),
    particle_bone: wp.array(dtype=wp.int32),
    particle_collide: wp.array(dtype=wp.int32),
    particle_attach_bone: wp.array(dtype=wp.int32),
    world_contact_start: wp.array(dtype=wp.int32),
    contact_bone: wp.array(dtype=wp.int32),
    bone_mesh: wp.array(dtype=wp.uint64),
    bone_watertight: wp.array(dtype=wp.int32),
    bone_volume: wp.array(dtype=wp.uint64),
    world_margin: wp.array(dtype=float),
    world_band: wp.array(dtype=float),
    # State in:
    world_status: wp.array(dtype=wp.int32),
    # Control:
    bone_X: wp.array(dtype=wp.transform),
    bone_X_inv: wp.array(dtype=wp.transform),
    bones_moved: wp.array(dtype=wp.int32),
    skip: int,
    # Out (read and written):
    particle_q_out: wp.array(dtype=wp.vec3),
    particle_qd_out: wp.array(dtype=wp.vec3),
    world_contact_count_out: wp.array(dtype=wp.int32),
    particle_touched_out: wp.array(dtype=wp.int32),
    particle_ref_out: wp.array(dtype=wp.vec3),
    particle_free_out: wp.array(dtype=float),
    particle_contact_ref_out: wp.array2d(dtype=wp.vec3),
    particle_contact_free_out: wp.array2d(dtype=float),
):
    """Push a free particle that is inside, or closer than ``margin`` to, a bone its world may touch
    onto the bone surface plus margin (signed distance from ``wp.Mesh`` queries in the bone frame:
    normal sign for watertight bones, winding number otherwise); the inward velocity is removed.
    Only surfaces within ``margin + band`` are searched: contacts are resolved often enough that no
    particle gets deeper than ``band`` between two resolutions. A bone with a narrow-band SDF
    (``bone_volume`` != 0) is queried there instead: d and its gradient by trilinear sampling, the
    particle moved by (margin - d) along the gradient.

    Skipped where it cannot change anything, bone by bone: for each bone its world may touch (slot j
    of its contact list) a particle remembers where it last queried that bone, in the bone's own
    frame, and how far it then was from it (``free[i, j]``, the signed distance; -1 once the bone
    pushed it). While the particle, seen from the bone, has moved less than (free - margin) / 2 from
    there, it cannot be within the margin of that bone (the distance is 1-Lipschitz, its trilinear
    samples at most sqrt(3)-Lipschitz, and rigid in the bone's frame), so that bone's queries are
    skipped: a particle resting on the femur queries the femur, not the pelvis, and a moving bone
    is queried only by the particles it comes near. While no bone has moved since the last contact
    step (``bones_moved[0] == 0``, :func:`eval_bones_moved`) one test per particle comes first:
    where it was at its last contact step (``particle_ref``) and a lower bound of its distance from
    every bone there (``particle_free``, -1 if a bone pushed it), the same test for all its bones."""
    i = element(active, full, wp.tid())
    if i < 0:
        return
    w = particle_world[i]
    if world_status[w] != 0 or particle_bone[i] >= 0 or particle_collide[i] == 0:
        return
    x = particle_q_out[i]
    margin = world_margin[row(w, world_margin.shape[0])]
    band = world_band[row(w, world_band.shape[0])]
    if skip != 0 and bones_moved[0] == 0:
        free_all = particle_free_out[i]
        if free_all > margin:
            if 2.0 * wp.length(x - particle_ref_out[i]) < free_all - margin:
                return
    c0 = world_contact_start[w]
    touched = int(0)
    bound = float(1.0e30)  # least lower bound of the distance from any bone, here (if nothing pushes it)
    pushers = int(0)  # bones that moved the particle in round 0
    target = margin
    own = particle_attach_bone[i]
    for rnd in range(CONTACT_ROUNDS):
        if rnd > 0:
            if pushers < 2:
                break
            target = target * 0.5
        moved = int(0)
        for c in range(c0, world_contact_start[w + 1]):
            b = contact_bone[c]
            if b == own:
                continue
            j = c - c0
            xq = wp.transform_point(bone_X_inv[b], x)  # where the bone sees the particle
            if skip != 0:
                free = particle_contact_free_out[i, j]
                if free > margin:
                    gone = 2.0 * wp.length(xq - particle_contact_ref_out[i, j])
                    if gone < free - margin:
                        bound = wp.min(bound, free - gone)
                        continue  # cannot be within the margin of this bone
            dmin = margin + band  # what this query finds of the bone (no closer than margin + band if nothing)
            X = bone_X[b]
            mid = bone_mesh[b]
            # a few projections per bone: in a concave fold, moving off one face can bring the particle
            # within the margin of the next; one projection alone left it bouncing between the two
            vid = bone_volume[b]
            pushed = int(0)
            for it in range(CONTACT_PASSES):
                xl = wp.transform_point(bone_X_inv[b], x)
                n = wp.vec3(0.0, 0.0, 0.0)  # outward normal and new place, in the bone frame
                xl_new = wp.vec3(0.0, 0.0, 0.0)
                if vid != wp.uint64(0):
                    g = wp.vec3(0.0, 0.0, 0.0)
                    dv = wp.volume_sample_grad_f(vid, wp.volume_world_to_index(vid, xl), wp.Volume.LINEAR, g)
                    gl = wp.length(g)
                    if it == 0:
                        dmin = wp.min(dmin, dv)
                    if dv >= target * 0.999 or gl < 1.0e-9:
                        break
                    n = g / gl
                    xl_new = xl + n * (target - dv)
                else:
                    sign = float(1.0)
                    face = int(0)
                    u = float(0.0)
                    v = float(0.0)
                    found = bool(False)
                    if bone_watertight[b] != 0:
                        qr = wp.mesh_query_point_sign_normal(mid, xl, margin + band)
                        found = qr.result
                        sign = qr.sign
                        face = qr.face
                        u = qr.u
                        v = qr.v
                    else:
                        qw = wp.mesh_query_point_sign_winding_number(mid, xl, margin + band, 2.0, 0.5)
                        found = qw.result
                        sign = qw.sign
                        face = qw.face
                        u = qw.u
                        v = qw.v
                    if not found:
                        break
                    cp = wp.mesh_eval_position(mid, face, u, v)
                    delta = xl - cp
                    dist = wp.length(delta)
                    sd = sign * dist
                    if it == 0:
                        dmin = wp.min(dmin, sd)
                    if sd >= target * 0.999:
                        break
                    if dist > 1.0e-9:
                        n = delta * (sign / dist)
                    else:
                        n = wp.mesh_eval_face_normal(mid, face)
                    xl_new = cp + n * target
                x = wp.transform_point(X, xl_new)
                particle_qd_out[i] = without_inward(particle_qd_out[i], wp.transform_vector(X, n))
                if it == 0 and rnd == 0:
                    wp.atomic_add(world_contact_count_out, w, 1)
                particle_touched_out[i] = 1
                touched = 1
                pushed = 1
            if pushed != 0:
                moved = 1
                if rnd == 0:
                    pushers += 1
            if skip != 0:
                # where this bone was queried and how free of it the particle was there (one it pushed
                # sits at the margin: queried again)
                particle_contact_ref_out[i, j] = xq
                if pushed != 0:
                    dmin = -1.0
                particle_contact_free_out[i, j] = dmin
                bound = wp.min(bound, dmin)
        if moved == 0:
            break
    particle_q_out[i] = x
    if skip != 0:
        particle_ref_out[i] = x
        if touched != 0:
            bound = -1.0
        particle_free_out[i] = bound


@wp.kernel
def eval_bones_moved(
    # Control:
    bone_X: wp.array(dtype=wp.transform),
    # Out (read and written):
    bone_X_last_out: wp.array(dtype=wp.transform),
    bones_moved_out: wp.array(dtype=wp.int32),
):
    """One thread per bone: flag (``bones_moved_out[0]`` = 1; zero it first) a bone whose pose differs
    from the one of the last contact step, and remember this one."""
    b = wp.tid()
    X = bone_X[b]
    L = bone_X_last_out[b]
    p = wp.transform_get_translation(X) - wp.transform_get_translation(L)
    q = wp.transform_get_rotation(X) - wp.transform_get_rotation(L)
    if wp.length(p) != 0.0 or wp.length(q) != 0.0:
        wp.atomic_max(bones_moved_out, 0, 1)
    bone_X_last_out[b] = X


def launch_solve_bone_contacts(model, state, world_status, bone_X, bone_X_inv, bone_X_last, bones_moved,
                               world_contact_count_out, particle_touched_out, particle_contact_ref_out,
                               particle_contact_free_out, skip: bool = True, active=None):
    """Resolve bone contacts of ``state`` in place (bone poses ``bone_X``), counting them per world and
    marking the particles moved (``particle_touched_out``, cleared by the settle test); a particle's
    queries of a bone it cannot have reached since it last queried it are skipped (``skip``; exact;
    ``particle_contact_ref_out`` / ``particle_contact_free_out``: the memory of :func:`contact_memory`,
    each a pair (per particle, per particle and contact bone))."""
    m = model
    bones_moved.zero_()
    launch(eval_bones_moved, m.bone_count, m.device, bone_X=bone_X, bone_X_last_out=bone_X_last,
           bones_moved_out=bones_moved)
    act = active or full_set(m)
    (ref1, ref2), (free1, free2) = particle_contact_ref_out, particle_contact_free_out
    launch(solve_bone_contacts, act.count["particle"], m.device, active=act.index["particle"],
           full=act.full["particle"],
           particle_world=m.particle_world, particle_bone=m.particle_bone, particle_collide=m.particle_collide,
           particle_attach_bone=m.particle_attach_bone,
           world_contact_start=m.world_contact_start, contact_bone=m.contact_bone, bone_mesh=m.bone_mesh,
           bone_watertight=m.bone_watertight, bone_volume=m.bone_volume, world_margin=m.world_margin,
           world_band=m.world_band, world_status=world_status, bone_X=bone_X, bone_X_inv=bone_X_inv,
           bones_moved=bones_moved, skip=int(bool(skip)), particle_q_out=state.particle_q,
           particle_qd_out=state.particle_qd, world_contact_count_out=world_contact_count_out,
           particle_touched_out=particle_touched_out, particle_ref_out=ref1, particle_free_out=free1,
           particle_contact_ref_out=ref2, particle_contact_free_out=free2)


def contact_memory(model) -> tuple:
    """The contact step's memory (:func:`solve_bone_contacts`): ``(ref, ref_bone), (free, free_bone)``:
    where each particle was at its last contact step (vec3, world frame) and a lower bound of its
    distance from every bone there (-1: query again), both (particle_count,); and where it last
    queried each bone of its world's contact list (vec3, in the bone's frame) and how free of it it
    was there, both (particle_count, the most contact bones of any world)."""
    cs = model.world_contact_start.numpy()
    slots = max(1, int(np.diff(cs).max())) if len(cs) > 1 else 1
    N, dev = model.particle_count, model.device
    ref = (wp.zeros(N, dtype=wp.vec3, device=dev), wp.zeros((N, slots), dtype=wp.vec3, device=dev))
    free = (wp.full(N, -1.0, dtype=float, device=dev), wp.full((N, slots), -1.0, dtype=float, device=dev))
    return ref, free


@wp.kernel
def eval_divergence(
    # Model:
    particle_world: wp.array(dtype=wp.int32),
    world_max_speed: wp.array(dtype=float),
    # State in:
    particle_q: wp.array(dtype=wp.vec3),
    particle_qd: wp.array(dtype=wp.vec3),
    # Control:
    substep: wp.array(dtype=wp.int32),
    # Out (read and written):
    world_status_out: wp.array(dtype=wp.int32),
    world_status_step_out: wp.array(dtype=wp.int32),
    world_peak_speed_out: wp.array(dtype=float),
):
    """Flag a world diverged (1: NaN/inf, 2: a particle faster than ``world_max_speed`` [m/s]) at
    substep ``substep[1]`` (counted on the device); otherwise raise its measured peak speed
    ``world_peak_speed_out`` [m/s]."""
    i = wp.tid()
    w = particle_world[i]
    if world_status_out[w] != 0:
        return
    x = particle_q[i]
    v = particle_qd[i]
    sp = wp.length(v)
    bad = int(0)
    if not (wp.isfinite(x) and wp.isfinite(v)):
        bad = 1
    elif sp > world_max_speed[row(w, world_max_speed.shape[0])]:
        bad = 2
    if bad != 0:
        old = wp.atomic_max(world_status_out, w, bad)
        if old == 0:
            world_status_step_out[w] = substep[1]
    else:
        wp.atomic_max(world_peak_speed_out, w, sp)


def launch_eval_divergence(model, state, substep, world_status_out, world_status_step_out, world_peak_speed_out):
    """Flag diverged worlds of ``state`` (at the substep counted in ``substep[1]``) and raise the peak speeds."""
    m = model
    launch(eval_divergence, m.particle_count, m.device,
           particle_world=m.particle_world, world_max_speed=m.world_max_speed, particle_q=state.particle_q,
           particle_qd=state.particle_qd, substep=substep, world_status_out=world_status_out,
           world_status_step_out=world_status_step_out, world_peak_speed_out=world_peak_speed_out)


@wp.kernel
def apply_global_damping(
    active: wp.array(dtype=wp.int32),
    full: int,
    # Model:
    particle_world: wp.array(dtype=wp.int32),
    # State in:
    world_status: wp.array(dtype=wp.int32),
    # Control:
    world_damping_factor: wp.array(dtype=float),
    # Out (read and written):
    particle_qd_out: wp.array(dtype=wp.vec3),
):
    """v <- v * factor_w (viscous settling of the quasi-static sweep; factor = exp(-rate dt), one
    value per row of ``world_global_damping`` and this dt)."""
    i = element(active, full, wp.tid())
    if i < 0:
        return
    w = particle_world[i]
    if world_status[w] == 0:
        particle_qd_out[i] = particle_qd_out[i] * world_damping_factor[row(w, world_damping_factor.shape[0])]


def launch_apply_global_damping(model, state, world_status, world_damping_factor, active=None):
    """Scale every live particle's velocity by its world's damping factor (in place)."""
    m = model
    act = active or full_set(m)
    launch(apply_global_damping, act.count["particle"], m.device, active=act.index["particle"],
           full=act.full["particle"],
           particle_world=m.particle_world,
           world_status=world_status, world_damping_factor=world_damping_factor, particle_qd_out=state.particle_qd)


# ----------------------------------------------------------------------------- XPBD


@wp.kernel
def integrate_predict(
    # Model:
    particle_inv_mass: wp.array(dtype=float),
    particle_world: wp.array(dtype=wp.int32),
    particle_bone: wp.array(dtype=wp.int32),
    particle_local: wp.array(dtype=wp.vec3),
    world_gravity: wp.array(dtype=wp.vec3),
    # State in:
    particle_q: wp.array(dtype=wp.vec3),
    particle_qd: wp.array(dtype=wp.vec3),
    particle_f: wp.array(dtype=wp.vec3),
    world_status: wp.array(dtype=wp.int32),
    # Control:
    bone_X: wp.array(dtype=wp.transform),
    dt: float,
    # Out:
    particle_q_out: wp.array(dtype=wp.vec3),
):
    """XPBD prediction x* = x + dt v + dt^2 (f/m + g); attached particles go to their bone target."""
    i = wp.tid()
    w = particle_world[i]
    if world_status[w] != 0:
        particle_q_out[i] = particle_q[i]
        return
    b = particle_bone[i]
    if b >= 0:
        particle_q_out[i] = wp.transform_point(bone_X[b], particle_local[i])
        return
    a = particle_f[i] * particle_inv_mass[i] + world_gravity[row(w, world_gravity.shape[0])]
    particle_q_out[i] = particle_q[i] + dt * particle_qd[i] + (dt * dt) * a


def launch_integrate_predict(model, state_in, world_status, bone_X, dt, particle_q_out):
    """The XPBD prediction of ``state_in`` into ``particle_q_out``."""
    m = model
    launch(integrate_predict, m.particle_count, m.device,
           particle_inv_mass=m.particle_inv_mass, particle_world=m.particle_world, particle_bone=m.particle_bone,
           particle_local=m.particle_local, world_gravity=m.world_gravity, particle_q=state_in.particle_q,
           particle_qd=state_in.particle_qd, particle_f=state_in.particle_f, world_status=world_status,
           bone_X=bone_X, dt=float(dt), particle_q_out=particle_q_out)


@wp.kernel
def solve_springs_xpbd(
    # Model:
    spring_indices: wp.array(dtype=wp.vec2i),
    spring_params: wp.array(dtype=wp.vec3),
    spring_world: wp.array(dtype=wp.int32),
    particle_inv_mass: wp.array(dtype=float),
    particle_constraint_count: wp.array(dtype=float),
    # State in:
    particle_q: wp.array(dtype=wp.vec3),
    world_status: wp.array(dtype=wp.int32),
    # Control:
    dt: float,
    # Solver:
    relaxation: float,
    # Out (read and written):
    spring_lambda_out: wp.array(dtype=float),
    particle_dq_out: wp.array(dtype=wp.vec3),
):
    """XPBD distance constraint C = |x_j - x_i| - l0 with compliance 1/k (Macklin et al. 2016),
    Jacobi: each constraint's update is scaled by relaxation / (most constraints on either end) and
    the same scaled update enters lambda, so the fixed point is the true equilibrium; corrections
    are accumulated in ``particle_dq_out`` and added by :func:`apply_corrections`."""
    s = wp.tid()
    w = spring_world[s]
    if world_status[w] != 0:
        return
    ij = spring_indices[s]
    i = ij[0]
    j = ij[1]
    wi = particle_inv_mass[i]
    wj = particle_inv_mass[j]
    if wi + wj == 0.0:
        return
    d = particle_q[j] - particle_q[i]
    l = wp.length(d)
    if l < 1.0e-12:
        return
    n = d / l
    par = spring_params[s]  # l0, k, c
    k = par[1]
    at = 1.0 / (k * dt * dt)
    C = l - par[0]
    sc = relaxation / wp.max(wp.max(particle_constraint_count[i], particle_constraint_count[j]), 1.0)
    dl = sc * (-C - at * spring_lambda_out[s]) / (wi + wj + at)
    spring_lambda_out[s] = spring_lambda_out[s] + dl
    wp.atomic_sub(particle_dq_out, i, n * (wi * dl))
    wp.atomic_add(particle_dq_out, j, n * (wj * dl))


def launch_solve_springs_xpbd(model, particle_q, world_status, dt, relaxation, spring_lambda_out, particle_dq_out):
    """One Jacobi pass over every spring constraint (corrections into ``particle_dq_out``)."""
    m = model
    launch(solve_springs_xpbd, m.spring_count, m.device,
           spring_indices=m.spring_indices, spring_params=m.spring_params, spring_world=m.spring_world,
           particle_inv_mass=m.particle_inv_mass,
           particle_constraint_count=m.particle_constraint_count, particle_q=particle_q, world_status=world_status,
           dt=float(dt), relaxation=float(relaxation), spring_lambda_out=spring_lambda_out,
           particle_dq_out=particle_dq_out)


@wp.kernel
def solve_anchors_xpbd(
    # Model:
    anchor_particle: wp.array(dtype=wp.int32),
    anchor_bone: wp.array(dtype=wp.int32),
    anchor_local: wp.array(dtype=wp.vec3),
    anchor_stiffness: wp.array(dtype=float),
    particle_inv_mass: wp.array(dtype=float),
    particle_constraint_count: wp.array(dtype=float),
    particle_world: wp.array(dtype=wp.int32),
    # State in:
    particle_q: wp.array(dtype=wp.vec3),
    world_status: wp.array(dtype=wp.int32),
    # Control:
    bone_X: wp.array(dtype=wp.transform),
    dt: float,
    # Solver:
    relaxation: float,
    # Out (read and written):
    anchor_lambda_out: wp.array(dtype=float),
    particle_dq_out: wp.array(dtype=wp.vec3),
):
    """XPBD zero-length constraint from a particle to its bone-fixed target, compliance 1/k."""
    a = wp.tid()
    i = anchor_particle[a]
    if world_status[particle_world[i]] != 0:
        return
    wi = particle_inv_mass[i]
    if wi == 0.0:
        return
    b = anchor_bone[a]
    target = wp.transform_point(bone_X[b], anchor_local[a])
    d = target - particle_q[i]
    l = wp.length(d)
    if l < 1.0e-12:
        return
    at = 1.0 / (anchor_stiffness[a] * dt * dt)
    sc = relaxation / wp.max(particle_constraint_count[i], 1.0)
    dl = sc * (l - at * anchor_lambda_out[a]) / (wi + at)
    anchor_lambda_out[a] = anchor_lambda_out[a] + dl
    wp.atomic_add(particle_dq_out, i, d * (wi * dl / l))


def launch_solve_anchors_xpbd(model, particle_q, world_status, bone_X, dt, relaxation, anchor_lambda_out,
                              particle_dq_out):
    """One Jacobi pass over every anchor constraint (corrections into ``particle_dq_out``)."""
    m = model
    if m.anchor_particle.shape[0] == 0:
        return
    launch(solve_anchors_xpbd, m.anchor_particle.shape[0], m.device,
           anchor_particle=m.anchor_particle, anchor_bone=m.anchor_bone, anchor_local=m.anchor_local,
           anchor_stiffness=m.anchor_stiffness, particle_inv_mass=m.particle_inv_mass,
           particle_constraint_count=m.particle_constraint_count, particle_world=m.particle_world,
           particle_q=particle_q, world_status=world_status, bone_X=bone_X, dt=float(dt),
           relaxation=float(relaxation), anchor_lambda_out=anchor_lambda_out, particle_dq_out=particle_dq_out)


@wp.kernel
def solve_volume_xpbd(
    # Model:
    tri_indices: wp.array(dtype=wp.vec3i),
    tri_world: wp.array(dtype=wp.int32),
    world_rest_volume: wp.array(dtype=float),
    particle_inv_mass: wp.array(dtype=float),
    # State in:
    particle_q: wp.array(dtype=wp.vec3),
    world_volume: wp.array(dtype=float),
    world_volume_denominator: wp.array(dtype=float),
    world_status: wp.array(dtype=wp.int32),
    # Out (read and written):
    particle_dq_out: wp.array(dtype=wp.vec3),
):
    """Volume constraint C = V - V0 (hard, one per world): each triangle adds its part of
    -w grad C * C / sum(w |grad C|^2) (``world_volume_denominator`` holds that denominator)."""
    t = wp.tid()
    w = tri_world[t]
    if world_status[w] != 0:
        return
    den = world_volume_denominator[w]
    if den <= 0.0:
        return
    s = -(world_volume[w] - world_rest_volume[row(w, world_rest_volume.shape[0])]) / den
    tri = tri_indices[t]
    i0 = tri[0]
    i1 = tri[1]
    i2 = tri[2]
    g0, g1, g2 = tri_volume_gradient(particle_q[i0], particle_q[i1], particle_q[i2])
    wp.atomic_add(particle_dq_out, i0, g0 * (s * particle_inv_mass[i0] / 6.0))
    wp.atomic_add(particle_dq_out, i1, g1 * (s * particle_inv_mass[i1] / 6.0))
    wp.atomic_add(particle_dq_out, i2, g2 * (s * particle_inv_mass[i2] / 6.0))


def launch_solve_volume_xpbd(model, particle_q, world_volume, world_volume_denominator, world_status,
                             particle_dq_out):
    """The volume constraint's corrections into ``particle_dq_out``."""
    m = model
    launch(solve_volume_xpbd, m.tri_indices.shape[0], m.device,
           tri_indices=m.tri_indices, tri_world=m.tri_world, world_rest_volume=m.world_rest_volume,
           particle_inv_mass=m.particle_inv_mass, particle_q=particle_q, world_volume=world_volume,
           world_volume_denominator=world_volume_denominator, world_status=world_status,
           particle_dq_out=particle_dq_out)


@wp.kernel
def eval_volume_gradient(
    # Model:
    tri_indices: wp.array(dtype=wp.vec3i),
    # State in:
    particle_q: wp.array(dtype=wp.vec3),
    # Out:
    particle_grad_out: wp.array(dtype=wp.vec3),
):
    """Accumulate dV/dx per particle (sum of (x_j x x_k) / 6 over its triangles) [m^2]."""
    t = wp.tid()
    tri = tri_indices[t]
    i0 = tri[0]
    i1 = tri[1]
    i2 = tri[2]
    g0, g1, g2 = tri_volume_gradient(particle_q[i0], particle_q[i1], particle_q[i2])
    wp.atomic_add(particle_grad_out, i0, g0 / 6.0)
    wp.atomic_add(particle_grad_out, i1, g1 / 6.0)
    wp.atomic_add(particle_grad_out, i2, g2 / 6.0)


def launch_eval_volume_gradient(model, particle_q, particle_grad_out):
    """dV/dx of every particle into ``particle_grad_out`` (zeroed here)."""
    m = model
    particle_grad_out.zero_()
    launch(eval_volume_gradient, m.tri_indices.shape[0], m.device, tri_indices=m.tri_indices,
           particle_q=particle_q, particle_grad_out=particle_grad_out)


@wp.kernel
def eval_volume_denominator(
    # Model:
    particle_world: wp.array(dtype=wp.int32),
    particle_inv_mass: wp.array(dtype=float),
    # State in:
    particle_grad: wp.array(dtype=wp.vec3),
    # Out:
    world_volume_denominator_out: wp.array(dtype=float),
):
    """sum over particles of w |dV/dx|^2 per world [m^4/kg]."""
    i = wp.tid()
    g = particle_grad[i]
    wp.atomic_add(world_volume_denominator_out, particle_world[i], particle_inv_mass[i] * wp.dot(g, g))


def launch_eval_volume_denominator(model, particle_grad, world_volume_denominator_out):
    """Per-world sum of w |dV/dx|^2 into ``world_volume_denominator_out`` (zeroed here)."""
    m = model
    world_volume_denominator_out.zero_()
    launch(eval_volume_denominator, m.particle_count, m.device, particle_world=m.particle_world,
           particle_inv_mass=m.particle_inv_mass, particle_grad=particle_grad,
           world_volume_denominator_out=world_volume_denominator_out)


@wp.kernel
def apply_corrections(
    # Model:
    particle_inv_mass: wp.array(dtype=float),
    # Out (read and written):
    particle_q_out: wp.array(dtype=wp.vec3),
    particle_dq_out: wp.array(dtype=wp.vec3),
):
    """x += dx (the accumulated, already relaxed Jacobi corrections), then clear dx."""
    i = wp.tid()
    if particle_inv_mass[i] > 0.0:
        particle_q_out[i] = particle_q_out[i] + particle_dq_out[i]
    particle_dq_out[i] = wp.vec3(0.0, 0.0, 0.0)


def launch_apply_corrections(model, particle_q_out, particle_dq_out):
    """Add the accumulated corrections to ``particle_q_out`` and clear them."""
    m = model
    launch(apply_corrections, m.particle_count, m.device, particle_inv_mass=m.particle_inv_mass,
           particle_q_out=particle_q_out, particle_dq_out=particle_dq_out)


@wp.kernel
def update_velocity_xpbd(
    # Model:
    particle_world: wp.array(dtype=wp.int32),
    particle_inv_mass: wp.array(dtype=float),
    world_node_damping: wp.array(dtype=float),
    # State in:
    particle_q_prev: wp.array(dtype=wp.vec3),
    particle_q: wp.array(dtype=wp.vec3),
    world_status: wp.array(dtype=wp.int32),
    # Control:
    dt: float,
    # Out:
    particle_qd_out: wp.array(dtype=wp.vec3),
):
    """v = (x - x_prev) / dt, with node damping c_d applied as v / (1 + dt c_d / m) (implicit)."""
    i = wp.tid()
    w = particle_world[i]
    if world_status[w] != 0:
        return
    v = (particle_q[i] - particle_q_prev[i]) / dt
    c = world_node_damping[row(w, world_node_damping.shape[0])]
    particle_qd_out[i] = v / (1.0 + dt * c * particle_inv_mass[i])


def launch_update_velocity_xpbd(model, particle_q_prev, state_out, world_status, dt):
    """Velocities of ``state_out`` from its positions and ``particle_q_prev``."""
    m = model
    launch(update_velocity_xpbd, m.particle_count, m.device,
           particle_world=m.particle_world, particle_inv_mass=m.particle_inv_mass,
           world_node_damping=m.world_node_damping, particle_q_prev=particle_q_prev,
           particle_q=state_out.particle_q, world_status=world_status, dt=float(dt),
           particle_qd_out=state_out.particle_qd)


# ----------------------------------------------------------------------------- settling


@wp.kernel
def eval_fibre_lengths(
    # Model:
    fibre_segment_indices: wp.array(dtype=wp.int32, ndim=2),
    fibre_segment_fibre: wp.array(dtype=wp.int32),
    # State in:
    particle_q: wp.array(dtype=wp.vec3),
    # Out:
    fibre_length_out: wp.array(dtype=float),
):
    """L_f = sum of |x_(k+1) - x_k| over the fibre's segments [m] (accumulated: zero first)."""
    s = wp.tid()
    i = fibre_segment_indices[s, 0]
    j = fibre_segment_indices[s, 1]
    wp.atomic_add(fibre_length_out, fibre_segment_fibre[s], wp.length(particle_q[j] - particle_q[i]))


def launch_eval_fibre_lengths(model, particle_q, fibre_length_out):
    """Every fibre's polyline length into ``fibre_length_out`` (zeroed here)."""
    m = model
    fibre_length_out.zero_()
    if m.fibre_segment_indices.shape[0]:
        launch(eval_fibre_lengths, m.fibre_segment_indices.shape[0], m.device,
               fibre_segment_indices=m.fibre_segment_indices, fibre_segment_fibre=m.fibre_segment_fibre,
               particle_q=particle_q, fibre_length_out=fibre_length_out)


@wp.kernel
def eval_fibre_residual(
    # Model:
    fibre_world: wp.array(dtype=wp.int32),
    # State in:
    fibre_length: wp.array(dtype=float),
    rms: int,
    # Out (read and written):
    fibre_length_ref_out: wp.array(dtype=float),
    world_residual_out: wp.array(dtype=float),
):
    """r_w = max over the world's fibres of |L_f - L_f(window start)| [m] (``rms``: the sum of their
    squares, made the root mean square by eval_fibre_residual_rate); the reference becomes L_f."""
    f = wp.tid()
    L = fibre_length[f]
    d = wp.abs(L - fibre_length_ref_out[f])
    if rms != 0:
        wp.atomic_add(world_residual_out, fibre_world[f], d * d)
    else:
        wp.atomic_max(world_residual_out, fibre_world[f], d)
    fibre_length_ref_out[f] = L


@wp.kernel
def eval_surface_residual(
    # Model:
    particle_world: wp.array(dtype=wp.int32),
    particle_kind: wp.array(dtype=wp.int32),
    # State in:
    particle_q: wp.array(dtype=wp.vec3),
    world_dt_scale: wp.array(dtype=float),
    # Control:
    window_time: float,
    # Out (read and written):
    particle_q_ref_out: wp.array(dtype=wp.vec3),
    particle_touched_out: wp.array(dtype=wp.int32),
    world_residual_surface_out: wp.array(dtype=float),
    world_window_speed_out: wp.array(dtype=float),
):
    """Mean speeds over the window |x - x(window start)| / window_time [m/s]: the largest of the
    world's surface vertices (``world_residual_surface_out``) and of its particles that no bone
    contact moved in the window (``world_window_speed_out``: a particle pressed against a bone
    jitters between two contact resolutions, and is held by the bone, not by settling); the
    reference becomes x and the contact marks are cleared."""
    i = wp.tid()
    x = particle_q[i]
    w = particle_world[i]
    sp = wp.length(x - particle_q_ref_out[i]) / (window_time * world_dt_scale[row(w, world_dt_scale.shape[0])])
    if particle_kind[i] == 0:
        wp.atomic_max(world_residual_surface_out, w, sp)
    if particle_touched_out[i] == 0:
        wp.atomic_max(world_window_speed_out, w, sp)
    particle_q_ref_out[i] = x
    particle_touched_out[i] = 0


@wp.kernel
def eval_fibre_residual_rate(
    # Model:
    world_dt_scale: wp.array(dtype=float),
    world_fibre_count: wp.array(dtype=float),
    rms: int,
    # Control:
    window_time: float,
    # Out (read and written):
    world_residual_out: wp.array(dtype=float),
):
    """Turn the window's largest fibre length change [m] (``rms``: its root mean square over the
    world's fibres) into a rate [m/s] (the window lasts window_time x the world's dt_scale)."""
    w = wp.tid()
    r = world_residual_out[w]
    if rms != 0:
        n = world_fibre_count[w]
        if n > 0.0:
            r = wp.sqrt(r / n)
    world_residual_out[w] = r / (window_time * world_dt_scale[row(w, world_dt_scale.shape[0])])


@wp.kernel
def fold_touched(
    # State in:
    particle_touched: wp.array(dtype=wp.int32),
    # Out (read and written):
    particle_touched_since_out: wp.array(dtype=wp.int32),
):
    """A sliding settle window's contact marks: a particle a bone contact moved since the last test
    is marked in every set of the ring (each set's marks then cover its whole window)."""
    i = wp.tid()
    if particle_touched[i] != 0:
        particle_touched_since_out[i] = 1


def launch_fold_touched(model, particle_touched, particle_touched_since):
    launch(fold_touched, model.particle_count, model.device, particle_touched=particle_touched,
           particle_touched_since_out=particle_touched_since)


@wp.kernel
def copy_window_alpha(
    # Control:
    bone_alpha: wp.array(dtype=float),
    # Out:
    window_alpha_out: wp.array(dtype=float),
):
    """One thread: the alpha at which the next window begins."""
    window_alpha_out[0] = bone_alpha[0]


@wp.kernel
def eval_settled(
    # State in:
    window_residual: wp.array(dtype=float),
    window_residual_surface: wp.array(dtype=float),
    window_speed: wp.array(dtype=float),
    window_alpha: wp.array(dtype=float),
    substep: wp.array(dtype=wp.int32),
    # Solver:
    tol_length: float,
    tol_speed: float,
    freeze: int,
    # Out (read and written):
    world_status_out: wp.array(dtype=wp.int32),
    world_residual_out: wp.array(dtype=float),
    world_residual_surface_out: wp.array(dtype=float),
    world_window_speed_out: wp.array(dtype=float),
    world_frame_substeps_out: wp.array(dtype=wp.int32),
    world_settled_out: wp.array(dtype=wp.int32),
    unsettled_count_out: wp.array(dtype=wp.int32),
):
    """A live world is settled when its bones had arrived when the window began (alpha = 1 then, so
    no part of the bones' move is in the window) and over the window no fibre's length changed
    faster than ``tol_length`` [m/s] and no particle moved faster than ``tol_speed`` [m/s] on
    average. A world that steps records the window's residuals and the frame's substeps so far; one
    that settles is frozen (``freeze``: STATUS_SETTLED until the next frame, so it stops exactly
    where it would stop alone); a frozen world keeps what it recorded. Live unsettled worlds are
    counted (zero the count first)."""
    w = wp.tid()
    st = world_status_out[w]
    if st == STATUS_SETTLED:
        return
    ok = int(0)
    if window_alpha[0] >= 1.0 and window_residual[w] < tol_length and window_speed[w] < tol_speed:
        ok = 1
    world_settled_out[w] = ok
    world_residual_out[w] = window_residual[w]
    world_residual_surface_out[w] = window_residual_surface[w]
    world_window_speed_out[w] = window_speed[w]
    if st != STATUS_OK:
        return
    world_frame_substeps_out[w] = substep[0]
    if ok == 0:
        wp.atomic_add(unsettled_count_out, 0, 1)
    elif freeze != 0:
        world_status_out[w] = STATUS_SETTLED


def launch_eval_settle_window(model, particle_q, particle_touched, world_status, bone_alpha, window_alpha, window_time,
                              tol_length, tol_speed, freeze, substep, fibre_length, fibre_length_ref, particle_q_ref,
                              window_residuals, world_residual, world_residual_surface, world_window_speed,
                              world_frame_substeps, world_settled, unsettled_count, world_fibre_count, rms=False):
    """The settle test of one window of ``window_time`` [s]: the window's residuals measured into
    ``window_residuals`` (3 scratch arrays), compared with the tolerances [m/s] and recorded per
    stepping world; the references move on to ``particle_q``. The fibres' residual is the largest
    change rate of a fibre's length, or with ``rms`` the root mean square of the world's fibres' change
    rates (``world_fibre_count``: (world_count,) float, fibres per world)."""
    m = model
    win_res, win_surf, win_speed = window_residuals
    win_res.zero_()
    win_surf.zero_()
    win_speed.zero_()
    if m.fibre_count:
        launch_eval_fibre_lengths(m, particle_q, fibre_length)
        launch(eval_fibre_residual, m.fibre_count, m.device, fibre_world=m.fibre_world, fibre_length=fibre_length,
               rms=int(bool(rms)), fibre_length_ref_out=fibre_length_ref, world_residual_out=win_res)
        launch(eval_fibre_residual_rate, m.world_count, m.device, world_dt_scale=m.world_dt_scale,
               world_fibre_count=world_fibre_count, rms=int(bool(rms)),
               window_time=float(window_time),
               world_residual_out=win_res)
    launch(eval_surface_residual, m.particle_count, m.device, particle_world=m.particle_world,
           particle_kind=m.particle_kind, world_dt_scale=m.world_dt_scale, particle_q=particle_q,
           window_time=float(window_time),
           particle_q_ref_out=particle_q_ref, particle_touched_out=particle_touched,
           world_residual_surface_out=win_surf, world_window_speed_out=win_speed)
    unsettled_count.zero_()
    launch(eval_settled, m.world_count, m.device, window_residual=win_res, window_residual_surface=win_surf,
           window_speed=win_speed, window_alpha=window_alpha, substep=substep, tol_length=float(tol_length),
           tol_speed=float(tol_speed), freeze=int(bool(freeze)), world_status_out=world_status,
           world_residual_out=world_residual, world_residual_surface_out=world_residual_surface,
           world_window_speed_out=world_window_speed, world_frame_substeps_out=world_frame_substeps,
           world_settled_out=world_settled, unsettled_count_out=unsettled_count)
    launch(copy_window_alpha, 1, m.device, bone_alpha=bone_alpha, window_alpha_out=window_alpha)


# ----------------------------------------------------------------------------- clearance


@wp.kernel
def eval_clearance(
    # Model:
    particle_world: wp.array(dtype=wp.int32),
    particle_kind: wp.array(dtype=wp.int32),
    particle_attach_bone: wp.array(dtype=wp.int32),
    world_contact_start: wp.array(dtype=wp.int32),
    contact_bone: wp.array(dtype=wp.int32),
    bone_mesh: wp.array(dtype=wp.uint64),
    # State in:
    particle_q: wp.array(dtype=wp.vec3),
    # Control:
    bone_X_inv: wp.array(dtype=wp.transform),
    max_dist: float,
    # Out:
    world_clearance_out: wp.array(dtype=float, ndim=2),
):
    """c_(w, kind) = min over the world's particles of that kind (0 surface, 1 fibre node) and the
    bones it may touch of the signed distance to the bone [m] (negative inside; winding-number sign,
    robust to open meshes); at most ``max_dist`` (fill ``world_clearance_out`` with it first). A
    particle of an attachment (fixed to a bone, or anchored to it) is not measured against that
    bone (``particle_attach_bone``): it lies where the segmentation put the muscle's end."""
    i = wp.tid()
    k = particle_kind[i]
    if k > 1:
        return
    w = particle_world[i]
    x = particle_q[i]
    own = particle_attach_bone[i]
    for c in range(world_contact_start[w], world_contact_start[w + 1]):
        b = contact_bone[c]
        if b == own:
            continue
        xl = wp.transform_point(bone_X_inv[b], x)
        mid = bone_mesh[b]
        qw = wp.mesh_query_point_sign_winding_number(mid, xl, max_dist, 2.0, 0.5)
        if qw.result:
            cp = wp.mesh_eval_position(mid, qw.face, qw.u, qw.v)
            wp.atomic_min(world_clearance_out, w, k, qw.sign * wp.length(xl - cp))


def launch_eval_clearance(model, state, bone_X_inv, max_dist, world_clearance_out):
    """(world_count, 2) deepest signed distance of surface vertices and fibre nodes into any bone
    in reach, bones at ``bone_X_inv`` (inverse poses) [m]; a particle is not measured against the
    bone it is fixed or anchored to (``particle_attach_bone``)."""
    m = model
    world_clearance_out.fill_(float(max_dist))
    if m.bone_count:
        launch(eval_clearance, m.particle_count, m.device,
               particle_world=m.particle_world, particle_kind=m.particle_kind,
               particle_attach_bone=m.particle_attach_bone,
               world_contact_start=m.world_contact_start, contact_bone=m.contact_bone, bone_mesh=m.bone_mesh,
               particle_q=state.particle_q, bone_X_inv=bone_X_inv, max_dist=float(max_dist),
               world_clearance_out=world_clearance_out)


# ----------------------------------------------------------------------------- warm start


@wp.kernel
def apply_carry(
    active: wp.array(dtype=wp.int32),
    full: int,
    # Model:
    particle_world: wp.array(dtype=wp.int32),
    particle_bone: wp.array(dtype=wp.int32),
    # State in:
    world_status: wp.array(dtype=wp.int32),
    substep: wp.array(dtype=wp.int32),
    # Control:
    ramp: int,
    particle_carry: wp.array(dtype=wp.vec3),
    # Out (read and written):
    particle_q_out: wp.array(dtype=wp.vec3),
):
    """Carry every free particle of a stepping world along its predicted displacement of the frame
    (``particle_carry`` [m]) by the share of the bones' move made in the substep just taken
    (alpha(s - 1) - alpha(s - 2), s the frame's substep count after it): the whole displacement
    by the time the bones arrive, nothing after."""
    i = element(active, full, wp.tid())
    if i < 0:
        return
    w = particle_world[i]
    if world_status[w] != 0 or particle_bone[i] >= 0:
        return
    s = substep[0]
    da = ramp_alpha(s - 1, ramp) - ramp_alpha(s - 2, ramp)
    if da != 0.0:
        particle_q_out[i] = particle_q_out[i] + particle_carry[i] * da


def launch_apply_carry(model, state, world_status, substep, ramp, particle_carry, active=None):
    """Move ``state``'s free particles by their share of ``particle_carry`` for this substep (in place)."""
    m = model
    act = active or full_set(m)
    launch(apply_carry, act.count["particle"], m.device, active=act.index["particle"], full=act.full["particle"],
           particle_world=m.particle_world, particle_bone=m.particle_bone,
           world_status=world_status, substep=substep, ramp=int(ramp), particle_carry=particle_carry,
           particle_q_out=state.particle_q)
