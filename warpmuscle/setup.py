"""A scene resolved once into plain data for the simulator: bones and per-muscle setups.

Data flows down: ``scene -> setup -> sim``. :func:`resolve_muscle` evaluates a scene's rules for one
muscle (attachment areas, holds at via points, the bones it can reach) exactly once per scene
object; :func:`resolve_bones` loads every body's bone mesh once. :func:`build_scene_model` packs
these plain setups into a :class:`~warpmuscle.sim.Model`; ``warpmuscle.sim`` itself knows arrays,
never scenes.

A :class:`~warpmuscle.scene.Scene` is immutable after loading, so the memo is keyed by the scene
object (weakly: it goes when the scene goes).
"""

from __future__ import annotations

import weakref
from dataclasses import dataclass, field

import numpy as np

__all__ = ["BoneSetup", "MuscleSetup", "resolve_bones", "resolve_muscle", "resolve_muscles", "fibre_nodes_outside_bones",
           "build_scene_model", "preprocess_setup", "held_slices"]


@dataclass(frozen=True)
class BoneSetup:
    """One body of the scene as the simulator sees it: its bone mesh in the body frame, if any."""

    name: str
    vertices: np.ndarray | None  #: (v, 3) in the body frame [m], or None for a body without a mesh
    faces: np.ndarray | None  #: (f, 3) int
    watertight: bool = False


@dataclass(frozen=True)
class MuscleSetup:
    """One muscle, resolved: surface, attachment vertex ids, holds and reachable bones (plain data)."""

    name: str
    mesh: object  #: :class:`~warpmuscle.preprocess.Mesh`, the surface in the rest frame [m]
    origin_body: str
    insertion_body: str
    origin_ids: np.ndarray  #: (n_o,) surface vertex ids fixed to the origin body
    insertion_ids: np.ndarray  #: (n_i,) surface vertex ids fixed to the insertion body
    params: object  #: :class:`~warpmuscle.preprocess.PreprocessParams`
    rest_poses: dict  #: {body: (R (3, 3), t (3,))} rest poses of the bodies named here
    holds: tuple = ()  #: ((vertex ids, body), ...) soft zero-length anchors to bones (via points)
    #: indices into ``holds`` of those on a sesamoid bone (the patella in the quadriceps tendon): there
    #: the fibres of the slice through the ring are held too (:func:`held_slices`), not only the surface
    section_holds: tuple = ()
    reachable_bones: tuple = ()  #: bodies (with meshes) the muscle may touch, in scene order
    reach_sweeps: dict = field(default_factory=dict)  #: {body: first sweep where it is in reach}
    reach_boxes: dict = field(default_factory=dict)  #: {body: (lo (3,), hi (3,))} the muscle's swept box in that body's frame [m]
    #: (n_fibres, n_slices) at which the network's coefficients hold: the scene's counts as written
    #: (an override of n_fibres / n_slices discretises the same muscle); None: ``params``' counts
    network_reference: tuple | None = None
    #: surface vertex count at which the springs' N/m hold (a resampled mesh of the same muscle); None: its own
    surface_reference: int | None = None


_MUSCLES: "weakref.WeakKeyDictionary" = weakref.WeakKeyDictionary()
_BONES: "weakref.WeakKeyDictionary" = weakref.WeakKeyDictionary()


def _rest(pose) -> tuple:
    return (np.asarray(pose.R[0]), np.asarray(pose.t[0]))


