"""Sweep files (``warpmuscle sweep SWEEP.toml``): the grid of cells they describe, and the plan that
packs cells into as few simulations as possible (docs/sweeps.md).

Packing: cells that differ only in ``sim.*`` run as worlds of one batched simulation (up to
``options.max_batch`` variants; ``options.pack = false`` gives every SimParams its own
simulation); cells that differ only in ``study.thresholds_deg`` share the simulation and the line
analysis (one run computes all thresholds). Everything else is a separate job.
"""

from __future__ import annotations

import dataclasses
import itertools
import math
import json
import os
from dataclasses import dataclass, field
from pathlib import Path

from .. import lines as L
from ..config import (NAMESPACES, check_scenes, digest, flatten, identity, normalize_param, read_toml,
                      resolve, short)
from ..errors import GridError, suggest

__all__ = ["SweepSpec", "Cell", "Job", "SPEC_TABLES", "OPTION_DEFAULTS", "load_spec", "build_cell", "plan"]

SPEC_TABLES = NAMESPACES + ("grid", "cells", "options")
#: the line of /cells summary_rms_cm (British spelling once warpmuscle.lines has it)
_SUMMARY_LINE = "fibre_centroid"
OPTION_DEFAULTS = {"pack": True, "max_batch": 8, "summary_line": _SUMMARY_LINE, "summary_method": "fd_poly",
                   "name": "", "max_cells": 10000}


@dataclass(frozen=True)
class Cell:
    """One point of a sweep: a full run configuration."""

    index: int
    id: str  #: 12 hex digits of the SHA-256 of :attr:`identity`
    params: dict  #: every explicit parameter (base + varied), dotted keys
    varied: dict  #: the parameters from [grid] / [[cells]]
    scene: str
    scene_overrides: dict  #: dotted scene TOML keys (without the ``scene.`` prefix)
    config: object  #: StudyConfig

    @property
    def identity(self) -> dict:
        return identity(self.scene, self.scene_overrides, self.config)

    def batch_key(self) -> str:
        """Cells with the same key can share one simulation (they differ in sim.* / thresholds only)."""
        ident = self.identity
        ident["config"].pop("sim")
        ident["config"].pop("thresholds_deg")
        return digest(ident)


def build_cell(params: dict, where: str = "parameters", index: int = 0, varied=None, base_dir=None) -> Cell:
    """A :class:`Cell` from normalized dotted parameters."""
    run = resolve(params, where, base_dir)
    return Cell(index=index, id=digest(run.identity), params=dict(params), varied=dict(varied or {}), scene=run.scene,
                scene_overrides=run.scene_overrides, config=run.config)


@dataclass
class SweepSpec:
    """A parsed sweep file (or dict): the base parameters, the grid, the listed cells, the options."""

    cells: list
    base: dict
    grid: dict
    cases: list
    options: dict
    source: str  #: the file, or "<dict>"
    text: str  #: the file's text (stored in the output)
    base_dir: str | None = None


