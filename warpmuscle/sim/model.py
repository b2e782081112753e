"""Model, State and Control of the batched soft-body simulator (the Newton / MuJoCo Warp split).

Every world (a muscle, or one variant of it) lives in the same flat arrays; ``*_world_start``
arrays give each world's slice, ``*_world`` arrays each element's world.

Indexing rule for every per-world parameter array ``world_*`` of the :class:`Model` (one rule, used by
every kernel): it holds either one shared row or one row per world, and world ``w`` reads
``arr[w % arr.shape[0]]``. The builder keeps one row where all worlds agree, so a sweep widens only
what it varies. ``world_contact_start`` is an offset array (world_count + 1 entries, read ``[w]``).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import warp as wp

__all__ = ["Model", "State", "Control", "SimParams"]


@dataclass(frozen=True)
class SimParams:
    """Physical and numerical parameters of one world (defaults documented in docs/simulator.md).

    Stiffness coefficients ``c`` are the thesis's dimensionless values. Bullet's soft-body
    stiffness, which the thesis tuned them in, is normalised by mass (position based), so by default
    they are here too: a spring's stiffness is ``c * m * stiffness_frequency^2`` [N/m] with ``m`` the
    world's particle mass, which makes every muscle, large or small, equally stiff relative to its
    inertia and equally stable in dt. With ``stiffness_frequency = None`` a spring is
    ``c * stiffness_scale`` [N/m] instead. Damping coefficients are fractions of the critical damping
    of the spring (``c_s``) or of a unit spring on the node (``c_d``), the thesis's values by default.
    """

    density: float = 1060.0  #: muscle density [kg/m^3] (mass = density x rest volume, spread evenly)
    stiffness_frequency: float | None = 1500.0  #: [rad/s] omega of a unit-coefficient spring on a particle
    stiffness_scale: float = 200.0  #: [N/m] per unit coefficient, used when stiffness_frequency is None
    surface_stiffness: float = 1.0  #: edge springs of the surface (Bullet's maximum, thesis 6.1.2)
    bending_stiffness: float = 0.2  #: springs across each pair of adjacent triangles
    anchor_stiffness: float = 5.0  #: one-ring neighbours of attached vertices to their bone targets
    volume_stiffness: float = 5.0e5  #: pressure per relative volume change [Pa]
    #: [rad/s] cap of the frequency of a muscle's volume mode, omega_p^2 = (K / V0) sum_i |dV/dx_i|^2 / m_i:
    #: where volume_stiffness K would exceed it (small muscles: omega_p grows as area / volume) K is
    #: lowered for that muscle to meet it, so the pressure cannot make the explicit step unstable
    #: (bp3d_leg's gemellus, sartorius, quadratus femoris diverged at 5e5 Pa); None: no cap
    volume_frequency: float | None = 1.0e4
    gravity: tuple = (0.0, 0.0, -9.81)  #: [m/s^2]
    global_damping: float = 300.0  #: viscous settling rate of the quasi-static sweep [1/s] (dynamics only; see docs/simulator.md)
    contact_margin: float = 1.0e-3  #: particles are kept this far outside bones [m]
    contact_band: float = 5.0e-3  #: bone surfaces searched up to margin + band away [m]
    collide_fibres: bool = True  #: resolve contacts of fibre nodes too, and start them outside bones (issue 11: no fibre inside a bone)
    #: zero-length springs from every free particle to where the kinematic blend of its bones puts it
    #: (the ``kinematic`` rung's blend, carried frame to frame like the warm start), as a coefficient of
    #: the stiffness unit m omega0^2 (0: off, the default). Connective tissue holding a muscle in its bed:
    #: it gives the directions in which a muscle can slide around a bone at no cost in length a stiffness,
    #: so the quasi-static equilibrium no longer depends on the way a sweep is run (docs/simulator.md)
    tether_stiffness: float = 0.0
    fibre_pretension: float = 0.3  #: fibre springs rest at (1 - this) x their preprocessed length (resting tension)
    dt_scale: float = 1.0  #: this world steps with dt x dt_scale (semi-implicit; stability studies)
    max_speed: float = 100.0  #: a world faster than this is flagged diverged [m/s]
    #: how a network spring's coefficient becomes N/m as the fibre and slice counts change:
    #: "continuum" (default) keeps the network's stiffness per fibre cross-section and per unit length
    #: (a fibre's springs in series, the fibres in parallel; docs/simulator.md), equal to "particle"
    #: at the muscle's own fibre and slice counts; "particle": every spring c m omega0^2 with the
    #: actual particle mass m (the network stiffens or softens with the discretisation; issue 11)
    network_scaling: str = "continuum"
    model: str = "full"  #: fibre model rung: path | kinematic | surface | full | auto[:tol_cm], or "muscle=rung, ..." (docs/ladder.md)

    def replace(self, **kw) -> "SimParams":
        import dataclasses

        return dataclasses.replace(self, **kw)


@dataclass
class Model:
    """Topology, rest state and parameters of all worlds (device arrays unless noted)."""

    device: object
    world_count: int
    particle_count: int
    particle_q0: wp.array  #: (particle_count,) vec3 rest positions [m]
    particle_mass: wp.array  #: (particle_count,) [kg]
    particle_inv_mass: wp.array  #: (particle_count,) [1/kg], 0 for bone-attached particles
    particle_world: wp.array  #: (particle_count,) int32
    particle_bone: wp.array  #: (particle_count,) int32, -1 free, else the bone it is fixed to
    particle_local: wp.array  #: (particle_count,) vec3 position in that bone's frame [m]
    particle_collide: wp.array  #: (particle_count,) int32, 1 where bone contacts are resolved
    #: (particle_count,) int32: the bone a particle is fixed or anchored to (-1 free); its contacts and
    #: clearance skip that bone (an attachment lies where the segmentation put the muscle's end)
    particle_attach_bone: wp.array
    particle_kind: wp.array  #: (particle_count,) int32: 0 surface vertex, 1 fibre node, 2 other (tests)
    particle_world_start: np.ndarray  #: (world_count + 1,) host
    spring_indices: wp.array  #: (spring_count,) vec2i: the two particles of each spring (``numpy()``: (n, 2))
    #: (spring_count,) vec3: each spring's rest length [m], stiffness [N/m] (coefficient x its world's
    #: stiffness scale) and damping [N s/m], in one row: the force pass loads one vector per spring
    #: instead of three arrays (``spring_rest``, ``spring_stiffness``, ``spring_damping``: views of its columns)
    spring_params: wp.array
    spring_world: wp.array  #: (spring_count,) int32
    spring_world_start: np.ndarray  #: host
    spring_kind: np.ndarray  #: host (spring_count,) int8: 0 surface, 1 bending, 2 fibre, 3 slice, 4 mesh
    anchor_particle: wp.array
    anchor_bone: wp.array
    anchor_local: wp.array
    anchor_stiffness: wp.array  #: [N/m]
    tri_indices: wp.array  #: (tri_count,) vec3i, surface triangles of every world (``numpy()``: (n, 3))
    tri_world: wp.array
    world_rest_volume: wp.array  #: (world_count,) [m^3] (one row per world, read by the same rule)
    world_stiffness_scale: wp.array  #: (1 or world_count,) [N/m] per unit coefficient (already in spring_stiffness)
    world_volume_stiffness: wp.array  #: (1 or world_count,) [Pa]
    world_gravity: wp.array  #: (1 or world_count,) vec3 [m/s^2]
    world_node_damping: wp.array  #: (1 or world_count,) [N s/m]
    world_dt_scale: wp.array  #: (1 or world_count,) a world's time step is dt x this (semi-implicit)
    world_margin: wp.array  #: (1 or world_count,) contact margin [m]
    world_band: wp.array  #: (1 or world_count,) contact search band [m]
    world_max_speed: wp.array  #: (1 or world_count,) divergence limit SimParams.max_speed [m/s]
    world_global_damping: wp.array  #: (1 or world_count,) viscous settling rate SimParams.global_damping [1/s]
    world_tether_stiffness: wp.array  #: (1 or world_count,) [N/m] of each free particle's tether (0: none)
    world_contact_start: wp.array  #: (world_count + 1,) int32
    contact_bone: wp.array  #: bones each world may touch
    bone_count: int
    bone_mesh: wp.array  #: (bone_count,) uint64 wp.Mesh ids
    bone_watertight: wp.array  #: (bone_count,) int32
    bone_volume: wp.array  #: (bone_count,) uint64 wp.Volume ids of the bones' narrow-band SDFs (0: contacts query the mesh)
    bone_sdf: dict  #: {bone index: BoneSDF} (host; keeps the volumes alive)
    bone_names: list
    params: list  #: SimParams per world (host record only; kernels read the world_* arrays)
    world_names: list  #: host labels
    surface_count: np.ndarray  #: (world_count,) host: particles [start, start + n) are the surface
    meshes: list = field(default_factory=list, repr=False)  #: keeps wp.Mesh objects alive
    particle_constraint_count: wp.array | None = None  #: XPBD Jacobi averaging
    fibre_count: int = 0  #: fibres of all worlds
    fibre_world_start: np.ndarray | None = None  #: (world_count + 1,) host
    fibre_world: wp.array | None = None  #: (fibre_count,) int32
    fibre_segment_indices: wp.array | None = None  #: (segment_count, 2) int32 consecutive nodes of a fibre
    fibre_segment_fibre: wp.array | None = None  #: (segment_count,) int32 the fibre of each segment
    #: (particle_count,) [1/kg] the inverse inertia the semi-implicit step accelerates a particle
    #: with: its inverse mass, except where mass scaling (:func:`~warpmuscle.sim.solvers.scale_inertia`)
    #: gave the stiffest particles more inertia (None: ``particle_inv_mass``)
    particle_inv_inertia: wp.array | None = None
    #: (particle_count,) mass / inertia, what gravity's acceleration is multiplied by, so a particle's
    #: weight stays its own mass's (None: all 1)
    particle_gravity_scale: wp.array | None = None

    @property
    def spring_count(self) -> int:
        return int(self.spring_indices.shape[0])

    def _spring_column(self, k: int) -> wp.array:
        """Column ``k`` of ``spring_params`` as a strided float array over the same memory (a write
        through it, e.g. ``.assign``, changes what the kernels read; it keeps the storage alive)."""
        p = self.spring_params
        if p.shape[0] == 0:
            return wp.zeros(0, dtype=float, device=p.device)
        col = wp.array(ptr=p.ptr + 4 * k, shape=p.shape, strides=(12,), dtype=float, device=p.device)
        col._storage = p
        return col

    @property
    def spring_rest(self) -> wp.array:
        """(spring_count,) rest lengths [m]: ``spring_params``' first column (a view)."""
        return self._spring_column(0)

    @property
    def spring_stiffness(self) -> wp.array:
        """(spring_count,) stiffness [N/m]: ``spring_params``' second column (a view)."""
        return self._spring_column(1)

    @property
    def spring_damping(self) -> wp.array:
        """(spring_count,) damping [N s/m]: ``spring_params``' third column (a view)."""
        return self._spring_column(2)

    def state(self) -> "State":
        """A state at rest: positions ``particle_q0``, zero velocities."""
        return State(particle_q=wp.clone(self.particle_q0), particle_qd=wp.zeros_like(self.particle_q0),
                     particle_f=wp.zeros_like(self.particle_q0))

    def control(self) -> "Control":
        """Bone poses at rest (identity), with nothing moving."""
        ident = np.tile(np.array([0, 0, 0, 0, 0, 0, 1], np.float32), (max(self.bone_count, 1), 1))
        return Control(pose_prev=wp.array(ident, dtype=wp.transform, device=self.device),
                       pose_next=wp.array(ident, dtype=wp.transform, device=self.device),
                       bone_alpha=wp.ones(1, dtype=float, device=self.device))


