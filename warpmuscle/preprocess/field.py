"""Harmonic scalar field on a muscle surface (thesis Section 3.2, eq. 1-3).

The field ``u`` is ``k_min`` on the origin area, ``k_max`` on the insertion area and discrete
harmonic elsewhere: ``u_i = sum_j w_ij u_j`` with ``w_ij = r_ij / sum_j r_ij`` and
``r_ij = (cot a_ij + cot b_ij) / 2``.

Robustness. Cotangent weights of obtuse triangles can be negative, and then the discrete maximum
principle (no interior extrema) can fail; slivers give huge cotangents. We use **clamped
cotangent weights**: each triangle's cotangent is clamped to ``[0, cot_max]`` (angles over 90 deg
contribute nothing; ``cot_max = 1e3`` bounds slivers) and an edge whose clamped weight is zero gets a
floor of ``1e-6`` times the mean weight, so the graph stays connected. All weights are then
positive, the system is a row-stochastic average at every free vertex, and the discrete maximum
principle holds exactly: no interior vertex can be a strict extremum. ``weights="cotan"`` keeps the
thesis's unclamped weights (for comparison), ``"uniform"`` the graph Laplacian.

We solve the symmetric system ``L_II u_I = -L_IB u_B`` (same solution as the thesis's row-normalised
``A u = b``) with a sparse LU factorisation (:func:`scipy.sparse.linalg.splu`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from scipy.sparse.linalg import splu

from ..errors import FieldError
from .mesh import Mesh, edge_topology

__all__ = ["HarmonicField", "harmonic_field", "cotangent_weights", "local_extrema"]

_COT_MAX = 1.0e3
_FLOOR = 1.0e-6


@dataclass
class HarmonicField:
    """The solved field and facts about it."""

    values: np.ndarray  #: (n,) float64, field value per vertex
    k_min: float
    k_max: float
    weights: str  #: weight scheme used ("clamped_cotan", "cotan" or "uniform")
    clamped_angles: int  #: triangle angles whose cotangent was clamped
    interior_extrema: np.ndarray  #: ids of free vertices that are strict local extrema (must be empty)


def cotangent_weights(vertices: np.ndarray, faces: np.ndarray, edges=None, face_edges=None,
                      scheme: str = "clamped_cotan"):
    """Edge weights ``r_ij`` (eq. 2) for the unique edges of a mesh.

    Returns ``(edges, r, clamped)``: the ``(e, 2)`` unique edges, their weights ``(e,)`` and the
    number of triangle angles whose cotangent was clamped.
    """
    if edges is None or face_edges is None:
        edges, face_edges, _ = edge_topology(faces)
    if scheme == "uniform":
        return edges, np.ones(len(edges)), 0
    v = vertices
    f = faces
    cots = np.empty((len(f), 3))
    for k in range(3):
        a = v[f[:, (k + 1) % 3]] - v[f[:, k]]
        b = v[f[:, (k + 2) % 3]] - v[f[:, k]]
        dot = np.einsum("ij,ij->i", a, b)
        cr = np.linalg.norm(np.cross(a, b), axis=1)
        with np.errstate(divide="ignore", invalid="ignore"):
            cots[:, k] = np.where(cr > 0, dot / np.where(cr > 0, cr, 1.0), np.sign(dot) * np.inf)
    clamped = 0
    if scheme == "clamped_cotan":
        clamped = int(((cots < 0) | (cots > _COT_MAX)).sum())
        cots = np.clip(cots, 0.0, _COT_MAX)
    elif scheme == "cotan":
        cots = np.nan_to_num(cots, nan=0.0, posinf=_COT_MAX, neginf=-_COT_MAX)
    else:
        raise FieldError(f"unknown weight scheme {scheme!r} (use clamped_cotan, cotan or uniform)")
    # the angle at corner k is opposite edge k (face_edges[:, k])
    r = 0.5 * np.bincount(face_edges.reshape(-1), weights=cots.reshape(-1), minlength=len(edges))
    if scheme == "clamped_cotan":
        floor = _FLOOR * max(float(r[r > 0].mean()) if (r > 0).any() else 1.0, 1e-300)
        r = np.maximum(r, floor)
    return edges, r, clamped


def local_extrema(values: np.ndarray, edges: np.ndarray, free: np.ndarray) -> np.ndarray:
    """Ids of free vertices whose value is strictly above, or strictly below, all neighbours'."""
    n = len(values)
    i, j = edges[:, 0], edges[:, 1]
    nb_max = np.full(n, -np.inf)
    nb_min = np.full(n, np.inf)
    np.maximum.at(nb_max, i, values[j])
    np.maximum.at(nb_max, j, values[i])
    np.minimum.at(nb_min, i, values[j])
    np.minimum.at(nb_min, j, values[i])
    # strict, beyond round-off: a vertex whose neighbours all hold one boundary value is not an extremum
    tol = 1e-9 * max(float(np.ptp(values)), 1e-300)
    ext = (values > nb_max + tol) | (values < nb_min - tol)
    return np.flatnonzero(ext & free)


def harmonic_field(mesh: Mesh, origin: np.ndarray, insertion: np.ndarray, k_min: float = 1.0,
                   k_max: float = 2.0, weights: str = "clamped_cotan", topology=None) -> HarmonicField:
    """Solve the harmonic field of eq. 1-3 with Dirichlet values on the attachment areas."""
    if not k_max > k_min:
        raise FieldError(f"muscle '{mesh.name}': k_max ({k_max}) must be greater than k_min ({k_min})")
    n = mesh.vertex_count
    edges, face_edges = topology if topology is not None else edge_topology(mesh.faces)[:2]
    edges, r, clamped = cotangent_weights(mesh.vertices, mesh.faces, edges, face_edges, weights)
    fixed = np.zeros(n, bool)
    fixed[origin] = True
    fixed[insertion] = True
    u = np.zeros(n)
    u[origin] = k_min
    u[insertion] = k_max
    free = ~fixed
    i, j = edges[:, 0], edges[:, 1]
    W = sp.coo_matrix((np.concatenate([r, r]), (np.concatenate([i, j]), np.concatenate([j, i]))),
                      shape=(n, n)).tocsr()
    deg = np.asarray(W.sum(axis=1)).ravel()
    L = (sp.diags(deg) - W).tocsr()
    fid = np.flatnonzero(free)
    if len(fid):
        L_ii = L[fid][:, fid].tocsc()
        rhs = -(L[fid][:, np.flatnonzero(fixed)] @ u[fixed])
        try:
            lu = splu(L_ii)
            # the exact solution lies in [k_min, k_max] (maximum principle); clip the round-off
            u[fid] = np.clip(lu.solve(rhs), k_min, k_max)
        except RuntimeError as exc:
            raise FieldError(f"muscle '{mesh.name}': the field's linear system is singular ({exc}); "
                             "is every part of the mesh connected to an attachment area?") from None
        if not np.isfinite(u).all():
            raise FieldError(f"muscle '{mesh.name}': the field has non-finite values")
    ext = local_extrema(u, edges, free)
    return HarmonicField(values=u, k_min=float(k_min), k_max=float(k_max), weights=weights,
                         clamped_angles=clamped, interior_extrema=ext)
