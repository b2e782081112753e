"""A ladder of fibre models, cheapest first: ``path``, ``kinematic``, ``surface``, ``full`` (issue 16).

``sim.model`` (:attr:`warpmuscle.sim.SimParams.model`) picks the rung of every world; each rung
returns the same :class:`~warpmuscle.simulate.SweepFrames` that :func:`warpmuscle.simulate.simulate_sweep`
returns for ``full``, so every action line, moment-arm method, metric and run-file dataset works on
each. :func:`simulate_rungs` is the one dispatch (``simulate_sweep`` hands it its worlds). What each
rung models, the blend of the kinematic rung and how it relates to Modenese & Kohout (2020):
docs/ladder.md.

``path``
    The model's path only (the scene's ``path`` points, else its via points between the attachment
    centroids, else the automatic via-point line), no volume: every fibre is that polyline resampled
    at the S slices, so the fibre lines all equal the path.
``kinematic``
    No dynamics: every surface vertex and fibre node follows a blend of its bones' motions weighted
    smoothly by its harmonic-field value (:func:`blend_weights`, :func:`blend_points`), then is projected
    out of any bone it would enter.
``surface``
    The surface mass-spring system simulated (no fibres), the fibres re-morphed every frame into the
    deformed surface's contours with the stored contour weights and mean value coordinates (thesis
    eq. 6, :mod:`warpmuscle.preprocess.morph`).
``full``
    The surface and fibre mass-spring systems (:func:`warpmuscle.simulate.simulate_sweep`).
``auto``
    Per muscle, the cheapest rung whose fibres' mean moment arm is within a tolerance (``auto`` =
    0.1 cm, ``auto:0.5`` = 0.5 cm) of ``full`` on a coarse probe sweep; the choice and the probe's
    errors go into ``SweepFrames.stats`` (``model``, ``model_probe``) and the run file.

Per muscle: ``sim.model = "psoas_r=kinematic, iliacus_r=auto:0.5, surface"`` (entries
``muscle=rung``; a bare rung is the default of the other muscles, ``full`` when none is given).
"""

from __future__ import annotations

import dataclasses
import time
import weakref

import numpy as np

from .errors import ParameterError, suggest

__all__ = ["RUNGS", "MODELS", "AUTO_TOLERANCE_CM", "parse_model", "check_model", "rung_of", "blend_weights",
           "blend_points", "relative_power", "body_motion", "simulate_rungs", "kinematic_frames", "path_frames",
           "surface_frames", "auto_choose", "fibre_moment_arm", "probe_angles", "remorph", "project_out", "summary"]

#: the rungs, cheapest first
RUNGS = ("path", "kinematic", "surface", "full")
#: every value a rung entry of ``sim.model`` may take
MODELS = RUNGS + ("auto",)
#: [cm] tolerance of a bare ``auto``
AUTO_TOLERANCE_CM = 0.1
#: frames of the probe sweep of ``auto`` (at most; the sweep's own frames, evenly thinned)
PROBE_FRAMES = 6


# ============================================================================ the sim.model value

def _rung(text: str, where: str):
    name, _, tol = text.partition(":")
    name = name.strip()
    if name not in MODELS:
        raise ParameterError(f"{where}: unknown fibre model '{name}'{suggest(name, MODELS)}; "
                             f"choose one of {', '.join(MODELS)}")
    if tol.strip():
        if name != "auto":
            raise ParameterError(f"{where}: only 'auto' takes a tolerance ('auto:0.5' = 0.5 cm), got {text!r}")
        try:
            t = float(tol)
        except ValueError:
            raise ParameterError(f"{where}: the tolerance of {text!r} must be a number [cm]") from None
        if not (np.isfinite(t) and t >= 0):
            raise ParameterError(f"{where}: the tolerance of {text!r} must be >= 0 [cm]")
        return name, t
    return name, (AUTO_TOLERANCE_CM if name == "auto" else None)


def parse_model(spec: str, where: str = "sim.model"):
    """``sim.model`` -> (default (rung, tolerance), {muscle: (rung, tolerance)}); tolerance [cm] is
    None except for ``auto``. Raises ParameterError with the nearest name on a typo."""
    if not isinstance(spec, str):
        raise ParameterError(f"{where}: must be a string such as 'full' or 'psoas_r=kinematic, full', got {spec!r}")
    default, per = ("full", None), {}
    seen_default = False
    for part in [p.strip() for p in spec.split(",") if p.strip()]:
        muscle, eq, rung = part.rpartition("=")
        if eq:
            if not muscle.strip():
                raise ParameterError(f"{where}: expected muscle=rung, got {part!r}")
            per[muscle.strip()] = _rung(rung, where)
        else:
            if seen_default:
                raise ParameterError(f"{where}: two default rungs in {spec!r}")
            default, seen_default = _rung(part, where), True
    return default, per


def check_model(spec) -> bool:
    """Whether ``spec`` is a valid ``sim.model`` (the config check)."""
    try:
        parse_model(spec)
    except ParameterError:
        return False
    return True


