"""Checkpoints of a run in progress (``format = warpmuscle-partial``): one HDF5 file per completed
sweep in the folder ``.<output>.partial/`` next to the output, holding that sweep's simulated
frames (:class:`~warpmuscle.simulate.SweepFrames`, every world). A rerun of the same run (same
identity and code version: the ``key``) reads them instead of simulating again and redoes only the
line analysis, which is deterministic, so the numbers equal an uninterrupted run's. Layout:
:data:`.schema.SCHEMA` ``["partial"]``.

Nothing here runs code from a file: arrays are HDF5 datasets, everything else JSON; a file whose
marker, key, sweep or fields do not match is ignored (and replaced). File names are a hash of the
sweep's name, so no name reaches the file system.
"""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import json
import os
import shutil
from pathlib import Path

import numpy as np

from .common import atomic_h5, file_format, root_attributes, text
from .schema import FORMATS

__all__ = ["Checkpoint", "partial_folder"]

KIND = "partial"


def partial_folder(output) -> Path:
    """The checkpoint folder of ``output``: ``.<name>.partial`` in the output's folder."""
    out = Path(os.path.abspath(os.fspath(output)))
    return out.parent / f".{out.name}.partial"


class Checkpoint:
    """Per-sweep checkpoints under ``folder`` valid for ``key`` (see the module docstring); the object
    :func:`warpmuscle.study.run_study` takes as ``checkpoint``."""

    def __init__(self, folder, key: str, by_muscles: bool = False):
        self.folder = Path(folder)
        self.key = str(key)
        #: units are (sweep, muscles) parts of a run spread over workers, named ``sweep|m1+m2``
        self.by_muscles = bool(by_muscles)

    def path(self, sweep: str) -> Path:
        return self.folder / f"sweep-{hashlib.sha256(sweep.encode('utf-8', 'surrogatepass')).hexdigest()[:20]}.h5"

    def load(self, sweep: str):
        """(list of SweepFrames, timings) of ``sweep`` when a valid checkpoint exists, else None."""
        import h5py

        from ..simulate import SweepFrames

        p = self.path(sweep)
        if not p.is_file():
            return None
        try:
            with h5py.File(p, "r") as h5:
                if (file_format(h5) != FORMATS[KIND] or text(h5.attrs.get("key", "")) != self.key
                        or text(h5.attrs.get("sweep", "")) != sweep):
                    return None
                timings = json.loads(text(h5.attrs["timings"]))
                n = int(h5.attrs["world_count"])
                frames = [_read_frames(h5["worlds"][str(k)], SweepFrames) for k in range(n)]
        except Exception:  # noqa: BLE001 - any unreadable or foreign checkpoint is recomputed, never trusted
            return None
        if not isinstance(timings, dict) or any(f is None for f in frames):
            return None
        return frames, timings

    def save(self, sweep: str, frames: list, timings: dict) -> None:
        """Store ``sweep``'s frames (atomically: a temporary file renamed into place)."""
        self.folder.mkdir(parents=True, exist_ok=True)
        with atomic_h5(self.path(sweep)) as h5:
            root_attributes(h5, kind=KIND)
            h5.attrs["key"] = self.key
            h5.attrs["sweep"] = sweep
            h5.attrs["timings"] = json.dumps(timings)
            h5.attrs["world_count"] = len(frames)
            g = h5.create_group("worlds")
            for k, fr in enumerate(frames):
                _write_frames(g.create_group(str(k)), fr)

    def clear(self) -> None:
        """Remove the checkpoint folder (after the output was written)."""
        shutil.rmtree(self.folder, ignore_errors=True)


def _write_frames(g, fr) -> None:
    other = {}
    for f in dataclasses.fields(fr):
        v = getattr(fr, f.name)
        if isinstance(v, np.ndarray):
            g.create_dataset(f.name, data=v)
        elif isinstance(v, list) and v and all(isinstance(x, np.ndarray) for x in v):
            gl = g.create_group(f.name)
            gl.attrs["length"] = len(v)
            for n, x in enumerate(v):
                gl.create_dataset(str(n), data=x)
        else:
            other[f.name] = v
    g.attrs["json_fields"] = json.dumps(other)


def _read_frames(g, cls):
    """A ``cls`` (SweepFrames) from a group written by :func:`_write_frames`, or None when its fields
    do not match the class (another code version)."""
    import h5py

    kw = json.loads(text(g.attrs["json_fields"]))
    if not isinstance(kw, dict):
        return None
    for name, obj in g.items():
        if isinstance(obj, h5py.Dataset):
            kw[name] = obj[()]
        else:
            kw[name] = [obj[str(n)][()] for n in range(int(obj.attrs["length"]))]
    names = {f.name for f in dataclasses.fields(cls)}
    required = {f.name for f in dataclasses.fields(cls)
                if f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING}
    if not set(kw) <= names or not required <= set(kw):
        return None
    with contextlib.suppress(TypeError):
        return cls(**kw)
    return None
