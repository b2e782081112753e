"""The same job in PyBullet, MuJoCo and warpmuscle (``warpmuscle bench peers``), interleaved in one run.

The job (issue 14): the LHDL psoas surface (no fibres), its origin vertices fixed to the pelvis
and its insertion vertices to the femur (the scene's attachment areas, the same vertex ids in both
engines), the femur turned through the hip sweep frame by frame (after the approach from the rest
pose), each frame run to warpmuscle's settle rule; no collision in either engine (the bones carry
no collision shapes), gravity on, spring stiffness and damping matched spring for spring from
warpmuscle's model and printed.

- **warpmuscle**: :func:`warpmuscle.sim.sweep.run_sweep` on a one-world model of the surface with
  two mesh-less bones (the loop ``warpmuscle run`` uses), with the package's SweepSettings.
- **PyBullet** (``loadSoftBody(useMassSpring=1, useBendingSprings=1)`` in a deformable world,
  DIRECT mode): the attached vertices are anchored (``createSoftBodyAnchor``) to two bodies
  without collision shapes; the femur body is moved kinematically every step (pose and velocity)
  along the same ramp; after every settle window the same test is applied to the nodes (the
  mean speed of the fastest node over the window under ``settle_speed``, after the minimum
  physical time per frame, at most the same maximum physical time per frame as warpmuscle).
  PyBullet runs at the largest time step of :data:`DT_CANDIDATES` whose sweep does not explode
  (found by trying them from the largest down, not hard-coded) and at its default 1/240 s
  (reported as exploding where it does). Exploding: a non-finite node, a node faster than
  ``SimParams.max_speed``, or a node farther than :data:`EXPLODE_EXTENT` x the muscle's length
  from the origin area.

- **MuJoCo** (the second peer): every free vertex a body with three slide joints, the origin
  vertices fixed in the world and the insertion vertices in the femur (a mocap body moved along
  the same ramp), and every warpmuscle surface and bending spring an edge of a one-dimensional flex
  with its stiffness and damping (the same vertex pairs: spring for spring, which PyBullet's own
  spring construction is not), warpmuscle's global damping (``-rate m v`` on every particle) as
  MuJoCo's viscous fluid force on each vertex body (its inertia box sized so that the Stokes force
  is that), integrator ``implicitfast``; its largest stable dt found the same way. A frame that
  ends with the volume changed by more than :data:`COLLAPSE_VOLUME` counts as failed in either
  peer (a crushed body is not a stable one).
- **warpmuscle at its own largest stable dt** on the job, found the same way (the package's dt is
  set by the fibre networks, which this job has not), for the every-engine-at-its-best ratios.

Not matched, and printed: warpmuscle's volume pressure (in both peers) and its global damping (in
PyBullet) have no counterpart, and warpmuscle's one-ring anchor springs are the peers' hard anchors. Reported per engine: wall per sweep, per settled frame, settled frames, steps per frame,
largest volume change, centre-line length per frame (the polyline through the preprocessed
slices' centres, evaluated on each engine's surface); and the time per step at warpmuscle's dt
while the femur moves.
"""

from __future__ import annotations

import os
import tempfile
import time
from dataclasses import dataclass, field

import numpy as np

__all__ = ["Job", "lhdl_psoas_job", "tiny_job", "matched_parameters", "warp_sweep", "pybullet_sweep",
           "find_stable_dt", "run", "format_report", "DT_CANDIDATES", "EXPLODE_EXTENT", "COLLAPSE_VOLUME",
           "mujoco_sweep", "spring_pairs"]

#: PyBullet time steps tried, largest first (1/240 s is PyBullet's default)
DT_CANDIDATES = (1.0 / 240.0, 2e-3, 1e-3, 5e-4, 2.5e-4, 1e-4)
EXPLODE_EXTENT = 3.0  #: a node this many muscle lengths from the origin area means the body exploded
COLLAPSE_VOLUME = 0.5  #: a frame that ends with the volume changed by more than this fraction: collapsed (failed)


@dataclass
class Job:
    """One muscle surface on two bodies through a sweep (world frame, metres)."""

    name: str
    vertices: np.ndarray  #: (V, 3) surface at rest [m]
    faces: np.ndarray  #: (T, 3)
    origin_ids: np.ndarray  #: vertices fixed to body 0
    insertion_ids: np.ndarray  #: vertices fixed to body 1
    rest_poses: np.ndarray  #: (2, 7) the bodies' rest transforms (p, q_xyzw)
    approach: np.ndarray  #: (A, 2, 7) rest -> first frame
    frames: np.ndarray  #: (F, 2, 7)
    angles_deg: np.ndarray  #: (F,)
    centre: object = None  #: callable (V, 3) -> (S, 3) slice centres, or None
    info: dict = field(default_factory=dict)


def _centre_fn(fib):
    ids, w, off, cw = fib.contour_vertex_ids, fib.contour_vertex_weights, fib.contour_offsets, fib.centre_weights

    def centre(surf):
        out = np.zeros((len(off) - 1, 3))
        for k in range(len(off) - 1):
            a, b = off[k], off[k + 1]
            pts = np.einsum("mc,mcd->md", w[a:b], surf[ids[a:b]])
            out[k] = (cw[a:b, None] * pts).sum(axis=0) / cw[a:b].sum()
        return out

    return centre


