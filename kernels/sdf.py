"""Signed distance from points to bone surfaces with ``wp.Mesh`` queries.

``eval_signed_distance`` uses ``mesh_query_point_sign_winding_number``, which is robust to the
small holes and non-manifold edges of real bone meshes (the mesh must be built with
``support_winding_number=True``); distances are negative inside.
"""

from __future__ import annotations

import numpy as np
import warp as wp

wp.set_module_options({"enable_backward": False})

__all__ = ["BoneSurface", "BoneVolume", "eval_signed_distance", "eval_volume_distance", "signed_distance",
           "volume_distance"]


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


@wp.kernel
def eval_volume_distance(
    # Model:
    volume: wp.uint64,
    # State in:
    points: wp.array(dtype=wp.vec3),
    # State out:
    dist_out: wp.array(dtype=float),
    normal_out: wp.array(dtype=wp.vec3),
):
    """d = trilinear sample of a sampled SDF grid (``wp.Volume``) [m], with its gradient."""
    i = wp.tid()
    uvw = wp.volume_world_to_index(volume, points[i])
    g = wp.vec3(0.0, 0.0, 0.0)
    d = wp.volume_sample_grad_f(volume, uvw, wp.Volume.LINEAR, g)
    dist_out[i] = d
    normal_out[i] = wp.normalize(g)


class BoneVolume:
    """A bone's signed distance sampled on a regular grid (``wp.Volume``) around its mesh.

    The grid covers the bone's bounding box plus ``pad`` [m] at ``voxel`` [m] spacing; values are
    exact signed distances (winding-number sign) at the grid points, trilinear in between.
    """

    def __init__(self, vertices: np.ndarray, faces: np.ndarray, voxel: float = 1e-3, pad: float = 0.01,
                 device=None):
        self.device = wp.get_device(device)
        surf = BoneSurface(vertices, faces, device=self.device)
        lo = np.asarray(vertices).min(axis=0) - pad
        hi = np.asarray(vertices).max(axis=0) + pad
        n = np.ceil((hi - lo) / voxel).astype(int) + 1
        axes = [lo[k] + voxel * np.arange(n[k]) for k in range(3)]
        grid = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
        d, _ = signed_distance(surf, grid, max_dist=float(np.linalg.norm(hi - lo)))
        self.shape = tuple(int(x) for x in n)
        self.voxel = float(voxel)
        self.volume = wp.Volume.load_from_numpy(d.reshape(self.shape).astype(np.float32), min_world=tuple(lo),
                                                voxel_size=float(voxel), bg_value=float(pad), device=self.device)


def volume_distance(bone: BoneVolume, points: np.ndarray):
    """Sampled signed distance [m] and unit gradient of each point; launcher of
    :func:`eval_volume_distance`."""
    p = wp.array(np.asarray(points, np.float32), dtype=wp.vec3, device=bone.device)
    d = wp.empty(len(p), dtype=float, device=bone.device)
    n = wp.empty(len(p), dtype=wp.vec3, device=bone.device)
    wp.launch(eval_volume_distance, dim=len(p), inputs=[bone.volume.id, p], outputs=[d, n], device=bone.device)
    return d.numpy().astype(np.float64), n.numpy().astype(np.float64)
