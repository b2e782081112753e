"""Quasi-static joint sweeps: bones move frame by frame, the muscles settle at every frame.

At each frame the bones move from the previous frame's pose to the next over the first
``ramp_fraction`` of the substeps (smoothly, so attached vertices never jump), then the worlds
settle until every world's fastest particle is under ``settle_speed`` (after ``min_substeps``) or
``max_substeps`` are used; the steps each frame took are recorded. Before the first frame the
scene is brought from its rest pose to the sweep's start in steps of at most ``approach_step``.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from ..errors import ParameterError
from .model import Model
from .solvers import make_solver

__all__ = ["SweepSettings", "SweepResult", "run_sweep", "poses_array"]


@dataclass(frozen=True)
class SweepSettings:
    integrator: str = "semi_implicit"  #: "semi_implicit" or "xpbd"
    dt: float = 1.0e-4  #: [s]
    min_substeps: int = 200  #: per frame
    max_substeps: int = 1500  #: per frame
    settle_speed: float = 0.01  #: settled when every particle's mean speed over a check window is under this [m/s]
    ramp_fraction: float = 1.0  #: fraction of min_substeps over which the bones move to the new frame
    contact_interval: int = 2  #: bone contacts are resolved every this many substeps
    check_interval: int = 50  #: divergence and settling are checked every this many substeps
    xpbd_iterations: int = 8
    approach_step_deg: float = 10.0  #: rest pose -> first frame in steps of at most this

    def __post_init__(self):
        if not self.dt > 0:
            raise ParameterError(f"dt must be positive, got {self.dt}")
        if not 1 <= self.min_substeps <= self.max_substeps:
            raise ParameterError(f"need 1 <= min_substeps ({self.min_substeps}) <= max_substeps ({self.max_substeps})")


@dataclass
class SweepResult:
    """Positions of every particle of every world at every frame, and how the run went."""

    angles: np.ndarray  #: (frames,) [rad]
    particle_q: np.ndarray  #: (frames, particle_count, 3) float32 [m]
    steps: np.ndarray  #: (frames,) substeps each frame took
    settled: np.ndarray  #: (frames,) bool, settled under the speed tolerance
    status: list  #: per world: {"world", "status", "diverged", "step"}
    volume: np.ndarray  #: (frames, world_count) enclosed volume [m^3]
    rest_volume: np.ndarray  #: (world_count,)
    wall_time: float = 0.0
    contacts: np.ndarray = field(default_factory=lambda: np.zeros(0))  #: (world_count,) contact events
    stability: object = None

    def world(self, model: Model, w: int) -> np.ndarray:
        a, b = model.particle_world_start[w], model.particle_world_start[w + 1]
        return self.particle_q[:, a:b]


def poses_array(poses: dict, bodies: list) -> np.ndarray:
    """(frames, len(bodies), 7) Warp transforms (p, q_xyzw) from {body: Pose}."""
    from scipy.spatial.transform import Rotation

    frames = next(iter(poses.values())).t.shape[0]
    out = np.zeros((frames, len(bodies), 7))
    for k, b in enumerate(bodies):
        P = poses[b]
        out[:, k, :3] = P.t
        out[:, k, 3:] = Rotation.from_matrix(P.R).as_quat()  # x, y, z, w
    return out


def run_sweep(model: Model, frame_poses: np.ndarray, settings: SweepSettings = SweepSettings(), *,
              approach_poses: np.ndarray | None = None, angles=None, progress=None, solver=None) -> SweepResult:
    """Run the quasi-static sweep through ``frame_poses`` (frames, bones, 7), after settling along
    ``approach_poses`` (which should start at the rest pose the model was built in)."""
    import warp as wp

    t0 = time.perf_counter()
    if solver is None:
        kw = {"iterations": settings.xpbd_iterations} if settings.integrator == "xpbd" else {}
        solver = make_solver(model, settings.integrator, **kw)
    stab = solver.check_stability(settings.dt)
    s0, s1 = model.state(), model.state()
    control = model.control()
    dt = settings.dt
    frames = len(frame_poses)
    q_out = np.zeros((frames, model.particle_count, 3), np.float32)
    steps = np.zeros(frames, np.int64)
    settled = np.zeros(frames, bool)
    vols = np.zeros((frames, model.world_count))
    seq = list(approach_poses) if approach_poses is not None else []
    n_approach = len(seq)
    seq += list(frame_poses)
    ramp = max(1, int(settings.ramp_fraction * settings.min_substeps))
    prev = seq[0]
    for k, pose in enumerate(seq):
        control.set_poses(prev, pose)
        n = 0
        ok = False
        q_ref = s0.particle_q.numpy()
        while n < settings.max_substeps:
            control.alpha = min(1.0, (n + 1) / ramp)
            solver.step(s0, s1, control, dt)
            s0, s1 = s1, s0
            solver.damp(s0, dt)
            n += 1
            if n % settings.contact_interval == 0:
                solver.collide(s0, control)
            if n % settings.check_interval == 0:
                solver.reset_peak_speed()
                solver.check_divergence(s0)
                if n >= settings.min_substeps:
                    # settled: the mean speed over the last check window (displacement / time) of
                    # every live world's fastest particle is under the tolerance; this averages out
                    # the jitter of particles resting on bones
                    q_now = s0.particle_q.numpy()
                    disp = np.linalg.norm(q_now - q_ref, axis=1) / (settings.check_interval * dt)
                    speed = np.maximum.reduceat(disp, model.particle_world_start[:-1])
                    alive = solver.alive()
                    if not alive.any() or (speed[alive] < settings.settle_speed).all():
                        ok = True
                        break
                    q_ref = q_now
                else:
                    q_ref = s0.particle_q.numpy()
        solver.collide(s0, control)
        prev = pose
        f = k - n_approach
        if f >= 0:
            q_out[f] = s0.particle_q.numpy()
            steps[f] = n
            settled[f] = ok
            vols[f] = solver.volume(s0)
            if progress is not None:
                progress(f + 1, frames)
    wp.synchronize_device(model.device)
    return SweepResult(angles=np.asarray(angles if angles is not None else np.arange(frames), float), particle_q=q_out,
                       steps=steps, settled=settled, status=solver.status(), volume=vols,
                       rest_volume=model.world_rest_volume.numpy().astype(float),
                       wall_time=time.perf_counter() - t0, contacts=solver.contact_counts(), stability=stab)
