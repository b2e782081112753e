"""Signed distance from points to bone surfaces with ``wp.Mesh`` queries.

``eval_signed_distance`` uses ``mesh_query_point_sign_winding_number``, which is robust to the
small holes and non-manifold edges of real bone meshes (the mesh must be built with
``support_winding_number=True``); distances are negative inside.
"""

from __future__ import annotations

import numpy as np
import warp as wp

wp.set_module_options({"enable_backward": False})

__all__ = ["BoneSurface", "eval_signed_distance", "signed_distance"]


@wp.kernel
def eval_signed_distance(
    # Model:
    mesh: wp.uint64,
    max_dist: float,
    # State in:
    points: wp.array(dtype=wp.vec3),
    # State out:
    dist_out: wp.array(dtype=float),
    closest_out: wp.array(dtype=wp.vec3),
):
    """d = sign * |p - closest(p)| [m]; negative inside (generalised winding number > 0.5)."""
    i = wp.tid()
    p = points[i]
    q = wp.mesh_query_point_sign_winding_number(mesh, p, max_dist, 2.0, 0.5)
    if q.result:
        c = wp.mesh_eval_position(mesh, q.face, q.u, q.v)
        dist_out[i] = q.sign * wp.length(p - c)
        closest_out[i] = c
    else:
        dist_out[i] = max_dist
        closest_out[i] = p


class BoneSurface:
    """A bone mesh on a Warp device, ready for signed-distance queries (positions in metres)."""

    def __init__(self, vertices: np.ndarray, faces: np.ndarray, device=None):
        self.device = wp.get_device(device)
        self.points = wp.array(np.asarray(vertices, np.float32), dtype=wp.vec3, device=self.device)
        self.indices = wp.array(np.asarray(faces, np.int32).reshape(-1), dtype=wp.int32, device=self.device)
        self.mesh = wp.Mesh(points=self.points, indices=self.indices, support_winding_number=True)


def signed_distance(bone: BoneSurface, points: np.ndarray, max_dist: float = 1.0):
    """Signed distance [m] and closest surface point of each point (n, 3); launcher of
    :func:`eval_signed_distance`."""
    p = wp.array(np.asarray(points, np.float32), dtype=wp.vec3, device=bone.device)
    d = wp.empty(len(p), dtype=float, device=bone.device)
    c = wp.empty(len(p), dtype=wp.vec3, device=bone.device)
    wp.launch(eval_signed_distance, dim=len(p), inputs=[bone.mesh.id, float(max_dist), p], outputs=[d, c],
              device=bone.device)
    return d.numpy().astype(np.float64), c.numpy().astype(np.float64)
