"""End-to-end preprocessing on analytic shapes, the cache, and bad input."""

import numpy as np
import pytest
import trimesh

from warpmuscle.errors import AttachmentError, ParameterError
from warpmuscle.preprocess import PreprocessParams, load_preprocessed, preprocess, preprocess_ids, save_preprocessed


def _inside_mesh(mesh, pts):
    return trimesh.Trimesh(mesh.vertices, mesh.faces, process=False).contains(pts)


def test_capsule_fibres_are_inside_and_centred(capsule_mesh, capsule_areas):
    """On a capsule every fibre point lies inside its contour and the mesh, and the centroid of the
    fibres (and the template centre) lies on the axis."""
    res = preprocess_ids(capsule_mesh, *capsule_areas, PreprocessParams(n_fibres=64, n_slices=12))
    assert not res.outside.any()
    assert _inside_mesh(capsule_mesh, res.fibre_nodes.reshape(-1, 3)).all()
    centroid = res.fibre_nodes.mean(axis=1)
    np.testing.assert_allclose(centroid[:, :2], 0, atol=2e-4)  # 2% of the radius
    np.testing.assert_allclose(res.template_centre()[:, :2], 0, atol=2e-4)
    # slices advance from origin (bottom) to insertion (top)
    assert (np.diff(centroid[:, 2]) > 0).all()
    # fibre points of one fibre stay on one side: fibres do not twist around the axis
    ang = np.arctan2(res.fibre_nodes[1:-1, :, 1], res.fibre_nodes[1:-1, :, 0])
    outer = res.network.node_depth == 0
    spread = np.abs(np.angle(np.exp(1j * (ang[:, outer] - ang[:1, outer])))).max()
    assert spread < np.deg2rad(10)


def test_bent_tube_end_to_end(bent_mesh, bent_areas):
    """On a torus segment: no interior extrema, closed ordered contours, every fibre point inside."""
    res = preprocess_ids(bent_mesh, *bent_areas, PreprocessParams(n_fibres=49, n_slices=15))
    assert len(res.field.interior_extrema) == 0
    assert not res.outside.any()
    assert _inside_mesh(bent_mesh, res.fibre_nodes.reshape(-1, 3)).all()
    ang = np.arctan2(res.fibre_nodes.mean(axis=1)[:, 1], res.fibre_nodes.mean(axis=1)[:, 0])
    assert (np.diff(ang) > 0).all()
    # the centroid path follows the arc's centre line (radius 6 cm) within 2 mm
    r = np.linalg.norm(res.fibre_nodes.mean(axis=1)[1:-1, :2], axis=1)
    np.testing.assert_allclose(r, 0.06, atol=2e-3)


def test_fanned_template_runs_and_converges(capsule_mesh, capsule_areas):
    """The fanned template morphs into the capsule and narrows towards the insertion."""
    res = preprocess_ids(capsule_mesh, *capsule_areas, PreprocessParams(n_fibres=36, template="fanned"))
    assert not res.outside.any()
    spread = np.linalg.norm(res.fibre_nodes - res.fibre_nodes.mean(axis=1, keepdims=True), axis=2).mean(axis=1)
    assert spread[-2] < 0.8 * spread[1]


def test_cache_round_trip_is_identical(tmp_path, capsule_mesh, capsule_areas):
    """Saving and loading gives identical arrays; a second run with a cache folder loads instead of
    recomputing; a changed parameter recomputes."""
    params = PreprocessParams(n_fibres=25, n_slices=8)
    res = preprocess_ids(capsule_mesh, *capsule_areas, params, cache_dir=tmp_path)
    assert not res.from_cache
    path = tmp_path / "copy.h5"
    save_preprocessed(res, path)
    back = load_preprocessed(path)
    for name in ("fibre_nodes", "contour_points", "contour_vertex_ids", "contour_vertex_weights",
                 "contour_template_points", "contour_corners", "centre_weights", "outside",
                 "slice_values", "slice_normals", "origin", "insertion"):
        np.testing.assert_array_equal(getattr(back, name), getattr(res, name), err_msg=name)
    np.testing.assert_array_equal(back.field.values, res.field.values)
    for name in ("nodes", "springs", "spring_rest", "spring_stiffness", "spring_kind", "mesh_springs",
                 "mesh_spring_rest", "mesh_spring_stiffness", "node_depth"):
        np.testing.assert_array_equal(getattr(back.network, name), getattr(res.network, name), err_msg=name)
    np.testing.assert_array_equal(back.mesh.vertices, capsule_mesh.vertices)
    assert back.params == params and back.key == res.key
    again = preprocess_ids(capsule_mesh, *capsule_areas, params, cache_dir=tmp_path)
    assert again.from_cache
    np.testing.assert_array_equal(again.fibre_nodes, res.fibre_nodes)
    other = preprocess_ids(capsule_mesh, *capsule_areas, params.replace(k_mesh=0.5), cache_dir=tmp_path)
    assert not other.from_cache and other.key != res.key
    assert len(list(tmp_path.glob("capsule-*.h5"))) == 2


