"""The improved adaptive action line (``adaptive_<T>deg``): the thesis's angle rules, every via point
on the bone whose surface is nearest when it is made.

The thesis's rules (Section 4.3: merge a nearly straight or folded via point with its neighbour into
their midpoint; split a via point whose angle moved more than ``T`` from its starting angle into the
midpoints of its two segments) are kept. What changes, and why (measured on the default scene's
sartorius, hip flexion: with the thesis's choices points out to 0.97 of the length ride on the
pelvis and the line grows from 57 to 132 cm while the fibres shorten):

- **Bones by proximity.** Every via point, whether a starting point, a merged point or a split
  child, is fixed in the bone whose surface is nearest at the pose it is made (among the muscle's
  ``MuscleFrames.bones``), the fix the thesis names in Section 7. The thesis gives starting points
  by half arc length, a merged point the origin-side point's bone, split children the parent's.
- **Symmetric merges.** The rule that fires first is the one violated most (largest excess over
  the straight / folded limit, then over the threshold), not the first from the origin; a merged
  point pairs with the neighbour nearer to merging itself (the straighter one), then the nearer
  one. Reversing the line's direction changes nothing.
- **From the rest pose.** The via points start as the rest fibre-centroid points and the merge rule
  runs at every step of the approach from the rest angle to the first frame (``approach_step_deg``),
  so no burst of merges waiting since the rest pose lands in one frame. Splits wait for the
  simulated frames: they add detail from the muscle's shape, which only the frames know (splitting
  in the approach, with bones alone, multiplied the piriformis's via points to 971 at 1 deg).
- **Re-projection** (``AdaptiveSettings.reproject``, default on): each frame, before the rules,
  every via point moves onto that frame's fibre-centroid line, keeping its bone and its place in
  the topology: by default to the same place between the same two slice centroids as on the last
  frame (``reproject_along = "slices"``), or to its nearest point (``"nearest"``, never before its
  predecessor along the line: :func:`~.geometry.project_in_order`); points made by a rule at a frame
  are placed on that line too (projected midpoints), so they do not slide onto it at the next frame.
- **Following the fibre-centroid line** (``AdaptiveSettings.follow_within_mm``, default 1 mm): after
  the angle rules at each frame, a segment whose stretch of the fibre-centroid line strays more
  than the tolerance from it gets a via point at that stretch's farthest centroid point
  (:func:`follow_line`), so merges cannot cut a smooth bend away point by point (they cut the
  iliacus's wrap over the pelvic brim by 10.5 mm). With re-projection along the slices (now the
  default) this met the goal of issue 12 on 12 of 15 default-scene pairs at every threshold.
- **Straight within the threshold** (``AdaptiveSettings.straight_within_threshold``): a via point
  is merged as nearly straight when it bends by less than min(5 deg, T), not the thesis's fixed 5
  deg: under 5 deg the thesis's split and merge rules undo each other, and the line cannot keep the
  bends between T and 5 deg.
- **Merge at the neighbour** (``AdaptiveSettings.merge_to_neighbour``): the merged point goes to the
  neighbour's place (the nearly straight point is dropped), not to the pair's midpoint, which moved
  the neighbour off a bend it held (the biceps femoris's last via point near its insertion).
- **Continuous length for finite differences.** Each step's length change is taken with the
  topology before that step's rules (``ActionLine.fd_lengths``), so a merge or split adds no jump
  to the FD moment arm; the fixed-topology method uses each frame's post-rule points.
"""

from __future__ import annotations

import numpy as np

from ..errors import ParameterError
from .adaptive import AdaptiveResult, AdaptiveSettings, padded_carriers, via_point_angles
from .constants import adaptive_line_name
from .curves import ActionLine
from .geometry import (closest_parameters, closest_points_on_polyline, cross3, norm3, points_at_parameters,
                       polyline_lengths, project_in_order)
from .inputs import Kinematics, MuscleFrames

__all__ = ["apply_improved_rules", "adaptive_lines", "follow_line"]


