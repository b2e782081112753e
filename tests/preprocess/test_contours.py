"""Iso-contours along mesh edges (Section 3.3.1): order, closure, loops, subdivision."""

import numpy as np
import pytest
import trimesh

from warpmuscle.errors import ContourError
from warpmuscle.geometry import polygon_area_normal
from warpmuscle.preprocess import (clean_mesh, edge_topology, extract_contours, harmonic_field,
                                   level_set_loops, slice_values)


def test_capsule_contours_are_closed_near_circles(capsule_mesh, capsule_areas):
    """Away from the caps every contour is a closed circle of the tube radius, ordered around it."""
    fld = harmonic_field(capsule_mesh, *capsule_areas)
    topo = edge_topology(capsule_mesh.faces)[:2]
    samples = slice_values(1.0, 2.0, 10)
    slices = extract_contours(capsule_mesh, fld.values, samples, topo)
    assert len(slices) == 10
    for sl in slices[1:-1]:
        p = sl.contour.points
        rad = np.linalg.norm(p[:, :2], axis=1)
        np.testing.assert_allclose(rad, 0.01, rtol=0.02)
        assert np.ptp(p[:, 2]) < 2e-3
        # ordered: consecutive angles advance the same way, and the loop closes
        ang = np.unwrap(np.arctan2(p[:, 1], p[:, 0]))
        steps = np.diff(np.append(ang, ang[0] + 2 * np.pi * np.sign(ang[-1] - ang[0])))
        assert (np.sign(steps) == np.sign(steps[0])).all()
        # oriented from origin (bottom) to insertion (top)
        assert polygon_area_normal(p)[2] > 0
    # consistent start: the first point of each contour lies on the same side
    starts = np.array([sl.contour.points[0, :2] for sl in slices[1:-1]])
    starts /= np.linalg.norm(starts, axis=1, keepdims=True)
    assert (starts @ starts[0] > 0.95).all()


def test_contour_points_lie_on_edges_at_the_sample_value(bent_mesh, bent_areas):
    """Each contour point interpolates the field to exactly the sample value on its edge."""
    fld = harmonic_field(bent_mesh, *bent_areas)
    topo = edge_topology(bent_mesh.faces)[:2]
    samples = slice_values(fld.k_min, fld.k_max, 12)
    slices = extract_contours(bent_mesh, fld.values, samples, topo)
    for sl in slices:
        lp = sl.contour
        u = (lp.vertex_weights * fld.values[lp.vertex_ids]).sum(axis=1)
        np.testing.assert_allclose(u, sl.value, atol=1e-12)
        # consecutive points share a triangle: they are close (no jumps across the tube)
        seg = np.linalg.norm(np.roll(lp.points, -1, axis=0) - lp.points, axis=1)
        assert seg.max() < 0.01
    # ordered along the bend: contour centres advance monotonically in angle
    ang = [np.arctan2(*sl.contour.points.mean(axis=0)[[1, 0]]) for sl in slices]
    assert (np.diff(ang) > 0).all()


def test_torus_level_set_has_two_loops_and_keeps_the_largest():
    """On a torus whose tube is thicker at y > 0, u = x cuts two loops at x = 0; the larger is kept."""
    tm = trimesh.creation.torus(major_radius=0.05, minor_radius=0.01, major_sections=48, minor_sections=24)
    v = np.asarray(tm.vertices, float).copy()
    core = v.copy()
    core[:, 2] = 0
    core *= 0.05 / np.linalg.norm(core, axis=1, keepdims=True)
    thick = v[:, 1] > 0
    v[thick] = core[thick] + 1.5 * (v[thick] - core[thick])
    m = clean_mesh(v, tm.faces, units="m", name="torus")
    u = m.vertices[:, 0]
    edges, fe = edge_topology(m.faces)[:2]
    loops = level_set_loops(m.vertices, u, edges, fe, 0.0)
    assert len(loops) == 2
    for lp in loops:
        np.testing.assert_allclose(lp.points[:, 0], 0, atol=1e-12)
    sl = extract_contours(m, u, np.array([0.0]), (edges, fe), all_loops=True)[0]
    assert len(sl.loops) == 2 and len(sl.loop_perimeters) == 2
    sl1 = extract_contours(m, u, np.array([0.0]), (edges, fe))[0]
    assert len(sl1.loops) == 1 and len(sl1.loop_perimeters) == 2
    assert sl1.contour.perimeter == pytest.approx(max(sl.loop_perimeters))
    assert sl1.contour.points[:, 1].min() > 0  # the thick side
    assert max(sl.loop_perimeters) > 1.3 * min(sl.loop_perimeters)