def lhdl_psoas_job(step_deg: float | None = None, cache_dir: str = ".warpmuscle_cache", muscle: str = "psoas",
                   scene: str = "lhdl_hip") -> Job:
    """The LHDL psoas on pelvis and femur through the scene's hip sweep (every ``step_deg``)."""
    from ..scene import load_scene
    from ..setup import preprocess_setup, resolve_muscle
    from ..sim.sweep import SweepSettings, poses_array
    from ..simulate import approach_angles

    sc = load_scene(scene)
    sweep = next(s for s in sc.sweeps if sc.crosses(muscle, s))
    if step_deg:
        sc = load_scene(scene, {f"sweeps.{sweep}.step_deg": float(step_deg)})
    su = resolve_muscle(sc, muscle)
    sw = sc.sweeps[sweep]
    bodies = [su.origin_body, su.insertion_body]
    rest = poses_array(sc.skeleton.poses(), bodies)[0]
    frames = poses_array(sc.skeleton.poses({sw.joint: sw.angles}), bodies)
    app = approach_angles(float(sw.angles[0]), SweepSettings().approach_step_deg)
    approach = poses_array(sc.skeleton.poses({sw.joint: app}), bodies)
    fib = preprocess_setup(su, cache_dir=cache_dir)
    # the muscle's rest frame is the world at the rest pose (bones' rest poses carry the offsets)
    return Job(name=f"{scene}:{muscle}", vertices=np.asarray(su.mesh.vertices, float), faces=np.asarray(su.mesh.faces),
               origin_ids=np.asarray(su.origin_ids), insertion_ids=np.asarray(su.insertion_ids), rest_poses=rest,
               approach=approach, frames=frames, angles_deg=np.rad2deg(sw.angles), centre=_centre_fn(fib),
               info={"scene": scene, "muscle": muscle, "sweep": sweep, "bodies": bodies,
                     "origin_vertices": int(len(su.origin_ids)), "insertion_vertices": int(len(su.insertion_ids)),
                     "surface_vertices": int(len(su.mesh.vertices)), "faces": int(len(su.mesh.faces))})


def tiny_job(n_around: int = 8, n_along: int = 10, frames_deg=(0.0, 10.0)) -> Job:
    """The generated example muscle, coarse, its top fixed to a body at rest and its bottom to a
    body turned about the x axis through the muscle's lower end (for tests)."""
    from scipy.spatial.transform import Rotation

    from ..examples import EXAMPLE_ATTACHMENTS, example_muscle
    from ..preprocess import attachment_areas

    mesh = example_muscle(n_around, n_along)
    o, i = attachment_areas(mesh, EXAMPLE_ATTACHMENTS["origin"], EXAMPLE_ATTACHMENTS["insertion"])
    V = np.asarray(mesh.vertices, float)
    pivot = V[i].mean(axis=0)

    def pose(deg):
        R = Rotation.from_rotvec([np.deg2rad(deg), 0, 0])
        p = pivot - R.apply(pivot)  # rotation about the pivot
        return np.concatenate([[0, 0, 0, 0, 0, 0, 1], np.concatenate([p, R.as_quat()])]).reshape(2, 7)

    fr = np.stack([pose(d) for d in frames_deg])
    return Job(name="tiny example", vertices=V, faces=np.asarray(mesh.faces), origin_ids=np.asarray(o),
               insertion_ids=np.asarray(i), rest_poses=pose(0.0), approach=pose(0.0)[None], frames=fr,
               angles_deg=np.asarray(frames_deg, float),
               info={"surface_vertices": int(len(V)), "origin_vertices": int(len(o)), "insertion_vertices": int(len(i))})


# ----------------------------------------------------------------------------- warpmuscle


def _model(job: Job, params, device=None):
    from ..sim import ModelBuilder, WorldSpec

    b = ModelBuilder()
    b.add_bone("origin_body", None, None)
    b.add_bone("insertion_body", None, None)

    def rt(p):
        from scipy.spatial.transform import Rotation

        return (Rotation.from_quat(p[3:]).as_matrix(), np.asarray(p[:3], float))

    att = [(job.origin_ids, 0, rt(job.rest_poses[0])), (job.insertion_ids, 1, rt(job.rest_poses[1]))]
    b.add_world(WorldSpec(name=job.name, vertices=job.vertices, faces=job.faces, attachments=att, params=params,
                          fibres=None, contact_bones=[]))
    return b.finalize(device)


def matched_parameters(model) -> dict:
    """The springs' stiffness and damping of warpmuscle's model, as PyBullet takes them (one value
    per kind: they are uniform within a world), with the body mass and what cannot be matched."""
    kind = np.asarray(model.spring_kind)
    k = model.spring_stiffness.numpy()
    c = model.spring_damping.numpy()
    prm = model.params[0]

    def one(a, what):
        if not len(a):
            return 0.0
        if np.ptp(a) > 1e-6 * abs(a).max():
            raise ValueError(f"{what} is not uniform ({a.min():.4g}..{a.max():.4g}); PyBullet takes one value")
        return float(a[0])

    return {"surface_stiffness_N_per_m": one(k[kind == 0], "surface spring stiffness"),
            "bending_stiffness_N_per_m": one(k[kind == 1], "bending spring stiffness"),
            "surface_damping_N_s_per_m": one(c[kind == 0], "surface spring damping"),
            "bending_damping_N_s_per_m": one(c[kind == 1], "bending spring damping") if (kind == 1).any() else 0.0,
            "mass_kg": float(model.particle_mass.numpy()[: int(model.surface_count[0])].sum()),
            "gravity_m_per_s2": list(prm.gravity),
            "global_damping_per_s": float(prm.global_damping),
            "not_matched": {"warpmuscle global_damping_per_s": prm.global_damping,
                            "warpmuscle volume_stiffness_Pa": prm.volume_stiffness,
                            "warpmuscle anchor_stiffness (one-ring springs; PyBullet: hard anchors)": prm.anchor_stiffness,
                            "PyBullet bending springs damping": "PyBullet applies springDampingStiffness to every spring"}}


def _volume(x, faces) -> float:
    a, b, c = x[faces[:, 0]], x[faces[:, 1]], x[faces[:, 2]]
    return float(np.einsum("ij,ij->i", a, np.cross(b, c)).sum() / 6.0)


def _centre_lengths(job, surfaces) -> list | None:
    if job.centre is None:
        return None
    return [float(np.linalg.norm(np.diff(job.centre(s), axis=0), axis=1).sum()) for s in surfaces]


