"""Shared fixtures of the action-line tests: a hinge between a fixed "ground" and a rotating "arm"."""

import numpy as np

from warpmuscle import lines as L
from warpmuscle.kinematics import axis_angle_matrix

DEG = np.pi / 180


def hinge_poses(axis=(0.0, 0.0, 1.0), centre=(0.0, 0.0, 0.0)):
    """poses(angles) of a fixed 'ground' and an 'arm' rotating about ``axis`` through ``centre``."""
    axis, c = np.asarray(axis, float), np.asarray(centre, float)

    def poses(a):
        a = np.atleast_1d(np.asarray(a, float))
        R = axis_angle_matrix(axis, a)
        return {"ground": (np.broadcast_to(np.eye(3), (len(a), 3, 3)), np.zeros((len(a), 3))),
                "arm": (R, c - R @ c)}
    return poses


def hinge_kin(angles, **kw):
    return L.Kinematics(np.asarray(angles, float), hinge_poses(**kw), joint="hinge")


def path_muscle(kin, path, n_fibres=1, spread=0.0, seed=0):
    """MuscleFrames whose rest fibre-centroid path is ``path`` (S, 3), at rest = frame-0 pose.

    Every node is fixed in the ground (arc fraction <= 0.5) or the arm, so the muscle moves rigidly
    piecewise; fibres are the path plus small constant offsets (zero at the ends).
    """
    path = np.asarray(path, float)
    S = len(path)
    rng = np.random.default_rng(seed)
    off = rng.normal(size=(n_fibres, 3)) * spread
    off -= off.mean(axis=0)
    w = np.sin(np.pi * np.linspace(0, 1, S))[:, None, None]
    rest_nodes = path[:, None, :] + w * off[None]
    R, t = kin.frame_stack(["ground", "arm"])
    Rr, tr = kin.rest_stack(["ground", "arm"])
    frac = L.arc_fractions(path)
    arm = frac > 0.5
    local = np.where(arm[:, None, None], (rest_nodes - tr[1]) @ Rr[1], rest_nodes)
    nodes = np.where(arm[None, :, None, None], np.einsum("fij,snj->fsni", R[1], local) + t[1][:, None, None],
                     rest_nodes[None])
    O0, I0 = path[0], path[-1]
    O = np.broadcast_to(O0, (kin.frames, 3)).copy()
    I = np.einsum("fij,j->fi", R[1], (I0 - tr[1]) @ Rr[1]) + t[1]
    return L.MuscleFrames("ground", "arm", O, I, nodes, O0, I0, rest_nodes,
                          contour_points=[nodes[:, k] for k in range(S)], template_centre=nodes.mean(axis=2),
                          name="test_muscle")


def planar_rotation(v, a):
    """Rotate (3,) v about z by angles a (F,): (F, 3)."""
    return np.einsum("fij,j->fi", axis_angle_matrix([0, 0, 1.0], a), v)


# ------------------------------------------------------------------------------------------


def angle_at(a, p, b):
    """Angle [rad] at p between p->a and p->b."""
    u, v = a - p, b - p
    return np.arccos(np.clip(u @ v / np.linalg.norm(u) / np.linalg.norm(v), -1, 1))
