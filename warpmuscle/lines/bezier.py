"""Bezier curves (thesis eq. 12-13): Bernstein basis, adaptive sampling, least-squares fit."""

from __future__ import annotations

import numpy as np

from ..errors import ParameterError
from .constants import _EPS
from .geometry import arc_fractions, polyline_lengths

__all__ = ["bernstein_matrix", "bezier_segments", "fit_bezier_controls"]


def bernstein_matrix(degree: int, u) -> np.ndarray:
    """Bernstein basis ``B_j^d(u)`` (thesis eq. 13) at parameters ``u`` (n,): shape (n, degree + 1)."""
    from math import comb

    u = np.asarray(u, float)[:, None]
    j = np.arange(degree + 1)
    binom = np.array([comb(degree, k) for k in j], float)
    return binom * u ** j * (1 - u) ** (degree - j)


def _bezier_curve_lengths(control, n: int) -> np.ndarray:
    """Lengths [m] of Bezier curves ``control`` (..., d+1, 3) sampled with n uniform segments."""
    B = bernstein_matrix(control.shape[-2] - 1, np.linspace(0.0, 1.0, n + 1))
    return polyline_lengths(np.einsum("pc,...cx->...px", B, control))


def bezier_segments(control, tol: float = 1e-6, n_min: int = 16, n_max: int = 1 << 16) -> int:
    """Number of uniform-in-``u`` segments whose polyline length is within ``tol`` [m] of the curve.

    The chord polyline's length error falls as ``C / n^2``, so ``(L_2n - L_n) / 3`` estimates the
    error of ``L_2n`` (Richardson); ``n`` is doubled until that estimate is under ``tol / 10`` for
    every curve of the batch, and the final ``2n`` is returned.

    Parameters
    ----------
    control : (..., d + 1, 3) float
        Control points [m] (ends included), any batch shape (e.g. all frames).
    tol : float
        Length tolerance [m].
    """
    control = np.asarray(control, float)
    n = n_min
    L = _bezier_curve_lengths(control, n)
    while True:
        L2 = _bezier_curve_lengths(control, 2 * n)
        if np.max(np.abs(L2 - L)) / 3.0 < tol / 10.0 or 2 * n >= n_max:
            return 2 * n
        n, L = 2 * n, L2


def _bezier_eval(P, u, order=0):
    """Bezier point / derivative of control points P (d+1, 3) at parameters u (k,)."""
    D = P
    for _ in range(order):
        D = (len(D) - 1) * np.diff(D, axis=0)
    if len(D) == 0:
        return np.zeros((len(u), 3))
    return bernstein_matrix(len(D) - 1, u) @ D


def fit_bezier_controls(path, degree: int, max_iter: int = 500, tol: float = 1e-13) -> np.ndarray:
    """Least-squares Bezier fit to a path, ends clamped to the path's ends.

    Parameters start at the normalised chord length and are corrected by Newton projection of each
    path point onto the current curve, alternating with the linear least-squares solve for the
    free control points, until no parameter moves by more than ``tol``: at convergence the fit
    minimises the sum of squared point-to-curve distances.

    Parameters
    ----------
    path : (K, 3) float
        Points to fit [m], first = curve start, last = curve end (K >= degree + 1 advised).
    degree : int
        2 (quadratic) or 3 (cubic); any degree >= 1 works.

    Returns
    -------
    (degree + 1, 3) float
        Control points [m], ``[path[0], P_1, ..., P_{d-1}, path[-1]]``.
    """
    X = np.asarray(path, float)
    if degree < 1:
        raise ParameterError(f"Bezier degree must be >= 1, got {degree}")
    u = arc_fractions(X)
    P = np.empty((degree + 1, 3))
    P[0], P[-1] = X[0], X[-1]
    for _ in range(max_iter):
        B = bernstein_matrix(degree, u)
        if degree > 1:
            rhs = X - np.outer(B[:, 0], X[0]) - np.outer(B[:, -1], X[-1])
            P[1:-1] = np.linalg.lstsq(B[:, 1:-1], rhs, rcond=None)[0]
        q = _bezier_eval(P, u) - X
        d1 = _bezier_eval(P, u, 1)
        d2 = _bezier_eval(P, u, 2)
        den = (d1 * d1).sum(-1) + (q * d2).sum(-1)
        du = np.where(np.abs(den) > _EPS, (q * d1).sum(-1) / np.where(np.abs(den) > _EPS, den, 1.0), 0.0)
        du[0] = du[-1] = 0.0
        u_new = np.clip(u - du, 0.0, 1.0)
        step = np.max(np.abs(u_new - u))
        u = u_new
        if step < tol:
            break
    B = bernstein_matrix(degree, u)
    if degree > 1:
        rhs = X - np.outer(B[:, 0], X[0]) - np.outer(B[:, -1], X[-1])
        P[1:-1] = np.linalg.lstsq(B[:, 1:-1], rhs, rcond=None)[0]
    return P
