"""Warp kernels of the batched mass-spring soft body (thesis eq. 7-11) and its constraints.

All kernels run over the flat arrays of every world ("muscle x variant") at once; the world of an
element comes from ``*_world`` arrays, and a world whose ``world_status`` is non-zero (diverged) is
skipped, so it stops while the others go on. Per-world parameters are read as
``param[world % param.shape[0]]``: one row serves all worlds, one row per world varies it.

Bone poses are ``wp.transform`` (position, quaternion); inside a frame change the bones move
smoothly from ``pose_prev`` to ``pose_next`` (linear position, slerp rotation) by ``alpha``; :func:`eval_bone_transforms` evaluates
that once per bone and step, and the other kernels read ``bone_X``.
"""

from __future__ import annotations

import warp as wp

wp.set_module_options({"enable_backward": False})

STATUS_OK = 0
STATUS_NAN = 1
STATUS_VELOCITY = 2


@wp.func
def interp_pose(prev: wp.transform, nxt: wp.transform, alpha: float):
    p = wp.lerp(wp.transform_get_translation(prev), wp.transform_get_translation(nxt), alpha)
    q = wp.quat_slerp(wp.transform_get_rotation(prev), wp.transform_get_rotation(nxt), alpha)
    return wp.transform(p, q)


@wp.kernel
def eval_bone_transforms(
    # Control:
    pose_prev: wp.array(dtype=wp.transform),
    pose_next: wp.array(dtype=wp.transform),
    alpha: float,
    # State out:
    bone_X: wp.array(dtype=wp.transform),
    bone_X_inv: wp.array(dtype=wp.transform),
):
    """Each bone's pose for this step, interp(prev, next, alpha), and its inverse (once per bone)."""
    b = wp.tid()
    X = interp_pose(pose_prev[b], pose_next[b], alpha)
    bone_X[b] = X
    bone_X_inv[b] = wp.transform_inverse(X)


@wp.kernel
def eval_spring_forces(
    # Model:
    spring_indices: wp.array(dtype=wp.int32, ndim=2),
    spring_rest: wp.array(dtype=float),
    spring_stiffness: wp.array(dtype=float),
    spring_damping: wp.array(dtype=float),
    # State in:
    q: wp.array(dtype=wp.vec3),
    qd: wp.array(dtype=wp.vec3),
    # State out:
    f: wp.array(dtype=wp.vec3),
):
    """F = k (|l| - l0) l/|l| + c (v_j - v_i) on i, the opposite on j (eq. 7 and 10) [N]; ``k`` [N/m]
    per spring (a diverged world's NaNs stay in its own particles, which are frozen)."""
    s = wp.tid()
    i = spring_indices[s, 0]
    j = spring_indices[s, 1]
    d = q[j] - q[i]
    l = wp.length(d)
    if l < 1.0e-12:
        return
    k = spring_stiffness[s]
    fs = d * (k * (l - spring_rest[s]) / l) + (qd[j] - qd[i]) * spring_damping[s]
    wp.atomic_add(f, i, fs)
    wp.atomic_sub(f, j, fs)


@wp.kernel
def eval_anchor_forces(
    # Model:
    anchor_particle: wp.array(dtype=wp.int32),
    anchor_bone: wp.array(dtype=wp.int32),
    anchor_local: wp.array(dtype=wp.vec3),
    anchor_stiffness: wp.array(dtype=float),
    particle_world: wp.array(dtype=wp.int32),
    world_status: wp.array(dtype=wp.int32),
    # Control:
    bone_X: wp.array(dtype=wp.transform),
    # State in:
    q: wp.array(dtype=wp.vec3),
    # State out:
    f: wp.array(dtype=wp.vec3),
):
    """Zero-length spring from a particle to its bone-fixed target: F = k (target - x) [N]."""
    a = wp.tid()
    i = anchor_particle[a]
    if world_status[particle_world[i]] != 0:
        return
    b = anchor_bone[a]
    X = bone_X[b]
    target = wp.transform_point(X, anchor_local[a])
    wp.atomic_add(f, i, (target - q[i]) * anchor_stiffness[a])


