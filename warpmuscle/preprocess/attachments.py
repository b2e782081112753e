"""Origin and insertion areas: vertex sets given as ids or selected by a rule.

A selection is a small dict (the same shape in Python, scene TOML and on the command line):

``{"ids": [0, 1, 2]}``
    explicit vertex ids.
``{"point": [x, y, z], "radius": r}``
    vertices within ``r`` of a point (both in the mesh's units, see ``units``).
``{"bone": mesh_or_path, "distance": d}``
    vertices within ``d`` of a bone's surface.
``{"end": "min" | "max", "distance": d}``
    vertices within ``d`` of the mesh's extreme along its principal axis (or ``"axis": [x, y, z]``).

All lengths are in ``units`` (default ``"m"``) and converted to metres. The command line writes
these as ``ids:0,1,2``, ``point:X,Y,Z:R``, ``bone:PATH:D`` and ``end:min:D`` (see
:func:`parse_selection`).
"""

from __future__ import annotations

import os

import numpy as np

from ..errors import AttachmentError
from .mesh import UNITS, Mesh, load_mesh

__all__ = ["select_vertices", "attachment_areas", "parse_selection", "principal_axis"]

_KINDS = {"ids", "point", "bone", "end"}


def principal_axis(points: np.ndarray) -> np.ndarray:
    """Unit direction of largest variance of ``points`` (sign fixed so its largest component is > 0)."""
    p = np.asarray(points, float)
    c = p - p.mean(axis=0)
    _, _, vt = np.linalg.svd(c, full_matrices=False)
    a = vt[0]
    return a if a[np.argmax(np.abs(a))] > 0 else -a


def _scale(sel, where):
    units = sel.get("units", "m")
    if units not in UNITS:
        raise AttachmentError(f"{where}: units must be one of {sorted(UNITS)}, got {units!r}")
    return UNITS[units]


def _positive(sel, key, where):
    if key not in sel:
        raise AttachmentError(f"{where}: selection {sel.get('_kind')!r} needs '{key}'")
    try:
        val = float(sel[key])
    except (TypeError, ValueError):
        raise AttachmentError(f"{where}: '{key}' must be a number, got {sel[key]!r}") from None
    if not np.isfinite(val) or val <= 0:
        raise AttachmentError(f"{where}: '{key}' must be a positive length, got {sel[key]!r}")
    return val


def select_vertices(mesh: Mesh, selection: dict, *, label: str = "attachment") -> np.ndarray:
    """Vertex ids of ``mesh`` chosen by ``selection`` (see the module docstring), sorted, unique."""
    where = f"muscle '{mesh.name}', {label}"
    if not isinstance(selection, dict):
        raise AttachmentError(f"{where}: selection must be a mapping, got {type(selection).__name__}")
    kinds = _KINDS.intersection(selection)
    if len(kinds) != 1:
        raise AttachmentError(f"{where}: selection must have exactly one of {sorted(_KINDS)}, "
                              f"got keys {sorted(selection)}")
    kind = kinds.pop()
    sel = dict(selection, _kind=kind)
    v = mesh.vertices
    if kind == "ids":
        try:
            ids = np.asarray(selection["ids"], dtype=np.int64).reshape(-1)
        except (TypeError, ValueError):
            raise AttachmentError(f"{where}: 'ids' must be integers") from None
        bad = ids[(ids < 0) | (ids >= len(v))]
        if len(bad):
            raise AttachmentError(f"{where}: vertex ids {bad[:5].tolist()} are outside 0..{len(v) - 1}")
    elif kind == "point":
        s = _scale(sel, where)
        try:
            p = np.asarray(selection["point"], float).reshape(3) * s
        except (TypeError, ValueError):
            raise AttachmentError(f"{where}: 'point' must be three numbers") from None
        r = _positive(sel, "radius", where) * s
        ids = np.flatnonzero(np.linalg.norm(v - p, axis=1) <= r)
    elif kind == "end":
        s = _scale(sel, where)
        d = _positive(sel, "distance", where) * s
        axis = np.asarray(selection.get("axis", principal_axis(v)), float)
        if axis.shape != (3,) or np.linalg.norm(axis) == 0:
            raise AttachmentError(f"{where}: 'axis' must be a non-zero 3-vector")
        proj = v @ (axis / np.linalg.norm(axis))
        which = selection["end"]
        if which == "min":
            ids = np.flatnonzero(proj <= proj.min() + d)
        elif which == "max":
            ids = np.flatnonzero(proj >= proj.max() - d)
        else:
            raise AttachmentError(f"{where}: 'end' must be 'min' or 'max', got {which!r}")
    else:  # bone
        s = _scale(sel, where)
        d = _positive(sel, "distance", where) * s
        bone = selection["bone"]
        if not isinstance(bone, Mesh):
            bone = load_mesh(bone, units=selection.get("bone_units", sel.get("units", "m")),
                             require_closed=False, keep_largest=True)
        ids = np.flatnonzero(distance_to_surface(bone, v, max_distance=d) <= d)
    ids = np.unique(ids)
    if len(ids) == 0:
        raise AttachmentError(f"{where}: the selection {_describe(selection)} matches no vertex")
    return ids


