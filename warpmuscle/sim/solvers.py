"""Solvers: semi-implicit (symplectic) Euler, close to the thesis's Bullet, and XPBD.

Both follow ``solver.step(state_in, state_out, control, dt)``; every stage is one kernel launch
over all worlds. Divergence (NaN/inf, or a particle faster than ``max_speed``) flags only its
world, which then stops while the others go on (see :func:`check_divergence`).
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass

import numpy as np
import warp as wp

from ..kernels import softbody as K
from .model import Control, Model, State

__all__ = ["SolverSemiImplicit", "SolverXPBD", "stability_bound", "StabilityReport", "make_solver",
           "STATUS_NAMES"]

STATUS_NAMES = {K.STATUS_OK: "ok", K.STATUS_NAN: "NaN or inf", K.STATUS_VELOCITY: "runaway velocity"}


@dataclass
class StabilityReport:
    """Explicit stability bound of the stiffest node: dt < 2 / omega_max (Gershgorin)."""

    dt: float
    dt_max: float  #: 2 / sqrt(max_i 2 sum_k k / m_i) [s]
    dt_damping: float  #: max_i m_i / sum_k c [s], the explicit damping bound
    node: int  #: particle with the largest bound-setting sum

    @property
    def stable(self) -> bool:
        return self.dt < min(self.dt_max, self.dt_damping)

    def message(self) -> str:
        return (f"dt = {self.dt:.3g} s exceeds the explicit stability bound {min(self.dt_max, self.dt_damping):.3g} s "
                f"(springs: 2/omega_max = {self.dt_max:.3g} s, damping: m/sum(c) = {self.dt_damping:.3g} s, "
                f"at particle {self.node}); semi-implicit Euler will likely diverge: lower dt or use XPBD")


def stability_bound(model: Model, dt: float, world: int | None = None) -> StabilityReport:
    """Gershgorin bound omega^2 <= 2 sum(k) / m per free particle, over springs and anchors, with
    each world's own dt (``dt x dt_scale``). The volume pressure is left out (its stiffness per
    particle is orders of magnitude below the springs')."""
    idx = model.spring_indices.numpy()
    k = model.spring_stiffness.numpy().astype(float)
    c = model.spring_damping.numpy().astype(float)
    m = model.particle_mass.numpy().astype(float)
    inv = model.particle_inv_mass.numpy()
    N = model.particle_count
    ksum = np.zeros(N)
    csum = np.zeros(N)
    np.add.at(ksum, idx[:, 0], k)
    np.add.at(ksum, idx[:, 1], k)
    np.add.at(csum, idx[:, 0], c)
    np.add.at(csum, idx[:, 1], c)
    ap = model.anchor_particle.numpy()
    np.add.at(ksum, ap, model.anchor_stiffness.numpy())
    free = inv > 0
    if world is not None:
        pw = model.particle_world.numpy()
        free &= pw == world
    if not free.any():
        return StabilityReport(dt, np.inf, np.inf, -1)
    # a world stepping with dt x dt_scale: compare dt with the bound divided by its scale
    dts = model.world_dt_scale.numpy()
    pw_all = model.particle_world.numpy()
    scale = dts[pw_all % len(dts)]
    w2 = np.where(free, 2.0 * ksum / m, 0.0) * scale ** 2
    node = int(np.argmax(w2))
    dt_max = 2.0 / np.sqrt(w2[node]) if w2[node] > 0 else np.inf
    with np.errstate(divide="ignore"):
        dmp = np.where(free & (csum > 0), m / np.maximum(csum, 1e-300), np.inf)
    return StabilityReport(dt, float(dt_max), float(dmp.min()), node)


