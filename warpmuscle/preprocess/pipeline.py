"""The whole preprocessing of one muscle: field -> contours -> matching -> morphing -> network."""

from __future__ import annotations

import os
import time

import numpy as np

from ..errors import AttachmentError, ParameterError
from . import cache
from .attachments import attachment_areas
from .contours import Slice, extract_contours, slice_values
from .field import harmonic_field
from .matching import match_contour
from .mesh import Mesh, edge_topology
from .morph import mean_value_coordinates, morph_points, plane_basis, points_in_polygon
from .network import build_network
from .templates import make_template
from .types import MuscleFibres, PreprocessParams

__all__ = ["PreprocessParams", "MuscleFibres", "preprocess", "preprocess_ids", "slices_through"]


def preprocess(mesh: Mesh, origin: dict, insertion: dict, params: PreprocessParams | None = None,
               *, cache_dir=None, slice_through=()) -> MuscleFibres:
    """Preprocess a muscle whose attachment areas are given as selections (see
    :mod:`warpmuscle.preprocess.attachments`); with ``cache_dir``, reuse a matching cache file.
    ``slice_through``: see :func:`preprocess_ids`."""
    _check_inputs("preprocess", mesh, params, cache_dir)
    (params or PreprocessParams()).check_memory(mesh.name)
    t0 = time.perf_counter()
    o, i = attachment_areas(mesh, origin, insertion)
    t_att = time.perf_counter() - t0
    res = preprocess_ids(mesh, o, i, params, cache_dir=cache_dir, slice_through=slice_through)
    res.timings = {"attachments": t_att, **res.timings}
    return res


def preprocess_ids(mesh: Mesh, origin: np.ndarray, insertion: np.ndarray,
                   params: PreprocessParams | None = None, *, cache_dir=None, slice_through=()) -> MuscleFibres:
    """Preprocess a muscle whose origin and insertion vertex ids are known.

    ``slice_through``: groups of vertex ids (the rings a generated muscle is held by at a sesamoid
    bone, :mod:`warpmuscle.setup`) through whose mean field value a slice must pass: the inner slice
    nearest each group's value moves there (:func:`slices_through`), so that what is held there is
    the same material section whatever the slice count (with evenly spaced slices the held section
    sat up to half a slice spacing off the via point, and the rectus femoris's knee moment arm moved
    0.35 cm RMS from 20 to 40 slices; benchmarks/README.md, twentieth session)."""
    _check_inputs("preprocess_ids", mesh, params, cache_dir)
    params = params or PreprocessParams()
    params.check_memory(mesh.name)
    origin = _vertex_ids(mesh, origin, "origin")
    insertion = _vertex_ids(mesh, insertion, "insertion")
    _check_attachments_apart(mesh, origin, insertion)
    through = [_vertex_ids(mesh, g, "slice_through") for g in slice_through]
    if any(len(g) == 0 for g in through):
        raise AttachmentError(f"{mesh.name}: a slice_through group holds no vertex id")
    key = cache.cache_key(mesh, origin, insertion, params, through)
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
    if through:
        samples = slices_through(samples, [float(fld.values[g].mean()) for g in through])
    slices = extract_contours(mesh, fld.values, samples, topo, params.all_loops, params.contour_start)
    timings["contours"] = time.perf_counter() - t

    t = time.perf_counter()
    template = make_template(params.template, params.n_fibres)
    res = _match_and_morph(mesh, slices, template)
    timings["match_morph"] = time.perf_counter() - t

    t = time.perf_counter()
    net = build_network(res["fibre_nodes"], template.slice_edges(), template.depth(), mesh.vertices,
                        c_min=params.c_min, c_max=params.c_max, k_mesh=params.k_mesh,
                        mesh_connections=params.mesh_connections, c_d=params.c_d, c_s=params.c_s,
                        outer=template.outer())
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


def slices_through(samples: np.ndarray, values) -> np.ndarray:
    """``samples`` (increasing slice values) with the inner slice nearest each of ``values`` moved to
    it (the mean of the values that share one slice). A value no nearer to an inner slice than half
    the spacing on either side (beyond the second or the second-last slice) leaves the slices as they
    are: the end slices are the attachment outlines."""
    out = np.array(samples, float)
    picks: dict = {}
    for u in values:
        k = int(np.argmin(np.abs(out - u)))
        if 1 <= k <= len(out) - 2 and out[k - 1] < u < out[k + 1]:
            picks.setdefault(k, []).append(float(u))
    for k, us in picks.items():
        out[k] = float(np.mean(us))
    return out


#: origin and insertion areas closer than this fraction of the muscle's size are refused
MIN_ATTACHMENT_SEPARATION = 0.1


def _check_inputs(fn: str, mesh, params, cache_dir=None) -> None:
    if not isinstance(mesh, Mesh):
        hint = (" (a path: load it first with warpmuscle.load_mesh(path, units=...))"
                if isinstance(mesh, (str, os.PathLike)) else "")
        raise ParameterError(f"{fn}: mesh must be a warpmuscle Mesh, got {type(mesh).__name__}{hint}")
    if params is not None and not isinstance(params, PreprocessParams):
        hint = " (a dict: PreprocessParams.from_dict(d))" if isinstance(params, dict) else ""
        raise ParameterError(f"{fn}: params must be a PreprocessParams, got {type(params).__name__}{hint}")
    if cache_dir is not None:
        from ..paths import check_cache_dir, check_path_arg

        check_path_arg(cache_dir, fn, "cache_dir")
        check_cache_dir(cache_dir)


def _vertex_ids(mesh: Mesh, ids, what: str) -> np.ndarray:
    """Unique vertex ids of ``mesh``, refused with the mesh's name when not whole numbers in range
    (a negative id would index from the end)."""
    a = np.asarray(ids)
    if a.dtype == object or not (np.issubdtype(a.dtype, np.integer) or (np.issubdtype(a.dtype, np.floating)
                                                                      and np.all(np.mod(a, 1) == 0))):
        raise AttachmentError(f"{mesh.name}: {what} vertex ids must be whole numbers, got {ids!r:.80}")
    a = np.unique(a.astype(np.int64).ravel())
    n = len(mesh.vertices)
    if len(a) and (a[0] < 0 or a[-1] >= n):
        bad = int(a[0] if a[0] < 0 else a[-1])
        raise AttachmentError(f"{mesh.name}: {what} vertex id {bad} is outside the mesh's 0..{n - 1}")
    return a


def _check_attachments_apart(mesh: Mesh, origin, insertion) -> None:
    """The fibres run from origin to insertion: two areas next to each other would give fibres a few
    millimetres long on a long muscle. Refuse areas whose centroids are closer than
    ``MIN_ATTACHMENT_SEPARATION`` of the mesh's largest extent (a fanned area may come close to the
    other end at one edge: the LHDL iliacus's areas have vertices 3.6 mm apart)."""
    if len(origin) == 0 or len(insertion) == 0:
        return  # attachment_areas / the field report empty areas
    v = mesh.vertices
    size = float(np.ptp(v, axis=0).max())
    gap = float(np.linalg.norm(v[origin].mean(axis=0) - v[insertion].mean(axis=0)))
    if gap < MIN_ATTACHMENT_SEPARATION * size:
        raise AttachmentError(f"{mesh.name}: the centres of the origin and insertion areas are only {gap * 1e3:.1f} mm apart on a "
                              f"muscle {size * 1e3:.0f} mm across (less than {MIN_ATTACHMENT_SEPARATION:.0%} of it): "
                              "the fibres would run between two neighbouring patches; put the areas at the "
                              "muscle's two ends")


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
