"""Polyline geometry and per-body rigid maps (numpy, batched over frames)."""

from __future__ import annotations

import numpy as np

from .constants import _EPS

__all__ = ["polyline_lengths", "arc_fractions"]


def cross3(a, b):
    """``np.cross(a, b)`` of (..., 3) arrays, the same floats, without its axis juggling (the lines
    call it on a few points at a time, where that overhead is most of the cost)."""
    a1, a2, a3 = a[..., 0], a[..., 1], a[..., 2]
    b1, b2, b3 = b[..., 0], b[..., 1], b[..., 2]
    return np.stack([a2 * b3 - a3 * b2, a3 * b1 - a1 * b3, a1 * b2 - a2 * b1], axis=-1)


def norm3(v):
    """``np.linalg.norm(v, axis=-1)`` of (..., 3) arrays, the same floats, cheaper on small arrays."""
    return np.sqrt(np.add.reduce(v * v, axis=-1))


def polyline_lengths(points) -> np.ndarray:
    """Lengths [m] of polylines ``points`` (..., P, 3) [m]; shape (...)."""
    p = np.asarray(points, float)
    return norm3(np.diff(p, axis=-2)).sum(axis=-1)


def arc_fractions(points) -> np.ndarray:
    """Normalised arc length (0 at the first point, 1 at the last) of polylines (..., P, 3); (..., P)."""
    seg = norm3(np.diff(points, axis=-2))
    s = np.concatenate([np.zeros(seg.shape[:-1] + (1,)), np.cumsum(seg, axis=-1)], axis=-1)
    tot = s[..., -1:]
    safe = np.where(tot > _EPS, tot, 1.0)
    lin = np.broadcast_to(np.linspace(0.0, 1.0, s.shape[-1]), s.shape)
    return np.where(tot > _EPS, s / safe, lin)


def _point_at_fraction(path, frac: float) -> np.ndarray:
    """Point (3,) at arc-length fraction ``frac`` of polyline ``path`` (P, 3)."""
    s = arc_fractions(path)
    return np.array([np.interp(frac, s, path[:, i]) for i in range(3)])


def _closest_fraction(path, q) -> np.ndarray:
    """Arc-length fraction (k,) of the point of polyline ``path`` (P, 3) closest to each ``q`` (k, 3)."""
    a, b = path[:-1], path[1:]
    d = b - a
    dd = np.maximum((d * d).sum(-1), _EPS)
    w = np.clip(((q[:, None, :] - a) * d).sum(-1) / dd, 0.0, 1.0)  # (k, P-1)
    x = a + w[..., None] * d
    dist = norm3(q[:, None, :] - x)
    j = dist.argmin(axis=1)
    seg = np.sqrt(dd)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    return (s[j] + w[np.arange(len(q)), j] * seg[j]) / max(s[-1], _EPS)


def _unit(v):
    n = np.linalg.norm(v, axis=-1, keepdims=True)
    return np.where(n > 1e-14, v / np.where(n > 1e-14, n, 1.0), 0.0)


def _apply_per_body(points, body, A, c):
    """Apply per-body affine maps to points.

    Parameters
    ----------
    points : (F, ..., 3)
    body : (F, ...) int
        Index of each point's body.
    A : (nb, F, 3, 3), c : (nb, F, 3)
        ``x -> A[b, f] @ x + c[b, f]``.
    """
    out = np.empty_like(points)
    extra = points.ndim - 2
    for k in np.unique(body):
        m = body == k
        y = np.einsum("fij,f...j->f...i", A[k], points) + c[k].reshape((c.shape[1],) + (1,) * extra + (3,))
        out[m] = y[m]
    return out


def _to_local(R, t, p):
    """Body-frame coordinates of world points p (..., 3) for a pose R (3, 3), t (3,)."""
    return (p - t) @ R


def closest_points_on_polyline(path, q) -> np.ndarray:
    """Nearest point (k, 3) of polyline ``path`` (P, 3) to each of ``q`` (k, 3) [m]."""
    path = np.asarray(path, float)
    q = np.asarray(q, float).reshape(-1, 3)
    a, b = path[:-1], path[1:]
    d = b - a
    dd = np.maximum((d * d).sum(-1), _EPS)
    w = np.clip(((q[:, None, :] - a) * d).sum(-1) / dd, 0.0, 1.0)  # (k, P-1)
    x = a + w[..., None] * d
    j = norm3(q[:, None, :] - x).argmin(axis=1)
    return x[np.arange(len(q)), j]


def distance_to_polyline(path, q) -> np.ndarray:
    """Distance [m] (k,) of each of ``q`` (k, 3) to polyline ``path`` (P, 3)."""
    q = np.asarray(q, float).reshape(-1, 3)
    return norm3(q - closest_points_on_polyline(path, q))


def points_at_fractions(path, fractions) -> np.ndarray:
    """Points (k, 3) at arc-length fractions (k,) of polyline ``path`` (P, 3)."""
    s = arc_fractions(path)
    f = np.asarray(fractions, float)
    return np.stack([np.interp(f, s, path[:, i]) for i in range(3)], axis=-1)


def closest_parameters(path, q, ordered: bool = True) -> np.ndarray:
    """Vertex parameter (k,) of the point of polyline ``path`` (P, 3) nearest each ``q`` (k, 3):
    ``j + w`` for the point ``w`` of the way from vertex ``j`` to ``j + 1``; ``ordered``: a running
    maximum, so the sequence never turns back along the path (as :func:`project_in_order`)."""
    path = np.asarray(path, float)
    q = np.asarray(q, float).reshape(-1, 3)
    if len(q) == 0:
        return np.zeros(0)
    a, b = path[:-1], path[1:]
    d = b - a
    dd = np.maximum((d * d).sum(-1), _EPS)
    w = np.clip(((q[:, None, :] - a) * d).sum(-1) / dd, 0.0, 1.0)  # (k, P-1)
    j = norm3(q[:, None, :] - (a + w[..., None] * d)).argmin(axis=1)
    u = j + w[np.arange(len(q)), j]
    return np.maximum.accumulate(u) if ordered else u


def points_at_parameters(path, u) -> np.ndarray:
    """Points (k, 3) of polyline ``path`` (P, 3) at vertex parameters ``u`` (k,) (see
    :func:`closest_parameters`): the same place between the same two vertices on any pose of it."""
    path = np.asarray(path, float)
    u = np.clip(np.asarray(u, float), 0.0, len(path) - 1.0)
    j = np.minimum(np.floor(u).astype(int), len(path) - 2)
    w = (u - j)[:, None]
    return path[j] * (1.0 - w) + path[j + 1] * w


def project_in_order(path, q) -> np.ndarray:
    """Project an ordered point sequence ``q`` (k, 3) onto polyline ``path`` (P, 3), keeping its order.

    Each point goes to its nearest point on the path; where that would put a point before its
    predecessor (a curved path, two points near each other) it goes to the predecessor's place
    instead (running maximum of the arc-length fractions), so the projected sequence never turns
    back along the path.
    """
    q = np.asarray(q, float).reshape(-1, 3)
    if len(q) == 0:
        return q.copy()
    frac = _closest_fraction(np.asarray(path, float), q)
    return points_at_fractions(path, np.maximum.accumulate(frac))