def test_cache_misses_when_the_preprocessing_code_changes(tmp_path, capsule_mesh, capsule_areas, monkeypatch):
    """A cached result is reused only under the code that computed it: with the preprocessing's
    source digest changed (as an edit of the contours would) the same inputs recompute; back under
    the first digest the first file is read again. The digest follows the subpackage's sources."""
    from warpmuscle.preprocess import cache

    params = PreprocessParams(n_fibres=16, n_slices=6)
    first = preprocess_ids(capsule_mesh, *capsule_areas, params, cache_dir=tmp_path)
    version = cache.preprocess_version()
    assert len(version) == 12
    monkeypatch.setattr(cache, "preprocess_version", lambda: "edited-code")
    edited = preprocess_ids(capsule_mesh, *capsule_areas, params, cache_dir=tmp_path)
    assert not edited.from_cache and edited.key != first.key
    monkeypatch.setattr(cache, "preprocess_version", lambda: version)
    assert preprocess_ids(capsule_mesh, *capsule_areas, params, cache_dir=tmp_path).from_cache


def test_the_same_input_gives_the_same_output(capsule_mesh, capsule_areas):
    """Preprocessing is deterministic."""
    a = preprocess_ids(capsule_mesh, *capsule_areas, PreprocessParams(n_fibres=16, n_slices=6))
    b = preprocess_ids(capsule_mesh, *capsule_areas, PreprocessParams(n_fibres=16, n_slices=6))
    np.testing.assert_array_equal(a.fibre_nodes, b.fibre_nodes)
    np.testing.assert_array_equal(a.network.mesh_springs, b.network.mesh_springs)


def test_bad_attachments_give_clear_errors(capsule_mesh):
    """Empty origin, origin == insertion and overlapping areas name the muscle and the problem."""
    far = {"point": [1.0, 1.0, 1.0], "radius": 0.001}
    top = {"end": "max", "distance": 0.01}
    bottom = {"end": "min", "distance": 0.01}
    with pytest.raises(AttachmentError, match="muscle 'capsule', origin: .* matches no vertex"):
        preprocess(capsule_mesh, far, top)
    with pytest.raises(AttachmentError, match="are the same vertex set"):
        preprocess(capsule_mesh, top, top)
    with pytest.raises(AttachmentError, match="share"):
        preprocess(capsule_mesh, {"end": "min", "distance": 0.115}, top)
    with pytest.raises(AttachmentError, match="outside 0.."):
        preprocess(capsule_mesh, {"ids": [10 ** 6]}, top)
    with pytest.raises(AttachmentError, match="exactly one of"):
        preprocess(capsule_mesh, {"ids": [1], "end": "min"}, bottom)


def test_attachment_rules_select_the_expected_vertices(capsule_mesh):
    """point, end and bone rules select vertices by distance; units are converted."""
    from warpmuscle.geometry import capsule
    from warpmuscle.preprocess import clean_mesh, select_vertices

    v = capsule_mesh.vertices
    ids = select_vertices(capsule_mesh, {"point": [0, 0, 60], "radius": 5, "units": "mm"})
    np.testing.assert_array_equal(ids, np.flatnonzero(np.linalg.norm(v - [0, 0, 0.06], axis=1) <= 0.005))
    ids = select_vertices(capsule_mesh, {"end": "min", "distance": 0.01, "axis": [0, 0, 1]})
    np.testing.assert_array_equal(ids, np.flatnonzero(v[:, 2] <= v[:, 2].min() + 0.01))
    # a "bone": a large flat box under the capsule, its top at z = -0.058
    bv, bf = capsule(length=0.001, radius=0.05, n_around=16, n_along=1)
    bone = clean_mesh(bv - [0, 0, 0.058 + 0.05 + 0.0005], bf, units="m", name="bone")
    ids = select_vertices(capsule_mesh, {"bone": bone, "distance": 0.004})
    assert len(ids) and (v[ids, 2] < -0.05).all()


