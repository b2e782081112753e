"""Preprocessing files (``format = warpmuscle-preprocess``): what ``warpmuscle preprocess --output``
writes and what the preprocessing cache holds, one file per muscle and key. Layout:
:data:`.schema.SCHEMA` ``["preprocess"]``.

This module knows arrays, not types: :func:`write_preprocess` reads the attributes of a
``MuscleFibres`` by name and :func:`read_preprocess` returns plain arrays and attributes, which
:mod:`warpmuscle.preprocess.cache` turns back into a ``MuscleFibres``.
"""

from __future__ import annotations

import json
import os

from ..errors import CacheError
from .common import atomic_h5, file_format, root_attributes, text
from .schema import FORMATS, SCHEMA, Dataset, put

__all__ = ["CACHE_FORMAT", "write_preprocess", "read_preprocess"]

KIND = "preprocess"
CACHE_FORMAT = "preprocess-2"  #: 2: the mesh springs tie the template's outer ring (FibreTemplate.outer)

_GROUP_SOURCE = {"contours": None, "fibres": None, "network": "network"}  # attribute of res holding the arrays


def _entries(group: str):
    return [e for e in SCHEMA[KIND] if isinstance(e, Dataset) and e.path.split("/")[0] == group]


def write_preprocess(res, path) -> None:
    """Write a ``MuscleFibres`` to ``path`` (atomically)."""
    with atomic_h5(path) as h5:
        root_attributes(h5, kind=KIND)
        h5.attrs["cache_format"] = CACHE_FORMAT
        h5.attrs["key"] = res.key
        h5.attrs["muscle"] = res.name
        h5.attrs["params"] = res.params.to_json()
        h5.attrs["timings"] = json.dumps(res.timings)
        g = h5.create_group("mesh")
        put(g, KIND, "mesh/vertices", res.mesh.vertices)
        put(g, KIND, "mesh/faces", res.mesh.faces)
        g.attrs["intake_report"] = json.dumps(res.mesh.report.as_dict())
        g.attrs["digest"] = res.mesh.digest()
        g = h5.create_group("attachments")
        put(g, KIND, "attachments/origin", res.origin)
        put(g, KIND, "attachments/insertion", res.insertion)
        g = h5.create_group("field")
        put(g, KIND, "field/values", res.field.values)
        put(g, KIND, "field/interior_extrema", res.field.interior_extrema)
        for a in ("k_min", "k_max", "weights", "clamped_angles"):
            g.attrs[a] = getattr(res.field, a)
        for group, source in _GROUP_SOURCE.items():
            g = h5.create_group(group)
            obj = getattr(res, source) if source else res
            for e in _entries(group):
                put(g, KIND, e.path, getattr(obj, e.name))
        h5["contours"].attrs["loop_perimeters"] = json.dumps(res.slice_loop_perimeters)
        h5["network"].attrs["c_d"] = res.network.c_d
        h5["network"].attrs["c_s"] = res.network.c_s


def read_preprocess(path) -> dict:
    """A preprocessing file as ``{"attrs": {...}, group: {"data": {name: array}, "attrs": {...}}}``;
    refuses files of another kind or cache format with :class:`~warpmuscle.errors.CacheError`."""
    import h5py

    path = os.fspath(path)
    try:
        h5 = h5py.File(path, "r")
    except OSError as exc:
        raise CacheError(f"{path}: not a readable HDF5 file ({exc})") from None
    with h5:
        if file_format(h5) != FORMATS[KIND] or text(h5.attrs.get("cache_format", "")) != CACHE_FORMAT:
            raise CacheError(f"{path}: not a warpmuscle preprocessing file of format {CACHE_FORMAT}")
        out = {"attrs": {k: (text(v) if isinstance(v, (bytes, str)) else v) for k, v in h5.attrs.items()}}
        try:
            for group in ("mesh", "attachments", "field", "contours", "fibres", "network"):
                g = h5[group]
                out[group] = {"data": {e.name: g[e.name][()] for e in _entries(group)},
                              "attrs": {k: (text(v) if isinstance(v, (bytes, str)) else v) for k, v in g.attrs.items()}}
        except KeyError as exc:
            raise CacheError(f"{path}: incomplete preprocessing file (missing {exc})") from None
        return out
