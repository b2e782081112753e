"""The data types of preprocessing: its parameters and its result, one muscle's fibres (what the
pipeline produces and the cache stores). Kept apart so that the pipeline, the cache and the HDF5
layer all import them without importing each other."""

from __future__ import annotations

import dataclasses
import json
import math
import os
from dataclasses import dataclass, field

import numpy as np

from ..errors import ParameterError, suggest
from .contours import loop_points
from .field import HarmonicField
from .mesh import Mesh
from .network import Network

__all__ = ["PreprocessParams", "MuscleFibres"]


@dataclass(frozen=True)
class PreprocessParams:
    """Every preprocessing parameter; defaults are the thesis's values (Sections 3 and 6.1.2)."""

    n_fibres: int = 100
    n_slices: int = 20
    template: str = "parallel"
    k_min: float = 1.0
    k_max: float = 2.0
    weights: str = "clamped_cotan"  #: harmonic weights: clamped_cotan | cotan | uniform
    end_offset: float = 0.01  #: first/last slice offset from the attachment values (fraction)
    all_loops: bool = False  #: keep every loop of branching level sets (the template maps to the largest)
    #: where each contour's first point (template corner Q_0) goes: first_mode (the phase of the
    #: contour's first Fourier mode, continuous from slice to slice) | support (its farthest point
    #: along the transported reference, which snaps; before the nineteenth session)
    contour_start: str = "first_mode"
    c_d: float = 0.00003  #: node damping coefficient (eq. 9)
    c_s: float = 0.05  #: spring damping coefficient (eq. 10)
    c_min: float = 1.0  #: stiffness of the outermost in-slice springs
    c_max: float = 1.1  #: stiffness of the innermost in-slice springs
    k_mesh: float = 0.75  #: stiffness of node-to-mesh springs
    mesh_connections: int = 3  #: mesh vertices tied to each outermost node

    def __post_init__(self):
        import numbers

        for f in dataclasses.fields(self):  # the types first: int("a") or int(None) says nothing useful
            v, typ = getattr(self, f.name), type(f.default)
            ok = (isinstance(v, bool) if typ is bool else isinstance(v, str) if typ is str
                  else isinstance(v, numbers.Real) and not isinstance(v, bool) and math.isfinite(v))
            if not ok:
                kind = {"int": "an integer", "float": "a finite number", "bool": "True or False",
                        "str": "a string"}[typ.__name__]
                raise ParameterError(f"PreprocessParams: {f.name} must be {kind}, got {v!r}")
        if int(self.n_fibres) != self.n_fibres or self.n_fibres < 1:
            raise ParameterError(f"n_fibres must be a positive integer, got {self.n_fibres!r}")
        if int(self.n_slices) != self.n_slices or self.n_slices < 2:
            raise ParameterError(f"n_slices must be an integer >= 2, got {self.n_slices!r}")
        from .templates import TEMPLATES

        if self.template not in TEMPLATES:
            raise ParameterError(f"unknown fibre template {self.template!r}{suggest(self.template, TEMPLATES)}; "
                                 f"known: {', '.join(TEMPLATES)}")
        from .contours import CONTOUR_STARTS

        if self.contour_start not in CONTOUR_STARTS:
            raise ParameterError(f"unknown contour_start {self.contour_start!r}{suggest(self.contour_start, CONTOUR_STARTS)}; "
                                 f"known: {', '.join(CONTOUR_STARTS)}")
        if self.weights not in ("clamped_cotan", "cotan", "uniform"):
            raise ParameterError(f"weights must be clamped_cotan, cotan or uniform, got {self.weights!r}")
        if int(self.mesh_connections) != self.mesh_connections or not 1 <= self.mesh_connections <= 64:
            raise ParameterError(f"mesh_connections must be an integer in 1..64 (mesh vertices tied to each "
                                 f"outermost fibre node; the thesis ties 3), got {self.mesh_connections!r}")

    @classmethod
    def from_dict(cls, values: dict, where: str = "parameters") -> "PreprocessParams":
        """Build from a mapping, refusing unknown names with the nearest known one."""
        names = {f.name: f for f in dataclasses.fields(cls)}
        out = {}
        for k, v in values.items():
            if k not in names:
                raise ParameterError(f"{where}: unknown preprocessing parameter '{k}'{suggest(k, names)}")
            typ = type(names[k].default)
            try:
                out[k] = _coerce(typ, v)
            except (TypeError, ValueError, OverflowError):
                kind = {"int": "an integer", "float": "a finite number", "bool": "true or false",
                        "str": "a string"}[typ.__name__]
                raise ParameterError(f"{where}: '{k}' must be {kind}, got {v!r}") from None
        return cls(**out)

    def memory_estimate(self) -> int:
        """Rough peak memory of preprocessing one muscle [bytes]: about 1 KiB per fibre node (measured:
        0.6-0.8 KiB at 200-800 fibres x 20 slices) plus 64 MiB for the mesh and the field."""
        return int(self.n_fibres) * int(self.n_slices) * 1024 + (64 << 20)

    def check_memory(self, where: str = "parameters") -> None:
        """Refuse, before any work, parameters whose preprocessing needs more than half this machine's memory."""
        need = self.memory_estimate()
        try:
            have = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
        except (ValueError, OSError, AttributeError):  # pragma: no cover - not POSIX
            return
        if need > have // 2:
            raise ParameterError(f"{where}: n_fibres = {self.n_fibres} x n_slices = {self.n_slices} would need about "
                                 f"{need / 2**30:.1f} GiB to preprocess (this machine has {have / 2**30:.1f} GiB); "
                                 "use fewer fibres or slices")

    def replace(self, **changes) -> "PreprocessParams":
        return self.from_dict({**dataclasses.asdict(self), **changes})

    def to_json(self) -> str:
        return json.dumps(dataclasses.asdict(self), sort_keys=True)