def rung_of(params, muscle: str):
    """(rung, tolerance [cm] or None) of ``muscle`` under SimParams ``params``."""
    default, per = parse_model(getattr(params, "model", "full"))
    return per.get(muscle, default)


# ============================================================================ the kinematic blend

def relative_power(R: np.ndarray, t: np.ndarray, w: np.ndarray, points: np.ndarray) -> np.ndarray:
    """``D^w p`` for a rigid motion ``D = (R (F, 3, 3), t (F, 3))`` raised to powers ``w`` (n,) in
    [0, 1], applied to points ``p`` (n, 3) [m] -> (F, n, 3).

    ``D^w = exp(w log D)``: the screw motion a fraction ``w`` of the way (rotation ``w theta`` about
    the same screw axis, ``w`` of the translation along it), so ``D^0 = I`` and ``D^1 = D`` exactly.
    With ``D = (exp[phi], t)`` the twist is ``v = V(phi)^-1 t``, ``V(phi) = I + c1 [phi] + c2 [phi]^2``,
    and ``D^w p = exp(w [phi]) p + V(w phi) w v`` (:func:`warpmuscle.kernels.blend.apply_screw_blend`,
    float64, a thread per point and frame).
    """
    from .kernels.blend import screw_blend

    F = np.asarray(R).shape[0]
    n = len(np.asarray(points))
    return screw_blend(points, np.zeros(n, int), w, [(np.broadcast_to(np.eye(3), (F, 3, 3)), np.zeros((F, 3)))],
                       [(R, t)])


def body_motion(poses: dict, rest: dict, body: str):
    """The world-to-world motion ``A = P(f) P(rest)^-1`` of ``body``: R (F, 3, 3), t (F, 3)."""
    P, P0 = poses[body], rest[body]
    R0, t0 = np.asarray(P0.R[0], float), np.asarray(P0.t[0], float)
    R = P.R @ R0.T
    return R, P.t - np.einsum("fij,j->fi", R, t0)


def _smoothstep(x):
    x = np.clip(x, 0.0, 1.0)
    return x * x * (3 - 2 * x)


def blend_weights(values, controls):
    """Segment index and smooth weight of every node value ``values`` (n,) between the ``controls``
    [(field value, body), ...] sorted by value: a node between controls ``j`` and ``j + 1`` moves
    as ``A_j (A_j^-1 A_{j+1})^s`` with ``s = smoothstep((u - u_j) / (u_{j+1} - u_j))``; nodes
    before the first (after the last) control follow the first (last) body rigidly. Returns
    (segment (n,) int, s (n,))."""
    u = np.asarray(values, float)
    cu = np.array([c[0] for c in controls], float)
    seg = np.clip(np.searchsorted(cu, u, side="right") - 1, 0, len(cu) - 2)
    lo, hi = cu[seg], cu[seg + 1]
    s = _smoothstep(np.where(hi > lo, (u - lo) / np.where(hi > lo, hi - lo, 1.0), 1.0))
    return seg, s


def blend_points(points, values, controls, motions) -> np.ndarray:
    """(F, n, 3) world positions of rest-pose world ``points`` (n, 3) whose field values are
    ``values`` (n,), blended between ``controls`` (see :func:`blend_weights`); ``motions`` maps each
    body to its motion (R (F, 3, 3), t (F, 3)) (:func:`body_motion`). Exact rigid motion where the
    two bodies of a segment are one body (``A^-1 A = I``)."""
    seg, s = blend_weights(values, controls)
    outer, relative = [], []
    for j in range(len(controls) - 1):
        Ra, ta = motions[controls[j][1]]
        outer.append((Ra, ta))
        if controls[j][1] == controls[j + 1][1]:
            relative.append(None)  # one body: rigid, exactly
        else:
            # D = A_a^-1 A_b (world at rest -> world at rest)
            Rb, tb = motions[controls[j + 1][1]]
            RaT = np.swapaxes(Ra, 1, 2)
            relative.append((RaT @ Rb, np.einsum("fij,fj->fi", RaT, tb - ta)))
    from .kernels.blend import screw_blend

    return screw_blend(points, seg, s, outer, relative)


def _chain(skeleton, a: str, b: str) -> list:
    """Bodies on the kinematic chain from ``a`` to ``b`` (both included)."""
    def up(x):
        out = [x]
        while skeleton.bodies[out[-1]].parent is not None:
            out.append(skeleton.bodies[out[-1]].parent)
        return out

    ua, ub = up(a), up(b)
    common = next(x for x in ua if x in ub)
    return ua[:ua.index(common) + 1] + ub[:ub.index(common)][::-1]


def _joint_point(skeleton, rest, x: str, y: str) -> np.ndarray:
    """World rest position of the joint between neighbouring chain bodies ``x`` and ``y`` (the mean
    anchor of the child's joints; the child's origin when it is fixed to its parent)."""
    child = y if skeleton.bodies[y].parent == x else x
    anchors = [np.asarray(j.anchor, float) for j in skeleton.joints.values() if j.body == child]
    local = np.mean(anchors, axis=0) if anchors else np.zeros(3)
    return rest[child].apply(local[None])[0, 0]


