"""kernels/sdf.py against analytic signed distances: a sphere and a box, inside and outside."""

import numpy as np
import pytest
import trimesh

import warpmuscle.kernels  # noqa: F401  (quiet Warp)
from warpmuscle.kernels.sdf import BoneSurface, BoneVolume, signed_distance, volume_distance

R = 0.05  #: sphere radius [m]
H = 0.04  #: box half extent [m]


def _box_sdf(p, h):
    """Exact signed distance of an axis-aligned box of half extent h (negative inside)."""
    q = np.abs(p) - h
    outside = np.linalg.norm(np.maximum(q, 0.0), axis=1)
    inside = np.minimum(q.max(axis=1), 0.0)
    return outside + inside


def _points(n, lo, hi, seed):
    return np.random.default_rng(seed).uniform(lo, hi, size=(n, 3))


@pytest.mark.parametrize("sign", ["winding", "normal"])
def test_sphere_distance_and_sign(sign):
    """Points inside and outside an icosphere: d = |p| - R to the facets' sagitta (< 0.1 mm at
    subdivision 4), negative exactly inside, and the closest point lies on the sphere."""
    tm = trimesh.creation.icosphere(subdivisions=4, radius=R)
    edge = float(tm.edges_unique_length.max())
    sagitta = edge ** 2 / (8 * R) * 1.5
    p = _points(400, -2 * R, 2 * R, 0)
    r = np.linalg.norm(p, axis=1)
    p = p[np.abs(r - R) > 2 * sagitta]  # leave out the facets' own thickness
    d, c = signed_distance(BoneSurface(tm.vertices, tm.faces), p, max_dist=1.0, sign=sign)
    np.testing.assert_allclose(d, np.linalg.norm(p, axis=1) - R, atol=sagitta)
    np.testing.assert_array_equal(d < 0, np.linalg.norm(p, axis=1) < R)
    np.testing.assert_allclose(np.linalg.norm(c, axis=1), R, atol=sagitta)


@pytest.mark.parametrize("sign", ["winding", "normal"])
def test_box_distance_and_sign_including_edges_and_corners(sign):
    """Points around a box (faces, edges and corners nearest): d equals the exact box SDF to float32
    round-off, inside negative, outside positive."""
    tm = trimesh.creation.box(extents=(2 * H, 2 * H, 2 * H))
    p = _points(400, -2 * H, 2 * H, 1)
    want = _box_sdf(p, H)
    p, want = p[np.abs(want) > 1e-5], want[np.abs(want) > 1e-5]
    d, _ = signed_distance(BoneSurface(tm.vertices, tm.faces), p, max_dist=1.0, sign=sign)
    np.testing.assert_allclose(d, want, atol=1e-6)
    assert (d < 0).sum() > 20 and (d > 0).sum() > 20


def test_a_surface_built_without_winding_data_gives_the_same_normal_sign_and_refuses_the_winding_one():
    """``BoneSurface(..., winding=False)`` (what the kinematic rung builds for a watertight bone:
    half the build time) answers the face-normal query exactly as the full build does; asking it
    for the winding-number sign is refused by name instead of reading data that was never built."""
    tm = trimesh.creation.icosphere(subdivisions=3, radius=R)
    p = _points(200, -2 * R, 2 * R, 2)
    full, lean = BoneSurface(tm.vertices, tm.faces), BoneSurface(tm.vertices, tm.faces, winding=False)
    for a, b in zip(signed_distance(full, p, 1.0, sign="normal"), signed_distance(lean, p, 1.0, sign="normal")):
        np.testing.assert_array_equal(a, b)
    with pytest.raises(ValueError, match="without winding-number support"):
        signed_distance(lean, p, 1.0, sign="winding")


def test_points_beyond_max_dist_report_max_dist():
    """A point farther than ``max_dist`` from the surface gets ``max_dist`` (the search gave up)."""
    tm = trimesh.creation.box(extents=(2 * H, 2 * H, 2 * H))
    d, c = signed_distance(BoneSurface(tm.vertices, tm.faces), np.array([[1.0, 0, 0], [H + 0.001, 0, 0]]),
                           max_dist=0.01)
    np.testing.assert_allclose(d, [0.01, 0.001], atol=1e-6)
    np.testing.assert_allclose(c[0], [1.0, 0, 0])


