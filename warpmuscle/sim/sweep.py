"""Quasi-static joint sweeps: bones move frame by frame, the muscles settle at every frame.

At each frame the bones move from the previous frame's pose to the next over the first
``ramp_fraction x min_substeps`` substeps (smoothstep in time, so attached vertices start and stop
without a jump in velocity), then the worlds step on until they are *settled*: tested at the end
of every window of ``check_interval`` substeps from the first one, a world is settled when its
bones have arrived and over the window no fibre's length changed faster than ``settle_length``
[m/s] (the quantity the study measures; ``settle_fibres = "rms"``: their root mean square rate)
and no particle (surface vertex or fibre node) moved
faster than ``settle_speed`` [m/s] on average (the surface the study also uses; averaged over the
window, because a particle resting on a bone gains speed between two contact resolutions). The frame ends when every
live world is settled, or after ``max_substeps`` (rounded up to whole windows) and then up to
``refine_substeps`` more at dt/2, then (``refine_levels`` 2) up to as many more at dt/4 (windows of
the same time; contact jitter of nodes pressed against bones is set by the contact period,
docs/simulator.md); a world that has
settled stops stepping for the rest of the frame (``freeze_settled``), so each world stops where it
would stop alone, whatever else is in the batch, and settled worlds cost (almost) nothing while the
others go on. Stored per frame
and world: substeps used, the final window's residuals, settled or not, and the clearance (deepest
signed distance of surface vertices and fibre nodes into the bones). Before the first frame the
scene is brought from its rest pose to the sweep's start in steps of at most ``approach_step_deg``.

A window is one block of substeps without any host round trip (alpha, the substep counter, the
divergence and settle tests all live on the device); the host looks once per block. With
``capture`` (default) the block is replayed from Warp graphs (``wp.ScopedCapture``; CUDA graphs on
a GPU, Warp's recorded launch stream on the CPU): one unit of substeps (a contact interval and an
even number of buffer swaps, 2 substeps by default) replayed window / unit times, then the
window's end; recorded once per active set, bit-identical to the uncaptured block (tested).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np

from ..errors import ParameterError
from .model import Model
from .solvers import make_solver, scale_inertia

__all__ = ["SweepSettings", "SweepResult", "run_sweep", "run_order", "settle_scales", "poses_array", "SweepLoop", "bound_steps", "stability_bounds",
           "fixed_step"]


@dataclass(frozen=True)
class SweepSettings:
    integrator: str = "semi_implicit"  #: "semi_implicit" or "xpbd"
    dt: float = 2.0e-4  #: [s] the time step; with ``dt_bound_fraction`` the largest one
    #: > 0: a world steps at min(dt x its sim.dt_scale, this x its explicit stability bound)
    #: (``stability_bound``), so each muscle steps as far as it safely can and no further than dt;
    #: 0: every world at dt x its dt_scale (semi-implicit only)
    dt_bound_fraction: float = 0.9
    #: the explicit bound ``dt_bound_fraction`` scales: "gershgorin", the row-sum bound per
    #: particle (:func:`~warpmuscle.sim.solvers.world_stability_bounds`), or "spectral", from each
    #: world's largest stiffness and damping eigenvalues at rest
    #: (:func:`~warpmuscle.sim.solvers.spectral_stability_bounds`): 1.09-1.30x larger steps on the
    #: bundled muscles, 8% fewer substeps on the default study, but its iliacus, psoas and
    #: quadratus femoris 0.065-0.13 cm from a half-step run against 0.004-0.06 (docs/simulator.md)
    stability_bound: str = "gershgorin"
    #: with ``dt_bound_fraction``: the stiffest particles of each world, all but this quantile of
    #: its particles' own explicit bounds, step with the inertia that brings theirs up to it, so the
    #: world's step is that quantile's (mass scaling; forces and weights unchanged, so the same
    #: equilibria: :func:`~warpmuscle.sim.solvers.scale_inertia`); 1: the physical masses
    mass_scaling: float = 0.99
    min_substeps: int = 100  #: the bones arrive after ramp_fraction x this many substeps of a frame
    max_substeps: int = 3000  #: per frame (rounded up to whole settle tests: check_interval / settle_tests)
    refine_substeps: int = 8000  #: a frame still unsettled after max_substeps goes on at dt/2 for up to this many (0: off)
    #: then, still unsettled, at dt/4 for up to refine_substeps more, ... (this many halvings of dt)
    refine_levels: int = 2
    settle_length: float = 2.0e-3  #: [m/s] fibres' length change rate over a window (2e-5 m per 10 ms; see settle_fibres)
    settle_speed: float = 0.05  #: [m/s] largest mean speed over a window of any particle no bone contact moved in it
    #: each frame's ``settle_length`` divided by how much more its fibre lengths weigh in the
    #: study's smoothed moment arm than the median frame's (:func:`warpmuscle.lines.frame_leverage`),
    #: at least 1 and at most this: the two frames at each end of a sweep weigh 10-15x (the one-sided
    #: differences and the polynomial's ends), so left at the plain tolerance they stop early and
    #: move the curve's end (the default study's sartorius at the knee 0.052 cm from a 10x tighter
    #: run); 3 holds them 3x tighter (the frames next to them 1.5-2.3x), which the 10x check needs
    #: (2 is not enough: docs/simulator.md). 1 (or False): every frame at ``settle_length``, the
    #: plain rule; True (or inf): each frame's whole leverage (+36% substeps on the default study)
    settle_leverage: float | bool = 3.0
    ramp_fraction: float = 1.0  #: fraction of min_substeps over which the bones move to the new frame
    contact_interval: int = 1  #: bone contacts are resolved every this many substeps
    check_interval: int = 100  #: the settle window [substeps]: divergence and settling are tested after each
    #: settle tests per window, each over the last check_interval substeps (2: a sliding window, the
    #: same average, a frame stops up to half a window sooner; with min_substeps 50 the default
    #: study takes 11% fewer substeps: an option, docs/simulator.md); 1: once per window
    settle_tests: int = 1
    xpbd_iterations: int = 8
    approach_step_deg: float = 10.0  #: rest pose -> first frame in steps of at most this
    capture: bool = True  #: replay each window from a captured graph (False: launch it kernel by kernel)
    freeze_settled: bool = True  #: a settled world stops stepping for the rest of its frame (as it would alone)
    #: the substep kernels visit only the stepping worlds' elements (ActiveSet; bit for bit the same)
    compact: bool = True
    warm_start: bool = True  #: carry the particles along the kinematic blend of their bones as the bones move
    #: also carry on this fraction of the last frame's change of the simulation's departure from that
    #: blend (1: a secant step, each frame starts where the last two frames point; 0: off), from the
    #: sweep's third frame on
    warm_start_secant: float = 0.0
    #: what settle_length bounds: "max", the largest of a world's fibres' length change rates over
    #: the window, or "rms", their root mean square (18-56% fewer substeps, but as loose as a 4x
    #: larger max tolerance on bp3d_leg's iliacus and short head: docs/simulator.md)
    settle_fibres: str = "max"
    #: the order the frames are run in: "up" (the sweep's angles from the first, the default) or
    #: "down" (from the last); results are stored in the sweep's order either way. Where a muscle
    #: has more than one equilibrium (it can lie on either side of a bone) the two differ: the
    #: hysteresis benchmark measures by how much (docs/simulator.md)
    direction: str = "up"
    clearance_max: float = 0.01  #: [m] clearances are measured up to this distance from a bone
    collision: str = "sdf"  #: bone contacts query "sdf" (narrow-band sampled, cached) or "mesh" (exact)
    sdf_voxel: float = 5.0e-4  #: [m] voxel of the bones' narrow-band SDFs
    bone_cache: str | None = ".warpmuscle_cache/bones"  #: where the bones' SDFs are cached (None: not on disk)

    def __post_init__(self):
        if not self.dt >= 1e-7:
            raise ParameterError(f"dt must be positive and at least 1e-7 s, got {self.dt}")
        if not 0 <= self.dt_bound_fraction < 1:
            raise ParameterError(f"dt_bound_fraction must be in [0, 1) (0: off; e.g. 0.9 steps each world at "
                                 f"90% of its explicit stability bound), got {self.dt_bound_fraction}")
        if not 0 < self.mass_scaling <= 1:
            raise ParameterError(f"mass_scaling must be in (0, 1] (the quantile of a world's particles' explicit "
                                 f"bounds its step is set by; 1: the physical masses), got {self.mass_scaling}")
        if not 1 <= self.min_substeps <= self.max_substeps:
            raise ParameterError(f"need 1 <= min_substeps ({self.min_substeps}) <= max_substeps ({self.max_substeps})")
        if not 0 <= self.warm_start_secant <= 1:
            raise ParameterError(f"warm_start_secant must be in [0, 1] (0: off, 1: the full secant step), "
                                 f"got {self.warm_start_secant}")
        lev = self.settle_leverage
        if not (isinstance(lev, (bool, np.bool_)) or (isinstance(lev, (int, float, np.integer, np.floating)) and lev >= 1)):
            raise ParameterError(f"settle_leverage must be a number >= 1 (how much tighter a sweep's end frames may "
                                 f"be held: 1 = every frame at settle_length, 3 the default), true (no limit) or "
                                 f"false (1), got {lev!r}")
        if self.direction not in ("up", "down"):
            raise ParameterError(f"direction must be 'up' or 'down', got {self.direction!r}")
        if self.stability_bound not in ("spectral", "gershgorin"):
            raise ParameterError(f"stability_bound must be 'spectral' or 'gershgorin', got {self.stability_bound!r}")
        if self.settle_fibres not in ("rms", "max"):
            raise ParameterError(f"settle_fibres must be 'rms' or 'max', got {self.settle_fibres!r}")
        if self.refine_substeps < 0:
            raise ParameterError(f"refine_substeps must be >= 0, got {self.refine_substeps}")
        lv = self.refine_levels
        if isinstance(lv, bool) or not (isinstance(lv, int) and 0 <= lv <= 4):
            raise ParameterError(f"refine_levels must be an integer in 0..4 (halvings of dt), got {self.refine_levels!r}")
        n = self.settle_tests
        if isinstance(n, bool) or not isinstance(n, int) or n < 1:
            raise ParameterError(f"settle_tests must be a whole number >= 1 (1: once per window), got {n!r}")
        if self.check_interval % n or (self.check_interval // n) % math.lcm(2, self.contact_interval):
            raise ParameterError(f"settle_tests = {n} splits check_interval ({self.check_interval}) into pieces "
                                 f"that are not whole multiples of {math.lcm(2, self.contact_interval)} substeps "
                                 f"(an even number and a multiple of contact_interval {self.contact_interval}); "
                                 "use 1, or a check_interval it divides")
        if self.check_interval < 2 or self.check_interval % 2 or self.check_interval % self.contact_interval:
            raise ParameterError(f"check_interval ({self.check_interval}) must be even and a multiple of "
                                 f"contact_interval ({self.contact_interval}), e.g. 50")

    @property
    def ramp(self) -> int:
        """Substeps over which the bones move to a new frame."""
        return max(1, int(self.ramp_fraction * self.min_substeps))


@dataclass
class SweepResult:
    """Positions of every particle of every world at every frame, and how the run went."""

    angles: np.ndarray  #: (frames,) [rad]
    particle_q: np.ndarray  #: (frames, particle_count, 3) float32 [m]
    steps: np.ndarray  #: (frames,) substeps each frame took (until its last world settled)
    settled: np.ndarray  #: (frames, world_count) bool, settled at the frame's last window
    status: list  #: per world: {"world", "status", "diverged", "step"}
    volume: np.ndarray  #: (frames, world_count) enclosed volume [m^3]
    rest_volume: np.ndarray  #: (world_count,)
    wall_time: float = 0.0
    contacts: np.ndarray = field(default_factory=lambda: np.zeros(0))  #: (world_count,) contact events
    stability: object = None
    residual: np.ndarray | None = None  #: (frames, world_count) fibre length change rate over the last window [m/s]
    residual_surface: np.ndarray | None = None  #: (frames, world_count) surface vertex speed over the last window [m/s]
    peak_speed: np.ndarray | None = None  #: (frames, world_count) largest particle mean speed over the last window [m/s]
    world_steps: np.ndarray | None = None  #: (frames, world_count) substeps each world stepped in each frame
    clearance: np.ndarray | None = None  #: (frames, world_count, 2) deepest signed distance into a bone of
    #: a surface vertex [:, :, 0] and of a fibre node [:, :, 1] [m], negative inside
    world_dt: np.ndarray | None = None  #: (world_count,) each world's time step [s] (dt x its dt_scale)
    #: mass scaling per world (:func:`~warpmuscle.sim.solvers.scale_inertia`): {"scaled", "largest", "added"}
    inertia: dict | None = None

    def reordered(self, order) -> "SweepResult":
        """The same result with its frames in ``order`` (indices into the frames as run)."""
        import dataclasses

        o = np.asarray(order)
        per_frame = ("angles", "particle_q", "steps", "settled", "volume", "residual", "residual_surface",
                     "peak_speed", "world_steps", "clearance")
        return dataclasses.replace(self, **{k: getattr(self, k)[o] for k in per_frame if getattr(self, k) is not None})

    def world(self, model: Model, w: int) -> np.ndarray:
        a, b = model.particle_world_start[w], model.particle_world_start[w + 1]
        return self.particle_q[:, a:b]


def run_order(angles, settings: SweepSettings) -> np.ndarray:
    """The indices of a sweep's frames in the order ``settings.direction`` runs them."""
    n = len(angles)
    return np.arange(n) if settings.direction == "up" else np.arange(n)[::-1]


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


