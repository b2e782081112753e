"""Signed distance from points to bone surfaces with ``wp.Mesh`` queries.

``eval_signed_distance`` uses ``mesh_query_point_sign_winding_number``, which is robust to the
small holes and non-manifold edges of real bone meshes (the mesh must be built with
``support_winding_number=True``); distances are negative inside.
"""

from __future__ import annotations

import os

import numpy as np
import warp as wp

wp.set_module_options({"enable_backward": False})

__all__ = ["BoneSurface", "BoneVolume", "eval_signed_distance", "eval_signed_distance_normal", "eval_volume_distance",
           "project_out_frames", "signed_distance", "volume_distance"]


@wp.func
def _normal_signed(mesh: wp.uint64, p: wp.vec3, r: float, reach: float):
    """(found, signed distance, closest point) of ``p`` on a closed ``mesh`` within ``r``: the
    face-normal sign, and where that says "outside" by more than 3 mm (and no more than ``reach``:
    how deep the point can be, as far as the caller knows) the ray-cast sign instead.
    The face-normal sign can call a point near a long bone's medial axis "outside" (on the axis of
    a 16-sided capsule of radius 15 mm: +14.7 mm for -14.7); within 3 mm of the surface it agreed
    with the winding number at every one of a million random points on 15 real bones."""
    q = wp.mesh_query_point_sign_normal(mesh, p, r)
    if q.result:
        c = wp.mesh_eval_position(mesh, q.face, q.u, q.v)
        d = q.sign * wp.length(p - c)
        if d > 0.003 and d <= reach:
            qr = wp.mesh_query_point(mesh, p, r)
            if qr.result:
                d = qr.sign * wp.length(p - c)
        return True, d, c
    return False, r, p


@wp.func
def _query_signed(mesh: wp.uint64, winding: int, p: wp.vec3, r: float, reach: float):
    """(found, signed distance, closest point) of ``p`` on ``mesh`` within ``r``: the winding-number
    sign (``winding`` = 1) or :func:`_normal_signed` (0)."""
    if winding == 1:
        q = wp.mesh_query_point_sign_winding_number(mesh, p, r, 2.0, 0.5)
        if q.result:
            c = wp.mesh_eval_position(mesh, q.face, q.u, q.v)
            return True, q.sign * wp.length(p - c), c
        return False, r, p
    return _normal_signed(mesh, p, r, reach)


@wp.kernel
def eval_signed_distance(
    # Model:
    mesh: wp.uint64,
    max_dist: wp.array(dtype=float),
    # State in:
    points: wp.array(dtype=wp.vec3),
    # State out:
    dist_out: wp.array(dtype=float),
    closest_out: wp.array(dtype=wp.vec3),
):
    """d = sign * |p - closest(p)| [m]; negative inside (generalised winding number > 0.5). The
    surface is searched up to ``max_dist`` [m] (per point, or one value for all); ``max_dist``
    where no face is that close."""
    i = wp.tid()
    p = points[i]
    r = max_dist[i % max_dist.shape[0]]
    q = wp.mesh_query_point_sign_winding_number(mesh, p, r, 2.0, 0.5)
    if q.result:
        c = wp.mesh_eval_position(mesh, q.face, q.u, q.v)
        dist_out[i] = q.sign * wp.length(p - c)
        closest_out[i] = c
    else:
        dist_out[i] = r
        closest_out[i] = p


@wp.kernel
def eval_signed_distance_normal(
    # Model:
    mesh: wp.uint64,
    max_dist: wp.array(dtype=float),
    # State in:
    points: wp.array(dtype=wp.vec3),
    # State out:
    dist_out: wp.array(dtype=float),
    closest_out: wp.array(dtype=wp.vec3),
):
    """d = sign(n . (p - c)) * |p - c| [m] with c the closest surface point, n its face normal
    (re-checked by ray casts more than 3 mm outside: :func:`_normal_signed`); negative inside;
    ``max_dist`` where no face is within ``max_dist`` [m] (per point, or one value for all).
    Cheaper than the winding-number sign, exact only on a closed, consistently oriented mesh."""
    i = wp.tid()
    found, d, c = _normal_signed(mesh, points[i], max_dist[i % max_dist.shape[0]], 1.0e30)
    dist_out[i] = d
    closest_out[i] = c


@wp.func
def _outward(p: wp.vec3, c: wp.vec3, d: float):
    """Unit direction out of the bone at closest point ``c`` of ``p`` (signed distance ``d``):
    from the surface to the point outside, from the point to the surface inside."""
    u = p - c
    n = wp.length(u)
    if n > 1.0e-12:
        u = u / n
    else:
        u = wp.vec3(0.0)
    if d < 0.0:
        u = -u
    return u


