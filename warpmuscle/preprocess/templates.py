"""Fibre templates (thesis Section 3.1; Blemker & Delp 2005).

A template is a set of fibres given as polylines in the unit cube ``[0, 1]^3``: the ``z`` axis runs
from the origin plane (``z = 0``) to the insertion plane (``z = 1``) and every fibre crosses each
plane ``z = t`` once, so slicing the cube at ``t`` gives one 2D point per fibre inside the unit
square, whose four corners are the slice polygon ``Q_0..Q_3`` that contours are matched to.

Any fibre architecture that satisfies this (parallel, fanned, curved, ...) is a
:class:`FibreTemplate` built from its polylines; nothing else in the pipeline depends on which one
it is. In-slice connectivity (a Delaunay triangulation of the fibres' layout coordinates) and
depth layers (convex-hull peeling: 0 is the outermost layer) come from the template too.

Limit: pennate fibres, which start and end on internal aponeuroses rather than the two end planes,
do not cross every slice and are not expressible here.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import ConvexHull, Delaunay, QhullError

from ..errors import ParameterError, suggest

__all__ = ["FibreTemplate", "even_points", "parallel_template", "fanned_template", "make_template",
           "TEMPLATES", "hull_layers"]

#: Corners of every template slice, counter-clockwise: Q_0..Q_3.
SQUARE = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]])


def even_points(n: int) -> np.ndarray:
    """``n`` points spread evenly over the unit square: rows of (nearly) equal counts.

    For a perfect square ``n = k*k`` this is the regular ``k x k`` grid at cell centres.
    """
    if n < 1:
        raise ParameterError(f"n_fibres must be at least 1, got {n}")
    rows = max(1, int(round(np.sqrt(n))))
    counts = np.full(rows, n // rows)
    counts[: n % rows] += 1
    pts = []
    for r, c in enumerate(counts):
        x = (np.arange(c) + 0.5) / c
        pts.append(np.stack([x, np.full(c, (r + 0.5) / rows)], axis=1))
    return np.concatenate(pts)


def hull_layers(points: np.ndarray, tol: float = 1e-9) -> np.ndarray:
    """Depth of each 2D point by convex-hull peeling (points on a hull edge count as on the hull)."""
    p = np.asarray(points, float)
    depth = np.full(len(p), -1)
    remaining = np.arange(len(p))
    layer = 0
    while len(remaining):
        q = p[remaining]
        if len(remaining) <= 3:
            on = np.ones(len(remaining), bool)
        else:
            try:
                hull = ConvexHull(q)
                dist = q @ hull.equations[:, :2].T + hull.equations[:, 2]
                on = dist.max(axis=1) > -tol
            except QhullError:  # all remaining points collinear
                on = np.ones(len(remaining), bool)
        depth[remaining[on]] = layer
        remaining = remaining[~on]
        layer += 1
    return depth


@dataclass
class FibreTemplate:
    """Fibres as polylines in the unit cube; see the module docstring.

    Attributes
    ----------
    name : str
    fibres : list of (k_i, 3) arrays
        Fibre polylines, ``z`` strictly increasing from 0 to 1.
    layout : (n, 2) float
        Coordinates that define in-slice connectivity and depth (the fibres' origin positions).
    centre : (k, 3) float
        The template's centre fibre (the *template_centre* action line).
    """

    name: str
    fibres: list
    layout: np.ndarray
    centre: np.ndarray

    def __post_init__(self):
        for k, f in enumerate(list(self.fibres) + [self.centre]):
            f = np.asarray(f, float)
            if f.ndim != 2 or f.shape[1] != 3 or len(f) < 2:
                raise ParameterError(f"template '{self.name}': fibre {k} must be a (k>=2, 3) polyline")
            if abs(f[0, 2]) > 1e-12 or abs(f[-1, 2] - 1) > 1e-12 or (np.diff(f[:, 2]) <= 0).any():
                raise ParameterError(f"template '{self.name}': fibre {k} must run with increasing z from 0 to 1")
            if (f[:, :2] < -1e-12).any() or (f[:, :2] > 1 + 1e-12).any():
                raise ParameterError(f"template '{self.name}': fibre {k} leaves the unit square")

    @property
    def n_fibres(self) -> int:
        return len(self.fibres)

    @property
    def boundary(self) -> np.ndarray:
        """(4, 2) corners Q_0..Q_3 of the slice polygon."""
        return SQUARE

    def slice(self, t: float) -> np.ndarray:
        """(n_fibres, 2) fibre positions in the slice plane ``z = t``."""
        return np.array([[np.interp(t, f[:, 2], f[:, 0]), np.interp(t, f[:, 2], f[:, 1])]
                         for f in self.fibres])

    def centre_at(self, t: float) -> np.ndarray:
        c = self.centre
        return np.array([np.interp(t, c[:, 2], c[:, 0]), np.interp(t, c[:, 2], c[:, 1])])

    def slice_edges(self) -> np.ndarray:
        """(e, 2) in-slice connectivity: the edges of a Delaunay triangulation of ``layout``."""
        n = self.n_fibres
        if n < 2:
            return np.zeros((0, 2), np.int64)
        if n == 2:
            return np.array([[0, 1]])
        try:
            tri = Delaunay(self.layout)
            s = tri.simplices
            e = np.concatenate([s[:, [0, 1]], s[:, [1, 2]], s[:, [2, 0]]])
        except QhullError:  # collinear layout: a chain
            order = np.lexsort(self.layout.T[::-1])
            e = np.stack([order[:-1], order[1:]], axis=1)
        e.sort(axis=1)
        return np.unique(e, axis=0).astype(np.int64)

    def depth(self) -> np.ndarray:
        """(n_fibres,) depth layer of each fibre, 0 = outermost."""
        return hull_layers(self.layout)

    def outer(self) -> np.ndarray:
        """(n_fibres,) bool: the outer ring, the fibres the mesh springs tie to the surface: those
        within half the mean spacing (0.5 / sqrt(n)) of the fibre nearest the slice boundary.

        Where the layout is a full grid (9, 16, 25, 100, 400 fibres) this is hull layer 0. Where a few
        extra points break the collinear hull edges (50, 200 fibres) hull peeling kept only 15 of 50
        and 35 of 200 in layer 0, so the share of fibres tied to the surface jumped with the count
        (64% at 25, 30% at 50, 36% at 100, 18% at 200; the ring: 64, 50, 36, 26%) and so did the
        knee-wrapping muscles' moment arms (benchmarks/README.md "Convergence")."""
        L = np.asarray(self.layout, float)
        if len(L) <= 3:
            return np.ones(len(L), bool)
        lo, hi = SQUARE.min(axis=0), SQUARE.max(axis=0)
        d = np.minimum(np.minimum(L[:, 0] - lo[0], hi[0] - L[:, 0]), np.minimum(L[:, 1] - lo[1], hi[1] - L[:, 1]))
        return d <= d.min() + 0.5 / np.sqrt(len(L))


def _straight(xy0, xy1):
    return [np.array([[a[0], a[1], 0.0], [b[0], b[1], 1.0]]) for a, b in zip(xy0, xy1)]


_CENTRE = np.array([[0.5, 0.5, 0.0], [0.5, 0.5, 1.0]])


def parallel_template(n_fibres: int = 100) -> FibreTemplate:
    """Parallel muscle: straight fibres from origin to insertion plane, evenly spread (thesis 3.1)."""
    p = even_points(n_fibres)
    return FibreTemplate("parallel", _straight(p, p), p, _CENTRE.copy())


def fanned_template(n_fibres: int = 100, insertion_width: float = 0.3, n_points: int = 9) -> FibreTemplate:
    """Fanned muscle (Blemker & Delp 2005, Fig. 6D): fibres spread over the whole origin plane that
    converge, along smooth curves, onto a band ``insertion_width`` wide (in x) at the insertion."""
    if not 0 < insertion_width <= 1:
        raise ParameterError(f"fanned template: insertion_width must lie in (0, 1], got {insertion_width}")
    p = even_points(n_fibres)
    z = np.linspace(0, 1, n_points)
    # smoothstep convergence: fibres leave the origin plane perpendicular and bend towards the band
    blend = z * z * (3 - 2 * z)
    fibres = []
    for x0, y0 in p:
        x1 = 0.5 + (x0 - 0.5) * insertion_width
        x = x0 + (x1 - x0) * blend
        fibres.append(np.stack([x, np.full_like(z, y0), z], axis=1))
    return FibreTemplate("fanned", fibres, p, _CENTRE.copy())


TEMPLATES = {"parallel": parallel_template, "fanned": fanned_template}


def make_template(name: str, n_fibres: int, **options) -> FibreTemplate:
    """A template by name (``parallel`` or ``fanned``) with ``n_fibres`` fibres."""
    if name not in TEMPLATES:
        raise ParameterError(f"unknown fibre template {name!r}{suggest(name, TEMPLATES)}; "
                             f"known: {', '.join(TEMPLATES)}")
    return TEMPLATES[name](n_fibres, **options)