def _controls(setup, fib, rest, skeleton=None):
    """Blend controls [(field value, body)] of a muscle, sorted by value: the origin body at the first
    slice's value; every body of the chain between origin and insertion bodies (a biarticular
    muscle's middle bone) halfway between the field values nearest its two joints; the body of each
    hold ring at the ring's mean value; the insertion body at the last slice's value."""
    u = fib.field.values
    u0, u1 = float(fib.slice_values[0]), float(fib.slice_values[-1])
    inner = [(float(u[np.asarray(ids)].mean()), body) for ids, body in setup.holds]
    if skeleton is not None and setup.origin_body != setup.insertion_body:
        chain = _chain(skeleton, setup.origin_body, setup.insertion_body)
        v = fib.mesh.vertices
        uj = [float(u[np.argmin(np.linalg.norm(v - _joint_point(skeleton, rest, x, y), axis=1))])
              for x, y in zip(chain[:-1], chain[1:])]
        inner += [(0.5 * (uj[k - 1] + uj[k]), chain[k]) for k in range(1, len(chain) - 1)]
    ctl = [(u0, setup.origin_body)] + sorted(c for c in inner if u0 < c[0] < u1) + [(u1, setup.insertion_body)]
    return ctl


_SURFACES: "weakref.WeakKeyDictionary" = weakref.WeakKeyDictionary()


def _bone_surfaces(scene, names):
    """{body: (BoneSurface in the body frame, watertight)} (built once per scene)."""
    from .kernels.sdf import BoneSurface
    from .setup import resolve_bones

    memo = _SURFACES.setdefault(scene, {})
    bones = {b.name: b for b in resolve_bones(scene)}
    for n in names:
        if n not in memo and bones[n].vertices is not None:
            tight = bool(bones[n].watertight)  # the face-normal sign: no winding-number data to build
            memo[n] = (BoneSurface(bones[n].vertices, bones[n].faces, winding=not tight), tight)
    return {n: memo[n] for n in names if n in memo}


def _rest_reference(surfaces: dict, bodies: list, rest_points: np.ndarray, rest: dict, cache_dir=None,
                    bones_key=None):
    """(ref_local (B, n, 3), ref_d (B, n)): the rest points in each bone's frame and their signed
    distances to it searched up to 5 cm (beyond: 0.05, a lower bound), the reference the projection
    skips from. ``cache_dir`` and ``bones_key`` (the scene's ``_rest_bones_key``: the code version
    and every bone's rest geometry): the distances are kept there (``kinematic-rest-*.npz``) under
    that key, the points, the bones and their sign modes, since every sweep and every run of a
    muscle asks the same (on lhdl_hip 70% of the rung's time)."""
    ref_local = np.zeros((len(bodies), len(rest_points), 3))
    for k, body in enumerate(bodies):
        P0 = rest[body]
        ref_local[k] = (np.asarray(rest_points, float) - P0.t[0]) @ P0.R[0]  # R0^T (x - t0)

    def build():
        return {"d": np.stack([_distance(surfaces[b], ref_local[k], 0.05)[0] for k, b in enumerate(bodies)])}

    if cache_dir is None or bones_key is None:
        return ref_local, build()["d"]
    from .scene import cached_arrays

    key = [bones_key, "rest-reference", np.asarray(rest_points, np.float64), 0.05,
           [[b, bool(surfaces[b][1])] for b in bodies]]
    return ref_local, np.asarray(cached_arrays(cache_dir, "kinematic-rest", key, build)["d"], np.float64)


def _distance(bone, points, max_dist):
    """Signed distance and closest point: the face-normal sign on a watertight bone (cheap), the
    winding-number sign otherwise (robust to holes)."""
    from .kernels.sdf import signed_distance

    surf, watertight = bone
    return signed_distance(surf, points, max_dist=max_dist, sign="normal" if watertight else "winding")


