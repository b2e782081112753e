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

from ..errors import ParameterError
from ..kernels import softbody as K
from .model import Control, Model, State

__all__ = ["SolverSemiImplicit", "SolverXPBD", "stability_bound", "world_stability_bounds", "spectral_stability_bounds",
           "StabilityReport", "make_solver", "STATUS_NAMES", "scale_inertia"]

STATUS_NAMES = {K.STATUS_OK: "ok", K.STATUS_NAN: "NaN or inf", K.STATUS_VELOCITY: "runaway velocity",
                K.STATUS_SETTLED: "ok"}
DIVERGED = (K.STATUS_NAN, K.STATUS_VELOCITY)


@dataclass
class StabilityReport:
    """Explicit stability bound of the stiffest node: dt < 2 / omega_max (Gershgorin)."""

    dt: float
    dt_max: float  #: 2 / sqrt(max_i 2 sum_k k / m_i) [s] (``kind`` "spectral": the spectral bound)
    dt_damping: float  #: max_i m_i / sum_k c [s], the explicit damping bound (inf: in dt_max)
    node: int  #: particle with the largest bound-setting sum (-1: a world's spectrum sets it)
    kind: str = "gershgorin"  #: which bound: "gershgorin" or "spectral" (:func:`spectral_stability_bounds`)

    @property
    def stable(self) -> bool:
        return self.dt < min(self.dt_max, self.dt_damping)

    def message(self) -> str:
        if self.kind == "spectral":
            return (f"dt = {self.dt:.3g} s exceeds the explicit stability bound {self.dt_max:.3g} s (from the "
                    "stiffest and most damped modes at rest); semi-implicit Euler will likely diverge: lower dt or "
                    "use XPBD")
        return (f"dt = {self.dt:.3g} s exceeds the explicit stability bound {min(self.dt_max, self.dt_damping):.3g} s "
                f"(springs: 2/omega_max = {self.dt_max:.3g} s, damping: m/sum(c) = {self.dt_damping:.3g} s, "
                f"at particle {self.node}); semi-implicit Euler will likely diverge: lower dt or use XPBD")


def _inertia(model: Model) -> np.ndarray:
    """(particle_count,) what the semi-implicit step accelerates each particle with [kg]: its mass, or
    the inertia mass scaling gave it (:func:`scale_inertia`)."""
    m = model.particle_mass.numpy().astype(float)
    if model.particle_inv_inertia is None:
        return m
    inv = model.particle_inv_inertia.numpy().astype(float)
    return np.where(inv > 0, 1.0 / np.where(inv > 0, inv, 1.0), m)


def _node_sums(model: Model) -> tuple:
    """Per particle: the stiffness sum(k) of its springs, anchors and tether [N/m], the damping sum(c)
    of its springs [N s/m], and the free mask."""
    idx = model.spring_indices.numpy()
    k = model.spring_stiffness.numpy().astype(float)
    c = model.spring_damping.numpy().astype(float)
    N = model.particle_count
    ksum = np.zeros(N)
    csum = np.zeros(N)
    np.add.at(ksum, idx[:, 0], k)
    np.add.at(ksum, idx[:, 1], k)
    np.add.at(csum, idx[:, 0], c)
    np.add.at(csum, idx[:, 1], c)
    ap = model.anchor_particle.numpy()
    np.add.at(ksum, ap, model.anchor_stiffness.numpy())
    free = model.particle_inv_mass.numpy() > 0
    pw = model.particle_world.numpy()
    kt = model.world_tether_stiffness.numpy().astype(float)
    ksum += kt[pw % len(kt)]
    return ksum, csum, free


def _particle_terms(model: Model) -> tuple:
    """Per particle: the springs' omega^2 <= 2 sum(k) / m (0 where fixed), the damping bound
    m / sum(c) (inf where none), the free mask and the world; per world its volume mode omega_p^2.
    m is the particle's inertia (its mass unless mass scaling raised it)."""
    ksum, csum, free = _node_sums(model)
    m = _inertia(model)
    pw = model.particle_world.numpy()
    spring2 = np.where(free, 2.0 * ksum / m, 0.0)
    with np.errstate(divide="ignore"):
        dmp = np.where(free & (csum > 0), m / np.maximum(csum, 1e-300), np.inf)
    return spring2, _volume_omega2(model), dmp, free, pw


def _particle_bounds(model: Model) -> tuple:
    """Per particle: omega^2 <= 2 sum(k) / m + its world's volume mode omega_p^2 (0 where fixed),
    the damping bound m / sum(c) (inf where none) and the free mask, on the particle's world's own
    step; m is the particle's inertia (its mass unless mass scaling raised it)."""
    spring2, wp2, dmp, free, pw = _particle_terms(model)
    return np.where(free, spring2 + wp2[pw], 0.0), dmp, free, pw