@wp.kernel
def eval_world_volume(
    # Model:
    tri_indices: wp.array(dtype=wp.int32, ndim=2),
    tri_world: wp.array(dtype=wp.int32),
    # State in:
    q: wp.array(dtype=wp.vec3),
    # State out:
    volume: wp.array(dtype=float),
):
    """V_w = sum over the world's surface triangles of x0 . (x1 x x2) / 6 [m^3]."""
    t = wp.tid()
    x0 = q[tri_indices[t, 0]]
    x1 = q[tri_indices[t, 1]]
    x2 = q[tri_indices[t, 2]]
    wp.atomic_add(volume, tri_world[t], wp.dot(x0, wp.cross(x1, x2)) / 6.0)


@wp.kernel
def eval_pressure_forces(
    # Model:
    tri_indices: wp.array(dtype=wp.int32, ndim=2),
    tri_world: wp.array(dtype=wp.int32),
    world_rest_volume: wp.array(dtype=float),
    world_volume_stiffness: wp.array(dtype=float),
    world_status: wp.array(dtype=wp.int32),
    # State in:
    q: wp.array(dtype=wp.vec3),
    volume: wp.array(dtype=float),
    # State out:
    f: wp.array(dtype=wp.vec3),
):
    """Pressure p = K (V0 - V) / V0 [Pa] pushing each triangle along its area normal, a third per
    vertex: f = p (x1 - x0) x (x2 - x0) / 6 [N] (the gradient of the volume energy)."""
    t = wp.tid()
    w = tri_world[t]
    if world_status[w] != 0:
        return
    v0 = world_rest_volume[w]
    p = world_volume_stiffness[w % world_volume_stiffness.shape[0]] * (v0 - volume[w]) / v0
    i0 = tri_indices[t, 0]
    i1 = tri_indices[t, 1]
    i2 = tri_indices[t, 2]
    n = wp.cross(q[i1] - q[i0], q[i2] - q[i0]) * (p / 6.0)
    wp.atomic_add(f, i0, n)
    wp.atomic_add(f, i1, n)
    wp.atomic_add(f, i2, n)


@wp.kernel
def integrate_semi_implicit(
    # Model:
    particle_inv_mass: wp.array(dtype=float),
    particle_world: wp.array(dtype=wp.int32),
    particle_bone: wp.array(dtype=wp.int32),
    particle_local: wp.array(dtype=wp.vec3),
    world_gravity: wp.array(dtype=wp.vec3),
    world_node_damping: wp.array(dtype=float),
    world_dt_scale: wp.array(dtype=float),
    world_status: wp.array(dtype=wp.int32),
    # Control:
    bone_X: wp.array(dtype=wp.transform),
    dt0: float,
    # State in:
    q: wp.array(dtype=wp.vec3),
    qd: wp.array(dtype=wp.vec3),
    f: wp.array(dtype=wp.vec3),
    # State out:
    q_out: wp.array(dtype=wp.vec3),
    qd_out: wp.array(dtype=wp.vec3),
):
    """Symplectic Euler: v' = v + dt (f/m + g - c_d v / m) (eq. 8, 9, 11), x' = x + dt v'; bone-attached
    particles follow their bone rigidly, their velocity the finite difference. dt = dt0 x world_dt_scale."""
    i = wp.tid()
    w = particle_world[i]
    if world_status[w] != 0:
        q_out[i] = q[i]
        qd_out[i] = qd[i]
        return
    dt = dt0 * world_dt_scale[w % world_dt_scale.shape[0]]
    b = particle_bone[i]
    if b >= 0:
        x = wp.transform_point(bone_X[b], particle_local[i])
        qd_out[i] = (x - q[i]) / dt
        q_out[i] = x
        return
    im = particle_inv_mass[i]
    c = world_node_damping[w % world_node_damping.shape[0]]
    v = qd[i] + dt * (f[i] * im + world_gravity[w % world_gravity.shape[0]] - qd[i] * (c * im))
    qd_out[i] = v
    q_out[i] = q[i] + dt * v