class _Solver:
    name = "base"

    def __init__(self, model: Model):
        self.model = model
        m = model
        self.world_status = wp.zeros(m.world_count, dtype=wp.int32, device=m.device)
        self.world_status_step = wp.full(m.world_count, -1, dtype=wp.int32, device=m.device)
        self.world_max_speed = wp.zeros(m.world_count, dtype=float, device=m.device)
        self.world_volume = wp.zeros(m.world_count, dtype=float, device=m.device)
        self.contact_count = wp.zeros(m.world_count, dtype=wp.int32, device=m.device)
        self.steps = 0
        self.bone_X = wp.zeros(max(m.bone_count, 1), dtype=wp.transform, device=m.device)
        self.bone_X_inv = wp.zeros(max(m.bone_count, 1), dtype=wp.transform, device=m.device)

    def check_stability(self, dt: float, warn: bool = True) -> StabilityReport:
        rep = stability_bound(self.model, dt)
        if warn and not rep.stable and self.explicit:
            warnings.warn(rep.message(), RuntimeWarning, stacklevel=2)
        return rep

    def volume(self, state: State) -> np.ndarray:
        """(world_count,) enclosed volume of each world's surface [m^3]."""
        m = self.model
        self.world_volume.zero_()
        wp.launch(K.eval_world_volume, dim=m.tri_indices.shape[0], inputs=[m.tri_indices, m.tri_world, state.q],
                  outputs=[self.world_volume], device=m.device)
        return self.world_volume.numpy().astype(float)

    def bones(self, control: Control) -> None:
        """Evaluate every bone's pose for this step (once per bone) into ``bone_X``."""
        m = self.model
        if m.bone_count:
            wp.launch(K.eval_bone_transforms, dim=m.bone_count,
                      inputs=[control.pose_prev, control.pose_next, float(control.alpha)],
                      outputs=[self.bone_X, self.bone_X_inv], device=m.device)

    def collide(self, state: State, control: Control) -> None:
        m = self.model
        if m.bone_count == 0:
            return
        self.bones(control)
        wp.launch(K.solve_bone_contacts, dim=m.particle_count,
                  inputs=[m.particle_world, m.particle_bone, m.particle_collide, m.world_contact_start, m.contact_bone,
                          m.bone_mesh, m.bone_watertight, m.world_margin, m.world_band, self.world_status,
                          self.bone_X, self.bone_X_inv],
                  outputs=[state.q, state.qd, self.contact_count], device=m.device)

    def check_divergence(self, state: State) -> None:
        m = self.model
        wp.launch(K.eval_divergence, dim=m.particle_count,
                  inputs=[m.particle_world, m.world_speed_limit, int(self.steps), state.q, state.qd],
                  outputs=[self.world_status, self.world_status_step, self.world_max_speed], device=m.device)

    def damp(self, state: State, dt: float) -> None:
        """Global viscous damping over ``dt``: v <- v exp(-rate_w dt) with each world's rate."""
        m = self.model
        key = float(dt)
        if getattr(self, "_damp_dt", None) != key:
            rates = np.array([p.global_damping for p in m.params])
            self._damp = wp.array(np.exp(-rates * key).astype(np.float32), dtype=float, device=m.device)
            self._damp_dt = key
        wp.launch(K.apply_global_damping, dim=m.particle_count,
                  inputs=[m.particle_world, self._damp, self.world_status], outputs=[state.qd], device=m.device)

    def _forces(self, state: State, control: Control) -> None:
        """Accumulate spring, anchor and pressure forces into ``state.f``."""
        m = self.model
        state.f.zero_()
        wp.launch(K.eval_spring_forces, dim=m.spring_count,
                  inputs=[m.spring_indices, m.spring_rest, m.spring_stiffness, m.spring_damping, state.q, state.qd],
                  outputs=[state.f], device=m.device)
        if m.anchor_particle.shape[0]:
            wp.launch(K.eval_anchor_forces, dim=m.anchor_particle.shape[0],
                      inputs=[m.anchor_particle, m.anchor_bone, m.anchor_local, m.anchor_stiffness, m.particle_world,
                              self.world_status, self.bone_X, state.q],
                      outputs=[state.f], device=m.device)
        if m.tri_indices.shape[0]:
            self.world_volume.zero_()
            wp.launch(K.eval_world_volume, dim=m.tri_indices.shape[0], inputs=[m.tri_indices, m.tri_world, state.q],
                      outputs=[self.world_volume], device=m.device)
            wp.launch(K.eval_pressure_forces, dim=m.tri_indices.shape[0],
                      inputs=[m.tri_indices, m.tri_world, m.world_rest_volume, m.world_volume_stiffness,
                              self.world_status, state.q, self.world_volume], outputs=[state.f], device=m.device)

    def status(self) -> list[dict]:
        st = self.world_status.numpy()
        step = self.world_status_step.numpy()
        return [{"world": self.model.world_names[w], "status": STATUS_NAMES[int(st[w])],
                 "diverged": bool(st[w] != 0), "step": int(step[w]) if st[w] else None}
                for w in range(self.model.world_count)]


class SolverSemiImplicit(_Solver):
    """Symplectic Euler on the spring forces (eq. 7-11), volume pressure, anchors; explicit, so
    stable only below :func:`stability_bound`."""

    name = "semi_implicit"
    explicit = True

    def step(self, state_in: State, state_out: State, control: Control, dt: float) -> None:
        m = self.model
        self.bones(control)
        self._forces(state_in, control)
        wp.launch(K.integrate_semi_implicit, dim=m.particle_count,
                  inputs=[m.particle_inv_mass, m.particle_world, m.particle_bone, m.particle_local, m.world_gravity,
                          m.world_node_damping, m.world_dt_scale, self.world_status, self.bone_X,
                          float(dt), state_in.q, state_in.qd, state_in.f],
                  outputs=[state_out.q, state_out.qd], device=m.device)
        self.steps += 1


