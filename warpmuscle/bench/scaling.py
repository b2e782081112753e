"""Scaling: cost against the number of muscles in one batch and the number of threshold variants.

Muscles: the default scene's hip muscles, 1, 2, 4 and 8 of them as worlds of one model, through a
short hip sweep; time per muscle should fall as launch overhead is shared. Thresholds: the adaptive
line at 1, 4, 12 and 24 thresholds on one simulation, for the improved and the thesis's adaptive
line each; thresholds are post-processing of the same simulated frames, so they should cost almost
nothing next to the simulation (shown as the share of the study's time).
"""

from __future__ import annotations

import time

import numpy as np

from ..sim.sweep import SweepSettings

__all__ = ["run", "figure"]

HIP = ["psoas_r", "iliacus_r", "pect_r", "piri_r", "gem_r", "quad_fem_r", "grac_r", "sart_r"]


def run(quick: bool = False, cache_dir: str = ".warpmuscle_cache", log=print) -> dict:
    from .. import lines as L
    from ..scene import load_scene
    from ..simulate import preprocess_scene, simulate_sweep
    from ..study import kinematics_for, muscle_frames

    over = {f"muscles.{m}.n_fibres": 49 for m in HIP} | {"sweeps.hip_flexion.step_deg": 25}
    scene = load_scene("lower_limb", over)
    fibres = preprocess_scene(scene, HIP, cache_dir=cache_dir)
    settings = SweepSettings(min_substeps=100)
    counts = [1, 2, 4] if quick else [1, 2, 4, 8]
    mrows = []
    for n in counts:
        t = time.perf_counter()
        out = simulate_sweep(scene, "hip_flexion", {m: fibres[m] for m in HIP[:n]}, settings=settings)
        wall = time.perf_counter() - t
        mrows.append({"muscles": n, "wall_s": wall, "per_muscle_s": wall / n,
                      "particles": int(sum(o.stats["particles"] for o in out))})
        log(f"  {n} muscles: {wall:.1f} s ({wall / n:.2f} s per muscle)")
    # thresholds on one simulation
    fr = simulate_sweep(scene, "hip_flexion", {"psoas_r": fibres["psoas_r"]}, settings=settings)[0]
    kin = kinematics_for(scene, "hip_flexion")
    mf = muscle_frames(scene, fibres["psoas_r"], fr)
    mf.bones = {b: (scene.bone_mesh(b).vertices, scene.bone_mesh(b).faces) for b in scene.reachable_bones("psoas_r")}
    sim_s = fr.stats["batch_wall_time_s"]
    trows = []
    for n in ([1, 4, 12] if quick else [1, 4, 12, 24]):
        th = tuple(np.linspace(1, 24, n)) if n > 1 else (3.0,)
        t = time.perf_counter()
        L.analyse_muscle(kin, mf, thresholds_deg=th)
        wall = time.perf_counter() - t
        # each adaptive line alone (the improved line and the thesis's), all n thresholds
        each = {}
        for which in ("adaptive", "adaptive_thesis"):
            t = time.perf_counter()
            L.compute_action_lines(kin, mf, thresholds_deg=th, lines=[which])
            each[which] = time.perf_counter() - t
        trows.append({"thresholds": n, "lines_s": wall, "simulation_s": sim_s, "share_of_study": wall / (wall + sim_s),
                      "improved_adaptive_s": each["adaptive"], "thesis_adaptive_s": each["adaptive_thesis"]})
        log(f"  {n} thresholds: lines {wall:.2f} s (improved adaptive {each['adaptive']:.2f} s, thesis adaptive "
            f"{each['adaptive_thesis']:.2f} s) against simulation {sim_s:.1f} s")
    return {"muscles": mrows, "thresholds": trows}


def figure(res: dict):
    from ..plots import _figure

    fig = _figure(figsize=(11, 4), layout="constrained")
    a1, a2 = fig.subplots(1, 2)
    m = res["muscles"]
    a1.plot([r["muscles"] for r in m], [r["per_muscle_s"] for r in m], "o-")
    a1.set_xlabel("Muscles in one batch")
    a1.set_ylabel("Simulation time per muscle (s)")
    a1.set_xscale("log", base=2)
    t = res["thresholds"]
    a2.bar([str(r["thresholds"]) for r in t], [r["simulation_s"] for r in t], label="simulation (shared)", color="0.7")
    a2.bar([str(r["thresholds"]) for r in t], [r["lines_s"] for r in t], bottom=[r["simulation_s"] for r in t],
           label="all lines and moment arms")
    a2.set_xlabel("Adaptive thresholds")
    a2.set_ylabel("Time (s)")
    a2.legend(fontsize=8)
    return fig