def project_out(points: np.ndarray, rest_points: np.ndarray, surfaces: dict, poses: dict, rest: dict, margin: float,
                iterations: int = 6, wedge_steps: int = 12, search: float | None = None, counts: dict | None = None,
                skip: bool = True, cache_dir=None, bones_key=None) -> int:
    """Move world points (F, n, 3) (in place) that lie inside a bone, or closer than ``margin`` [m]
    to it, onto its surface plus ``margin`` outwards (the bone in the frame's pose). Returns how
    many point-frames moved. Each frame is projected on its own: each bone in turn, then again
    for the points just moved, up to ``iterations`` passes; a point still moving after them is in a
    gap between two bones and moves along the sum of both pushes, half a step at a time (up to
    ``wedge_steps``), which takes it out sideways.

    Only points that may have come that close are queried. A point's distance to a bone changes by
    at most how far it moved in the bone's frame (the distance is 1-Lipschitz), so with a known
    distance ``d_ref`` at a known place (``rest_points`` (n, 3), world at rest, to begin with; then
    the last query, frames taken in order) a point that has moved less than ``d_ref - margin`` since
    is skipped (exactly; one that was inside or within the margin is always asked again, so a point
    inside a bone at rest and carried rigidly with it is pushed out), and the others search the
    bone's surface only as far as it can matter: a point inside is at most (move - d_ref) deep, so
    with no face within max(that, margin) the point is outside by more than the margin
    (``search`` [m]: one fixed radius instead). The same
    points move to the same places as querying every point at every pass (tested); the searches
    are the kinematic rung's time, and frame to frame most points move little against a bone.

    One launch of :func:`warpmuscle.kernels.sdf.project_out_frames` does the whole sweep (a thread
    per point, frames in order; a moved point's new place is float32, as every bone query, and
    every other point keeps its place exactly). ``counts``: a dict that
    gets "queries" added (bone queries made, the rest references' included); ``skip=False``:
    every point queried at every pass (the reference the skipping is tested against). ``cache_dir``
    and ``bones_key``: where and under what the rest references are kept (:func:`_rest_reference`)."""
    import warp as wp

    from .kernels.sdf import project_out_frames

    F, n, _ = points.shape
    if not surfaces or not n or not F:
        return 0
    bodies = list(surfaces)
    device = surfaces[bodies[0]][0].device
    ref_local, ref_d = _rest_reference(surfaces, bodies, rest_points, rest, cache_dir, bones_key)
    R = np.stack([np.broadcast_to(poses[b].R, (F, 3, 3)) for b in bodies], axis=1)
    t = np.stack([np.broadcast_to(poses[b].t, (F, 3)) for b in bodies], axis=1)

    def arr(x, dtype):
        return wp.array(np.ascontiguousarray(x, np.float32), dtype=dtype, device=device)

    pts = arr(points, wp.vec3)
    out = wp.zeros((F, n), dtype=int, device=device)
    nq = wp.zeros(n, dtype=int, device=device)
    wp.launch(project_out_frames, dim=n, device=device,
              inputs=[wp.array([surfaces[b][0].mesh.id for b in bodies], dtype=wp.uint64, device=device),
                      wp.array([0 if surfaces[b][1] else 1 for b in bodies], dtype=int, device=device),
                      wp.array([surfaces[b][0].deepest for b in bodies], dtype=float, device=device),
                      arr(R, wp.mat33), arr(t, wp.vec3), float(margin), int(iterations), int(wedge_steps),
                      0.0 if search is None else float(search), int(bool(skip)),
                      arr(ref_local, wp.vec3), arr(ref_d, float), pts],
              outputs=[out, nq])
    hit = out.numpy().astype(bool)
    points[hit] = pts.numpy()[hit]  # a point not moved keeps its float64 place exactly
    if counts is not None:
        counts["queries"] = counts.get("queries", 0) + int(nq.numpy().sum()) + len(bodies) * n
    return int(hit.sum())


# ============================================================================ shared pieces

def _contours(fib, surf):
    """Contour points (S arrays (F, m_k, 3)) and template centre (F, S, 3) on surfaces (F, V, 3)."""
    F = surf.shape[0]
    contours, centre = [], np.zeros((F, fib.n_slices, 3))
    for k in range(fib.n_slices):
        a, b = fib.contour_offsets[k], fib.contour_offsets[k + 1]
        pts = np.einsum("mc,fmcd->fmd", fib.contour_vertex_weights[a:b], surf[:, fib.contour_vertex_ids[a:b]])
        contours.append(pts)
        w = fib.centre_weights[a:b]
        centre[:, k] = np.einsum("m,fmd->fd", w, pts) / w.sum()
    return contours, centre


def _volume(surf, faces):
    """(F,) enclosed volume [m^3] of surfaces (F, V, 3)."""
    from .kernels.blend import surface_volumes

    return surface_volumes(surf, faces)


def _ok_status(label):
    return {"world": label, "status": "ok", "diverged": False, "step": None}


def _sweep_poses(scene, sweep, angles=None):
    sw = scene.sweeps[sweep]
    a = sw.angles if angles is None else angles
    return sw, a, scene.skeleton.poses(scene.sweep_q(sweep, a)), scene.skeleton.poses()


def _frames(setup, fib, label, sweep, sw, angles, *, nodes, contours, centre, origin, insertion, surf, volume,
            rest_volume, steps, settled, status, t0, stats, measured=None):
    from .simulate import SweepFrames

    F = len(angles)
    # the simulator's per-frame measures; a rung without dynamics has no residual or speed (zero),
    # and its bone clearance is not measured here (NaN)
    extra = {"residual": np.zeros(F), "residual_surface": np.zeros(F), "peak_speed": np.zeros(F),
             "clearance_surface": np.full(F, np.nan), "clearance_fibres": np.full(F, np.nan), **(measured or {})}
    return SweepFrames(**extra,
        muscle=setup.name, variant=label.split("/", 1)[1], sweep=sweep, joint=sw.joint, angles=np.asarray(angles),
        fibre_nodes=nodes, contour_points=contours, template_centre=centre, origin_centroid=origin,
        insertion_centroid=insertion, surface=surf, volume=volume, rest_volume=float(rest_volume),
        steps=np.asarray(steps, np.int64).reshape(F), settled=np.asarray(settled, bool).reshape(F), status=status,
        contact_bones=list(setup.reachable_bones), wall_time=time.perf_counter() - t0, stats=stats)


