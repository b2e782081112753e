"""Iso-contours of the harmonic field along mesh edges (thesis Section 3.3.1).

For a sample value ``s`` the contour points lie on mesh *edges* where the piecewise-linear field
crosses ``s``; they are ordered by walking triangle adjacency (each triangle that the level set
crosses links its two crossing edges) into closed loops. A level set may have several loops (a
branching muscle, or a surface with handles); all are reported and the slice keeps the largest
(by perimeter) unless every loop is asked for.

Each contour point is stored as a fixed linear combination of at most four mesh vertices
(``vertex_ids``, ``vertex_weights``), so the same contour can be re-evaluated on a deformed mesh:
``points = (vertex_weights[..., None] * vertices[vertex_ids]).sum(1)``.

Loops are oriented consistently (counter-clockwise seen from the insertion side, i.e. their vector
area points from origin towards insertion) and their first point is chosen consistently from slice
to slice along a parallel-transported reference direction, so that the template's corner ``Q_0``
maps to the same side of the muscle in every slice: where the loop faces that direction by the
phase of its first Fourier mode (:func:`first_mode_start`, continuous in the loop's shape), or,
with ``start="support"``, at its point farthest along it (which snaps from point to point and made
the fibres on real meshes longer the more slices they had: docs/preprocessing.md).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..errors import ContourError
from ..geometry import polygon_area_normal
from .mesh import Mesh

__all__ = ["Loop", "Slice", "level_set_loops", "extract_contours", "slice_values", "loop_points",
           "first_mode_start", "CONTOUR_STARTS"]


@dataclass
class Loop:
    """One closed loop of a level set; point ``k`` is ``sum_c w[k, c] * V[ids[k, c]]``."""

    vertex_ids: np.ndarray  #: (m, 4) int64
    vertex_weights: np.ndarray  #: (m, 4) float64
    points: np.ndarray  #: (m, 3) float64, positions on the rest mesh [m]

    @property
    def perimeter(self) -> float:
        return float(np.linalg.norm(np.roll(self.points, -1, axis=0) - self.points, axis=1).sum())

    def __len__(self) -> int:
        return len(self.points)


@dataclass
class Slice:
    """A sample value, all loops of its level set, and the loop the template maps to."""

    value: float
    loops: list[Loop]
    main: int  #: index into ``loops`` of the kept loop
    subdivided: int = 0  #: points added to reach the minimum of 4
    normal: np.ndarray = field(default_factory=lambda: np.zeros(3))  #: unit normal of the best-fit plane
    loop_perimeters: list = field(default_factory=list)  #: perimeters [m] of every loop of the level set

    @property
    def contour(self) -> Loop:
        return self.loops[self.main]


def loop_points(vertices, vertex_ids, vertex_weights):
    """Evaluate contour points on (possibly deformed) vertex positions."""
    return np.einsum("mc,mcd->md", vertex_weights, np.asarray(vertices)[vertex_ids])


def slice_values(k_min: float, k_max: float, n_slices: int, end_offset: float = 0.01) -> np.ndarray:
    """Sample values from just above ``k_min`` to just below ``k_max``.

    The first and last slices are the outlines of the origin and insertion areas; ``end_offset`` is
    the fraction of ``k_max - k_min`` by which they stay off the exact boundary values (where the
    level set degenerates to the attachment area itself).
    """
    if n_slices < 2:
        raise ContourError(f"n_slices must be at least 2, got {n_slices}")
    if not 0 < end_offset < 0.5:
        raise ContourError(f"end_offset must lie in (0, 0.5), got {end_offset}")
    x = end_offset + (1 - 2 * end_offset) * np.linspace(0.0, 1.0, n_slices)
    return k_min + (k_max - k_min) * x


def _edge_faces(face_edges: np.ndarray, n_edges: int) -> np.ndarray:
    """(e, 2) the two faces of each edge of a closed manifold."""
    flat = face_edges.reshape(-1)
    order = np.argsort(flat, kind="stable")
    counts = np.bincount(flat, minlength=n_edges)
    if (counts != 2).any():
        raise ContourError("contours need a closed manifold mesh (every edge in exactly two faces)")
    return (order // 3).reshape(n_edges, 2)


def level_set_loops(vertices, values, edges, face_edges, s: float, edge_faces=None) -> list[Loop]:
    """All closed loops of the level set ``u = s``, each ordered by walking triangle adjacency."""
    above = values > s
    crossing = above[edges[:, 0]] != above[edges[:, 1]]
    if not crossing.any():
        return []
    if edge_faces is None:
        edge_faces = _edge_faces(face_edges, len(edges))
    fc = crossing[face_edges]  # (f, 3)
    cross_faces = np.flatnonzero(fc.any(axis=1))
    # each crossed face has exactly two crossing edges (vertices classified as above / not above)
    pairs = face_edges[cross_faces][fc[cross_faces]].reshape(-1, 2)
    # link table: for a crossing edge, its two faces give its two neighbours
    nb = {}
    for a, b in pairs.tolist():
        nb.setdefault(a, []).append(b)
        nb.setdefault(b, []).append(a)
    visited = set()
    loops = []
    ua, ub = values[edges[:, 0]], values[edges[:, 1]]
    for start in np.flatnonzero(crossing).tolist():
        if start in visited:
            continue
        seq = [start]
        visited.add(start)
        prev, cur = start, nb[start][0]
        while cur != start:
            if cur in visited:
                raise ContourError(f"level set u = {s:g} is not a simple closed loop (non-manifold crossing)")
            seq.append(cur)
            visited.add(cur)
            n0, n1 = nb[cur]
            nxt = n1 if n0 == prev else n0
            prev, cur = cur, nxt
        e = np.asarray(seq)
        t = (s - ua[e]) / (ub[e] - ua[e])
        t = np.clip(t, 0.0, 1.0)
        ids = np.zeros((len(e), 4), np.int64)
        w = np.zeros((len(e), 4))
        ids[:, 0], ids[:, 1] = edges[e, 0], edges[e, 1]
        ids[:, 2], ids[:, 3] = edges[e, 0], edges[e, 1]
        w[:, 0], w[:, 1] = 1 - t, t
        loops.append(Loop(ids, w, loop_points(vertices, ids, w)))
    return loops


def _subdivide(loop: Loop, minimum: int = 4) -> tuple[Loop, int]:
    """Insert midpoints on the longest segments until the loop has at least ``minimum`` points."""
    ids, w, p = loop.vertex_ids, loop.vertex_weights, loop.points
    added = 0
    while len(p) < minimum:
        seg = np.linalg.norm(np.roll(p, -1, axis=0) - p, axis=1)
        k = int(np.argmax(seg))
        k1 = (k + 1) % len(p)
        # midpoint of two edge points: combine their two-vertex weights into four
        nid = np.concatenate([ids[k, :2], ids[k1, :2]])
        nw = 0.5 * np.concatenate([w[k, :2] + w[k, 2:], w[k1, :2] + w[k1, 2:]])
        ids = np.insert(ids, k + 1, nid, axis=0)
        w = np.insert(w, k + 1, nw, axis=0)
        p = np.insert(p, k + 1, 0.5 * (p[k] + p[k1]), axis=0)
        added += 1
    return Loop(ids, w, p), added


def _reorder(loop: Loop, start: int, reverse: bool) -> Loop:
    idx = np.arange(len(loop))
    if reverse:
        idx = idx[::-1]
    idx = np.roll(idx, -int(np.flatnonzero(idx == start)[0]))
    return Loop(loop.vertex_ids[idx], loop.vertex_weights[idx], loop.points[idx])


CONTOUR_STARTS = ("first_mode", "support")


def first_mode_start(points: np.ndarray, normal: np.ndarray, ref: np.ndarray) -> float:
    """The arc-length parameter (in [0, 1) from point 0) at which a closed loop, oriented
    counter-clockwise about ``normal``, faces ``ref``, read from its first Fourier mode.

    With ``z(t) = (x(t) - c) . e1 + i (x(t) - c) . e2`` (``e1 = ref``, ``e2 = normal x ref``) along the
    normalised arc length ``t``, ``c1 = int_0^1 z(t) exp(-2 pi i t) dt`` is ``r exp(i phi0)`` for a circle
    ``z = r exp(i (2 pi t + phi0))``, which faces ``ref`` at ``t = -phi0 / 2 pi``. The integral is exact
    for the polygon (piecewise-linear ``z``) and, unlike the loop's farthest point along ``ref``, moves
    continuously with the loop's shape: a point of the loop cannot take over from another.
    Returns NaN for a loop without a first mode (``|c1|`` below 1e-9 of its perimeter).
    """
    p = np.asarray(points, float)
    e1 = np.asarray(ref, float)
    e2 = np.cross(normal, e1)
    q = np.vstack([p, p[:1]]) - p.mean(axis=0)
    z = q @ e1 + 1j * (q @ e2)
    seg = np.linalg.norm(np.diff(q, axis=0), axis=1)
    perimeter = seg.sum()
    if not perimeter > 0:
        return float("nan")
    t = np.concatenate([[0.0], np.cumsum(seg)]) / perimeter
    a, b, za, zb = t[:-1], t[1:], z[:-1], z[1:]
    w = -2j * np.pi
    Ea, Eb = np.exp(w * a), np.exp(w * b)
    keep = b > a
    slope = np.where(keep, (zb - za) / np.where(keep, b - a, 1.0), 0.0)
    # int_a^b z E dt by parts, z linear on [a, b], E = exp(w t)
    c1 = np.sum(np.where(keep, (zb * Eb - za * Ea) / w - slope * (Eb - Ea) / w ** 2, 0.0))
    if abs(c1) <= 1e-9 * perimeter:
        return float("nan")
    return float((-np.angle(c1) / (2 * np.pi)) % 1.0)


def _start_at(loop: Loop, t0: float) -> Loop:
    """The loop started at arc-length parameter ``t0``: a point is inserted there on its segment
    (a combination of the segment's two edge points, four mesh vertices) unless a loop point lies
    within 1e-9 of it, or the segment's ends are themselves inserted midpoints (then the nearest
    point starts it)."""
    from .matching import arc_parameters

    ids, w, p = loop.vertex_ids, loop.vertex_weights, loop.points
    m = len(p)
    t = arc_parameters(p)
    k = int(np.clip(np.searchsorted(t, t0, side="right") - 1, 0, m - 1))
    k1 = (k + 1) % m
    tb = t[k1] if k1 else 1.0
    s = (t0 - t[k]) / (tb - t[k]) if tb > t[k] else 0.0
    two = lambda j: bool((ids[j, :2] == ids[j, 2:]).all())  # noqa: E731 (an edge point)
    if s < 1e-9 or s > 1 - 1e-9 or not (two(k) and two(k1)):
        d = np.abs(((t - t0 + 0.5) % 1.0) - 0.5)
        return _reorder(loop, int(np.argmin(d)), False)
    nid = np.concatenate([ids[k, :2], ids[k1, :2]])
    nw = np.concatenate([(1 - s) * (w[k, :2] + w[k, 2:]), s * (w[k1, :2] + w[k1, 2:])])
    ids = np.insert(ids, k + 1, nid, axis=0)
    w = np.insert(w, k + 1, nw, axis=0)
    p = np.insert(p, k + 1, (1 - s) * p[k] + s * p[k1], axis=0)
    return _reorder(Loop(ids, w, p), k + 1, False)


def extract_contours(mesh: Mesh, values: np.ndarray, samples: np.ndarray, topology,
                     all_loops: bool = False, start: str = "first_mode") -> list[Slice]:
    """Contours for every sample value, oriented and started consistently (see module docstring).

    ``topology`` is ``(edges, face_edges)`` from :func:`~warpmuscle.preprocess.mesh.edge_topology`.
    With ``all_loops`` the extra loops of branching level sets are kept in ``Slice.loops`` (they are
    always reported); the loop the template maps to is the one with the largest perimeter.
    ``start`` places each loop's first point where it faces the transported reference direction:
    ``"first_mode"`` by the phase of its first Fourier mode (:func:`first_mode_start`, continuous in
    the loop's shape), ``"support"`` at its point farthest along the direction (which snaps from
    point to point as the level sets change shape: docs/preprocessing.md).
    """
    if start not in CONTOUR_STARTS:
        raise ContourError(f"muscle '{mesh.name}': unknown contour start {start!r}; known: {', '.join(CONTOUR_STARTS)}")
    edges, face_edges = topology
    ef = _edge_faces(face_edges, len(edges))
    slices = []
    for s in samples:
        loops = level_set_loops(mesh.vertices, values, edges, face_edges, float(s), ef)
        if not loops:
            raise ContourError(f"muscle '{mesh.name}': the level set u = {s:g} is empty")
        main = int(np.argmax([lp.perimeter for lp in loops]))
        slices.append(Slice(value=float(s), loops=loops, main=main,
                            loop_perimeters=[lp.perimeter for lp in loops]))
    # consistent orientation and start point
    centres = np.array([sl.contour.points.mean(axis=0) for sl in slices])
    ref = None
    for k, sl in enumerate(slices):
        loop, added = _subdivide(sl.contour)
        sl.subdivided = added
        axis = centres[min(k + 1, len(slices) - 1)] - centres[max(k - 1, 0)]
        an = polygon_area_normal(loop.points)
        n = an / np.linalg.norm(an) if np.linalg.norm(an) > 0 else axis / max(np.linalg.norm(axis), 1e-300)
        reverse = bool(np.dot(an, axis) < 0)
        if reverse:
            n = -n
        c = loop.points.mean(axis=0)
        if ref is None:
            # first reference: the direction of largest spread of the first contour
            d = loop.points - c
            _, _, vt = np.linalg.svd(d - np.outer(d @ n, n), full_matrices=False)
            ref = vt[0]
        ref = ref - np.dot(ref, n) * n  # parallel transport: project onto the new plane
        if np.linalg.norm(ref) < 1e-12:
            raise ContourError(f"muscle '{mesh.name}': contour {k} turns a full right angle away from its "
                               "neighbour; use more slices")
        ref /= np.linalg.norm(ref)
        oriented = _reorder(loop, 0, reverse)
        t0 = first_mode_start(oriented.points, n, ref) if start == "first_mode" else float("nan")
        if np.isfinite(t0):
            new = _start_at(oriented, t0)
        else:
            new = _reorder(oriented, int(np.argmax((oriented.points - c) @ ref)), False)
        sl.loops[sl.main] = new
        sl.normal = n
        if not all_loops:
            sl.loops = [new]
            sl.main = 0
        # orient the extra loops the same way, for plotting
        else:
            for q, lp in enumerate(sl.loops):
                if q != sl.main and np.dot(polygon_area_normal(lp.points), axis) < 0:
                    sl.loops[q] = _reorder(lp, len(lp) - 1, True)
    return slices
