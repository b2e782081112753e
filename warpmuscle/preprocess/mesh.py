"""Mesh intake: read a surface mesh, clean it the way real data needs, and say what was done.

Real segmented meshes repeat vertices along normal seams, carry sliver shells and duplicate faces,
and sometimes non-manifold edges or holes. :func:`load_mesh` merges vertices by position (normals
and texture coordinates ignored), drops duplicate and degenerate faces, keeps the largest connected
component when asked (and otherwise refuses a mesh with several), and reports open boundaries and
non-manifold edges. Everything it did is recorded in :class:`IntakeReport`.
"""

from __future__ import annotations

import hashlib
import io
import os
from dataclasses import asdict, dataclass, field

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components

from ..errors import MeshError
from ..paths import check_path_arg, not_a_file

__all__ = ["Mesh", "IntakeReport", "load_mesh", "clean_mesh", "UNITS", "edge_topology"]

#: Largest coordinate accepted [m]: a body is a few metres across; beyond this the units are wrong or
#: the float precision of positions (and of the vertex merge) is gone.
MAX_COORDINATE_M = 100.0

#: Scale factors to metres of the unit names accepted by :func:`load_mesh`.
UNITS = {"m": 1.0, "mm": 1.0e-3}

_FORMATS = (".obj", ".stl", ".ply", ".off")
_TEXT_FORMATS = (".obj", ".off")  #: read as text (UTF-8, else Latin-1)


@dataclass
class IntakeReport:
    """What :func:`clean_mesh` found and changed, for printing and for the HDF5 file."""

    source: str
    units: str
    input_vertices: int = 0
    input_faces: int = 0
    merged_vertices: int = 0
    duplicate_faces_dropped: int = 0
    degenerate_faces_dropped: int = 0
    components: list[int] = field(default_factory=list)
    component_faces_dropped: int = 0
    unreferenced_vertices_dropped: int = 0
    boundary_edges: int = 0
    non_manifold_edges: int = 0
    watertight: bool = False
    euler_number: int = 0
    vertices: int = 0
    faces: int = 0

    @property
    def genus(self) -> float:
        """Genus of a closed orientable surface, (2 - Euler number) / 2."""
        return (2 - self.euler_number) / 2

    def as_dict(self) -> dict:
        d = asdict(self)
        d["genus"] = self.genus
        return d

    def summary(self) -> str:
        parts = [
            f"{self.vertices} vertices, {self.faces} faces",
            f"{self.merged_vertices} vertices merged by position",
        ]
        if self.duplicate_faces_dropped:
            parts.append(f"{self.duplicate_faces_dropped} duplicate faces dropped")
        if self.degenerate_faces_dropped:
            parts.append(f"{self.degenerate_faces_dropped} degenerate faces dropped")
        if len(self.components) > 1:
            parts.append(
                f"{len(self.components) - 1} smaller components ({self.component_faces_dropped} faces) dropped"
            )
        parts.append("watertight" if self.watertight else
                     f"NOT watertight ({self.boundary_edges} boundary, {self.non_manifold_edges} non-manifold edges)")
        parts.append(f"genus {self.genus:g}")
        return "; ".join(parts)


@dataclass
class Mesh:
    """A cleaned triangle mesh in metres.

    Attributes
    ----------
    vertices : (n, 3) float64
        Vertex positions [m].
    faces : (f, 3) int64
        Triangles, consistently indexed into ``vertices``.
    name : str
        Name used in messages (file stem unless given).
    report : IntakeReport
        What intake did.
    """

    vertices: np.ndarray
    faces: np.ndarray
    name: str
    report: IntakeReport

    @property
    def vertex_count(self) -> int:
        return len(self.vertices)

    def digest(self) -> str:
        """SHA-256 of the cleaned geometry (positions and faces); the cache key of preprocessing."""
        h = hashlib.sha256()
        h.update(np.ascontiguousarray(self.vertices, dtype=np.float64).tobytes())
        h.update(np.ascontiguousarray(self.faces, dtype=np.int64).tobytes())
        return h.hexdigest()

    def to_trimesh(self):
        import trimesh

        return trimesh.Trimesh(self.vertices, self.faces, process=False)

    def volume(self) -> float:
        """Enclosed volume [m^3] by the divergence theorem (meaningful for closed meshes)."""
        v = self.vertices[self.faces]
        return float(np.einsum("ij,ij->i", v[:, 0], np.cross(v[:, 1], v[:, 2])).sum() / 6.0)