def stability_bounds(model: Model, bound: str = "gershgorin") -> np.ndarray:
    """(world_count,) each world's explicit bound [s]: ``bound`` "gershgorin"
    (:func:`~warpmuscle.sim.solvers.world_stability_bounds`) or "spectral"
    (:func:`~warpmuscle.sim.solvers.spectral_stability_bounds`)."""
    from .solvers import spectral_stability_bounds, world_stability_bounds

    return spectral_stability_bounds(model) if bound == "spectral" else world_stability_bounds(model)


def _bounded_steps(model: Model, dt: float, fraction: float, bound: str = "gershgorin", bounds=None) -> tuple:
    """(steps, scales), both (world_count,): min(dt x each world's dt_scale, ``fraction`` x its
    explicit stability bound) [s], and the dt_scale each world had (``bounds``: the bounds, if
    already computed)."""
    scale = np.broadcast_to(model.world_dt_scale.numpy().astype(np.float64), model.world_count)
    if bounds is None:
        bounds = stability_bounds(model, bound)
    return np.minimum(dt * scale, fraction * bounds), scale


def bound_steps(model: Model, dt: float, fraction: float, bound: str = "gershgorin", bounds=None) -> np.ndarray:
    """Set each world's ``dt_scale`` so that it steps at min(dt x its dt_scale, ``fraction`` x its
    explicit stability bound) (``Model.world_dt_scale`` becomes one value per world: the model keeps
    it, so a later fixed-dt loop on the same model steps with these scales); returns the
    (world_count,) steps [s]. ``bound``: "gershgorin" (:func:`~warpmuscle.sim.solvers.world_stability_bounds`,
    an upper bound of the stiffest mode) or "spectral" (:func:`~warpmuscle.sim.solvers.spectral_stability_bounds`,
    from the largest eigenvalues at rest, the worst pairing of stiffness and damping); a fraction
    below 1 leaves the room the muscle's deformation takes. ``bounds``: the bounds, if already
    computed."""
    import warp as wp

    h, _ = _bounded_steps(model, dt, fraction, bound, bounds)
    model.world_dt_scale = wp.array((h / dt).astype(np.float32), dtype=float, device=model.device)
    return dt * model.world_dt_scale.numpy().astype(np.float64)