def scale_inertia(model: Model, quantile: float) -> dict:
    """Mass scaling of the stiffest particles (as explicit finite-element codes do): in every world,
    each free particle whose own explicit bound (the smaller of 2 / omega, Gershgorin's, and of
    m / sum(c)) is below the ``quantile`` of its world's free particles' bounds counted from the
    largest (0.99: all but the 1% with the smallest bound) steps with the inertia that brings its
    bound up to that value, so the world's step is set by that quantile, not by its few stiffest
    particles (the default scene's iliacus: one cap vertex of 65 springs held the whole muscle at
    0.6x the step its next stiffest particle allows). Forces are unchanged and gravity pulls on the
    particle's own mass (``Model.particle_gravity_scale``), so every equilibrium is the same; only
    the way to it changes (the semi-implicit step reads the inertia; XPBD does not use it). 1: no
    scaling, the physical masses. Sets ``Model.particle_inv_inertia`` and
    ``particle_gravity_scale`` (from the physical masses, whatever was set before) and returns
    {"scaled": particles given more inertia, "largest": the largest inertia / mass, "added": the
    inertia added / the free particles' mass} per world, as lists."""
    if not 0.0 < quantile <= 1.0:
        raise ParameterError(f"mass scaling's quantile must be in (0, 1] (1: off; 0.99: the step of all but the "
                             f"stiffest 1% of each world's particles), got {quantile}")
    m = model
    W = m.world_count
    out = {"scaled": [0] * W, "largest": [1.0] * W, "added": [0.0] * W}
    m.particle_inv_inertia = None  # the bounds below from the physical masses
    if quantile == 1.0:
        m.particle_gravity_scale = None
        return out
    mass = m.particle_mass.numpy().astype(np.float64)
    spring2, wp2, dmp, free, pw = _particle_terms(m)
    w2 = spring2 + wp2[pw]
    with np.errstate(divide="ignore"):
        own = np.minimum(np.where(w2 > 0, 2.0 / np.sqrt(np.maximum(w2, 1e-300)), np.inf), dmp)
    factor = np.ones(len(mass))
    for w in range(W):
        sel = np.flatnonzero(free & (pw == w))
        if not len(sel):
            continue
        b = float(np.quantile(own[sel], 1.0 - quantile))
        if not np.isfinite(b):
            continue
        low = sel[own[sel] < b]
        if not len(low):
            continue
        # the springs' omega^2 may be 4 / b^2 less the volume mode's (which more inertia only lowers)
        room = 4.0 / b ** 2 - wp2[w]
        f_spring = np.where(room > 0, spring2[low] / max(room, 1e-300), 1.0)
        f_damp = b / dmp[low]  # (0 where no damping)
        factor[low] = np.maximum(1.0, np.maximum(f_spring, f_damp))
        out["scaled"][w] = int(np.sum(factor[low] > 1.0))
        out["largest"][w] = float(factor[low].max())
        out["added"][w] = float(np.sum((factor[low] - 1.0) * mass[low]) / mass[sel].sum())
    scaled = factor > 1.0
    inertia = (mass * factor).astype(np.float32)
    inv_mass = m.particle_inv_mass.numpy()
    inv = np.where(scaled, np.where(inv_mass > 0, 1.0 / inertia, 0.0), inv_mass).astype(np.float32)
    m.particle_inv_inertia = wp.array(inv, dtype=float, device=m.device)
    m.particle_gravity_scale = wp.array(np.where(scaled, 1.0 / factor, 1.0).astype(np.float32), dtype=float,
                                        device=m.device)
    return out


def stability_bound(model: Model, dt: float, world: int | None = None, kind: str = "gershgorin",
                    bounds=None) -> StabilityReport:
    """Gershgorin bound omega^2 <= 2 sum(k) / m per free particle, over springs and anchors, plus
    its world's volume mode omega_p^2 (:func:`~warpmuscle.sim.builder.volume_frequency`; on small
    muscles it is of the springs' order), with each world's own dt (``dt x dt_scale``). ``kind``
    "spectral": each world's :func:`spectral_stability_bounds` instead (dt_max: the dt at which the
    first world reaches its own; ``bounds``: those bounds, if already computed)."""
    if kind == "spectral":
        h = spectral_stability_bounds(model) if bounds is None else np.asarray(bounds, float)
        dts = model.world_dt_scale.numpy().astype(float)
        scale = np.broadcast_to(dts, model.world_count) if len(dts) == 1 else dts
        lim = h / scale
        if world is not None:
            lim = lim[world:world + 1]
        return StabilityReport(dt, float(lim.min()) if len(lim) else np.inf, np.inf, -1, "spectral")
    w2, dmp, free, pw = _particle_bounds(model)
    if world is not None:
        free &= pw == world
    if not free.any():
        return StabilityReport(dt, np.inf, np.inf, -1)
    # a world stepping with dt x dt_scale: compare dt with the bound divided by its scale
    dts = model.world_dt_scale.numpy().astype(float)
    scale = dts[pw % len(dts)]
    w2 = np.where(free, w2, 0.0) * scale ** 2
    node = int(np.argmax(w2))
    dt_max = 2.0 / np.sqrt(w2[node]) if w2[node] > 0 else np.inf
    dmp = np.where(free, dmp / scale, np.inf)
    return StabilityReport(dt, float(dt_max), float(dmp.min()), node)