def unique_rows(a: np.ndarray, return_index: bool = False, return_inverse: bool = False,
                return_counts: bool = False):
    """``np.unique(a, axis=0, ...)`` for a 2-D integer array, the same arrays (rows in signed
    lexicographic order; ``index`` the first occurrence of each), by one stable ``np.lexsort`` of
    the columns instead of sorting the rows as opaque records (3x faster on a bone's 250k edges)."""
    a = np.asarray(a)
    if a.ndim != 2 or a.dtype.kind not in "iu" or len(a) == 0:
        return np.unique(a, axis=0, return_index=return_index, return_inverse=return_inverse,
                         return_counts=return_counts)
    order = np.lexsort(a.T[::-1])  # stable: equal rows keep their order, so each group starts at its first
    s = a[order]
    start = np.ones(len(s), bool)
    start[1:] = (s[1:] != s[:-1]).any(axis=1)
    out = [s[start]]
    if return_index:
        out.append(order[start])
    if return_inverse:
        inv = np.empty(len(a), np.intp)
        inv[order] = np.cumsum(start) - 1
        out.append(inv)
    if return_counts:
        out.append(np.diff(np.append(np.flatnonzero(start), len(s))))
    return out[0] if len(out) == 1 else tuple(out)


def edge_topology(faces: np.ndarray):
    """Unique undirected edges of a triangle mesh and how faces use them.

    Returns
    -------
    edges : (e, 2) int64
        Unique edges, ``edges[:, 0] < edges[:, 1]``.
    face_edges : (f, 3) int64
        ``face_edges[t, k]`` is the edge opposite corner ``k`` of face ``t``
        (the edge between corners ``k+1`` and ``k+2``).
    edge_use : (e,) int64
        Number of faces that use each edge (2 on a closed manifold).
    """
    faces = np.asarray(faces, dtype=np.int64)
    # edge k of a face joins corners k+1 and k+2, i.e. it is opposite corner k
    half = np.stack([faces[:, [1, 2]], faces[:, [2, 0]], faces[:, [0, 1]]], axis=1).reshape(-1, 2)
    half.sort(axis=1)
    edges, inverse, counts = unique_rows(half, return_inverse=True, return_counts=True)
    return edges, inverse.reshape(-1, 3), counts


def _read(path: str):
    import trimesh

    ext = os.path.splitext(path)[1].lower()
    if os.path.isdir(path):
        raise MeshError(f"{path}: {not_a_file(path, 'mesh file')}")
    if ext not in _FORMATS:
        raise MeshError(f"{path}: unsupported mesh format '{ext}' (use one of {', '.join(_FORMATS)})")
    if not os.path.isfile(path):
        raise MeshError(f"{path}: {not_a_file(path, 'mesh file')}")
    if ext == ".stl":
        return _read_stl(path)
    kind = ext[1:].upper()
    try:
        with open(path, "rb") as fh:
            data = fh.read()
        if ext in _TEXT_FORMATS:
            # text formats: UTF-8, else Latin-1 (every byte is a character: an exporter's accented
            # comment must not stop the read); a NUL byte means it is not text at all
            if b"\0" in data:
                raise MeshError(f"{path}: not a text {kind} file (it holds NUL bytes; a binary file renamed?)")
            try:
                data.decode("utf-8")
            except UnicodeDecodeError:
                data = data.decode("latin-1").encode("utf-8")
        loaded = trimesh.load(io.BytesIO(data), file_type=ext[1:], process=False, force="mesh")
    except MeshError:
        raise
    except IndexError as exc:
        raise MeshError(f"{path}: not a valid {kind} file: a face refers to a vertex the file does not have "
                        f"({exc})") from None
    except Exception as exc:  # trimesh raises many types for malformed files
        raise MeshError(f"{path}: not a valid {kind} file ({type(exc).__name__}: {exc})") from None
    vertices = np.asarray(getattr(loaded, "vertices", np.empty((0, 3))), dtype=np.float64)
    faces = np.asarray(getattr(loaded, "faces", np.empty((0, 3))), dtype=np.int64)
    if len(faces) == 0 or len(vertices) == 0:
        raise MeshError(f"{path}: the file holds no triangles")
    if faces.min() < 0 or faces.max() >= len(vertices):
        raise MeshError(f"{path}: not a valid {kind} file: a face refers to vertex {int(faces.max()) + 1} "
                        f"(1-based) but the file has {len(vertices)} vertices")
    return vertices, faces