def warp_sweep(job: Job, params=None, settings=None, device=None) -> dict:
    """warpmuscle's sweep of the job; wall, settled frames, steps, volume, centre-line lengths."""
    from ..sim import SimParams
    from ..sim.sweep import SweepSettings, run_sweep

    params = params or SimParams()
    settings = settings or SweepSettings()
    t = time.perf_counter()
    model = _model(job, params, device)
    build = time.perf_counter() - t
    res = run_sweep(model, job.frames, settings, approach_poses=job.approach, angles=np.deg2rad(job.angles_deg))
    nv = int(model.surface_count[0])
    surf = res.particle_q[:, :nv].astype(float)
    settled = np.asarray(res.settled).reshape(len(job.frames), -1)[:, 0]
    rest_v = _volume(job.vertices, job.faces)
    vol = np.array([_volume(s, job.faces) for s in surf])
    steps = np.asarray(res.steps)
    diverged = bool(res.status[0]["diverged"])
    return {"engine": "warpmuscle", "dt_s": settings.dt, "build_s": build, "wall_s": res.wall_time,
            "frames": len(job.frames), "frames_done": 0 if diverged else len(job.frames),
            "why": f"diverged ({res.status[0]['status']})" if diverged else "", "settled_frames": int(settled.sum()),
            "wall_per_settled_frame_s": res.wall_time / settled.sum() if settled.sum() else None,
            "steps_per_frame": steps.tolist(), "mean_steps_per_frame": float(steps.mean()),
            "step_s_upper_bound": res.wall_time / max(1, int(steps.sum())),  # approach substeps not counted
            "exploded": diverged, "volume_change_max": None if diverged else float(np.abs(vol / rest_v - 1).max()),
            "volume_change": None if diverged else (vol / rest_v - 1).tolist(),
            "centre_line_m": None if diverged else _centre_lengths(job, surf),
            "model": model}


def settings_at(settings, dt: float):
    """``settings`` at step ``dt`` with the same physical times (minimum, maximum and window per
    frame, refinement), windows kept whole numbers of contact intervals."""
    import dataclasses
    import math

    scale = settings.dt / dt

    def steps(n):
        return max(1, int(round(n * scale)))

    unit = math.lcm(2, settings.contact_interval)  # a window is even and whole contact intervals
    check = max(unit, unit * round(settings.check_interval * scale / unit))
    return dataclasses.replace(settings, dt=float(dt), min_substeps=steps(settings.min_substeps),
                               max_substeps=max(steps(settings.max_substeps), steps(settings.min_substeps)),
                               refine_substeps=steps(settings.refine_substeps) if settings.refine_substeps else 0,
                               check_interval=check)


def warp_stable_dt(job: Job, params=None, settings=None, candidates=DT_CANDIDATES, log=print):
    """warpmuscle's largest stable dt on the job, found as the peers' are (candidates tried from the
    largest down, physical times kept: :func:`settings_at`); (dt or None, every attempt)."""
    import warnings

    from ..sim.sweep import SweepSettings

    base = settings or SweepSettings()

    def sweep(job, matched, dt, st, max_speed):
        with warnings.catch_warnings():  # the explicit-bound warning: the attempt itself says
            warnings.simplefilter("ignore", RuntimeWarning)
            r = warp_sweep(job, params, settings_at(base, dt))
        r.pop("model")
        return r

    return find_stable_dt(job, {}, base, candidates, log=log, sweep=sweep)


def warp_moving_step(job: Job, params=None, settings=None, device=None) -> dict:
    """Seconds per substep of warpmuscle's sweep loop while the femur turns: one frame from the
    rest pose to the first approach pose, no approach (so every substep is counted)."""
    from ..sim import SimParams
    from ..sim.sweep import SweepSettings, run_sweep

    seq = list(job.approach) + list(job.frames)
    model = _model(job, params or SimParams(), device)
    res = run_sweep(model, np.stack([seq[0], seq[1]]), settings or SweepSettings())
    steps = int(np.sum(res.steps))
    return {"step_s": res.wall_time / steps, "steps": steps}


# ----------------------------------------------------------------------------- PyBullet


def _lerp_pose(a, b, s):
    from scipy.spatial.transform import Rotation, Slerp

    p = (1 - s) * a[:3] + s * b[:3]
    q = Slerp([0, 1], Rotation.from_quat([a[3:], b[3:]]))([s]).as_quat()[0]
    return p, q


def _move_body(p, body, a, b, s, s_next, dt, kw):
    """Put ``body`` at the pose ``s`` of the way from ``a`` to ``b`` (7-vectors), with the linear
    and angular velocity that bring it to ``s_next`` in ``dt`` (zero once it has arrived)."""
    from scipy.spatial.transform import Rotation

    pp, qq = _lerp_pose(a, b, s)
    p.resetBasePositionAndOrientation(body, list(pp), list(qq), **kw)
    if s_next > s:
        pn, qn = _lerp_pose(a, b, s_next)
        w = (Rotation.from_quat(qn) * Rotation.from_quat(qq).inv()).as_rotvec() / dt
        p.resetBaseVelocity(body, list((pn - pp) / dt), list(w), **kw)
    else:
        p.resetBaseVelocity(body, [0, 0, 0], [0, 0, 0], **kw)