def _attachment_centroids(setup, fib, poses, rest):
    """Origin and insertion area centroids (F, 3): rigid with their bones, as in every rung."""
    v = fib.mesh.vertices
    out = []
    for ids, body in ((fib.origin, setup.origin_body), (fib.insertion, setup.insertion_body)):
        R, t = body_motion(poses, rest, body)
        out.append(np.einsum("fij,j->fi", R, v[ids].mean(axis=0)) + t)
    return out


# ============================================================================ the rungs

def kinematic_frames(scene, sweep, setup, fib, params, label, angles=None, cache_dir=None):
    """The ``kinematic`` rung of one muscle (no dynamics; see the module docstring). ``cache_dir``:
    where the rest references of the bone projection are kept (:func:`project_out`; the run's bone
    cache, ``sweep.bone_cache``), None: computed every call."""
    t0 = time.perf_counter()
    sw, angles, poses, rest = _sweep_poses(scene, sweep, angles)
    ctl = _controls(setup, fib, rest, scene.skeleton)
    motions = {b: body_motion(poses, rest, b) for b in {c[1] for c in ctl}}
    surf = blend_points(fib.mesh.vertices, fib.field.values, ctl, motions)
    S, n = fib.n_slices, fib.n_fibres
    node_u = np.repeat(np.asarray(fib.slice_values, float), n)
    nodes = blend_points(fib.fibre_nodes.reshape(-1, 3), node_u, ctl, motions)
    # attached vertices and the end slices' nodes stay exactly on their bones (as in `full`)
    free_v = np.ones(len(surf[0]), bool)
    free_v[fib.origin] = free_v[fib.insertion] = False
    bones = _bone_surfaces(scene, setup.reachable_bones)
    margin = float(params.contact_margin)
    sub = surf[:, free_v].copy()
    from .scene import _rest_bones_key

    keys = _rest_bones_key(scene) if cache_dir is not None else None
    moved = project_out(sub, fib.mesh.vertices[free_v], bones, poses, rest, margin, cache_dir=cache_dir,
                        bones_key=keys)
    surf[:, free_v] = sub
    inner = nodes[:, n:(S - 1) * n].copy()
    moved += project_out(inner, fib.fibre_nodes[1:S - 1].reshape(-1, 3), bones, poses, rest, margin,
                         cache_dir=cache_dir, bones_key=keys)
    nodes[:, n:(S - 1) * n] = inner
    nodes = nodes.reshape(len(angles), S, n, 3)
    contours, centre = _contours(fib, surf)
    o, i = _attachment_centroids(setup, fib, poses, rest)
    F = len(angles)
    return _frames(setup, fib, label, sweep, sw, angles, nodes=nodes, contours=contours, centre=centre, origin=o,
                   insertion=i, surf=surf, volume=_volume(surf, fib.mesh.faces),
                   rest_volume=fib.mesh.volume(), steps=np.zeros(F), settled=np.ones(F), status=_ok_status(label),
                   t0=t0, stats={"model": "kinematic", "blend_controls": [[u, b] for u, b in ctl],
                                 "projected_point_frames": moved})


def _resample(poly, n):
    """(F, n, 3): polylines (F, P, 3) resampled at ``n`` points evenly spaced in arc length."""
    seg = np.linalg.norm(np.diff(poly, axis=1), axis=2)
    s = np.concatenate([np.zeros((len(poly), 1)), np.cumsum(seg, axis=1)], axis=1)
    out = np.empty((len(poly), n, 3))
    for f in range(len(poly)):
        target = np.linspace(0.0, s[f, -1], n)
        for d in range(3):
            out[f, :, d] = np.interp(target, s[f], poly[f, :, d])
    return out


def _path_points(scene, setup, fib, poses, rest, o, i):
    """(F, P, 3) the muscle's model path and where it came from."""
    spec = scene.muscle(setup.name)
    if spec.path:
        return np.stack([poses[b].apply(np.asarray(p, float)[None])[:, 0] for b, p in spec.path], axis=1), "path"
    if spec.via_points:
        via = [poses[b].apply(np.asarray(p, float)[None])[:, 0] for b, p in spec.via_points]
        return np.stack([o, *via, i], axis=1), "via_points"
    # the automatic via-point line: 1/3 and 2/3 of the rest fibre-centroid path, in the nearer bone
    c = fib.fibre_nodes.mean(axis=1)
    c = np.concatenate([fib.mesh.vertices[fib.origin].mean(axis=0)[None], c,
                        fib.mesh.vertices[fib.insertion].mean(axis=0)[None]])
    pts = _resample(c[None], 4)[0, 1:3]
    via = []
    for p, body in zip(pts, (setup.origin_body, setup.insertion_body)):
        R, t = body_motion(poses, rest, body)
        via.append(np.einsum("fij,j->fi", R, p) + t)
    return np.stack([o, *via, i], axis=1), "automatic_via_points"