def _read_stl(path: str):
    """Binary or ASCII STL, read here (no text-encoding detection), with what is wrong said plainly."""
    import re

    with open(path, "rb") as fh:
        data = fh.read()
    size = len(data)
    if size >= 84:
        n = int.from_bytes(data[80:84], "little")
        if size == 84 + 50 * n and n > 0:
            rec = np.frombuffer(data, dtype=np.dtype([("normal", "<f4", 3), ("v", "<f4", (3, 3)), ("attr", "<u2")]),
                                count=n, offset=84)
            vertices = rec["v"].reshape(-1, 3).astype(np.float64)
            return vertices, np.arange(3 * n, dtype=np.int64).reshape(n, 3)
    head = data[:1024].lstrip()
    if head[:5].lower() == b"solid":
        try:
            text = data.decode("ascii")
        except UnicodeDecodeError:
            text = None
        if text is not None:
            nums = re.findall(r"^\s*vertex\s+(\S+)\s+(\S+)\s+(\S+)", text, flags=re.MULTILINE | re.IGNORECASE)
            if nums and len(nums) % 3 == 0:
                try:
                    vertices = np.array(nums, dtype=np.float64)
                except ValueError as exc:
                    raise MeshError(f"{path}: ASCII STL with a coordinate that is not a number ({exc})") from None
                n = len(vertices) // 3
                return vertices, np.arange(3 * n, dtype=np.int64).reshape(n, 3)
            raise MeshError(f"{path}: ASCII STL with {len(nums)} vertex lines (not a multiple of 3, or none): "
                            "truncated or not an STL file")
    if size < 84:
        raise MeshError(f"{path}: not an STL file ({size} bytes; a binary STL has an 84-byte header)")
    n = int.from_bytes(data[80:84], "little")
    raise MeshError(f"{path}: not a valid STL file: its header announces {n} triangles, which need "
                    f"{84 + 50 * n} bytes, but the file has {size} (truncated or corrupt), and it is not ASCII STL")


def load_mesh(path, *, units: str, keep_largest: bool = False, require_closed: bool = True,
              name: str | None = None, merge_tolerance: float | None = None) -> Mesh:
    """Read a surface mesh from OBJ/STL/PLY/OFF and clean it (see :func:`clean_mesh`).

    Parameters
    ----------
    path : str or path-like
        The mesh file.
    units : {"mm", "m"}
        Units of the file's coordinates; required, never guessed. Positions are converted to metres.
    keep_largest : bool
        Keep only the connected component with the most faces; otherwise several components are an
        error.
    require_closed : bool
        Refuse open boundaries and non-manifold edges (muscles need a closed surface; bones need not).
    """
    check_path_arg(path, "load_mesh", "path", MeshError)
    path = os.fspath(path)
    vertices, faces = _read(path)
    label = name or os.path.splitext(os.path.basename(path))[0]
    return clean_mesh(vertices, faces, units=units, keep_largest=keep_largest,
                      require_closed=require_closed, name=label, source=path,
                      merge_tolerance=merge_tolerance)


