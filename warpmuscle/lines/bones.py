"""Nearest bone surface of points: which bone a via point, a control point or a frozen point goes in.

A point is given to the bone whose *surface* is closest at the frame the point is created (thesis
Section 7: "even better could be if the via point would attach to the bone closest to the via
point"). Each bone's surface is sampled once in its own body frame (its vertices plus points on
every triangle, no two neighbouring samples further apart than ``spacing``) and put in a KD-tree; a
query moves the points into each bone's frame and takes the nearest sample. The distance error is
at most the distance from a triangle point to its nearest sample: under ``spacing / sqrt(3)`` for
the barycentric grid used (1.5 mm -> 0.87 mm bound; measured against trimesh's exact closest point
in ``tests/lines/test_bones.py``); the bone chosen can differ from the exact choice only where two
surfaces are within that of being equally near, where either is as good.

:meth:`BoneSurfaces.nearest` first asks coarse trees (``coarse_spacing``, 8 mm): a bone whose coarse
distance minus the coarse error bound exceeds the smallest coarse distance cannot be nearest, and
only points left with two or more candidate bones go to the fine trees, with the search cut at that
smallest coarse distance plus the fine error bound.

Up to ``_FEW`` points (a new via point of an adaptive line) take a leaner path through the same two
stages, since each tree query costs about 0.05 ms of call overhead: every bone's coarse distance in
one query of a combined coarse tree, the fine trees of the candidate bones only; and their answers
are remembered by the exact bytes of points and poses (the same via point is often asked for at
several thresholds): the same answers, fewer queries.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..errors import ParameterError

__all__ = ["BoneSurfaces", "surface_samples"]


def surface_samples(vertices, faces, spacing: float) -> np.ndarray:
    """Points on a triangle mesh (k, 3): its vertices and a barycentric grid on every triangle.

    A triangle whose longest edge is ``e`` gets ``n = ceil(e / spacing)`` divisions per edge, so
    neighbouring grid points are at most ``spacing`` apart [m].
    """
    V = np.asarray(vertices, float)
    Fc = np.asarray(faces, int)
    if V.ndim != 2 or V.shape[1] != 3 or Fc.ndim != 2 or Fc.shape[1] != 3:
        raise ParameterError("bone meshes must be vertices (n, 3) and triangle faces (m, 3)")
    if spacing <= 0:
        raise ParameterError(f"surface sample spacing must be positive, got {spacing}")
    a, b, c = V[Fc[:, 0]], V[Fc[:, 1]], V[Fc[:, 2]]
    e = np.max(np.stack([np.linalg.norm(b - a, axis=1), np.linalg.norm(c - b, axis=1),
                         np.linalg.norm(a - c, axis=1)]), axis=0)
    n = np.maximum(np.ceil(e / spacing).astype(int), 1)
    out = [V]
    for k in np.unique(n):
        if k < 2:
            continue
        i, j = np.meshgrid(np.arange(k + 1), np.arange(k + 1), indexing="ij")
        keep = (i + j <= k) & ~(((i == 0) & (j == 0)) | ((i == k) & (j == 0)) | ((i == 0) & (j == k)))
        u, v = i[keep] / k, j[keep] / k  # barycentric weights of b and c
        m = n == k
        A, B, C = a[m], b[m], c[m]
        pts = A[:, None] + u[None, :, None] * (B - A)[:, None] + v[None, :, None] * (C - A)[:, None]
        out.append(pts.reshape(-1, 3))
    return np.concatenate(out)


_TREES: dict = {}
_SHIFT = 1024.0  #: [m] between the bones of the combined coarse tree (a few points farther out take the two stages)
_FEW = 8  #: up to this many points, :meth:`BoneSurfaces.nearest` takes :meth:`BoneSurfaces._nearest_few`


def _tree(vertices, faces, spacing: float):
    """The KD-tree of :func:`surface_samples` of one bone, built once per process for each mesh and
    spacing (every muscle-sweep of a study asks for the same bones; a bp3d_leg femur takes 0.1 s)."""
    import hashlib

    from scipy.spatial import cKDTree

    V, Fc = np.ascontiguousarray(vertices, float), np.ascontiguousarray(faces, np.int64)
    h = hashlib.sha1(V.tobytes())
    h.update(Fc.tobytes())
    key = (h.hexdigest(), V.shape, Fc.shape, float(spacing))
    if key not in _TREES:
        if len(_TREES) >= 64:  # a long-lived process that sees many scenes: keep the latest
            _TREES.pop(next(iter(_TREES)))
        _TREES[key] = cKDTree(surface_samples(V, Fc, spacing))
    return _TREES[key]


@dataclass
class BoneSurfaces:
    """KD-trees of bone surfaces, each in its bone's body frame.

    Attributes
    ----------
    names : list of str
        The bones, in the order of the distance columns.
    spacing : float
        Sample spacing [m] (the distance error is under ``spacing / sqrt(3)``).
    """

    names: list
    trees: list
    spacing: float
    coarse: list
    coarse_spacing: float
    #: answers of :meth:`nearest` for a few points, by the exact bytes of (points, R, t): the adaptive
    #: lines ask for one or two new via points at a time, often the same at several thresholds
    _memo: dict = field(default_factory=dict, repr=False, compare=False)
    _all: object = field(default=None, repr=False, compare=False)

    @classmethod
    def from_meshes(cls, bones: dict, spacing: float = 1.5e-3, coarse_spacing: float = 8e-3) -> "BoneSurfaces":
        """From ``{bone: (vertices (n, 3) [m] in the bone's frame, faces (m, 3))}`` (each bone's trees
        built once per process, :func:`_tree`)."""
        names = list(bones)
        if not names:
            raise ParameterError("bone proximity needs at least one bone mesh")
        trees = [_tree(*bones[b], spacing) for b in names]
        coarse = [_tree(*bones[b], coarse_spacing) for b in names]
        return cls(names, trees, float(spacing), coarse, float(coarse_spacing))

    def _local(self, k, p, R, t):
        """Bone ``k``'s body-frame coordinates (N, 3) of world points p (..., 3): ``R^T (p - t)``."""
        Rk, tk = np.asarray(R[k]), np.asarray(t[k])
        if Rk.ndim == 2:
            return ((p - tk) @ Rk).reshape(-1, 3)
        # frames first, singleton axes in between: one (F, m, 3) @ (F, 3, 3) product
        F = Rk.shape[0]
        if Rk.shape[1:-2] == (1,) * (Rk.ndim - 3) and p.shape[0] == F:
            d = (p - tk).reshape(F, -1, 3)
            return np.matmul(d, Rk.reshape(F, 3, 3)).reshape(-1, 3)
        return np.matmul((p - tk)[..., None, :], Rk)[..., 0, :].reshape(-1, 3)

    def distances(self, points, R, t) -> np.ndarray:
        """Distance [m] of world points to every bone's surface.

        Parameters
        ----------
        points : (..., 3) float
            World points [m].
        R, t : (nb, ..., 3, 3), (nb, ..., 3)
            Each bone's world pose for every point (broadcast against ``points``' batch shape),
            ``x_world = R @ x_body + t``, bones in the order of ``names``.

        Returns
        -------
        (..., nb) float
        """
        p = np.asarray(points, float)
        out = np.empty(p.shape[:-1] + (len(self.names),))
        for k, tree in enumerate(self.trees):
            out[..., k] = tree.query(self._local(k, p, np.asarray(R), np.asarray(t)))[0].reshape(p.shape[:-1])
        return out

    def _coarse_all(self):
        """One KD-tree of every bone's coarse samples, bone k's shifted by ``_SHIFT * k`` along x."""
        if self._all is None:
            from scipy.spatial import cKDTree

            self._all = cKDTree(np.concatenate([tr.data + [_SHIFT * k, 0.0, 0.0] for k, tr in enumerate(self.coarse)]))
        return self._all

    def _refine(self, local, dc) -> np.ndarray:
        """The second stage, shared by both paths: from coarse distances ``dc`` (m, nb), the bone of
        each point, the fine trees asked only for points with two or more candidate bones (those
        whose coarse distance minus its error bound is within the smallest), searched no farther
        than the smallest coarse distance plus the fine error bound."""
        best = dc.min(axis=1)
        cand = dc - self.coarse_spacing / np.sqrt(3.0) <= best[:, None]
        out = dc.argmin(axis=1)
        amb = np.flatnonzero(cand.sum(axis=1) > 1)
        if len(amb):
            fine_err = self.spacing / np.sqrt(3.0) + 1e-9
            df = np.full((len(amb), dc.shape[1]), np.inf)
            for k in range(dc.shape[1]):
                m = cand[amb, k]
                if m.any():
                    df[np.flatnonzero(m), k] = self.trees[k].query(
                        local[k][amb[m]], distance_upper_bound=best[amb[m]].max() + fine_err)[0]
            out[amb] = df.argmin(axis=1)
        return out

    def _nearest_few(self, p, R, t) -> np.ndarray:
        """:meth:`nearest` of a few points: every bone's coarse distance in one query of the coarse
        samples of all bones (bone k's shifted ``_SHIFT * k`` along x, so each point's nearest sample
        is its own bone's), then :meth:`_refine`."""
        nb = len(self.names)
        local = [self._local(k, p, R, t) for k in range(nb)]
        m = len(local[0])
        q = np.concatenate(local)
        q[:, 0] += np.repeat(_SHIFT * np.arange(nb), m)
        dc = self._coarse_all().query(q)[0].reshape(nb, m).T  # (m, nb)
        return self._refine(local, dc).reshape(p.shape[:-1])

    def nearest(self, points, R, t) -> np.ndarray:
        """Index into ``names`` of the nearest bone surface of each point (...,) (arguments as
        :meth:`distances`); equal to ``distances(...).argmin(-1)``, in two stages (module docstring)."""
        p = np.asarray(points, float)
        nb = len(self.names)
        if nb == 1:
            return np.zeros(p.shape[:-1], int)
        if p.size <= 3 * _FEW and np.all(np.abs(p) < 0.25 * _SHIFT):
            # a few points (a new via point): each tree query costs ~0.05 ms of call overhead, so the
            # bookkeeping is kept lean (:meth:`_nearest_few`), and repeated questions are remembered
            Ra, ta = np.ascontiguousarray(R, float), np.ascontiguousarray(t, float)
            key = (p.shape, p.tobytes(), Ra.shape, Ra.tobytes(), ta.shape, ta.tobytes())
            got = self._memo.get(key)
            if got is None:
                if len(self._memo) >= 4096:
                    self._memo.clear()
                got = self._memo[key] = self._nearest_few(p, Ra, ta)
            return got.copy()
        local = [self._local(k, p, R, t) for k in range(nb)]
        err = self.coarse_spacing / np.sqrt(3.0)
        # coarse distances, searched only out to `reach` (fast); rows whose answer may lie further
        # are searched again without the cut
        reach = 0.03
        dc = np.stack([self.coarse[k].query(local[k], distance_upper_bound=reach)[0] for k in range(nb)], axis=1)
        best = dc.min(axis=1)
        far = np.flatnonzero(best > reach - err)
        if len(far):
            for k in range(nb):
                m = far[~np.isfinite(dc[far, k])]
                if len(m):
                    dc[m, k] = self.coarse[k].query(local[k][m])[0]
            best = dc.min(axis=1)
        out = self._refine(local, dc)
        return out.reshape(p.shape[:-1])