def follow_line(line, world, body, start, tol, nearest, max_via_points):
    """Via points ``world`` (n, 3) on polyline ``line`` (P, 3) (whose ends are the line's origin and
    insertion), with vertices of ``line`` added until no segment of the line they make strays more
    than ``tol`` [m] from the stretch of ``line`` it spans: each time the farthest vertex of the
    stretch being looked at (a Douglas-Peucker refinement of ``line`` that keeps every existing
    point). A new point goes in the bone ``nearest`` gives and takes its angle now as its starting
    angle. Returns (world, body, start, number added); at most ``max_via_points`` via points."""
    line = np.asarray(line, float)
    world = np.asarray(world, float).reshape(-1, 3)
    P = len(line)
    pts = [line[0], *world, line[-1]]
    u = [0.0, *closest_parameters(line, world), P - 1.0]
    src = [-1, *range(len(world)), -1]  # index into world; -1: an end or a new point
    k = added = 0
    while k < len(pts) - 1 and len(pts) - 2 < max_via_points:
        ids = np.arange(int(np.floor(u[k])) + 1, int(np.ceil(u[k + 1])))
        if len(ids):
            a, d = pts[k], pts[k + 1] - pts[k]
            w = np.clip((line[ids] - a) @ d / max(float(d @ d), 1e-24), 0.0, 1.0)
            dist = norm3(line[ids] - (a + w[:, None] * d))
            m = int(np.argmax(dist))
            if dist[m] > tol:
                pts.insert(k + 1, line[ids[m]])
                u.insert(k + 1, float(ids[m]))
                src.insert(k + 1, -1)
                added += 1
                continue  # look at the first half again
        k += 1
    if not added:
        return world, body, start, 0
    vw = np.asarray(pts[1:-1], float)
    idx = np.asarray(src[1:-1], int)
    new = idx < 0
    nb = np.empty(len(vw), int)
    nb[~new] = np.asarray(body, int)[idx[~new]]
    nb[new] = nearest(vw[new])
    ns = via_point_angles(line[0], vw, line[-1])
    ns[~new] = np.asarray(start, float)[idx[~new]]
    return vw, nb, ns, added


def apply_improved_rules(world, body, start, origin, insertion, threshold, nearest, *,
                         merge_below=np.deg2rad(5.0), merge_above=np.deg2rad(175.0), max_via_points=1000,
                         max_ops=10000, project=None, split=True, merge_to_neighbour=False):
    """Apply the improved adaptive line's rules at one pose until none applies.

    Each step recomputes all angles. If a via point is nearly straight or folded (angle over
    ``merge_above`` or under ``merge_below``, and at least two via points), the one with the largest
    excess is merged into their midpoint with the via-point neighbour nearer to merging itself (larger
    excess; at equal excess the nearer one); otherwise, if a via
    point's angle differs from its starting angle by more than ``threshold``, the one with the
    largest excess is replaced by the midpoints of its two segments. Every new via point goes in
    the bone ``nearest`` gives for it and takes its angle now as its starting angle. A point made
    at this pose takes part in no further rule at this pose (it waits for the next pose), so each
    call applies at most one rule per via point and cannot undo its own splits (with ``project``
    a split's children can lie straight on the line); steps stop when no rule applies or at the
    caps (``blown_up``).

    Parameters
    ----------
    world : (n, 3) float
        Via points [m], origin to insertion.
    body : (n,) int
        Bone of each via point.
    start : (n,) float
        Starting angles [rad].
    origin, insertion : (3,) float
        Fixed ends [m].
    threshold : float
        Split threshold [rad].
    nearest : callable
        ``(k, 3) world points -> (k,) int`` bone of the nearest surface at this pose.
    project : callable, optional
        ``(k, 3) -> (k, 3)``: where new via points go instead of the midpoints (the re-projection onto
        the fibre-centroid line, so that a new point does not slide onto it at the next frame).
    merge_to_neighbour : bool
        A merged pair becomes one point at the neighbour's place (the nearly straight point is
        dropped) instead of at their midpoint; it is made anew there (nearest bone, starting angle).

    Returns
    -------
    dict
        ``world``, ``body``, ``start`` (new arrays), ``merges``, ``splits``, ``ops``, ``blown_up``.
    """
    world = np.asarray(world, float).reshape(-1, 3).copy()
    body = np.asarray(body, int).copy()
    start = np.asarray(start, float).copy()
    merges = splits = ops = 0
    blown = False
    fresh = np.zeros(len(world), bool)  # made at this pose: left alone until the next one
    while True:
        n = len(world)
        ang = via_point_angles(origin, world, insertion)
        excess_m = np.maximum(merge_below - ang, ang - merge_above)
        ok = ~fresh
        # a merge needs a via-point neighbour that is not fresh either
        has_pair = np.zeros(n, bool)
        if n >= 2:
            has_pair[:-1] |= ok[1:]
            has_pair[1:] |= ok[:-1]
        straight = (excess_m > 0) & ok & has_pair
        excess_s = np.abs(ang - start) - threshold
        changed = (excess_s > 0) & ok & split
        if not (straight.any() or changed.any()):
            break
        if ops >= max_ops:
            blown = True
            break
        if straight.any():
            i = int(np.argmax(np.where(straight, excess_m, -np.inf)))
            if i == 0 or not ok[i - 1]:
                j = i + 1
            elif i == n - 1 or not ok[i + 1]:
                j = i - 1
            else:  # the neighbour nearer to merging itself, then the nearer one
                ep, en = excess_m[i - 1], excess_m[i + 1]
                if ep != en:
                    j = i - 1 if ep > en else i + 1
                else:
                    dp, dn = np.linalg.norm(world[i] - world[i - 1]), np.linalg.norm(world[i + 1] - world[i])
                    j = i - 1 if dp <= dn else i + 1
            a, b = min(i, j), max(i, j)
            new = world[j].copy() if merge_to_neighbour else 0.5 * (world[a] + world[b])
            if project is not None:
                new = project(new[None])[0]
            nb = int(nearest(new[None])[0])
            world = np.concatenate([world[:a], new[None], world[b + 1:]])
            body = np.concatenate([body[:a], [nb], body[b + 1:]])
            start = np.concatenate([start[:a], [via_point_angles(origin, world, insertion)[a]], start[b + 1:]])
            fresh = np.concatenate([fresh[:a], [True], fresh[b + 1:]])
            merges += 1
        else:
            if n + 1 > max_via_points:
                blown = True
                break
            i = int(np.argmax(np.where(changed, excess_s, -np.inf)))
            prev = origin if i == 0 else world[i - 1]
            nxt = insertion if i == n - 1 else world[i + 1]
            m = np.stack([0.5 * (prev + world[i]), 0.5 * (world[i] + nxt)])
            if project is not None:
                m = project(m)
            nb = np.asarray(nearest(m), int)
            world = np.concatenate([world[:i], m, world[i + 1:]])
            body = np.concatenate([body[:i], nb, body[i + 1:]])
            na = via_point_angles(origin, world, insertion)
            start = np.concatenate([start[:i], na[i:i + 2], start[i + 1:]])
            fresh = np.concatenate([fresh[:i], [True, True], fresh[i + 1:]])
            splits += 1
        ops += 1
    return dict(world=world, body=body, start=start, merges=merges, splits=splits, ops=ops, blown_up=blown)


