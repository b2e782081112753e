"""Bone landmarks (sphere fit, femoral head, knee axis) and mesh repair, on analytic and real meshes.

The real-data tests use ../shared/data (LHDL and BodyParts3D, see the READMEs there) and skip when
it is absent. Their measured numbers are printed (run with ``-s`` to see them).
"""

import numpy as np
import pytest

from tests.conftest import shared_file
from warpmuscle.anatomy import (
    femoral_head_centre,
    fit_sphere,
    knee_axis,
    repair_mesh,
    surface_distance,
)
from warpmuscle.errors import MeshError, ParameterError, WarpMuscleError
from warpmuscle.geometry import capsule, swept_tube
from warpmuscle.preprocess import clean_mesh, load_mesh

#: LHDL README: right hip joint centre, medial epicondyle x, lateral condyle x [mm]
LHDL_HIP_CENTRE_MM = np.array([143.5, 243.4, -432.7])
LHDL_MEDIAL_EPICONDYLE_X_MM = 163.1
LHDL_LATERAL_CONDYLE_X_MM = 83.4

MUSCLES = ["lhdl/LHDL_R_psoas.stl", "lhdl/LHDL_R_iliacus.stl",
           "bodyparts3d/psoas_major_r.obj", "bodyparts3d/rectus_femoris_r.obj"]


def _rotation(axis, angle):
    a = np.asarray(axis, float) / np.linalg.norm(axis)
    k = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + np.sin(angle) * k + (1 - np.cos(angle)) * k @ k


def _ball_on_shaft(head_radius=0.023, shaft_radius=0.012, shaft_length=0.2, n_around=48, n_rings=40):
    """A femur-like solid along +z: a sphere (centre 0) on a narrower cylindrical shaft below it.

    The sphere meets the shaft below its equator, so more than a hemisphere is sphere (like a femoral
    head on its neck); every sphere vertex lies exactly on the sphere.
    """
    zj = -np.sqrt(head_radius ** 2 - shaft_radius ** 2)  # where the shaft meets the sphere
    z_shaft = np.linspace(zj - shaft_length, zj, 30)
    phi_j = np.pi - np.arcsin(shaft_radius / head_radius)
    phi = np.linspace(phi_j, 0.0, n_rings + 1)[1:]  # junction ring excluded (it ends the shaft)
    z = np.concatenate([z_shaft, head_radius * np.cos(phi)])
    r = np.concatenate([np.full(len(z_shaft), shaft_radius), head_radius * np.sin(phi)])
    r[-1] = 0.0  # the pole
    centres = np.column_stack([np.zeros_like(z), np.zeros_like(z), z])
    return swept_tube(centres, r, n_around, up=(1.0, 0.0, 0.0))


@pytest.fixture(scope="module")
def lhdl_femur():
    return load_mesh(shared_file("lhdl", "LHDL_R_femur.stl"), units="mm", require_closed=True)


@pytest.fixture(scope="module")
def bp3d_femur():
    return load_mesh(shared_file("bodyparts3d", "femur_r.obj"), units="mm", require_closed=True)


# --------------------------------------------------------------------------------------------------
# sphere fit
# --------------------------------------------------------------------------------------------------