def test_unknown_and_invalid_parameters():
    """Unknown names suggest the nearest; invalid values are refused."""
    with pytest.raises(ParameterError, match="did you mean 'n_fibres'"):
        PreprocessParams.from_dict({"n_fibers": 10})
    with pytest.raises(ParameterError, match="n_slices"):
        PreprocessParams(n_slices=1)
    with pytest.raises(ParameterError, match="did you mean 'first_mode'.*known: first_mode, support"):
        PreprocessParams.from_dict({"contour_start": "first_mod"})
    with pytest.raises(ParameterError, match="must be an integer"):
        PreprocessParams.from_dict({"n_fibres": "many"})
    for loose in (16.5, True, "16.5"):  # no silent rounding, no bool read as a number
        with pytest.raises(ParameterError, match="'n_fibres' must be an integer"):
            PreprocessParams.from_dict({"n_fibres": loose})
    with pytest.raises(ParameterError, match="'all_loops' must be true or false"):
        PreprocessParams.from_dict({"all_loops": 1})
    assert PreprocessParams.from_dict({"n_fibres": "25", "k_mesh": "0.5", "all_loops": "no"}) == \
        PreprocessParams(n_fibres=25, k_mesh=0.5, all_loops=False)
    with pytest.raises(ParameterError, match="GiB to preprocess"):
        PreprocessParams(n_fibres=100_000_000).check_memory()


def test_slices_through_moves_the_nearest_inner_slice_to_each_value():
    """A value becomes the slice nearest it (values sharing a slice: their mean); the end slices
    (attachment outlines) and values beyond the second or second-last slice leave the slices as
    they are."""
    from warpmuscle.preprocess import slices_through

    s = np.linspace(1.0, 2.0, 11)
    np.testing.assert_allclose(slices_through(s, [1.33]), np.r_[s[:3], 1.33, s[4:]])
    np.testing.assert_allclose(slices_through(s, [1.32, 1.28]), np.r_[s[:3], 1.30, s[4:]])
    np.testing.assert_allclose(slices_through(s, [1.02, 1.99, 0.5, 3.0]), s)  # nearest the end slices / outside
    out = slices_through(s, [1.34, 1.46])
    assert np.all(np.diff(out) > 0) and 1.34 in out and 1.46 in out


def test_preprocess_puts_a_slice_through_each_group_and_keys_the_cache_by_them(tmp_path, capsule_mesh, capsule_areas):
    """``slice_through``: a slice passes through the mean field value of each vertex group; the
    cache keeps muscles with and without groups apart; an empty group or a bad id is refused by name."""
    o, i = capsule_areas
    p = PreprocessParams(n_fibres=9, n_slices=8)
    plain = preprocess_ids(capsule_mesh, o, i, p, cache_dir=tmp_path)
    z = capsule_mesh.vertices[:, 2]
    group = np.argsort(np.abs(z - (z.min() + 0.37 * np.ptp(z))))[:12]
    held = preprocess_ids(capsule_mesh, o, i, p, cache_dir=tmp_path, slice_through=[group])
    u = held.field.values[group].mean()
    assert np.isclose(held.slice_values, u, rtol=0, atol=1e-12).sum() == 1
    assert not np.isclose(plain.slice_values, u, rtol=0, atol=1e-6).any()
    assert held.key != plain.key and not held.from_cache
    assert preprocess_ids(capsule_mesh, o, i, p, cache_dir=tmp_path).from_cache
    assert preprocess_ids(capsule_mesh, o, i, p, cache_dir=tmp_path, slice_through=[group]).from_cache
    name = capsule_mesh.name
    with pytest.raises(AttachmentError, match=f"{name}: a slice_through group holds no vertex id"):
        preprocess_ids(capsule_mesh, o, i, p, slice_through=[[]])
    with pytest.raises(AttachmentError, match=f"{name}: slice_through vertex id"):
        preprocess_ids(capsule_mesh, o, i, p, slice_through=[[10 ** 6]])
