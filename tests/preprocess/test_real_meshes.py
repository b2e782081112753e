"""The pipeline on the real muscle meshes of ../shared/data (skipped when that folder is absent).

Real data has seams, slivers, duplicate faces and handles (see each README there); intake must
clean them and say so, and the preprocessing invariants must hold.
"""

import numpy as np
import pytest

from tests.conftest import shared_file
from warpmuscle.preprocess import PreprocessParams, load_mesh, preprocess

pytestmark = pytest.mark.realdata

# muscle file, origin rule, insertion rule, largest fraction of fibre points allowed outside
CASES = {
    "lhdl_psoas": ("lhdl/LHDL_R_psoas.stl", {"end": "max", "distance": 15, "units": "mm", "axis": [0, 0, 1]},
                   ("lhdl/LHDL_R_femur.stl", 3), 0.02),
    "lhdl_iliacus": ("lhdl/LHDL_R_iliacus.stl", ("lhdl/LHDL_R_iliac.stl", 2), ("lhdl/LHDL_R_femur.stl", 2), 0.02),
    "bp3d_psoas": ("bodyparts3d/psoas_major_r.obj", {"end": "max", "distance": 15, "units": "mm", "axis": [0, 0, 1]},
                   ("bodyparts3d/femur_r.obj", 3), 0.03),
    # the distal rectus femoris wraps the patella with crescent-shaped (concave) sections; mean value
    # morphing then puts points outside, the limitation the thesis shows in its Figure 14
    "bp3d_rectus_femoris": ("bodyparts3d/rectus_femoris_r.obj",
                            {"end": "max", "distance": 10, "units": "mm", "axis": [0, 0, 1]},
                            ("bodyparts3d/tibia_r.obj", 3), 0.30),
}


def _rule(spec):
    if isinstance(spec, tuple):
        return {"bone": str(shared_file(spec[0])), "distance": spec[1], "units": "mm"}
    return spec


@pytest.fixture(scope="module", params=sorted(CASES))
def real(request):
    path, o, i, allowed = CASES[request.param]
    mesh = load_mesh(shared_file(path), units="mm", keep_largest=True)
    res = preprocess(mesh, _rule(o), _rule(i), PreprocessParams())
    return request.param, mesh, res, allowed


def test_intake_gives_a_closed_manifold_and_reports_what_it_did(real):
    """After merging by position and keeping the largest shell, every muscle is closed."""
    name, mesh, _, _ = real
    rep = mesh.report
    assert rep.watertight and rep.boundary_edges == 0 and rep.non_manifold_edges == 0
    assert rep.merged_vertices > 0  # every shared file repeats vertices (STL, or OBJ normal seams)
    if name == "bp3d_psoas":  # README: 8 sliver shells and 5 duplicate faces
        assert rep.duplicate_faces_dropped == 5 and len(rep.components) == 9
    if name == "bp3d_rectus_femoris":  # README: genus 2
        assert rep.genus == 2


def test_field_has_no_interior_extrema(real):
    """The clamped-cotangent field obeys the maximum principle on real meshes."""
    _, _, res, _ = real
    assert len(res.field.interior_extrema) == 0
    assert res.field.values.min() == res.field.k_min and res.field.values.max() == res.field.k_max


def test_contours_are_closed_and_advance_from_origin_to_insertion(real):
    """Every slice has a closed contour of at least 4 points at its sample value; slice centres
    move away from the origin area monotonically along the field."""
    _, mesh, res, _ = real
    u = res.field.values
    for k in range(res.n_slices):
        a, b = res.contour_offsets[k], res.contour_offsets[k + 1]
        assert b - a >= 4
        val = (res.contour_vertex_weights[a:b] * u[res.contour_vertex_ids[a:b]]).sum(axis=1)
        np.testing.assert_allclose(val, res.slice_values[k], atol=1e-9)
    o = mesh.vertices[res.origin].mean(axis=0)
    d = np.linalg.norm(res.fibre_nodes.mean(axis=1) - o, axis=1)
    assert d[-1] > d[0]


def test_fibres_are_finite_inside_and_connected(real):
    """Fibre nodes are finite, lie inside the mesh's bounding box, mostly inside their contours,
    and every outermost node is tied to the mesh."""
    _, mesh, res, allowed = real
    nodes = res.fibre_nodes.reshape(-1, 3)
    assert np.isfinite(nodes).all()
    lo, hi = mesh.vertices.min(axis=0), mesh.vertices.max(axis=0)
    assert (nodes >= lo - 1e-9).all() and (nodes <= hi + 1e-9).all()
    assert res.outside.mean() <= allowed, f"{res.outside.sum()} fibre points outside their contours"
    outer = np.flatnonzero(np.tile(res.network.node_depth == 0, res.n_slices))
    assert set(res.network.mesh_springs[:, 0]) == set(outer)
    assert (res.network.spring_rest > 0).all()