def _coerce(typ, v):
    """``v`` as ``typ``, strictly: no bool for a number, no fraction for an integer, no number for a
    bool (``true``/``false``, or those words as text from ``--set``), text parsed only from text."""
    import math

    if typ is bool:
        return v if isinstance(v, bool) else _parse_bool(v)
    if isinstance(v, bool):
        raise TypeError(v)
    if typ is int:
        if isinstance(v, str):
            v = float(v) if any(c in v for c in ".eE") else int(v)
        if isinstance(v, float):
            if not v.is_integer():
                raise ValueError(v)
            v = int(v)
        if not isinstance(v, int):
            raise TypeError(v)
        return v
    if typ is float:
        if isinstance(v, str):
            v = float(v)
        if not isinstance(v, (int, float)) or not math.isfinite(v):
            raise ValueError(v)
        return float(v)
    if typ is str:
        if not isinstance(v, str):
            raise TypeError(v)
        return v
    return typ(v)


def _parse_bool(v):
    if isinstance(v, str) and v.lower() in ("1", "true", "yes", "on", "0", "false", "no", "off"):
        return v.lower() in ("1", "true", "yes", "on")
    raise ValueError(v)


@dataclass
class MuscleFibres:
    """Everything preprocessing produces for one muscle (and what the cache stores).

    Attributes
    ----------
    contour_offsets : (n_slices + 1,) int64
        Slice ``k``'s contour points are rows ``contour_offsets[k]:contour_offsets[k+1]`` of the
        concatenated contour arrays.
    contour_vertex_ids, contour_vertex_weights : (m, 4)
        Contour points as combinations of mesh vertices (re-evaluable on a deformed mesh).
    contour_points : (m, 3) float64
        Rest positions [m].
    contour_template_points : (m, 2) float64
        Each contour point's partner on the template slice polygon (eq. 5).
    contour_corners : (n_slices, 4) int64
        Index (within its slice) of the contour point matched to each template corner.
    centre_weights : (m,) float64
        Mean value coordinates of the template centre per slice (the *template_centre* line).
    fibre_nodes : (n_slices, n_fibres, 3) float64
        Morphed fibre points [m].
    outside : (n_slices, n_fibres) bool
        Fibre points that landed outside their contour (projected on its best-fit plane).
    """

    name: str
    params: PreprocessParams
    mesh: Mesh
    origin: np.ndarray
    insertion: np.ndarray
    field: HarmonicField
    slice_values: np.ndarray
    slice_normals: np.ndarray
    slice_loop_perimeters: list
    slice_subdivided: np.ndarray
    contour_offsets: np.ndarray
    contour_vertex_ids: np.ndarray
    contour_vertex_weights: np.ndarray
    contour_points: np.ndarray
    contour_template_points: np.ndarray
    contour_corners: np.ndarray
    centre_weights: np.ndarray
    template_positions: np.ndarray  #: (n_slices, n_fibres, 2) fibre points in the template slice
    fibre_nodes: np.ndarray
    outside: np.ndarray
    network: Network
    key: str = ""
    timings: dict = field(default_factory=dict)
    from_cache: bool = False

    @property
    def n_slices(self) -> int:
        return len(self.slice_values)

    @property
    def n_fibres(self) -> int:
        return self.fibre_nodes.shape[1]

    def contour(self, k: int, vertices=None) -> np.ndarray:
        """Contour ``k``'s points, on the rest mesh or on given (deformed) ``vertices``."""
        a, b = self.contour_offsets[k], self.contour_offsets[k + 1]
        if vertices is None:
            return self.contour_points[a:b]
        return loop_points(vertices, self.contour_vertex_ids[a:b], self.contour_vertex_weights[a:b])

    def template_centre(self, vertices=None) -> np.ndarray:
        """(n_slices, 3) the morphed template centre on every slice (rest or deformed mesh)."""
        out = np.empty((self.n_slices, 3))
        for k in range(self.n_slices):
            a, b = self.contour_offsets[k], self.contour_offsets[k + 1]
            w = self.centre_weights[a:b]
            out[k] = w @ self.contour(k, vertices) / w.sum()
        return out

    def loop_counts(self) -> np.ndarray:
        return np.array([len(p) for p in self.slice_loop_perimeters])

    def summary(self) -> dict:
        net = self.network
        return {
            "muscle": self.name,
            "vertices": self.mesh.vertex_count,
            "faces": len(self.mesh.faces),
            "origin_vertices": int(len(self.origin)),
            "insertion_vertices": int(len(self.insertion)),
            "interior_extrema": int(len(self.field.interior_extrema)),
            "clamped_angles": int(self.field.clamped_angles),
            "slices": self.n_slices,
            "fibres": self.n_fibres,
            "contour_points": int(len(self.contour_points)),
            "branching_slices": int((self.loop_counts() > 1).sum()),
            "subdivided_points": int(self.slice_subdivided.sum()),
            "fibre_points_outside": int(self.outside.sum()),
            "nodes": net.node_count,
            "springs": int(len(net.springs)),
            "mesh_springs": int(len(net.mesh_springs)),
        }