def world_stability_bounds(model: Model) -> np.ndarray:
    """(world_count,) each world's explicit bound on its own time step [s]: the smaller of the
    Gershgorin spring bound 2 / omega_max and the damping bound m / sum(c) over its free particles
    (inf for a world with none), whatever its ``dt_scale``."""
    w2, dmp, free, pw = _particle_bounds(model)
    W = model.world_count
    w2max = np.zeros(W)
    np.maximum.at(w2max, pw[free], w2[free])
    dmin = np.full(W, np.inf)
    np.minimum.at(dmin, pw[free], dmp[free])
    with np.errstate(divide="ignore"):
        spring = np.where(w2max > 0, 2.0 / np.sqrt(np.maximum(w2max, 1e-300)), np.inf)
    return np.minimum(spring, dmin)


def spectral_stability_bounds(model: Model) -> np.ndarray:
    """(world_count,) each world's explicit bound on its own time step [s] from its spectrum at
    rest, what :func:`world_stability_bounds` bounds from above: lambda, the largest eigenvalue of
    M^-1 K over its free particles, K the stiffness of its springs (k n n^T along a spring and, across
    it, the geometric stiffness tension / l at its ceiling k, which a stretched spring approaches:
    k I; with the rest state's tension instead, ``bp3d_leg``'s quadratus femoris diverged at 16.1k
    substeps, its deformed state stiffer than its rest), anchors, tether and volume mode (the rank-one
    (K_v / V0) g g^T of :func:`~warpmuscle.sim.builder.volume_frequency`), M their inertia (mass
    scaling's, if any); and mu, the largest of M^-1 C, C the damping of its springs and nodes.
    Semi-implicit Euler with damping is stable on a mode of stiffness lambda and damping mu for
    h^2 lambda < 4 - 2 h mu; taking both at their largest (the worst pairing, so a bound below the
    true one), h = (sqrt(mu^2 + 4 lambda) - mu) / lambda. Lanczos (``scipy.sparse.linalg.eigsh``)
    per world on matrix-free products (no matrix is assembled); 0.1-0.9 s on the bundled muscles;
    inf for a world with no free particle.

    Gershgorin's row sums overstate the springs' lambda 2.2x on ``lhdl_hip``'s iliacus, where the
    volume mode (nearly orthogonal to the springs' stiffest modes) sets it: 1.09-1.30x larger steps
    at the same fraction on the bundled muscles; the default study at those steps moves its iliacus,
    psoas and quadratus femoris 0.065-0.13 cm from a half-step reference (0.004-0.06 at
    Gershgorin's) for 8% fewer substeps, so it is ``sweep.stability_bound = "spectral"``, not the
    default (docs/simulator.md). On a damped chain, Gershgorin's separate spring and damping
    bounds lie above the true limit; this one is exact there (tested)."""
    from scipy.sparse.linalg import LinearOperator, eigsh

    N, W = model.particle_count, model.world_count
    q = model.particle_q0.numpy().astype(float)
    m = _inertia(model)
    free = model.particle_inv_mass.numpy() > 0
    pw = model.particle_world.numpy()
    ij = model.spring_indices.numpy().astype(np.int64).reshape(-1, 2)
    k = model.spring_stiffness.numpy().astype(float)
    c = model.spring_damping.numpy().astype(float)
    kdiag = np.zeros(N)
    np.add.at(kdiag, model.anchor_particle.numpy(), model.anchor_stiffness.numpy().astype(float))
    kt = model.world_tether_stiffness.numpy().astype(float)
    kdiag += kt[pw % len(kt)]
    cd = model.world_node_damping.numpy().astype(float)
    cdiag = cd[pw % len(cd)]
    g = np.zeros_like(q)  # the volume modes' gradients dV/dx at rest
    tri = model.tri_indices.numpy().astype(np.int64).reshape(-1, 3)
    if len(tri):
        area = np.cross(q[tri[:, 1]] - q[tri[:, 0]], q[tri[:, 2]] - q[tri[:, 0]]) / 6.0
        for j in range(3):
            np.add.at(g, tri[:, j], area)
    Kv = model.world_volume_stiffness.numpy().astype(float)
    V0 = model.world_rest_volume.numpy().astype(float)
    sw = pw[ij[:, 0]] if len(ij) else np.zeros(0, np.int64)
    out = np.full(W, np.inf)
    for w in range(W):
        sel = np.flatnonzero(free & (pw == w))
        if not len(sel):
            continue
        local = np.full(N, -1, np.int64)
        local[sel] = np.arange(len(sel))
        mine = sw == w
        a, b = local[ij[mine, 0]], local[ij[mine, 1]]  # -1: a fixed end (moves nothing)
        kw, cw = k[mine], c[mine]
        s = 1.0 / np.sqrt(m[sel])
        n_free = len(sel)

        def pair(y, coef, diag):
            """M^-1/2 (sum over the world's springs of coef I on x_j - x_i, plus diag) M^-1/2 y (a
            spring's stiffness k I, its geometric stiffness at the ceiling: see above; its damping c I)."""
            x = np.zeros((n_free + 1, 3))  # the last row: a fixed particle, at rest
            x[:-1] = y.reshape(-1, 3) * s[:, None]
            f = coef[:, None] * (x[b] - x[a])
            r = np.zeros((n_free + 1, 3))
            for j in range(3):
                r[:, j] = np.bincount(b, f[:, j], n_free + 1) - np.bincount(a, f[:, j], n_free + 1)
            r = r[:-1] + diag[sel][:, None] * x[:-1]
            return (r * s[:, None]).ravel()

        a = np.where(a < 0, n_free, a)
        b = np.where(b < 0, n_free, b)
        gv = (g[sel] * s[:, None]).ravel()
        kv = float(Kv[w % len(Kv)]) / float(V0[w]) if len(tri) and V0[w] > 0 else 0.0
        shape = (3 * n_free, 3 * n_free)
        stiff = LinearOperator(shape, dtype=float,
                               matvec=lambda y: pair(y, kw, kdiag) + kv * gv * (gv @ y))
        damp = LinearOperator(shape, dtype=float, matvec=lambda y: pair(y, cw, cdiag))
        if 3 * n_free > 8:  # a fixed start: ARPACK's own is random, and the step must be the same every run
            v0 = np.random.default_rng(0).standard_normal(3 * n_free)
            lam = float(eigsh(stiff, k=1, which="LA", return_eigenvectors=False, tol=1e-6, v0=v0)[0])
            mu = float(eigsh(damp, k=1, which="LA", return_eigenvectors=False, tol=1e-6, v0=v0)[0]) \
                if (cw.any() or cdiag[sel].any()) else 0.0
        else:  # a tiny world: dense
            eye = np.eye(3 * n_free)
            lam = float(np.linalg.eigvalsh(np.stack([stiff @ e for e in eye], axis=1)).max())
            mu = float(np.linalg.eigvalsh(np.stack([damp @ e for e in eye], axis=1)).max())
        mu = max(mu, 0.0)
        if lam > 0:
            out[w] = (np.sqrt(mu * mu + 4.0 * lam) - mu) / lam
        elif mu > 0:
            out[w] = 2.0 / mu
    return out


