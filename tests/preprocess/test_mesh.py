"""Mesh intake: merging, components, holes, degenerate input, units."""

import numpy as np
import pytest
import trimesh

from warpmuscle.errors import MeshError
from warpmuscle.geometry import capsule
from warpmuscle.preprocess import clean_mesh, load_mesh


def _split_seams(v, f):
    """Give every face its own copy of its vertices (like an STL file, or OBJ normal seams)."""
    return v[f].reshape(-1, 3), np.arange(3 * len(f)).reshape(-1, 3)


def test_merge_by_position_restores_closed_mesh():
    """A mesh whose vertices are repeated per face is watertight once merged by position."""
    v, f = capsule()
    vs, fs = _split_seams(v, f)
    m = clean_mesh(vs, fs, units="m")
    assert m.report.watertight
    assert m.vertex_count == len(v)
    assert m.report.merged_vertices == len(vs) - len(v)
    np.testing.assert_allclose(m.volume(), trimesh.Trimesh(v, f).volume, rtol=1e-12)


def test_units_are_converted_to_metres(tmp_path):
    """A file in mm is scaled by 1e-3; the volume scales by 1e-9."""
    v, f = capsule(length=100.0, radius=10.0)
    path = tmp_path / "caps.stl"
    trimesh.Trimesh(v, f).export(path)
    m = load_mesh(path, units="mm")
    assert m.report.watertight
    np.testing.assert_allclose(np.ptp(m.vertices[:, 2]), 0.12, rtol=1e-6)


@pytest.mark.parametrize("fmt", ["obj", "stl", "ply", "off"])
def test_formats_round_trip(tmp_path, fmt):
    """OBJ, STL, PLY and OFF files load to the same cleaned geometry."""
    v, f = capsule()
    path = tmp_path / f"c.{fmt}"
    trimesh.Trimesh(v, f).export(path)
    m = load_mesh(path, units="m")
    assert m.vertex_count == len(v) and len(m.faces) == len(f)


def test_two_components_refused_unless_keep_largest():
    """Several components are an error naming them, or reduced to the largest when asked."""
    v1, f1 = capsule(n_around=16, n_along=20)
    v2, f2 = capsule(length=0.01, radius=0.002, n_around=8, n_along=4)
    v = np.vstack([v1, v2 + 0.1])
    f = np.vstack([f1, f2 + len(v1)])
    with pytest.raises(MeshError, match="2 connected components"):
        clean_mesh(v, f, units="m", name="two")
    m = clean_mesh(v, f, units="m", keep_largest=True)
    assert len(m.faces) == len(f1) and m.report.component_faces_dropped == len(f2)
    assert m.report.watertight


def test_hole_is_refused_with_counts():
    """A mesh with a hole is refused with the number of boundary edges."""
    v, f = capsule(n_around=16, n_along=20)
    with pytest.raises(MeshError, match=r"3 boundary edges \(holes\)"):
        clean_mesh(v, f[1:], units="m", name="holed")
    m = clean_mesh(v, f[1:], units="m", require_closed=False)
    assert m.report.boundary_edges == 3 and not m.report.watertight


def test_nan_vertex_is_refused():
    """A NaN coordinate is named with its vertex index."""
    v, f = capsule(n_around=8, n_along=4)
    v = v.copy()
    v[5, 1] = np.nan
    with pytest.raises(MeshError, match="vertex 5"):
        clean_mesh(v, f, units="m", name="nan")


def test_degenerate_and_duplicate_faces_are_dropped():
    """Repeated-index, zero-area and duplicate faces are removed and counted."""
    v, f = capsule(n_around=12, n_along=6)
    extra = np.array([[0, 0, 1], f[3][::-1], f[4]])
    m = clean_mesh(v, np.vstack([f, extra]), units="m")
    assert m.report.degenerate_faces_dropped == 1
    assert m.report.duplicate_faces_dropped == 2
    assert len(m.faces) == len(f) and m.report.watertight


def test_non_manifold_edge_is_reported():
    """Two closed shells sharing one edge: non-manifold, refused for a muscle."""
    t = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], float) * 0.01
    tf = np.array([[0, 2, 1], [0, 1, 3], [1, 2, 3], [0, 3, 2]])
    t2 = t.copy()
    t2[2:] *= -1  # second tetrahedron shares the edge (0, 1)
    v = np.vstack([t, t2[2:]])
    f2 = tf.copy()
    f2[f2 >= 2] += 2
    f = np.vstack([tf, f2[:, ::-1]])
    m = clean_mesh(v, f, units="m", require_closed=False, keep_largest=True)
    # each tetrahedron is its own piece across the non-manifold edge
    assert m.report.components == [4, 4]
    with pytest.raises(MeshError, match="connected components"):
        clean_mesh(v, f, units="m")


def test_wrong_units_are_caught():
    """A 120 m long muscle (a mm file read as m) is refused as wrong units."""
    v, f = capsule(length=100.0, radius=10.0)
    with pytest.raises(MeshError, match="units look wrong"):
        clean_mesh(v, f, units="m", name="big")
    with pytest.raises(MeshError, match="units must be one of"):
        clean_mesh(v, f, units="cm")


def test_missing_and_unsupported_files(tmp_path):
    """Missing files and unknown formats are named in the error."""
    with pytest.raises(MeshError, match="not found"):
        load_mesh(tmp_path / "nope.stl", units="mm")
    bad = tmp_path / "x.xyz"
    bad.write_text("1 2 3\n")
    with pytest.raises(MeshError, match="unsupported mesh format"):
        load_mesh(bad, units="mm")
    empty = tmp_path / "empty.obj"
    empty.write_text("# nothing\n")
    with pytest.raises(MeshError, match="empty.obj"):
        load_mesh(empty, units="mm")


@pytest.mark.parametrize("dtype, lo, hi", [(np.int64, 0, 40), (np.int32, -30, 25), (np.int16, -5, 6),
                                           (np.uint8, 0, 7), (np.int64, -2 ** 40, 2 ** 40)])
def test_unique_rows_returns_what_np_unique_along_axis_0_does(dtype, lo, hi):
    """The fast row uniquing of the mesh intake gives np.unique(axis=0)'s arrays exactly, dtypes
    included, with repeated rows, negative values and rows spanning 2**41 (the last case, like the
    vertex merge's quantised coordinates)."""
    from warpmuscle.preprocess.mesh import unique_rows

    rng = np.random.default_rng(7)
    for n, c in [(1, 1), (2, 3), (500, 2), (3000, 3)]:
        a = rng.integers(lo, hi, (n, c)).astype(dtype)
        a[rng.integers(0, n, n // 3)] = a[0]  # repeated rows, also where the values span 2**41
        for kw in [{}, {"return_index": True}, {"return_inverse": True}, {"return_counts": True},
                   {"return_index": True, "return_inverse": True, "return_counts": True}]:
            want, got = np.unique(a, axis=0, **kw), unique_rows(a, **kw)
            want, got = (want if isinstance(want, tuple) else (want,)), (got if isinstance(got, tuple) else (got,))
            assert len(want) == len(got)
            for x, y in zip(want, got):
                assert x.dtype == y.dtype and x.shape == y.shape
                np.testing.assert_array_equal(x, y)