@pytest.mark.parametrize("shape", ["sphere", "box"])
def test_sampled_volume_matches_the_analytic_distance(shape):
    """The sampled SDF grid (1 mm voxels) matches the analytic distance within 0.5 mm near the surface
    (trilinear between exact samples), with the right sign away from it and a unit gradient along
    the outward normal."""
    if shape == "sphere":
        tm = trimesh.creation.icosphere(subdivisions=4, radius=R)
        p = _points(300, -1.2 * R, 1.2 * R, 2)
        want = np.linalg.norm(p, axis=1) - R
        normal = p / np.linalg.norm(p, axis=1, keepdims=True)
    else:
        tm = trimesh.creation.box(extents=(2 * H, 2 * H, 2 * H))
        p = _points(300, -1.2 * H, 1.2 * H, 3)
        want = _box_sdf(p, H)
        normal = None
    vol = BoneVolume(tm.vertices, tm.faces, voxel=1e-3, pad=0.01)
    d, n = volume_distance(vol, p)
    near = np.abs(want) < 0.005
    assert near.sum() > 20
    np.testing.assert_allclose(d[near], want[near], atol=5e-4)
    away = np.abs(want) > 1e-3
    np.testing.assert_array_equal(d[away] < 0, want[away] < 0)
    np.testing.assert_allclose(np.linalg.norm(n, axis=1), 1.0, atol=1e-4)
    if normal is not None:
        ok = near & (np.linalg.norm(p, axis=1) > 0.2 * R)
        assert (np.einsum("ij,ij->i", n[ok], normal[ok]) > 0.95).all()


def test_narrow_band_sdf_is_exact_near_the_surface_and_reloads_from_its_cache(tmp_path):
    """The narrow-band SDF (0.5 mm voxels, 3 mm band) of an icosphere is within 0.02 mm of the
    exact mesh distance up to 2 mm from the surface, holds the background (outside) value beyond
    the band, and a second request loads the identical grid from the disk cache."""
    from warpmuscle.kernels.sdf import BoneSDF

    tm = trimesh.creation.icosphere(subdivisions=3, radius=0.02)
    region = (np.array([0.0, -0.03, -0.03]), np.array([0.03, 0.03, 0.03]))  # the +x half only
    a = BoneSDF.cached(tm.vertices, tm.faces, tmp_path, voxel=5e-4, band=3e-3, region=region)
    assert len(list(tmp_path.glob("*.nvdb"))) == 1
    b = BoneSDF.cached(tm.vertices, tm.faces, tmp_path, voxel=5e-4, band=3e-3, region=region)
    rng = np.random.default_rng(4)
    dirs = rng.normal(size=(500, 3))
    dirs[:, 0] = np.abs(dirs[:, 0]) + 0.3
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    p = dirs * rng.uniform(0.018, 0.022, (500, 1))

    class _V:
        device = a.volume.device

    va, vb = _V(), _V()
    va.volume, vb.volume = a.volume, b.volume
    da, _ = volume_distance(va, p)
    db, _ = volume_distance(vb, p)
    exact, _ = signed_distance(BoneSurface(tm.vertices, tm.faces), p, max_dist=1.0)
    np.testing.assert_allclose(da, exact, atol=2e-5)
    np.testing.assert_array_equal(da, db)
    far, _ = volume_distance(va, np.array([[0.0, 0.0, 0.03], [-0.02, 0.0, 0.0]]))  # beyond the band / region
    np.testing.assert_allclose(far, 3e-3)


def test_a_region_that_meets_no_surface_gives_a_far_sdf_not_an_error():
    """A muscle whose reach box holds none of a bone's surface (bp3d_leg's inferior gemellus alone
    crashed `bench ladder` with "Failed to create volume"): the SDF is built, and everywhere in the
    region it says "farther than the band"."""
    from warpmuscle.kernels.sdf import BoneSDF

    tm = trimesh.creation.icosphere(subdivisions=2, radius=0.02)
    region = (np.array([0.1, 0.1, 0.1]), np.array([0.12, 0.12, 0.12]))  # 8 cm from the sphere
    sdf = BoneSDF.build(tm.vertices, tm.faces, voxel=5e-4, band=3e-3, region=region)

    class _V:
        device = sdf.volume.device
        volume = sdf.volume

    p = np.random.default_rng(0).uniform(0.1, 0.12, (50, 3))
    d, _ = volume_distance(_V(), p)
    assert (d >= 3e-3 - 1e-9).all()