@wp.kernel
def project_out_frames(
    # Model:
    meshes: wp.array(dtype=wp.uint64),
    winding: wp.array(dtype=int),
    deepest: wp.array(dtype=float),
    rotation: wp.array2d(dtype=wp.mat33),
    translation: wp.array2d(dtype=wp.vec3),
    margin: float,
    iterations: int,
    wedge_steps: int,
    search: float,
    skip: int,
    # State in/out:
    ref_local: wp.array2d(dtype=wp.vec3),
    ref_dist: wp.array2d(dtype=float),
    points: wp.array2d(dtype=wp.vec3),
    # State out:
    moved: wp.array2d(dtype=int),
    queries: wp.array(dtype=int),
):
    """Push one point (thread) out of every bone, frame after frame (``points`` (F, n) world [m];
    bone b's pose at frame f: x_world = rotation[f, b] x_local + translation[f, b]).

    Per frame, up to ``iterations`` passes over the bones in order: a point closer than ``margin``
    to bone b (or inside it) is moved onto its closest surface point plus ``margin`` outwards; a
    pass that moves nothing ends the frame; a point still moving after the last pass (in a gap
    between two bones, pushed from one into the other) then moves along the sum of every bone's
    push, half a step at a time, up to ``wedge_steps`` times (as ``geometry.clear_wedged``).

    A bone is queried only where it can matter: the distance is 1-Lipschitz, so a point that has
    moved (in the bone's frame) less than ``ref_dist - margin`` (> 0) from where it was last
    queried (``ref_local``, ``ref_dist``: carried frame to frame, kept per point and bone) is
    skipped exactly, and the others search no farther than max(move - ref_dist, margin)
    (``search`` > 0: that radius instead; ``skip`` = 0: query every point at every pass, the
    reference the skipping is tested against). ``deepest[b]``: a bound on how deep a point can be
    inside bone b, which limits the face-normal sign's second looks. ``moved[f, i]`` = 1 where
    frame f moved the point; ``queries[i]``: how many bone queries the point made. Each point is
    independent of the others (a projection moves only its own point), so one thread carries one
    point through every frame: one launch for a whole sweep."""
    i = wp.tid()
    nb = meshes.shape[0]
    count = int(0)
    for f in range(points.shape[0]):
        x = points[f, i]
        hit = int(0)
        unresolved = int(1)
        for it in range(iterations):
            now = int(0)
            for b in range(nb):
                R = rotation[f, b]
                local = wp.transpose(R) * (x - translation[f, b])
                dref = ref_dist[b, i]
                shift = wp.length(local - ref_local[b, i])
                # skipped only while provably clear by more than the margin (1 um of float32 slack):
                # a point that was inside or within the margin is asked again, though it has not moved
                if skip == 1 and shift + 1.0e-6 <= dref - margin:
                    continue
                r = search
                if r <= 0.0:
                    r = wp.min(wp.max(shift - dref, margin) + 1.0e-6, 0.05)
                # a point known outside by dref that moved by shift is at most (shift - dref) deep,
                # and no point is deeper in a bone than ``deepest``: an "outside by more" answer of
                # the face-normal sign needs no second look
                found, d, c = _query_signed(meshes[b], winding[b], local, r,
                                            wp.min(shift - dref + 1.0e-6, deepest[b]))
                count += 1
                ref_dist[b, i] = d  # the distance where the query was made (or the radius: a lower bound)
                ref_local[b, i] = local
                if found and d < margin - 1.0e-7:
                    x = R * (c + margin * _outward(local, c, d)) + translation[f, b]
                    now = 1
            if now == 0:
                unresolved = 0
                break
            hit = 1
        if unresolved == 1:
            # still pushed from bone to bone after every pass: the point is in a gap between two
            # bones (a tendon between patella and femur); move it along the sum of every bone's
            # push, half a step at a time, which takes it out of the gap sideways
            for k in range(wedge_steps):
                push = wp.vec3(0.0)
                for b in range(nb):
                    R = rotation[f, b]
                    local = wp.transpose(R) * (x - translation[f, b])
                    found, d, c = _query_signed(meshes[b], winding[b], local, 0.02, deepest[b])
                    count += 1
                    ref_dist[b, i] = -1.0  # moved after this query: ask again next frame
                    if found and d < margin - 1.0e-7:
                        push = push + R * ((margin - d) * _outward(local, c, d))
                if wp.length(push) == 0.0:
                    break
                x = x + 0.5 * push
        points[f, i] = x
        moved[f, i] = hit
    queries[i] = count


