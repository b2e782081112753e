"""Bezier curves (thesis eq. 12-13): Bernstein basis, adaptive sampling, the fit to a path."""

from __future__ import annotations

import functools

import numpy as np

from ..errors import ParameterError
from .geometry import arc_fractions, polyline_lengths

__all__ = ["bernstein_matrix", "bezier_path_residuals", "bezier_segments", "fit_bezier_controls"]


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


def _project_onto_bezier(P, X, samples: int = 256) -> np.ndarray:
    """Parameters (K,) of the points of curve ``P`` (d+1, 3) nearest to points ``X`` (K, 3).

    Started at the nearest of ``samples + 1`` uniform curve samples and refined by Newton's method on
    ``(Q(u) - X) . Q'(u) = 0`` within [0, 1] (quadratic convergence; stops when no parameter moves by
    1e-14, at most 50 steps).
    """
    d = len(P) - 1
    ug = np.linspace(0.0, 1.0, samples + 1)
    g = bernstein_matrix(d, ug) @ P
    u = ug[np.argmin(((X[:, None] - g[None]) ** 2).sum(-1), axis=1)]
    D1 = d * np.diff(P, axis=0)
    D2 = (d - 1) * np.diff(D1, axis=0)
    for _ in range(50):
        q = bernstein_matrix(d, u) @ P - X
        t1 = bernstein_matrix(d - 1, u) @ D1
        t2 = bernstein_matrix(d - 2, u) @ D2 if d > 1 else np.zeros_like(t1)
        h = (t1 * t1).sum(-1) + (q * t2).sum(-1)
        ok = h > 0.0
        u_new = np.clip(u - np.where(ok, (q * t1).sum(-1) / np.where(ok, h, 1.0), 0.0), 0.0, 1.0)
        done = np.max(np.abs(u_new - u)) < 1e-14
        u = u_new
        if done:
            break
    return u


def _to_polyline(Y, X) -> np.ndarray:
    """Vectors (M, 3) from the nearest points of polyline ``X`` (K, 3) to points ``Y`` (M, 3)."""
    A, AB = X[:-1], np.diff(X, axis=0)
    ab2 = np.maximum((AB * AB).sum(-1), np.finfo(float).tiny)
    t = np.clip(((Y[:, None] - A[None]) * AB[None]).sum(-1) / ab2[None], 0.0, 1.0)
    v = Y[:, None] - (A[None] + t[..., None] * AB[None])
    return v[np.arange(len(Y)), np.argmin((v * v).sum(-1), axis=1)]


def _chord_least_squares(X, degree: int) -> np.ndarray:
    """Control points (ends clamped) of the linear least squares at chord-length parameters.

    Solved for the control points' offsets from the straight line's (evenly spaced on the chord),
    so a path of too few points for the degree (K < degree + 1: the minimum-norm solution) gets the
    straight line, not control points at the world origin."""
    P = np.linspace(X[0], X[-1], degree + 1)
    if degree > 1:
        B = bernstein_matrix(degree, arc_fractions(X))
        P[1:-1] += np.linalg.lstsq(B[:, 1:-1], X - B @ P, rcond=None)[0]
    return P


def bezier_path_residuals(P, path, samples: int = 128) -> np.ndarray:
    """Two-sided residual vector of curve ``P`` against polyline ``path``.

    The path points' offsets from the curve (each over sqrt(K)) and the offsets of ``samples + 1``
    uniform-in-u curve points from the path polyline (each over sqrt(samples + 1)): its squared norm
    is the mean squared distance path -> curve plus the mean squared distance curve -> path.
    """
    X = np.asarray(path, float)
    P = np.asarray(P, float)
    r1 = bernstein_matrix(len(P) - 1, _project_onto_bezier(P, X)) @ P - X
    c = bernstein_matrix(len(P) - 1, np.linspace(0.0, 1.0, samples + 1)) @ P
    r2 = _to_polyline(c, X)
    return np.concatenate([r1.ravel() / np.sqrt(len(X)), r2.ravel() / np.sqrt(samples + 1)])


def fit_bezier_controls(path, degree: int, samples: int = 128, max_evaluations: int = 2000) -> np.ndarray:
    """The Bezier curve of a degree nearest to a path both ways, ends clamped to the path's ends.

    Minimises, over the free control points, the mean squared distance of the path's points to the
    curve plus the mean squared distance of the curve (``samples + 1`` points uniform in u) to the
    path polyline (:func:`bezier_path_residuals`), by ``scipy.optimize.least_squares`` (trust region)
    from the linear least squares at chord-length parameters (The NURBS Book 9.4.1). The second term
    makes the problem well posed: a one-sided, orthogonal-distance fit (path -> curve only) lets the
    curve leave the path between or beyond its points, and on paths of few points its control points
    ran away without bound (the inferior gemellus's cubic: 96 cm from its 7 cm path after 50,000
    iterations); here any such excursion costs its squared distance, so a minimiser exists at finite
    control points, and the solver stops on its tolerances (a step under 1e-10 of the path's size),
    not on a cap (:class:`ParameterError` if ``max_evaluations`` is reached).

    Parameters
    ----------
    path : (K, 3) float
        Points to fit [m], first = curve start, last = curve end (K >= 2).
    degree : int
        2 (quadratic) or 3 (cubic); any degree >= 1 works (1: the chord).

    Returns
    -------
    (degree + 1, 3) float
        Control points [m], ``[path[0], P_1, ..., P_{d-1}, path[-1]]``.
    """
    X = np.asarray(path, float)
    if degree < 1:
        raise ParameterError(f"Bezier degree must be >= 1, got {degree}")
    if X.ndim != 2 or X.shape[1] != 3 or len(X) < 2:
        raise ParameterError(f"a Bezier fit needs a (K >= 2, 3) path of points, got shape {X.shape}")
    if not np.isfinite(X).all():
        bad = np.flatnonzero(~np.isfinite(X).all(axis=1))
        raise ParameterError(f"a Bezier fit needs finite points; path points {bad.tolist()} are NaN or infinite")
    return _fit_cached(np.ascontiguousarray(X).tobytes(), len(X), int(degree), int(samples),
                       int(max_evaluations)).copy()


@functools.lru_cache(maxsize=256)
def _fit_cached(key: bytes, k: int, degree: int, samples: int, max_evaluations: int) -> np.ndarray:
    """:func:`fit_bezier_controls` of the path whose float64 bytes are ``key`` (a study fits the same
    rest path for every sweep and variant)."""
    from scipy.optimize import least_squares

    X = np.frombuffer(key, dtype=float).reshape(k, 3)
    P = _chord_least_squares(X, degree)
    if degree == 1:
        return P
    size = float(np.linalg.norm(X.max(0) - X.min(0)))

    def residuals(z):
        Q = P.copy()
        Q[1:-1] = z.reshape(degree - 1, 3)
        return bezier_path_residuals(Q, X, samples)

    sol = least_squares(residuals, P[1:-1].ravel(), x_scale=max(size, 1e-12), xtol=1e-10, ftol=1e-12,
                        gtol=1e-12, max_nfev=max_evaluations)
    if sol.status == 0:
        raise ParameterError(f"the degree-{degree} Bezier fit of a {len(X)}-point path did not converge in "
                             f"{max_evaluations} evaluations")
    P[1:-1] = sol.x.reshape(degree - 1, 3)
    return P
