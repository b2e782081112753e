"""Contour to template-slice matching by arc length (thesis Section 3.3.2, eq. 4-5).

The mesh contour ``P_0..P_{m-1}`` (closed, ``P_m = P_0``) and the template slice polygon
``Q_0..Q_{n-1}`` (``n <= m``) are parametrised by normalised arc length (eq. 4). ``Q_0`` is matched
to ``P_0``; each further corner ``Q_j`` is matched to whichever of ``P_{i-1}``, ``P_i`` is closer in
parameter, where ``P_i`` is the first vertex with ``tP_i > tQ_j``. Every unmatched ``P_i`` gets a
partner on the template polygon by linear interpolation of the parameters (eq. 5) on the segment
between the corners matched before and after it.

Two details the thesis leaves open, stated here: eq. 5 as printed divides ``tP_i - tQ_j`` where the
interpolation needs ``tP_i - tQ_{j-1}`` (the printed form leaves the segment); we use the latter.
And two corners may not snap to the same contour vertex: each corner's match is kept strictly after
the previous one and early enough to leave one vertex for each remaining corner.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import ContourError

__all__ = ["Matching", "arc_parameters", "match_contour"]


def arc_parameters(points: np.ndarray) -> np.ndarray:
    """Eq. 4: normalised cumulative arc length of a closed polygon, ``t_0 = 0`` (``t_m = 1`` implied)."""
    p = np.asarray(points, float)
    seg = np.linalg.norm(np.roll(p, -1, axis=0) - p, axis=1)
    total = seg.sum()
    if total <= 0:
        raise ContourError("a contour of zero length cannot be matched")
    return np.concatenate([[0.0], np.cumsum(seg[:-1])]) / total


@dataclass
class Matching:
    """One-to-one correspondence between contour vertices and points of the template polygon."""

    template_points: np.ndarray  #: (m, 2) partner of each P_i on the template polygon
    corners: np.ndarray  #: (n,) index of the contour vertex matched to each corner Q_j
    t_contour: np.ndarray  #: (m,) eq. 4 parameters of P
    t_template: np.ndarray  #: (n,) eq. 4 parameters of Q


def match_contour(contour: np.ndarray, template: np.ndarray) -> Matching:
    """Match contour ``P`` (m, d) to template polygon ``Q`` (n, 2) as described in the module docstring."""
    P = np.asarray(contour, float)
    Q = np.asarray(template, float)
    m, n = len(P), len(Q)
    if m < n:
        raise ContourError(f"a contour of {m} points cannot be matched to a template slice of {n} corners; "
                           "subdivide it first")
    tP = arc_parameters(P)
    tQ = arc_parameters(Q)
    corners = np.zeros(n, np.int64)
    i = 1
    for j in range(1, n):
        while i < m and tP[i] <= tQ[j]:
            i += 1
        # candidates P_{i-1} and P_i (P_m would be P_0, not allowed)
        if i >= m or abs(tP[i - 1] - tQ[j]) <= abs(tP[i] - tQ[j]):
            c = i - 1
        else:
            c = i
        lo, hi = corners[j - 1] + 1, m - (n - j)
        corners[j] = min(max(c, lo), hi)
        i = max(i, corners[j] + 1)
    out = np.empty((m, Q.shape[1]))
    bounds = np.append(corners, m)  # the last segment runs back to P_m = P_0
    tQe = np.append(tQ, 1.0)
    Qe = np.vstack([Q, Q[:1]])
    for j in range(n):
        a, b = bounds[j], bounds[j + 1]
        out[a] = Q[j]
        if b - a > 1:
            ts = tP[a + 1:b]
            lam = (ts - tQe[j]) / (tQe[j + 1] - tQe[j])  # eq. 5 with tQ_{j-1} in the numerator
            lam = np.clip(lam, 0.0, 1.0)
            out[a + 1:b] = Qe[j] + lam[:, None] * (Qe[j + 1] - Qe[j])
    return Matching(out, corners, tP, tQ)
