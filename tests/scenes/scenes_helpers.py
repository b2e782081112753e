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


def sites_only_crossings(scene):
    """(muscle, sweep) pairs of MyoSuite muscles whose path has no wrapping and that cross the sweep."""
    for name, spec in scene.muscles.items():
        if spec.source != "myosuite" or spec.wrapping:
            continue
        for sw in scene.sweeps:
            if scene.crosses(name, sw):
                yield name, sw
