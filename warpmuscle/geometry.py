"""Generated surfaces: closed tubes swept along a path (capsules, bent tubes, fusiform muscles),
and their clearance from bones.

All generators are deterministic (same input, same mesh) and return closed, consistently wound
(outward normals) 2-manifold triangle meshes as ``(vertices, faces)`` in metres.
:func:`clear_centre_line` and :func:`clear_bones` keep a generated surface outside a set of bone
surfaces (signed distance fields of :mod:`warpmuscle.kernels.sdf`); :func:`bone_surfaces` builds
those from ``(vertices, faces)`` pairs.
"""

from __future__ import annotations

import numpy as np

__all__ = [
    "rotation_minimizing_frames",
    "swept_tube",
    "capsule",
    "bent_tube",
    "fusiform_muscle",
    "fusiform_profile",
    "fusiform_surface",
    "polygon_area_normal",
    "bone_surfaces",
    "clear_centre_line",
    "clear_bones",
    "clear_wedged",
]


def polygon_area_normal(points: np.ndarray) -> np.ndarray:
    """Newell's vector area of a closed 3D polygon: direction = normal, length = area."""
    p = np.asarray(points, dtype=np.float64)
    q = np.roll(p, -1, axis=0)
    return 0.5 * np.cross(p, q).sum(axis=0)


def rotation_minimizing_frames(centres: np.ndarray, up=None):
    """Tangents and normals along a polyline by the double-reflection method (Wang et al. 2008).

    Returns ``(tangent, normal, binormal)``, each ``(k, 3)``; ``normal`` starts perpendicular to the
    first tangent (from ``up`` if given) and turns as little as possible along the path.
    """
    c = np.asarray(centres, dtype=np.float64)
    t = np.gradient(c, axis=0)
    t /= np.linalg.norm(t, axis=1, keepdims=True)
    if up is None:
        up = np.eye(3)[np.argmin(np.abs(t[0]))]
    r = np.asarray(up, float) - np.dot(up, t[0]) * t[0]
    r /= np.linalg.norm(r)
    normals = [r]
    for i in range(len(c) - 1):
        v1 = c[i + 1] - c[i]
        c1 = v1 @ v1
        if c1 < 1e-30:
            normals.append(normals[-1])
            continue
        rl = normals[-1] - (2.0 / c1) * (v1 @ normals[-1]) * v1
        tl = t[i] - (2.0 / c1) * (v1 @ t[i]) * v1
        v2 = t[i + 1] - tl
        c2 = v2 @ v2
        rn = rl if c2 < 1e-30 else rl - (2.0 / c2) * (v2 @ rl) * v2
        rn -= (rn @ t[i + 1]) * t[i + 1]
        normals.append(rn / np.linalg.norm(rn))
    n = np.array(normals)
    b = np.cross(t, n)
    return t, n, b


def swept_tube(centres, radii, n_around: int = 24, up=None):
    """A closed tube through ``centres`` with circular sections of ``radii``, capped by pole vertices.

    ``radii[0]`` and ``radii[-1]`` may be 0, in which case the first and last centres become the
    poles; otherwise flat caps are closed by a pole at the end centre.
    """
    c = np.asarray(centres, dtype=np.float64)
    r = np.asarray(radii, dtype=np.float64)
    if c.ndim != 2 or c.shape[1] != 3 or len(c) < 2 or r.shape != (len(c),):
        raise ValueError("centres must be (k, 3) with k >= 2 and radii (k,)")
    if n_around < 3:
        raise ValueError("n_around must be at least 3")
    t, n, b = rotation_minimizing_frames(c, up)
    ring_ids = np.flatnonzero(r > 0)
    start_pole = c[0]
    end_pole = c[-1]
    phi = 2 * np.pi * np.arange(n_around) / n_around
    ca, sa = np.cos(phi), np.sin(phi)
    rings = [c[i] + r[i] * (ca[:, None] * n[i] + sa[:, None] * b[i]) for i in ring_ids]
    verts = [start_pole[None]] + rings + [end_pole[None]]
    v = np.concatenate(verts)
    nr = len(ring_ids)
    faces = []
    j = np.arange(n_around)
    jn = (j + 1) % n_around
    ring0 = 1
    # start cap: pole 0, winding so the normal points away from the path direction
    faces.append(np.stack([np.zeros(n_around, int), ring0 + jn, ring0 + j], axis=1))
    for k in range(nr - 1):
        a = ring0 + k * n_around
        bb = a + n_around
        faces.append(np.stack([a + j, a + jn, bb + jn], axis=1))
        faces.append(np.stack([a + j, bb + jn, bb + j], axis=1))
    last = ring0 + (nr - 1) * n_around
    pole = len(v) - 1
    faces.append(np.stack([np.full(n_around, pole), last + j, last + jn], axis=1))
    f = np.concatenate(faces).astype(np.int64)
    # orient outward (positive volume)
    tri = v[f]
    vol = np.einsum("ij,ij->i", tri[:, 0], np.cross(tri[:, 1], tri[:, 2])).sum() / 6
    if vol < 0:
        f = f[:, ::-1].copy()
    return v, f


