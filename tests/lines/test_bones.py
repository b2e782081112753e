"""Nearest bone surface (warpmuscle.lines.bones): sampled distances against trimesh's exact ones."""

import numpy as np
import trimesh

from warpmuscle import lines as L
from warpmuscle.lines.bones import surface_samples


def test_sampled_surface_distance_is_within_its_error_bound_of_the_exact_distance():
    """KD-tree distances to a sampled icosphere and box are at most spacing/sqrt(3) above trimesh's exact
    closest-point distances (and never below them by more than rounding)."""
    rng = np.random.default_rng(4)
    sphere = trimesh.creation.icosphere(subdivisions=2, radius=0.03)
    box = trimesh.creation.box(extents=[0.08, 0.02, 0.03])
    box.apply_translation([0.07, 0.0, 0.0])
    bones = {"a": (sphere.vertices, sphere.faces), "b": (box.vertices, box.faces)}
    spacing = 2e-3
    surf = L.BoneSurfaces.from_meshes(bones, spacing=spacing)
    p = rng.uniform([-0.06, -0.05, -0.05], [0.14, 0.05, 0.05], size=(3000, 3))
    eye = np.broadcast_to(np.eye(3), (2, 3, 3))
    d = surf.distances(p, eye, np.zeros((2, 3)))
    for k, m in enumerate((sphere, box)):
        exact = np.abs(trimesh.proximity.closest_point(m, p)[1])
        err = d[:, k] - exact
        assert err.min() > -1e-12 and err.max() <= spacing / np.sqrt(3)
        assert err.max() > 0.2 * spacing / np.sqrt(3)  # the bound is near-tight, not vacuous
    np.testing.assert_array_equal(surf.nearest(p, eye, np.zeros((2, 3))), d.argmin(axis=1))


def test_nearest_follows_each_bone_pose():
    """Moving a bone moves its surface: a point near the moved box is given to the box."""
    box = trimesh.creation.box(extents=[0.02, 0.02, 0.02])
    bones = {"a": (box.vertices, box.faces), "b": (box.vertices, box.faces)}
    surf = L.BoneSurfaces.from_meshes(bones)
    R = np.broadcast_to(np.eye(3), (2, 2, 3, 3))
    t = np.array([[[0.0, 0, 0], [0.0, 0, 0]], [[0.2, 0, 0], [-0.2, 0, 0]]])  # b at +0.2 then at -0.2
    p = np.array([[0.19, 0, 0], [0.19, 0, 0]])  # one point per pose
    np.testing.assert_array_equal(surf.nearest(p, R, t), [1, 0])


def test_surface_samples_are_no_further_apart_than_the_spacing():
    """Every point of a large triangle lies within spacing/sqrt(3) of a sample."""
    from scipy.spatial import cKDTree

    V = np.array([[0, 0, 0], [0.1, 0, 0], [0.02, 0.07, 0]], float)
    s = surface_samples(V, np.array([[0, 1, 2]]), 3e-3)
    rng = np.random.default_rng(0)
    u, v = rng.uniform(size=(2, 5000))
    flip = u + v > 1
    u[flip], v[flip] = 1 - u[flip], 1 - v[flip]
    q = V[0] + u[:, None] * (V[1] - V[0]) + v[:, None] * (V[2] - V[0])
    assert cKDTree(s).query(q)[0].max() <= 3e-3 / np.sqrt(3)


def test_fixed_topology_freezes_each_deformable_point_in_its_nearest_bone():
    """With bones, the fibre-centroid line's frozen points go to the nearest bone at each frame (ends on
    the origin and insertion bones); without bones, half arc length decides."""
    from .helpers import DEG, box_mesh, hinge_kin, path_muscle

    kin = hinge_kin(np.arange(0, 30.01, 10) * DEG)
    s = np.linspace(0, 1, 9)
    path = np.stack([-0.1 + 0.2 * s, 0.02 + 0.01 * np.sin(np.pi * s), 0 * s], -1)
    m = path_muscle(kin, path)
    m.bones = {"ground": box_mesh([-0.15, -0.03, -0.01], [-0.06, 0.0, 0.01]),   # ends at x = -6 cm
               "arm": box_mesh([-0.045, -0.03, -0.01], [0.15, 0.0, 0.01])}     # starts at x = -4.5 cm
    lines, _ = L.compute_action_lines(kin, m, lines=["fibre_centroid"])
    body = lines["fibre_centroid"].carrier_body[0, 0]
    np.testing.assert_array_equal(body, [0, 0, 1, 1, 1, 1, 1, 1, 1])  # x = -7.5 cm: ground; -5 cm: arm
    m.bones = None
    m._surfaces = None
    lines, _ = L.compute_action_lines(kin, m, lines=["fibre_centroid"])
    half = np.where(L.arc_fractions(lines["fibre_centroid"].carriers[0, 0]) <= 0.5, 0, 1)
    np.testing.assert_array_equal(lines["fibre_centroid"].carrier_body[0, 0], half)
    assert half[2] == 0 and half[-2] == 1


def test_nearest_of_a_few_points_equals_the_argmin_and_its_remembered_answers_are_copies():
    """A few points at a time (as the adaptive lines ask for new via points) take the direct path and
    are remembered: the answer equals the distances' argmin for every pose, a repeated question
    gives the same answer, and changing a returned array changes nothing remembered."""
    rng = np.random.default_rng(7)
    a = trimesh.creation.icosphere(subdivisions=2, radius=0.03)
    b = trimesh.creation.box(extents=[0.08, 0.02, 0.03])
    b.apply_translation([0.07, 0.0, 0.0])
    c = trimesh.creation.icosphere(subdivisions=1, radius=0.01)
    c.apply_translation([0.03, 0.04, 0.0])
    surf = L.BoneSurfaces.from_meshes({"a": (a.vertices, a.faces), "b": (b.vertices, b.faces),
                                       "c": (c.vertices, c.faces)}, spacing=2e-3)
    p = rng.uniform([-0.06, -0.05, -0.05], [0.14, 0.07, 0.05], size=(400, 3))
    R = np.stack([np.eye(3), trimesh.transformations.rotation_matrix(0.7, [0, 0, 1])[:3, :3], np.eye(3)])
    t = np.array([[0.0, 0.0, 0.0], [0.01, -0.02, 0.0], [0.0, 0.0, 0.01]])
    want = surf.distances(p, R, t).argmin(axis=1)
    assert min(np.mean(want == k) for k in range(3)) > 0.05  # every bone is nearest somewhere
    got = np.concatenate([surf.nearest(p[i:i + 2], R, t) for i in range(0, len(p), 2)])
    np.testing.assert_array_equal(got, want)
    assert len(surf._memo) == len(p) // 2
    first = surf.nearest(p[:1], R, t)
    first[:] = 1 - first
    np.testing.assert_array_equal(surf.nearest(p[:1], R, t), want[:1])
    # the same point under another pose is another question
    np.testing.assert_array_equal(surf.nearest(p[:3], R[::-1], t[::-1]),
                                  surf.distances(p[:3], R[::-1], t[::-1]).argmin(axis=1))
