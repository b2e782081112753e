"""HDF5 cache of preprocessing results.

A result is keyed by the SHA-256 of the cleaned mesh, the attachment vertex ids, every parameter and
the cache format; ``lookup`` returns the stored result only when the key matches, so a changed mesh
or parameter recomputes. The same file format is what ``warpmuscle preprocess --output`` writes.
"""

from __future__ import annotations

import hashlib
import json
import os

import numpy as np

from ..errors import CacheError
from ..h5io import atomic_h5, root_attributes, write_array
from .field import HarmonicField
from .mesh import IntakeReport, Mesh
from .network import Network

__all__ = ["cache_key", "cache_path", "lookup", "store", "save", "load"]

CACHE_FORMAT = "preprocess-1"


def cache_key(mesh: Mesh, origin, insertion, params) -> str:
    h = hashlib.sha256()
    h.update(CACHE_FORMAT.encode())
    h.update(mesh.digest().encode())
    h.update(np.asarray(origin, np.int64).tobytes())
    h.update(b"|")
    h.update(np.asarray(insertion, np.int64).tobytes())
    h.update(params.to_json().encode())
    return h.hexdigest()


def cache_path(cache_dir, name: str, key: str) -> str:
    safe = "".join(ch if ch.isalnum() or ch in "-_" else "_" for ch in name)
    return os.path.join(os.fspath(cache_dir), f"{safe}-{key[:16]}.h5")


def lookup(cache_dir, name: str, key: str):
    path = cache_path(cache_dir, name, key)
    if not os.path.exists(path):
        return None
    try:
        res = load(path)
    except (CacheError, OSError, KeyError):
        return None  # unreadable or foreign file: recompute and overwrite
    if res.key != key:
        return None
    res.from_cache = True
    return res


def store(cache_dir, res) -> str:
    path = cache_path(cache_dir, res.name, res.key)
    save(res, path)
    return path


_NET = {
    "nodes": ("m", ["node", "xyz"]),
    "springs": ("index", ["spring", "end"]),
    "spring_rest": ("m", ["spring"]),
    "spring_stiffness": ("1", ["spring"]),
    "spring_kind": ("1", ["spring"]),
    "mesh_springs": ("index", ["mesh_spring", "node_vertex"]),
    "mesh_spring_rest": ("m", ["mesh_spring"]),
    "mesh_spring_stiffness": ("1", ["mesh_spring"]),
    "node_depth": ("1", ["fibre"]),
}
_CONTOURS = {
    "slice_values": ("1", ["slice"]),
    "slice_normals": ("1", ["slice", "xyz"]),
    "slice_subdivided": ("1", ["slice"]),
    "contour_offsets": ("index", ["slice_plus_one"]),
    "contour_vertex_ids": ("index", ["contour_point", "term"]),
    "contour_vertex_weights": ("1", ["contour_point", "term"]),
    "contour_points": ("m", ["contour_point", "xyz"]),
    "contour_template_points": ("1", ["contour_point", "uv"]),
    "contour_corners": ("index", ["slice", "corner"]),
    "centre_weights": ("1", ["contour_point"]),
}
_FIBRES = {
    "template_positions": ("1", ["slice", "fibre", "uv"]),
    "fibre_nodes": ("m", ["slice", "fibre", "xyz"]),
    "outside": ("1", ["slice", "fibre"]),
}


def save(res, path) -> None:
    """Write a :class:`~warpmuscle.preprocess.pipeline.MuscleFibres` to ``path`` (atomically)."""
    with atomic_h5(path) as h5:
        root_attributes(h5, kind="preprocess")
        h5.attrs["cache_format"] = CACHE_FORMAT
        h5.attrs["key"] = res.key
        h5.attrs["muscle"] = res.name
        h5.attrs["params"] = res.params.to_json()
        h5.attrs["timings"] = json.dumps(res.timings)
        g = h5.create_group("mesh")
        write_array(g, "vertices", res.mesh.vertices, "m", ["vertex", "xyz"])
        write_array(g, "faces", res.mesh.faces, "index", ["face", "corner"])
        g.attrs["intake_report"] = json.dumps(res.mesh.report.as_dict())
        g.attrs["digest"] = res.mesh.digest()
        g = h5.create_group("attachments")
        write_array(g, "origin", res.origin, "index", ["vertex"])
        write_array(g, "insertion", res.insertion, "index", ["vertex"])
        g = h5.create_group("field")
        write_array(g, "values", res.field.values, "1", ["vertex"])
        write_array(g, "interior_extrema", res.field.interior_extrema, "index", ["vertex"])
        for a in ("k_min", "k_max", "weights", "clamped_angles"):
            g.attrs[a] = getattr(res.field, a)
        g = h5.create_group("contours")
        for name, (unit, dims) in _CONTOURS.items():
            write_array(g, name, getattr(res, name), unit, dims)
        g.attrs["loop_perimeters"] = json.dumps(res.slice_loop_perimeters)
        g = h5.create_group("fibres")
        for name, (unit, dims) in _FIBRES.items():
            write_array(g, name, getattr(res, name), unit, dims)
        g = h5.create_group("network")
        for name, (unit, dims) in _NET.items():
            write_array(g, name, getattr(res.network, name), unit, dims)
        g.attrs["c_d"] = res.network.c_d
        g.attrs["c_s"] = res.network.c_s


def load(path):
    """Read a file written by :func:`save` back into a ``MuscleFibres``."""
    import h5py

    from .pipeline import MuscleFibres, PreprocessParams

    path = os.fspath(path)
    try:
        h5 = h5py.File(path, "r")
    except OSError as exc:
        raise CacheError(f"{path}: not a readable HDF5 file ({exc})") from None
    with h5:
        if h5.attrs.get("cache_format") != CACHE_FORMAT:
            raise CacheError(f"{path}: not a warpmuscle preprocessing file of format {CACHE_FORMAT}")
        rep = IntakeReport(**{k: v for k, v in json.loads(h5["mesh"].attrs["intake_report"]).items()
                              if k != "genus"})
        name = str(h5.attrs["muscle"])
        mesh = Mesh(h5["mesh/vertices"][()], h5["mesh/faces"][()], name, rep)
        f = h5["field"]
        fld = HarmonicField(values=f["values"][()], k_min=float(f.attrs["k_min"]), k_max=float(f.attrs["k_max"]),
                            weights=str(f.attrs["weights"]), clamped_angles=int(f.attrs["clamped_angles"]),
                            interior_extrema=f["interior_extrema"][()])
        n = h5["network"]
        nodes = n["nodes"][()]
        fib = {k: h5["fibres"][k][()] for k in _FIBRES}
        S, F = fib["fibre_nodes"].shape[:2]
        net = Network(n_slices=S, n_fibres=F, c_d=float(n.attrs["c_d"]), c_s=float(n.attrs["c_s"]),
                      **{k: n[k][()] for k in _NET})
        del nodes
        con = {k: h5["contours"][k][()] for k in _CONTOURS}
        return MuscleFibres(
            name=name, params=PreprocessParams.from_dict(json.loads(h5.attrs["params"])), mesh=mesh,
            origin=h5["attachments/origin"][()], insertion=h5["attachments/insertion"][()], field=fld,
            slice_loop_perimeters=json.loads(h5["contours"].attrs["loop_perimeters"]), network=net,
            key=str(h5.attrs["key"]), timings=json.loads(h5.attrs["timings"]), **con, **fib)