def _settle_frames(job: Job, dt: float, settings, max_speed: float, *, step, nodes, move, to_vertices=None,
                   moving_steps: int = 0) -> dict:
    """warpmuscle's settle rule driven on another engine at step ``dt`` (the physical times of
    ``settings`` kept): the femur ramps to each pose (``move(a, b, s, s_next)`` with the two
    7-vector poses and the ramp fractions of this step and the next), ``step()`` advances the
    engine, and after every window ``nodes()`` (every node, world [m]) is tested: exploded (a
    non-finite node, one faster than ``max_speed``, or one farther than :data:`EXPLODE_EXTENT`
    muscle lengths from the origin area) or settled (the fastest node's mean speed over the window
    under ``settle_speed``, after the minimum time). ``to_vertices``: the node of every mesh
    vertex, for the surfaces kept per frame. With ``moving_steps``, only times that many steps
    while the femur turns from the rest pose towards the first approach pose."""
    from scipy.spatial.transform import Rotation

    from ..sim.sweep import SweepSettings

    st = settings or SweepSettings()
    scale = st.dt / dt
    min_steps = max(1, int(round(st.min_substeps * scale)))
    max_steps = max(min_steps, int(round(st.max_substeps * scale)))
    window = max(1, int(round(st.check_interval * scale)))
    ramp = max(1, int(getattr(st, "ramp_fraction", 1.0) * min_steps))
    V = job.vertices
    length = float(np.linalg.norm(V[job.origin_ids].mean(0) - V[job.insertion_ids].mean(0)))
    out = {"min_steps": min_steps, "max_steps": max_steps, "window_steps": window}
    origin = V[job.origin_ids].mean(axis=0)
    seq = list(job.approach) + list(job.frames)
    n_app = len(job.approach)
    prev = seq[0]
    steps, settled, surfaces, anchor_err = [], [], [], []
    total_steps = 0  # approach frames included
    exploded, why = False, ""
    if moving_steps:
        target = seq[1] if len(seq) > 1 else seq[0]
        tm = time.perf_counter()
        for j in range(moving_steps):
            move(seq[0][1], target[1], (j + 1) / moving_steps, min(1.0, (j + 2) / moving_steps))
            step()
        out["moving_step_s"] = (time.perf_counter() - tm) / moving_steps
        out["moving_steps"] = moving_steps
        seq = []  # timing only
    F = np.asarray(job.faces, np.int64)
    rest_v = _volume(V, F)
    t_sweep = time.perf_counter()
    for k, pose in enumerate(seq):
        n, ok = 0, False
        ref = nodes()
        last = None
        while n < max_steps:
            move(prev[1], pose[1], min(1.0, (n + 1) / ramp), min(1.0, (n + 2) / ramp))
            step()
            n += 1
            total_steps += 1
            if n % window == 0:
                now = nodes()
                finite = bool(np.isfinite(now).all())
                speed = np.linalg.norm(now - ref, axis=1) / (window * dt) if finite else np.array([np.inf])
                far = np.linalg.norm(now - origin, axis=1).max() if finite else np.inf
                if not finite or speed.max() > max_speed or far > EXPLODE_EXTENT * length:
                    exploded = True
                    why = ("non-finite node" if not finite else
                           f"node speed {speed.max():.3g} m/s > {max_speed:g}" if speed.max() > max_speed else
                           f"node {far:.3g} m from the origin (> {EXPLODE_EXTENT:g} x muscle length)")
                    break
                last = now
                if n >= min_steps and speed.max() < st.settle_speed:
                    ok = True
                    break
                ref = now
        if exploded:
            out["exploded_at"] = {"frame": k - n_app, "step_in_frame": n}
            break
        prev = pose
        if k >= n_app:
            steps.append(n)
            settled.append(ok)
            x = last if last is not None else nodes()
            surfaces.append(x if to_vertices is None else x[to_vertices])
            change = _volume(surfaces[-1], F) / rest_v - 1
            if abs(change) > COLLAPSE_VOLUME:
                exploded, why = True, f"volume changed by {change:.0%} (collapsed: more than {COLLAPSE_VOLUME:.0%})"
                out["exploded_at"] = {"frame": k - n_app, "step_in_frame": n}
                break
            # the anchored insertion vertices against where the femur carries them
            r0, r1 = Rotation.from_quat(job.rest_poses[1, 3:]), Rotation.from_quat(pose[1, 3:])
            want = r1.apply(r0.inv().apply(V[job.insertion_ids] - job.rest_poses[1, :3])) + pose[1, :3]
            anchor_err.append(float(np.linalg.norm(surfaces[-1][job.insertion_ids] - want, axis=1).max()))
    wall = time.perf_counter() - t_sweep
    vol = np.array([_volume(x, F) for x in surfaces]) if surfaces else np.zeros(0)
    steps_arr = np.asarray(steps, int)
    done = len(surfaces) == len(job.frames) and not exploded
    out.update({"exploded": exploded, "why": why, "wall_s": wall, "frames_done": len(surfaces),
                "settled_frames": int(np.sum(settled)),
                "wall_per_settled_frame_s": wall / np.sum(settled) if np.sum(settled) else None,
                "steps_per_frame": steps_arr.tolist(), "mean_steps_per_frame": float(steps_arr.mean()) if len(steps) else None,
                "step_s": wall / max(1, total_steps) if done else None, "total_steps": total_steps,
                "volume_change_max": float(np.abs(vol / rest_v - 1).max()) if len(vol) else None,
                "volume_change": (vol / rest_v - 1).tolist(), "centre_line_m": _centre_lengths(job, surfaces),
                "complete": done, "anchor_error_max_m": max(anchor_err) if anchor_err else None})
    return out


def pybullet_sweep(job: Job, matched: dict, dt: float, settings=None, max_speed: float = 100.0,
                   moving_steps: int = 0) -> dict:
    """PyBullet's mass-spring body through the job at step ``dt`` under warpmuscle's settle rule
    (:func:`_settle_frames`). With ``moving_steps``, instead only times that many steps of ``dt``
    while the femur turns from the rest pose towards the first approach pose over them, and
    returns ``moving_step_s``."""
    import pybullet as p
    from scipy.spatial import cKDTree

    V, F = job.vertices, np.asarray(job.faces, np.int64)
    out = {"engine": "pybullet", "dt_s": dt, "frames": len(job.frames)}
    with tempfile.TemporaryDirectory() as tmp:
        path = os.path.join(tmp, "muscle.obj")
        with open(path, "w") as fh:
            fh.write("".join(f"v {x:.9g} {y:.9g} {z:.9g}\n" for x, y, z in V))
            fh.write("".join(f"f {a + 1} {b + 1} {c + 1}\n" for a, b, c in F))
        cid = p.connect(p.DIRECT)
        try:
            kw = {"physicsClientId": cid}
            p.resetSimulation(p.RESET_USE_DEFORMABLE_WORLD, **kw)
            p.setGravity(*matched["gravity_m_per_s2"], **kw)
            p.setPhysicsEngineParameter(fixedTimeStep=dt, **kw)
            t = time.perf_counter()
            sb = p.loadSoftBody(path, basePosition=[0, 0, 0], scale=1.0, mass=matched["mass_kg"],
                                useNeoHookean=0, useMassSpring=1, useBendingSprings=1,
                                springElasticStiffness=matched["surface_stiffness_N_per_m"],
                                springDampingStiffness=matched["surface_damping_N_s_per_m"],
                                springDampingAllDirections=0,
                                springBendingStiffness=matched["bending_stiffness_N_per_m"],
                                useSelfCollision=0, useFaceContact=0, frictionCoeff=0.0, collisionMargin=1e-4, **kw)
            bodies = [p.createMultiBody(baseMass=0, baseCollisionShapeIndex=-1, basePosition=list(job.rest_poses[k, :3]),
                                        baseOrientation=list(job.rest_poses[k, 3:]), **kw) for k in range(2)]
            out["load_s"] = time.perf_counter() - t

            def nodes():
                return np.asarray(p.getMeshData(sb, -1, flags=p.MESH_DATA_SIMULATION_MESH, **kw)[1], float)

            n0 = nodes()
            d, vmap = cKDTree(n0).query(V)  # PyBullet node of every mesh vertex
            out["node_map_max_m"] = float(d.max())
            out["nodes"] = int(len(n0))
            for ids, body in ((job.origin_ids, bodies[0]), (job.insertion_ids, bodies[1])):
                for k in np.unique(vmap[ids]):
                    p.createSoftBodyAnchor(sb, int(k), body, -1, **kw)
            out.update(_settle_frames(
                job, dt, settings, max_speed, step=lambda: p.stepSimulation(**kw), nodes=nodes,
                move=lambda a, b, s, s_next: _move_body(p, bodies[1], a, b, s, s_next, dt, kw),
                to_vertices=vmap, moving_steps=moving_steps))
        finally:
            p.disconnect(physicsClientId=cid)
    return out