@wp.kernel
def solve_bone_contacts(
    # Model:
    particle_world: wp.array(dtype=wp.int32),
    particle_bone: wp.array(dtype=wp.int32),
    particle_collide: wp.array(dtype=wp.int32),
    world_contact_start: wp.array(dtype=wp.int32),
    contact_bone: wp.array(dtype=wp.int32),
    bone_mesh: wp.array(dtype=wp.uint64),
    bone_watertight: wp.array(dtype=wp.int32),
    world_margin: wp.array(dtype=float),
    world_band: wp.array(dtype=float),
    world_status: wp.array(dtype=wp.int32),
    # Control:
    bone_X: wp.array(dtype=wp.transform),
    bone_X_inv: wp.array(dtype=wp.transform),
    # State in/out:
    q: wp.array(dtype=wp.vec3),
    qd: wp.array(dtype=wp.vec3),
    contact_count: wp.array(dtype=wp.int32),
):
    """Push a free particle that is inside, or closer than ``margin`` to, a bone its world may touch
    onto the bone surface plus margin (signed distance from ``wp.Mesh`` queries in the bone frame:
    normal sign for watertight bones, winding number otherwise); the inward velocity is removed.
    Only surfaces within ``margin + band`` are searched: contacts are resolved often enough that no
    particle gets deeper than ``band`` between two resolutions."""
    i = wp.tid()
    w = particle_world[i]
    if world_status[w] != 0 or particle_bone[i] >= 0 or particle_collide[i] == 0:
        return
    x = q[i]
    margin = world_margin[w]
    band = world_band[w]
    for c in range(world_contact_start[w], world_contact_start[w + 1]):
        b = contact_bone[c]
        X = bone_X[b]
        xl = wp.transform_point(bone_X_inv[b], x)
        mid = bone_mesh[b]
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
        if found:
            cp = wp.mesh_eval_position(mid, face, u, v)
            delta = xl - cp
            dist = wp.length(delta)
            sd = sign * dist
            if sd < margin:
                n = wp.vec3(0.0, 0.0, 0.0)
                if dist > 1.0e-9:
                    n = delta * (sign / dist)
                else:
                    n = wp.mesh_eval_face_normal(mid, face)
                xl_new = cp + n * margin
                x = wp.transform_point(X, xl_new)
                nw = wp.transform_vector(X, n)
                vn = wp.dot(qd[i], nw)
                if vn < 0.0:
                    qd[i] = qd[i] - nw * vn
                wp.atomic_add(contact_count, w, 1)
    q[i] = x


@wp.kernel
def eval_divergence(
    # Model:
    particle_world: wp.array(dtype=wp.int32),
    world_max_speed_limit: wp.array(dtype=float),
    step: int,
    # State in:
    q: wp.array(dtype=wp.vec3),
    qd: wp.array(dtype=wp.vec3),
    # State out:
    world_status: wp.array(dtype=wp.int32),
    world_status_step: wp.array(dtype=wp.int32),
    world_max_speed: wp.array(dtype=float),
):
    """Flag a world diverged (1: NaN/inf, 2: speed over ``max_speed`` [m/s]) at ``step``."""
    i = wp.tid()
    w = particle_world[i]
    if world_status[w] != 0:
        return
    x = q[i]
    v = qd[i]
    sp = wp.length(v)
    bad = int(0)
    if not (wp.isfinite(x) and wp.isfinite(v)):
        bad = 1
    elif sp > world_max_speed_limit[w]:
        bad = 2
    if bad != 0:
        old = wp.atomic_max(world_status, w, bad)
        if old == 0:
            world_status_step[w] = step
    else:
        wp.atomic_max(world_max_speed, w, sp)


@wp.kernel
def apply_global_damping(
    # Model:
    particle_world: wp.array(dtype=wp.int32),
    world_damping_factor: wp.array(dtype=float),
    world_status: wp.array(dtype=wp.int32),
    # State in/out:
    qd: wp.array(dtype=wp.vec3),
):
    """v <- v * factor_w (viscous settling of the quasi-static sweep; factor = exp(-rate dt))."""
    i = wp.tid()
    w = particle_world[i]
    if world_status[w] == 0:
        qd[i] = qd[i] * world_damping_factor[w]


# ----------------------------------------------------------------------------- XPBD


