"""Sweep files (``format = warpmuscle-sweep``): the writer that rewrites the file after every job
(through a temporary file renamed into place) and the readers. Layout: :data:`.schema.SCHEMA`
``["grid"]``; each completed cell's group holds a run file's content (:mod:`.run`)."""

from __future__ import annotations

import contextlib
import datetime as _dt
import io
import json
import os

import numpy as np

from ..errors import FileKindError, GridError
from ..paths import not_a_file
from .common import FORMAT_VERSION, atomic_h5, file_format, newer_format, root_attributes, text
from .run import read_moment_arms
from .schema import FORMATS, put

__all__ = ["FORMAT", "is_grid_file", "existing_cells", "GridWriter", "open_grid", "read_cells", "cell_moment_arms"]

KIND = "grid"
FORMAT = FORMATS[KIND]


def _json(obj) -> str:
    return json.dumps(obj, sort_keys=True, default=str)


def is_grid_file(h5) -> bool:
    """Whether ``h5`` (an open h5py File/Group or a path) is a sweep file (``format = warpmuscle-sweep``)."""
    if isinstance(h5, (str, os.PathLike)):
        import h5py

        try:
            with h5py.File(h5, "r") as f:
                return is_grid_file(f)
        except OSError:
            return False
    return file_format(h5) == FORMAT


def existing_cells(output: str) -> dict:
    """{cell id: attributes} of the cells in an existing sweep file (refuses any other file)."""
    import h5py

    if not os.path.exists(output):
        return {}
    try:
        h5 = h5py.File(output, "r")
    except OSError as exc:
        raise FileKindError(f"{output}: exists and is not a readable HDF5 file ({exc}); choose another --output "
                         "or remove it") from None
    with h5:
        if not is_grid_file(h5):
            raise FileKindError(f"{output}: exists and is not a warpmuscle sweep file (format "
                             f"{h5.attrs.get('format')!r}); choose another --output or remove it")
        return {cid: dict(g.attrs) for cid, g in h5.get("cell", {}).items()}


def _cells_dtype():
    import h5py

    s = h5py.string_dtype()
    return np.dtype([("index", "i4"), ("id", "S12"), ("status", "S10"), ("wall_time_s", "f8"),
                     ("summary_rms_cm", "f8"), ("batch_size", "i4"), ("in_spec", "i1"), ("params", s),
                     ("error", s), ("computed_utc", "S25")])