def clean_mesh(vertices, faces, *, units: str, keep_largest: bool = False, require_closed: bool = True,
               name: str = "mesh", source: str | None = None, merge_tolerance: float | None = None,
               allow_components: bool = False) -> Mesh:
    """Clean an in-memory triangle mesh exactly as :func:`load_mesh` does a file.

    Steps: unit conversion; NaN/inf check; merge of vertices with equal positions (to
    ``merge_tolerance`` metres, default 1e-9 m); removal of duplicate and degenerate (repeated index
    or zero-area) faces; connected components (by shared vertices); unreferenced vertices dropped;
    boundary and non-manifold edges counted. ``allow_components`` keeps every component (a bone
    made of several pieces, such as tibia and fibula in one body).
    """
    src = source or name
    if units not in UNITS:
        raise MeshError(f"{src}: units must be one of {sorted(UNITS)}, got {units!r}")
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces)
    if v.ndim != 2 or v.shape[1] != 3:
        raise MeshError(f"{src}: vertices must have shape (n, 3), got {v.shape}")
    if f.ndim != 2 or f.shape[1] != 3:
        raise MeshError(f"{src}: faces must be triangles of shape (f, 3), got {f.shape}")
    f = f.astype(np.int64)
    if len(f) and (f.min() < 0 or f.max() >= len(v)):
        raise MeshError(f"{src}: faces index vertices outside 0..{len(v) - 1}")
    bad = ~np.isfinite(v).all(axis=1)
    if bad.any():
        idx = np.flatnonzero(bad)
        raise MeshError(f"{src}: {bad.sum()} vertices have NaN or infinite coordinates "
                        f"(first: vertex {idx[0]} = {v[idx[0]].tolist()})")
    rep = IntakeReport(source=src, units=units, input_vertices=len(v), input_faces=len(f))
    v = v * UNITS[units]
    if len(v):
        far = np.abs(v).max(axis=1)
        if far.max() > MAX_COORDINATE_M:
            k = int(np.argmax(far))
            raise MeshError(f"{src}: vertex {k} lies at {np.asarray(vertices, float)[k].tolist()} {units}, "
                            f"{far[k]:.3g} m from the origin (more than {MAX_COORDINATE_M:g} m): the units look "
                            "wrong, the file is corrupt, or the mesh lies far from its scene's origin (move it "
                            "near the origin)")

    # merge by position: quantise to the tolerance and group equal rows
    tol = 1e-9 if merge_tolerance is None else float(merge_tolerance)
    key = np.round(v / tol).astype(np.int64)
    _, first, inverse = unique_rows(key, return_index=True, return_inverse=True)
    order = np.argsort(first)  # keep vertices in order of first appearance: same input, same ids
    remap = np.empty_like(order)
    remap[order] = np.arange(len(order))
    v = v[first[order]]
    f = remap[inverse.reshape(-1)][f]
    rep.merged_vertices = rep.input_vertices - len(v)

    # degenerate faces: repeated index or zero area
    rep_idx = (f[:, 0] == f[:, 1]) | (f[:, 1] == f[:, 2]) | (f[:, 0] == f[:, 2])
    tri = v[f]
    area2 = np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    scale = max(float(np.ptp(v, axis=0).max()), 1e-300)
    degenerate = rep_idx | (area2 <= (1e-12 * scale) ** 2)
    rep.degenerate_faces_dropped = int(degenerate.sum())
    f = f[~degenerate]
    # duplicate faces (same vertex set, either winding)
    _, keep = unique_rows(np.sort(f, axis=1), return_index=True)
    keep.sort()
    rep.duplicate_faces_dropped = len(f) - len(keep)
    f = f[keep]
    if len(f) == 0:
        raise MeshError(f"{src}: no valid triangles left after dropping degenerate faces")

    # connected components: faces joined across manifold edges (edges of exactly two faces), so a
    # sliver shell that touches the main shell only at a non-manifold edge or a vertex is its own piece
    n = len(v)
    _, fe, use = edge_topology(f)
    flat = fe.reshape(-1)
    order = np.argsort(flat, kind="stable")
    starts = np.concatenate([[0], np.cumsum(use)])
    two = np.flatnonzero(use == 2)
    fa, fb = order[starts[two]] // 3, order[starts[two] + 1] // 3
    adj = sp.coo_matrix((np.ones(len(two)), (fa, fb)), shape=(len(f), len(f)))
    ncomp, face_label = connected_components(adj, directed=False)
    comp_faces = np.bincount(face_label, minlength=ncomp)
    real = np.flatnonzero(comp_faces > 0)
    sizes = sorted(comp_faces[real].tolist(), reverse=True)
    rep.components = sizes
    if len(real) > 1 and not allow_components:
        if not keep_largest:
            shown = ", ".join(str(s) for s in sizes[:8]) + (", ..." if len(sizes) > 8 else "")
            raise MeshError(
                f"{src}: mesh '{name}' has {len(real)} connected components (faces: {shown}); "
                "pass keep_largest=True (--keep-largest, or keep_largest = true in a scene) to keep the largest")
        if require_closed and len(sizes) > 1 and sizes[0] == sizes[1]:
            raise MeshError(f"{src}: mesh '{name}' has {len(real)} connected components and the two largest are "
                            f"the same size ({sizes[0]} faces each): keep_largest cannot choose one; split the mesh "
                            "or repair it")
        big = real[np.argmax(comp_faces[real])]
        sel = face_label == big
        rep.component_faces_dropped = int((~sel).sum())
        f = f[sel]
    # drop unreferenced vertices (keeping order)
    used = np.zeros(n, bool)
    used[f.reshape(-1)] = True
    rep.unreferenced_vertices_dropped = int((~used).sum())
    if not used.all():
        new_id = np.cumsum(used) - 1
        v = v[used]
        f = new_id[f]

    edges, _, use = edge_topology(f)
    rep.boundary_edges = int((use == 1).sum())
    rep.non_manifold_edges = int((use > 2).sum())
    rep.watertight = rep.boundary_edges == 0 and rep.non_manifold_edges == 0
    rep.euler_number = int(len(v) - len(edges) + len(f))
    rep.vertices, rep.faces = len(v), len(f)

    if require_closed and not rep.watertight:
        what = []
        if rep.boundary_edges:
            what.append(f"{rep.boundary_edges} boundary edges (holes)")
        if rep.non_manifold_edges:
            what.append(f"{rep.non_manifold_edges} non-manifold edges")
        raise MeshError(f"{src}: mesh '{name}' is not a closed manifold surface: {' and '.join(what)}; "
                        "a muscle needs a closed surface (repair the mesh first)")
    if require_closed:
        _check_orientation(v, f, src, name)
    extent = float(np.ptp(v, axis=0).max())
    if extent > 3.0:
        raise MeshError(f"{src}: mesh '{name}' is {extent:.3g} m across after conversion from '{units}': "
                        "the units look wrong")
    if extent < 1e-3:
        raise MeshError(f"{src}: mesh '{name}' is only {extent * 1e3:.3g} mm across after conversion from "
                        f"'{units}': the units look wrong")
    return Mesh(vertices=v, faces=f, name=name, report=rep)


def _check_orientation(v, f, src, name) -> None:
    """A closed surface must be wound consistently (every edge used once in each direction) and
    outwards (positive enclosed volume)."""
    half = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    _, counts = unique_rows(half, return_counts=True)
    twice = int((counts > 1).sum())
    if twice:
        raise MeshError(f"{src}: mesh '{name}' is not consistently oriented: {twice} edges are used twice in the same "
                        "direction (some faces are wound against their neighbours); re-orient the faces (e.g. "
                        "trimesh.repair.fix_winding)")
    tri = v[f]
    vol = float(np.einsum("ij,ij->i", tri[:, 0], np.cross(tri[:, 1], tri[:, 2])).sum() / 6.0)
    if vol < 0:
        raise MeshError(f"{src}: mesh '{name}' is inside out: its faces point inwards (enclosed volume "
                        f"{vol * 1e6:.3g} cm^3); flip the face winding (e.g. trimesh.repair.fix_inversion)")
