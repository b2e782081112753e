"""Helpers shared by the scene tests."""

import numpy as np


def bone_sdf_min(scene, points) -> float:
    """Smallest signed distance [m] from ``points`` to any bone of ``scene`` at rest."""
    from warpmuscle.kernels.sdf import BoneSurface, signed_distance

    rest = scene.skeleton.poses()
    best = np.inf
    for body, b in scene.bodies.items():
        if b.mesh is None:
            continue
        bw = rest[body].apply(scene.bone_mesh(body).vertices)[0]
        d, _ = signed_distance(BoneSurface(bw, scene.bone_mesh(body).faces), points, max_dist=0.5)
        best = min(best, float(d.min()))
    return best