def resolve_muscle(scene, name: str) -> MuscleSetup:
    """The plain setup of scene muscle ``name``, evaluated once per scene (then memoised)."""
    from .scene import attachment_ids

    memo = _MUSCLES.setdefault(scene, {})
    if name in memo:
        return memo[name]
    spec = scene.muscle(name)
    mesh = scene.muscle_mesh(name)
    o, i = attachment_ids(scene, name)
    rest = scene.skeleton.poses()
    reach = scene.reachable_bones(name)
    holds, sections = [], []
    if spec.generator is not None and spec.generator.get("hold_via_points", False):
        # a generated muscle is held at its model's via points (as tendons are by retinacula and
        # ligaments): the ring of surface vertices nearest each via point follows its bone
        k = int(spec.generator.get("n_around", 24))
        for body, pos in spec.via_points:
            pw = rest[body].apply(np.asarray(pos)[None])[0, 0]
            holds.append((np.argsort(np.linalg.norm(mesh.vertices - pw, axis=1))[:k], body))
    for body in spec.sesamoid_bodies:
        # a sesamoid bone (inside the tendon: the patella) holds the whole section, fibres included:
        # at the rings of its via points, or (no via point on it) the surface within
        # SESAMOID_DISTANCE of it at rest
        on = [j for j, (_, b) in enumerate(holds) if b == body]
        if not on:
            on = [len(holds)]
            holds.append((_sesamoid_ring(scene, name, mesh, body, rest, np.concatenate([o, i])), body))
        sections += on
    bodies = {spec.origin_body, spec.insertion_body} | {b for _, b in holds} | set(reach)
    setup = MuscleSetup(name=name, mesh=mesh, origin_body=spec.origin_body, insertion_body=spec.insertion_body,
                        origin_ids=np.asarray(o), insertion_ids=np.asarray(i), params=spec.params,
                        rest_poses={b: _rest(rest[b]) for b in bodies}, holds=tuple(holds), section_holds=tuple(sections),
                        reachable_bones=tuple(reach), reach_sweeps=dict(reach),
                        reach_boxes=_reach_boxes(scene, spec, mesh.vertices, reach),
                        network_reference=spec.network_reference, surface_reference=spec.surface_reference)
    memo[name] = setup
    return setup


def _reach_boxes(scene, spec, vertices, bones, margin: float = 0.01) -> dict:
    """The muscle's rest box (inflated by ``margin``) carried by its origin and insertion bodies
    through every sweep it crosses, in each bone's own frame: where it can touch that bone."""
    lo, hi = vertices.min(axis=0) - margin, vertices.max(axis=0) + margin
    corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
    rest = scene.skeleton.poses()
    sweeps = [sw for sw in scene.sweeps if scene.crosses(spec.name, sw)] or list(scene.sweeps)[:1]
    out = {}
    for sw in sweeps:
        poses = scene.skeleton.poses(scene.sweep_q(sw))
        world = np.concatenate([poses[b].apply(rest[b].inverse_apply(corners[None])[0])
                                for b in (spec.origin_body, spec.insertion_body)], axis=1)  # (frames, 16, 3)
        for bone in bones:
            local = poses[bone].inverse_apply(world).reshape(-1, 3)
            blo, bhi = local.min(axis=0), local.max(axis=0)
            if bone in out:
                blo, bhi = np.minimum(out[bone][0], blo), np.maximum(out[bone][1], bhi)
            out[bone] = (blo, bhi)
    return out


def resolve_muscles(scene, names=None) -> dict:
    """{name: MuscleSetup} for ``names`` (default: every muscle of the scene)."""
    return {n: resolve_muscle(scene, n) for n in (names or scene.muscles)}


def resolve_bones(scene) -> tuple:
    """Every body of the scene in skeleton order as a :class:`BoneSetup` (meshes loaded once)."""
    if scene in _BONES:
        return _BONES[scene]
    out = []
    for name in scene.skeleton.order:
        if scene.bodies[name].mesh is None:
            out.append(BoneSetup(name, None, None, False))
        else:
            m = scene.bone_mesh(name)
            out.append(BoneSetup(name, m.vertices, m.faces, bool(m.report.watertight)))
    _BONES[scene] = tuple(out)
    return _BONES[scene]