def spring_pairs(model) -> dict:
    """warpmuscle's surface and bending springs as vertex pairs ``{"surface": (n, 2), "bending":
    (m, 2)}`` of the job's one world (what MuJoCo's edges are built from, spring for spring)."""
    kind = np.asarray(model.spring_kind)
    idx = model.spring_indices.numpy()
    return {"surface": idx[kind == 0], "bending": idx[kind == 1]}


def _mujoco_xml(job: Job, matched: dict, springs: dict, dt: float, integrator: str) -> tuple[str, list]:
    """MJCF of the job: every free vertex a body with three slide joints, the origin vertices
    fixed in the world, the insertion vertices fixed in the femur (a mocap body moved each step),
    and every warpmuscle spring an edge of a one-dimensional flex (flex edges take one stiffness
    and damping each, so one flex per spring kind, and a repeated pair in a second flex of its
    kind: MuJoCo merges repeated edges). Returns (xml, [body name per vertex])."""
    from scipy.spatial.transform import Rotation

    V = np.asarray(job.vertices, float)
    n = len(V)
    m = matched["mass_kg"] / n
    origin, insertion = set(np.asarray(job.origin_ids).tolist()), set(np.asarray(job.insertion_ids).tolist())
    p0, q0 = job.rest_poses[1, :3], job.rest_poses[1, 3:]
    local = Rotation.from_quat(q0).inv().apply(V - p0)
    # warpmuscle's global damping (v *= exp(-rate dt): the force -rate m v) as MuJoCo's viscous
    # fluid force on each vertex, -3 pi viscosity a v on its equivalent inertia box (a cube of side
    # a, inertia m a^2 / 6): a = rate m / (3 pi) at viscosity 1, or a larger cube (MuJoCo wants
    # inertia >= 1e-12 here) with the viscosity lowered to match
    rate = float(matched.get("global_damping_per_s", 0.0))
    a = rate * m / (3.0 * np.pi)
    inertia = max(m * a * a / 6.0, 1e-12)
    viscosity = rate * m / (3.0 * np.pi * np.sqrt(6.0 * inertia / m))
    inertial = f'<inertial pos="0 0 0" mass="{m:.9g}" diaginertia="{inertia:.9g} {inertia:.9g} {inertia:.9g}"/>'
    world, femur = [], []
    for v in range(n):
        if v in insertion:
            femur.append(f'<body name="v{v}" pos="{local[v, 0]:.9g} {local[v, 1]:.9g} {local[v, 2]:.9g}">{inertial}</body>')
        else:
            joints = "" if v in origin else "".join(f'<joint type="slide" axis="{ax}"/>' for ax in ("1 0 0", "0 1 0", "0 0 1"))
            world.append(f'<body name="v{v}" pos="{V[v, 0]:.9g} {V[v, 1]:.9g} {V[v, 2]:.9g}">{inertial}{joints}</body>')
    qw = np.roll(np.asarray(q0, float), 1)  # MuJoCo's quaternions are (w, x, y, z)
    flexes = []
    for kind, pairs in springs.items():
        k = matched[f"{kind}_stiffness_N_per_m"]
        c = matched[f"{kind}_damping_N_s_per_m"]
        pairs = np.sort(np.asarray(pairs, int), axis=1)
        _, first = np.unique(pairs, axis=0, return_index=True)
        rest = np.setdiff1d(np.arange(len(pairs)), first)
        for j, part in enumerate((pairs[np.sort(first)], pairs[rest])):
            if not len(part):
                continue
            used, el = np.unique(part, return_inverse=True)
            flexes.append(f'<flex name="{kind}{j}" dim="1" radius="1e-4" body="{" ".join(f"v{u}" for u in used)}" '
                          f'element="{" ".join(map(str, el.reshape(-1)))}"><edge stiffness="{k:.9g}" damping="{c:.9g}"/>'
                          '<contact contype="0" conaffinity="0"/></flex>')
    g = matched["gravity_m_per_s2"]
    xml = (f'<mujoco><option timestep="{dt:.9g}" gravity="{g[0]:.9g} {g[1]:.9g} {g[2]:.9g}" integrator="{integrator}" '
           f'viscosity="{viscosity:.9g}" density="0"/>'
           '<worldbody>' + "".join(world) +
           f'<body name="femur" mocap="true" pos="{p0[0]:.9g} {p0[1]:.9g} {p0[2]:.9g}" '
           f'quat="{qw[0]:.9g} {qw[1]:.9g} {qw[2]:.9g} {qw[3]:.9g}">' + "".join(femur) + '</body></worldbody>'
           '<deformable>' + "".join(flexes) + '</deformable></mujoco>')
    return xml, [f"v{v}" for v in range(n)]


