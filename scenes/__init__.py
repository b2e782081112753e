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
    from ..geometry import fusiform_profile, fusiform_surface
    from ..preprocess.mesh import clean_mesh
    from ..scene import SceneError

    g = dict(spec.generator)
    kind = g.pop("kind", "fusiform")
    if kind != "fusiform":
        raise SceneError(f"scene '{scene.name}', muscle '{spec.name}': unknown generator kind '{kind}'")
    if len(spec.path) < 2:
        raise SceneError(f"scene '{scene.name}', muscle '{spec.name}': a generated muscle needs a path of >= 2 points")
    path = scene.path_world(spec.name)[0]
    centres, radii = fusiform_profile(path, volume=float(g.get("volume", 0)) or None, max_radius=g.get("max_radius"),
                                      tendon_radius_ratio=float(g.get("tendon_radius_ratio", 0.25)),
                                      n_along=int(g.get("n_along", 48)))
    clearance = float(g.get("clearance", 0.001))
    centre_moves, shrunk = clear_centre_line(scene, centres, radii, clearance, exclude=g.get("ignore_bones", ()))
    v, f = fusiform_surface(centres, radii, n_around=int(g.get("n_around", 24)))
    moved, max_move = clear_bones(scene, v, clearance, exclude=g.get("ignore_bones", ()))
    mesh = clean_mesh(v, f, units="m", name=spec.name, source=f"generated ({kind}) along the {spec.source} path")
    # end-section radii: the attachment areas are the end caps (see scene.attachment_ids)
    ends = scene.path_world(spec.name)[0][[0, -1]]
    for key, p in zip(("start_radius", "end_radius"), ends):
        d = np.linalg.norm(mesh.vertices - p, axis=1)
        g[key] = float(np.sort(d)[min(len(d) - 1, int(g.get("n_around", 24)))])
    scene.generated[spec.name] = {"kind": kind, "vertices_moved_out_of_bones": int(moved),
                                   "centre_line_largest_move_m": float(centre_moves), "sections_thinned": int(shrunk),
                                   "largest_move_m": float(max_move), **g}
    return mesh


def _bone_surfaces(scene, lo, hi, exclude=()):
    from ..kernels.sdf import BoneSurface

    rest = scene.skeleton.poses()
    out = []
    for body, bs in scene.bodies.items():
        if bs.mesh is None or body in exclude:
            continue
        bw = rest[body].apply(scene.bone_mesh(body).vertices)[0]
        if (bw.max(axis=0) < lo).any() or (bw.min(axis=0) > hi).any():
            continue
        out.append(BoneSurface(bw, scene.bone_mesh(body).faces))
    return out


def clear_centre_line(scene, centres, radii, clearance: float, exclude=(), iterations: int = 30,
                      end_sections: int = 3):
    """Move the sections of a generated muscle (in place) so that every section's disc clears the
    bones: a section whose centre is closer to a bone than its radius + ``clearance`` moves away from
    the nearest bone point; where bones on both sides leave no room, the section is thinned to fit.
    The ``end_sections`` at each end stay on their attachment points (their vertices are pushed out
    afterwards by :func:`clear_bones`). Returns (largest centre move [m], sections thinned)."""
    from ..kernels.sdf import signed_distance

    start = centres.copy()
    lo = centres.min(axis=0) - radii.max() - 0.05
    hi = centres.max(axis=0) + radii.max() + 0.05
    surfaces = _bone_surfaces(scene, lo, hi, exclude)
    inner = np.arange(end_sections, len(centres) - end_sections)
    if not surfaces or len(inner) == 0:
        return 0.0, 0
    for _ in range(iterations):
        worst = 0.0
        for s in surfaces:
            d, c = signed_distance(s, centres[inner], max_dist=1.0)
            need = radii[inner] + clearance - d
            bad = need > 1e-6
            if not bad.any():
                continue
            worst = max(worst, float(need[bad].max()))
            idx = inner[bad]
            direction = centres[idx] - c[bad]
            norm = np.linalg.norm(direction, axis=1, keepdims=True)
            direction = direction / np.maximum(norm, 1e-12)
            direction[d[bad] < 0] *= -1
            centres[idx] += 0.5 * need[bad, None] * direction
        # keep the centre line smooth
        centres[inner] = 0.5 * centres[inner] + 0.25 * (centres[inner - 1] + centres[inner + 1])
        if worst < 1e-5:
            break
    # what still does not fit is thinned
    shrunk = 0
    for s in surfaces:
        d, _ = signed_distance(s, centres[inner], max_dist=1.0)
        room = d - clearance
        tight = room < radii[inner]
        if tight.any():
            radii[inner[tight]] = np.maximum(room[tight], 0.25 * radii[inner[tight]])
            shrunk += int(tight.sum())
    return float(np.linalg.norm(centres - start, axis=1).max()), shrunk


def clear_bones(scene, vertices, clearance: float, exclude=(), iterations: int = 4):
    """Move vertices (in place) that lie inside a rest-pose bone, or closer than ``clearance`` to
    it, onto the bone surface plus ``clearance`` along the surface's outward direction. Returns
    (number of vertices moved, largest displacement [m])."""
    from ..kernels.sdf import signed_distance

    start = vertices.copy()
    moved = np.zeros(len(vertices), bool)
    surfaces = _bone_surfaces(scene, vertices.min(axis=0) - 0.05, vertices.max(axis=0) + 0.05, exclude)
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
