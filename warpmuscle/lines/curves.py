"""The action-line carrier type and the builders of the non-adaptive lines."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .bezier import bernstein_matrix, bezier_segments, fit_bezier_controls
from .geometry import _closest_fraction, _point_at_fraction, _to_local, arc_fractions, polyline_lengths
from .inputs import Kinematics, MuscleFrames

__all__ = ["ActionLine"]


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
