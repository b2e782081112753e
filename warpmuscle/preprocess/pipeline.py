"""The whole preprocessing of one muscle: field -> contours -> matching -> morphing -> network."""

from __future__ import annotations

import dataclasses
import json
import time
from dataclasses import dataclass, field

import numpy as np

from ..errors import ParameterError, suggest
from .attachments import attachment_areas
from .contours import Slice, extract_contours, loop_points, slice_values
from .field import HarmonicField, harmonic_field
from .matching import match_contour
from .mesh import Mesh, edge_topology
from .morph import mean_value_coordinates, morph_points, plane_basis, points_in_polygon
from .network import Network, build_network
from .templates import make_template

__all__ = ["PreprocessParams", "MuscleFibres", "preprocess", "preprocess_ids"]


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
    c_d: float = 0.00003  #: node damping coefficient (eq. 9)
    c_s: float = 0.05  #: spring damping coefficient (eq. 10)
    c_min: float = 1.0  #: stiffness of the outermost in-slice springs
    c_max: float = 1.1  #: stiffness of the innermost in-slice springs
    k_mesh: float = 0.75  #: stiffness of node-to-mesh springs
    mesh_connections: int = 3  #: mesh vertices tied to each outermost node

    def __post_init__(self):
        if int(self.n_fibres) != self.n_fibres or self.n_fibres < 1:
            raise ParameterError(f"n_fibres must be a positive integer, got {self.n_fibres!r}")
        if int(self.n_slices) != self.n_slices or self.n_slices < 2:
            raise ParameterError(f"n_slices must be an integer >= 2, got {self.n_slices!r}")
        if self.weights not in ("clamped_cotan", "cotan", "uniform"):
            raise ParameterError(f"weights must be clamped_cotan, cotan or uniform, got {self.weights!r}")
        if int(self.mesh_connections) != self.mesh_connections or self.mesh_connections < 1:
            raise ParameterError(f"mesh_connections must be a positive integer, got {self.mesh_connections!r}")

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
                out[k] = typ(v) if typ is not bool or isinstance(v, bool) else _parse_bool(v)
            except (TypeError, ValueError):
                raise ParameterError(f"{where}: '{k}' must be {typ.__name__}, got {v!r}") from None
        return cls(**out)

    def replace(self, **changes) -> "PreprocessParams":
        return self.from_dict({**dataclasses.asdict(self), **changes})

    def to_json(self) -> str:
        return json.dumps(dataclasses.asdict(self), sort_keys=True)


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


def preprocess(mesh: Mesh, origin: dict, insertion: dict, params: PreprocessParams | None = None,
               *, cache_dir=None) -> MuscleFibres:
    """Preprocess a muscle whose attachment areas are given as selections (see
    :mod:`warpmuscle.preprocess.attachments`); with ``cache_dir``, reuse a matching cache file."""
    t0 = time.perf_counter()
    o, i = attachment_areas(mesh, origin, insertion)
    t_att = time.perf_counter() - t0
    res = preprocess_ids(mesh, o, i, params, cache_dir=cache_dir)
    res.timings = {"attachments": t_att, **res.timings}
    return res


def preprocess_ids(mesh: Mesh, origin: np.ndarray, insertion: np.ndarray,
                   params: PreprocessParams | None = None, *, cache_dir=None) -> MuscleFibres:
    """Preprocess a muscle whose origin and insertion vertex ids are known."""
    from . import cache

    params = params or PreprocessParams()
    origin = np.unique(np.asarray(origin, np.int64))
    insertion = np.unique(np.asarray(insertion, np.int64))
    key = cache.cache_key(mesh, origin, insertion, params)
    if cache_dir is not None:
        hit = cache.lookup(cache_dir, mesh.name, key)
        if hit is not None:
            return hit
    timings = {}
    t = time.perf_counter()
    topo = edge_topology(mesh.faces)[:2]
    fld = harmonic_field(mesh, origin, insertion, params.k_min, params.k_max, params.weights, topo)
    timings["field"] = time.perf_counter() - t

    t = time.perf_counter()
    samples = slice_values(params.k_min, params.k_max, params.n_slices, params.end_offset)
    slices = extract_contours(mesh, fld.values, samples, topo, params.all_loops)
    timings["contours"] = time.perf_counter() - t

    t = time.perf_counter()
    template = make_template(params.template, params.n_fibres)
    res = _match_and_morph(mesh, slices, template)
    timings["match_morph"] = time.perf_counter() - t

    t = time.perf_counter()
    net = build_network(res["fibre_nodes"], template.slice_edges(), template.depth(), mesh.vertices,
                        c_min=params.c_min, c_max=params.c_max, k_mesh=params.k_mesh,
                        mesh_connections=params.mesh_connections, c_d=params.c_d, c_s=params.c_s)
    timings["network"] = time.perf_counter() - t

    out = MuscleFibres(name=mesh.name, params=params, mesh=mesh, origin=origin, insertion=insertion,
                       field=fld, slice_values=samples,
                       slice_normals=np.array([s.normal for s in slices]),
                       slice_loop_perimeters=[list(s.loop_perimeters) for s in slices],
                       slice_subdivided=np.array([s.subdivided for s in slices], np.int64),
                       network=net, key=key, timings=timings, **res)
    if cache_dir is not None:
        t = time.perf_counter()
        cache.store(cache_dir, out)
        timings["cache_write"] = time.perf_counter() - t
    return out


def _match_and_morph(mesh: Mesh, slices: list[Slice], template) -> dict:
    S = len(slices)
    ts = np.linspace(0.0, 1.0, S)
    offsets = np.zeros(S + 1, np.int64)
    ids, ws, pts, tpts, cw = [], [], [], [], []
    corners = np.zeros((S, len(template.boundary)), np.int64)
    nodes = np.zeros((S, template.n_fibres, 3))
    tpos = np.zeros((S, template.n_fibres, 2))
    outside = np.zeros((S, template.n_fibres), bool)
    for k, sl in enumerate(slices):
        loop = sl.contour
        m = match_contour(loop.points, template.boundary)
        X = template.slice(ts[k])
        lam = mean_value_coordinates(m.template_points, X)
        nodes[k] = morph_points(lam, loop.points)
        tpos[k] = X
        lam_c = mean_value_coordinates(m.template_points, template.centre_at(ts[k]))[0]
        # inside test in the contour's best-fit plane
        e1, e2 = plane_basis(sl.normal)
        c = loop.points.mean(axis=0)
        poly = np.stack([(loop.points - c) @ e1, (loop.points - c) @ e2], axis=1)
        fp = np.stack([(nodes[k] - c) @ e1, (nodes[k] - c) @ e2], axis=1)
        outside[k] = ~points_in_polygon(poly, fp)
        offsets[k + 1] = offsets[k] + len(loop)
        ids.append(loop.vertex_ids)
        ws.append(loop.vertex_weights)
        pts.append(loop.points)
        tpts.append(m.template_points)
        corners[k] = m.corners
        cw.append(lam_c)
    return dict(contour_offsets=offsets, contour_vertex_ids=np.concatenate(ids),
                contour_vertex_weights=np.concatenate(ws), contour_points=np.concatenate(pts),
                contour_template_points=np.concatenate(tpts), contour_corners=corners,
                centre_weights=np.concatenate(cw), template_positions=tpos, fibre_nodes=nodes,
                outside=outside)