class SolverXPBD(_Solver):
    """Extended position-based dynamics (Macklin, Mueller & Chentanez 2016): springs as distance
    constraints with compliance 1/k, anchors as zero-length constraints, the volume as one hard
    constraint per world; Jacobi iterations with averaging. Unconditionally stable in dt."""

    name = "xpbd"
    explicit = False

    def __init__(self, model: Model, iterations: int = 8, relaxation: float = 1.0):
        super().__init__(model)
        self.iterations = int(iterations)
        self.relaxation = float(relaxation)
        m = model
        self.lam = wp.zeros(m.spring_count, dtype=float, device=m.device)
        self.lam_anchor = wp.zeros(max(m.anchor_particle.shape[0], 1), dtype=float, device=m.device)
        self.dq = wp.zeros(m.particle_count, dtype=wp.vec3, device=m.device)
        self.grad = wp.zeros(m.particle_count, dtype=wp.vec3, device=m.device)
        self.vol_den = wp.zeros(m.world_count, dtype=float, device=m.device)
        self.q_prev = wp.zeros(m.particle_count, dtype=wp.vec3, device=m.device)

    def step(self, state_in: State, state_out: State, control: Control, dt: float) -> None:
        m = self.model
        self.bones(control)
        wp.copy(self.q_prev, state_in.q)
        state_in.f.zero_()
        wp.launch(K.integrate_predict, dim=m.particle_count,
                  inputs=[m.particle_inv_mass, m.particle_world, m.particle_bone, m.particle_local, m.world_gravity,
                          self.world_status, self.bone_X, float(dt),
                          state_in.q, state_in.qd, state_in.f], outputs=[state_out.q], device=m.device)
        self.lam.zero_()
        self.lam_anchor.zero_()
        for _ in range(self.iterations):
            wp.launch(K.solve_springs_xpbd, dim=m.spring_count,
                      inputs=[m.spring_indices, m.spring_rest, m.spring_stiffness, m.spring_world,
                              m.particle_inv_mass, m.particle_constraint_count,
                              self.relaxation, self.world_status, float(dt), state_out.q],
                      outputs=[self.lam, self.dq], device=m.device)
            if m.anchor_particle.shape[0]:
                wp.launch(K.solve_anchors_xpbd, dim=m.anchor_particle.shape[0],
                          inputs=[m.anchor_particle, m.anchor_bone, m.anchor_local, m.anchor_stiffness,
                                  m.particle_inv_mass, m.particle_constraint_count, self.relaxation,
                                  m.particle_world, self.world_status, float(dt), self.bone_X, state_out.q],
                          outputs=[self.lam_anchor, self.dq], device=m.device)
            wp.launch(K.apply_corrections, dim=m.particle_count, inputs=[m.particle_inv_mass],
                      outputs=[state_out.q, self.dq], device=m.device)
            if m.tri_indices.shape[0]:
                self._volume_projection(state_out)
        wp.launch(K.update_velocity_xpbd, dim=m.particle_count,
                  inputs=[m.particle_world, m.particle_inv_mass, m.world_node_damping, self.world_status, float(dt),
                          self.q_prev, state_out.q], outputs=[state_out.qd], device=m.device)
        self.steps += 1

    def _volume_projection(self, state: State) -> None:
        m = self.model
        self.world_volume.zero_()
        wp.launch(K.eval_world_volume, dim=m.tri_indices.shape[0], inputs=[m.tri_indices, m.tri_world, state.q],
                  outputs=[self.world_volume], device=m.device)
        self.grad.zero_()
        wp.launch(K.eval_volume_gradient, dim=m.tri_indices.shape[0],
                  inputs=[m.tri_indices, state.q], outputs=[self.grad],
                  device=m.device)
        self.vol_den.zero_()
        wp.launch(K.eval_volume_denominator, dim=m.particle_count,
                  inputs=[m.particle_world, m.particle_inv_mass, self.grad], outputs=[self.vol_den], device=m.device)
        wp.launch(K.solve_volume_xpbd, dim=m.tri_indices.shape[0],
                  inputs=[m.tri_indices, m.tri_world, m.world_rest_volume, self.vol_den,
                          m.particle_inv_mass, self.world_status, state.q, self.world_volume],
                  outputs=[self.dq], device=m.device)
        wp.launch(K.apply_corrections, dim=m.particle_count, inputs=[m.particle_inv_mass],
                  outputs=[state.q, self.dq], device=m.device)


def make_solver(model: Model, integrator: str, **kw):
    """``"semi_implicit"`` or ``"xpbd"``."""
    from ..errors import ParameterError, suggest

    solvers = {"semi_implicit": SolverSemiImplicit, "xpbd": SolverXPBD}
    if integrator not in solvers:
        raise ParameterError(f"unknown integrator '{integrator}'{suggest(integrator, solvers)}; "
                             f"known: {', '.join(solvers)}")
    return solvers[integrator](model, **kw)
