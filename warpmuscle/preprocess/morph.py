"""Fibre morphing with mean value coordinates (thesis Section 3.4, eq. 6).

Mean value coordinates for arbitrary planar polygons (Hormann & Floater 2006, eq. 6 and the
robust ``tan(alpha/2) = A / (r r' + D)`` form) of each template fibre point are computed with
respect to the matched template polygon ``Q_{P_i}``; the same weights applied to the mesh contour
points give the morphed fibre point ``F = sum(lambda_i P_i) / sum(lambda_i)``.
"""

from __future__ import annotations

import numpy as np

__all__ = ["mean_value_coordinates", "morph_points", "points_in_polygon", "plane_basis"]


def mean_value_coordinates(polygon: np.ndarray, points: np.ndarray) -> np.ndarray:
    """(k, m) normalised mean value coordinates of ``points`` (k, 2) w.r.t. ``polygon`` (m, 2).

    Exact for points on the boundary (vertices and edges get the linear interpolation weights).
    """
    V = np.asarray(polygon, float)
    X = np.atleast_2d(np.asarray(points, float))
    S = V[None, :, :] - X[:, None, :]  # (k, m, 2)
    S1 = np.roll(S, -1, axis=1)
    r = np.linalg.norm(S, axis=2)
    r1 = np.roll(r, -1, axis=1)
    A = S[..., 0] * S1[..., 1] - S[..., 1] * S1[..., 0]
    D = (S * S1).sum(axis=2)
    scale = np.maximum(r.max(axis=1, keepdims=True), 1e-300)
    eps = 1e-12 * scale
    lam = np.zeros_like(r)
    special = np.zeros(len(X), bool)
    # on a vertex
    at_v = r < eps
    for k in np.flatnonzero(at_v.any(axis=1)):
        lam[k, np.argmax(at_v[k])] = 1.0
        special[k] = True
    # on an edge: A ~ 0 and D < 0
    on_e = (np.abs(A) < eps * scale) & (D < 0) & ~special[:, None]
    for k in np.flatnonzero(on_e.any(axis=1)):
        i = int(np.argmax(on_e[k]))
        j = (i + 1) % len(V)
        w = r[k, i] / (r[k, i] + r1[k, i])
        lam[k, i], lam[k, j] = 1 - w, w
        special[k] = True
    gen = ~special
    if gen.any():
        with np.errstate(divide="ignore", invalid="ignore"):
            th = A[gen] / (r[gen] * r1[gen] + D[gen])  # tan(alpha_i / 2)
        w = (np.roll(th, 1, axis=1) + th) / r[gen]
        lam[gen] = w / w.sum(axis=1, keepdims=True)
    return lam


def morph_points(weights: np.ndarray, contour: np.ndarray) -> np.ndarray:
    """Eq. 6: ``F = sum(lambda P) / sum(lambda)`` for weights (k, m) and contour points (m, d)."""
    w = np.asarray(weights, float)
    return (w @ np.asarray(contour, float)) / w.sum(axis=1, keepdims=True)


def plane_basis(normal: np.ndarray):
    """Two unit vectors spanning the plane perpendicular to ``normal``."""
    n = np.asarray(normal, float) / np.linalg.norm(normal)
    a = np.eye(3)[np.argmin(np.abs(n))]
    e1 = np.cross(n, a)
    e1 /= np.linalg.norm(e1)
    return e1, np.cross(n, e1)


def points_in_polygon(polygon: np.ndarray, points: np.ndarray) -> np.ndarray:
    """(k,) bool: even-odd rule test of 2D ``points`` against a closed 2D ``polygon``."""
    V = np.asarray(polygon, float)
    X = np.atleast_2d(np.asarray(points, float))
    a = V[None, :, :]
    b = np.roll(V, -1, axis=0)[None, :, :]
    x, y = X[:, None, 0], X[:, None, 1]
    cond = (a[..., 1] > y) != (b[..., 1] > y)
    with np.errstate(divide="ignore", invalid="ignore"):
        xint = a[..., 0] + (y - a[..., 1]) * (b[..., 0] - a[..., 0]) / (b[..., 1] - a[..., 1])
    return ((cond & (x < xint)).sum(axis=1) % 2) == 1