@wp.kernel
def integrate_predict(
    # Model:
    particle_inv_mass: wp.array(dtype=float),
    particle_world: wp.array(dtype=wp.int32),
    particle_bone: wp.array(dtype=wp.int32),
    particle_local: wp.array(dtype=wp.vec3),
    world_gravity: wp.array(dtype=wp.vec3),
    world_status: wp.array(dtype=wp.int32),
    # Control:
    bone_X: wp.array(dtype=wp.transform),
    dt: float,
    # State in:
    q: wp.array(dtype=wp.vec3),
    qd: wp.array(dtype=wp.vec3),
    f: wp.array(dtype=wp.vec3),
    # State out:
    q_pred: wp.array(dtype=wp.vec3),
):
    """XPBD prediction x* = x + dt v + dt^2 (f/m + g); attached particles go to their bone target."""
    i = wp.tid()
    w = particle_world[i]
    if world_status[w] != 0:
        q_pred[i] = q[i]
        return
    b = particle_bone[i]
    if b >= 0:
        q_pred[i] = wp.transform_point(bone_X[b], particle_local[i])
        return
    a = f[i] * particle_inv_mass[i] + world_gravity[w % world_gravity.shape[0]]
    q_pred[i] = q[i] + dt * qd[i] + (dt * dt) * a


@wp.kernel
def solve_springs_xpbd(
    # Model:
    spring_indices: wp.array(dtype=wp.int32, ndim=2),
    spring_rest: wp.array(dtype=float),
    spring_stiffness: wp.array(dtype=float),
    spring_world: wp.array(dtype=wp.int32),
    particle_inv_mass: wp.array(dtype=float),
    particle_constraint_count: wp.array(dtype=float),
    relaxation: float,
    world_status: wp.array(dtype=wp.int32),
    dt: float,
    # State in:
    q: wp.array(dtype=wp.vec3),
    # State in/out:
    lam: wp.array(dtype=float),
    dq: wp.array(dtype=wp.vec3),
):
    """XPBD distance constraint C = |x_j - x_i| - l0 with compliance 1/k (Macklin et al. 2016),
    Jacobi: each constraint's update is scaled by relaxation / (most constraints on either end) and
    the same scaled update enters lambda, so the fixed point is the true equilibrium; corrections
    are accumulated in ``dq`` and added by :func:`apply_corrections`."""
    s = wp.tid()
    w = spring_world[s]
    if world_status[w] != 0:
        return
    i = spring_indices[s, 0]
    j = spring_indices[s, 1]
    wi = particle_inv_mass[i]
    wj = particle_inv_mass[j]
    if wi + wj == 0.0:
        return
    d = q[j] - q[i]
    l = wp.length(d)
    if l < 1.0e-12:
        return
    n = d / l
    k = spring_stiffness[s]
    at = 1.0 / (k * dt * dt)
    C = l - spring_rest[s]
    sc = relaxation / wp.max(wp.max(particle_constraint_count[i], particle_constraint_count[j]), 1.0)
    dl = sc * (-C - at * lam[s]) / (wi + wj + at)
    lam[s] = lam[s] + dl
    wp.atomic_sub(dq, i, n * (wi * dl))
    wp.atomic_add(dq, j, n * (wj * dl))