def load_spec(spec, overrides=None) -> SweepSpec:
    """Parse a sweep TOML file (path) or a dict of the same tables; ``overrides`` (dotted keys, e.g.
    from ``--set``) change the base. Every key and value is checked, every scene variant loaded once."""
    if isinstance(spec, SweepSpec):
        return spec
    if isinstance(spec, dict):
        data, text, src, base_dir = spec, json.dumps(spec, sort_keys=True, default=str), "<dict>", None
    else:
        data, text = read_toml(spec, "sweep file")
        src, base_dir = str(spec), str(Path(os.fspath(spec)).resolve().parent)
    if not isinstance(data, dict):
        raise GridError(f"{src}: a sweep is a table of tables, got {type(data).__name__}")
    for k in data:
        if k not in SPEC_TABLES:
            raise GridError(f"{src}: unknown table '{k}'{suggest(k, SPEC_TABLES)}; tables: {', '.join(SPEC_TABLES)}")
    base = {}
    for ns in NAMESPACES:
        if ns in data:
            if not isinstance(data[ns], dict):
                raise GridError(f"{src}: '{ns}' must be a table")
            for k, v in flatten(data[ns], ns).items():
                base[k] = normalize_param(k, v, f"{src} [{ns}]")
    if overrides:
        for k, v in overrides.items():
            base[k] = normalize_param(k, v, "--set")
    for table in ("grid", "options"):
        if not isinstance(data.get(table, {}), dict):
            raise GridError(f"{src}: '{table}' must be a table ([{table}] with keys), got {data[table]!r:.60}")
    grid = {}
    for k, vals in flatten(data.get("grid", {})).items():
        where = f"{src} [grid]"
        if not isinstance(vals, list) or not vals:
            raise GridError(f"{where}: {k} = {vals!r}: a grid entry must be a non-empty list of values")
        grid[k] = [normalize_param(k, v, where) for v in vals]
    cases = []
    raw_cases = data.get("cells", [])
    if not isinstance(raw_cases, list) or not all(isinstance(c, dict) for c in raw_cases):
        raise GridError(f"{src}: 'cells' must be an array of tables ([[cells]])")
    for n, c in enumerate(raw_cases):
        cases.append({k: normalize_param(k, v, f"{src} [[cells]] #{n + 1}") for k, v in flatten(c).items()})
    for k in overrides or {}:
        if k in grid or any(k in c for c in cases):
            raise GridError(f"--set {k}: {src} varies it in [grid] or [[cells]], which would win over --set; "
                             "change the sweep file instead")
    options = dict(OPTION_DEFAULTS)
    for k, v in data.get("options", {}).items():
        if k not in OPTION_DEFAULTS:
            raise GridError(f"{src} [options]: unknown option '{k}'{suggest(k, OPTION_DEFAULTS)}")
        options[k] = v
    _check_options(options, src)
    if not grid and not cases:
        raise GridError(f"{src}: nothing to sweep: no [grid] entry and no [[cells]] (one run of the base "
                        "parameters is `warpmuscle run`)")
    count = math.prod(len(v) for v in grid.values()) * max(1, len(cases))
    if count > options["max_cells"]:
        raise GridError(f"{src}: {count} cells ({' x '.join(str(len(v)) for v in grid.values()) or '1'}"
                        f"{f' x {len(cases)} [[cells]]' if cases else ''}) is more than [options] max_cells = "
                        f"{options['max_cells']} (at seconds to minutes per cell, days of work); raise max_cells "
                        "in [options] if that is meant")
    cells, seen = [], {}
    points = [dict(zip(grid, combo)) for combo in itertools.product(*grid.values())] if grid else [{}]
    for point in points:
        for case in cases or [{}]:
            varied = {**point, **case}
            where = f"{src}: cell {len(cells) + 1} ({short(varied) or 'base'})"
            cell = build_cell({**base, **varied}, where, len(cells), varied, base_dir)
            if cell.id in seen:
                raise GridError(f"{src}: cells {seen[cell.id] + 1} and {len(cells) + 1} are the same run "
                                 f"({short(varied) or 'base'})")
            seen[cell.id] = len(cells)
            cells.append(cell)
    check_scenes(cells, [f"{src}: cell {c.index + 1} ({short(c.varied) or 'base'})" for c in cells])
    return SweepSpec(cells=cells, base=base, grid=grid, cases=cases, options=options, source=src, text=text,
                     base_dir=base_dir)


def _check_options(o, src):
    where = f"{src} [options]"
    if not isinstance(o["pack"], bool):
        raise GridError(f"{where}: pack = {o['pack']!r}: must be true or false")
    if isinstance(o["max_batch"], bool) or not isinstance(o["max_batch"], int) or o["max_batch"] < 1:
        raise GridError(f"{where}: max_batch = {o['max_batch']!r}: must be an integer >= 1")
    if isinstance(o["max_cells"], bool) or not isinstance(o["max_cells"], int) or o["max_cells"] < 1:
        raise GridError(f"{where}: max_cells = {o['max_cells']!r}: must be an integer >= 1")
    if o["summary_method"] not in L.MOMENT_ARM_METHODS:
        raise GridError(f"{where}: summary_method = {o['summary_method']!r}: must be one of "
                         f"{', '.join(L.MOMENT_ARM_METHODS)}{suggest(str(o['summary_method']), L.MOMENT_ARM_METHODS)}")
    line = o["summary_line"]
    if not isinstance(line, str) or not (line in L.LINE_TYPES and line != "fibres" or line.startswith("adaptive_")):
        known = [t for t in L.LINE_TYPES if t != "fibres"] + ["adaptive_<T>deg"]
        raise GridError(f"{where}: summary_line = {line!r}: must be one of {', '.join(known)}"
                         f"{suggest(str(line), known)}")


@dataclass
class Job:
    id: str
    cells: list  #: the cells to compute (pending)
    variants: list  #: [(label, SimParams)]: the whole batch, completed cells' variants included
    config: object  #: batch StudyConfig (its sim/thresholds unused)
    scene: str
    scene_overrides: dict
    batch: list = field(default_factory=list)  #: ids of every cell of the batch (spec order)
    deaths: int = 0
    solo: bool = False


def plan(cells: list, pending: set, options: dict) -> list:
    """Group cells into simulations (see the module docstring); a job's batch is fixed by the whole
    spec, so a resumed job simulates exactly the batch an uninterrupted run would have."""
    groups = {}
    for c in cells:
        groups.setdefault(c.batch_key(), []).append(c)
    jobs = []
    for key, members in groups.items():
        sims = list(dict.fromkeys(c.config.sim for c in members))
        size = options["max_batch"] if options["pack"] else 1
        for k in range(0, len(sims), size):
            chunk = sims[k:k + size]
            todo = [c for c in members if c.config.sim in chunk and c.id in pending]
            if not todo:
                continue
            variants = [(f"v{n}", s) for n, s in enumerate(chunk)]
            first = members[0]
            jobs.append(Job(id=digest([key, [dataclasses.asdict(s) for s in chunk]]), cells=todo, variants=variants,
                             config=first.config, scene=first.scene, scene_overrides=first.scene_overrides,
                             batch=[c.id for c in members if c.config.sim in chunk]))
    return jobs
