"""Simulate a scene: preprocess its muscles (cached), then, for every sweep, all muscles (x variants)
that cross it in one batched model, quasi-statically; return per muscle and sweep what the action
lines need (fibre nodes, deformed contours, template centre, attachment centroids per frame)."""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from .scene import Scene
from .setup import build_scene_model, preprocess_setup, resolve_bones, resolve_muscle
from .sim import SimParams
from .sim.sweep import SweepSettings, poses_array, run_order, run_sweep

__all__ = ["SweepFrames", "preprocess_scene", "simulate_sweep", "approach_angles", "sweep_approach"]


@dataclass
class SweepFrames:
    """One muscle (one variant) through one sweep."""

    muscle: str
    variant: str
    sweep: str
    joint: str
    angles: np.ndarray  #: (F,) [rad]
    fibre_nodes: np.ndarray  #: (F, S, n_fibres, 3) [m]
    contour_points: list  #: S arrays (F, m_k, 3) [m]
    template_centre: np.ndarray  #: (F, S, 3) [m]
    origin_centroid: np.ndarray  #: (F, 3) [m]
    insertion_centroid: np.ndarray  #: (F, 3) [m]
    surface: np.ndarray  #: (F, V, 3) [m] the muscle surface
    volume: np.ndarray  #: (F,) [m^3]
    rest_volume: float
    steps: np.ndarray  #: (F,) substeps each frame took
    settled: np.ndarray  #: (F,) bool: settled at the frame's last window (see warpmuscle.sim.sweep)
    status: dict  #: {"status", "diverged", "step"}
    contact_bones: list  #: bones this muscle collided with (its swept bounding box meets them)
    wall_time: float = 0.0
    stats: dict = field(default_factory=dict)
    residual: np.ndarray | None = None  #: (F,) [m/s] fibre length change rate over the frame's last window (rms or max: sweep.settle_fibres)
    residual_surface: np.ndarray | None = None  #: (F,) [m/s] largest surface vertex speed over that window
    peak_speed: np.ndarray | None = None  #: (F,) [m/s] fastest particle at the frame's end
    clearance_surface: np.ndarray | None = None  #: (F,) [m] deepest signed distance of a surface vertex into a bone (negative inside)
    clearance_fibres: np.ndarray | None = None  #: (F,) [m] the same for fibre nodes


def preprocess_scene(scene: Scene, muscles=None, cache_dir=".warpmuscle_cache", progress=None) -> dict:
    """{muscle: MuscleFibres} for the scene's muscles, reusing the cache when nothing changed."""
    out = {}
    names = list(muscles or scene.muscles)
    for k, name in enumerate(names):
        m = resolve_muscle(scene, name)
        out[name] = preprocess_setup(m, cache_dir=cache_dir)
        if progress:
            progress(k + 1, len(names), name)
    return out


def sweep_approach(scene: Scene, sweep: str, settings: SweepSettings, angles=None) -> np.ndarray:
    """The swept joint's angles from the pose the meshes were captured in to the first frame the
    sweep runs (``angles``, in the order they are run; default the sweep's own)."""
    sw = scene.sweeps[sweep]
    first = float((sw.angles if angles is None else np.asarray(angles))[0])
    start = scene.mesh_pose.get(sw.joint, 0.0)
    return start + approach_angles(first - start, settings.approach_step_deg)


def approach_angles(target: float, step_deg: float) -> np.ndarray:
    """Angles from 0 (the rest pose) to ``target`` in steps of at most ``step_deg``."""
    n = int(np.ceil(abs(target) / np.deg2rad(step_deg))) if target != 0 else 0
    return np.linspace(0.0, target, n + 1)