def _schedule(kin: Kinematics, settings: AdaptiveSettings):
    """Joint values of every step (K,) and the frame each one is (-1 for approach / intermediate steps)."""
    step = np.deg2rad(settings.approach_step_deg)
    ang, frame = [], []

    def between(a, b):
        n = int(np.ceil(abs(b - a) / step - 1e-9))
        for k in range(1, n):
            ang.append(a + (b - a) * k / n)
            frame.append(-1)

    if settings.from_rest:
        between(float(kin.rest_angle), float(kin.angles[0]))
    for f, a in enumerate(kin.angles):
        if f > 0 and settings.substep:
            between(float(kin.angles[f - 1]), float(a))
        ang.append(float(a))
        frame.append(f)
    return np.array(ang), np.array(frame)


def adaptive_lines(kin: Kinematics, muscle: MuscleFrames, settings: AdaptiveSettings = AdaptiveSettings()
                   ) -> AdaptiveResult:
    """Run the improved adaptive line (module docstring) for every threshold in one pass.

    Needs ``muscle.bones``. All thresholds' via points move with their bones in one batch per step
    and their angles are tested in one batch; only thresholds where a rule fires go through
    :func:`apply_improved_rules`.

    Returns
    -------
    AdaptiveResult
        Lines ``adaptive_<T>deg`` whose ``info`` holds ``threshold_deg``, ``via_point_count`` (F,),
        ``blown_up``, ``blowup_frame``, ``reprojected``; ``fd_lengths`` is the topology-continuous
        length.
    """
    if not muscle.bones:
        raise ParameterError(f"muscle '{muscle.name}': the improved adaptive line needs the muscle's bones "
                             "(MuscleFrames.bones = {body: (vertices, faces)}); adaptive_lines_thesis does not")
    T = np.asarray(settings.thresholds_deg, float)
    nT, F = len(T), kin.frames
    names = muscle.body_names
    surf, col = muscle.bone_surfaces()
    sched, frame_of = _schedule(kin, settings)
    K = len(sched)
    poses = kin.poses_at(sched)
    R, t = kin._stack(poses, names)  # (nb, K, 3, 3), (nb, K, 3)
    Rs, ts = R[col], t[col]
    Rr, tr = kin.rest_stack(names)
    # the ends: the simulated centroids at frames, carried rigidly from rest in between
    oloc = (muscle.rest_origin_centroid - tr[0]) @ Rr[0]
    iloc = (muscle.rest_insertion_centroid - tr[1]) @ Rr[1]
    O = np.einsum("kij,j->ki", R[0], oloc) + t[0]
    I = np.einsum("kij,j->ki", R[1], iloc) + t[1]
    isf = frame_of >= 0
    O[isf], I[isf] = muscle.origin_centroid[frame_of[isf]], muscle.insertion_centroid[frame_of[isf]]
    centroid = muscle.fibre_nodes.mean(axis=2)  # (F, S, 3)

    def nearest_at(Rb, tb):
        return lambda p: col[surf.nearest(p, Rb, tb)]

    if settings.from_rest:
        v0 = muscle.rest_fibre_nodes.mean(axis=1)[1:-1]
        O0, I0, R0, t0 = muscle.rest_origin_centroid, muscle.rest_insertion_centroid, Rr, tr
    else:
        k0 = int(np.flatnonzero(frame_of == 0)[0])
        v0 = centroid[0, 1:-1]
        O0, I0, R0, t0 = O[k0], I[k0], R[:, k0], t[:, k0]
    b0 = nearest_at(R0[col], t0[col])(v0) if len(v0) else np.zeros(0, int)
    loc0 = np.einsum("nji,nj->ni", R0[b0], v0 - t0[b0]) if len(v0) else np.zeros((0, 3))
    ang0 = via_point_angles(O0, v0, I0)
    L0 = polyline_lengths(np.concatenate([O0[None], v0, I0[None]]))
    st = [dict(local=loc0.copy(), body=b0.copy(), start=ang0.copy(), world=None, frozen=False) for _ in range(nT)]
    lo, hi = np.deg2rad(settings.merge_below_deg), np.deg2rad(settings.merge_above_deg)
    thr = np.deg2rad(T)
    # the nearly-straight limit of each threshold (straight_within_threshold: bends over T are kept)
    his = np.maximum(hi, np.pi - thr) if settings.straight_within_threshold else np.full(nT, hi)
    count = np.zeros((nT, F), int)
    merges = np.zeros((nT, F), int)
    splits = np.zeros((nT, F), int)
    blown = np.zeros(nT, bool)
    blow_frame = np.full(nT, -1)
    post = np.full(nT, L0)
    cont = np.full(nT, L0)  # topology-continuous length
    rec_w, rec_b = [[None] * F for _ in range(nT)], [[None] * F for _ in range(nT)]
    rec_c = np.zeros((nT, F))
    pend_m, pend_s = np.zeros(nT, int), np.zeros(nT, int)
    for k in range(K):
        f = int(frame_of[k])
        sizes = [len(s["local"]) for s in st]
        tot = sum(sizes)
        loc = np.concatenate([s["local"] for s in st]) if tot else np.zeros((0, 3))
        bod = np.concatenate([s["body"] for s in st]).astype(int) if tot else np.zeros(0, int)
        W = np.einsum("nij,nj->ni", R[bod, k], loc) + t[bod, k]
        project = None
        parts = np.split(W, np.cumsum(sizes)[:-1])
        line = None
        if settings.reproject and f >= 0:
            line = np.concatenate([O[k][None], centroid[f, 1:-1], I[k][None]])
            project = lambda q, line=line: closest_points_on_polyline(line, q)
            if tot:
                along = settings.reproject_along == "slices"
                parts = [points_at_parameters(line, s["u"]) if along and s.get("u") is not None and len(s["u"]) == len(w)
                         else project_in_order(line, w) for s, w in zip(st, parts)]
                W = np.concatenate(parts)
                loc = np.einsum("nji,nj->ni", R[bod, k], W - t[bod, k])
        lparts = np.split(loc, np.cumsum(sizes)[:-1])
        for s, w, lc in zip(st, parts, lparts):
            s["world"], s["local"] = w, lc
        pre = np.array([polyline_lengths(np.concatenate([O[k][None], w, I[k][None]])) for w in parts])
        cont += pre - post
        post = pre.copy()
        if settings.from_rest or f > 0 or settings.adapt_first_frame:
            P = np.concatenate([np.concatenate([O[k][None], w, I[k][None]]) for w in parts])
            inner = np.concatenate([np.arange(1, n + 1) + o for n, o in
                                    zip(sizes, np.cumsum([0] + [n + 2 for n in sizes[:-1]]))]).astype(int)
            a, b = P[inner - 1] - P[inner], P[inner + 1] - P[inner]
            ang = np.arctan2(norm3(cross3(a, b)), (a * b).sum(-1))
            ang = np.where((norm3(a) < 1e-14) | (norm3(b) < 1e-14), np.pi, ang)
            start = np.concatenate([s["start"] for s in st]) if tot else np.zeros(0)
            owner = np.repeat(np.arange(nT), sizes)
            n_of = np.asarray(sizes)[owner]
            fire = (((ang < lo) | (ang > his[owner])) & (n_of >= 2)) | ((np.abs(ang - start) > thr[owner]) & (f >= 0))
            near = nearest_at(Rs[:, k], ts[:, k])
            for j in np.unique(owner[fire]):
                s = st[j]
                if s["frozen"]:
                    continue
                out = apply_improved_rules(s["world"], s["body"], s["start"], O[k], I[k], thr[j], near,
                                           merge_below=lo, merge_above=his[j], max_via_points=settings.max_via_points,
                                           max_ops=settings.max_ops_per_frame, project=project, split=f >= 0,
                                           merge_to_neighbour=settings.merge_to_neighbour)
                s["world"], s["body"], s["start"] = out["world"], out["body"], out["start"]
                s["local"] = (np.einsum("nji,nj->ni", R[s["body"], k], s["world"] - t[s["body"], k])
                              if len(s["world"]) else np.zeros((0, 3)))
                post[j] = polyline_lengths(np.concatenate([O[k][None], s["world"], I[k][None]]))
                pend_m[j] += out["merges"]
                pend_s[j] += out["splits"]
                if out["blown_up"]:
                    s["frozen"], blown[j] = True, True
                    if blow_frame[j] < 0:
                        blow_frame[j] = max(f, 0)
        if line is not None and settings.follow_within_mm > 0:
            near = nearest_at(Rs[:, k], ts[:, k])
            for j, s in enumerate(st):
                if s["frozen"]:
                    continue
                w, b, a0, added = follow_line(line, s["world"], s["body"], s["start"], 1e-3 * settings.follow_within_mm,
                                              near, settings.max_via_points)
                if added:
                    s["world"], s["body"], s["start"] = w, b, a0
                    s["local"] = np.einsum("nji,nj->ni", R[b, k], w - t[b, k])
                    post[j] = polyline_lengths(np.concatenate([O[k][None], w, I[k][None]]))
                    pend_s[j] += added
        if line is not None and settings.reproject_along == "slices":
            for s in st:  # each point's place between two slice centroids, for the next frame
                s["u"] = closest_parameters(line, s["world"])
        if f >= 0:
            for j, s in enumerate(st):
                count[j, f] = len(s["world"])
                rec_w[j][f] = np.concatenate([O[k][None], s["world"], I[k][None]])
                rec_b[j][f] = np.concatenate([[0], s["body"], [1]]).astype(int)
            rec_c[:, f] = cont
            merges[:, f], splits[:, f] = pend_m, pend_s
            pend_m[:], pend_s[:] = 0, 0

    lines = {}
    for j in range(nT):
        car, cb = padded_carriers(rec_w[j], rec_b[j])
        name = adaptive_line_name(T[j])
        ln = ActionLine(name, car, cb, list(names),
                        info={"threshold_deg": float(T[j]), "thesis": False, "via_point_count": count[j].copy(),
                              "blown_up": bool(blown[j]), "blowup_frame": int(blow_frame[j]),
                              "reprojected": bool(settings.reproject), "merges": merges[j].copy(),
                              "splits": splits[j].copy()})
        # continuous length: equal to the line's length at frame 0, then the topology-safe increments
        ln.fd_lengths = (rec_c[j] - rec_c[j, 0] + ln.lengths[0, 0])[:, None]
        lines[name] = ln
    return AdaptiveResult(T, lines, count, merges, splits, blown, blow_frame)