def _volume_omega2(model: Model) -> np.ndarray:
    """(world_count,) omega_p^2 of each world's volume mode at rest [rad^2/s^2], with the particles'
    inertia (their masses unless mass scaling raised them)."""
    from .builder import volume_frequency

    out = np.zeros(model.world_count)
    if not model.tri_indices.shape[0]:
        return out
    q = model.particle_q0.numpy().astype(float)
    tri = model.tri_indices.numpy()
    tw = model.tri_world.numpy()
    m = _inertia(model)
    inv = model.particle_inv_mass.numpy()
    K = model.world_volume_stiffness.numpy()
    V0 = model.world_rest_volume.numpy()
    pw = model.particle_world.numpy()
    for w in range(model.world_count):
        sel = pw == w
        idx = np.flatnonzero(sel)
        F = tri[tw == w] - idx[0] if len(idx) else tri[:0]
        out[w] = volume_frequency(float(K[w % len(K)]), q[sel], F, m[sel], inv[sel], float(V0[w])) ** 2
    return out


class _Solver:
    """Shared parts of the solvers: per-world status (divergence), peak speed, volume, contacts.

    The sweep and the benchmarks talk to a solver through its methods (:meth:`alive`,
    :meth:`reset_peak_speed`, :meth:`peak_speed`, :meth:`status`), never through its arrays."""

    name = "base"

    def __init__(self, model: Model):
        self.model = model
        m = model
        self.world_status = wp.zeros(m.world_count, dtype=wp.int32, device=m.device)
        self.world_status_step = wp.full(m.world_count, -1, dtype=wp.int32, device=m.device)
        self.world_peak_speed = wp.zeros(m.world_count, dtype=float, device=m.device)
        self.world_volume = wp.zeros(m.world_count, dtype=float, device=m.device)
        self.world_contact_count = wp.zeros(m.world_count, dtype=wp.int32, device=m.device)
        self.steps = 0
        self.bone_X = wp.zeros(max(m.bone_count, 1), dtype=wp.transform, device=m.device)
        self.bone_X_inv = wp.zeros(max(m.bone_count, 1), dtype=wp.transform, device=m.device)
        self.substep = wp.zeros(2, dtype=wp.int32, device=m.device)  #: [in this frame, in all], on the device
        self._damp = {}  #: dt -> damping factors (damping_factor)
        # settling (see begin_window / end_window): per-fibre lengths and references, per-world residuals
        nf = max(m.fibre_count, 1)
        self.fibre_length = wp.zeros(nf, dtype=float, device=m.device)
        self.fibre_length_ref = wp.zeros(nf, dtype=float, device=m.device)
        self.particle_q_ref = wp.zeros(m.particle_count, dtype=wp.vec3, device=m.device)
        self.particle_touched = wp.zeros(m.particle_count, dtype=wp.int32, device=m.device)
        self.world_residual = wp.zeros(m.world_count, dtype=float, device=m.device)
        self.world_residual_surface = wp.zeros(m.world_count, dtype=float, device=m.device)
        self.world_window_speed = wp.zeros(m.world_count, dtype=float, device=m.device)
        self.world_settled = wp.zeros(m.world_count, dtype=wp.int32, device=m.device)
        fstart = np.asarray(m.fibre_world_start if m.fibre_world_start is not None else np.zeros(m.world_count + 1))
        self.world_fibre_count = wp.array(np.diff(fstart).astype(np.float32), dtype=float, device=m.device)
        #: the stepping worlds' elements the substep kernels visit (:meth:`set_active`; all by default)
        self.active = K.ActiveSet(m)
        self.world_frame_substeps = wp.zeros(m.world_count, dtype=wp.int32, device=m.device)
        self._window_residuals = tuple(wp.zeros(m.world_count, dtype=float, device=m.device) for _ in range(3))
        self.unsettled_count = wp.zeros(1, dtype=wp.int32, device=m.device)
        self.window_alpha = wp.zeros(1, dtype=float, device=m.device)  #: alpha when the current window began
        #: the settle references, one set per test of a window (set_settle_ring; one set by default)
        self._ring = [(self.fibre_length_ref, self.particle_q_ref, self.window_alpha)]
        self._ring_touched = []  #: with more than one set, the contact marks since each set's test
        self.world_clearance = wp.zeros((m.world_count, 2), dtype=float, device=m.device)
        #: where each particle was last queried and how free of the bones, per particle and per (particle, bone)
        self.particle_contact_ref, self.particle_contact_free = K.contact_memory(m)
        self.bone_X_last = wp.zeros(max(m.bone_count, 1), dtype=wp.transform, device=m.device)  #: poses at the last contact step
        self.bones_moved = wp.ones(1, dtype=wp.int32, device=m.device)
        self.contact_skip = True  #: skip the queries of particles that cannot have reached a bone (exact)
        self.particle_carry = None  #: (particle_count,) vec3: the frame's predicted displacement (see carry)
        #: the tethers' targets at the frame's start and end (see set_tether); None: no tethers
        self.tether_from = self.tether_to = None
        self.tethered = bool(np.any(m.world_tether_stiffness.numpy() > 0))

    def check_stability(self, dt: float, warn: bool = True, kind: str = "gershgorin", bounds=None) -> StabilityReport:
        rep = stability_bound(self.model, dt, kind=kind, bounds=bounds)
        if warn and not rep.stable and self.explicit:
            warnings.warn(rep.message(), RuntimeWarning, stacklevel=2)
        return rep

    # -- what the sweep asks
    def alive(self) -> np.ndarray:
        """(world_count,) bool: worlds not flagged diverged."""
        return ~np.isin(self.world_status.numpy(), DIVERGED)

    def reset_peak_speed(self) -> None:
        """Start a new window of :meth:`peak_speed` (raised by :meth:`check_divergence`)."""
        self.world_peak_speed.zero_()

    def peak_speed(self) -> np.ndarray:
        """(world_count,) the fastest live particle's speed seen since :meth:`reset_peak_speed` [m/s]."""
        return self.world_peak_speed.numpy().astype(float)

    def contact_counts(self) -> np.ndarray:
        """(world_count,) contact resolutions so far."""
        return self.world_contact_count.numpy()

    def volume(self, state: State) -> np.ndarray:
        """(world_count,) enclosed volume of each world's surface [m^3]."""
        K.launch_eval_world_volume(self.model, state.particle_q, self.world_volume)
        return self.world_volume.numpy().astype(float)

    def bones(self, control: Control) -> None:
        """Evaluate every bone's pose for this step (once per bone) into ``bone_X``."""
        if self.model.bone_count:
            K.launch_eval_bone_transforms(self.model, control, self.bone_X, self.bone_X_inv)

    def collide(self, state: State, control: Control) -> None:
        if self.model.bone_count == 0:
            return
        self.bones(control)
        K.launch_solve_bone_contacts(self.model, state, self.world_status, self.bone_X, self.bone_X_inv,
                                     self.bone_X_last, self.bones_moved, self.world_contact_count, self.particle_touched,
                                     self.particle_contact_ref, self.particle_contact_free, self.contact_skip,
                                     active=self.active)

    def check_divergence(self, state: State) -> None:
        K.launch_eval_divergence(self.model, state, self.substep, self.world_status, self.world_status_step,
                                 self.world_peak_speed)

    def _count(self) -> None:
        K.launch_count_substep(self.model, self.substep)
        self.steps += 1

    # -- frames, ramps and settling, all on the device (capturable)
    def begin_frame(self) -> None:
        """The frame's substep counter back to 0 (the total goes on)."""
        K.launch_begin_frame(self.model, self.substep, self.world_status)

    def set_carry(self, displacement) -> None:
        """The predicted displacement [m] (particle_count, 3) of every particle over the next frame,
        which :meth:`carry` applies as the bones move (None or zeros: no warm start)."""
        d = np.zeros((self.model.particle_count, 3), np.float32) if displacement is None else \
            np.asarray(displacement, np.float32)
        if self.particle_carry is None:
            self.particle_carry = wp.zeros(self.model.particle_count, dtype=wp.vec3, device=self.model.device)
        self.particle_carry.assign(d)

    def set_tether(self, start, end) -> None:
        """The tether targets [m] (particle_count, 3) of the next frame: where the kinematic blend puts
        every particle at the frame's start and at its end (they move with the bones' alpha). Only
        in a model with tethers (``SimParams.tether_stiffness`` > 0); the arrays keep their place, so
        captured blocks stay valid."""
        if not self.tethered:
            return
        n = self.model.particle_count
        if self.tether_from is None:
            self.tether_from = wp.zeros(n, dtype=wp.vec3, device=self.model.device)
            self.tether_to = wp.zeros(n, dtype=wp.vec3, device=self.model.device)
        self.tether_from.assign(np.asarray(start, np.float32).reshape(n, 3))
        self.tether_to.assign(np.asarray(end, np.float32).reshape(n, 3))

    def carry(self, state: State, ramp: int) -> None:
        """Move the free particles by the share of the frame's predicted displacement the bones made
        in the substep just taken (nothing once the bones have arrived, or without :meth:`set_carry`)."""
        if self.particle_carry is not None:
            K.launch_apply_carry(self.model, state, self.world_status, self.substep, ramp, self.particle_carry,
                                 active=self.active)

    def ramp(self, control: Control, ramp: int) -> None:
        """Set ``control``'s alpha for the frame's next substep from the device counter (bones
        arrive after ``ramp`` substeps, smoothly)."""
        K.launch_eval_ramp_alpha(self.model, self.substep, ramp, control.bone_alpha)

    def set_settle_ring(self, count: int) -> None:
        """Keep ``count`` sets of settle references (fibre lengths, positions, contact marks, the
        bones' alpha), one per test of a window tested ``count`` times (a sliding window:
        :meth:`end_window` with ``slot`` k measures against the references set ``count`` tests ago).
        1 (the default): one set, each window after the last."""
        count = int(count)
        if count < 1:
            raise ParameterError(f"the settle ring needs at least one set, got {count}")
        m = self.model
        nf = max(m.fibre_count, 1)
        self._ring = [(self.fibre_length_ref, self.particle_q_ref, self.window_alpha)] + [
            (wp.zeros(nf, dtype=float, device=m.device), wp.zeros(m.particle_count, dtype=wp.vec3, device=m.device),
             wp.zeros(1, dtype=float, device=m.device)) for _ in range(count - 1)]
        self._ring_touched = [wp.zeros(m.particle_count, dtype=wp.int32, device=m.device)
                              for _ in range(count)] if count > 1 else []

    def begin_window(self, state: State) -> None:
        """Start a settling window: fibre lengths and positions of ``state`` become the references
        (of every set of the settle ring)."""
        m = self.model
        K.launch_eval_fibre_lengths(m, state.particle_q, self.fibre_length_ref)
        wp.copy(self.particle_q_ref, state.particle_q)
        self.window_alpha.zero_()  # a new frame's bones are about to move
        for lengths, q, alpha in self._ring[1:]:
            wp.copy(lengths, self.fibre_length_ref)
            wp.copy(q, state.particle_q)
            alpha.zero_()
        for t in self._ring_touched:
            t.zero_()

    def end_window(self, state: State, control: Control, window_time: float, tol_length: float,
                   tol_speed: float, freeze: bool = True, rms: bool = False, slot: int = 0) -> None:
        """End a window of ``window_time`` [s]: flag diverged worlds, measure each world's residuals
        over the window (largest change rate of a fibre's length, or with ``rms`` the root mean square
        of its fibres' rates; largest mean speed of a surface vertex and of any particle [m/s]),
        decide which worlds are settled and count the live ones
        that are not (:meth:`unsettled`); the references move to ``state``, so windows follow. With
        ``freeze`` a settled world stops stepping until the next :meth:`begin_frame`. With a settle
        ring of more than one set (:meth:`set_settle_ring`), the window is the one since the
        references of set ``slot`` were taken, and only they move to ``state``."""
        self.world_peak_speed.zero_()
        self.check_divergence(state)
        lengths, q_ref, alpha = self._ring[slot]
        touched = self.particle_touched
        if self._ring_touched:
            for t in self._ring_touched:  # every set's marks gather this test's contacts
                K.launch_fold_touched(self.model, self.particle_touched, t)
            self.particle_touched.zero_()
            touched = self._ring_touched[slot]
        K.launch_eval_settle_window(self.model, state.particle_q, touched, self.world_status,
                                    control.bone_alpha,
                                    alpha, window_time, tol_length, tol_speed, freeze, self.substep,
                                    self.fibre_length, lengths, q_ref,
                                    self._window_residuals, self.world_residual, self.world_residual_surface,
                                    self.world_window_speed, self.world_frame_substeps, self.world_settled,
                                    self.unsettled_count, world_fibre_count=self.world_fibre_count, rms=rms)

    def unsettled(self) -> int:
        """Live worlds not settled at the last :meth:`end_window` (the host's one look per block)."""
        return int(self.unsettled_count.numpy()[0])

    def set_active(self, states) -> bool:
        """Visit only the worlds that are stepping now (status 0) in the substep kernels, the others'
        particles copied from ``states[0]`` (the current state) into the other states (a substep no
        longer copies them). Bit for bit the same results; True if the set changed (a block captured
        for another set must not be replayed)."""
        m = self.model
        mask = self.world_status.numpy() == 0
        leaving = np.flatnonzero(self.active.mask & ~mask)
        if not self.active.select(mask):
            return False
        start = m.particle_world_start
        for w in leaving:
            a, n = int(start[w]), int(start[w + 1] - start[w])
            for other in states[1:]:
                wp.copy(other.particle_q, states[0].particle_q, a, a, n)
                wp.copy(other.particle_qd, states[0].particle_qd, a, a, n)
        return True

    def settle_report(self) -> dict:
        """Per world at the last window [m/s]: settled (bool), residual (fibre length change rate),
        residual_surface (surface vertex mean speed), window_speed (any particle's mean speed),
        peak_speed (fastest particle at the window's end)."""
        return {"settled": self.world_settled.numpy().astype(bool),
                "substeps": self.world_frame_substeps.numpy().astype(np.int64),
                "residual": self.world_residual.numpy().astype(float),
                "residual_surface": self.world_residual_surface.numpy().astype(float),
                "window_speed": self.world_window_speed.numpy().astype(float),
                "peak_speed": self.world_peak_speed.numpy().astype(float)}

    def clearance(self, state: State, control: Control, max_dist: float = 0.01) -> np.ndarray:
        """(world_count, 2) deepest signed distance [m] of any surface vertex (column 0) and any fibre
        node (column 1) into a bone the world may touch, bones at ``control``'s poses; negative
        inside, at most ``max_dist``. Particles of an attachment (fixed or anchored to a bone) are
        not measured against their own bone."""
        self.bones(control)
        K.launch_eval_clearance(self.model, state, self.bone_X_inv, max_dist, self.world_clearance)
        return self.world_clearance.numpy().astype(float)

    def damping_factor(self, dt: float) -> wp.array:
        """(1 or world_count,) exp(-rate dt dt_scale) per world (each world's rate of
        ``Model.world_global_damping`` over its own step; made once per dt)."""
        key = float(dt)
        if key not in self._damp:  # kept per dt: a captured block holds on to its array
            # each (1 or world_count,): one value for all worlds or one per world
            rates = self.model.world_global_damping.numpy().astype(np.float64)
            scale = self.model.world_dt_scale.numpy().astype(np.float64)
            self._damp[key] = wp.array(np.exp(-rates * (key * scale)).astype(np.float32), dtype=float,
                                       device=self.model.device)
        return self._damp[key]

    def damp(self, state: State, dt: float) -> None:
        """Global viscous damping over ``dt``: v <- v exp(-rate_w dt) with each world's rate."""
        K.launch_apply_global_damping(self.model, state, self.world_status, self.damping_factor(dt),
                                      active=self.active)

    def advance(self, state_in: State, state_out: State, control: Control, dt: float, ramp: int) -> None:
        """One substep of a sweep: :meth:`step` from ``state_in`` to ``state_out``, then :meth:`carry`
        and :meth:`damp` on ``state_out`` (a solver may do the three in fewer passes, the same
        result bit for bit)."""
        self.step(state_in, state_out, control, dt)
        self.carry(state_out, ramp)
        self.damp(state_out, dt)

    def _forces(self, state: State, control: Control) -> None:
        """Accumulate spring, anchor and pressure forces into ``state.particle_f``."""
        m = self.model
        state.particle_f.zero_()
        act = self.active
        K.launch_eval_spring_forces(m, state, state.particle_f, self.world_status, active=act)
        K.launch_eval_anchor_forces(m, state, self.world_status, self.bone_X, state.particle_f, active=act)
        if self.tether_from is not None:
            K.launch_eval_tether_forces(m, state, self.world_status, control.bone_alpha, self.tether_from,
                                        self.tether_to, state.particle_f, active=act)
        if m.tri_indices.shape[0]:
            K.launch_eval_world_volume(m, state.particle_q, self.world_volume, active=act)
            K.launch_eval_pressure_forces(m, state, self.world_volume, self.world_status, state.particle_f, active=act)

    def status(self) -> list[dict]:
        st = self.world_status.numpy()
        step = self.world_status_step.numpy()
        return [{"world": self.model.world_names[w], "status": STATUS_NAMES[int(st[w])],
                 "diverged": bool(st[w] in DIVERGED), "step": int(step[w]) if st[w] in DIVERGED else None}
                for w in range(self.model.world_count)]