def test_fit_sphere_exact_points():
    """fit_sphere recovers centre and radius to 1e-9 m from exact points, whole sphere or 40 deg cap."""
    rng = np.random.default_rng(0)
    centre, radius = np.array([0.12, -0.31, 0.07]), 0.0234
    d = rng.normal(size=(500, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    for dirs in (d, d[d[:, 2] > np.cos(np.radians(40))]):
        c, r, rms = fit_sphere(centre + radius * dirs)
        assert np.linalg.norm(c - centre) < 1e-9
        assert abs(r - radius) < 1e-9
        assert rms < 1e-9


def test_fit_sphere_capsule_cap():
    """fit_sphere on the vertices of a capsule's hemispherical cap gives its centre and radius to 1e-9 m."""
    v, _ = capsule(length=0.1, radius=0.01, n_around=32, n_along=20, n_cap=8)
    cap = v[v[:, 2] >= 0.05]
    c, r, rms = fit_sphere(cap)
    assert np.linalg.norm(c - [0, 0, 0.05]) < 1e-9 and abs(r - 0.01) < 1e-9 and rms < 1e-9


def test_fit_sphere_refuses_degenerate():
    """Too few points or coplanar points raise ParameterError (a WarpMuscleError), not a bad sphere."""
    with pytest.raises(ParameterError, match="at least 4"):
        fit_sphere(np.eye(3))
    xy = np.random.default_rng(1).normal(size=(50, 3)) * [1, 1, 0]
    with pytest.raises(WarpMuscleError, match="plane"):
        fit_sphere(xy)


def test_geometric_refinement_beats_algebraic_on_noisy_cap():
    """On a noisy 30 deg cap the geometric refinement is closer to the true radius than the algebraic fit."""
    rng = np.random.default_rng(2)
    d = rng.normal(size=(4000, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    d = d[d[:, 2] > np.cos(np.radians(30))]
    p = 0.02 * d + rng.normal(scale=2e-4, size=d.shape)
    _, r_alg, rms_alg = fit_sphere(p, refine=False)
    _, r_geo, rms_geo = fit_sphere(p)
    assert abs(r_geo - 0.02) < abs(r_alg - 0.02)
    assert rms_geo <= rms_alg + 1e-15
    assert abs(r_geo - 0.02) < 1e-3


# --------------------------------------------------------------------------------------------------
# femoral head
# --------------------------------------------------------------------------------------------------

def test_femoral_head_centre_synthetic_ball_on_shaft():
    """On a rotated, shifted sphere-on-shaft solid the head centre and radius come out to 1e-6 m."""
    v, f = _ball_on_shaft()
    rot = _rotation([1.0, 2.0, 0.5], 0.7)
    centre = np.array([0.14, 0.24, -0.43])
    mesh = clean_mesh(v @ rot.T + centre, f, units="m", name="ball_on_shaft")
    proximal = rot @ [0, 0, 1]
    medial = rot @ [1, 0, 0]
    c, r, info = femoral_head_centre(mesh, proximal=proximal, medial=medial)
    assert np.linalg.norm(c - centre) < 1e-6
    assert abs(r - 0.023) < 1e-6
    assert info["converged"] and info["rms_residual"] < 1e-6
    # the selection is the sphere, and no shaft vertex
    dist = np.linalg.norm(mesh.vertices[info["indices"]] - centre, axis=1)
    assert np.abs(dist - 0.023).max() < 1e-9


def test_femoral_head_centre_wrong_directions_fail_loudly():
    """A medial direction parallel to proximal is a ParameterError."""
    v, f = _ball_on_shaft()
    mesh = clean_mesh(v, f, units="m")
    with pytest.raises(ParameterError, match="parallel"):
        femoral_head_centre(mesh, proximal=(0, 0, 1), medial=(0, 0, 2))


@pytest.mark.realdata
def test_femoral_head_centre_lhdl(lhdl_femur):
    """On the LHDL right femur the fitted head centre is within 5 mm of the dataset's hip-centre landmark."""
    c, r, info = femoral_head_centre(lhdl_femur)
    dist_mm = np.linalg.norm(c * 1e3 - LHDL_HIP_CENTRE_MM)
    print(f"\nLHDL femoral head: centre {np.round(c * 1e3, 2)} mm, radius {r * 1e3:.2f} mm, "
          f"{info['n_vertices']} vertices, rms {info['rms_residual'] * 1e3:.3f} mm, "
          f"cap half-angle {info['cap_half_angle_deg']:.0f} deg; distance to landmark {dist_mm:.2f} mm")
    assert dist_mm < 5.0
    assert 0.018 < r < 0.028  # an adult femoral head
    assert info["converged"]


@pytest.mark.realdata
def test_femoral_head_centre_bodyparts3d(bp3d_femur):
    """On the BodyParts3D femur the head sphere is adult-sized, fits to < 1 mm rms and lies proximal-medial."""
    c, r, info = femoral_head_centre(bp3d_femur)
    v = bp3d_femur.vertices
    print(f"\nBodyParts3D femoral head: centre {np.round(c * 1e3, 2)} mm, radius {r * 1e3:.2f} mm, "
          f"{info['n_vertices']} vertices, rms {info['rms_residual'] * 1e3:.3f} mm")
    assert 0.018 < r < 0.028 and info["rms_residual"] < 1e-3
    assert c[2] > v[:, 2].max() - 0.05  # within 5 cm of the top of the bone
    assert c[0] > np.median(v[:, 0])  # medial (+x) of the shaft


# --------------------------------------------------------------------------------------------------
# knee axis
# --------------------------------------------------------------------------------------------------

def _check_knee(femur, label, lateral_x, medial_x):
    point, axis, info = knee_axis(femur)
    ang = np.degrees(np.arccos(abs(axis[0])))
    print(f"\n{label} knee axis: point {np.round(point * 1e3, 2)} mm, axis {np.round(axis, 4)}, "
          f"{ang:.2f} deg from x; medial sphere r {info['medial']['radius'] * 1e3:.1f} mm "
          f"({info['medial']['n_vertices']} vertices), lateral r {info['lateral']['radius'] * 1e3:.1f} mm "
          f"({info['lateral']['n_vertices']} vertices), centres {info['intercondylar_distance'] * 1e3:.1f} mm "
          f"apart; condyle x range {lateral_x * 1e3:.1f}..{medial_x * 1e3:.1f} mm")
    assert abs(np.linalg.norm(axis) - 1) < 1e-12
    assert ang < 15.0
    assert axis[0] > 0  # lateral -> medial is +x for a right femur here
    assert abs(info["angle_to_medial_deg"] - ang) < 1e-9
    assert lateral_x < point[0] < medial_x
    assert info["medial"]["centre"][0] > info["lateral"]["centre"][0]
    # the axis passes through the distal femur: above its lowest point, within a condyle radius
    zmin = femur.vertices[:, 2].min()
    assert zmin < point[2] < zmin + 0.05
    return point, axis, info


@pytest.mark.realdata
def test_knee_axis_lhdl(lhdl_femur):
    """On the LHDL femur the condyle axis is within 15 deg of x, its point between the condyles' x landmarks."""
    _check_knee(lhdl_femur, "LHDL", LHDL_LATERAL_CONDYLE_X_MM * 1e-3, LHDL_MEDIAL_EPICONDYLE_X_MM * 1e-3)


@pytest.mark.realdata
def test_knee_axis_bodyparts3d(bp3d_femur):
    """On the BodyParts3D femur the condyle axis is within 15 deg of x, its point between the condyles."""
    v = bp3d_femur.vertices
    distal = v[v[:, 2] < v[:, 2].min() + 0.04]  # the condyles: lateral is -x, medial +x
    _check_knee(bp3d_femur, "BodyParts3D", distal[:, 0].min(), distal[:, 0].max())


# --------------------------------------------------------------------------------------------------
# repair
# --------------------------------------------------------------------------------------------------

@pytest.mark.realdata
def test_repair_holed_real_muscle():
    """A holed LHDL psoas is refused as open, and after repair_mesh is closed and within 1 mm of the intact one."""
    intact = load_mesh(shared_file("lhdl", "LHDL_R_psoas.stl"), units="mm", keep_largest=True)
    k = 1000
    ring = (intact.faces == k).any(axis=1)  # the faces around vertex k: a hole of its one-ring
    holed_faces = intact.faces[~ring]
    with pytest.raises(MeshError, match="boundary edges"):
        clean_mesh(intact.vertices, holed_faces, units="m", require_closed=True, name="holed psoas")
    holed = clean_mesh(intact.vertices, holed_faces, units="m", require_closed=False, name="holed psoas")
    assert holed.report.boundary_edges == ring.sum()

    fixed, rep = repair_mesh(holed, reference=intact)
    print(f"\n{rep['summary']}")
    assert fixed.report.watertight
    clean_mesh(fixed.vertices, fixed.faces, units="m", require_closed=True)  # no MeshError
    assert rep["changed"] and rep["watertight_after"] and not rep["watertight_before"]
    assert rep["boundary_edges_before"] == ring.sum() and rep["boundary_edges_after"] == 0
    assert rep["vertices_before"] == len(holed.vertices) and rep["vertices_after"] == len(fixed.vertices)
    assert rep["faces_after"] == len(fixed.faces)
    assert rep["max_distance"] < 1e-3  # repaired vertices to the intact surface
    assert rep["max_reference_distance"] < 1e-3  # intact vertices to the repaired surface
    assert abs(rep["volume_after"] - intact.volume()) < 1e-3 * intact.volume()

    # measured against the holed input instead, the fill lies inside the hole's span
    _, rep_in = repair_mesh(holed)
    hole_radius = np.linalg.norm(intact.vertices[np.unique(intact.faces[ring])] - intact.vertices[k], axis=1).max()
    print(rep_in["summary"] + f"; hole radius {hole_radius * 1e3:.2f} mm")
    assert rep_in["max_distance"] <= hole_radius


@pytest.mark.realdata
def test_repair_non_manifold_real_bone():
    """The LHDL sacrum (one non-manifold edge after intake) becomes watertight, within 1 mm of its surface."""
    sacrum = load_mesh(shared_file("lhdl", "LHDL_sacrum.stl"), units="mm", keep_largest=True,
                       require_closed=False)
    assert sacrum.report.non_manifold_edges > 0
    fixed, rep = repair_mesh(sacrum)
    print(f"\n{rep['summary']}")
    assert fixed.report.watertight and rep["non_manifold_edges_before"] > 0 and rep["changed"]
    assert rep["max_distance"] < 1e-3
    # MeshFix also cuts away self-intersecting triangles: that is reported, and it is small here
    assert rep["max_reference_distance"] < 2e-3


def test_repair_watertight_mesh_is_unchanged(capsule_mesh):
    """repair_mesh returns a watertight mesh as it is and reports that it did nothing."""
    out, rep = repair_mesh(capsule_mesh)
    assert out is capsule_mesh
    assert rep["changed"] is False and "already watertight" in rep["action"]
    assert rep["vertices_after"] == rep["vertices_before"] and rep["max_distance"] == 0.0


def test_repair_capsule_with_hole():
    """A capsule with its cap pole's faces removed is closed again, within the hole's span of the input."""
    v, f = capsule(length=0.1, radius=0.01, n_around=24, n_along=20, n_cap=6)
    pole = int(np.argmax(v[:, 2]))
    keep = ~(f == pole).any(axis=1)
    holed = clean_mesh(v, f[keep], units="m", require_closed=False, name="holed capsule")
    intact = clean_mesh(v, f, units="m")
    fixed, rep = repair_mesh(holed, reference=intact)
    assert fixed.report.watertight and rep["boundary_edges_before"] == (~keep).sum()
    assert rep["vertices_removed"] == 0  # nothing but the hole changed
    # the 24-gon hole is closed by a flat fill: within its sagitta of the cap
    ring_r = np.linalg.norm(v[f[~keep]][:, :, :2], axis=2).max()
    sagitta = 0.01 - np.sqrt(0.01 ** 2 - ring_r ** 2)
    assert rep["max_distance"] <= sagitta + 1e-9


@pytest.mark.realdata
@pytest.mark.parametrize("path", MUSCLES)
def test_real_muscle_intake_closed_and_unmoved(path):
    """Each real muscle is closed after intake (keep_largest), and its vertices lie on the file's surface (< 1 mm)."""
    import trimesh

    p = shared_file(*path.split("/"))
    mesh = load_mesh(p, units="mm", keep_largest=True, require_closed=True)
    assert mesh.report.watertight
    raw = trimesh.load(p, process=False, force="mesh")
    d = surface_distance(mesh.vertices, np.asarray(raw.vertices) * 1e-3, np.asarray(raw.faces))
    print(f"\n{path}: {mesh.report.summary()}; largest distance to the file's surface {d.max() * 1e3:.2g} mm")
    assert d.max() < 1e-3
    _, rep = repair_mesh(mesh)  # nothing to repair
    assert rep["changed"] is False