class BoneSurface:
    """A bone mesh on a Warp device, ready for signed-distance queries (positions in metres)."""

    def __init__(self, vertices: np.ndarray, faces: np.ndarray, device=None, winding: bool = True):
        self.device = wp.get_device(device)
        self.points = wp.array(np.asarray(vertices, np.float32), dtype=wp.vec3, device=self.device)
        self.indices = wp.array(np.asarray(faces, np.int32).reshape(-1), dtype=wp.int32, device=self.device)
        #: built for the winding-number sign (``winding=False``: the face-normal sign only, for a
        #: watertight bone; about half the build time, 0.04 against 0.07-0.10 s for an 85k-face bone)
        self.winding = bool(winding)
        self.mesh = wp.Mesh(points=self.points, indices=self.indices, support_winding_number=self.winding)
        #: [m] no point is deeper inside the bone than half its bounding box's smallest side (+1 mm)
        self.deepest = 0.5 * float(np.ptp(np.asarray(vertices, float), axis=0).min()) + 1e-3
        self._scratch = None  #: CPU query buffers (capacity, arrays, their numpy views, recorded launches)

    def scratch(self, n: int) -> dict:
        """Query buffers of at least ``n`` entries, kept between queries, with their numpy views and
        one recorded launch per sign kernel (a query on the CPU then costs no allocations and no
        argument packing: many small queries, as the kinematic rung makes, were mostly that)."""
        if self._scratch is None or self._scratch["cap"] < n:
            cap = max(n, 256, 2 * (self._scratch["cap"] if self._scratch else 0))
            d = self.device
            arrays = (wp.empty(cap, dtype=wp.vec3, device=d), wp.empty(cap, dtype=float, device=d),
                      wp.empty(cap, dtype=float, device=d), wp.empty(cap, dtype=wp.vec3, device=d))
            self._scratch = {"cap": cap, "arrays": arrays, "views": tuple(a.numpy() for a in arrays), "launch": {}}
        return self._scratch

    def launch(self, kernel, n: int) -> None:
        """Run ``kernel`` (points, radii -> distances, closest points) on the first ``n`` scratch
        entries from a launch recorded once per kernel and buffer set (CPU)."""
        sc = self.scratch(n)
        cmd = sc["launch"].get(kernel)
        if cmd is None:
            p, r, d, c = sc["arrays"]
            cmd = sc["launch"][kernel] = wp.launch(kernel, dim=n, inputs=[self.mesh.id, r, p], outputs=[d, c],
                                                   device=self.device, record_cmd=True)
        cmd.set_dim(n)
        cmd.launch()


def signed_distance(bone: BoneSurface, points: np.ndarray, max_dist=1.0, sign: str = "winding"):
    """Signed distance [m] and closest surface point of each point (n, 3); launcher of
    :func:`eval_signed_distance` (``sign="winding"``: robust to holes) and
    :func:`eval_signed_distance_normal` (``sign="normal"``: watertight meshes only, cheaper).
    ``max_dist`` [m]: how far the surface is searched, one value or one per point (a point with no
    face that close gets ``max_dist`` and itself as the closest point); a smaller search is cheaper."""
    kernels = {"winding": eval_signed_distance, "normal": eval_signed_distance_normal}
    if sign not in kernels:
        raise ValueError(f"sign must be one of {sorted(kernels)}, got {sign!r}")
    if sign == "winding" and not getattr(bone, "winding", True):
        raise ValueError("this BoneSurface was built without winding-number support (winding=False): "
                         "use sign='normal' (watertight bones) or build it with winding=True")
    pts = np.asarray(points, np.float32).reshape(-1, 3)
    n = len(pts)
    r = np.atleast_1d(np.asarray(max_dist, np.float32))
    if r.ndim != 1 or len(r) not in (1, n):
        raise ValueError(f"max_dist must be one value or one per point ({n}), got shape {r.shape}")
    if not n:
        return np.zeros(0), np.zeros((0, 3))
    if bone.device.is_cpu:  # the kept buffers, filled through their numpy views, and a recorded launch
        vp, vr, vd, vc = bone.scratch(n)["views"]
        vp[:n] = pts
        vr[:n] = r  # one value or one per point
        bone.launch(kernels[sign], n)
        return vd[:n].astype(np.float64), vc[:n].astype(np.float64)
    p = wp.array(pts, dtype=wp.vec3, device=bone.device)
    rb = wp.array(r, dtype=float, device=bone.device)
    d = wp.empty(n, dtype=float, device=bone.device)
    c = wp.empty(n, dtype=wp.vec3, device=bone.device)
    wp.launch(kernels[sign], dim=n, inputs=[bone.mesh.id, rb, p], outputs=[d, c], device=bone.device)
    return d.numpy()[:n].astype(np.float64), c.numpy()[:n].astype(np.float64)