def path_frames(scene, sweep, setup, fib, params, label, angles=None):
    """The ``path`` rung of one muscle: every fibre is the model's path resampled at the S slices."""
    t0 = time.perf_counter()
    sw, angles, poses, rest = _sweep_poses(scene, sweep, angles)
    o, i = _attachment_centroids(setup, fib, poses, rest)
    poly, source = _path_points(scene, setup, fib, poses, rest, o, i)
    S, n, F = fib.n_slices, fib.n_fibres, len(angles)
    line = _resample(poly, S)  # (F, S, 3)
    nodes = np.repeat(line[:, :, None, :], n, axis=2)
    contours = [line[:, k][:, None, :].copy() for k in range(S)]
    return _frames(setup, fib, label, sweep, sw, angles, nodes=nodes, contours=contours, centre=line.copy(), origin=o,
                   insertion=i, surf=np.zeros((F, 0, 3)), volume=np.full(F, np.nan), rest_volume=np.nan,
                   steps=np.zeros(F), settled=np.ones(F), status=_ok_status(label), t0=t0,
                   stats={"model": "path", "path_source": source, "path_points": int(poly.shape[1])})


def _morph_weights(fib):
    """Per slice the (n_fibres, m_k) mean value coordinates of the template fibre points w.r.t. the
    slice's matched template polygon (what preprocessing morphed with, eq. 6)."""
    from .preprocess.morph import mean_value_coordinates

    out = []
    for k in range(fib.n_slices):
        a, b = fib.contour_offsets[k], fib.contour_offsets[k + 1]
        out.append(mean_value_coordinates(fib.contour_template_points[a:b], fib.template_positions[k]))
    return out


def remorph(fib, contours, weights=None) -> np.ndarray:
    """(F, S, n_fibres, 3) fibre nodes morphed into deformed contours (S arrays (F, m_k, 3))."""
    from .preprocess.morph import morph_points

    weights = weights or _morph_weights(fib)
    F = contours[0].shape[0]
    out = np.empty((F, fib.n_slices, fib.n_fibres, 3))
    for k, lam in enumerate(weights):
        for f in range(F):
            out[f, k] = morph_points(lam, contours[k][f])
    return out


def surface_frames(scene, sweep, worlds, settings, device=None, progress=None, angles=None) -> list:
    """The ``surface`` rung of ``worlds`` [(MuscleSetup, MuscleFibres, SimParams, label)], all in one
    batch: the surface mass-spring systems without fibres, fibres re-morphed per frame."""
    from .setup import build_scene_model, resolve_bones
    from .simulate import sweep_approach
    from .sim.sweep import poses_array, run_order, run_sweep

    t0 = time.perf_counter()
    tethered = [lab for _, _, p, lab in worlds if p.tether_stiffness > 0]
    if tethered:
        raise ParameterError(f"{', '.join(tethered)}: sim.tether_stiffness needs the full model (sim.model = "
                             "'full'); the surface rung has no tethers")
    sw, angles, poses, rest = _sweep_poses(scene, sweep, angles)
    model, order = build_scene_model(resolve_bones(scene), [(s, None, p, lab) for s, _, p, lab in worlds],
                                     device=device)
    run = run_order(angles, settings)  # settings.direction
    frames = poses_array(poses, order)[run]
    app = sweep_approach(scene, sweep, settings, angles[run])
    approach = poses_array(scene.skeleton.poses(scene.sweep_q(sweep, app)), order)
    res = run_sweep(model, frames, settings, approach_poses=approach, angles=angles[run],
                    progress=progress).reordered(np.argsort(run))
    out = []
    for w, (setup, fib, _, label) in enumerate(worlds):
        surf = res.world(model, w).astype(np.float64)
        contours, centre = _contours(fib, surf)
        nodes = remorph(fib, contours)
        o, i = _attachment_centroids(setup, fib, poses, rest)
        out.append(_frames(setup, fib, label, sweep, sw, angles, nodes=nodes, contours=contours, centre=centre,
                           origin=o, insertion=i, surf=surf, volume=res.volume[:, w],
                           rest_volume=float(res.rest_volume[w]), steps=res.world_steps[:, w],
                           settled=res.settled[:, w] if np.ndim(res.settled) == 2 else res.settled,
                           status=res.status[w], t0=t0,
                           measured={"residual": res.residual[:, w], "residual_surface": res.residual_surface[:, w],
                                     "peak_speed": res.peak_speed[:, w], "clearance_surface": res.clearance[:, w, 0],
                                     "clearance_fibres": res.clearance[:, w, 1]},
                           stats={"model": "surface",
                                  "particles": int(model.particle_world_start[w + 1] - model.particle_world_start[w]),
                                  "springs": int(model.spring_world_start[w + 1] - model.spring_world_start[w]),
                                  "worlds_in_batch": model.world_count, "batch_wall_time_s": res.wall_time}))
    return out