class SolverSemiImplicit(_Solver):
    """Symplectic Euler on the spring forces (eq. 7-11), volume pressure, anchors; explicit, so
    stable only below :func:`stability_bound`."""

    name = "semi_implicit"
    explicit = True

    def step(self, state_in: State, state_out: State, control: Control, dt: float) -> None:
        self.bones(control)
        self._forces(state_in, control)
        K.launch_integrate_semi_implicit(self.model, state_in, state_out, self.world_status, self.bone_X, dt,
                                         active=self.active)
        self._count()

    def advance(self, state_in: State, state_out: State, control: Control, dt: float, ramp: int) -> None:
        """:meth:`step`, carry and damping in one particle pass (``advance_semi_implicit``)."""
        self.bones(control)
        self._forces(state_in, control)
        K.launch_advance_semi_implicit(self.model, state_in, state_out, self.world_status, self.substep, self.bone_X,
                                       dt, ramp, self.particle_carry, self.damping_factor(dt), active=self.active)
        self._count()


class SolverXPBD(_Solver):
    """Extended position-based dynamics (Macklin, Mueller & Chentanez 2016): springs as distance
    constraints with compliance 1/k, anchors as zero-length constraints, the volume as one hard
    constraint per world; Jacobi iterations with averaging. Unconditionally stable in dt."""

    name = "xpbd"
    explicit = False

    def __init__(self, model: Model, iterations: int = 8, relaxation: float = 1.0):
        super().__init__(model)
        if self.tethered:
            raise ParameterError("sim.tether_stiffness > 0 needs sweep.integrator = 'semi_implicit' (XPBD has no "
                                 "tether constraint)")
        self.iterations = int(iterations)
        self.relaxation = float(relaxation)
        m = model
        self.spring_lambda = wp.zeros(m.spring_count, dtype=float, device=m.device)
        self.anchor_lambda = wp.zeros(max(m.anchor_particle.shape[0], 1), dtype=float, device=m.device)
        self.particle_dq = wp.zeros(m.particle_count, dtype=wp.vec3, device=m.device)
        self.particle_grad = wp.zeros(m.particle_count, dtype=wp.vec3, device=m.device)
        self.world_volume_denominator = wp.zeros(m.world_count, dtype=float, device=m.device)
        self.particle_q_prev = wp.zeros(m.particle_count, dtype=wp.vec3, device=m.device)

    def step(self, state_in: State, state_out: State, control: Control, dt: float) -> None:
        m = self.model
        self.bones(control)
        wp.copy(self.particle_q_prev, state_in.particle_q)
        state_in.particle_f.zero_()
        K.launch_integrate_predict(m, state_in, self.world_status, self.bone_X, dt, state_out.particle_q)
        self.spring_lambda.zero_()
        self.anchor_lambda.zero_()
        for _ in range(self.iterations):
            K.launch_solve_springs_xpbd(m, state_out.particle_q, self.world_status, dt, self.relaxation,
                                        self.spring_lambda, self.particle_dq)
            K.launch_solve_anchors_xpbd(m, state_out.particle_q, self.world_status, self.bone_X, dt, self.relaxation,
                                        self.anchor_lambda, self.particle_dq)
            K.launch_apply_corrections(m, state_out.particle_q, self.particle_dq)
            if m.tri_indices.shape[0]:
                self._volume_projection(state_out)
        K.launch_update_velocity_xpbd(m, self.particle_q_prev, state_out, self.world_status, dt)
        self._count()

    def _volume_projection(self, state: State) -> None:
        m = self.model
        K.launch_eval_world_volume(m, state.particle_q, self.world_volume)
        K.launch_eval_volume_gradient(m, state.particle_q, self.particle_grad)
        K.launch_eval_volume_denominator(m, self.particle_grad, self.world_volume_denominator)
        K.launch_solve_volume_xpbd(m, state.particle_q, self.world_volume, self.world_volume_denominator,
                                   self.world_status, self.particle_dq)
        K.launch_apply_corrections(m, state.particle_q, self.particle_dq)


def make_solver(model: Model, integrator: str, **kw):
    """``"semi_implicit"`` or ``"xpbd"``."""
    from ..errors import ParameterError, suggest

    solvers = {"semi_implicit": SolverSemiImplicit, "xpbd": SolverXPBD}
    if integrator not in solvers:
        raise ParameterError(f"unknown integrator '{integrator}'{suggest(integrator, solvers)}; "
                             f"known: {', '.join(solvers)}")
    return solvers[integrator](model, **kw)