@wp.kernel
def eval_volume_distance(
    # Model:
    volume: wp.uint64,
    # State in:
    points: wp.array(dtype=wp.vec3),
    # State out:
    dist_out: wp.array(dtype=float),
    normal_out: wp.array(dtype=wp.vec3),
):
    """d = trilinear sample of a sampled SDF grid (``wp.Volume``) [m], with its gradient."""
    i = wp.tid()
    uvw = wp.volume_world_to_index(volume, points[i])
    g = wp.vec3(0.0, 0.0, 0.0)
    d = wp.volume_sample_grad_f(volume, uvw, wp.Volume.LINEAR, g)
    dist_out[i] = d
    normal_out[i] = wp.normalize(g)


class BoneVolume:
    """A bone's signed distance sampled on a regular grid (``wp.Volume``) around its mesh.

    The grid covers the bone's bounding box plus ``pad`` [m] at ``voxel`` [m] spacing; values are
    exact signed distances (winding-number sign) at the grid points, trilinear in between.
    """

    def __init__(self, vertices: np.ndarray, faces: np.ndarray, voxel: float = 1e-3, pad: float = 0.01,
                 device=None):
        self.device = wp.get_device(device)
        surf = BoneSurface(vertices, faces, device=self.device)
        lo = np.asarray(vertices).min(axis=0) - pad
        hi = np.asarray(vertices).max(axis=0) + pad
        n = np.ceil((hi - lo) / voxel).astype(int) + 1
        axes = [lo[k] + voxel * np.arange(n[k]) for k in range(3)]
        grid = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
        d, _ = signed_distance(surf, grid, max_dist=float(np.linalg.norm(hi - lo)))
        self.shape = tuple(int(x) for x in n)
        self.voxel = float(voxel)
        self.volume = wp.Volume.load_from_numpy(d.reshape(self.shape).astype(np.float32), min_world=tuple(lo),
                                                voxel_size=float(voxel), bg_value=float(pad), device=self.device)


def volume_distance(bone: BoneVolume, points: np.ndarray):
    """Sampled signed distance [m] and unit gradient of each point; launcher of
    :func:`eval_volume_distance`."""
    p = wp.array(np.asarray(points, np.float32), dtype=wp.vec3, device=bone.device)
    d = wp.empty(len(p), dtype=float, device=bone.device)
    n = wp.empty(len(p), dtype=wp.vec3, device=bone.device)
    wp.launch(eval_volume_distance, dim=len(p), inputs=[bone.volume.id, p], outputs=[d, n], device=bone.device)
    return d.numpy().astype(np.float64), n.numpy().astype(np.float64)


# ----------------------------------------------------------------------------- narrow-band SDF


@wp.kernel
def eval_fill_narrow_band(
    # Model:
    mesh: wp.uint64,
    watertight: int,
    band: float,
    # State in:
    voxels: wp.array(dtype=wp.vec3i),
    # Out:
    volume_out: wp.uint64,
):
    """Each active voxel of a sparse grid gets the exact signed distance of its centre to the mesh
    [m] (normal sign if watertight, winding number otherwise), clamped to [-band, band]."""
    t = wp.tid()
    ijk = voxels[t]
    p = wp.volume_index_to_world(volume_out, wp.vec3(float(ijk[0]), float(ijk[1]), float(ijk[2])))
    d = band
    if watertight != 0:
        q = wp.mesh_query_point_sign_normal(mesh, p, band)
        if q.result:
            d = q.sign * wp.length(p - wp.mesh_eval_position(mesh, q.face, q.u, q.v))
    else:
        qw = wp.mesh_query_point_sign_winding_number(mesh, p, band, 2.0, 0.5)
        if qw.result:
            d = qw.sign * wp.length(p - wp.mesh_eval_position(mesh, qw.face, qw.u, qw.v))
    wp.volume_store_f(volume_out, ijk[0], ijk[1], ijk[2], wp.clamp(d, -band, band))