def test_small_contours_are_subdivided_to_four_points():
    """A level set crossing three edges of a tetrahedron gets a fourth point on its longest side."""
    v = np.array([[0, 0, 0], [0.01, 0, 0], [0, 0.01, 0], [0, 0, 0.01]], float)
    f = np.array([[0, 2, 1], [0, 1, 3], [1, 2, 3], [0, 3, 2]])
    m = clean_mesh(v, f, units="m", name="tet")
    u = np.array([0.0, 1.0, 1.0, 1.0])
    sl = extract_contours(m, u, np.array([0.5]), edge_topology(f)[:2])[0]
    assert sl.subdivided == 1 and len(sl.contour) == 4
    # the added point is still an exact combination of mesh vertices
    p = (sl.contour.vertex_weights[..., None] * v[sl.contour.vertex_ids]).sum(axis=1)
    np.testing.assert_allclose(p, sl.contour.points, atol=1e-15)


def test_slice_values_and_empty_level_sets(capsule_mesh):
    """Sample values stay inside (k_min, k_max); a value outside the field's range is an error."""
    s = slice_values(1.0, 2.0, 5, end_offset=0.01)
    assert s[0] == pytest.approx(1.01) and s[-1] == pytest.approx(1.99)
    with pytest.raises(ContourError):
        slice_values(1.0, 2.0, 1)
    u = capsule_mesh.vertices[:, 2]
    with pytest.raises(ContourError, match="empty"):
        extract_contours(capsule_mesh, u, np.array([5.0]), edge_topology(capsule_mesh.faces)[:2])


def _trefoil(m: int, phase: float) -> np.ndarray:
    """m points, counter-clockwise about +z, of the closed curve r = 1 + 0.2 cos 3 phi, the first at
    angle ``phase`` (the same curve sampled at other points)."""
    phi = phase + 2 * np.pi * np.arange(m) / m
    r = 1.0 + 0.2 * np.cos(3 * phi)
    return np.stack([r * np.cos(phi), r * np.sin(phi), np.zeros(m)], axis=1)


def test_first_mode_start_faces_the_reference_and_does_not_snap():
    """The first-mode start is where the loop faces the reference and moves continuously with the
    loop: sampling the same curve at other points moves it by a small fraction of a segment, while
    the farthest point along the reference (the ``support`` rule) jumps by up to a whole segment."""
    from warpmuscle.preprocess.contours import first_mode_start
    from warpmuscle.preprocess.matching import arc_parameters

    n, ref, m = np.array([0.0, 0.0, 1.0]), np.array([1.0, 0.0, 0.0]), 24
    seg = 2 * np.pi / m
    fm, sup = [], []
    for phase in np.linspace(0.0, seg, 7, endpoint=False):
        p = _trefoil(m, phase)
        t0 = first_mode_start(p, n, ref)
        # the point at arc parameter t0 on the polygon
        t = np.append(arc_parameters(p), 1.0)
        k = np.searchsorted(t, t0, side="right") - 1
        s = (t0 - t[k]) / (t[k + 1] - t[k])
        q = (1 - s) * p[k] + s * p[(k + 1) % m]
        fm.append(np.arctan2(q[1], q[0]))
        s_pt = p[int(np.argmax(p @ ref))]
        sup.append(np.arctan2(s_pt[1], s_pt[0]))
    fm, sup = np.unwrap(fm), np.unwrap(sup)
    assert np.abs(fm).max() < 0.05 * seg  # faces +x, wherever the samples fall
    assert np.ptp(fm) < 0.05 * seg
    assert np.ptp(sup) > 0.5 * seg  # the rule it replaced snaps
    # a loop without a first mode (every point at one place) has no start: the caller falls back
    assert np.isnan(first_mode_start(np.ones((5, 3)), n, ref))


def test_a_first_mode_start_is_a_point_on_the_contour_at_the_sample_value(capsule_mesh, capsule_areas):
    """The inserted start point is a combination of its segment's edge points: on the level set,
    on the polyline (the loop's shape and length unchanged) and first in the loop."""
    fld = harmonic_field(capsule_mesh, *capsule_areas)
    topo = edge_topology(capsule_mesh.faces)[:2]
    samples = slice_values(1.0, 2.0, 9)
    sup = extract_contours(capsule_mesh, fld.values, samples, topo, start="support")
    fm = extract_contours(capsule_mesh, fld.values, samples, topo)
    for a, b in zip(sup, fm):
        u = (b.contour.vertex_weights * fld.values[b.contour.vertex_ids]).sum(axis=1)
        np.testing.assert_allclose(u, b.value, atol=1e-12)
        assert len(a.contour) <= len(b.contour) <= len(a.contour) + 1
        assert abs(a.contour.perimeter - b.contour.perimeter) < 1e-12
        np.testing.assert_allclose(polygon_area_normal(a.contour.points), polygon_area_normal(b.contour.points),
                                   atol=1e-15)
    with pytest.raises(ContourError, match="contour start"):
        extract_contours(capsule_mesh, fld.values, samples, topo, start="farthest")