def mujoco_sweep(job: Job, matched: dict, springs: dict, dt: float, settings=None, max_speed: float = 100.0,
                 moving_steps: int = 0, integrator: str = "implicitfast") -> dict:
    """The same job in MuJoCo (:func:`_mujoco_xml`: warpmuscle's springs as flex edges, its global
    damping as viscous forces, hard anchors) at step ``dt`` under warpmuscle's settle rule
    (:func:`_settle_frames`). MuJoCo resets a simulation whose accelerations blow up (its
    ``BADQACC`` warning): that counts as exploding. MuJoCo's warnings are collected
    (``warnings``) instead of written to ``MUJOCO_LOG.TXT`` in the working folder."""
    import mujoco
    from scipy.spatial.transform import Rotation

    out = {"engine": "mujoco", "dt_s": dt, "frames": len(job.frames), "integrator": integrator}
    t = time.perf_counter()
    xml, names = _mujoco_xml(job, matched, springs, dt, integrator)
    m = mujoco.MjModel.from_xml_string(xml)
    d = mujoco.MjData(m)
    out["load_s"] = time.perf_counter() - t
    out["dofs"] = int(m.nv)
    out["edges"] = int(m.nflexedge)
    ids = np.array([mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, nm) for nm in names])
    bad = mujoco.mjtWarning.mjWARN_BADQACC

    def nodes():
        if d.warning[bad].number:
            return np.full((len(ids), 3), np.nan)
        mujoco.mj_kinematics(m, d)
        return d.xpos[ids].copy()

    def move(a, b, s, s_next):
        pp, qq = _lerp_pose(a, b, s)
        d.mocap_pos[0] = pp
        d.mocap_quat[0] = np.roll(Rotation.from_quat(qq).as_quat(), 1)

    said = []
    previous = mujoco.get_mju_user_warning()
    mujoco.set_mju_user_warning(said.append)
    try:
        mujoco.mj_forward(m, d)
        out.update(_settle_frames(job, dt, settings, max_speed, step=lambda: mujoco.mj_step(m, d), nodes=nodes,
                                  move=move, moving_steps=moving_steps))
    finally:
        mujoco.set_mju_user_warning(previous)
    out["warnings"] = [str(w).strip() for w in said[:5]]
    return out


def find_stable_dt(job: Job, matched: dict, settings=None, candidates=DT_CANDIDATES, max_speed: float = 100.0,
                   log=print, sweep=None, **kw) -> tuple[float | None, list]:
    """Try a peer's sweep (``sweep(job, matched, dt, settings, max_speed, **kw)``, default
    :func:`pybullet_sweep`) at each candidate dt, largest first; the first that completes without
    exploding is the largest stable one. Returns (dt or None, every attempt)."""
    sweep = sweep or pybullet_sweep
    tried = []
    for dt in sorted(candidates, reverse=True):
        r = sweep(job, matched, dt, settings, max_speed, **kw)
        tried.append(r)
        log(f"  {r['engine']} dt={dt:.3g} s: {'EXPLODED (' + r['why'] + ')' if r['exploded'] else 'stable'}, "
            f"{r['frames_done']}/{r['frames']} frames, {r['settled_frames']} settled, {r['wall_s']:.1f} s")
        if not r["exploded"]:
            return dt, tried
    return None, tried


# ----------------------------------------------------------------------------- the run