def fixed_step(settings: SweepSettings, model: Model, world: int = 0) -> SweepSettings:
    """``settings`` with the step that ``world`` of ``model`` takes under them as a fixed dt
    (``dt_bound_fraction`` 0): the same run for that world, at a dt a peer engine can be given."""
    import dataclasses

    if settings.dt_bound_fraction <= 0 or settings.integrator != "semi_implicit":
        return settings
    scale_inertia(model, 1.0)  # a fixed dt steps the physical masses: their bound
    h, scale = _bounded_steps(model, settings.dt, settings.dt_bound_fraction, settings.stability_bound)
    return dataclasses.replace(settings, dt=float(h[world] / scale[world]), dt_bound_fraction=0.0, mass_scaling=1.0)


class SweepLoop:
    """The substep loop of a sweep, one settle window at a time: the loop ``warpmuscle run`` uses
    (and the throughput benchmark times). :meth:`frame` runs one frame to settling."""

    def __init__(self, model: Model, settings: SweepSettings, solver=None):
        self.model = model
        self.settings = settings
        if solver is None:
            kw = {"iterations": settings.xpbd_iterations} if settings.integrator == "xpbd" else {}
            solver = make_solver(model, settings.integrator, **kw)
        self.solver = solver
        #: (world_count,) each world's step [s]; the mass scaling of its stiffest particles
        bounded = settings.dt_bound_fraction > 0 and solver.explicit
        self.inertia = scale_inertia(model, settings.mass_scaling if bounded else 1.0)
        #: (world_count,) the explicit bounds the steps were set from (None: a fixed dt); the spectral
        #: ones take 0.1-0.9 s a muscle, so the stability report reads these rather than make them again
        self.bounds = stability_bounds(model, settings.stability_bound) if bounded else None
        if bounded:
            self.world_dt = bound_steps(model, settings.dt, settings.dt_bound_fraction, settings.stability_bound,
                                        self.bounds)
        else:
            self.world_dt = settings.dt * np.broadcast_to(model.world_dt_scale.numpy().astype(np.float64),
                                                          model.world_count).copy()
        self.s0, self.s1 = model.state(), model.state()
        self.control = model.control()
        self.window = int(settings.check_interval)
        #: settle tests per window (each against the references of ``ring`` tests ago) and the
        #: substeps between two of them
        self.ring = int(settings.settle_tests)
        self.stride = self.window // self.ring
        if self.ring > 1:
            solver.set_settle_ring(self.ring)
        self._test = 0  #: settle tests so far in this frame
        # (substeps per test, dt): the normal stride, then the refined ones (dt/2, dt/4, ...: the
        # same time between tests)
        levels = settings.refine_levels if settings.refine_substeps > 0 else 0
        self._modes = tuple((self.stride * 2 ** k, settings.dt / 2 ** k) for k in range(levels + 1))
        #: substeps of the smallest repeating piece of a window: a whole number of contact intervals
        #: and of state-buffer swaps (so every repetition is the same launch sequence)
        self.unit = math.lcm(2, int(settings.contact_interval))
        self._graphs = {}  #: (fine, the active set's sizes) -> captured unit of substeps
        self._ends = {}  #: (fine, the active set's sizes, tolerance scale) -> captured window end
        #: the fibre length tolerance of the frame being run times this (``frame(..., tolerance_scale)``)
        self.tolerance_scale = 1.0
        self.blocks = 0
        for _, dt in self._modes:
            solver.damping_factor(dt)  # made before any capture

    def _tols(self, fine: int) -> tuple:
        st = self.settings
        n, dt = self._modes[fine]
        return (n * self.ring * dt, st.settle_length * self.tolerance_scale, st.settle_speed, st.freeze_settled,
                st.settle_fibres == "rms")

    def _substeps(self, fine: int, count: int) -> None:
        """``count`` (a multiple of :attr:`unit`) substeps: bones ramped on the device, contacts
        every ``contact_interval``; no host round trip."""
        st, sol, c = self.settings, self.solver, self.control
        a, b = self.s0, self.s1
        dt = self._modes[fine][1]
        for k in range(count):
            sol.ramp(c, st.ramp)
            sol.advance(a, b, c, dt, st.ramp)  # step, carry, damping
            a, b = b, a
            if (k + 1) % st.contact_interval == 0:
                sol.collide(a, c)

    def _end(self, fine: int) -> None:
        """The window's divergence and settle tests (on the device); with a sliding window, against
        the references of the ring's set for this test (taken ``ring`` tests ago)."""
        self.solver.end_window(self.s0, self.control, *self._tols(fine), slot=self._slot)

    @property
    def _slot(self) -> int:
        return (self._test + 1) % self.ring  # the test about to end

    def _block(self, fine: int = 0) -> None:
        """One test's substeps (a window, or its share with ``settle_tests`` > 1), then the divergence
        and settle tests, launched kernel by kernel (no host round trip). ``fine``: the refinement level (2**fine times the substeps
        at dt / 2**fine, the same window time)."""
        self._substeps(fine, self._modes[fine][0])
        self._end(fine)

    def block(self, fine: int = 0) -> None:
        """Run one window. With ``settings.capture`` it is replayed from two captured graphs, one
        :attr:`unit` of substeps (replayed window / unit times) and the window's end, the same
        launches in the same order as :meth:`_block` (bit for bit). Graphs are recorded on first
        use per (mode, active set): recording costs about 0.1 ms per launch on the CPU, so a unit
        of a few substeps (not the whole window) is recorded each time the active set changes."""
        import warp as wp

        if self.settings.capture and self.blocks > 0:
            key = (fine, self.solver.active.key)
            if key not in self._graphs:
                with wp.ScopedCapture(device=self.model.device) as cap:
                    self._substeps(fine, self.unit)
                self._graphs[key] = cap.graph
            ekey = key + (self.tolerance_scale, self._slot)  # the end's launch arguments
            if ekey not in self._ends:
                with wp.ScopedCapture(device=self.model.device) as end:
                    self._end(fine)
                self._ends[ekey] = end.graph
            unit, end = self._graphs[key], self._ends[ekey]
            for _ in range(self._modes[fine][0] // self.unit):
                wp.capture_launch(unit)
            wp.capture_launch(end)
        else:
            self._block(fine)  # the first block loads the kernels; uncaptured when capture is off
        self.blocks += 1
        self._test += 1

    def frame(self, prev: np.ndarray, pose: np.ndarray, tolerance_scale: float = 1.0) -> tuple[int, bool]:
        """Move the bones from ``prev`` to ``pose`` (bones, 7) and step until every live world is
        settled or ``max_substeps`` are used; then, if some are not, the frame goes on at dt/2 for
        up to ``refine_substeps``, then at dt/4 for as many more, ... (``refine_levels`` halvings;
        only the unsettled worlds step: the settled ones are frozen). ``tolerance_scale``: this
        frame's fibre length tolerance is ``settle_length`` times this at every test within
        ``max_substeps`` but the last, and ``settle_length`` from the last on (the refinements).
        Returns (substeps, all settled)."""
        sol, st = self.solver, self.settings
        self.tolerance_scale = float(tolerance_scale)
        self.control.set_poses(prev, pose)
        sol.begin_frame()
        sol.begin_window(self.s0)
        self._test = 0
        states = (self.s0, self.s1)
        if st.compact:
            sol.set_active(states)  # every live world steps again
        n = 0
        # the normal windows up to max_substeps, then the refined ones (dt/2, dt/4, ...) up to
        # refine_substeps more each. A frame held tighter than settle_length (settle_leverage) is
        # held to the plain tolerance at its last test within max_substeps and after it, as every
        # other frame is: the tightening refines what the budget allows and never fails a frame
        tight = self.tolerance_scale
        for fine in range(len(self._modes)):
            extra = st.max_substeps if fine == 0 else st.refine_substeps
            budget = n + extra
            while n < budget:
                last = n + self._modes[fine][0] >= budget
                self.tolerance_scale = tight if fine == 0 and not last else 1.0
                self.block(fine)
                n += self._modes[fine][0]
                done = sol.unsettled() == 0  # the host's one look per block
                if st.compact:
                    sol.set_active(states)  # the frozen worlds' elements are no longer visited
                if done:
                    return n, True
        return n, False


def settle_scales(angles, settings: SweepSettings) -> np.ndarray:
    """(frames,) each frame's share of ``settle_length``: 1 / min(``settings.settle_leverage``,
    max(1, its leverage)) (:func:`warpmuscle.lines.frame_leverage` of the frames' angles in the
    order they are run); 1 everywhere with ``settle_leverage`` 1 (or False)."""
    a = np.asarray(angles, float)
    cap = leverage_cap(settings.settle_leverage)
    if cap <= 1.0 or len(a) < 3:
        return np.ones(len(a))
    from ..lines.moment_arms import frame_leverage

    return 1.0 / np.minimum(cap, np.maximum(1.0, frame_leverage(a)))


def leverage_cap(value) -> float:
    """``SweepSettings.settle_leverage`` as a number: True -> inf, False -> 1."""
    if isinstance(value, (bool, np.bool_)):
        return np.inf if value else 1.0
    return float(value)


def run_sweep(model: Model, frame_poses: np.ndarray, settings: SweepSettings = SweepSettings(), *,
              approach_poses: np.ndarray | None = None, angles=None, progress=None, solver=None,
              predicted: np.ndarray | None = None, tether: np.ndarray | None = None) -> SweepResult:
    """Run the quasi-static sweep through ``frame_poses`` (frames, bones, 7), after settling along
    ``approach_poses`` (which should start at the rest pose the model was built in).

    ``predicted`` (approach + frames, particle_count, 3) [m], optional: where each particle is
    expected at each pose (e.g. the kinematic blend of its bones, warpmuscle.ladder); each frame's
    difference of predictions is then carried along as the bones move (a warm start: the frame
    starts near its equilibrium and settles sooner; the equilibrium itself is the simulation's).
    ``tether`` (the same shape): the tether targets at each pose, in a model with tethers
    (``SimParams.tether_stiffness``); each frame's targets move from the last pose's to this one's
    with the bones."""
    import warp as wp

    t0 = time.perf_counter()
    loop = SweepLoop(model, settings, solver)
    solver = loop.solver
    spectral = solver.explicit and settings.stability_bound == "spectral"
    stab = solver.check_stability(settings.dt, kind="spectral" if spectral else "gershgorin",
                                  bounds=loop.bounds if spectral else None)
    frames, W = len(frame_poses), model.world_count
    q_out = np.zeros((frames, model.particle_count, 3), np.float32)
    steps = np.zeros(frames, np.int64)
    world_steps = np.zeros((frames, W), np.int64)
    settled = np.zeros((frames, W), bool)
    residual = np.zeros((frames, W))
    residual_surface = np.zeros((frames, W))
    peak = np.zeros((frames, W))
    clearance = np.zeros((frames, W, 2))
    vols = np.zeros((frames, W))
    seq = list(approach_poses) if approach_poses is not None else []
    n_approach = len(seq)
    seq += list(frame_poses)
    if predicted is not None and len(predicted) != len(seq):
        raise ParameterError(f"predicted positions for {len(predicted)} poses, the sweep has {len(seq)}")
    if tether is not None and len(tether) != len(seq):
        raise ParameterError(f"tether targets for {len(tether)} poses, the sweep has {len(seq)}")
    if solver.tethered and tether is None:
        raise ParameterError("the model has tethers (SimParams.tether_stiffness > 0) but no tether targets were given")
    scale = settle_scales(angles if angles is not None else np.arange(frames), settings)
    prev = seq[0]
    departure = []  # the last two sweep frames' (settled positions - predicted) [m]
    for k, pose in enumerate(seq):
        if predicted is not None:
            carry = predicted[k] - predicted[k - 1] if k > 0 else None
            if settings.warm_start_secant and len(departure) == 2 and carry is not None:
                # (a diverged world's NaNs: no carry)
                carry = carry + settings.warm_start_secant * np.nan_to_num(departure[1] - departure[0])
            solver.set_carry(carry)
        if tether is not None:
            solver.set_tether(tether[max(k - 1, 0)], tether[k])
        f = k - n_approach
        n, _ = loop.frame(prev, pose, scale[f] if f >= 0 else 1.0)
        s0 = loop.s0
        solver.collide(s0, loop.control)
        prev = pose
        if f >= 0:
            rep = solver.settle_report()
            q_out[f] = s0.particle_q.numpy()
            if predicted is not None and settings.warm_start_secant:
                departure = (departure + [q_out[f].astype(np.float64) - predicted[k]])[-2:]
            steps[f] = n
            world_steps[f] = rep["substeps"]
            settled[f] = rep["settled"] & solver.alive()
            residual[f] = rep["residual"]
            residual_surface[f] = rep["residual_surface"]
            peak[f] = rep["window_speed"]
            clearance[f] = solver.clearance(s0, loop.control, settings.clearance_max)
            vols[f] = solver.volume(s0)
            if progress is not None:
                progress(f + 1, frames)
    wp.synchronize_device(model.device)
    return SweepResult(angles=np.asarray(angles if angles is not None else np.arange(frames), float), particle_q=q_out,
                       steps=steps, settled=settled, status=solver.status(), volume=vols,
                       rest_volume=model.world_rest_volume.numpy().astype(float),
                       wall_time=time.perf_counter() - t0, contacts=solver.contact_counts(), stability=stab,
                       residual=residual, residual_surface=residual_surface, peak_speed=peak, clearance=clearance,
                       world_steps=world_steps, world_dt=loop.world_dt, inertia=loop.inertia)