def _full_frames(scene, sweep, worlds, settings, device=None, progress=None):
    """``full`` for ``worlds`` through :func:`warpmuscle.simulate.simulate_sweep` (one batch)."""
    from .simulate import simulate_sweep

    out = []
    for setup, fib, p, label in worlds:
        v = label.split("/", 1)[1]
        out += simulate_sweep(scene, sweep, {setup.name: fib}, {v: dataclasses.replace(p, model="full")}, settings,
                              device=device, progress=progress)
    return out


# ============================================================================ auto

def probe_angles(angles, frames: int = PROBE_FRAMES) -> np.ndarray:
    """At most ``frames`` of the sweep's angles, evenly thinned, both ends kept."""
    a = np.asarray(angles, float)
    if len(a) <= frames:
        return a.copy()
    return a[np.unique(np.round(np.linspace(0, len(a) - 1, frames)).astype(int))]


def fibre_moment_arm(fr, degree: int = 4) -> np.ndarray:
    """(F,) the fibres' mean moment arm [m] (finite differences of each fibre's length along the
    sweep, each fitted by a degree-``degree`` polynomial, as the study's ``fd_poly``; OpenSim sign)."""
    from .lines import moment_arm_fd, smooth_poly

    L = np.linalg.norm(np.diff(fr.fibre_nodes, axis=1), axis=3).sum(axis=1)  # (F, n_fibres)
    ma = smooth_poly(moment_arm_fd(L, fr.angles), fr.angles, degree)
    return ma.mean(axis=1)


def auto_choose(scene, sweep, setup, fib, params, label, tolerance_cm, settings, device=None):
    """(rung, probe record): the cheapest rung whose fibres' mean moment arm is within
    ``tolerance_cm`` (RMS over the probe's frames) of ``full`` on the coarse probe sweep."""
    t0 = time.perf_counter()
    angles = probe_angles(scene.sweeps[sweep].angles)
    probe = _probe_scene(scene, sweep, angles)
    lab = label.split("/", 1)[0] + "/probe"
    ref = _full_frames(probe, sweep, [(setup, fib, params, lab)], settings, device=device)[0]
    errors, timings = {}, {"full": ref.wall_time}
    ma_ref = fibre_moment_arm(ref)
    choice = "full"
    for rung in RUNGS[:-1]:
        fr = _one(probe, sweep, rung, setup, fib, params, lab, settings, device)
        timings[rung] = fr.wall_time
        err = float(np.sqrt(np.mean((fibre_moment_arm(fr) - ma_ref) ** 2)) * 100.0)
        errors[rung] = err
        if err <= tolerance_cm and not ref.status["diverged"]:
            choice = rung
            break
    errors["full"] = 0.0
    return choice, {"tolerance_cm": float(tolerance_cm), "probe_angles_deg": np.rad2deg(angles).round(6).tolist(),
                    "error_cm": errors, "probe_wall_s": timings, "probe_total_s": time.perf_counter() - t0,
                    "measure": "RMS over the probe's frames of the fibres' mean fd_poly moment arm against full"}


def _probe_scene(scene, sweep, angles):
    """The scene with sweep ``sweep`` thinned to ``angles`` (meshes and caches shared)."""
    sw = scene.sweeps[sweep]
    sweeps = {**scene.sweeps, sweep: dataclasses.replace(sw, angles=np.asarray(angles, float))}
    return dataclasses.replace(scene, sweeps=sweeps)


def _one(scene, sweep, rung, setup, fib, params, label, settings, device=None, progress=None):
    if rung == "path":
        return path_frames(scene, sweep, setup, fib, params, label)
    if rung == "kinematic":
        return kinematic_frames(scene, sweep, setup, fib, params, label, cache_dir=settings.bone_cache)
    if rung == "surface":
        return surface_frames(scene, sweep, [(setup, fib, params, label)], settings, device, progress)[0]
    return _full_frames(scene, sweep, [(setup, fib, params, label)], settings, device, progress)[0]


# ============================================================================ the dispatch

def simulate_rungs(scene, sweep, worlds, settings, device=None, progress=None):
    """Split ``worlds`` [(MuscleSetup, MuscleFibres, SimParams, label)] by rung: returns (the ``full``
    worlds, for :func:`warpmuscle.simulate.simulate_sweep` to batch as before, and the SweepFrames of
    every other world). ``auto`` worlds are resolved here (probe, then their chosen rung)."""
    full, groups, autos = [], {r: [] for r in RUNGS[:-1]}, []
    for p in {id(w[2]): w[2] for w in worlds}.values():
        for m in parse_model(getattr(p, "model", "full"))[1]:
            if m not in scene.muscles:
                raise ParameterError(f"sim.model names muscle '{m}', which scene '{scene.name}' does not have"
                                     f"{suggest(m, scene.muscles)}")
    for w in worlds:
        rung, tol = rung_of(w[2], w[0].name)
        if rung == "full":
            full.append(w)
        elif rung == "auto":
            autos.append((w, tol))
        else:
            groups[rung].append(w)
    if not autos and not any(groups.values()):
        return full, []
    out = []
    for w in groups["path"]:
        out.append(path_frames(scene, sweep, *w))
    for w in groups["kinematic"]:
        out.append(kinematic_frames(scene, sweep, *w, cache_dir=settings.bone_cache))
    if groups["surface"]:
        out += surface_frames(scene, sweep, groups["surface"], settings, device=device, progress=progress)
    for w, tol in autos:
        choice, record = auto_choose(scene, sweep, *w, tol, settings, device=device)
        fr = _one(scene, sweep, choice, *w, settings, device, progress)
        fr.stats = {**fr.stats, "model": choice, "model_requested": f"auto:{tol:g}", "model_probe": record}
        fr.wall_time += record["probe_total_s"]
        out.append(fr)
    return full, out


