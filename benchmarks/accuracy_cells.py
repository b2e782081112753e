"""Run single cells of the convergence study at settings of your choice, and compare them.

    python benchmarks/accuracy_cells.py OUT.json --muscles sart_r [--sweeps knee_flexion] \
        [--scene lower_limb] [--step-deg 5] LABEL:SETTING [LABEL:SETTING ...]

Each ``LABEL:SETTING`` is one cell: ``SETTING`` is ``key=value`` pairs joined by ``;`` with the keys
of ``warpmuscle bench accuracy``'s factors (``n_fibres``, ``n_slices``, ``mesh=AxB``, ``dt``,
``settle``, ``stiffness``, ``contact``, ``direction=down``, ``model=kinematic``); an empty setting
is the scene's defaults. As in the bench, ``n_slices`` is scaled by the muscle's own default / 20
and ``mesh`` is the builder's resolution (a muscle with a surface of its own is scaled by the same
ratio: ``warpmuscle.bench.accuracy.generated_resolution``).
Unlike the bench, a finer mesh keeps the default dt cap (each muscle still steps at 0.9 x its own
stability bound), which the twenty-first session measured to move the fibres 0.01-0.04 cm.

The cells are kept in OUT.json (rerunning with the same OUT adds to it; a label run before is
reused) and the fibre mean moment arm of every muscle-sweep is printed as the RMS over the sweep
[cm] against every other cell, the last label first.
"""

import argparse
import json
import os
import sys
import tempfile
import time

import numpy as np


def parse_setting(text: str, base: dict) -> dict:
    st = dict(base)
    for item in filter(None, text.split(";")):
        key, sep, val = item.partition("=")
        if not sep or key not in st:
            raise SystemExit(f"accuracy_cells: '{item}': expected key=value with a key of {sorted(st)}")
        try:
            st[key] = (tuple(int(x) for x in val.split("x")) if key == "mesh" else
                       val if key in ("direction", "model") else
                       int(val) if key.startswith("n_") or key == "contact" else float(val))
        except ValueError:
            raise SystemExit(f"accuracy_cells: '{item}': not a number (mesh as AxB, e.g. 48x96)") from None
    return st


def rms_cm(a, b) -> float:
    return float(100 * np.sqrt(np.mean((np.asarray(a, float) - np.asarray(b, float)) ** 2)))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("output")
    ap.add_argument("cells", nargs="+", metavar="LABEL:SETTING")
    ap.add_argument("--scene", default="lower_limb")
    ap.add_argument("--muscles", required=True, help="comma-separated")
    ap.add_argument("--sweeps", default=None, help="comma-separated (default: every sweep a muscle crosses)")
    ap.add_argument("--step-deg", type=float, default=5.0)
    ap.add_argument("--cache-dir", default=".warpmuscle_cache")
    a = ap.parse_args(argv)

    from warpmuscle.bench.accuracy import _default_setting, _load_base, _Scenes, run_cell

    S = _Scenes(a.scene, a.step_deg, tempfile.mkdtemp(prefix="wm_cells_"))
    base = _load_base(S)
    muscles = a.muscles.split(",")
    for m in muscles:
        if m not in base.muscles:
            raise SystemExit(f"accuracy_cells: scene '{a.scene}' has no muscle '{m}'")
    res = json.load(open(a.output)) if os.path.exists(a.output) else {}
    labels = []
    for spec in a.cells:
        label, _, text = spec.partition(":")
        labels.append(label)
        if label in res:
            print(f"{label}: reused", flush=True)
            continue
        st = parse_setting(text, _default_setting(base))
        t0 = time.perf_counter()
        r = run_cell(S.get(st["mesh"]), muscles, st, a.cache_dir)
        if a.sweeps:
            r["rows"] = {k: v for k, v in r["rows"].items() if k.split("/")[1] in a.sweeps.split(",")}
        r["setting"] = {k: v for k, v in st.items() if v is not None}
        res[label] = r
        tmp = a.output + ".tmp"
        with open(tmp, "w") as fh:
            json.dump(res, fh)
        os.replace(tmp, a.output)
        print(f"{label}: {time.perf_counter() - t0:.1f} s; " + ", ".join(
            f"{k} {v['n_fibres']} x {v['n_slices']}, {v['surface_vertices']} vertices, "
            f"{v['steps_per_frame']:.0f} substeps/frame, settled {v['settled_frames']}/{v['frames']}"
            for k, v in r["rows"].items()), flush=True)
    for k in res[labels[-1]]["rows"]:
        for ref in reversed(labels):
            if res[ref]["rows"].get(k, {}).get("fibre_moment_arm_m") is None:
                continue
            r0 = res[ref]["rows"][k]["fibre_moment_arm_m"]
            others = [f"{lab} {rms_cm(res[lab]['rows'][k]['fibre_moment_arm_m'], r0):.3f}"
                      for lab in labels if lab != ref and res[lab]["rows"].get(k, {}).get("fibre_moment_arm_m")]
            print(f"{k} vs {ref}: " + ", ".join(others))
    return 0


if __name__ == "__main__":
    sys.exit(main())
