"""Bone collision queries: wp.Mesh (exact, BVH) against a sampled wp.Volume SDF, speed and accuracy.

Run:  python benchmarks/benchmark_collision.py [--voxel 0.001] [--points 20000]
      python benchmarks/benchmark_collision.py --moment-arms [--scene lower_limb --muscles psoas_r]

Part 3 (``--moment-arms``): the same `warpmuscle run` with ``sweep.collision = "mesh"`` (exact
queries) and ``"sdf"`` (the default narrow-band SDF), their moment arms compared (target: within
0.05 cm), with the wall time of each.

For the MyoSuite femur and pelvis (and the LHDL femur when ../shared/data is present), query
points in a 1 cm band around the surface: time per query for the mesh's normal-sign query
(watertight bones), the mesh's winding-number query (robust to holes) and the sampled volume, and
the volume's distance error against the exact mesh distance. Side by side in one run.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
import warp as wp

import warpmuscle.kernels  # noqa: F401
from warpmuscle.kernels.sdf import BoneSurface, BoneVolume, signed_distance, volume_distance

wp.set_module_options({"enable_backward": False})


@wp.kernel
def _query_normal(mesh: wp.uint64, band: float, points: wp.array(dtype=wp.vec3), out: wp.array(dtype=float)):
    i = wp.tid()
    q = wp.mesh_query_point_sign_normal(mesh, points[i], band)
    if q.result:
        out[i] = q.sign * wp.length(points[i] - wp.mesh_eval_position(mesh, q.face, q.u, q.v))
    else:
        out[i] = band


@wp.kernel
def _query_winding(mesh: wp.uint64, band: float, points: wp.array(dtype=wp.vec3), out: wp.array(dtype=float)):
    i = wp.tid()
    q = wp.mesh_query_point_sign_winding_number(mesh, points[i], band, 2.0, 0.5)
    if q.result:
        out[i] = q.sign * wp.length(points[i] - wp.mesh_eval_position(mesh, q.face, q.u, q.v))
    else:
        out[i] = band


def _band_points(v, f, n, width, rng):
    import trimesh

    tm = trimesh.Trimesh(v, f, process=False)
    pts, fid = trimesh.sample.sample_surface(tm, n, seed=int(rng.integers(1 << 31)))
    return pts + tm.face_normals[fid] * rng.uniform(-width, width, size=(n, 1))


def _time(fn, repeat=5):
    fn()
    wp.synchronize()
    best = np.inf
    for _ in range(repeat):
        t = time.perf_counter()
        fn()
        wp.synchronize()
        best = min(best, time.perf_counter() - t)
    return best


def bones():
    from warpmuscle.scene import load_scene

    s = load_scene("lower_limb")
    out = [(f"MyoSuite {b}", s.bone_mesh(b).vertices, s.bone_mesh(b).faces) for b in ("femur_r", "pelvis")]
    lhdl = Path(__file__).resolve().parents[2] / "shared" / "data" / "lhdl" / "LHDL_R_femur.stl"
    if lhdl.exists():
        from warpmuscle.preprocess import load_mesh

        m = load_mesh(lhdl, units="mm", keep_largest=True)
        out.append(("LHDL femur", m.vertices, m.faces))
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--voxel", type=float, default=1e-3)
    ap.add_argument("--points", type=int, default=20000)
    ap.add_argument("--moment-arms", action="store_true", help="run the study with mesh and SDF contacts, compare")
    ap.add_argument("--scene", default="lower_limb")
    ap.add_argument("--muscles", default="psoas_r")
    ap.add_argument("--sweeps", default="hip_flexion")
    args = ap.parse_args(argv)
    if args.moment_arms:
        return moment_arms(args.scene, args.muscles, args.sweeps)
    rng = np.random.default_rng(0)
    band = 0.01
    print(f"collision queries, {args.points} points within {band * 1e3:.0f} mm of the surface, Warp CPU (one thread)")
    print(f"{'bone':16s} {'faces':>7s} {'mesh sign-normal':>17s} {'mesh winding':>13s} {'volume':>9s} "
          f"{'build vol':>10s} {'vol err max/rms':>17s}")
    for name, v, f in bones():
        pts = _band_points(v, f, args.points, band, rng)
        surf = BoneSurface(v, f)
        p = wp.array(pts.astype(np.float32), dtype=wp.vec3)
        out = wp.empty(len(pts), dtype=float)
        t_n = _time(lambda: wp.launch(_query_normal, dim=len(pts), inputs=[surf.mesh.id, band + 0.01, p, out]))
        t_w = _time(lambda: wp.launch(_query_winding, dim=len(pts), inputs=[surf.mesh.id, band + 0.01, p, out]))
        t0 = time.perf_counter()
        vol = BoneVolume(v, f, voxel=args.voxel, pad=band + 0.005)
        t_build = time.perf_counter() - t0
        vp = wp.array(pts.astype(np.float32), dtype=wp.vec3)
        d_out = wp.empty(len(pts), dtype=float)
        n_out = wp.empty(len(pts), dtype=wp.vec3)
        from warpmuscle.kernels.sdf import eval_volume_distance

        t_v = _time(lambda: wp.launch(eval_volume_distance, dim=len(pts), inputs=[vol.volume.id, vp], outputs=[d_out, n_out]))
        exact, _ = signed_distance(surf, pts, max_dist=1.0)
        approx, _ = volume_distance(vol, pts)
        err = np.abs(approx - exact)
        us = 1e6 / len(pts)
        print(f"{name:16s} {len(f):7d} {t_n * us:14.2f} us {t_w * us:10.2f} us {t_v * us:6.3f} us {t_build:8.2f} s "
              f"{err.max() * 1e3:7.3f}/{np.sqrt((err ** 2).mean()) * 1e3:.3f} mm")
    print(f"volume voxel {args.voxel * 1e3:g} mm (dense grid over the whole bone)")
    narrow_band(rng, args.points)


def narrow_band(rng, n_points, voxel=5e-4, band=3e-3):
    """The simulator's default: BoneSDF, sampled only within ``band`` of the surface (here the
    whole bone; in a run only the muscles' reach), built once and reloaded from its cache."""
    import tempfile

    from warpmuscle.kernels.sdf import BoneSDF, eval_volume_distance

    print(f"\nnarrow-band SDF (BoneSDF, voxel {voxel * 1e3:g} mm, band {band * 1e3:g} mm), error within 2 mm of the surface")
    print(f"{'bone':16s} {'voxels':>9s} {'build':>8s} {'reload':>8s} {'query':>9s} {'err max/rms':>15s}")
    with tempfile.TemporaryDirectory() as tmp:
        for name, v, f in bones():
            t0 = time.perf_counter()
            sdf = BoneSDF.cached(v, f, tmp, voxel=voxel, band=band)
            t_build = time.perf_counter() - t0
            t0 = time.perf_counter()
            BoneSDF.cached(v, f, tmp, voxel=voxel, band=band)
            t_load = time.perf_counter() - t0
            pts = _band_points(v, f, n_points, 2e-3, rng)
            vp = wp.array(pts.astype(np.float32), dtype=wp.vec3)
            d_out = wp.empty(len(pts), dtype=float)
            n_out = wp.empty(len(pts), dtype=wp.vec3)
            t_v = _time(lambda: wp.launch(eval_volume_distance, dim=len(pts), inputs=[sdf.volume.id, vp],
                                          outputs=[d_out, n_out]))
            exact, _ = signed_distance(BoneSurface(v, f), pts, max_dist=1.0)
            err = np.abs(d_out.numpy() - exact)
            print(f"{name:16s} {sdf.voxel_count:9d} {t_build:6.1f} s {t_load:6.2f} s {t_v * 1e6 / len(pts):6.3f} us "
                  f"{err.max() * 1e3:7.3f}/{np.sqrt((err ** 2).mean()) * 1e3:.3f} mm")


