"""Action lines of a muscle over a joint sweep, their lengths, moment arms and metrics.

Thesis Sections 4 (action lines), 5 (moment arms) and 6.2 (comparison), in numpy.

Inputs are two dataclasses: :class:`Kinematics` (the swept joint's angles and every bone's world
pose as a function of the angle) and :class:`MuscleFrames` (attachment centroids, fibre nodes,
contours and the template centre at every frame, plus the same at the rest pose).
:func:`compute_action_lines` builds every line type for every frame, :func:`compute_moment_arms`
differentiates them with three methods, :func:`metrics_table` compares each line with the fibres.
:func:`analyse_muscle` does all three.

Line types (``LINE_TYPES``)
---------------------------
``straight``
    Origin centroid to insertion centroid.
``via_points``
    Origin centroid -> via points fixed in bone frames -> insertion centroid. The scene's via
    points when it gives them (``MuscleFrames.via_points``); otherwise two points on the rest
    fibre-centroid path at 1/3 and 2/3 of its arc length, each fixed in the nearer (by arc length)
    of the origin and insertion bones: the 1/3 point in the origin bone, the 2/3 point in the
    insertion bone.
``quadratic``, ``cubic``
    Bezier curves (thesis eq. 12-13) from the origin to the insertion centroid with one / two
    bone-fixed control points. The control points are chosen once, at rest, as the least-squares
    fit of the curve to the rest fibre-centroid path (ends clamped to the rest centroids; parameters
    start at normalised chord length and are corrected by orthogonal projection onto the curve
    until they stop moving, so the fit minimises the point-to-curve distances). Each control point
    is then fixed in the frame of the nearer bone, nearer meaning: the arc-length fraction of its
    closest point on the rest path is <= 0.5 (origin bone) or > 0.5 (insertion bone). A curve is
    evaluated as a polyline of ``n`` uniform-in-``u`` segments, ``n`` doubled until the Richardson
    estimate of the length error is under a tenth of ``bezier_tol`` (1e-6 m) on every frame
    (:func:`bezier_segments`).
``fibres``
    One polyline per fibre through its own nodes (slice 0 ... slice S-1): the ground truth,
    lengths (F, n_fibres).
``contour_center``, ``fiber_centroid``, ``template_center``
    Polylines through the mean of each slice's contour points, the mean of each slice's fibre
    nodes, or the given template centre, recomputed from the deformed data every frame. All lines
    share the same ends: the first and last slice points (the outlines of the attachment areas)
    are replaced by the origin and insertion centroids, so these lines run
    ``origin centroid -> slices 1..S-2 -> insertion centroid``.
``adaptive_<T>deg``
    The adaptive line (thesis 4.3, 6.1.2) for each threshold ``T``; see :func:`adaptive_lines` and
    :func:`apply_adaptive_rules`. Choices made where the thesis is silent: the via points start as
    the interior fibre-centroid points of frame 0, the first half by arc length fixed in the origin
    bone and the second half in the insertion bone; the rules run from frame 1 on; within a frame
    one rule is applied at a time (merges before splits, the first via point from the origin
    first) until none applies; a merged via point goes in the bone of the origin-side one of the
    pair; a lone via point is never merged; split children keep the removed point's bone; new
    points take their angle at creation as starting angle; ``max_via_points`` and
    ``max_ops_per_frame`` cap a run, which is then flagged and its topology frozen. The thesis'
    midpoint merge does not invert a split exactly (it lands at ``(A + 2p + B) / 4``);
    ``AdaptiveSettings.merge_restores_split`` makes the merge of a split's two children restore
    the split via point exactly.

Moment arms
-----------
Every method returns metres with OpenSim's sign, ``r = -dL/dq`` (``SIGN_CONVENTION``). The thesis
(eq. 14) reported ``+dl/dtheta`` in cm: multiply by -100 to compare with its figures.

- :func:`moment_arm_fd`: the thesis method, finite differences of the length along the sweep,
  and :func:`smooth_poly` for its 4th-degree "Poly" curves.
- :func:`moment_arm_fixed_topology`: at each frame the frame's points are held fixed in their bone
  frames and the bones are moved by +-h through ``Kinematics.poses``; central difference.
- :func:`moment_arm_virtual_work`: the analytic virtual-work moment arm of the same frozen point set
  (the derivative of the frozen length, the moment of the unit tension about the joint axis).

Bone attachment of deformable points (fixed-topology and virtual-work methods only): at each frame
every point of ``fibres``, ``contour_center``, ``fiber_centroid`` and ``template_center`` is fixed in
the origin bone if its arc-length fraction along its own polyline (for fibres: along its fibre) is
<= 0.5, else in the insertion bone.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable, Sequence

import numpy as np

from .errors import ParameterError, suggest

__all__ = [
    "SIGN_CONVENTION",
    "LINE_TYPES",
    "DEFAULT_THRESHOLDS_DEG",
    "MOMENT_ARM_METHODS",
    "Kinematics",
    "MuscleFrames",
    "ActionLine",
    "AdaptiveSettings",
    "AdaptiveResult",
    "LineAnalysis",
    "polyline_lengths",
    "bernstein_matrix",
    "bezier_segments",
    "fit_bezier_controls",
    "arc_fractions",
    "via_point_angles",
    "apply_adaptive_rules",
    "adaptive_lines",
    "compute_action_lines",
    "moment_arm_fd",
    "smooth_poly",
    "moment_arm_fixed_topology",
    "moment_arm_virtual_work",
    "compute_moment_arms",
    "line_metrics",
    "metrics_table",
    "analyse_muscle",
]

SIGN_CONVENTION = ("moment arm r = -dL/dq [m] (OpenSim); positive when shortening the line "
                   "increases q. The thesis reported +dl/dtheta in cm, i.e. -100 * r.")

LINE_TYPES = ("straight", "via_points", "quadratic", "cubic", "fibres", "contour_center",
              "fiber_centroid", "template_center")

DEFAULT_THRESHOLDS_DEG = (1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 15, 20)

#: moment-arm methods in the tables: FD raw, FD smoothed (thesis "Poly"), fixed topology, virtual work
MOMENT_ARM_METHODS = ("fd", "fd_poly", "fixed_topology", "virtual_work")

_EPS = 1e-15


# --------------------------------------------------------------------------------------------
# inputs
# --------------------------------------------------------------------------------------------

def _as_pose(p):
    """(R, t) arrays from a tuple or an object with ``.R`` and ``.t`` (e.g. kinematics.Pose)."""
    if hasattr(p, "R") and hasattr(p, "t"):
        R, t = p.R, p.t
    else:
        R, t = p
    return np.asarray(R, float), np.asarray(t, float)


@dataclass
class Kinematics:
    """The swept joint and the bones' world poses along it.

    Attributes
    ----------
    angles : (F,) float
        The swept joint's value at every frame [rad].
    poses : callable
        ``poses(angles (k,)) -> {body: (R (k, 3, 3), t (k, 3))}``: every body's world pose
        ``x_world = R @ x_body + t`` [m] at any joint values (the simulator's bones). Values may also
        be objects with ``.R`` and ``.t`` (:class:`warpmuscle.kinematics.Pose`).
    joint : str
        Name of the swept joint (for tables).
    rest_angle : float
        Joint value of the rest pose at which ``MuscleFrames.rest_*`` were taken [rad]; used when
        ``rest_poses`` is None.
    rest_poses : dict or None
        ``{body: (R (3, 3), t (3,))}`` of the rest pose; default ``poses([rest_angle])``.
    pose_derivatives : callable or None
        Optional analytic ``angles (k,) -> {body: (dR/dq (k, 3, 3), dt/dq (k, 3))}``; default:
        central differences of ``poses`` with the step ``h`` of the caller.
    frame_poses : dict
        ``poses(angles)``, cached (computed when not given).
    """

    angles: np.ndarray
    poses: Callable
    joint: str = "joint"
    rest_angle: float = 0.0
    rest_poses: dict | None = None
    pose_derivatives: Callable | None = None
    frame_poses: dict | None = None
    _shifted: dict = field(default_factory=dict, init=False, repr=False)

    def __post_init__(self):
        self.angles = np.atleast_1d(np.asarray(self.angles, float))
        if self.angles.ndim != 1 or not np.isfinite(self.angles).all():
            raise ParameterError("Kinematics.angles must be a finite (F,) array [rad]")
        if self.frame_poses is None:
            self.frame_poses = self.poses_at(self.angles)
        else:
            self.frame_poses = {k: _as_pose(v) for k, v in self.frame_poses.items()}
        if self.rest_poses is None:
            rp = self.poses_at(np.array([float(self.rest_angle)]))
            self.rest_poses = {k: (R[0], t[0]) for k, (R, t) in rp.items()}
        else:
            self.rest_poses = {k: tuple(np.asarray(a, float) for a in _as_pose(v))
                               for k, v in self.rest_poses.items()}

    @property
    def frames(self) -> int:
        """Number of frames F."""
        return len(self.angles)

    def poses_at(self, angles) -> dict:
        """``{body: (R (k, 3, 3), t (k, 3))}`` at joint values ``angles`` (k,) [rad]."""
        a = np.atleast_1d(np.asarray(angles, float))
        out = {}
        for k, v in self.poses(a).items():
            R, t = _as_pose(v)
            out[k] = (np.broadcast_to(R, (len(a), 3, 3)), np.broadcast_to(t, (len(a), 3)))
        return out

    @staticmethod
    def _stack(poses: dict, bodies: Sequence[str]):
        for b in bodies:
            if b not in poses:
                raise ParameterError(f"body '{b}' has no pose{suggest(b, poses)}")
        R = np.stack([poses[b][0] for b in bodies])
        t = np.stack([poses[b][1] for b in bodies])
        return R, t

    def frame_stack(self, bodies: Sequence[str]):
        """R (nb, F, 3, 3), t (nb, F, 3) [m] of ``bodies`` at the sweep's frames."""
        return self._stack(self.frame_poses, bodies)

    def rest_stack(self, bodies: Sequence[str]):
        """R (nb, 3, 3), t (nb, 3) [m] of ``bodies`` at the rest pose."""
        return self._stack(self.rest_poses, bodies)

    def shifted_stack(self, bodies: Sequence[str], h: float):
        """Poses at ``angles + h`` and ``angles - h``: ((R+, t+), (R-, t-)), each (nb, F, ...)."""
        key = float(h)
        if key not in self._shifted:
            self._shifted[key] = (self.poses_at(self.angles + h), self.poses_at(self.angles - h))
        plus, minus = self._shifted[key]
        return self._stack(plus, bodies), self._stack(minus, bodies)

    def velocity_field(self, bodies: Sequence[str], h: float = 1e-4):
        """Rigid velocity field of each body per unit joint rate, at every frame.

        A world point ``p`` fixed in body ``b`` moves at ``dp/dq = W[b] @ (p - t[b]) + dt[b]``.

        Returns
        -------
        W : (nb, F, 3, 3)
            ``dR/dq @ R^T`` [1/rad] (skew-symmetric: ``W x = omega x x``).
        dt : (nb, F, 3)
            ``dt/dq`` [m/rad].
        """
        R, t = self.frame_stack(bodies)
        if self.pose_derivatives is not None:
            d = {}
            for k, v in self.pose_derivatives(self.angles).items():
                a, b = _as_pose(v)
                d[k] = (np.broadcast_to(a, R.shape[1:]), np.broadcast_to(b, t.shape[1:]))
            dR, dt = self._stack(d, bodies)
        else:
            (Rp, tp), (Rm, tm) = self.shifted_stack(bodies, h)
            dR, dt = (Rp - Rm) / (2 * h), (tp - tm) / (2 * h)
        W = dR @ np.swapaxes(R, -1, -2)
        W = 0.5 * (W - np.swapaxes(W, -1, -2))  # exact rigid motion: keep the skew part
        return W, dt


@dataclass
class MuscleFrames:
    """One muscle's geometry at every frame of a sweep, and at rest.

    Attributes
    ----------
    origin_body, insertion_body : str
        Bodies carrying the origin and insertion areas.
    origin_centroid, insertion_centroid : (F, 3) float
        Centroids of the attachment areas [m] (they move rigidly with their bones).
    fibre_nodes : (F, S, n_fibres, 3) float
        Fibre nodes [m]; slice 0 at the origin, slice S-1 at the insertion.
    rest_origin_centroid, rest_insertion_centroid : (3,) float
        The same at the rest pose [m].
    rest_fibre_nodes : (S, n_fibres, 3) float
        Fibre nodes at the rest pose [m] (they choose the bone-fixed points).
    contour_points : list of S arrays (F, m_k, 3), optional
        Contour points of every slice [m]; the ``contour_center`` line is skipped when None.
    template_centre : (F, S, 3) float, optional
        Morphed template centre per slice [m]; the ``template_center`` line is skipped when None.
    rest_contour_points, rest_template_centre : optional
        Rest versions (kept for completeness; not needed by any line).
    via_points : list of (body, (3,) position in the body frame [m]), optional
        The scene's via points for the ``via_points`` line; chosen automatically when None.
    name : str
        Muscle name (for tables).
    """

    origin_body: str
    insertion_body: str
    origin_centroid: np.ndarray
    insertion_centroid: np.ndarray
    fibre_nodes: np.ndarray
    rest_origin_centroid: np.ndarray
    rest_insertion_centroid: np.ndarray
    rest_fibre_nodes: np.ndarray
    contour_points: list | None = None
    template_centre: np.ndarray | None = None
    rest_contour_points: list | None = None
    rest_template_centre: np.ndarray | None = None
    via_points: list | None = None
    name: str = "muscle"

    def __post_init__(self):
        self.origin_centroid = np.asarray(self.origin_centroid, float)
        self.insertion_centroid = np.asarray(self.insertion_centroid, float)
        self.fibre_nodes = np.asarray(self.fibre_nodes, float)
        self.rest_origin_centroid = np.asarray(self.rest_origin_centroid, float).reshape(3)
        self.rest_insertion_centroid = np.asarray(self.rest_insertion_centroid, float).reshape(3)
        self.rest_fibre_nodes = np.asarray(self.rest_fibre_nodes, float)
        F = self.origin_centroid.shape[0]
        if self.fibre_nodes.ndim != 4 or self.fibre_nodes.shape[0] != F or self.fibre_nodes.shape[-1] != 3:
            raise ParameterError(f"muscle '{self.name}': fibre_nodes must be (F={F}, S, n_fibres, 3), "
                                 f"got {self.fibre_nodes.shape}")
        if self.fibre_nodes.shape[1] < 2:
            raise ParameterError(f"muscle '{self.name}': need at least 2 slices")
        if self.insertion_centroid.shape != (F, 3) or self.origin_centroid.shape != (F, 3):
            raise ParameterError(f"muscle '{self.name}': centroids must be (F, 3)")
        if self.rest_fibre_nodes.shape != self.fibre_nodes.shape[1:]:
            raise ParameterError(f"muscle '{self.name}': rest_fibre_nodes must be (S, n_fibres, 3)")
        if self.template_centre is not None:
            self.template_centre = np.asarray(self.template_centre, float)
        if self.contour_points is not None:
            self.contour_points = [np.asarray(c, float) for c in self.contour_points]
            if len(self.contour_points) != self.fibre_nodes.shape[1]:
                raise ParameterError(f"muscle '{self.name}': contour_points needs one array per slice")

    @property
    def frames(self) -> int:
        """Number of frames F."""
        return self.origin_centroid.shape[0]

    @property
    def slices(self) -> int:
        """Number of slices S."""
        return self.fibre_nodes.shape[1]


# --------------------------------------------------------------------------------------------
# geometry helpers
# --------------------------------------------------------------------------------------------

def polyline_lengths(points) -> np.ndarray:
    """Lengths [m] of polylines ``points`` (..., P, 3) [m]; shape (...)."""
    p = np.asarray(points, float)
    return np.linalg.norm(np.diff(p, axis=-2), axis=-1).sum(axis=-1)


def arc_fractions(points) -> np.ndarray:
    """Normalised arc length (0 at the first point, 1 at the last) of polylines (..., P, 3); (..., P)."""
    seg = np.linalg.norm(np.diff(points, axis=-2), axis=-1)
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
    dist = np.linalg.norm(q[:, None, :] - x, axis=-1)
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


# --------------------------------------------------------------------------------------------
# Bezier curves
# --------------------------------------------------------------------------------------------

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


# --------------------------------------------------------------------------------------------
# action lines
# --------------------------------------------------------------------------------------------

@dataclass
class ActionLine:
    """One action line type over all frames, as bone-attached carrier points.

    The line's polyline points are ``weights @ carriers`` (the carriers themselves when ``weights``
    is None; the Bernstein matrix for Bezier curves, whose carriers are the control points).

    Attributes
    ----------
    name : str
        Line type, e.g. ``"cubic"`` or ``"adaptive_3deg"``.
    carriers : (F, B, C, 3) float
        World positions of the carrier points at every frame [m]; B = n_fibres for ``fibres``, 1
        otherwise. Padded lines (adaptive) repeat their last point.
    carrier_body : (F, B, C) int
        Index into ``body_names`` of the bone each carrier is fixed in at that frame (used by the
        fixed-topology and virtual-work moment arms).
    body_names : list of str
    weights : (P, C) float or None
    lengths : (F, B) float
        Line lengths [m].
    info : dict
        Extras (Bezier ``segments``, adaptive ``via_point_count`` (F,), ``blown_up``, ...).
    """

    name: str
    carriers: np.ndarray
    carrier_body: np.ndarray
    body_names: list
    weights: np.ndarray | None = None
    lengths: np.ndarray | None = None
    info: dict = field(default_factory=dict)

    def __post_init__(self):
        if self.lengths is None:
            self.lengths = polyline_lengths(self.points(self.carriers))

    def points(self, carriers=None) -> np.ndarray:
        """Polyline points (F, B, P, 3) [m] of ``carriers`` (default: this line's)."""
        c = self.carriers if carriers is None else carriers
        if self.weights is None:
            return c
        return np.einsum("pc,fbcx->fbpx", self.weights, c)


def _single(points, body, name, body_names, **info):
    """ActionLine of one polyline per frame: points (F, P, 3), body (P,) or (F, P) ints."""
    F, P = points.shape[:2]
    body = np.broadcast_to(np.asarray(body, int), (F, P))
    return ActionLine(name, points[:, None].copy(), body[:, None].copy(), list(body_names), info=dict(info))


def _arc_bodies(points, origin: int = 0, insertion: int = 1):
    """Bone index per point from its arc-length fraction along its polyline: <= 0.5 origin."""
    return np.where(arc_fractions(points) <= 0.5, origin, insertion)


def _to_local(R, t, p):
    """Body-frame coordinates of world points p (..., 3) for a pose R (3, 3), t (3,)."""
    return (p - t) @ R


def _rest_centroid_path(muscle: MuscleFrames) -> np.ndarray:
    """Rest fibre-centroid path (S, 3): origin centroid, interior slice centroids, insertion centroid."""
    c = muscle.rest_fibre_nodes.mean(axis=1)
    return np.concatenate([muscle.rest_origin_centroid[None], c[1:-1], muscle.rest_insertion_centroid[None]])


def _slice_line(centres, muscle: MuscleFrames, name: str, body_names) -> ActionLine:
    """Deformable line ``origin centroid -> centres[:, 1:-1] -> insertion centroid`` (centres (F, S, 3))."""
    pts = np.concatenate([muscle.origin_centroid[:, None], centres[:, 1:-1], muscle.insertion_centroid[:, None]],
                         axis=1)
    return _single(pts, _arc_bodies(pts), name, body_names, deformable=True)


def _bone_fixed_world(kin: Kinematics, bodies, body_idx, local):
    """World positions (F, k, 3) of body-frame points local (k, 3), body index body_idx (k,)."""
    R, t = kin.frame_stack(bodies)
    out = np.empty((kin.frames, len(local), 3))
    for j, (b, x) in enumerate(zip(body_idx, local)):
        out[:, j] = R[b] @ x + t[b]
    return out


def _fix_at_rest(kin, bodies, body_idx, points):
    """Body-frame coordinates (k, 3) of rest world points (k, 3) fixed in bodies[body_idx]."""
    R, t = kin.rest_stack(bodies)
    return np.stack([_to_local(R[b], t[b], p) for b, p in zip(body_idx, points)])


def _bezier_line(kin, muscle, degree, body_names, tol):
    path = _rest_centroid_path(muscle)
    ctrl = fit_bezier_controls(path, degree)
    inner = ctrl[1:-1]
    body_idx = np.where(_closest_fraction(path, inner) <= 0.5, 0, 1)
    local = _fix_at_rest(kin, body_names, body_idx, inner)
    inner_w = _bone_fixed_world(kin, body_names, body_idx, local)
    carriers = np.concatenate([muscle.origin_centroid[:, None], inner_w, muscle.insertion_centroid[:, None]], axis=1)
    n = bezier_segments(carriers, tol)
    W = bernstein_matrix(degree, np.linspace(0.0, 1.0, n + 1))
    bodies = np.concatenate([[0], body_idx, [1]])
    name = {2: "quadratic", 3: "cubic"}.get(degree, f"bezier{degree}")
    return ActionLine(name, carriers[:, None].copy(), np.broadcast_to(bodies, carriers.shape[:2])[:, None].copy(),
                      list(body_names), weights=W,
                      info={"segments": n, "rest_control_points": ctrl, "control_bodies": body_idx,
                            "control_local": local})


def _via_line(kin, muscle, body_names):
    if muscle.via_points:
        names = list(body_names)
        idx, local = [], []
        for b, x in muscle.via_points:
            if b not in names:
                names.append(b)
            idx.append(names.index(b))
            local.append(np.asarray(x, float).reshape(3))
        idx, local, auto = np.array(idx), np.array(local), False
    else:
        names = list(body_names)
        path = _rest_centroid_path(muscle)
        rest = np.stack([_point_at_fraction(path, 1 / 3), _point_at_fraction(path, 2 / 3)])
        idx = np.array([0, 1])  # 1/3 is nearer the origin, 2/3 nearer the insertion (by arc length)
        local, auto = _fix_at_rest(kin, names, idx, rest), True
    w = _bone_fixed_world(kin, names, idx, local)
    pts = np.concatenate([muscle.origin_centroid[:, None], w, muscle.insertion_centroid[:, None]], axis=1)
    return _single(pts, np.concatenate([[0], idx, [1]]), "via_points", names, automatic=auto,
                   via_bodies=idx, via_local=local)


# --------------------------------------------------------------------------------------------
# adaptive line
# --------------------------------------------------------------------------------------------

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
        ``(A + 2p + B) / 4`` for a split point ``p`` between neighbours ``A`` and ``B``).
    """

    thresholds_deg: tuple = DEFAULT_THRESHOLDS_DEG
    merge_below_deg: float = 5.0
    merge_above_deg: float = 175.0
    max_via_points: int = 1000
    max_ops_per_frame: int = 10000
    adapt_first_frame: bool = False
    merge_restores_split: bool = False

    def __post_init__(self):
        if len(self.thresholds_deg) == 0 or min(self.thresholds_deg) <= 0:
            raise ParameterError("thresholds_deg must be a non-empty list of positive angles [deg]")
        if not 0 <= self.merge_below_deg < self.merge_above_deg <= 180:
            raise ParameterError("need 0 <= merge_below_deg < merge_above_deg <= 180")
        if self.max_via_points < 1 or self.max_ops_per_frame < 1:
            raise ParameterError("max_via_points and max_ops_per_frame must be positive")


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
    cr = np.linalg.norm(np.cross(a, b), axis=-1)
    dt = (a * b).sum(-1)
    deg = (np.linalg.norm(a, axis=-1) < 1e-14) | (np.linalg.norm(b, axis=-1) < 1e-14)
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
    """Apply the adaptive line's merge and split rules at one frame until none applies.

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
        ``{"adaptive_<T>deg": ActionLine}``.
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