def distance_to_surface(bone: Mesh, points: np.ndarray, max_distance: float | None = None) -> np.ndarray:
    """Unsigned distance [m] from each point to the nearest point on ``bone``'s triangles.

    With ``max_distance``, distances certainly above it are only bounded (nearest-vertex distance).
    """
    import trimesh
    from scipy.spatial import cKDTree

    p = np.asarray(points, float)
    # a k-d tree over the bone's vertices bounds the distance from above (nearest vertex) and from
    # below (nearest vertex minus the longest edge); only points between need an exact query
    tri = bone.vertices[bone.faces]
    longest = float(np.linalg.norm(tri - np.roll(tri, 1, axis=1), axis=2).max())
    d_vert, _ = cKDTree(bone.vertices).query(p)
    out = np.asarray(d_vert, float).copy()
    need = d_vert - longest <= max_distance if max_distance is not None else np.ones(len(p), bool)
    if need.any():
        tm = trimesh.Trimesh(bone.vertices, bone.faces, process=False)
        _, dist, _ = trimesh.proximity.closest_point(tm, p[need])
        out[need] = dist
    return out


def _describe(sel: dict) -> str:
    return "{" + ", ".join(f"{k}={'<mesh>' if isinstance(v, Mesh) else v!r}" for k, v in sel.items()) + "}"


def attachment_areas(mesh: Mesh, origin: dict, insertion: dict):
    """Origin and insertion vertex ids; empty or overlapping sets are an :class:`AttachmentError`."""
    o = select_vertices(mesh, origin, label="origin")
    i = select_vertices(mesh, insertion, label="insertion")
    both = np.intersect1d(o, i)
    if len(both):
        same = len(both) == len(o) == len(i)
        raise AttachmentError(
            f"muscle '{mesh.name}': origin and insertion " + ("are the same vertex set" if same else
                                                               f"share {len(both)} vertices (e.g. {both[:5].tolist()})")
            + "; they must be disjoint areas at the two ends of the muscle")
    return o, i


def _parses(kind_of, t) -> bool:
    try:
        kind_of(t)
        return True
    except ValueError:
        return False


def parse_selection(text: str, *, units: str = "m") -> dict:
    """Parse a command-line selection: ``ids:0,1,2``, ``ids:@file.txt``, ``point:X,Y,Z:R``,
    ``bone:PATH:D`` or ``end:min|max:D`` (lengths in ``units``)."""
    kind, _, rest = text.partition(":")
    forms = {"ids": "ids:0,1,2 or ids:@FILE (whole numbers)", "point": "point:X,Y,Z:R (numbers)",
             "bone": "bone:PATH:D (D a number)", "end": "end:min:D or end:max:D (D a number)"}

    def bad(what):
        return AttachmentError(f"cannot parse selection {text!r}: {what}; the form is {forms[kind]}")

    def numbers(items, kind_of, what):
        try:
            return [kind_of(t) for t in items]
        except ValueError:
            bad_item = next(t for t in items if not _parses(kind_of, t))
            raise bad(f"{what} {bad_item.strip()!r} is not {'a whole number' if kind_of is int else 'a number'}") \
                from None

    if kind == "ids":
        if rest.startswith("@"):
            path = rest[1:]
            if not os.path.isfile(path):
                raise bad(f"{path}: is a folder, not a file" if os.path.isdir(path) else f"{path}: file not found")
            try:
                with open(path, encoding="utf-8") as fh:
                    words = fh.read().replace(",", " ").split()
            except (UnicodeDecodeError, OSError) as exc:
                raise bad(f"{path}: not a text file of vertex ids ({type(exc).__name__})") from None
            return {"ids": numbers(words, int, f"{path}: the entry")}
        return {"ids": numbers([t for t in rest.split(",") if t.strip()], int, "the id")}
    if kind == "point":
        xyz, _, r = rest.rpartition(":")
        p = numbers(xyz.split(","), float, "the coordinate") if xyz else []
        if len(p) != 3:
            raise bad(f"needs 3 coordinates, got {len(p)}")
        return {"point": p, "radius": numbers([r], float, "the radius")[0], "units": units}
    if kind == "bone":
        path, _, d = rest.rpartition(":")
        if not path:
            raise bad("no bone file")
        return {"bone": path, "distance": numbers([d], float, "the distance")[0], "units": units,
                "bone_units": units}
    if kind == "end":
        which, _, d = rest.partition(":")
        if not d.strip():
            raise bad("no distance")
        return {"end": which, "distance": numbers([d], float, "the distance")[0], "units": units}
    raise AttachmentError(f"unknown selection {text!r}: use ids:0,1,2 | ids:@file | point:X,Y,Z:R | "
                          "bone:PATH:D | end:min|max:D")