def moment_arms(scene: str, muscles: str, sweeps: str | None, tol_cm: float = 0.05) -> int:
    """`warpmuscle run` with exact mesh contacts and with the SDF; moment arms compared."""
    import subprocess
    import sys
    import tempfile

    here = Path(__file__).resolve().parent
    with tempfile.TemporaryDirectory() as tmp:
        walls = {}
        for coll in ("mesh", "sdf"):
            cmd = [str(Path(sys.executable).parent / "warpmuscle"), "run", "--scene", scene, "--muscles", muscles,
                   "--output", f"{tmp}/{coll}.h5", "--cache-dir", f"{tmp}/cache",
                   "--set", f"sweep.collision={coll}", "--set", f"sweep.bone_cache={tmp}/bones"]
            if sweeps:
                cmd += ["--sweeps", sweeps]
            t0 = time.perf_counter()
            subprocess.run(cmd, check=False, capture_output=True)
            walls[coll] = time.perf_counter() - t0
        print(f"{scene} {muscles}: wall mesh {walls['mesh']:.1f} s, sdf {walls['sdf']:.1f} s (sdf built in this run)")
        return subprocess.run([sys.executable, str(here / "compare_moment_arms.py"), f"{tmp}/mesh.h5", f"{tmp}/sdf.h5",
                               "--tol-cm", str(tol_cm)]).returncode


if __name__ == "__main__":
    raise SystemExit(main())