@dataclass
class State:
    """Positions, velocities and the force buffer of every particle."""

    particle_q: wp.array  #: [m], shape (particle_count,) vec3
    particle_qd: wp.array  #: [m/s], shape (particle_count,) vec3
    particle_f: wp.array  #: [N], shape (particle_count,) vec3, scratch force buffer


@dataclass
class Control:
    """Bone poses: inside a step the bones are at ``interp(pose_prev, pose_next, alpha)``.

    ``alpha`` lives on the device (``bone_alpha``, shape (1,)), so a captured block of substeps can
    advance it without the host (:func:`warpmuscle.kernels.softbody.advance_substep`); setting
    ``control.alpha = a`` from the host writes it there."""

    pose_prev: wp.array  #: (bone_count,) transform in the world
    pose_next: wp.array
    bone_alpha: wp.array  #: (1,) float, the interpolation parameter in [0, 1]

    @property
    def alpha(self) -> float:
        return float(self.bone_alpha.numpy()[0])

    @alpha.setter
    def alpha(self, value: float) -> None:
        self.bone_alpha.fill_(float(value))

    def set_poses(self, prev: np.ndarray, nxt: np.ndarray) -> None:
        """Set (bone_count, 7) float poses ``(px, py, pz, qx, qy, qz, qw)`` (Warp's order)."""
        self.pose_prev.assign(np.asarray(prev, np.float32))
        self.pose_next.assign(np.asarray(nxt, np.float32))