@wp.kernel
def solve_anchors_xpbd(
    # Model:
    anchor_particle: wp.array(dtype=wp.int32),
    anchor_bone: wp.array(dtype=wp.int32),
    anchor_local: wp.array(dtype=wp.vec3),
    anchor_stiffness: wp.array(dtype=float),
    particle_inv_mass: wp.array(dtype=float),
    particle_constraint_count: wp.array(dtype=float),
    relaxation: float,
    particle_world: wp.array(dtype=wp.int32),
    world_status: wp.array(dtype=wp.int32),
    dt: float,
    # Control:
    bone_X: wp.array(dtype=wp.transform),
    # State in:
    q: wp.array(dtype=wp.vec3),
    # State in/out:
    lam: wp.array(dtype=float),
    dq: wp.array(dtype=wp.vec3),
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
    d = target - q[i]
    l = wp.length(d)
    if l < 1.0e-12:
        return
    at = 1.0 / (anchor_stiffness[a] * dt * dt)
    sc = relaxation / wp.max(particle_constraint_count[i], 1.0)
    dl = sc * (l - at * lam[a]) / (wi + at)
    lam[a] = lam[a] + dl
    wp.atomic_add(dq, i, d * (wi * dl / l))


@wp.kernel
def solve_volume_xpbd(
    # Model:
    tri_indices: wp.array(dtype=wp.int32, ndim=2),
    tri_world: wp.array(dtype=wp.int32),
    world_rest_volume: wp.array(dtype=float),
    world_volume_gradient: wp.array(dtype=float),
    particle_inv_mass: wp.array(dtype=float),
    world_status: wp.array(dtype=wp.int32),
    # State in:
    q: wp.array(dtype=wp.vec3),
    volume: wp.array(dtype=float),
    # State in/out:
    dq: wp.array(dtype=wp.vec3),
):
    """Volume constraint C = V - V0 (hard, one per world): each triangle adds its part of
    -w grad C * C / sum(w |grad C|^2) (``world_volume_gradient`` holds that denominator)."""
    t = wp.tid()
    w = tri_world[t]
    if world_status[w] != 0:
        return
    den = world_volume_gradient[w]
    if den <= 0.0:
        return
    s = -(volume[w] - world_rest_volume[w]) / den
    i0 = tri_indices[t, 0]
    i1 = tri_indices[t, 1]
    i2 = tri_indices[t, 2]
    x0 = q[i0]
    x1 = q[i1]
    x2 = q[i2]
    wp.atomic_add(dq, i0, wp.cross(x1, x2) * (s * particle_inv_mass[i0] / 6.0))
    wp.atomic_add(dq, i1, wp.cross(x2, x0) * (s * particle_inv_mass[i1] / 6.0))
    wp.atomic_add(dq, i2, wp.cross(x0, x1) * (s * particle_inv_mass[i2] / 6.0))


@wp.kernel
def eval_volume_gradient(
    # Model:
    tri_indices: wp.array(dtype=wp.int32, ndim=2),
    # State in:
    q: wp.array(dtype=wp.vec3),
    # State out:
    grad: wp.array(dtype=wp.vec3),
):
    """Accumulate dV/dx per particle (sum of (x_j x x_k) / 6 over its triangles)."""
    t = wp.tid()
    i0 = tri_indices[t, 0]
    i1 = tri_indices[t, 1]
    i2 = tri_indices[t, 2]
    x0 = q[i0]
    x1 = q[i1]
    x2 = q[i2]
    wp.atomic_add(grad, i0, wp.cross(x1, x2) / 6.0)
    wp.atomic_add(grad, i1, wp.cross(x2, x0) / 6.0)
    wp.atomic_add(grad, i2, wp.cross(x0, x1) / 6.0)


@wp.kernel
def eval_volume_denominator(
    # Model:
    particle_world: wp.array(dtype=wp.int32),
    particle_inv_mass: wp.array(dtype=float),
    # State in:
    grad: wp.array(dtype=wp.vec3),
    # State out:
    den: wp.array(dtype=float),
):
    """sum over particles of w |dV/dx|^2 per world."""
    i = wp.tid()
    g = grad[i]
    wp.atomic_add(den, particle_world[i], particle_inv_mass[i] * wp.dot(g, g))


@wp.kernel
def apply_corrections(
    # Model:
    particle_inv_mass: wp.array(dtype=float),
    # State in/out:
    q: wp.array(dtype=wp.vec3),
    dq: wp.array(dtype=wp.vec3),
):
    """x += dx (the accumulated, already relaxed Jacobi corrections), then clear dx."""
    i = wp.tid()
    if particle_inv_mass[i] > 0.0:
        q[i] = q[i] + dq[i]
    dq[i] = wp.vec3(0.0, 0.0, 0.0)


@wp.kernel
def update_velocity_xpbd(
    # Model:
    particle_world: wp.array(dtype=wp.int32),
    particle_inv_mass: wp.array(dtype=float),
    world_node_damping: wp.array(dtype=float),
    world_status: wp.array(dtype=wp.int32),
    dt: float,
    # State in:
    q_prev: wp.array(dtype=wp.vec3),
    q: wp.array(dtype=wp.vec3),
    # State out:
    qd: wp.array(dtype=wp.vec3),
):
    """v = (x - x_prev) / dt, with node damping c_d applied as v / (1 + dt c_d / m) (implicit)."""
    i = wp.tid()
    w = particle_world[i]
    if world_status[w] != 0:
        return
    v = (q[i] - q_prev[i]) / dt
    c = world_node_damping[w % world_node_damping.shape[0]]
    qd[i] = v / (1.0 + dt * c * particle_inv_mass[i])