def simulate_sweep(scene: Scene, sweep: str, fibres: dict, variants: dict | None = None,
                   settings: SweepSettings = SweepSettings(), device=None, progress=None) -> list[SweepFrames]:
    """Run one sweep for every muscle in ``fibres`` that crosses it, all in one batch.

    ``variants`` maps a variant label to SimParams (default: one variant, ``"default"``); every
    muscle x variant is a world.
    """
    variants = variants or {"default": SimParams()}
    muscles = [m for m in fibres if scene.crosses(m, sweep)]
    if not muscles:
        return []
    setups = {m: resolve_muscle(scene, m) for m in muscles}
    worlds = [(setups[m], fibres[m], p, f"{m}/{v}") for m in muscles for v, p in variants.items()]
    from .ladder import simulate_rungs  # sim.model: worlds on other rungs than "full" (docs/ladder.md)

    worlds, other = simulate_rungs(scene, sweep, worlds, settings, device=device, progress=progress)
    if not worlds:
        return other
    t0 = time.perf_counter()
    model, order = build_scene_model(resolve_bones(scene), worlds, device=device, collision=settings.collision,
                                     sdf_voxel=settings.sdf_voxel, cache_dir=settings.bone_cache)
    sw = scene.sweeps[sweep]
    run = run_order(sw.angles, settings)  # the frames in the order they are run (settings.direction)
    angles = sw.angles[run]
    frames = poses_array(scene.skeleton.poses(scene.sweep_q(sweep, angles)), order)
    app_angles = sweep_approach(scene, sweep, settings, angles)
    approach = poses_array(scene.skeleton.poses(scene.sweep_q(sweep, app_angles)), order)
    predicted = tether = None
    tethered = any(p.tether_stiffness > 0 for _, _, p, _ in worlds)
    if settings.warm_start or tethered:
        from .ladder import predicted_positions

        blend = predicted_positions(scene, sweep, worlds, model, np.concatenate([app_angles, angles]))
        predicted = blend if settings.warm_start else None
        tether = blend if tethered else None
    res = run_sweep(model, frames, settings, approach_poses=approach, angles=angles, progress=progress,
                    predicted=predicted, tether=tether).reordered(np.argsort(run))
    out = []
    for w, (setup, fib, _, label) in enumerate(worlds):
        m = setup.name
        q = res.world(model, w)
        nv = int(model.surface_count[w])
        surf = q[:, :nv].astype(np.float64)
        S, F = fib.n_slices, fib.n_fibres
        nodes = q[:, nv:nv + S * F].astype(np.float64).reshape(len(sw.angles), S, F, 3)
        contours = []
        centre = np.zeros((len(sw.angles), S, 3))
        for k in range(S):
            a, b = fib.contour_offsets[k], fib.contour_offsets[k + 1]
            pts = np.einsum("mc,fmcd->fmd", fib.contour_vertex_weights[a:b], surf[:, fib.contour_vertex_ids[a:b]])
            contours.append(pts)
            wgt = fib.centre_weights[a:b]
            centre[:, k] = np.einsum("m,fmd->fd", wgt, pts) / wgt.sum()
        out.append(SweepFrames(
            muscle=m, variant=label.split("/", 1)[1], sweep=sweep, joint=sw.joint, angles=sw.angles,
            fibre_nodes=nodes, contour_points=contours, template_centre=centre,
            origin_centroid=surf[:, fib.origin].mean(axis=1), insertion_centroid=surf[:, fib.insertion].mean(axis=1),
            surface=surf, volume=res.volume[:, w], rest_volume=float(res.rest_volume[w]), steps=res.world_steps[:, w],
            settled=res.settled[:, w], status=res.status[w], contact_bones=list(setup.reachable_bones),
            wall_time=time.perf_counter() - t0,
            stats={"particles": int(model.particle_world_start[w + 1] - model.particle_world_start[w]),
                   "springs": int(model.spring_world_start[w + 1] - model.spring_world_start[w]),
                   "worlds_in_batch": model.world_count, "batch_wall_time_s": res.wall_time,
                   "stability_dt_max_s": float(res.stability.dt_max) if res.stability else None,
                   "dt_s": float(res.world_dt[w]) if res.world_dt is not None else None,
                   **({f"inertia_{k}": v[w] for k, v in res.inertia.items()} if res.inertia else {})},
            residual=res.residual[:, w], residual_surface=res.residual_surface[:, w], peak_speed=res.peak_speed[:, w],
            clearance_surface=res.clearance[:, w, 0], clearance_fibres=res.clearance[:, w, 1]))
    return out + other
