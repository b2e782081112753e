"""Does a muscle's tendon stay on a bone? Fibre nodes near a body, frame by frame.

Reads a run stored with ``warpmuscle run --store-geometry`` and prints, for every frame of one
muscle-sweep, how many fibre nodes lie within ``--within`` mm of the body's surface (which slices),
and where the slice nearest the body's centre lies in the body's own frame (mm from its vertex
centroid): a tendon carried by a sesamoid bone keeps both; one that slides off it loses contact and
moves in that frame (twentieth session: the rectus femoris over the patella, benchmarks/README.md).

    python benchmarks/body_contact.py run.h5 --muscle recfem_r --sweep knee_flexion --body patella_r
        [--within 4] [--every 3]
"""

from __future__ import annotations

import argparse
import sys

import numpy as np


def contact_rows(path: str, muscle: str, sweep: str, body: str, within_mm: float = 4.0, every: int = 1) -> list:
    """[{angle_deg, nodes_within, slices, slice, centroid_mm (3,), mean_length_cm}] per frame."""
    import h5py
    import trimesh

    with h5py.File(path, "r") as f:
        where = f"muscles/{muscle}/{sweep}"
        if where not in f:
            raise SystemExit(f"body_contact: {path} has no muscle-sweep {muscle}/{sweep}")
        g = f[where]
        if "geometry" not in g:
            raise SystemExit(f"body_contact: {path}: {muscle}/{sweep} holds no geometry; run with --store-geometry")
        bones = g["geometry/bones"]
        if body not in bones:
            raise SystemExit(f"body_contact: no body '{body}' in {path} (it has {', '.join(bones)})")
        B = bones[body]
        tm = trimesh.Trimesh(B["vertices"][()], B["faces"][()], process=False)
        centre = B["vertices"][()].mean(axis=0)
        rows = []
        for k in range(0, len(g["angle"]), max(1, int(every))):
            R, t = B["rotation"][k], B["translation"][k]
            nodes = g["geometry/fibre_nodes"][k]  # (S, n, 3) world
            local = (nodes.reshape(-1, 3) - t) @ R  # the body's frame
            _, dist, _ = trimesh.proximity.closest_point(tm, local)
            near = dist.reshape(nodes.shape[:2]) < within_mm * 1e-3
            cen = local.reshape(nodes.shape).mean(axis=1)
            j = int(np.argmin(np.linalg.norm(cen - centre, axis=1)))
            rows.append({"angle_deg": float(np.degrees(g["angle"][k])), "nodes_within": int(near.sum()),
                         "slices": sorted({int(s) for s in np.nonzero(near)[0]}), "slice": j,
                         "centroid_mm": (cen[j] - centre) * 1e3,
                         "mean_length_cm": float(g["fibres/length"][k].mean() * 100)})
    return rows


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("file")
    ap.add_argument("--muscle", required=True)
    ap.add_argument("--sweep", required=True)
    ap.add_argument("--body", required=True)
    ap.add_argument("--within", type=float, default=4.0, help="[mm] (default 4)")
    ap.add_argument("--every", type=int, default=1, help="every n-th frame (default 1)")
    a = ap.parse_args(argv)
    print(f"{a.muscle} {a.sweep}: fibre nodes within {a.within:g} mm of {a.body}; the slice nearest its centre, "
          f"in its frame [mm]")
    for r in contact_rows(a.file, a.muscle, a.sweep, a.body, a.within, a.every):
        c = r["centroid_mm"]
        print(f"  {r['angle_deg']:6.1f} deg  {r['nodes_within']:5d} nodes (slices {r['slices']})  slice {r['slice']:2d} "
              f"at ({c[0]:6.1f}, {c[1]:6.1f}, {c[2]:6.1f})  mean fibre {r['mean_length_cm']:.2f} cm")
    return 0


if __name__ == "__main__":
    sys.exit(main())
