"""End to end: the wall time of the whole default study (``warpmuscle run``), and of the same study
split into one cell per muscle and run as a sweep on 1, 2 and all cores (processes; Warp's CPU
kernels use one thread each). Measured side by side in one run, from a warm preprocessing cache."""

from __future__ import annotations

import os
import tempfile
import time

__all__ = ["run", "figure"]


def run(quick: bool = False, cache_dir: str = ".warpmuscle_cache", log=print) -> dict:
    from ..scene import load_scene
    from ..study import StudyConfig, run_study
    from ..grid import sweep

    scene = load_scene("lower_limb")
    muscles = list(scene.muscles)[:4] if quick else list(scene.muscles)
    base = {"study": {"cache_dir": cache_dir}}
    if quick:
        base["scene"] = {"sweeps": {"hip_flexion": {"step_deg": 25}, "knee_flexion": {"step_deg": 30}}}
    cfg = StudyConfig(cache_dir=cache_dir, muscles=tuple(muscles))
    scene_q = load_scene("lower_limb", {"sweeps.hip_flexion.step_deg": 25, "sweeps.knee_flexion.step_deg": 30}) \
        if quick else scene
    run_study(scene_q, cfg)  # warm the preprocessing cache
    t = time.perf_counter()
    res = run_study(scene_q, cfg)
    t_run = time.perf_counter() - t
    frames = sum(len(f.angles) for f in res.frames.values())
    log(f"  warpmuscle run (1 process): {t_run:.1f} s, {frames} muscle-frames")
    rows = [{"how": "warpmuscle run", "workers": 1, "wall_s": t_run, "muscle_frames": frames}]
    spec = dict(base, grid={"study.muscles": [[m] for m in muscles]})
    cores = os.cpu_count() or 1
    for w in sorted({1, 2, cores}):
        with tempfile.TemporaryDirectory() as tmp:
            t = time.perf_counter()
            r = sweep(spec, os.path.join(tmp, "e2e.h5"), workers=w, quiet=True)
            wall = time.perf_counter() - t
        rows.append({"how": f"sweep, one cell per muscle, {w} worker(s)", "workers": w, "wall_s": wall,
                     "muscle_frames": r.muscle_frames, "failed": len(r.failed)})
        log(f"  sweep of {len(muscles)} cells on {w} worker(s): {wall:.1f} s")
    return {"muscles": muscles, "rows": rows, "cores": cores}


def figure(res: dict):
    from ..plots import _figure

    fig = _figure(figsize=(7, 4), layout="constrained")
    ax = fig.add_subplot(1, 1, 1)
    ax.barh([r["how"] for r in res["rows"]], [r["wall_s"] for r in res["rows"]], color="tab:blue")
    ax.set_xlabel("Wall time of the default study (s)")
    ax.invert_yaxis()
    return fig