def capsule(length: float = 0.1, radius: float = 0.01, n_around: int = 24, n_along: int = 40,
            n_cap: int = 8, axis=(0.0, 0.0, 1.0)):
    """A capsule: cylinder of ``length`` [m] and ``radius`` [m] with hemispherical caps, centred at 0.

    The cylinder spans ``-length/2 .. length/2`` along ``axis``; caps add ``radius`` at each end.
    """
    ax = np.asarray(axis, float)
    ax /= np.linalg.norm(ax)
    th = np.linspace(0, np.pi / 2, n_cap + 1)[1:-1]  # cap rings, poles excluded
    z_cap = radius * np.sin(th)
    r_cap = radius * np.cos(th)
    z_cyl = np.linspace(-length / 2, length / 2, n_along + 1)
    z = np.concatenate([[-length / 2 - radius], -length / 2 - z_cap[::-1], z_cyl,
                        length / 2 + z_cap, [length / 2 + radius]])
    r = np.concatenate([[0.0], r_cap[::-1], np.full(len(z_cyl), radius), r_cap, [0.0]])
    return swept_tube(z[:, None] * ax, r, n_around)


def bent_tube(bend_radius: float = 0.06, angle: float = np.pi / 2, radius: float = 0.01,
              n_around: int = 24, n_along: int = 48, n_cap: int = 6):
    """A torus segment: a tube of ``radius`` along a circular arc of ``bend_radius`` and ``angle`` [rad].

    The arc lies in the xy-plane, centred at the origin, starting at (bend_radius, 0, 0); both ends
    are closed by hemispherical caps that continue the arc's tangent.
    """
    a = np.linspace(0, angle, n_along + 1)
    arc = np.stack([bend_radius * np.cos(a), bend_radius * np.sin(a), np.zeros_like(a)], axis=1)
    t0 = np.array([0.0, -1.0, 0.0])
    t1 = np.array([-np.sin(angle), np.cos(angle), 0.0])
    th = np.linspace(0, np.pi / 2, n_cap + 1)[1:]
    d = radius * np.sin(th)
    rc = radius * np.cos(th)
    rc[-1] = 0.0
    start = arc[0] + d[::-1, None] * t0
    end = arc[-1] + d[:, None] * t1
    centres = np.concatenate([start, arc, end])
    radii = np.concatenate([rc[::-1], np.full(len(arc), radius), rc])
    return swept_tube(centres, radii, n_around, up=(0.0, 0.0, 1.0))