def _build_cached(folder):
    import trimesh as tr

    from warpmuscle.kernels.sdf import BoneSDF

    tm = tr.creation.icosphere(subdivisions=3, radius=0.02)
    return int(BoneSDF.cached(tm.vertices, tm.faces, folder, voxel=5e-4, band=3e-3).voxel_count)


def test_sdf_cache_is_safe_for_processes_building_the_same_bone_and_rebuilds_a_damaged_file(tmp_path):
    """Worker processes sharing the cache may build the same bone at once (bp3d_knee's two sweeps
    crashed on a shared temporary name): four processes at once all succeed with the same grid and
    leave one file, no temporary; a damaged cache file is built again and replaced."""
    import multiprocessing as mp

    ctx = mp.get_context("spawn")
    with ctx.Pool(4) as pool:
        voxels = pool.map(_build_cached, [str(tmp_path)] * 4)
    assert len(set(voxels)) == 1 and voxels[0] > 0
    assert len(list(tmp_path.glob("*.nvdb"))) == 1 and not list(tmp_path.glob(".*.tmp"))
    (path,) = tmp_path.glob("*.nvdb")
    path.write_bytes(b"not a NanoVDB grid")
    assert _build_cached(str(tmp_path)) == voxels[0]
    assert path.stat().st_size > 100


def test_a_search_radius_per_point_and_kept_buffers():
    """A per-point search radius finds the surface where it is that close and reports the radius
    (and the point itself) where it is not; queries of growing and shrinking sizes through the
    surface's kept buffers give exactly what a fresh surface gives, and the returned arrays are the
    caller's own (a later query does not change them)."""
    tm = trimesh.creation.icosphere(subdivisions=3, radius=R)
    surf = BoneSurface(tm.vertices, tm.faces)
    p = _points(300, -2 * R, 2 * R, 3)
    full, _ = signed_distance(BoneSurface(tm.vertices, tm.faces), p, max_dist=1.0, sign="normal")
    gap = np.abs(full)  # the mesh's own distance
    radius = np.where(np.arange(len(p)) % 2 == 0, gap + 0.01, 0.5 * gap)
    d, c = signed_distance(surf, p, max_dist=radius, sign="normal")
    near = radius > gap
    np.testing.assert_array_equal(d[near], full[near])
    np.testing.assert_allclose(d[~near], radius[~near], rtol=1e-6)
    np.testing.assert_allclose(c[~near], p[~near], atol=1e-7)
    kept = d.copy()
    for n in (1000, 7, 300):  # grows the buffers, then uses a part of them
        q = _points(n, -2 * R, 2 * R, n)
        got = signed_distance(surf, q, max_dist=0.2, sign="winding")
        want = signed_distance(BoneSurface(tm.vertices, tm.faces), q, max_dist=0.2, sign="winding")
        for a, b in zip(got, want):
            np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(d, kept)
    assert signed_distance(surf, np.zeros((0, 3)))[0].shape == (0,)
    with pytest.raises(ValueError, match="max_dist"):
        signed_distance(surf, p, max_dist=np.ones(3))


def test_normal_sign_is_right_on_a_long_bones_axis():
    """Warp's face-normal sign calls a point on the axis of a closed cylinder-like mesh "outside"
    (every face equally near); the normal-sign query asks such answers (over 3 mm outside) again
    with the ray-cast sign, so it agrees with the winding number inside and out."""
    from warpmuscle.geometry import capsule

    v, f = capsule(length=200.0, radius=15.0, n_around=16, n_along=20)
    v = v * 1e-3
    p = np.array([[0.0, 0.0, 0.0], [0.0, 0.0, 0.05], [1e-4, 0.0, 0.0], [0.005, 0.0, 0.02], [0.03, 0.0, 0.0],
                  [0.0, 0.0, 0.13]])
    dn, _ = signed_distance(BoneSurface(v, f, winding=False), p, max_dist=0.05, sign="normal")
    dw, _ = signed_distance(BoneSurface(v, f), p, max_dist=0.05, sign="winding")
    np.testing.assert_allclose(dn, dw, atol=1e-7)
    assert (dn[:4] < -0.009).all() and (dn[4:] > 0.0).all()