def build_scene_model(bones, worlds: list, device=None, collision: str = "mesh", sdf_voxel: float = 5e-4,
                      sdf_band: float = 3e-3, cache_dir=None):
    """A Model of ``bones`` (a sequence of :class:`BoneSetup`, every one a rigid bone) and one world
    per ``(MuscleSetup, MuscleFibres or None, SimParams or None, label)`` in ``worlds``.

    Returns (model, body order). The first and last fibre slices' nodes (on the attachment areas'
    outlines) follow the bones like the areas themselves. ``collision = "sdf"``: every bone some
    world can touch gets a narrow-band sampled SDF (``sdf_voxel``, ``sdf_band`` [m]) over the union
    of those worlds' reach boxes, cached in ``cache_dir`` (:class:`~warpmuscle.kernels.sdf.BoneSDF`);
    the contacts query it, the clearance still the exact mesh. ``"mesh"``: exact mesh queries.
    """
    from .errors import ParameterError
    from .sim import ModelBuilder, SimParams, WorldSpec

    if collision not in ("mesh", "sdf"):
        raise ParameterError(f"collision must be 'mesh' or 'sdf', got {collision!r}")
    b = ModelBuilder()
    surfaces = {}
    index = {}
    regions = {}
    if collision == "sdf":
        for setup, *_ in worlds:
            for name in setup.reachable_bones:
                lo, hi = setup.reach_boxes[name]
                if name in regions:
                    lo, hi = np.minimum(regions[name][0], lo), np.maximum(regions[name][1], hi)
                regions[name] = (lo, hi)
    for bone in bones:
        sdf = None
        if bone.name in regions:
            from .kernels.sdf import BoneSDF

            sdf = BoneSDF.cached(bone.vertices, bone.faces, cache_dir, voxel=sdf_voxel, band=sdf_band,
                                 region=regions[bone.name], watertight=bone.watertight, device=device)
        index[bone.name] = b.add_bone(bone.name, bone.vertices, bone.faces,
                                      watertight=bone.watertight if bone.vertices is not None else None, sdf=sdf)
    for setup, fibres, params, label in worlds:
        mesh = setup.mesh
        po = setup.rest_poses[setup.origin_body]
        pi = setup.rest_poses[setup.insertion_body]
        att = [(setup.origin_ids, index[setup.origin_body], po), (setup.insertion_ids, index[setup.insertion_body], pi)]
        if fibres is not None:
            nv, nf, ns = len(mesh.vertices), fibres.n_fibres, fibres.n_slices
            att += [(nv + np.arange(nf), index[setup.origin_body], po),
                    (nv + (ns - 1) * nf + np.arange(nf), index[setup.insertion_body], pi)]
        holds = [(ids, index[body], setup.rest_poses[body]) for ids, body in setup.holds]
        if fibres is not None:
            for k, body in held_slices(setup, fibres):  # the fibres through a sesamoid bone's rings
                # the section's hold is as strong at any fibre count: each node's anchor carries the
                # share of the reference count's (as the network's coefficients do; 100 against 200
                # fibres moved the knee moment arm 0.126 cm with one stiffness per node, 0.004 so)
                ref = int((setup.network_reference or (nf,))[0])
                holds.append((nv + k * nf + np.arange(nf), index[body], setup.rest_poses[body], ref / nf))
        params = params or SimParams()
        nodes = None
        if fibres is not None and params.collide_fibres:
            nodes = fibre_nodes_outside_bones(fibres.network.nodes, setup, bones, params.contact_margin, surfaces,
                                              cache_dir=cache_dir)
        b.add_world(WorldSpec(name=label or setup.name, vertices=mesh.vertices, faces=mesh.faces, attachments=att,
                              params=params, fibres=fibres, fibre_nodes=nodes,
                              contact_bones=[index[n] for n in setup.reachable_bones], holds=holds,
                              reference_counts=setup.network_reference or (int(setup.params.n_fibres),
                                                                           int(setup.params.n_slices)),
                              reference_vertices=setup.surface_reference,
                              spring_damping_ratio=fibres.network.c_s if fibres is not None else 0.05,
                              node_damping_ratio=fibres.network.c_d if fibres is not None else 3e-5))
    return b.finalize(device), [bone.name for bone in bones]


def _sesamoid_ring(scene, name, mesh, body, rest, attached) -> np.ndarray:
    """Vertex ids of ``mesh`` (the muscle at rest, world frame) within ``SESAMOID_DISTANCE`` of
    ``body``'s bone at rest, attachment areas left out; refused by name when there are none."""
    from .preprocess import Mesh
    from .preprocess.attachments import distance_to_surface
    from .scene import SESAMOID_DISTANCE, SceneError

    bm = scene.bone_mesh(body)
    bone = Mesh(rest[body].apply(bm.vertices)[0], bm.faces, body, bm.report)
    d = distance_to_surface(bone, mesh.vertices, max_distance=0.05)
    ring = np.setdiff1d(np.flatnonzero(d <= SESAMOID_DISTANCE), attached)
    if not len(ring):
        raise SceneError(f"scene '{scene.name}', muscle '{name}': no vertex of its surface lies within "
                         f"{SESAMOID_DISTANCE * 1e3:g} mm of its sesamoid body '{body}' at rest (nearest "
                         f"{float(np.min(d)) * 1e3:.1f} mm); a sesamoid bone lies inside the muscle's tendon")
    return ring