def _threshold_name(T) -> str:
    T = float(T)
    return f"adaptive_{int(T)}deg" if T == int(T) else f"adaptive_{T:g}deg"


def adaptive_lines(kin: Kinematics, muscle: MuscleFrames, settings: AdaptiveSettings = AdaptiveSettings(),
                   initial_via_points=None) -> AdaptiveResult:
    """Run the adaptive action line for every threshold in one pass over the frames.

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
            ang = np.arctan2(np.linalg.norm(np.cross(a, b), axis=-1), (a * b).sum(-1))
            ang = np.where((np.linalg.norm(a, axis=-1) < 1e-14) | (np.linalg.norm(b, axis=-1) < 1e-14), np.pi, ang)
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
        C = max(len(x) for x in rec_w[k])
        car = np.empty((F, 1, C, 3))
        cb = np.empty((F, 1, C), int)
        for f in range(F):
            n = len(rec_w[k][f])
            car[f, 0, :n], car[f, 0, n:] = rec_w[k][f], rec_w[k][f][-1]
            cb[f, 0, :n], cb[f, 0, n:] = rec_b[k][f], 1
        name = _threshold_name(T[k])
        lines[name] = ActionLine(name, car, cb, list(names),
                                 info={"threshold_deg": float(T[k]), "via_point_count": count[k].copy(),
                                       "blown_up": bool(blown[k]), "blowup_frame": int(blow_frame[k])})
    return AdaptiveResult(T, lines, count, merges, splits, blown, blow_frame)


# --------------------------------------------------------------------------------------------
# all lines of a muscle
# --------------------------------------------------------------------------------------------

def compute_action_lines(kin: Kinematics, muscle: MuscleFrames, *, thresholds_deg=DEFAULT_THRESHOLDS_DEG,
                         adaptive: AdaptiveSettings | None = None, bezier_tol: float = 1e-6,
                         lines: Sequence[str] | None = None):
    """Every action line of a muscle at every frame of a sweep.

    Parameters
    ----------
    kin : Kinematics
    muscle : MuscleFrames
    thresholds_deg : sequence of float
        Adaptive thresholds [deg] (ignored when ``adaptive`` is given).
    adaptive : AdaptiveSettings, optional
        Full adaptive settings.
    bezier_tol : float
        Length tolerance of the Bezier polylines [m].
    lines : sequence of str, optional
        Subset of ``LINE_TYPES`` plus ``"adaptive"`` (default: all available).

    Returns
    -------
    lines : dict
        ``{name: ActionLine}`` in the order of ``LINE_TYPES``, then ``adaptive_<T>deg``.
    adaptive : AdaptiveResult or None
    """
    if kin.frames != muscle.frames:
        raise ParameterError(f"muscle '{muscle.name}' has {muscle.frames} frames, kinematics {kin.frames}")
    want = set(LINE_TYPES + ("adaptive",)) if lines is None else set(lines)
    unknown = want - set(LINE_TYPES + ("adaptive",))
    if unknown:
        u = sorted(unknown)[0]
        raise ParameterError(f"unknown line type '{u}'{suggest(u, LINE_TYPES + ('adaptive',))}")
    names = [muscle.origin_body, muscle.insertion_body]
    if muscle.origin_body == muscle.insertion_body:
        raise ParameterError(f"muscle '{muscle.name}': origin and insertion are on the same body")
    out = {}
    O, I = muscle.origin_centroid, muscle.insertion_centroid
    if "straight" in want:
        out["straight"] = _single(np.stack([O, I], axis=1), [0, 1], "straight", names)
    if "via_points" in want:
        out["via_points"] = _via_line(kin, muscle, names)
    if "quadratic" in want:
        out["quadratic"] = _bezier_line(kin, muscle, 2, names, bezier_tol)
    if "cubic" in want:
        out["cubic"] = _bezier_line(kin, muscle, 3, names, bezier_tol)
    if "fibres" in want:
        car = np.swapaxes(muscle.fibre_nodes, 1, 2)  # (F, n_fibres, S, 3)
        out["fibres"] = ActionLine("fibres", car.copy(), _arc_bodies(car), list(names), info={"deformable": True})
    if "contour_center" in want and muscle.contour_points is not None:
        cc = np.stack([c.mean(axis=1) for c in muscle.contour_points], axis=1)  # (F, S, 3)
        out["contour_center"] = _slice_line(cc, muscle, "contour_center", names)
    if "fiber_centroid" in want:
        out["fiber_centroid"] = _slice_line(muscle.fibre_nodes.mean(axis=2), muscle, "fiber_centroid", names)
    if "template_center" in want and muscle.template_centre is not None:
        out["template_center"] = _slice_line(muscle.template_centre, muscle, "template_center", names)
    res = None
    if "adaptive" in want:
        settings = adaptive if adaptive is not None else AdaptiveSettings(thresholds_deg=tuple(thresholds_deg))
        res = adaptive_lines(kin, muscle, settings)
        out.update(res.lines)
    return out, res


# --------------------------------------------------------------------------------------------
# moment arms
# --------------------------------------------------------------------------------------------

def moment_arm_fd(lengths, angles) -> np.ndarray:
    """Moment arm by finite differences along the sweep (thesis eq. 14), OpenSim sign.

    ``r = -dL/dq`` [m] from ``np.gradient`` (second-order central differences inside, second-order
    one-sided at the ends; first order when F < 3). The thesis reported ``+dl/dtheta`` in cm.

    Parameters
    ----------
    lengths : (F, ...) float
        Lengths along the sweep [m].
    angles : (F,) float
        Joint angles [rad] (need not be uniform).

    Returns
    -------
    (F, ...) float
        Moment arms [m].
    """
    L = np.asarray(lengths, float)
    a = np.asarray(angles, float)
    if len(a) < 2:
        return np.full_like(L, np.nan)
    return -np.gradient(L, a, axis=0, edge_order=2 if len(a) >= 3 else 1)


def smooth_poly(values, angles, degree: int = 4) -> np.ndarray:
    """Least-squares polynomial in the angle through ``values`` (the thesis' "Poly" curves).

    Parameters
    ----------
    values : (F, ...) float
        E.g. moment arms [m]; NaN frames are left out of the fit.
    angles : (F,) float
        [rad]; mapped to [-1, 1] for conditioning.
    degree : int
        Polynomial degree (thesis: 4), lowered to F - 1 when there are fewer frames.

    Returns
    -------
    (F, ...) float
        The fitted polynomial at every frame (same unit as ``values``).
    """
    y = np.asarray(values, float)
    a = np.asarray(angles, float)
    span = np.ptp(a)
    x = (2 * (a - a.min()) / span - 1) if span > 0 else np.zeros_like(a)
    Y = y.reshape(len(a), -1)
    out = np.full_like(Y, np.nan)
    V = np.vander(x, min(degree, len(a) - 1) + 1, increasing=True)
    ok = np.isfinite(Y)
    full = ok.all(axis=0)
    if full.any():
        out[:, full] = V @ np.linalg.lstsq(V, Y[:, full], rcond=None)[0]
    for j in np.flatnonzero(~full):  # only columns with NaN frames
        m = ok[:, j]
        if m.sum() > 0:
            d = min(degree, int(m.sum()) - 1)
            out[:, j] = V[:, :d + 1] @ np.linalg.lstsq(V[m, :d + 1], Y[m, j], rcond=None)[0]
    return out.reshape(y.shape)


def moment_arm_fixed_topology(line: ActionLine, kin: Kinematics, h: float = 1e-4) -> np.ndarray:
    """Moment arm with each frame's point set frozen in its bone frames, OpenSim sign.

    At every frame the carriers are fixed in their bones (``line.carrier_body``), the bones are
    moved to the poses at ``q +- h`` through ``Kinematics.poses``, and
    ``r = -(L(q + h) - L(q - h)) / (2 h)`` [m] (the thesis' ``+dl/dtheta`` with the sign flipped).
    Deformable lines use the per-frame arc-length attachment described in the module docstring;
    Bezier lines move their control points and resample the curve with the same segments.

    Parameters
    ----------
    line : ActionLine
    kin : Kinematics
    h : float
        Joint step [rad].

    Returns
    -------
    (F, B) float
        Moment arms [m].
    """
    R, t = kin.frame_stack(line.body_names)
    (Rp, tp), (Rm, tm) = kin.shifted_stack(line.body_names, h)
    Rt = np.swapaxes(R, -1, -2)
    L = []
    for Rs, ts in ((Rp, tp), (Rm, tm)):
        A = Rs @ Rt
        c = ts - np.einsum("bfij,bfj->bfi", A, t)
        L.append(polyline_lengths(line.points(_apply_per_body(line.carriers, line.carrier_body, A, c))))
    return -(L[0] - L[1]) / (2 * h)


def moment_arm_virtual_work(line: ActionLine, kin: Kinematics, h: float = 1e-4) -> np.ndarray:
    """Analytic virtual-work moment arm of the frozen point set, OpenSim sign.

    With ``e_k`` the unit vector of segment ``k`` of the polyline, each point ``i`` carries the unit
    tension ``u_out - u_in = e_i - e_{i-1}`` (zero beyond the ends), and
    ``dL/dq = sum_i (u_in - u_out) . dp_i/dq``, so ``r = -dL/dq = sum_i (u_out - u_in) . dp_i/dq``:
    the virtual work of the unit tension on the bones per unit joint rotation; for a hinge
    ``dp/dq = axis x (p - c)`` and this is the moment of the unit tension about the axis
    (OpenSim's approach). ``dp/dq`` of a bone point comes from the pose derivative
    (:meth:`Kinematics.velocity_field`: analytic when ``pose_derivatives`` is given, else central
    differences of the poses with step ``h``). Bezier lines apply it to their fine polyline, whose
    point velocities are the Bernstein combinations of the control points' velocities.

    Returns
    -------
    (F, B) float
        Moment arms [m].
    """
    W, dt = kin.velocity_field(line.body_names, h)
    R, t = kin.frame_stack(line.body_names)
    c = dt - np.einsum("bfij,bfj->bfi", W, t)  # v(p) = W p + (dt - W t)
    v = _apply_per_body(line.carriers, line.carrier_body, W, c)
    p = line.points()
    if line.weights is not None:
        v = np.einsum("pc,fbcx->fbpx", line.weights, v)
    e = _unit(np.diff(p, axis=-2))  # (F, B, P-1, 3)
    z = np.zeros(e.shape[:-2] + (1, 3))
    tension = np.concatenate([e, z], axis=-2) - np.concatenate([z, e], axis=-2)  # u_out - u_in
    return (tension * v).sum(axis=(-1, -2))


def compute_moment_arms(lines: dict, kin: Kinematics, *, h: float = 1e-4, degree: int = 4,
                        methods: Sequence[str] = MOMENT_ARM_METHODS) -> dict:
    """Moment arms [m] (OpenSim sign) of every line by every method.

    Returns
    -------
    dict
        ``{line: {method: (F, B) array}}`` with methods among ``MOMENT_ARM_METHODS``: ``fd`` (raw
        finite differences along the sweep), ``fd_poly`` (``fd`` smoothed by a ``degree``
        polynomial), ``fixed_topology`` and ``virtual_work``.
    """
    bad = [m for m in methods if m not in MOMENT_ARM_METHODS]
    if bad:
        raise ParameterError(f"unknown moment-arm method '{bad[0]}'{suggest(bad[0], MOMENT_ARM_METHODS)}")
    out = {}
    for name, line in lines.items():
        d = {}
        if "fd" in methods or "fd_poly" in methods:
            fd = moment_arm_fd(line.lengths, kin.angles)
            if "fd" in methods:
                d["fd"] = fd
            if "fd_poly" in methods:
                d["fd_poly"] = smooth_poly(fd, kin.angles, degree)
        if "fixed_topology" in methods:
            d["fixed_topology"] = moment_arm_fixed_topology(line, kin, h)
        if "virtual_work" in methods:
            d["virtual_work"] = moment_arm_virtual_work(line, kin, h)
        out[name] = d
    return out


# --------------------------------------------------------------------------------------------
# metrics (thesis 6.2.1)
# --------------------------------------------------------------------------------------------

def line_metrics(moment_arm, fibre_moment_arms) -> dict:
    """Compare one line's moment arm with the fibres' (thesis 6.2.1).

    Parameters
    ----------
    moment_arm : (F,) float
        The line's moment arm [m].
    fibre_moment_arms : (F, n_fibres) float
        The fibres' moment arms by the same method [m].

    Returns
    -------
    dict
        With ``err = moment_arm - mean over fibres`` per frame (NaN frames left out):
        ``rms`` = sqrt(mean(err^2)) [m]; ``std`` = population standard deviation of err [m];
        ``rms_sum`` = sqrt(sum(err^2)) [m], the thesis' printed formula
        ``x_RMS = sqrt(x_1^2 + ... + x_n^2)`` (a root of the sum of squares, sqrt(n) * rms, not a
        mean); ``in_range`` = fraction of frames where the moment arm lies within the fibres'
        [min, max]; ``max_jump`` = largest |change| between consecutive frames [m];
        ``n_frames`` used.
    """
    r = np.asarray(moment_arm, float).reshape(-1)
    fm = np.asarray(fibre_moment_arms, float).reshape(len(r), -1)
    ok = np.isfinite(r) & np.isfinite(fm).all(axis=1)
    err = r[ok] - fm[ok].mean(axis=1)
    n = int(ok.sum())
    inside = (r[ok] >= fm[ok].min(axis=1)) & (r[ok] <= fm[ok].max(axis=1))
    jumps = np.abs(np.diff(r))
    jumps = jumps[np.isfinite(jumps)]
    return {
        "rms": float(np.sqrt(np.mean(err ** 2))) if n else np.nan,
        "std": float(np.std(err)) if n else np.nan,
        "rms_sum": float(np.sqrt(np.sum(err ** 2))) if n else np.nan,
        "in_range": float(inside.mean()) if n else np.nan,
        "max_jump": float(jumps.max()) if jumps.size else np.nan,
        "n_frames": n,
    }


def metrics_table(moment_arms: dict, *, muscle: str = "muscle", joint: str = "joint",
                  reference: str = "fibres", info: dict | None = None) -> list:
    """One row per (line, method) comparing the line with the fibres by the same method.

    Parameters
    ----------
    moment_arms : dict
        ``{line: {method: (F, B)}}`` from :func:`compute_moment_arms`; must hold ``reference``.
    muscle, joint : str
        Labels for the rows.
    reference : str
        The ground-truth line (its own rows are omitted).
    info : dict, optional
        ``{line: ActionLine.info}``; adaptive lines add ``max_via_points`` and ``blown_up``.

    Returns
    -------
    list of dict
        Columns ``muscle, joint, line, method, rms_cm, std_cm, in_range, max_jump_cm`` (cm, the
        moment arms' OpenSim sign), plus ``rms_sum_cm`` (the thesis' sum form, see
        :func:`line_metrics`) and ``n_frames``.
    """
    if reference not in moment_arms:
        raise ParameterError(f"metrics need the '{reference}' moment arms")
    rows = []
    for name, by_method in moment_arms.items():
        if name == reference:
            continue
        for method, r in by_method.items():
            if method not in moment_arms[reference]:
                continue
            m = line_metrics(np.asarray(r)[:, 0] if np.ndim(r) == 2 else r, moment_arms[reference][method])
            row = {"muscle": muscle, "joint": joint, "line": name, "method": method,
                   "rms_cm": 100 * m["rms"], "std_cm": 100 * m["std"], "in_range": m["in_range"],
                   "max_jump_cm": 100 * m["max_jump"], "rms_sum_cm": 100 * m["rms_sum"], "n_frames": m["n_frames"]}
            if info and name in info and "via_point_count" in info[name]:
                row["max_via_points"] = int(np.max(info[name]["via_point_count"]))
                row["blown_up"] = bool(info[name]["blown_up"])
            rows.append(row)
    return rows


@dataclass
class LineAnalysis:
    """Action lines, moment arms and metrics of one muscle over one sweep.

    Attributes
    ----------
    muscle, joint : str
    angles : (F,) float
        [rad]
    lines : dict
        ``{name: ActionLine}``.
    moment_arms : dict
        ``{name: {method: (F, B)}}`` [m], OpenSim sign (``SIGN_CONVENTION``).
    adaptive : AdaptiveResult or None
    """

    muscle: str
    joint: str
    angles: np.ndarray
    lines: dict
    moment_arms: dict
    adaptive: AdaptiveResult | None = None

    def table(self) -> list:
        """:func:`metrics_table` of this analysis."""
        return metrics_table(self.moment_arms, muscle=self.muscle, joint=self.joint,
                             info={k: v.info for k, v in self.lines.items()})


def analyse_muscle(kin: Kinematics, muscle: MuscleFrames, *, thresholds_deg=DEFAULT_THRESHOLDS_DEG,
                   adaptive: AdaptiveSettings | None = None, h: float = 1e-4, degree: int = 4,
                   bezier_tol: float = 1e-6, lines: Sequence[str] | None = None,
                   methods: Sequence[str] = MOMENT_ARM_METHODS) -> LineAnalysis:
    """Lines (:func:`compute_action_lines`), moment arms (:func:`compute_moment_arms`) and metrics.

    Returns
    -------
    LineAnalysis
        Call ``.table()`` for the metrics rows.
    """
    ls, res = compute_action_lines(kin, muscle, thresholds_deg=thresholds_deg, adaptive=adaptive,
                                   bezier_tol=bezier_tol, lines=lines)
    ma = compute_moment_arms(ls, kin, h=h, degree=degree, methods=methods)
    return LineAnalysis(muscle.name, kin.joint, kin.angles.copy(), ls, ma, res)
