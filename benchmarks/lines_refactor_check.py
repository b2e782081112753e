"""Check that the lines package gives the same metrics table as the former lines.py (issue 10, item 6).

The former module is read from git (``git show 2070624:warpmuscle/lines.py``) and imported beside the
package; both analyse the same simulated frames and every column of every ``LineAnalysis.table()`` row
must be equal bit for bit (line names compared after the British renaming). Meaningful at tag
``p1-lines`` only: phase 2 changes the numbers on purpose.

    python benchmarks/lines_refactor_check.py [--scene lower_limb] [--muscles psoas_r] [--sweeps hip_flexion]
"""

import argparse
import dataclasses
import importlib.util
import subprocess
import sys
import tempfile

import numpy as np

from warpmuscle import lines as L
from warpmuscle import study as St
from warpmuscle.scene import load_scene
from warpmuscle.simulate import preprocess_scene

RENAME = {"contour_center": "contour_centre", "fiber_centroid": "fibre_centroid", "template_center": "template_centre"}


def former_module(rev="2070624"):
    src = subprocess.run(["git", "show", f"{rev}:warpmuscle/lines.py"], capture_output=True, text=True, check=True).stdout
    path = tempfile.NamedTemporaryFile("w", suffix=".py", delete=False)
    path.write(src)
    path.close()
    spec = importlib.util.spec_from_file_location("warpmuscle._former_lines", path.name)
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod
    spec.loader.exec_module(mod)
    return mod


def same(a, b):
    return a == b or (isinstance(a, float) and np.isnan(a) and np.isnan(b))


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--scene", default="lower_limb")
    ap.add_argument("--muscles", nargs="*")
    ap.add_argument("--sweeps", nargs="*")
    ap.add_argument("--cache-dir", default=".warpmuscle_cache")
    args = ap.parse_args()
    old = former_module()
    sc = load_scene(args.scene)
    cfg = St.StudyConfig(muscles=tuple(args.muscles) if args.muscles else None,
                         sweeps=tuple(args.sweeps) if args.sweeps else None, cache_dir=args.cache_dir)
    res = St.run_study(sc, None, cfg, quiet=True)
    fib = preprocess_scene(sc, list(cfg.muscles or sc.muscles), cache_dir=cfg.cache_dir)
    n = bad = 0
    for (m, sw), fr in res.frames.items():
        mf = St.muscle_frames(sc, fib[m], fr)
        kin = St.kinematics_for(sc, sw)
        kin_old = old.Kinematics(angles=kin.angles, poses=kin.poses, joint=sw, rest_angle=0.0)
        mf_old = old.MuscleFrames(**{f.name: getattr(mf, f.name) for f in dataclasses.fields(mf)})
        a, b = old.analyse_muscle(kin_old, mf_old).table(), L.analyse_muscle(kin, mf).table()
        assert len(a) == len(b), (m, sw)
        for ra, rb in zip(a, b):
            ra["line"] = RENAME.get(ra["line"], ra["line"])
            n += 1
            if ra.keys() != rb.keys() or not all(same(ra[k], rb[k]) for k in ra):
                bad += 1
                print("DIFF", ra, rb)
    print(f"{n} rows compared, {bad} differ (every column, bit for bit)")
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
