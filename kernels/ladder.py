"""Signed distance to a watertight bone by the closest face's normal (the ``kinematic`` rung of
:mod:`warpmuscle.ladder`): much cheaper than the winding-number sign of :mod:`.sdf`, exact for a
closed, consistently oriented mesh."""

from __future__ import annotations

import numpy as np
import warp as wp

wp.set_module_options({"enable_backward": False})

__all__ = ["eval_signed_distance_normal", "signed_distance_normal"]


@wp.kernel
def eval_signed_distance_normal(
    # Model:
    mesh: wp.uint64,
    max_dist: float,
    # State in:
    points: wp.array(dtype=wp.vec3),
    # State out:
    dist_out: wp.array(dtype=float),
    closest_out: wp.array(dtype=wp.vec3),
):
    """d = sign(n . (p - c)) * |p - c| [m] with c the closest surface point, n its face normal;
    negative inside; ``max_dist`` where no face is within ``max_dist`` [m]."""
    i = wp.tid()
    p = points[i]
    q = wp.mesh_query_point_sign_normal(mesh, p, max_dist)
    if q.result:
        c = wp.mesh_eval_position(mesh, q.face, q.u, q.v)
        dist_out[i] = q.sign * wp.length(p - c)
        closest_out[i] = c
    else:
        dist_out[i] = max_dist
        closest_out[i] = p


def signed_distance_normal(bone, points: np.ndarray, max_dist: float = 1.0):
    """Signed distance [m] and closest surface point of each point (n, 3) to ``bone`` (a
    :class:`warpmuscle.kernels.sdf.BoneSurface` of a watertight mesh); launcher of
    :func:`eval_signed_distance_normal`."""
    p = wp.array(np.asarray(points, np.float32), dtype=wp.vec3, device=bone.device)
    d = wp.empty(len(p), dtype=float, device=bone.device)
    c = wp.empty(len(p), dtype=wp.vec3, device=bone.device)
    wp.launch(eval_signed_distance_normal, dim=len(p), inputs=[bone.mesh.id, float(max_dist), p], outputs=[d, c],
              device=bone.device)
    return d.numpy().astype(np.float64), c.numpy().astype(np.float64)