def fusiform_profile(path, volume: float | None = None, max_radius: float | None = None,
                     tendon_radius_ratio: float = 0.25, n_along: int = 64, smoothing: int = 20,
                     through_path: bool = True, outside: float = 1.0, smoothing_reference: int | None = None):
    """Centre line and section radii of a fusiform muscle along ``path`` (see :func:`fusiform_muscle`).

    The centre line is the path resampled at ``n_along + 1`` points by arc length and smoothed by
    ``smoothing`` Laplacian passes. Each pass diffuses the line by about one sample spacing squared,
    so the same passes smooth a finer sampling over a shorter length; with ``smoothing_reference``
    the passes are those of that many intervals, scaled by ``(n_along / smoothing_reference)**2``,
    so every ``n_along`` gives (a discretisation of) the same line and a finer surface is the same
    muscle, not a less smoothed one. The smoothing cuts the corners the path turns at its interior
    points (via points); with ``through_path`` the line is then put through every via point that the
    smoothed line leaves farther than ``outside`` x the section's radius (1: outside the tube; 0:
    every via point), by an offset linear in arc length between the via points and zero at the ends.
    A tube that contains its via points is left as it was.

    Returns ``(centres (n_along + 1, 3), radii (n_along + 1,))``.
    """
    p = np.asarray(path, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3 or len(p) < 2:
        raise ValueError("path must be (k, 3) with k >= 2")
    seg = np.linalg.norm(np.diff(p, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    total = s[-1]
    if total <= 0:
        raise ValueError("path has zero length")
    u = np.linspace(0, total, n_along + 1)
    frac = u / total
    shape = tendon_radius_ratio + (1 - tendon_radius_ratio) * np.sin(np.pi * frac) ** 2
    integral = float(np.trapezoid(shape ** 2, u))
    if max_radius is None:
        if volume is None or volume <= 0:
            raise ValueError("give a positive volume or max_radius")
        # tube volume pi * r_max^2 * integral(shape^2 ds) plus two half-ellipsoid caps of depth
        # r_end / 2, each (2/3) pi r_end^2 (r_end / 2); solved by fixed-point iteration
        max_radius = float(np.sqrt(volume / (np.pi * integral)))
        for _ in range(20):
            r_end = max_radius * tendon_radius_ratio
            caps = 2 * (2.0 / 3.0) * np.pi * r_end ** 2 * (0.5 * r_end)
            max_radius = float(np.sqrt(max(volume - caps, 1e-30) / (np.pi * integral)))
    radii = max_radius * shape
    # smooth the polyline: resample by arc length, then a few passes of Laplacian smoothing
    c = np.stack([np.interp(u, s, p[:, k]) for k in range(3)], axis=1)
    passes = int(smoothing) if smoothing_reference is None else \
        int(round(smoothing * (n_along / float(smoothing_reference)) ** 2))
    for _ in range(passes):
        c[1:-1] = 0.5 * c[1:-1] + 0.25 * (c[:-2] + c[2:])
    if through_path and len(p) > 2:
        # the sartorius's smoothed centre line passed 15 mm from its tibia via points where its
        # radius is 5 mm. Repeated: the offset is applied at the samples, the via points lie between
        def _at(c):
            return np.stack([np.interp(s[1:-1], u, c[:, k]) for k in range(3)], axis=1)

        knots = np.concatenate([[0.0], s[1:-1], [total]])
        pull = np.linalg.norm(p[1:-1] - _at(c), axis=1) > float(outside) * np.interp(s[1:-1], u, radii)
        for _ in range(4 if pull.any() else 0):
            offsets = np.concatenate([np.zeros((1, 3)), (p[1:-1] - _at(c)) * pull[:, None], np.zeros((1, 3))])
            c = c + np.stack([np.interp(u, knots, offsets[:, k]) for k in range(3)], axis=1)
    return c, radii


def fusiform_surface(centres, radii, n_around: int = 32, n_cap: int = 6):
    """A closed tube through ``centres`` with ``radii``, closed at both ends by half-ellipsoid caps
    of depth ``radius / 2`` that end in a pole."""
    c = np.asarray(centres, float)
    radius = np.asarray(radii, float)
    t, _, _ = rotation_minimizing_frames(c)
    th = np.linspace(0, np.pi / 2, n_cap + 1)[1:]
    r0, r1 = radius[0], radius[-1]
    cosine = np.cos(th)
    cosine[-1] = 0.0
    cap_c0 = c[0] - (0.5 * r0 * np.sin(th))[::-1, None] * t[0]
    cap_c1 = c[-1] + (0.5 * r1 * np.sin(th))[:, None] * t[-1]
    return swept_tube(np.concatenate([cap_c0, c, cap_c1]), np.concatenate([r0 * cosine[::-1], radius, r1 * cosine]),
                      n_around)


def fusiform_muscle(path, volume: float | None = None, max_radius: float | None = None,
                    tendon_radius_ratio: float = 0.25, n_around: int = 32, n_along: int = 64,
                    n_cap: int = 6):
    """A smooth fusiform (spindle) surface swept along a path (origin, via points..., insertion).

    The path is resampled by arc length into ``n_along`` sections and smoothed; the section radius
    follows ``r(s) = r_max * (ratio + (1 - ratio) * sin(pi s)^2)`` for arc-length fraction ``s``; the
    ends are closed by half-ellipsoid caps of the end radius. Give ``max_radius`` [m] directly or
    ``volume`` [m^3] (``r_max`` is then solved so that the tube's volume equals ``volume``).
    """
    c, r = fusiform_profile(path, volume, max_radius, tendon_radius_ratio, n_along)
    return fusiform_surface(c, r, n_around, n_cap)


# ----------------------------------------------------------------------------- clearance from bones


def bone_surfaces(bones, lo=None, hi=None) -> list:
    """Signed-distance surfaces (:class:`warpmuscle.kernels.sdf.BoneSurface`) of the bones
    ``[(vertices (n, 3) [m], faces (m, 3)), ...]`` whose bounding boxes meet the box ``lo..hi``
    (every bone when the box is not given)."""
    from .kernels.sdf import BoneSurface

    out = []
    for v, f in bones:
        v = np.asarray(v, float)
        if lo is not None and ((v.max(axis=0) < lo).any() or (v.min(axis=0) > hi).any()):
            continue
        out.append(BoneSurface(v, f))
    return out


def clear_centre_line(surfaces, centres, radii, clearance: float, iterations: int = 30,
                      end_sections: int = 3):
    """Move the sections of a generated muscle (in place) so that every section's disc clears the
    bones ``surfaces`` (see :func:`bone_surfaces`): a section whose centre is closer to a bone than
    its radius + ``clearance`` [m] moves away from the nearest bone point; where bones on both sides
    leave no room, the section is thinned to fit. The ``end_sections`` at each end stay on their
    attachment points (their vertices are pushed out afterwards by :func:`clear_bones`). Returns
    (largest centre move [m], sections thinned)."""
    from .kernels.sdf import signed_distance

    start = centres.copy()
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


def clear_bones(surfaces, vertices, clearance: float, iterations: int = 4):
    """Move vertices (in place) that lie inside one of the bone ``surfaces``, or closer than
    ``clearance`` [m] to it, onto the bone surface plus ``clearance`` along the surface's outward
    direction. Returns (number of vertices moved, largest displacement [m])."""
    from .kernels.sdf import signed_distance

    start = vertices.copy()
    moved = np.zeros(len(vertices), bool)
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


def clear_wedged(surfaces, vertices, clearance: float, tol: float = 1e-7, steps: int = 100) -> np.ndarray:
    """Move vertices (in place) that :func:`clear_bones` could not clear: a point between two bones
    is pushed out of one into the other, so projecting bone by bone never ends. First every point
    still closer than ``clearance - tol`` to some bone moves along the sum of all bones' pushes,
    half a step at a time (which takes it out of the gap sideways); what is still inside (a gap
    narrower than two clearances, or bones that overlap each other) moves by the shortest of 26
    directions x steps of 0.25 mm (up to 1 cm) that clears every bone. Points already clear are not
    touched. Returns the deepest signed distance [m] to any bone afterwards (inf without bones)."""
    from .kernels.sdf import signed_distance

    if not surfaces or not len(vertices):
        return np.inf
    for _ in range(steps):
        push = np.zeros_like(vertices)
        for srf in surfaces:
            d, c = signed_distance(srf, vertices, max_dist=0.05)
            bad = d < clearance - tol
            if bad.any():
                out = vertices[bad] - c[bad]
                out /= np.maximum(np.linalg.norm(out, axis=1, keepdims=True), 1e-12)
                out[d[bad] < 0] *= -1
                push[bad] += (clearance - d[bad])[:, None] * out
        if not push.any():
            break
        vertices += 0.5 * push

    def depth(p):
        return np.min([signed_distance(srf, p, max_dist=0.05)[0] for srf in surfaces], axis=0)

    stuck = np.flatnonzero(depth(vertices) < clearance - tol)
    if len(stuck):
        dirs = np.array([(x, y, z) for x in (-1, 0, 1) for y in (-1, 0, 1) for z in (-1, 0, 1)
                         if (x, y, z) != (0, 0, 0)], float)
        dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
        for k in stuck:
            for step in np.arange(1, 41) * 2.5e-4:
                cand = vertices[k] + step * dirs
                ok = depth(cand) >= clearance
                if ok.any():
                    vertices[k] = cand[np.flatnonzero(ok)[0]]
                    break
    return float(depth(vertices).min())