def preprocess_setup(setup: MuscleSetup, params=None, cache_dir=None):
    """The fibres of a resolved muscle (:func:`warpmuscle.preprocess.preprocess` of its surface,
    attachment areas and ``params``, default its own), with a slice through each ring it is held by
    on a sesamoid bone (``slice_through``): the one way every part of the package preprocesses a
    scene's muscle."""
    from .preprocess import preprocess

    through = [setup.holds[k][0] for k in setup.section_holds]
    return preprocess(setup.mesh, {"ids": setup.origin_ids}, {"ids": setup.insertion_ids},
                      setup.params if params is None else params, cache_dir=cache_dir, slice_through=through)


def held_slices(setup: MuscleSetup, fibres) -> list:
    """[(slice index, body)] whose fibre nodes are held to a sesamoid bone: for each such ring of
    ``setup.section_holds``, the inner slice nearest its mean field value (the slice passes through
    it when the fibres come from :func:`preprocess_setup`); each slice once."""
    out = []
    values = np.asarray(fibres.slice_values, float)
    for k in setup.section_holds:
        ids, body = setup.holds[k]
        u = float(np.asarray(fibres.field.values)[np.asarray(ids)].mean())
        s = int(np.clip(np.argmin(np.abs(values - u)), 1, len(values) - 2))
        if (s, body) not in out:
            out.append((s, body))
    return out


def fibre_nodes_outside_bones(nodes: np.ndarray, setup: MuscleSetup, bones, margin: float, surfaces=None,
                              passes: int = 3, cache_dir=None) -> np.ndarray:
    """The fibre nodes at rest with every node closer than ``margin`` to (or inside) a bone the muscle
    can reach moved onto that bone's surface plus ``margin`` (segmentations overlap: up to a few mm of
    a fibre's end slices lie inside the bone they attach to). The end slices follow their bones
    rigidly, so without this they would stay inside through the whole sweep; the free nodes are also
    kept out by the contacts during the sweep (``SimParams.collide_fibres``). ``cache_dir``: the
    result is kept there (``fibre-nodes-*.npz``) under everything it reads, since every sweep of a
    muscle needs it (2.4 s for bp3d_leg's rectus femoris between patella and femur)."""
    from .h5.common import code_version
    from .scene import cached_arrays

    by_name = {b.name: b for b in bones}
    key = [code_version(), np.asarray(nodes, float), float(margin), int(passes)]
    for name in setup.reachable_bones:
        R, t = setup.rest_poses[name]
        key += [name, np.asarray(R, float), np.asarray(t, float), np.asarray(by_name[name].vertices, float),
                np.asarray(by_name[name].faces, np.int64)]
    return np.asarray(cached_arrays(cache_dir, "fibre-nodes", key, lambda: {
        "nodes": _nodes_outside(nodes, setup, by_name, margin, {} if surfaces is None else surfaces, passes)})["nodes"])


def _nodes_outside(nodes, setup: MuscleSetup, by_name: dict, margin: float, surfaces: dict, passes: int) -> np.ndarray:
    from .geometry import clear_wedged
    from .kernels.sdf import BoneSurface, signed_distance

    x = np.asarray(nodes, float).copy()
    for name in setup.reachable_bones:
        if name not in surfaces:
            R, t = setup.rest_poses[name]
            bone = by_name[name]
            surfaces[name] = BoneSurface(np.asarray(bone.vertices) @ np.asarray(R).T + t, bone.faces)
    for _ in range(passes):
        moved = False
        for name in setup.reachable_bones:
            d, cp = signed_distance(surfaces[name], x, max_dist=0.05)
            bad = d < margin * 0.999
            if not bad.any():
                continue
            delta = x[bad] - cp[bad]
            n = delta / np.maximum(np.linalg.norm(delta, axis=1, keepdims=True), 1e-12) * np.where(d[bad] < 0, -1.0, 1.0)[:, None]
            x[bad] = cp[bad] + n * margin
            moved = True
        if not moved:
            break
    # nodes between two bones (pushed out of one into the other: the rectus femoris over the
    # patella and femur of bp3d_knee) are taken out sideways; nodes already clear are not touched
    clear_wedged([surfaces[name] for name in setup.reachable_bones], x, margin, tol=margin * 1e-3)
    return x
