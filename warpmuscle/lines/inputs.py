"""The inputs of the action lines: the swept joint's kinematics and one muscle's frames."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable, Sequence

import numpy as np

from ..errors import ParameterError, suggest

__all__ = ["Kinematics", "MuscleFrames"]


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
        Contour points of every slice [m]; the ``contour_centre`` line is skipped when None.
    template_centre : (F, S, 3) float, optional
        Morphed template centre per slice [m]; the ``template_centre`` line is skipped when None.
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
