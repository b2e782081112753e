"""The thesis's adaptive action line (thesis 4.3, 6.1.2): via points merged and split by angle rules.

:func:`adaptive_lines_thesis` keeps the thesis's rules exactly (lines ``adaptive_thesis_<T>deg``);
its choices where the thesis is silent (starting bones by half arc length, a merged point on the
origin-side point's bone, rules from frame 1 on) are what make it fail on long muscles: on the
default scene's sartorius (hip) points out to 0.97 of the length ride on the pelvis and the moment
arm has the wrong sign. :mod:`.improved` gives every via point the nearest bone instead
(``adaptive_<T>deg``). :class:`AdaptiveSettings` serves both.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import ParameterError
from .constants import DEFAULT_THRESHOLDS_DEG, adaptive_line_name
from .curves import ActionLine
from .geometry import _to_local, arc_fractions, cross3, norm3
from .inputs import Kinematics, MuscleFrames

__all__ = ["AdaptiveSettings", "AdaptiveResult", "via_point_angles", "apply_adaptive_rules",
           "adaptive_lines_thesis"]


@dataclass(frozen=True)
class AdaptiveSettings:
    """Rules of the adaptive action line (thesis 4.3 and 6.1.2).

    Attributes
    ----------
    thresholds_deg : tuple of float
        Split thresholds T [deg]: a via point whose angle moved by more than T from its starting
        angle is split.
    merge_below_deg, merge_above_deg : float
        A via point whose angle is under / over these [deg] (nearly folded / nearly straight) is
        merged with its neighbour (thesis: 5 and 175; 0 and 180 switch merging off).
    max_via_points : int
        A split that would exceed this many via points is refused; the threshold is flagged as
        blown up and its topology frozen from then on (its via points keep moving with their bones).
    max_ops_per_frame : int
        Rule applications allowed per frame before the threshold is flagged and frozen the same way.
    adapt_first_frame : bool
        Apply the rules at the first frame too (default False: the line starts as built).
    merge_restores_split : bool
        When the two via points made by one split are merged with each other (and neither has been
        changed since), restore the split via point exactly (its bone and body-frame position,
        with a new starting angle) instead of placing the midpoint of the two. Default False (the
        thesis' midpoint rule, which regains the via-point count and bone but puts the point at
        ``(A + 2p + B) / 4`` for a split point ``p`` between neighbours ``A`` and ``B``). Thesis line only.

    The improved line (:func:`~.improved.adaptive_lines`) also reads:

    reproject : bool
        Move every via point, each frame before the rules, to its nearest point on that frame's
        fibre-centroid line (keeping its bone and its place in the topology), and put new via points
        on it. Default True: on the default scene it meets the goal of issue 12 on 11 of 15
        muscle-joint pairs at 1 deg, against none without it (docs/action_lines.md).
    reproject_along : str
        How a re-projected via point finds its place on the next frame's fibre-centroid line:
        ``"slices"`` (default): the same place between the same two fibre-centroid points (slice
        centroids) as on the last frame, so it moves with the muscle, not along the line;
        ``"nearest"``: the nearest point to where its bone carried it. The length change over a step
        is taken with the topology before it, so a point that slides along the line while the
        muscle moves (``"nearest"``) adds its slide to the moment arm: on the default scene's
        iliacus at 1 deg 1.61 cm RMS against the fibres with ``"nearest"``, 0.38 with ``"slices"``
        (with ``follow_within_mm`` = 1; docs/action_lines.md).
    from_rest : bool
        Start at the rest pose (the via points are the rest fibre-centroid points) and run the merge
        rule through the approach from the rest angle to the first frame's angle in steps of at most
        ``approach_step_deg`` (default True; splits wait for the simulated frames); False starts at
        frame 0 like the thesis line.
    approach_step_deg : float
        Largest joint step [deg] of the approach (and of the steps between frames, with ``substep``).
    substep : bool
        Also run the merge rule at intermediate poses between consecutive frames (bones only, no
        re-projection, no splits there). Default False (measured: no better on the default scene).
    straight_within_threshold : bool
        A via point counts as nearly straight (and is merged) when its bend (180 deg minus its
        angle) is under min(180 - ``merge_above_deg``, T) for threshold T, so the line keeps every
        bend larger than T. Default True. With the thesis's fixed 5 deg, a threshold under 5 deg
        splits a point whose angle moved by T and merges the children again as soon as they are
        within 5 deg of straight: the rules undo each other, and the line cannot hold the bends
        between T and 5 deg (the psoas over the pelvic brim: 1.63 against 0.90 cm at 2 deg).
    merge_to_neighbour : bool
        A merge puts the one point that replaces the pair at the place of the neighbour the nearly
        straight point pairs with (which is made anew there: nearest bone, starting angle), instead
        of the thesis's midpoint of the two. Default True. The midpoint moves the neighbour off the
        bend it holds: the biceps femoris at the knee bends near its insertion only, and a split's
        child there was merged back into the middle of the thigh (0.27 against 0.12 cm at 1 deg).
    follow_within_mm : float
        With ``reproject``: after the angle rules at each frame, a segment of the line whose stretch
        of the fibre-centroid line strays more than this [mm] from it gets a via point at that
        stretch's farthest fibre-centroid point (nearest bone, its angle there as its starting
        angle; counted with the splits), until every segment is within it (0: off). The angle rules
        alone let a smooth bend be merged away point by point: each merge is nearly straight, but
        their sum cut the iliacus's wrap over the pelvic brim by 10.5 mm at 95 deg of hip flexion.
        Default 1 mm: with ``"slices"`` the improved line then meets the goal of issue 12 on 12 of
        the default scene's 15 pairs at every threshold from 1 to 20 deg (9-12 without), and what
        its topology adds to the moment arm's frame-to-frame jump beyond the fibre-centroid line's
        is at most 0.39 cm (1.47 without; docs/action_lines.md). Smaller tolerances make it the
        fibre-centroid line itself (0.25 mm: within 0.04 cm of it).
    """

    thresholds_deg: tuple = DEFAULT_THRESHOLDS_DEG
    merge_below_deg: float = 5.0
    merge_above_deg: float = 175.0
    max_via_points: int = 1000
    max_ops_per_frame: int = 10000
    adapt_first_frame: bool = False
    merge_restores_split: bool = False
    reproject: bool = True
    reproject_along: str = "slices"
    from_rest: bool = True
    approach_step_deg: float = 1.0
    substep: bool = False
    straight_within_threshold: bool = True
    merge_to_neighbour: bool = True
    follow_within_mm: float = 1.0

    def __post_init__(self):
        if len(self.thresholds_deg) == 0 or min(self.thresholds_deg) <= 0:
            raise ParameterError("thresholds_deg must be a non-empty list of positive angles [deg]")
        if self.reproject_along not in ("nearest", "slices"):
            raise ParameterError(f"reproject_along must be 'nearest' or 'slices', got {self.reproject_along!r}")
        if not 0 <= self.merge_below_deg < self.merge_above_deg <= 180:
            raise ParameterError("need 0 <= merge_below_deg < merge_above_deg <= 180")
        if self.max_via_points < 1 or self.max_ops_per_frame < 1:
            raise ParameterError("max_via_points and max_ops_per_frame must be positive")
        if not (np.isfinite(self.follow_within_mm) and self.follow_within_mm >= 0):
            raise ParameterError(f"follow_within_mm must be a length >= 0 [mm], got {self.follow_within_mm}")
        if not self.approach_step_deg > 0:
            raise ParameterError(f"approach_step_deg must be positive, got {self.approach_step_deg}")


def padded_carriers(points, bodies):
    """Per-frame point lists of varying length as one (F, 1, C, 3) carrier array and (F, 1, C) body
    array, each frame padded with its last point (on the insertion body, 1): zero-length segments
    that change neither length nor moment arm."""
    F = len(points)
    C = max(len(x) for x in points)
    car = np.empty((F, 1, C, 3))
    cb = np.empty((F, 1, C), int)
    for f in range(F):
        n = len(points[f])
        car[f, 0, :n], car[f, 0, n:] = points[f], points[f][-1]
        cb[f, 0, :n], cb[f, 0, n:] = bodies[f], 1
    return car, cb


def via_point_angles(origin, vias, insertion) -> np.ndarray:
    """Angle [rad] at each via point between its two segments (pi = straight, 0 = folded back).

    Parameters
    ----------
    origin, insertion : (3,) float
        Fixed ends [m].
    vias : (n, 3) float
        Via points [m], origin to insertion.

    Returns
    -------
    (n,) float
        ``atan2(|a x b|, a . b)`` with ``a``, ``b`` the vectors to the previous and next points; a
        zero-length segment counts as straight (pi).
    """
    if len(vias) == 0:
        return np.zeros(0)
    P = np.concatenate([np.asarray(origin, float)[None], vias, np.asarray(insertion, float)[None]])
    a = P[:-2] - P[1:-1]
    b = P[2:] - P[1:-1]
    cr = norm3(cross3(a, b))
    dt = (a * b).sum(-1)
    deg = (norm3(a) < 1e-14) | (norm3(b) < 1e-14)
    return np.where(deg, np.pi, np.arctan2(cr, dt))


class _ViaState:
    """Via points of one adaptive line: world / body-frame positions, bones, starting angles."""

    def __init__(self, local, body, start, ids):
        self.local = local      # (n, 3) body-frame [m]
        self.body = body        # (n,) int
        self.start = start      # (n,) [rad]
        self.ids = ids          # (n,) int, unique per via point
        self.world = None       # (n, 3) at the current frame
        self.next_id = int(ids.max()) + 1 if len(ids) else 0
        self.pairs = {}         # (id1, id2) -> (local, body) of the via point they were split from
        self.frozen = False


def apply_adaptive_rules(world, body, start, origin, insertion, threshold, *, merge_below=np.deg2rad(5.0),
                         merge_above=np.deg2rad(175.0), max_via_points=1000, max_ops=10000, ids=None,
                         next_id=None, split_parents=None, to_local=None, to_world=None):
    """Apply the thesis adaptive line's merge and split rules at one frame until none applies.

    Order within a frame: each step recomputes all angles; if any via point is nearly folded or
    nearly straight (angle < ``merge_below`` or > ``merge_above``), the first such one (counting
    from the origin) is merged with its neighbour (the next via point, or the previous one for the
    last) into one via point at their midpoint, fixed in the bone of the origin-side one of the two
    (the bone of both when they agree); otherwise, if any via point's angle differs from its
    starting angle by more than ``threshold``, the first such one is replaced by two via points at
    the midpoints of its two segments, fixed in its bone. New via points take their angle at
    creation as their starting angle. A lone via point is never merged (it has no via-point
    neighbour). Steps repeat until none applies, ``max_ops`` steps were made, or a split would
    exceed ``max_via_points``; the last two set ``blown_up``.

    Parameters
    ----------
    world : (n, 3) float
        Via points at this frame [m], origin to insertion.
    body : (n,) int
        Bone of each via point.
    start : (n,) float
        Starting angles [rad].
    origin, insertion : (3,) float
        Fixed ends [m].
    threshold : float
        Split threshold [rad].
    ids : (n,) int, optional
        Unique via-point ids (default ``arange(n)``); new via points get ``next_id, next_id + 1, ...``.
    split_parents : dict, optional
        Enables exact reversal (``AdaptiveSettings.merge_restores_split``): every split records
        ``{(id_child1, id_child2): (body-frame position, bone)}`` of the via point it removed, and a
        merge of exactly those two children restores that via point (starting angle = its angle now).
    to_local, to_world : callable, optional
        ``(points (3,), bone) -> (3,)`` body-frame / world conversions at this frame (needed with
        ``split_parents``).

    Returns
    -------
    dict
        ``world``, ``body``, ``start``, ``ids`` (new arrays), ``next_id``, ``merges``, ``splits``,
        ``ops`` (rule applications) and ``blown_up`` (bool).
    """
    world = np.asarray(world, float).reshape(-1, 3).copy()
    body = np.asarray(body, int).copy()
    start = np.asarray(start, float).copy()
    ids = np.arange(len(world)) if ids is None else np.asarray(ids, int).copy()
    if next_id is None:
        next_id = int(ids.max()) + 1 if len(ids) else 0
    restore = split_parents is not None
    merges = splits = ops = 0
    blown = False
    while True:
        n = len(world)
        ang = via_point_angles(origin, world, insertion)
        straight = ((ang < merge_below) | (ang > merge_above)) & (n >= 2)
        changed = np.abs(ang - start) > threshold
        if not (straight.any() or changed.any()):
            break
        if ops >= max_ops:
            blown = True
            break
        if straight.any():
            i = int(np.flatnonzero(straight)[0])
            a, b = (i, i + 1) if i < n - 1 else (i - 1, i)
            key = (int(ids[a]), int(ids[b]))
            if restore and key in split_parents:
                loc, nb = split_parents.pop(key)
                new = to_world(loc, nb)
            else:
                new, nb = 0.5 * (world[a] + world[b]), int(body[a])
            world = np.concatenate([world[:a], new[None], world[b + 1:]])
            body = np.concatenate([body[:a], [nb], body[b + 1:]])
            ids = np.concatenate([ids[:a], [next_id], ids[b + 1:]])
            next_id += 1
            start = np.concatenate([start[:a], [via_point_angles(origin, world, insertion)[a]], start[b + 1:]])
            merges += 1
        else:
            if n + 1 > max_via_points:
                blown = True
                break
            i = int(np.flatnonzero(changed)[0])
            prev = origin if i == 0 else world[i - 1]
            nxt = insertion if i == n - 1 else world[i + 1]
            m = np.stack([0.5 * (prev + world[i]), 0.5 * (world[i] + nxt)])
            if restore:
                split_parents[(next_id, next_id + 1)] = (to_local(world[i], int(body[i])), int(body[i]))
            world = np.concatenate([world[:i], m, world[i + 1:]])
            body = np.concatenate([body[:i], [body[i], body[i]], body[i + 1:]])
            ids = np.concatenate([ids[:i], [next_id, next_id + 1], ids[i + 1:]])
            next_id += 2
            na = via_point_angles(origin, world, insertion)
            start = np.concatenate([start[:i], na[i:i + 2], start[i + 1:]])
            splits += 1
        ops += 1
    return dict(world=world, body=body, start=start, ids=ids, next_id=next_id, merges=merges, splits=splits,
                blown_up=blown, ops=ops)


@dataclass
class AdaptiveResult:
    """All thresholds of the adaptive line over a sweep.

    Attributes
    ----------
    thresholds_deg : (n_T,) float
    lines : dict
        ``{"adaptive_thesis_<T>deg": ActionLine}`` or ``{"adaptive_<T>deg": ActionLine}``.
    via_point_count : (n_T, F) int
        Via points after the rules at each frame.
    merges, splits : (n_T, F) int
        Rule applications at each frame.
    blown_up : (n_T,) bool
        A cap (``max_via_points`` or ``max_ops_per_frame``) was hit.
    blowup_frame : (n_T,) int
        First frame where a cap was hit, -1 if never.
    """

    thresholds_deg: np.ndarray
    lines: dict
    via_point_count: np.ndarray
    merges: np.ndarray
    splits: np.ndarray
    blown_up: np.ndarray
    blowup_frame: np.ndarray


def adaptive_lines_thesis(kin: Kinematics, muscle: MuscleFrames, settings: AdaptiveSettings = AdaptiveSettings(),
                          initial_via_points=None) -> AdaptiveResult:
    """Run the thesis's adaptive action line for every threshold in one pass over the frames
    (lines ``adaptive_thesis_<T>deg``).

    Start (frame 0): the via points are the interior fibre-centroid slice points of frame 0 (the
    origin and insertion centroids are the fixed ends); a via point whose arc-length fraction along
    that line is <= 0.5 (the first half) is fixed in the origin bone, the others (second half) in
    the insertion bone. Each remembers its angle then as its starting angle.

    Each later frame: all thresholds' via points move rigidly with their bones in one batch, all
    their angles are computed in one batch, and only the thresholds where a rule fires go through
    :func:`apply_adaptive_rules` (merge first, then split, repeated until none applies).

    Parameters
    ----------
    kin : Kinematics
    muscle : MuscleFrames
    settings : AdaptiveSettings
    initial_via_points : (k, 3) float, optional
        Override the starting via points at frame 0 [m] (bones still chosen by arc length).

    Returns
    -------
    AdaptiveResult
    """
    T = np.asarray(settings.thresholds_deg, float)
    nT, F = len(T), kin.frames
    names = [muscle.origin_body, muscle.insertion_body]
    R, t = kin.frame_stack(names)
    O, I = muscle.origin_centroid, muscle.insertion_centroid
    if initial_via_points is None:
        v0 = muscle.fibre_nodes[0].mean(axis=1)[1:-1]
    else:
        v0 = np.asarray(initial_via_points, float).reshape(-1, 3)
    line0 = np.concatenate([O[0][None], v0, I[0][None]])
    b0 = np.where(arc_fractions(line0)[1:-1] <= 0.5, 0, 1)
    loc0 = np.stack([_to_local(R[b, 0], t[b, 0], p) for b, p in zip(b0, v0)]) if len(v0) else np.zeros((0, 3))
    ang0 = via_point_angles(O[0], v0, I[0])
    states = [_ViaState(loc0.copy(), b0.copy(), ang0.copy(), np.arange(len(v0))) for _ in range(nT)]
    lo, hi = np.deg2rad(settings.merge_below_deg), np.deg2rad(settings.merge_above_deg)
    thr = np.deg2rad(T)
    count = np.zeros((nT, F), int)
    merges = np.zeros((nT, F), int)
    splits = np.zeros((nT, F), int)
    blown = np.zeros(nT, bool)
    blow_frame = np.full(nT, -1)
    rec_w, rec_b = [[None] * F for _ in range(nT)], [[None] * F for _ in range(nT)]

    for f in range(F):
        # move every threshold's via points with their bones, all in one batch
        sizes = [len(s.local) for s in states]
        loc = np.concatenate([s.local for s in states]) if sum(sizes) else np.zeros((0, 3))
        bod = np.concatenate([s.body for s in states]).astype(int) if sum(sizes) else np.zeros(0, int)
        W = np.einsum("nij,nj->ni", R[bod, f], loc) + t[bod, f]
        parts = np.split(W, np.cumsum(sizes)[:-1])
        for s, w in zip(states, parts):
            s.world = w
        if f > 0 or settings.adapt_first_frame:
            # all angles in one batch: polylines [O, vias, I] of all thresholds back to back
            P = np.concatenate([np.concatenate([O[f][None], w, I[f][None]]) for w in parts])
            inner = np.concatenate([np.arange(1, n + 1) + k for n, k in
                                    zip(sizes, np.cumsum([0] + [n + 2 for n in sizes[:-1]]))]).astype(int)
            a, b = P[inner - 1] - P[inner], P[inner + 1] - P[inner]
            ang = np.arctan2(norm3(cross3(a, b)), (a * b).sum(-1))
            ang = np.where((norm3(a) < 1e-14) | (norm3(b) < 1e-14), np.pi, ang)
            start = np.concatenate([s.start for s in states]) if sum(sizes) else np.zeros(0)
            owner = np.repeat(np.arange(nT), sizes)
            n_of = np.asarray(sizes)[owner]
            fire = (((ang < lo) | (ang > hi)) & (n_of >= 2)) | (np.abs(ang - start) > thr[owner])
            for k in np.unique(owner[fire]):
                s = states[k]
                if s.frozen:
                    continue

                out = apply_adaptive_rules(
                    s.world, s.body, s.start, O[f], I[f], thr[k], merge_below=lo, merge_above=hi,
                    max_via_points=settings.max_via_points, max_ops=settings.max_ops_per_frame, ids=s.ids,
                    next_id=s.next_id, split_parents=s.pairs if settings.merge_restores_split else None,
                    to_local=lambda p, bd, f=f: _to_local(R[bd, f], t[bd, f], p),
                    to_world=lambda x, bd, f=f: R[bd, f] @ x + t[bd, f])
                s.world, s.body, s.start, s.ids, s.next_id = (out["world"], out["body"], out["start"], out["ids"],
                                                               out["next_id"])
                # body-frame coordinates of the (possibly new) via points at this frame's pose
                s.local = (np.einsum("nji,nj->ni", R[s.body, f], s.world - t[s.body, f]) if len(s.world)
                           else np.zeros((0, 3)))
                merges[k, f], splits[k, f] = out["merges"], out["splits"]
                if out["blown_up"]:
                    s.frozen, blown[k] = True, True
                    if blow_frame[k] < 0:
                        blow_frame[k] = f
        for k, s in enumerate(states):
            count[k, f] = len(s.world)
            rec_w[k][f] = np.concatenate([O[f][None], s.world, I[f][None]])
            rec_b[k][f] = np.concatenate([[0], s.body, [1]]).astype(int)

    lines = {}
    for k in range(nT):
        car, cb = padded_carriers(rec_w[k], rec_b[k])
        name = adaptive_line_name(T[k], thesis=True)
        lines[name] = ActionLine(name, car, cb, list(names),
                                 info={"threshold_deg": float(T[k]), "thesis": True, "via_point_count": count[k].copy(),
                                       "blown_up": bool(blown[k]), "blowup_frame": int(blow_frame[k])})
    return AdaptiveResult(T, lines, count, merges, splits, blown, blow_frame)
