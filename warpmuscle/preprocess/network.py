"""The fibres' mass-spring network (thesis Section 3.5).

Nodes: one per fibre per slice, node ``k * n_fibres + f`` is fibre ``f`` on slice ``k``.
Springs (node-node):

- **fibre** springs join consecutive nodes of a fibre;
- **slice** springs join nodes of one slice by the template's connectivity, with stiffness
  interpolated linearly from ``c_min`` (outermost layer) to ``c_max`` (innermost) by depth: a spring
  between layers ``a`` and ``b`` has depth ``max(a, b)`` (thesis Fig. 15: the outer ring is ``c_min``,
  springs reaching the centre ``c_max``). Fibre springs take their fibre's depth the same way (the
  thesis gives no value for them).

Mesh springs tie each outermost node (the template's outer ring, :meth:`FibreTemplate.outer`; hull
layer 0 by default) to its ``mesh_connections`` nearest mesh vertices with stiffness ``k_mesh``. Rest lengths are the preprocessed (rest-pose) distances. Stiffness and damping
are the thesis's dimensionless coefficients; the simulator maps them to physical units.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from ..errors import ParameterError

__all__ = ["Network", "build_network", "SPRING_FIBRE", "SPRING_SLICE"]

SPRING_FIBRE = 0
SPRING_SLICE = 1


@dataclass
class Network:
    """Topology and rest state of one muscle's fibre network.

    Attributes
    ----------
    nodes : (n_slices * n_fibres, 3) float64
        Rest positions [m].
    springs : (s, 2) int64
        Node pairs.
    spring_rest : (s,) float64
        Rest lengths [m].
    spring_stiffness : (s,) float64
        Dimensionless stiffness coefficients (thesis c values).
    spring_kind : (s,) int8
        ``SPRING_FIBRE`` or ``SPRING_SLICE``.
    mesh_springs : (q, 2) int64
        (node, mesh vertex) pairs.
    mesh_spring_rest : (q,) float64
        Rest lengths [m].
    mesh_spring_stiffness : (q,) float64
        ``k_mesh`` for each.
    node_depth : (n_fibres,) int64
        Depth layer of each fibre (0 = outermost).
    """

    n_slices: int
    n_fibres: int
    nodes: np.ndarray
    springs: np.ndarray
    spring_rest: np.ndarray
    spring_stiffness: np.ndarray
    spring_kind: np.ndarray
    mesh_springs: np.ndarray
    mesh_spring_rest: np.ndarray
    mesh_spring_stiffness: np.ndarray
    node_depth: np.ndarray
    c_d: float
    c_s: float

    @property
    def node_count(self) -> int:
        return len(self.nodes)


def build_network(fibre_nodes: np.ndarray, slice_edges: np.ndarray, depth: np.ndarray,
                  mesh_vertices: np.ndarray, *, c_min: float, c_max: float, k_mesh: float,
                  mesh_connections: int, c_d: float, c_s: float, outer=None) -> Network:
    """Build the network from morphed fibre nodes ``(n_slices, n_fibres, 3)``; ``outer`` (n_fibres,)
    bool: the fibres tied to the mesh (default: depth 0)."""
    if mesh_connections < 1:
        raise ParameterError(f"mesh_connections must be at least 1 (got {mesh_connections}): "
                             "otherwise the mesh cannot move the fibres")
    for name, val in (("c_min", c_min), ("c_max", c_max), ("k_mesh", k_mesh)):
        if not np.isfinite(val) or val <= 0:
            raise ParameterError(f"{name} must be a positive stiffness, got {val}")
    for name, val in (("c_d", c_d), ("c_s", c_s)):
        if not np.isfinite(val) or val < 0:
            raise ParameterError(f"{name} must be a non-negative damping coefficient, got {val}")
    S, F, _ = fibre_nodes.shape
    nodes = fibre_nodes.reshape(-1, 3).copy()
    depth = np.asarray(depth, np.int64)
    dmax = max(int(depth.max()), 1)

    def stiff(d):
        return c_min + (c_max - c_min) * (np.asarray(d, float) / dmax)

    fid = np.arange(F)
    along = np.concatenate([np.stack([k * F + fid, (k + 1) * F + fid], axis=1) for k in range(S - 1)]) \
        if S > 1 else np.zeros((0, 2), np.int64)
    along_k = np.tile(stiff(depth), S - 1)
    se = np.asarray(slice_edges, np.int64)
    across = np.concatenate([se + k * F for k in range(S)]) if len(se) else np.zeros((0, 2), np.int64)
    across_k = np.tile(stiff(np.maximum(depth[se[:, 0]], depth[se[:, 1]])), S) if len(se) else np.zeros(0)
    springs = np.concatenate([along, across]).astype(np.int64)
    stiffness = np.concatenate([along_k, across_k])
    kind = np.concatenate([np.full(len(along), SPRING_FIBRE), np.full(len(across), SPRING_SLICE)]).astype(np.int8)
    rest = np.linalg.norm(nodes[springs[:, 1]] - nodes[springs[:, 0]], axis=1)

    tied = depth == 0 if outer is None else np.asarray(outer, bool)
    if tied.shape != depth.shape or not tied.any():
        raise ParameterError(f"outer must mark at least one of the {len(depth)} fibres, got {tied.sum()} of {tied.size}")
    outer = np.flatnonzero(np.tile(tied, S))
    kq = min(int(mesh_connections), len(mesh_vertices))
    tree = cKDTree(mesh_vertices)
    dist, vid = tree.query(nodes[outer], k=kq)
    dist = np.asarray(dist).reshape(len(outer), kq)
    vid = np.asarray(vid).reshape(len(outer), kq)
    ms = np.stack([np.repeat(outer, kq), vid.reshape(-1)], axis=1).astype(np.int64)
    return Network(n_slices=S, n_fibres=F, nodes=nodes, springs=springs, spring_rest=rest,
                   spring_stiffness=stiffness, spring_kind=kind, mesh_springs=ms,
                   mesh_spring_rest=dist.reshape(-1), mesh_spring_stiffness=np.full(len(ms), float(k_mesh)),
                   node_depth=depth, c_d=float(c_d), c_s=float(c_s))
