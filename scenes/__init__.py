"""Scene definitions: TOML files in this folder, plus the Python builders they name.

``BUILDERS`` maps a ``[scene] builder`` name to a function ``build(options, ctx) -> dict`` returning
``{"bodies": {...}, "joints": [...], "muscles": {...}, "credits": str}``; the TOML's own tables then
add to and override what the builder made.
"""

from __future__ import annotations

import numpy as np

__all__ = ["BUILDERS", "generate_muscle_mesh", "register"]

BUILDERS = {}


def register(name):
    def deco(fn):
        BUILDERS[name] = fn
        return fn

    return deco


def generate_muscle_mesh(scene, spec):
    """A generated muscle surface (``spec.generator``): a fusiform tube swept along the muscle's
    rest-pose path, sized to ``volume`` [m^3], then cleared of every bone by at least ``clearance``
    [m] (default 1 mm) with the bones' signed distance fields. Deterministic."""
    from ..geometry import fusiform_muscle
    from ..preprocess.mesh import clean_mesh
    from ..scene import SceneError

    g = dict(spec.generator)
    kind = g.pop("kind", "fusiform")
    if kind != "fusiform":
        raise SceneError(f"scene '{scene.name}', muscle '{spec.name}': unknown generator kind '{kind}'")
    if len(spec.path) < 2:
        raise SceneError(f"scene '{scene.name}', muscle '{spec.name}': a generated muscle needs a path of >= 2 points")
    path = scene.path_world(spec.name)[0]
    v, f = fusiform_muscle(path, volume=float(g.get("volume", 0)) or None, max_radius=g.get("max_radius"),
                           tendon_radius_ratio=float(g.get("tendon_radius_ratio", 0.25)),
                           n_around=int(g.get("n_around", 24)), n_along=int(g.get("n_along", 48)))
    moved, max_move = clear_bones(scene, v, float(g.get("clearance", 0.001)), exclude=g.get("ignore_bones", ()))
    mesh = clean_mesh(v, f, units="m", name=spec.name, source=f"generated ({kind}) along the {spec.source} path")
    # end-section radii: the attachment areas are the end caps (see scene.attachment_ids)
    ends = scene.path_world(spec.name)[0][[0, -1]]
    for key, p in zip(("start_radius", "end_radius"), ends):
        d = np.linalg.norm(mesh.vertices - p, axis=1)
        g[key] = float(np.sort(d)[min(len(d) - 1, int(g.get("n_around", 24)))])
    scene.generated[spec.name] = {"kind": kind, "vertices_moved_out_of_bones": int(moved),
                                   "largest_move_m": float(max_move), **g}
    return mesh


def clear_bones(scene, vertices, clearance: float, exclude=(), iterations: int = 4):
    """Move vertices (in place) that lie inside a rest-pose bone, or closer than ``clearance`` to
    it, onto the bone surface plus ``clearance`` along the surface's outward direction. Returns
    (number of vertices moved, largest displacement [m])."""
    from ..kernels.sdf import BoneSurface, signed_distance

    rest = scene.skeleton.poses()
    start = vertices.copy()
    moved = np.zeros(len(vertices), bool)
    lo, hi = vertices.min(axis=0) - 0.05, vertices.max(axis=0) + 0.05
    surfaces = []
    for body, bs in scene.bodies.items():
        if bs.mesh is None or body in exclude:
            continue
        bw = rest[body].apply(scene.bone_mesh(body).vertices)[0]
        if (bw.max(axis=0) < lo).any() or (bw.min(axis=0) > hi).any():
            continue
        surfaces.append(BoneSurface(bw, scene.bone_mesh(body).faces))
    for _ in range(iterations):
        changed = False
        for s in surfaces:
            d, c = signed_distance(s, vertices, max_dist=0.05)
            bad = d < clearance - 1e-7
            if not bad.any():
                continue
            direction = vertices[bad] - c[bad]
            norm = np.linalg.norm(direction, axis=1, keepdims=True)
            direction = np.where(norm > 1e-12, direction / np.maximum(norm, 1e-300), 0.0)
            direction[d[bad] < 0] *= -1  # inside: the outward direction points from p to the surface
            vertices[bad] = c[bad] + clearance * direction
            moved |= bad
            changed = True
        if not changed:
            break
    disp = np.linalg.norm(vertices - start, axis=1)
    return int(moved.sum()), float(disp.max()) if len(disp) else 0.0


from . import myosuite_leg  # noqa: E402,F401  (registers the builder)