def run(quick: bool = False, step_deg: float | None = None, cache_dir: str = ".warpmuscle_cache", job: Job | None = None,
        candidates=DT_CANDIDATES, moving_steps: int = 200, log=print) -> dict:
    """The whole comparison, interleaved: warpmuscle (warm-up), PyBullet at 1/240 s, PyBullet from
    the largest candidate dt down to the first stable one, warpmuscle again; then per step at
    warpmuscle's dt while the femur moves. ``quick``: the hip sweep every 25 deg."""
    import tracemalloc  # noqa: F401  (peak memory below is the process's, from resource)

    from ..sim import SimParams
    from ..sim.sweep import SweepSettings, fixed_step
    from .pybullet_ref import pybullet_available

    ok, why = pybullet_available()
    params = SimParams()
    job = job or lhdl_psoas_job(step_deg or (25.0 if quick else None), cache_dir)
    # the package's settings at the step its sweep takes on this job (each muscle steps at 0.9 x its
    # own stability bound), as a fixed dt that the peers' settle rule and the equal-dt rows can use
    settings = fixed_step(SweepSettings(), _model(job, params))
    log(f"  job: {job.name}, {job.info.get('surface_vertices')} vertices, "
        f"{job.info.get('origin_vertices')} + {job.info.get('insertion_vertices')} attached, "
        f"{len(job.frames)} frames ({len(job.approach)} approach)")
    w1 = warp_sweep(job, params, settings)
    model = w1.pop("model")
    matched = matched_parameters(model)
    springs = spring_pairs(model)
    log(f"  warpmuscle (1st): {w1['wall_s']:.2f} s, {w1['settled_frames']}/{w1['frames']} settled")
    out = {"job": {"name": job.name, **job.info, "frames": len(job.frames), "approach_frames": len(job.approach),
                   "angles_deg": job.angles_deg.tolist()},
           "settle_rule": {k: getattr(settings, k) for k in ("dt", "min_substeps", "max_substeps", "check_interval",
                                                           "settle_speed", "settle_length") if hasattr(settings, k)},
           "matched": matched, "warpmuscle_first": w1, "pybullet_available": ok}
    if not ok:
        out["pybullet_note"] = why
        out["warpmuscle"] = w1
        out.update(_mujoco_rows(job, matched, springs, settings, params, candidates, moving_steps, w1, log))
        return out
    tried = []
    default_dt = 1.0 / 240.0
    r240 = pybullet_sweep(job, matched, default_dt, settings, params.max_speed)
    log(f"  pybullet dt=1/240 s: {'EXPLODED (' + r240['why'] + ')' if r240['exploded'] else 'stable'}, "
        f"{r240['frames_done']}/{r240['frames']} frames, {r240['wall_s']:.1f} s")
    rest = [c for c in candidates if abs(c - default_dt) > 1e-12]
    if not r240["exploded"]:
        best_dt, tried = default_dt, [r240]
    else:
        best_dt, tried = find_stable_dt(job, matched, settings, rest, params.max_speed, log=log)
        tried = [r240] + tried
    mj = _mujoco_rows(job, matched, springs, settings, params, candidates, moving_steps, None, log)
    w2 = warp_sweep(job, params, settings)
    w2.pop("model")
    log(f"  warpmuscle (2nd): {w2['wall_s']:.2f} s, {w2['settled_frames']}/{w2['frames']} settled")
    warp = min((w1, w2), key=lambda r: r["wall_s"])
    # both sides at their largest stable dt, found the same way
    wdt, wtried = warp_stable_dt(job, params, settings, candidates, log=log)
    wbest = next((r for r in wtried if r["dt_s"] == wdt), None) if wdt else None
    out.update({"warpmuscle_tried": wtried, "warpmuscle_stable_dt_s": wdt, "warpmuscle_best": wbest})
    best = next((r for r in tried if r["dt_s"] == best_dt), None) if best_dt else None
    # per step at warpmuscle's dt while the femur moves
    mv = pybullet_sweep(job, matched, settings.dt, settings, params.max_speed, moving_steps=moving_steps)
    wm = warp_moving_step(job, params, settings)
    out.update({"warpmuscle": warp, "warpmuscle_second": w2, "pybullet_1_240": r240, "pybullet_tried": tried,
                "pybullet_stable_dt_s": best_dt, "pybullet": best,
                "pybullet_moving_step_s": mv.get("moving_step_s"),
                "warpmuscle_moving_step_s": wm["step_s"], "warpmuscle_moving_steps": wm["steps"]})
    if best is not None:
        ws, ps = warp["wall_per_settled_frame_s"], best["wall_per_settled_frame_s"]
        out["ratio_per_sweep"] = best["wall_s"] / warp["wall_s"]
        out["ratio_per_settled_frame"] = (ps / ws) if (ws and ps) else None
    if out["pybullet_moving_step_s"]:
        out["ratio_per_step_equal_dt"] = out["pybullet_moving_step_s"] / wm["step_s"]
    out.update(mj)
    for peer in ("pybullet", "mujoco"):
        if wbest and out.get(peer) and not wbest["exploded"]:
            out[f"ratio_per_sweep_{peer}_best_dt"] = out[peer]["wall_s"] / wbest["wall_s"]
            ps = out[peer]["wall_per_settled_frame_s"]
            out[f"ratio_per_settled_frame_{peer}_best_dt"] = (ps / wbest["wall_per_settled_frame_s"]
                                                            if ps and wbest["wall_per_settled_frame_s"] else None)
    if mj.get("mujoco"):
        out["ratio_per_sweep_mujoco"] = mj["mujoco"]["wall_s"] / warp["wall_s"]
        ms = mj["mujoco"]["wall_per_settled_frame_s"]
        out["ratio_per_settled_frame_mujoco"] = (ms / warp["wall_per_settled_frame_s"]
                                                 if ms and warp["wall_per_settled_frame_s"] else None)
    if mj.get("mujoco_moving_step_s"):
        out["ratio_per_step_equal_dt_mujoco"] = mj["mujoco_moving_step_s"] / wm["step_s"]
    return out


def _mujoco_rows(job, matched, springs, settings, params, candidates, moving_steps, warp, log) -> dict:
    """MuJoCo as the second peer: its largest stable dt among ``candidates``, and its time per step
    at warpmuscle's dt while the femur moves. ``warp``: warpmuscle's sweep, to put the ratios in
    (when PyBullet is absent and :func:`run` returns early)."""
    try:
        import mujoco  # noqa: F401
    except ImportError as exc:
        return {"mujoco_available": False, "mujoco_note": f"mujoco is not installed ({exc})"}

    def sweep(job, matched, dt, settings, max_speed, **kw):
        return mujoco_sweep(job, matched, springs, dt, settings, max_speed, **kw)

    dt, tried = find_stable_dt(job, matched, settings, candidates, params.max_speed, log=log, sweep=sweep)
    mv = sweep(job, matched, settings.dt, settings, params.max_speed, moving_steps=moving_steps)
    out = {"mujoco_available": True, "mujoco_tried": tried, "mujoco_stable_dt_s": dt,
           "mujoco": next((r for r in tried if r["dt_s"] == dt), None) if dt else None,
           "mujoco_moving_step_s": mv.get("moving_step_s"),
           "mujoco_not_matched": {"warpmuscle volume_stiffness_Pa": params.volume_stiffness,
                                  "warpmuscle anchor_stiffness (one-ring springs; MuJoCo: vertices fixed in the bodies)":
                                  params.anchor_stiffness}}
    if warp is not None and out["mujoco"]:
        out["ratio_per_sweep_mujoco"] = out["mujoco"]["wall_s"] / warp["wall_s"]
    return out


def _f(x, fmt="{:.3g}", none="-"):
    return none if x is None else fmt.format(x)