class GridWriter:
    """Rewrites the output through a temporary file renamed into place after every job."""

    def __init__(self, output, spec, command, fresh: bool, version: str):
        self.output, self.spec, self.command, self.version = output, spec, command, version
        self.fresh = fresh
        self.first_created = None
        self.rows = {}  # id -> table row dict
        if not fresh and os.path.exists(output):
            import h5py

            with h5py.File(output, "r") as h5:
                self.first_created = h5.attrs.get("first_created_utc")
                for cid, g in h5.get("cell", {}).items():
                    a = g.attrs
                    self.rows[cid] = {"id": cid, "status": text(a.get("status", "")),
                                      "wall_time_s": float(a.get("wall_time_s", np.nan)),
                                      "summary_rms_cm": float(a.get("summary_rms_cm", np.nan)),
                                      "batch_size": int(a.get("batch_size", 0)), "params": text(a.get("params", "{}")),
                                      "error": text(a.get("error", "")), "computed_utc": text(a.get("computed_utc", ""))}
        self.in_spec = {c.id: c for c in spec.cells}
        for c in spec.cells:
            self.rows.setdefault(c.id, {"id": c.id, "status": "pending", "wall_time_s": np.nan,
                                        "summary_rms_cm": np.nan, "batch_size": 0, "params": _json(c.params),
                                        "error": "", "computed_utc": ""})
        self.has_data = {cid for cid, r in self.rows.items() if r["status"] != "pending"}

    def commit(self, results: list, cells: dict, meta: dict) -> None:
        import h5py

        now = _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds")
        new = {r["id"]: r for r in results}
        old = None
        if os.path.exists(self.output) and not self.fresh:
            old = h5py.File(self.output, "r")
        try:
            with atomic_h5(self.output) as h5:
                device = self.spec.cells[0].config.device if self.spec.cells else "cpu"
                root_attributes(h5, kind="sweep", seed=self.spec.base.get("study.seed"), device=device,
                                command=self.command)
                h5.attrs["first_created_utc"] = self.first_created or now
                h5.attrs["spec"] = self.spec.text
                h5.attrs["spec_source"] = self.spec.source
                h5.attrs["base"] = _json(self.spec.base)
                h5.attrs["grid"] = _json(self.spec.grid)
                h5.attrs["options"] = _json(self.spec.options)
                h5.attrs["code_version"] = self.version
                grp = h5.create_group("cell")
                if old is not None and "cell" in old:
                    for cid in old["cell"]:
                        if cid not in new:
                            h5.copy(old["cell"][cid], grp, name=cid)
                for cid, r in new.items():
                    g = grp.create_group(cid)
                    if r.get("h5"):
                        with h5py.File(io.BytesIO(r["h5"]), "r") as src:
                            for k, v in src.attrs.items():
                                g.attrs[k] = v
                            for k in src:
                                h5.copy(src[k], g, name=k)
                    cell = cells[cid]
                    batch = meta.get("batch", {}).get(cid, [])
                    attrs = {"cell_id": cid, "index": cell.index, "params": _json(cell.params),
                             "varied": _json(cell.varied), "identity": _json(cell.identity), "scene_name": cell.scene,
                             "scene_overrides": _json(cell.scene_overrides), "config": cell.config.to_json(),
                             "status": r["status"], "error": r["error"], "traceback": r.get("traceback", ""),
                             "wall_time_s": float(r["wall_time_s"]),
                             "batch_wall_time_s": float(r.get("batch_wall_time_s", np.nan)),
                             "summary_rms_cm": float(r["summary_rms_cm"]),
                             "summary_line": self.spec.options["summary_line"],
                             "summary_method": self.spec.options["summary_method"],
                             "muscle_frames": int(r.get("muscle_frames", 0)), "code_version": self.version,
                             "computed_utc": now, "run_id": meta["run_id"], "compute_pid": int(r.get("pid", -1)),
                             "compute_host": str(r.get("host", "")),
                             "attempts": int(meta.get("attempts", {}).get(cid, 1)),
                             "batch": json.dumps(batch), "batch_size": len(batch) or 1}
                    for k, v in attrs.items():
                        g.attrs[k] = v
                    self.rows[cid] = {"id": cid, "status": r["status"], "wall_time_s": float(r["wall_time_s"]),
                                      "summary_rms_cm": float(r["summary_rms_cm"]), "batch_size": attrs["batch_size"],
                                      "params": attrs["params"], "error": r["error"], "computed_utc": now}
                    self.has_data.add(cid)
                self._table(h5)
        finally:
            if old is not None:
                old.close()
        self.fresh = False
        with contextlib.suppress(OSError):  # mkstemp made it 0600: give it the usual permissions
            mask = os.umask(0)
            os.umask(mask)
            os.chmod(self.output, 0o666 & ~mask)

    def _table(self, h5):
        order = [c.id for c in self.spec.cells] + sorted(cid for cid in self.rows if cid not in self.in_spec)
        arr = np.zeros(len(order), _cells_dtype())
        for k, cid in enumerate(order):
            r = self.rows[cid]
            cell = self.in_spec.get(cid)
            arr[k] = (cell.index if cell else -1, cid.encode(), r["status"].encode(), r["wall_time_s"],
                      r["summary_rms_cm"], r["batch_size"], 1 if cell else 0, r["params"], r["error"],
                      r["computed_utc"].encode())
        ds = put(h5, KIND, "cells", arr)
        ds.attrs["summary"] = (f"summary_rms_cm: root mean square over muscles and joints of the metrics' rms_cm of line "
                               f"'{self.spec.options['summary_line']}' by method '{self.spec.options['summary_method']}' "
                               "(against the fibres)")
        ds.attrs["statuses"] = "ok | diverged | failed | pending"


def open_grid(sweep_file):
    import h5py

    if isinstance(sweep_file, (str, os.PathLike)):
        if not os.path.isfile(sweep_file):
            raise GridError(f"{sweep_file}: {not_a_file(sweep_file)}")
        try:
            h5 = h5py.File(sweep_file, "r")
        except OSError as exc:
            raise GridError(f"{sweep_file}: not a readable HDF5 file ({exc})") from None
        if not is_grid_file(h5):
            h5.close()
            raise FileKindError(f"{sweep_file}: not a warpmuscle sweep file")
        if (v := newer_format(h5)) is not None:
            h5.close()
            raise FileKindError(f"{sweep_file}: written by a newer warpmuscle (format version {v}; this one reads "
                                f"up to {FORMAT_VERSION}): update warpmuscle to read it")
        return h5, True
    return sweep_file, False


def read_cells(sweep_file) -> list[dict]:
    """The ``/cells`` table as dicts (``params`` decoded from JSON)."""
    h5, own = open_grid(sweep_file)
    try:
        out = []
        for r in h5["cells"][()]:
            d = {n: (text(r[n]) if isinstance(r[n], (bytes, str)) else r[n].item()) for n in r.dtype.names}
            d["params"] = json.loads(d["params"]) if d["params"] else {}
            out.append(d)
        return out
    finally:
        if own:
            h5.close()


def cell_moment_arms(group, line: str = "fibres", method: str = "fd_poly") -> dict:
    """{(muscle, sweep): (angles [rad], moment arm [m])} of a cell group (see :func:`.run.read_moment_arms`)."""
    return read_moment_arms(group, line, method)
