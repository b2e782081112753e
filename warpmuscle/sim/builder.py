"""Pack muscles x variants ("worlds") and their bones into one :class:`~warpmuscle.sim.model.Model`."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import warp as wp

from ..errors import ParameterError
from ..preprocess.mesh import edge_topology
from .model import Model, SimParams

__all__ = ["ModelBuilder", "WorldSpec", "SPRING_KINDS"]

#: spring kind codes in Model.spring_kind
SPRING_KINDS = {"surface": 0, "bending": 1, "fibre": 2, "slice": 3, "mesh": 4}


@dataclass
class WorldSpec:
    """One world: a muscle surface (rest frame), optional fibre network, attachments, parameters."""

    name: str
    vertices: np.ndarray  #: (v, 3) surface at rest [m]
    faces: np.ndarray  #: (f, 3) closed, outward
    attachments: list  #: [(vertex ids, bone index, (R, t) bone rest pose)] — fixed to bones
    params: SimParams = field(default_factory=SimParams)
    fibres: object = None  #: MuscleFibres (its network) or None for a surface-only world
    contact_bones: list = field(default_factory=list)  #: bone indices this world may touch
    spring_damping_ratio: float = 0.05  #: thesis c_s as a fraction of critical damping
    node_damping_ratio: float = 0.00003  #: thesis c_d likewise
    extra_particles: np.ndarray | None = None  #: (p, 3) extra free particles (tests)
    extra_springs: np.ndarray | None = None  #: (s, 2) springs between any particles of the world (tests)
    extra_rest: np.ndarray | None = None
    extra_stiffness: np.ndarray | None = None
    particle_mass: float | None = None  #: override: every particle this mass [kg] (tests)
    #: [(particle ids, bone, (R, t)[, stiffness factor])] soft zero-length anchors to bones (the factor
    #: scales ``anchor_stiffness`` for those particles; default 1)
    holds: list = field(default_factory=list)
    fibre_nodes: np.ndarray | None = None  #: (S * F, 3) rest positions replacing the network's nodes (e.g. moved out of bones)
    #: (n_fibres, n_slices) at which the network's coefficients hold as given (the muscle's own
    #: preprocessing parameters); None: the network's own counts. Used by ``network_scaling = "continuum"``
    reference_counts: tuple | None = None
    #: surface vertex count at which the spring unit ``m omega0^2`` holds (``network_scaling =
    #: "continuum"``): a finer or coarser surface of the same muscle then keeps every spring's N/m,
    #: as a spring membrane's modulus does not depend on its edge length (and each anchor its N/m);
    #: None: the surface's own count
    reference_vertices: int | None = None


def _bending_pairs(faces: np.ndarray) -> np.ndarray:
    """For each edge shared by two triangles, the two vertices opposite it."""
    edges, fe, use = edge_topology(faces)
    flat = fe.reshape(-1)
    order = np.argsort(flat, kind="stable")
    starts = np.concatenate([[0], np.cumsum(use)])
    two = np.flatnonzero(use == 2)
    a, b = order[starts[two]], order[starts[two] + 1]  # face*3 + corner (corner opposite the edge)
    fa, ca, fb, cb = a // 3, a % 3, b // 3, b % 3
    return np.stack([faces[fa, ca], faces[fb, cb]], axis=1), edges


class ModelBuilder:
    """Collects bones (shared by all worlds) and worlds, then :meth:`finalize` packs them."""

    def __init__(self):
        self.bones = []  # (name, vertices (body frame), faces, watertight)
        self.worlds: list[WorldSpec] = []

    def add_bone(self, name: str, vertices, faces, watertight: bool | None = None, sdf=None) -> int:
        """Add a rigid bone (mesh in its body frame, or None for a body without a mesh, which can
        carry attachments but no contacts); returns its index. ``sdf``: a
        :class:`~warpmuscle.kernels.sdf.BoneSDF` of the same mesh (body frame) that the contacts
        then query instead of the mesh (the clearance is still measured on the mesh)."""
        self.bone_sdf = getattr(self, "bone_sdf", {})
        if sdf is not None:
            self.bone_sdf[len(self.bones)] = sdf
        if vertices is None:
            self.bones.append((name, None, None, False))
            return len(self.bones) - 1
        v = np.asarray(vertices, float)
        f = np.asarray(faces, np.int64)
        if watertight is None:
            _, _, use = edge_topology(f)
            watertight = bool((use == 2).all())
        self.bones.append((name, v, f, bool(watertight)))
        return len(self.bones) - 1

    def add_world(self, spec: WorldSpec) -> int:
        for ids, bone, _ in spec.attachments:
            if not 0 <= bone < len(self.bones):
                raise ParameterError(f"world '{spec.name}': attachment bone {bone} does not exist")
        for b in spec.contact_bones:
            if not 0 <= b < len(self.bones) or self.bones[b][1] is None:
                raise ParameterError(f"world '{spec.name}': contact bone {b} does not exist or has no mesh")
        self.worlds.append(spec)
        return len(self.worlds) - 1

    def replicate(self, spec: WorldSpec, params_list: list, names: list | None = None) -> list:
        """Add one world per SimParams in ``params_list`` (variants of one muscle)."""
        import dataclasses

        out = []
        for k, p in enumerate(params_list):
            nm = names[k] if names else f"{spec.name}#{k}"
            out.append(self.add_world(dataclasses.replace(spec, params=p, name=nm)))
        return out

    # ------------------------------------------------------------------ finalize
    def finalize(self, device=None) -> Model:
        if not self.worlds:
            raise ParameterError("the model has no world")
        device = wp.get_device(device)
        parts = [self._world_arrays(w, k) for k, w in enumerate(self.worlds)]
        pstart = np.concatenate([[0], np.cumsum([p["q0"].shape[0] for p in parts])])
        sstart = np.concatenate([[0], np.cumsum([p["springs"].shape[0] for p in parts])])

        def cat(key, offset=None):
            arrs = []
            for k, p in enumerate(parts):
                a = p[key]
                if offset is not None:
                    a = a + pstart[k]
                arrs.append(a)
            return np.concatenate(arrs)

        W = len(self.worlds)
        q0 = cat("q0")
        springs = cat("springs", offset=True)
        tris = cat("tris", offset=True)
        anchors_p = cat("anchor_particle", offset=True)
        # per-world parameter rows: one shared row unless worlds differ
        def rows(fn, dtype=float):
            vals = [fn(w.params) for w in self.worlds]
            if all(np.array_equal(np.asarray(v), np.asarray(vals[0])) for v in vals):
                vals = vals[:1]
            return np.asarray(vals, dtype)

        cstart = np.concatenate([[0], np.cumsum([len(w.contact_bones) for w in self.worlds])]).astype(np.int32)
        contact = np.asarray([b for w in self.worlds for b in w.contact_bones] or [0], np.int32)
        meshes, ids, tight = [], [], []
        sdfs = dict(getattr(self, "bone_sdf", {}))
        for name, v, f, wt in self.bones:
            if v is None:
                ids.append(0)
                tight.append(0)
                continue
            pts = wp.array(v.astype(np.float32), dtype=wp.vec3, device=device)
            idx = wp.array(f.astype(np.int32).reshape(-1), dtype=wp.int32, device=device)
            m = wp.Mesh(points=pts, indices=idx, support_winding_number=True)
            meshes.append((m, pts, idx))
            ids.append(m.id)
            tight.append(1 if wt else 0)
        counts = np.zeros(len(q0), np.float32)
        np.add.at(counts, springs.reshape(-1), 1)
        np.add.at(counts, anchors_p, 1)

        def arr(a, dtype):
            return wp.array(a, dtype=dtype, device=device)

        def collapse(vals):
            a = np.asarray(vals, np.float32)
            return a[:1] if np.all(a == a[0]) else a

        node_damp = collapse([p["node_damping"] for p in parts])
        # fibres: one polyline per fibre (its nodes slice after slice), numbered over all worlds
        fstart = np.concatenate([[0], np.cumsum([p["fibre_count"] for p in parts])]).astype(np.int64)
        seg = np.concatenate([p["fibre_segments"] + pstart[k] for k, p in enumerate(parts)]).astype(np.int32)
        seg_fibre = np.concatenate([p["fibre_segment_fibre"] + fstart[k] for k, p in enumerate(parts)]).astype(np.int32)
        fibre_world = np.repeat(np.arange(W), np.diff(fstart)).astype(np.int32)
        return Model(
            device=device, world_count=W, particle_count=len(q0),
            particle_q0=arr(q0.astype(np.float32), wp.vec3),
            particle_mass=arr(cat("mass").astype(np.float32), float),
            particle_inv_mass=arr(cat("inv_mass").astype(np.float32), float),
            particle_world=arr(np.repeat(np.arange(W), np.diff(pstart)).astype(np.int32), wp.int32),
            particle_bone=arr(cat("bone").astype(np.int32), wp.int32),
            particle_local=arr(cat("local").astype(np.float32), wp.vec3),
            particle_collide=arr(cat("collide").astype(np.int32), wp.int32),
            particle_attach_bone=arr(cat("attach").astype(np.int32), wp.int32),
            particle_kind=arr(cat("kind_p").astype(np.int32), wp.int32),
            particle_world_start=pstart,
            spring_indices=arr(springs.astype(np.int32).reshape(-1, 2), wp.vec2i),
            spring_params=arr(np.stack([cat("rest"), cat("k"), cat("damping")], axis=1).astype(np.float32)
                              .reshape(-1, 3), wp.vec3),
            spring_world=arr(np.repeat(np.arange(W), np.diff(sstart)).astype(np.int32), wp.int32),
            spring_world_start=sstart, spring_kind=cat("kind").astype(np.int8),
            anchor_particle=arr(anchors_p.astype(np.int32), wp.int32),
            anchor_bone=arr(cat("anchor_bone").astype(np.int32), wp.int32),
            anchor_local=arr(cat("anchor_local").astype(np.float32).reshape(-1, 3), wp.vec3),
            anchor_stiffness=arr(cat("anchor_stiffness").astype(np.float32), float),
            tri_indices=arr(tris.astype(np.int32).reshape(-1, 3), wp.vec3i),
            tri_world=arr(np.concatenate([np.full(len(p["tris"]), k) for k, p in enumerate(parts)]).astype(np.int32),
                          wp.int32),
            world_rest_volume=arr(np.array([p["volume"] for p in parts], np.float32), float),
            world_stiffness_scale=arr(collapse([p["scale"] for p in parts]), float),
            world_volume_stiffness=arr(collapse([p["volume_stiffness"] for p in parts]), float),
            world_gravity=arr(rows(lambda p: p.gravity, np.float32).reshape(-1, 3), wp.vec3),
            world_node_damping=arr(node_damp.astype(np.float32), float),
            world_dt_scale=arr(rows(lambda p: p.dt_scale, np.float32), float),
            world_margin=arr(rows(lambda p: p.contact_margin, np.float32), float),
            world_band=arr(rows(lambda p: p.contact_band, np.float32), float),
            world_max_speed=arr(rows(lambda p: p.max_speed, np.float32), float),
            world_global_damping=arr(rows(lambda p: p.global_damping, np.float32), float),
            world_tether_stiffness=arr(collapse([p["tether"] for p in parts]), float),
            world_contact_start=arr(cstart, wp.int32), contact_bone=arr(contact, wp.int32),
            bone_count=len(self.bones), bone_mesh=arr(np.array(ids or [0], np.uint64), wp.uint64),
            bone_volume=arr(np.array([sdfs[k].volume.id if k in sdfs else 0 for k in range(len(self.bones))] or [0],
                                     np.uint64), wp.uint64),
            bone_sdf=sdfs,
            bone_watertight=arr(np.array(tight or [0], np.int32), wp.int32),
            bone_names=[b[0] for b in self.bones], params=[w.params for w in self.worlds],
            world_names=[w.name for w in self.worlds],
            surface_count=np.array([len(w.vertices) for w in self.worlds]), meshes=meshes,
            particle_constraint_count=arr(counts, float),
            fibre_count=int(fstart[-1]), fibre_world_start=fstart,
            fibre_world=arr(fibre_world if len(fibre_world) else np.zeros(1, np.int32), wp.int32),
            fibre_segment_indices=arr(seg.reshape(-1, 2), wp.int32),
            fibre_segment_fibre=arr(seg_fibre, wp.int32))

    def _world_arrays(self, w: WorldSpec, index: int) -> dict:
        p = w.params
        V = np.asarray(w.vertices, float)
        F = np.asarray(w.faces, np.int64)
        nodes = np.zeros((0, 3)) if w.fibres is None else np.asarray(
            w.fibres.network.nodes if w.fibre_nodes is None else w.fibre_nodes, float)
        extra = np.zeros((0, 3)) if w.extra_particles is None else np.asarray(w.extra_particles, float)
        q0 = np.concatenate([V, nodes, extra])
        N = len(q0)
        vol = float(np.einsum("ij,ij->i", V[F[:, 0]], np.cross(V[F[:, 1]], V[F[:, 2]])).sum() / 6.0) if len(F) else 0.0
        if len(F) and vol <= 0:
            raise ParameterError(f"world '{w.name}': the surface encloses no positive volume (faces inward?)")
        total_mass = p.density * vol if vol > 0 else p.density * 1e-6
        mass = np.full(N, total_mass / N if w.particle_mass is None else float(w.particle_mass))
        bone = np.full(N, -1)
        local = np.zeros((N, 3))
        for ids, b, (R, t) in w.attachments:
            ids = np.asarray(ids, np.int64)
            bone[ids] = b
            local[ids] = (q0[ids] - t) @ np.asarray(R)
        inv_mass = np.where(bone >= 0, 0.0, 1.0 / mass)
        springs, rest, stiff, kind = [], [], [], []
        if len(F):
            bend, edges = _bending_pairs(F)
            springs += [edges, bend]
            stiff += [np.full(len(edges), p.surface_stiffness), np.full(len(bend), p.bending_stiffness)]
            kind += [np.full(len(edges), 0), np.full(len(bend), 1)]
        if w.fibres is not None:
            net = w.fibres.network
            off = len(V)
            springs += [net.springs + off, np.stack([net.mesh_springs[:, 0] + off, net.mesh_springs[:, 1]], 1)]
            stiff += [net.spring_stiffness, net.mesh_spring_stiffness]
            kind += [np.where(net.spring_kind == 0, 2, 3), np.full(len(net.mesh_springs), 4)]
        if w.extra_springs is not None:
            springs.append(np.asarray(w.extra_springs, np.int64))
            stiff.append(np.asarray(w.extra_stiffness, float))
            kind.append(np.full(len(w.extra_springs), 2))
        springs = np.concatenate(springs) if springs else np.zeros((0, 2), np.int64)
        stiff = np.concatenate(stiff) if stiff else np.zeros(0)
        kind = np.concatenate(kind) if kind else np.zeros(0)
        rest = np.linalg.norm(q0[springs[:, 1]] - q0[springs[:, 0]], axis=1)
        if w.extra_springs is not None and w.extra_rest is not None:
            rest[-len(w.extra_springs):] = w.extra_rest
        if p.fibre_pretension and w.fibres is not None:
            # the network's along-fibre springs only (test springs keep their rest lengths)
            n_net = len(springs) - (0 if w.extra_springs is None else len(w.extra_springs))
            fibre = np.zeros(len(springs), bool)
            fibre[:n_net] = kind[:n_net] == 2
            rest = np.where(fibre, rest * (1.0 - p.fibre_pretension), rest)
        # stiffness per unit coefficient [N/m]: mass-normalised (Bullet-like) or absolute
        factor, n_ref = network_scaling(p.network_scaling, w, kind, N)
        if w.reference_vertices is not None and p.network_scaling == "continuum" and len(V):
            if int(w.reference_vertices) < 4:
                raise ParameterError(f"world '{w.name}': reference_vertices must be >= 4, got {w.reference_vertices}")
            n_ref += int(w.reference_vertices) - len(V)  # the unit at the reference surface's particle mass
        m_ref = mass[0] if n_ref == N else mass[0] * N / n_ref  # the particle mass at the reference counts
        scale = float(m_ref * p.stiffness_frequency ** 2) if p.stiffness_frequency else float(p.stiffness_scale)
        stiff = stiff * factor
        # damping: a fraction of each spring's critical damping 2 sqrt(k m_eff), m_eff = m/2
        k_n = stiff * scale
        damping = w.spring_damping_ratio * 2.0 * np.sqrt(k_n * mass[0] / 2.0)
        # anchors: one-ring neighbours of attached vertices follow zero-length springs to their bone
        anchor_p, anchor_b, anchor_l = [], [], []
        if len(F) and w.attachments:
            edges = edge_topology(F)[0]
            taken = bone >= 0
            for ids, b, (R, t) in w.attachments:
                mask = np.zeros(N, bool)
                mask[np.asarray(ids, np.int64)] = True
                nb = np.unique(np.concatenate([edges[mask[edges[:, 0]], 1], edges[mask[edges[:, 1]], 0]]))
                nb = nb[~taken[nb]]
                taken[nb] = True
                anchor_p.append(nb)
                anchor_b.append(np.full(len(nb), b))
                anchor_l.append((q0[nb] - t) @ np.asarray(R))
        kfac = [np.ones(len(a)) for a in anchor_p]
        for h in w.holds:
            ids, b, (R, t) = h[:3]
            ids = np.asarray(ids, np.int64)
            ids = ids[bone[ids] < 0]
            anchor_p.append(ids)
            kfac.append(np.full(len(ids), h[3] if len(h) > 3 else 1.0))
            anchor_b.append(np.full(len(ids), b))
            anchor_l.append((q0[ids] - t) @ np.asarray(R))
        anchor_p = np.concatenate(anchor_p) if anchor_p else np.zeros(0, np.int64)
        anchor_b = np.concatenate(anchor_b) if anchor_b else np.zeros(0, np.int64)
        anchor_l = np.concatenate(anchor_l) if anchor_l else np.zeros((0, 3))
        if w.fibres is not None:
            S, Fn = w.fibres.network.n_slices, w.fibres.network.n_fibres
            k = np.arange((S - 1) * Fn)
            fibre_segments = np.stack([len(V) + k, len(V) + k + Fn], axis=1)
            fibre_segment_fibre = k % Fn
        else:
            Fn = 0
            fibre_segments = np.zeros((0, 2), np.int64)
            fibre_segment_fibre = np.zeros(0, np.int64)
        collide = np.concatenate([np.ones(len(V)), np.full(len(nodes), 1 if p.collide_fibres else 0),
                                  np.ones(len(extra))])
        # anchored particles follow bone-fixed targets; where a target lies inside its bone (segmentation
        # overlap) the contact and the anchor would push the particle to and fro, so an anchored
        # particle is not collided with its own bone (the contacts skip it), only with the others
        attach = bone.copy()
        attach[anchor_p] = anchor_b
        return {
            "attach": attach,
            "collide": collide,
            "kind_p": np.concatenate([np.zeros(len(V)), np.ones(len(nodes)), np.full(len(extra), 2)]),
            "fibre_count": Fn, "fibre_segments": fibre_segments, "fibre_segment_fibre": fibre_segment_fibre,
            "q0": q0, "mass": mass, "inv_mass": inv_mass, "bone": bone, "local": local,
            "springs": springs, "rest": rest, "k": k_n, "damping": damping, "kind": kind,
            "tris": F, "volume": max(vol, 1e-30),
            "volume_stiffness": volume_stiffness(p, q0, F, mass, inv_mass, max(vol, 1e-30)),
            "anchor_particle": anchor_p, "anchor_bone": anchor_b, "anchor_local": anchor_l,
            "anchor_stiffness": p.anchor_stiffness * scale * (np.concatenate(kfac) if kfac else np.zeros(0)),
            "node_damping": w.node_damping_ratio * 2.0 * np.sqrt(scale * mass[0]), "scale": scale,
            "tether": float(p.tether_stiffness) * scale,
        }


def network_scaling(mode: str, w: WorldSpec, kind: np.ndarray, n_particles: int) -> tuple[np.ndarray, int]:
    """Per-spring factor on the coefficients and the particle count at the reference counts.

    ``"particle"``: factor 1 and the actual count (each spring ``c m omega0^2``). ``"continuum"``:
    with F fibres, S slices and reference counts (F0, S0) (:attr:`WorldSpec.reference_counts`), a
    fibre's S - 1 springs in series and the F fibres in parallel keep the bundle's axial stiffness
    (and its pretension force) of the reference: fibre springs x (S - 1) F0 / ((S0 - 1) F); the slice
    springs, S parallel layers of a two-dimensional network, x S0 / S; the mesh springs, which tie the
    template's outer ring (n0 fibres at F0, n at F) to the surface, x S0 n0 / (S n),
    so their total stays. The unit m omega0^2 is taken at the reference particle count, so the
    surface keeps its springs too. At the reference counts the factors are 1: the same model as
    ``"particle"``."""
    one = np.ones(len(kind))
    if mode == "particle" or w.fibres is None:
        return one, n_particles
    if mode != "continuum":
        raise ParameterError(f"world '{w.name}': network_scaling must be 'continuum' or 'particle', got {mode!r}")
    net = w.fibres.network
    F, S = int(net.n_fibres), int(net.n_slices)
    F0, S0 = (F, S) if w.reference_counts is None else (int(w.reference_counts[0]), int(w.reference_counts[1]))
    if (F0, S0) == (F, S):
        return one, n_particles
    if F0 < 1 or S0 < 2:
        raise ParameterError(f"world '{w.name}': reference counts need >= 1 fibre and >= 2 slices, got {F0} x {S0}")
    factor = one.copy()
    factor[kind == 2] = (S - 1) * F0 / ((S0 - 1) * F)
    factor[kind == 3] = S0 / S
    # the mesh springs tie the template's outer ring to the surface: their total is kept
    outer = len(np.unique(np.asarray(net.mesh_springs)[:, 0])) / S  # tied fibres per slice
    outer0 = outer
    if F0 != F:
        from ..preprocess.templates import make_template

        outer0 = int(np.sum(make_template(w.fibres.params.template, F0).outer()))
    factor[kind == 4] = (S0 * outer0) / (S * outer)
    return factor, n_particles - F * S + F0 * S0


def volume_frequency(K: float, q0: np.ndarray, faces: np.ndarray, mass: np.ndarray, inv_mass: np.ndarray,
                     volume: float) -> float:
    """omega_p [rad/s] of the volume mode of a surface under pressure stiffness ``K`` [Pa]: the
    pressure force f_i = K (V0 - V) / V0 dV/dx_i has the rank-one stiffness (K / V0) g g^T, whose
    frequency is omega_p^2 = (K / V0) sum over free particles |g_i|^2 / m_i (g_i = dV/dx_i at rest)."""
    F = np.asarray(faces, np.int64)
    if K <= 0 or F.size == 0:
        return 0.0
    x0, x1, x2 = q0[F[:, 0]], q0[F[:, 1]], q0[F[:, 2]]
    n = np.cross(x1 - x0, x2 - x0) / 6.0
    g = np.zeros_like(q0, dtype=float)
    for k in range(3):
        np.add.at(g, F[:, k], n)
    free = inv_mass > 0
    return float(np.sqrt(K / volume * np.sum(np.sum(g[free] ** 2, axis=1) / mass[free])))


def volume_stiffness(params, q0, faces, mass, inv_mass, volume) -> float:
    """The world's volume stiffness [Pa]: ``params.volume_stiffness``, lowered where its volume mode
    would be faster than ``params.volume_frequency`` (see :class:`~warpmuscle.sim.SimParams`)."""
    K = float(params.volume_stiffness)
    cap = getattr(params, "volume_frequency", None)
    if cap is None or K <= 0:
        return K
    om = volume_frequency(K, np.asarray(q0, float), faces, np.asarray(mass, float), np.asarray(inv_mass), volume)
    return K if om <= cap else K * (cap / om) ** 2