def format_report(res: dict) -> str:
    m = res["matched"]
    L = [f"job: {res['job']['name']}: {res['job'].get('surface_vertices')} surface vertices, "
         f"{res['job'].get('origin_vertices')} + {res['job'].get('insertion_vertices')} attached vertices, "
         f"{res['job']['frames']} frames after {res['job']['approach_frames']} approach frames; surface only, no collision",
         f"matched: surface springs {m['surface_stiffness_N_per_m']:.4g} N/m, bending {m['bending_stiffness_N_per_m']:.4g} N/m, "
         f"spring damping {m['surface_damping_N_s_per_m']:.4g} N s/m, mass {m['mass_kg']:.4g} kg, gravity {m['gravity_m_per_s2']}",
         "not matched in PyBullet: " + "; ".join(f"{k} = {v}" for k, v in m["not_matched"].items()),
         "settle rule (warpmuscle's, physical times kept in the peers): " + ", ".join(
             f"{k}={v}" for k, v in res["settle_rule"].items())]
    if res.get("mujoco_available"):
        L.insert(3, "MuJoCo: every warpmuscle surface and bending spring is an edge of a 1-D flex (the same pairs, "
                    "stiffness and damping), warpmuscle's global damping as MuJoCo's viscous force on each vertex "
                    f"({m.get('global_damping_per_s', 0):g}/s x its mass), integrator "
                    + str((res["mujoco_tried"] or [{}])[0].get("integrator"))
                 + "; not matched: " + "; ".join(f"{k} = {v}" for k, v in res["mujoco_not_matched"].items()))
    head = (f"  {'engine':22s} {'dt (s)':>9s} {'wall/sweep s':>12s} {'wall/settled fr s':>17s} {'settled':>8s} "
            f"{'steps/frame':>11s} {'max |dV/V|':>10s} {'status':>10s}")
    rows = [("warpmuscle (1st)", res["warpmuscle_first"])]
    if res.get("warpmuscle_second"):
        rows.append(("warpmuscle (2nd)", res["warpmuscle_second"]))
    rows += [("warpmuscle (dt search)", r) for r in res.get("warpmuscle_tried", [])]
    rows += [("pybullet", r) for r in res.get("pybullet_tried", [])] + [("mujoco", r) for r in res.get("mujoco_tried", [])]
    L.append(head)
    for name, r in rows:
        L.append(f"  {name:22s} {r['dt_s']:9.3g} {r['wall_s']:12.2f} {_f(r['wall_per_settled_frame_s'], '{:17.3f}'):>17s} "
                 f"{r['settled_frames']:>3d}/{r['frames']:<4d} {_f(r.get('mean_steps_per_frame'), '{:11.0f}'):>11s} "
                 f"{_f(r['volume_change_max'], '{:10.1%}'):>10s} "
                 f"{('EXPLODED' if r['exploded'] else 'stable'):>10s}")
    if not res.get("pybullet_available"):
        L.append(f"PyBullet: {res.get('pybullet_note')}")
    else:
        errs = [r["anchor_error_max_m"] for r in res["pybullet_tried"] if r.get("anchor_error_max_m") is not None]
        if errs:
            L.append(f"PyBullet's anchored insertion vertices followed the femur within {1e3 * max(errs):.3g} mm "
                     f"(every frame it completed)")
        L.append(f"PyBullet's largest stable dt among {', '.join(f'{c:.3g}' for c in DT_CANDIDATES)}: "
                 f"{_f(res['pybullet_stable_dt_s'])} s; at its default 1/240 s: "
                 f"{'EXPLODED (' + res['pybullet_1_240']['why'] + ')' if res['pybullet_1_240']['exploded'] else 'stable'}")
        if res.get("ratio_per_sweep"):
            L.append(f"warpmuscle faster than PyBullet per sweep: {res['ratio_per_sweep']:.1f}x; per settled frame: "
                     f"{_f(res.get('ratio_per_settled_frame'), '{:.1f}x', 'n/a (an engine settled no frame)')}")
        L.append(f"per step at dt {res['settle_rule']['dt']:g} s while the femur moves: PyBullet "
                 f"{_f(res['pybullet_moving_step_s'] and res['pybullet_moving_step_s'] * 1e3, '{:.2f}')} ms, warpmuscle "
                 f"{res['warpmuscle_moving_step_s'] * 1e3:.3f} ms (its sweep loop, one frame of "
                 f"{res.get('warpmuscle_moving_steps')} substeps): "
                 f"{_f(res.get('ratio_per_step_equal_dt'), '{:.1f}x')}")
    if res.get("mujoco_available"):
        L.append(f"MuJoCo's largest stable dt among the same: {_f(res['mujoco_stable_dt_s'])} s")
        if res.get("ratio_per_sweep_mujoco"):
            L.append(f"warpmuscle faster than MuJoCo per sweep: {res['ratio_per_sweep_mujoco']:.1f}x; per settled frame: "
                     f"{_f(res.get('ratio_per_settled_frame_mujoco'), '{:.1f}x', 'n/a (an engine settled no frame)')}")
        if res.get("mujoco_moving_step_s"):
            L.append(f"per step at dt {res['settle_rule']['dt']:g} s while the femur moves: MuJoCo "
                     f"{res['mujoco_moving_step_s'] * 1e3:.2f} ms: {_f(res.get('ratio_per_step_equal_dt_mujoco'), '{:.1f}x')}")
    elif res.get("mujoco_note"):
        L.append(f"MuJoCo: {res['mujoco_note']}")
    if res.get("warpmuscle_stable_dt_s"):
        best = ", ".join(f"{n} {res[f'ratio_per_sweep_{k}_best_dt']:.1f}x per sweep" + (
            f" ({res[f'ratio_per_settled_frame_{k}_best_dt']:.1f}x per settled frame)"
            if res.get(f"ratio_per_settled_frame_{k}_best_dt") else "")
            for k, n in (("pybullet", "PyBullet"), ("mujoco", "MuJoCo")) if res.get(f"ratio_per_sweep_{k}_best_dt"))
        L.append(f"every engine at its largest stable dt (warpmuscle {res['warpmuscle_stable_dt_s']:.3g} s, "
                 f"{res['warpmuscle_best']['wall_s']:.2f} s per sweep, {res['warpmuscle_best']['settled_frames']}/"
                 f"{res['warpmuscle_best']['frames']} settled): warpmuscle faster than " + (best or "-"))
    w = res["warpmuscle"]
    peers = [(n, res.get(n)) for n in ("pybullet", "mujoco")]
    peers = [(n, r) for n, r in peers if r and r.get("centre_line_m")]
    if w["centre_line_m"] and peers:
        L.append("centre-line length per frame (cm), warpmuscle / " + " / ".join(
            {"pybullet": "PyBullet", "mujoco": "MuJoCo"}[n] for n, _ in peers) + ":")
        for j, a in enumerate(res["job"]["angles_deg"]):
            L.append(f"  {a:6.1f} deg  {100 * w['centre_line_m'][j]:7.2f}" + "".join(
                f"  {100 * r['centre_line_m'][j]:7.2f}" if j < len(r["centre_line_m"]) else "        -" for _, r in peers))
    return "\n".join(L)
