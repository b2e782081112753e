"""HDF5 cache of preprocessing results.

A result is keyed by the SHA-256 of the cleaned mesh, the attachment vertex ids, every parameter,
the cache format and the code that computes it (:func:`preprocess_version`); ``lookup`` returns the
stored result only when the key matches, so a changed mesh, parameter or preprocessing code
recomputes. The same file format is what ``warpmuscle preprocess --output`` writes.
"""

from __future__ import annotations

import functools
import hashlib
import json
import os

import numpy as np

from ..errors import CacheError
from ..paths import check_path_arg, not_a_file, safe_filename
from ..h5.preprocess import CACHE_FORMAT, read_preprocess, write_preprocess
from .field import HarmonicField
from .mesh import IntakeReport, Mesh
from .network import Network
from .types import MuscleFibres, PreprocessParams

__all__ = ["cache_key", "cache_path", "lookup", "store", "save", "load"]


@functools.lru_cache(maxsize=1)
def preprocess_version() -> str:
    """A digest of the code the fibres come from: this subpackage's sources, the geometry helpers it
    uses, the cache's file layout, and the numpy, scipy, warp-lang and trimesh versions (the field's
    sparse solve is scipy's). Not the whole package's :func:`~warpmuscle.h5.common.code_version`:
    an edit of the simulator keeps the cached fibres; an edit of the preprocessing does not (before,
    only a hand-bumped ``CACHE_FORMAT`` did, and a change of the contours kept stale fibres)."""
    from .. import geometry
    from ..h5 import preprocess as layout
    from ..h5.common import library_versions, source_digest

    here = os.path.dirname(os.path.abspath(__file__))
    return source_digest([here, os.path.abspath(geometry.__file__), os.path.abspath(layout.__file__)],
                         library_versions())


def cache_key(mesh: Mesh, origin, insertion, params, slice_through=()) -> str:
    h = hashlib.sha256()
    h.update(CACHE_FORMAT.encode())
    h.update(preprocess_version().encode())
    h.update(mesh.digest().encode())
    h.update(np.asarray(origin, np.int64).tobytes())
    h.update(b"|")
    h.update(np.asarray(insertion, np.int64).tobytes())
    h.update(params.to_json().encode())
    for g in slice_through:  # none: the key of a muscle preprocessed without them
        h.update(b"|through|")
        h.update(np.asarray(g, np.int64).tobytes())
    return h.hexdigest()


def cache_path(cache_dir, name: str, key: str) -> str:
    return os.path.join(os.fspath(cache_dir), f"{safe_filename(name, 64)}-{key[:16]}.h5")


def lookup(cache_dir, name: str, key: str):
    path = cache_path(cache_dir, name, key)
    if not os.path.exists(path):
        return None
    try:
        res = load(path)
    except (CacheError, OSError):
        return None  # unreadable or foreign file: recompute and overwrite
    if res.key != key:
        return None
    res.from_cache = True
    return res


def store(cache_dir, res) -> str:
    path = cache_path(cache_dir, res.name, res.key)
    save(res, path)
    return path


def save(res, path) -> None:
    """Write a :class:`~warpmuscle.preprocess.types.MuscleFibres` to ``path`` (atomically; layout in
    :mod:`warpmuscle.h5.preprocess`)."""
    if not isinstance(res, MuscleFibres):
        raise CacheError(f"save_preprocessed: expected the MuscleFibres that preprocess() returns, got "
                         f"{type(res).__name__}")
    check_path_arg(path, "save_preprocessed", "path", CacheError)
    write_preprocess(res, path)


def load(path) -> MuscleFibres:
    """Read a file written by :func:`save` back into a ``MuscleFibres``."""
    check_path_arg(path, "load_preprocessed", "path", CacheError)
    if not os.path.isfile(path):
        raise CacheError(f"{os.fspath(path)}: {not_a_file(path, 'preprocessing file')}")
    rec = read_preprocess(path)
    try:
        return _from_record(rec)
    except (KeyError, TypeError, ValueError) as exc:
        raise CacheError(f"{os.fspath(path)}: malformed preprocessing file ({type(exc).__name__}: {exc})") from None


def _from_record(rec: dict) -> MuscleFibres:
    attrs, m, f, n = rec["attrs"], rec["mesh"], rec["field"], rec["network"]
    rep = IntakeReport(**{k: v for k, v in json.loads(m["attrs"]["intake_report"]).items() if k != "genus"})
    name = str(attrs["muscle"])
    mesh = Mesh(m["data"]["vertices"], m["data"]["faces"], name, rep)
    fa = f["attrs"]
    fld = HarmonicField(values=f["data"]["values"], k_min=float(fa["k_min"]), k_max=float(fa["k_max"]),
                        weights=str(fa["weights"]), clamped_angles=int(fa["clamped_angles"]),
                        interior_extrema=f["data"]["interior_extrema"])
    fib = rec["fibres"]["data"]
    S, F = fib["fibre_nodes"].shape[:2]
    net = Network(n_slices=S, n_fibres=F, c_d=float(n["attrs"]["c_d"]), c_s=float(n["attrs"]["c_s"]), **n["data"])
    return MuscleFibres(
        name=name, params=PreprocessParams.from_dict(json.loads(attrs["params"])), mesh=mesh,
        origin=rec["attachments"]["data"]["origin"], insertion=rec["attachments"]["data"]["insertion"], field=fld,
        slice_loop_perimeters=json.loads(rec["contours"]["attrs"]["loop_perimeters"]), network=net,
        key=str(attrs["key"]), timings=json.loads(attrs["timings"]), **rec["contours"]["data"], **fib)