class BoneSDF:
    """A bone's signed distance sampled on a sparse grid (``wp.Volume``) only where contacts can
    happen: within ``band`` [m] of the surface and inside the box ``region = (lo, hi)`` (bone frame,
    the reach of the muscles that touch it), at ``voxel`` [m] spacing; trilinear in between.
    Exact values (mesh queries) at the voxels; elsewhere the background value ``band`` (outside).

    Built once and cached on disk (:meth:`cached`) keyed by the mesh, voxel, band and region.
    """

    def __init__(self, volume, voxel: float, band: float, voxels: int, build_s: float = 0.0):
        self.volume = volume
        self.voxel = float(voxel)
        self.band = float(band)
        self.voxel_count = int(voxels)
        self.build_s = float(build_s)

    @classmethod
    def build(cls, vertices, faces, voxel: float = 5e-4, band: float = 6e-3, region=None, watertight=None,
              device=None) -> "BoneSDF":
        import time

        import trimesh

        t0 = time.perf_counter()
        device = wp.get_device(device)
        v = np.asarray(vertices, float)
        f = np.asarray(faces, np.int64)
        tm = trimesh.Trimesh(v, f, process=False)
        if watertight is None:
            watertight = bool(tm.is_watertight)
        # surface samples no farther apart than a tile's half (4 voxels), then pushed along the
        # normals through the band: every tile within ``band`` of the surface is allocated
        vsub, fsub = trimesh.remesh.subdivide_to_size(v, f, max_edge=4.0 * voxel, max_iter=12)
        sub = trimesh.Trimesh(vsub, fsub, process=False)
        base = sub.vertices
        nrm = sub.vertex_normals
        if region is not None:
            lo, hi = (np.asarray(region[0], float) - band, np.asarray(region[1], float) + band)
            keep = np.all((base >= lo) & (base <= hi), axis=1)
            base, nrm = base[keep], nrm[keep]
        tile = 8.0 * voxel
        steps = np.arange(-band, band + 1e-12, 0.5 * tile)
        cloud = (base[None, :, :] + steps[:, None, None] * nrm[None, :, :]).reshape(-1, 3)
        cloud = np.unique(np.floor(cloud / tile).astype(np.int64), axis=0) * tile + 0.5 * tile
        if not len(cloud):
            # no surface within the band of the region: one tile (its exact, clamped values say "far")
            centre = 0.5 * (lo + hi) if region is not None else v.mean(axis=0)
            cloud = (np.floor(centre / tile) * tile + 0.5 * tile)[None]
        points = wp.array(cloud.astype(np.float32), dtype=wp.vec3, device=device)
        vol = wp.Volume.allocate_by_tiles(points, voxel_size=float(voxel), bg_value=float(band), device=device)
        vox = vol.get_voxels()
        if vox.dtype != wp.vec3i:  # (n, 3) int32
            vox = wp.array(vox.numpy().reshape(-1, 3).astype(np.int32), dtype=wp.vec3i, device=device)
        mesh = BoneSurface(v, f, device=device)
        wp.launch(eval_fill_narrow_band, dim=vox.shape[0],
                  inputs=[mesh.mesh.id, int(bool(watertight)), float(band), vox, vol.id], device=device)
        wp.synchronize_device(device)
        return cls(vol, voxel, band, vox.shape[0], time.perf_counter() - t0)

    @classmethod
    def cached(cls, vertices, faces, cache_dir=None, voxel: float = 5e-4, band: float = 6e-3, region=None,
               watertight=None, device=None) -> "BoneSDF":
        """:meth:`build`, or the NanoVDB file of an identical earlier build in ``cache_dir``."""
        import hashlib
        from pathlib import Path

        if cache_dir is None:
            return cls.build(vertices, faces, voxel, band, region, watertight, device)
        h = hashlib.sha1()
        h.update(np.ascontiguousarray(np.asarray(vertices, np.float64)).tobytes())
        h.update(np.ascontiguousarray(np.asarray(faces, np.int64)).tobytes())
        h.update(repr((round(voxel, 9), round(band, 9), watertight,
                       None if region is None else np.round(np.asarray(region, float), 5).tolist())).encode())
        path = Path(cache_dir) / f"bone_sdf_{h.hexdigest()[:20]}.nvdb"
        device = wp.get_device(device)
        if path.is_file():
            try:
                with open(path, "rb") as fh:
                    vol = wp.Volume.load_from_nvdb(fh, device=device)
                return cls(vol, voxel, band, vol.get_voxel_count())
            except Exception:  # a damaged or truncated file: build it again (and replace it)
                pass
        out = cls.build(vertices, faces, voxel, band, region, watertight, device)
        path.parent.mkdir(parents=True, exist_ok=True)
        # a name of this process's own: worker processes sharing the cache may build the same bone
        # at once, and each renames only its own complete file into place
        tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
        out.volume.save_to_nvdb(str(tmp))
        os.replace(tmp, path)
        return out