def summary(frames: dict) -> str:
    """One line per muscle-sweep not simulated with ``full`` or chosen by ``auto`` (for the run's
    printed summary); "" when every world ran ``full`` as asked. ``frames``: {(muscle, sweep): SweepFrames}."""
    out = []
    for (m, sw), fr in frames.items():
        model = fr.stats.get("model", "full")
        probe = fr.stats.get("model_probe")
        if probe:
            errs = ", ".join(f"{r} {e:.2f}" for r, e in probe["error_cm"].items() if r != "full")
            out.append(f"  {m}/{sw}: auto chose {model} (tolerance {probe['tolerance_cm']:g} cm; probe error against "
                       f"full over {len(probe['probe_angles_deg'])} frames, cm: {errs})")
        elif model != "full":
            out.append(f"  {m}/{sw}: {model}")
    return ("fibre models (docs/ladder.md):\n" + "\n".join(out)) if out else ""


# ============================================================================ warm start of `full`

def joint_controls(setup, fib, rest, skeleton, width: float | None = None):
    """Blend controls [(field value, body)] that hand a muscle from one bone of its chain to the next
    only near the joint between them: at the field value ``u_j`` of the surface point nearest the
    joint, from ``u_j - width`` (the proximal body) to ``u_j + width`` (the distal one); away from
    its joints a muscle moves with its bone (the warm start's prediction)."""
    width = WARM_WIDTH if width is None else width
    u = fib.field.values
    u0, u1 = float(fib.slice_values[0]), float(fib.slice_values[-1])
    if setup.origin_body == setup.insertion_body:
        return [(u0, setup.origin_body), (u1, setup.insertion_body)]
    chain = _chain(skeleton, setup.origin_body, setup.insertion_body)
    v = fib.mesh.vertices
    ctl = [(u0, chain[0])]
    for x, y in zip(chain[:-1], chain[1:]):
        uj = float(u[np.argmin(np.linalg.norm(v - _joint_point(skeleton, rest, x, y), axis=1))])
        lo, hi = max(uj - width, ctl[-1][0] + 1e-6), min(uj + width, u1 - 1e-6)
        if lo < hi:
            ctl += [(lo, x), (hi, y)]
    ctl.append((u1, chain[-1]))
    return ctl


WARM_WIDTH = 0.1  #: half-width (in field value, 0 at the origin, 1 at the insertion) of the hand-over at a joint


def predicted_positions(scene, sweep: str, worlds: list, model, angles) -> np.ndarray:
    """(len(angles), particle_count, 3) float32 [m]: where a kinematic blend (:func:`blend_points`
    with the joint-local controls of :func:`joint_controls`; measured on the default scene it
    predicts knee muscles better than the ``kinematic`` rung's controls: biceps short head 14.8k
    substeps over its sweep against 22.6k) puts every particle of ``model`` at each of the sweep's ``angles``,
    starting from the model's rest positions at ``angles[0]`` (the pose the model was built in).
    ``worlds`` are the model's worlds in order, ``(MuscleSetup, MuscleFibres, params, label)``.
    The full model's sweep carries its particles along the differences as the bones move (a warm
    start; :func:`warpmuscle.sim.sweep.run_sweep`)."""
    angles = np.asarray(angles, float)
    poses = scene.skeleton.poses(scene.sweep_q(sweep, angles))
    q0 = model.particle_q0.numpy().astype(np.float64)
    out = np.broadcast_to(q0.astype(np.float32), (len(angles),) + q0.shape).copy()
    for w, (setup, fib, _, _) in enumerate(worlds):
        a = int(model.particle_world_start[w])
        nv = int(model.surface_count[w])
        ctl = joint_controls(setup, fib, poses, scene.skeleton)
        motions = {b: body_motion(poses, poses, b) for b in {c[1] for c in ctl}}
        values = [np.asarray(fib.field.values, float)]
        n_nodes = fib.n_slices * fib.n_fibres if fib is not None else 0
        if n_nodes:
            values.append(np.repeat(np.asarray(fib.slice_values, float), fib.n_fibres))
        u = np.concatenate(values)
        out[:, a:a + nv + n_nodes] = blend_points(q0[a:a + nv + n_nodes], u, ctl, motions).astype(np.float32)
    return out
