"""Scenes: what is simulated, and nothing more than the study needs.

A scene is a TOML file (in the package's ``scenes/`` folder, loaded by name, or any path) naming
bodies (bone meshes and frames), joints (hinges and slides, some coupled to others by polynomials),
sweeps (a joint driven through a range) and muscles (a mesh file or a generator, origin and
insertion bodies with attachment selections, and preprocessing overrides). A ``[scene] builder``
names a Python builder module in ``warpmuscle.scenes`` that fills in generated parts (the default
``lower_limb`` scene reads the MyoSuite leg).

Mesh paths may be absolute, relative to the scene file, ``data:<path>`` (the data bundled with the
package, see :func:`bundled_data_dir`), ``shared:<path>`` (the project's shared data folder, see
:func:`shared_data_dir`) or ``myosuite:<file>`` (a mesh of the installed ``myo-sim``).
All lengths in a scene file are in its ``units`` (``[scene] units``, default ``m``), angles in degrees
where the key ends in ``_deg``. Inside, everything is SI.

Frames: each body has a frame, placed relative to its parent's frame at zero joint values by
``pos``/``quat``; its bone mesh is given in that frame (``mesh_frame = "body"``) or in the scene's
rest (world) frame (``mesh_frame = "world"``, the default for segmented data whose meshes share
one scanner frame). Muscle meshes are always in the rest frame.
"""

from __future__ import annotations

import copy
import dataclasses
import importlib
import importlib.util
import os
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .errors import WarpMuscleError, suggest
from .paths import not_a_file
from .kinematics import Body, Joint, Pose, Skeleton
from .preprocess.mesh import UNITS, Mesh, clean_mesh, load_mesh
from .preprocess.pipeline import PreprocessParams
from .scene_types import check_scene_types

__all__ = ["SceneError", "SceneUnavailable", "Scene", "BodySpec", "MuscleSpec", "Sweep", "load_scene",
           "list_scenes", "list_builders", "scene_dir", "shared_data_dir", "bundled_data_dir", "read_mesh", "attachment_ids",
           "attachment_details", "attachment_report", "attachment_report_lines", "scene_report_lines", "auto_via_points", "generate_muscle_mesh"]


class SceneError(WarpMuscleError):
    """A scene file is invalid (the message names the file, the table and the key)."""


class SceneUnavailable(SceneError):
    """A scene needs data that is not present here (e.g. ../shared/data); skip rather than fail."""


# ----------------------------------------------------------------------------- locations

def scene_dir() -> Path:
    """The folder of the bundled scenes (the ``warpmuscle.scenes`` package), found without
    importing it: scene definitions depend on this module, never the other way round."""
    spec = importlib.util.find_spec(f"{__package__}.scenes")
    return Path(list(spec.submodule_search_locations)[0]).resolve()


def list_scenes() -> list[str]:
    """Names of the bundled scenes."""
    return sorted(p.stem for p in scene_dir().glob("*.toml"))


def list_builders() -> list[str]:
    """Names of the scene builders: the Python modules of the bundled scenes folder, each with a
    ``build(options, ctx) -> dict`` (see ``warpmuscle.scenes``), named by ``[scene] builder``."""
    return sorted(p.stem for p in scene_dir().glob("*.py") if not p.stem.startswith("_"))


def bundled_data_dir() -> Path:
    """The data installed with the package (``warpmuscle.data``; the checkout's top-level ``data/``
    folder when running from source). Scene mesh paths ``data:<path>`` are relative to it."""
    try:
        spec = importlib.util.find_spec(f"{__package__}.data")
    except (ImportError, ValueError):
        spec = None
    if spec is not None and spec.submodule_search_locations:
        return Path(list(spec.submodule_search_locations)[0]).resolve()
    return Path(__file__).resolve().parents[1] / "data"


def read_mesh(path, *, units: str, name: str | None = None, **kw) -> Mesh:
    """:func:`~warpmuscle.preprocess.load_mesh`, plus the bundled ``.npz`` form (``vertices``,
    ``faces``; see ``data/bodyparts3d/README.md``), cleaned exactly as a mesh file is."""
    p = os.fspath(path)
    if p.endswith(".npz"):
        try:
            with np.load(p, allow_pickle=False) as z:
                v, f = np.asarray(z["vertices"], np.float64), np.asarray(z["faces"], np.int64)
        except (OSError, KeyError, ValueError) as exc:
            raise SceneError(f"{p}: cannot read a mesh archive (needs 'vertices' and 'faces'): {exc}") from None
        return clean_mesh(v, f, units=units, name=name or Path(p).stem, source=p, **kw)
    return load_mesh(p, units=units, name=name, **kw)


def cached_arrays(folder, kind: str, key_parts: list, build, source=None) -> dict:
    """``build()`` (a dict of arrays and strings), kept in ``folder`` as ``<kind>-<key>.npz`` (never
    pickle) under a SHA-256 key of ``key_parts`` (str, bytes or arrays) and, when given, the content
    of the file ``source``. An unreadable or foreign cache file is rebuilt and replaced (written
    atomically, so worker processes sharing the folder never read half a file); a read-only or full
    folder only means no cache. ``folder = None``: just ``build()``."""
    if folder is None:
        return build()
    import hashlib
    import json

    h = hashlib.sha256()
    for part in key_parts:
        if isinstance(part, np.ndarray):
            h.update(repr((part.dtype.str, part.shape)).encode())
            h.update(np.ascontiguousarray(part).tobytes())
        elif isinstance(part, bytes):
            h.update(part)
        else:
            h.update(json.dumps(part).encode())
        h.update(b"|")
    if source is not None:
        with open(source, "rb") as f:
            for chunk in iter(lambda: f.read(1 << 20), b""):
                h.update(chunk)
    key = h.hexdigest()
    path = Path(folder) / f"{kind}-{key[:32]}.npz"
    if path.is_file():
        try:
            with np.load(path, allow_pickle=False) as z:
                if str(z["key"]) == key:
                    return {k: (str(z[k]) if z[k].dtype.kind == "U" else np.asarray(z[k])) for k in z.files
                            if k != "key"}
        except Exception:  # noqa: BLE001 - a damaged or foreign cache file is rebuilt, never trusted
            pass
    out = build()
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
        with open(tmp, "wb") as f:
            np.savez(f, key=key, **out)
        os.replace(tmp, path)
    except OSError:
        pass
    return out


def cached_bone_intake(folder, key_parts: list, source, build):
    """(Mesh, repair report or None) of ``build()``, kept in ``folder`` (:func:`cached_arrays`, kind
    ``bone``) under a key of ``key_parts`` and the content of the file ``source``."""
    import json

    from .preprocess.mesh import IntakeReport

    def arrays():
        m, rep = build()
        return {"vertices": m.vertices, "faces": m.faces, "name": m.name,
                "report": json.dumps(m.report.as_dict()), "repair": json.dumps(rep)}

    z = cached_arrays(folder, "bone", [json.dumps(key_parts)], arrays, source=source)
    d = json.loads(z["report"])
    d.pop("genus", None)
    m = Mesh(np.asarray(z["vertices"], np.float64), np.asarray(z["faces"], np.int64), z["name"], IntakeReport(**d))
    return m, json.loads(z["repair"])


def shared_data_dir() -> Path | None:
    """The shared data folder: ``$WARPMUSCLE_SHARED_DATA``, else ``shared/data`` beside the working
    directory or beside the source checkout (``../shared/data`` from the repository root)."""
    env = os.environ.get("WARPMUSCLE_SHARED_DATA")
    if env:
        return Path(env) if Path(env).is_dir() else None
    here = Path(__file__).resolve()
    for base in [Path.cwd(), *Path.cwd().parents, *here.parents]:
        cand = base / "shared" / "data"
        if cand.is_dir():
            return cand
        cand = base.parent / "shared" / "data"
        if cand.is_dir():
            return cand
    return None


# ----------------------------------------------------------------------------- data model

@dataclass
class BodySpec:
    """A bone: mesh source and frame. ``mesh_transform`` maps mesh coordinates (after unit
    conversion) into the body frame."""

    name: str
    mesh: str | None
    units: str = "m"
    parent: str | None = None
    pos: np.ndarray = field(default_factory=lambda: np.zeros(3))
    quat: np.ndarray = field(default_factory=lambda: np.array([1.0, 0, 0, 0]))
    mesh_frame: str = "world"
    keep_largest: bool = True
    repair: bool = False
    mesh_transform: tuple | None = None  #: (R (3, 3), t (3,)) mesh -> body, set by builders
    loader: object = None  #: builders: callable returning (vertices in the body frame [m], faces)
    anatomy: str | None = None  #: which bone this is ("femur", "hip_bone", ...): landmarks are found on it


@dataclass
class Sweep:
    """A joint driven through angles while the other independent joints are held: at the values in
    ``hold`` [rad or m], else at 0. Values are the joints' coordinates (0 = each joint's zero pose;
    see :attr:`Scene.mesh_pose` for the pose the meshes were captured in)."""

    name: str
    joint: str
    angles: np.ndarray  #: (frames,) [rad]
    hold: dict = field(default_factory=dict)  #: other joint -> held coordinate value [rad or m]

    @property
    def range_deg(self):
        return float(np.rad2deg(self.angles[0])), float(np.rad2deg(self.angles[-1]))


@dataclass
class MuscleSpec:
    """A muscle: surface source, attachments, path points and preprocessing parameters."""

    name: str
    origin_body: str
    insertion_body: str
    origin: dict  #: attachment selection (see warpmuscle.preprocess.attachments) or {"bone_distance": d}
    insertion: dict
    params: PreprocessParams
    mesh: str | None = None
    units: str = "m"
    keep_largest: bool = True
    repair: bool = False
    generator: dict | None = None  #: e.g. {"kind": "fusiform", "volume": V, "n_around": 24, "n_along": 48}
    path: list = field(default_factory=list)  #: [(body, pos (3,) in body frame [m])], origin first
    via_points: list = field(default_factory=list)  #: [(body, pos)] for the via-point action line
    source: str = ""  #: where the path came from (e.g. "myosuite", "gait2392")
    wrapping: list = field(default_factory=list)  #: wrapping geometry of the source model (not simulated)
    clear_bones: float | None = None  #: push loaded surface vertices this far [m] out of every bone at rest
    #: (n_fibres, n_slices) of the scene as written, before any override: the counts at which the
    #: fibre network's coefficients hold (sim.network_scaling "continuum"), so overriding n_fibres or
    #: n_slices discretises the same muscle finer or coarser instead of making another one
    network_reference: tuple | None = None
    #: the surface vertex count at which the springs' N/m hold (sim.network_scaling "continuum"):
    #: a resampled mesh of the same muscle (``bench accuracy``'s mesh factor) keeps every spring's
    #: stiffness instead of softening them all as vertices are added; None: the mesh's own count
    surface_reference: int | None = None
    #: bodies inside the muscle's tendon (the patella in the quadriceps tendon): the muscle is held
    #: to each by its whole section, fibres included, at its via points' rings on it or else where its
    #: surface lies within ``SESAMOID_DISTANCE`` of it at rest (warpmuscle.setup); the lower_limb
    #: builder fills it in from its ``sesamoid_bodies`` option for the muscles with via points there
    sesamoid_bodies: tuple = ()


#: [m] surface vertices of a muscle this close to a sesamoid body at rest are held to it
SESAMOID_DISTANCE = 3e-3


@dataclass(frozen=True, eq=False)
class Scene:
    """A loaded scene; immutable after loading (fields cannot be reassigned; meshes are loaded lazily
    and memoised, derived data that never changes once computed). Hashed by identity, so plain
    data resolved from it (:mod:`warpmuscle.setup`) can be memoised per scene."""

    name: str
    description: str
    path: Path | None
    bodies: dict
    skeleton: Skeleton
    sweeps: dict
    muscles: dict
    text: str = ""  #: the scene file as read (stored in results)
    credits: str = ""
    fits: dict = field(default_factory=dict)  #: anatomical fits made while loading (joint centres, axes)
    generated: dict = field(default_factory=dict)  #: facts about generated muscle surfaces
    repairs: dict = field(default_factory=dict)  #: mesh -> pymeshfix repair report (never silent)
    mesh_pose: dict = field(default_factory=dict)  #: joint -> its coordinate [rad or m] in the captured meshes
    cleared: dict = field(default_factory=dict)  #: muscle -> vertices moved out of bones at rest (loaded meshes)
    via_rule: dict = field(default_factory=dict)  #: muscle -> how its automatic via points were found
    _bone_cache: dict = field(default_factory=dict, repr=False)
    _attach_cache: dict = field(default_factory=dict, repr=False)
    _landmark_cache: dict = field(default_factory=dict, repr=False)
    _muscle_cache: dict = field(default_factory=dict, repr=False)
    _settings: dict = field(default_factory=dict, repr=False)
    _reach_cache: dict = field(default_factory=dict, repr=False)
    _hull_cache: dict = field(default_factory=dict, repr=False)  #: body -> its bone's convex-hull vertices
    _bones_digest: dict = field(default_factory=dict, repr=False)  #: {"rest": _rest_bones_key()}

    # -- meshes
    def bone_mesh(self, body: str) -> Mesh:
        """The bone mesh of ``body`` in its body frame [m] (cleaned; see the intake report)."""
        if body not in self.bodies:
            raise SceneError(f"scene '{self.name}': no body '{body}'{suggest(body, self.bodies)}")
        if body not in self._bone_cache:
            b = self.bodies[body]
            if b.mesh is None:
                raise SceneError(f"scene '{self.name}': body '{body}' has no mesh")
            if b.loader is not None:
                v, f = b.loader()
                m = clean_mesh(v, f, units="m", require_closed=False, allow_components=True, name=body,
                               source=b.mesh)
                if b.repair and not m.report.watertight:
                    from .anatomy import repair_mesh

                    m, self.repairs[body] = repair_mesh(m)
                self._bone_cache[body] = m
                return m
            m = self._bone_intake(body, b)
            v = m.vertices
            if b.mesh_transform is not None:
                R, t = b.mesh_transform
                v = v @ np.asarray(R).T + t
            elif b.mesh_frame == "world":
                rest = self.skeleton.poses()[body]
                v = rest.inverse_apply(v[None])[0]
            m = Mesh(v, m.faces, body, m.report)
            self._bone_cache[body] = m
        return self._bone_cache[body]

    def use_mesh_cache(self, folder) -> None:
        """Keep the bones' intake (cleaning and MeshFix repair of their files), the loaded muscles
        cleared of the bones (``clear_bones``) and the attachment areas the bone rules find in
        ``folder``, keyed by everything each reads (file contents, settings, the bones' rest
        geometry, the code version), so a later run reads them instead of redoing them (None: no
        cache)."""
        self._settings["mesh_cache"] = None if folder is None else os.fspath(folder)

    def _bone_intake(self, body: str, b) -> Mesh:
        """The bone file of ``body`` read, cleaned and (where asked) repaired: from the mesh cache
        when one is set and holds it (its repair report restored into :attr:`repairs`)."""
        def build():
            m = read_mesh(b.mesh, units=b.units, keep_largest=b.keep_largest, require_closed=False, name=body)
            rep = None
            if b.repair and not m.report.watertight:
                from .anatomy import repair_mesh

                m, rep = repair_mesh(m)
            return m, rep

        folder = self._settings.get("mesh_cache")
        if folder is None:
            m, rep = build()
        else:
            from .h5.common import code_version

            m, rep = cached_bone_intake(folder, [os.fspath(b.mesh), b.units, bool(b.keep_largest), bool(b.repair),
                                                 body, code_version()], b.mesh, build)
        if rep is not None:
            self.repairs[body] = rep
        return m

    def bone_mesh_world(self, body: str, q: dict | None = None) -> np.ndarray:
        """(frames, n, 3) bone vertices in the world for coordinates ``q`` (rest pose if None)."""
        return self.skeleton.poses(q)[body].apply(self.bone_mesh(body).vertices)

    def muscle_mesh(self, muscle: str) -> Mesh:
        """The muscle's surface in the rest frame [m] (loaded or generated)."""
        spec = self.muscle(muscle)
        if muscle not in self._muscle_cache:
            if spec.generator is not None:
                self._muscle_cache[muscle] = self._generated(spec)
            else:
                m = read_mesh(spec.mesh, units=spec.units, keep_largest=spec.keep_largest,
                              require_closed=not spec.repair, name=muscle)
                if spec.repair and not m.report.watertight:
                    from .anatomy import repair_mesh

                    m, self.repairs[muscle] = repair_mesh(m)
                if spec.clear_bones is not None:
                    m = self._clear_loaded(muscle, m, spec.clear_bones)
                self._muscle_cache[muscle] = m
        return self._muscle_cache[muscle]

    def _generated(self, spec) -> Mesh:
        """:func:`generate_muscle_mesh` of ``spec``, kept in the mesh cache (kind ``generated``)
        under the bones' rest geometry and code version, the generator's options and the rest path:
        the 11 tubes of lower_limb take 1.2 s to make, each worker of a run made its own again."""
        import json

        from .preprocess.mesh import IntakeReport

        made = {}

        def build():
            m = made["mesh"] = generate_muscle_mesh(self, spec)
            facts = self.generated[spec.name]
            exact = json.loads(json.dumps(facts)) == facts and all(
                type(v) in (str, int, float, bool) for v in facts.values())
            return {"vertices": m.vertices, "faces": m.faces, "report": json.dumps(m.report.as_dict()),
                    "facts": json.dumps(facts) if exact else ""}

        key = [_rest_bones_key(self), spec.name, str(spec.source), json.dumps(spec.generator, sort_keys=True,
               default=repr), self.path_world(spec.name)[0], SMOOTHING_REFERENCE]
        z = cached_arrays(self._settings.get("mesh_cache"), "generated", key, build)
        if "mesh" in made:
            return made["mesh"]
        if not z["facts"]:  # facts that JSON does not keep as they are: made again, never approximated
            return generate_muscle_mesh(self, spec)
        self.generated[spec.name] = json.loads(z["facts"])
        d = json.loads(z["report"])
        d.pop("genus", None)
        return Mesh(np.asarray(z["vertices"], np.float64), np.asarray(z["faces"], np.int64), spec.name,
                    IntakeReport(**d))

    def _clear_loaded(self, muscle: str, m: Mesh, clearance: float) -> Mesh:
        """Resolve segmentation overlaps at rest: vertices inside a bone (or closer than
        ``clearance``) move onto its surface plus ``clearance``; what moved is in :attr:`cleared`."""
        import json

        from .geometry import bone_surfaces, clear_bones, clear_wedged

        def build():
            v = m.vertices.copy()
            surfaces = bone_surfaces(_rest_bones(self), v.min(axis=0) - 0.05, v.max(axis=0) + 0.05)
            clear_bones(surfaces, v, clearance, iterations=20)
            deepest = clear_wedged(surfaces, v, clearance)
            disp = np.linalg.norm(v - m.vertices, axis=1)
            facts = {"clearance_m": float(clearance), "vertices_moved": int((disp > 0).sum()),
                     "largest_move_m": float(disp.max()), "closest_after_m": deepest}
            return {"vertices": v, "facts": json.dumps(facts)}

        # the bones' rest geometry and the muscle's mesh are the key: 4 s of bp3d_leg's load otherwise
        key = [_rest_bones_key(self), float(clearance), m.vertices, m.faces]
        z = cached_arrays(self._settings.get("mesh_cache"), "cleared", key, build)
        self.cleared[muscle] = json.loads(z["facts"])
        return Mesh(np.asarray(z["vertices"], np.float64), m.faces, m.name, m.report)

    def muscle(self, name: str) -> MuscleSpec:
        if name not in self.muscles:
            raise SceneError(f"scene '{self.name}': no muscle '{name}'{suggest(name, self.muscles)}")
        return self.muscles[name]

    def path_world(self, muscle: str, q: dict | None = None) -> np.ndarray:
        """(frames, n_points, 3) the muscle's path points in the world."""
        spec = self.muscle(muscle)
        poses = self.skeleton.poses(q)
        return np.stack([poses[b].apply(np.asarray(p)[None])[:, 0] for b, p in spec.path], axis=1)

    # -- kinematics facts
    def bodies_moved_by(self, joint: str) -> set:
        """Bodies whose pose changes when independent ``joint`` moves (its own and coupled joints'
        bodies and all their descendants)."""
        js = [j for j in self.skeleton.joints.values() if j.name == joint or j.coupled_to == joint]
        roots = {j.body for j in js}
        moved = set()
        for name in self.skeleton.order:
            b = self.skeleton.bodies[name]
            if name in roots or (b.parent is not None and b.parent in moved):
                moved.add(name)
        return moved

    def crosses(self, muscle: str, sweep: str) -> bool:
        """Whether the sweep's joint moves one end of the muscle relative to the other."""
        spec = self.muscle(muscle)
        moved = self.bodies_moved_by(self.sweeps[sweep].joint)
        return (spec.origin_body in moved) != (spec.insertion_body in moved)

    def sweep_q(self, sweep: str, angles=None) -> dict:
        """Skeleton joint values (``skeleton.poses(q)``) for the sweep's angles (or the given
        ``angles`` of its joint [rad]): the swept joint at its angles, every other independent joint
        held (:attr:`Sweep.hold`, else 0), each less its :attr:`mesh_pose` value, since the skeleton
        measures joints from the pose the meshes were captured in. Use this, not
        ``{sweep.joint: sweep.angles}``, wherever a sweep is turned into poses."""
        s = self.sweeps[sweep]
        a = np.atleast_1d(np.asarray(s.angles if angles is None else angles, float))
        q = {s.joint: a - self.mesh_pose.get(s.joint, 0.0)}
        for j in self.skeleton.coordinates:
            if j == s.joint:
                continue
            v = s.hold.get(j, 0.0) - self.mesh_pose.get(j, 0.0)
            if v != 0.0:
                q[j] = np.full(len(a), v)
        return q

    def coordinates_q(self, values: dict | None = None) -> dict:
        """Skeleton joint values for joint coordinates ``values`` (others at 0): each less its
        :attr:`mesh_pose`. ``coordinates_q({})`` is the zero pose."""
        values = values or {}
        frames = max([np.size(v) for v in values.values()] + [1])
        out = {}
        for j in self.skeleton.coordinates:
            v = np.broadcast_to(np.asarray(values.get(j, 0.0), float), (frames,)) - self.mesh_pose.get(j, 0.0)
            if j in values or self.mesh_pose.get(j, 0.0) != 0.0:
                out[j] = v
        return out

    # -- anatomical landmarks
    def landmarks(self) -> dict:
        """Named landmarks found on the bones (:mod:`warpmuscle.anatomy`), in the rest frame [m]:
        ``{name: {"body": body, "pos": (3,)}}``. Femoral landmarks (head centre, greater and lesser
        trochanter) on every body marked ``anatomy = "femur"`` or carrying a ``femoral_head`` fit;
        hip-bone, tibia and fibula landmarks on bodies so marked (see :func:`warpmuscle.anatomy`'s
        ``*_landmarks``). A second bone of one kind suffixes its names with ``@body``."""
        if "all" in self._landmark_cache:
            return self._landmark_cache["all"]
        from . import anatomy

        kinds = {b: bs.anatomy for b, bs in self.bodies.items() if bs.anatomy}
        for fit in self.fits.values():
            if fit.get("fit") == "femoral_head":
                kinds.setdefault(fit["body"], "femur")
        rest = self.skeleton.poses()
        out = {}
        # femurs first: their head centre places the hip bone's anterior inferior iliac spine
        for body, kind in sorted(kinds.items(), key=lambda bk: bk[1] != "femur"):
            finder = anatomy.LANDMARK_FINDERS.get(kind)
            if finder is None or self.bodies[body].mesh is None:
                continue
            bm = self.bone_mesh(body)
            world = Mesh(rest[body].apply(bm.vertices)[0], bm.faces, body, bm.report)
            hip = out.get("femoral_head_centre", {}).get("pos")
            try:
                found = finder(world, hip_centre=hip)
            except WarpMuscleError as exc:
                raise SceneError(f"scene '{self.name}': landmarks of body '{body}' ({kind}): {exc}") from None
            for name, pos in found.items():
                key = name if name not in out else f"{name}@{body}"
                out[key] = {"body": body, "pos": np.asarray(pos, float)}
        self._landmark_cache["all"] = out
        return out

    def _hull_vertices(self, body: str) -> np.ndarray:
        """The vertices of ``body``'s bone mesh on its convex hull: a rigid motion's bounding box of
        the mesh is theirs (the extremes of a linear function of the points lie on the hull), at a
        few percent of the vertices (the LHDL femur: 43k). All of them where the hull is
        degenerate."""
        if body not in self._hull_cache:
            from scipy.spatial import ConvexHull, QhullError

            v = self.bone_mesh(body).vertices
            try:
                self._hull_cache[body] = v[np.sort(ConvexHull(v).vertices)]
            except (QhullError, ValueError):  # flat or too few points
                self._hull_cache[body] = v
        return self._hull_cache[body]

    def reachable_bones(self, muscle: str, margin: float = 0.01) -> dict:
        """Bones the muscle may touch during any sweep it crosses: those whose bounding box meets
        the muscle's swept bounding box (its rest box carried by its origin and its insertion body),
        inflated by ``margin`` [m]. Returns {body: first sweep where they meet}."""
        key = (muscle, float(margin))
        if key in self._reach_cache:
            return dict(self._reach_cache[key])
        spec = self.muscle(muscle)
        mv = self.muscle_mesh(muscle).vertices
        lo, hi = mv.min(axis=0) - margin, mv.max(axis=0) + margin
        corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
        rest = self.skeleton.poses()
        out = {}
        sweeps = [s for s in self.sweeps if self.crosses(muscle, s)] or list(self.sweeps)[:1]
        for sw in sweeps:
            poses = self.skeleton.poses(self.sweep_q(sw))
            boxes = []
            for b in (spec.origin_body, spec.insertion_body):
                local = rest[b].inverse_apply(corners[None])[0]
                boxes.append(poses[b].apply(local))
            allc = np.concatenate(boxes, axis=1)
            mlo, mhi = allc.min(axis=1), allc.max(axis=1)  # (frames, 3)
            for body, bs in self.bodies.items():
                if bs.mesh is None or body in out:
                    continue
                bw = poses[body].apply(self._hull_vertices(body))
                blo, bhi = bw.min(axis=1), bw.max(axis=1)
                if ((blo <= mhi) & (bhi >= mlo)).all(axis=1).any():
                    out[body] = sw
        self._reach_cache[key] = out
        return dict(out)


# ----------------------------------------------------------------------------- loading

_SCENE_KEYS = {"name", "description", "units", "builder", "credits"}
_BODY_KEYS = {"mesh", "units", "parent", "pos", "quat", "mesh_frame", "keep_largest", "repair", "anatomy"}
_JOINT_KEYS = {"body", "type", "axis", "anchor", "range_deg", "range", "coupled_to", "polynomial", "mesh_pose_deg",
               "mesh_pose"}
_SWEEP_KEYS = {"joint", "range_deg", "step_deg", "hold_deg", "hold"}
_ATTACH_KEYS = {"body", "bone_distance", "end_fraction", "tip_fraction", "path_end", "ids", "point", "radius", "end",
                "distance", "axis", "bone", "landmark"}
_ANATOMY = ("femur", "hip_bone", "tibia", "fibula", "patella", "sacrum", "vertebra")
_PARAM_KEYS = {f.name for f in dataclasses.fields(PreprocessParams)}
_MUSCLE_KEYS = {"mesh", "units", "keep_largest", "repair", "generator", "origin", "insertion", "via_points",
                "path", "clear_bones", "network_reference", "surface_reference", "sesamoid_bodies"} | _PARAM_KEYS
_TOP_KEYS = {"scene", "builder", "bodies", "joints", "sweeps", "muscles", "defaults"}


class _Ctx:
    def __init__(self, file: str):
        self.file = file
        self.cache = {}
        self.fits = {}

    def err(self, where: str, msg: str, cls=SceneError):
        return cls(f"{self.file}: {where}: {msg}")

    def keys(self, table: dict, allowed: set, where: str):
        if not isinstance(table, dict):
            raise self.err(where, f"must be a table, got {type(table).__name__}")
        for k in table:
            if k not in allowed:
                raise self.err(where, f"unknown key '{k}'{suggest(k, allowed)}")

    def vec(self, val, n: int, where: str, scale: float = 1.0):
        try:
            a = np.asarray(val, float).reshape(n)
        except (TypeError, ValueError):
            raise self.err(where, f"must be {n} numbers, got {val!r}") from None
        if not np.isfinite(a).all():
            raise self.err(where, f"must be finite, got {val!r}")
        a = a * scale
        if where.endswith((".pos", ".anchor", ".landmark")) and np.abs(a).max() > 100.0:
            raise self.err(where, f"lies {np.abs(a).max():.3g} m from the scene's origin (more than 100 m, "
                           f"as a mesh vertex may not): the units look wrong, got {val!r}")
        return a


def load_scene(name_or_path, overrides: dict | None = None, mesh_cache=None) -> Scene:
    """Load a bundled scene by name or a scene TOML by path, validate it and return a :class:`Scene`.

    ``overrides`` maps dotted keys to values (``{"muscles.psoas_r.n_slices": 10}``) applied to the
    parsed TOML before validation. ``mesh_cache``: a folder for :meth:`Scene.use_mesh_cache`, set
    before the automatic via points are found (they read the muscles cleared of the bones and their
    attachment areas, which are then kept there too).
    """
    text, path = _read(name_or_path)
    ctx = _Ctx(str(path) if path else str(name_or_path))
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise SceneError(f"{ctx.file}: not valid TOML: {exc}") from None
    except RecursionError:
        raise SceneError(f"{ctx.file}: not valid TOML for a scene: tables or arrays nested too deeply") from None
    written = copy.deepcopy(data) if overrides else data  # the scene as written (network_reference)
    for key, val in (overrides or {}).items():
        _set_dotted(data, key, val, ctx)
    check_scene_types(data, ctx.err)  # wrong value types: one clear error before anything is read
    ctx.keys(data, _TOP_KEYS, "top level")
    sc = data.get("scene", {})
    ctx.keys(sc, _SCENE_KEYS, "[scene]")
    units = sc.get("units", "m")
    if units not in UNITS:
        raise ctx.err("[scene] units", f"must be one of {sorted(UNITS)}, got {units!r}")
    name = sc.get("name", path.stem if path else str(name_or_path))
    base = path.parent if path else Path.cwd()
    built = {"bodies": {}, "joints": [], "muscles": {}, "credits": sc.get("credits", "")}
    if "builder" in sc:
        builders = list_builders()
        if sc["builder"] not in builders:
            raise ctx.err("[scene] builder", f"unknown builder {sc['builder']!r}{suggest(str(sc['builder']), builders)}"
                          f"; builders: {', '.join(builders)}")
        module = importlib.import_module(f"{__package__}.scenes.{sc['builder']}")
        built = module.build(data.get("builder", {}), ctx)
    elif "builder" in data:
        raise ctx.err("[builder]", "given without a [scene] builder")
    scale = UNITS[units]

    bodies = dict(built["bodies"])
    for bname, bt in data.get("bodies", {}).items():
        where = f"bodies.{bname}"
        ctx.keys(bt, _BODY_KEYS, where)
        bunits = bt.get("units", units)
        if bunits not in UNITS:
            raise ctx.err(where + ".units", f"must be one of {sorted(UNITS)}, got {bunits!r}")
        mf = bt.get("mesh_frame", "world")
        if mf not in ("world", "body"):
            raise ctx.err(where + ".mesh_frame", f"must be 'world' or 'body', got {mf!r}")
        bodies[bname] = BodySpec(
            name=bname, mesh=_mesh_path(bt.get("mesh"), base, ctx, where, name) if bt.get("mesh") else None,
            units=bunits, parent=bt.get("parent"), pos=ctx.vec(bt.get("pos", [0, 0, 0]), 3, where + ".pos", scale),
            quat=ctx.vec(bt.get("quat", [1, 0, 0, 0]), 4, where + ".quat"), mesh_frame=mf,
            keep_largest=bool(bt.get("keep_largest", True)), repair=bool(bt.get("repair", False)),
            anatomy=_anatomy(bt.get("anatomy"), ctx, where + ".anatomy"))
    for bname, b in bodies.items():
        if b.parent is not None and b.parent not in bodies:
            raise ctx.err(f"bodies.{bname}.parent", f"body '{b.parent}' does not exist{suggest(b.parent, bodies)}")

    joints = list(built["joints"])
    mesh_pose = {}
    skeleton_bodies = [Body(b.name, b.parent, b.pos, b.quat) for b in bodies.values()]
    try:
        pre = Skeleton(skeleton_bodies, []) if bodies else None
    except WarpMuscleError as exc:  # e.g. a parent cycle
        raise ctx.err("bodies", str(exc)) from None
    for jname, jt in data.get("joints", {}).items():
        where = f"joints.{jname}"
        ctx.keys(jt, _JOINT_KEYS, where)
        if "body" not in jt:
            raise ctx.err(where, "needs 'body'")
        if jt["body"] not in bodies:
            raise ctx.err(where + ".body", f"body '{jt['body']}' does not exist{suggest(jt['body'], bodies)}")
        jtype = jt.get("type", "hinge")
        axis = _fitted(jt.get("axis", [0, 0, 1]), "axis", bodies, base, ctx, where, pre, name, scale=1.0)
        anchor = _fitted(jt.get("anchor", [0, 0, 0]), "anchor", bodies, base, ctx, where, pre, name, scale=scale)
        if np.linalg.norm(axis) < 1e-12:
            raise ctx.err(where + ".axis", "has zero length")
        # axis and anchor are given in the rest (world) frame; convert to the body frame
        rest = pre.poses()[jt["body"]]
        axis_b = rest.R[0].T @ axis
        anchor_b = rest.inverse_apply(anchor[None])[0][0]
        if "range_deg" in jt:
            rng = tuple(np.deg2rad(ctx.vec(jt["range_deg"], 2, where + ".range_deg")))
        elif "range" in jt:
            rng = tuple(ctx.vec(jt["range"], 2, where + ".range", scale if jtype == "slide" else 1.0))
        else:
            rng = (-np.inf, np.inf)
        poly = tuple(float(c) for c in jt.get("polynomial", ()))
        if "mesh_pose_deg" in jt or "mesh_pose" in jt:
            if jt.get("coupled_to"):
                raise ctx.err(where, "a coupled joint follows its driver; give mesh_pose on the driver")
            if "mesh_pose_deg" in jt:
                if jtype != "hinge":
                    raise ctx.err(where + ".mesh_pose_deg", "is for hinges; a slide takes mesh_pose (length)")
                mesh_pose[jname] = float(np.deg2rad(ctx.vec(jt["mesh_pose_deg"], 1, where + ".mesh_pose_deg")[0]))
            else:
                mesh_pose[jname] = float(ctx.vec(jt["mesh_pose"], 1, where + ".mesh_pose",
                                                 scale if jtype == "slide" else 1.0)[0])
            lo_r, hi_r = rng
            if not lo_r - 1e-9 <= mesh_pose[jname] <= hi_r + 1e-9:
                raise ctx.err(where + ".mesh_pose", "lies outside the joint's range")
        try:
            joints.append(Joint(jname, jt["body"], jtype, axis_b, anchor_b, rng, jt.get("coupled_to"), poly))
        except WarpMuscleError as exc:
            raise ctx.err(where, str(exc)) from None
    try:
        skel = Skeleton(skeleton_bodies, joints)
    except WarpMuscleError as exc:
        raise ctx.err("joints", str(exc)) from None

    sweeps = {}
    for sname, st in data.get("sweeps", {}).items():
        where = f"sweeps.{sname}"
        ctx.keys(st, _SWEEP_KEYS, where)
        j = st.get("joint")
        if j not in skel.joints:
            raise ctx.err(where + ".joint", f"joint {j!r} does not exist{suggest(str(j), skel.joints)}")
        if skel.joints[j].coupled_to is not None:
            raise ctx.err(where + ".joint", f"joint '{j}' is coupled to '{skel.joints[j].coupled_to}'; sweep that")
        lo, hi = ctx.vec(st.get("range_deg", [0, 90]), 2, where + ".range_deg")
        step = float(st.get("step_deg", 1.0))
        if not step > 0:
            raise ctx.err(where + ".step_deg", f"must be positive, got {step}")
        if not hi > lo:
            raise ctx.err(where + ".range_deg", f"must increase, got [{lo}, {hi}]")
        jr = skel.joints[j].range
        if np.deg2rad(lo) < jr[0] - 1e-9 or np.deg2rad(hi) > jr[1] + 1e-9:
            raise ctx.err(where + ".range_deg", f"[{lo}, {hi}] leaves joint '{j}' range "
                          f"[{np.rad2deg(jr[0]):g}, {np.rad2deg(jr[1]):g}] deg")
        # frames every step_deg from lo, never past hi; the last frame is hi itself (a shorter last
        # step where step_deg does not divide the range)
        n = int(np.floor((hi - lo) / step + 1e-9)) + 1
        frames_deg = lo + step * np.arange(n)
        if frames_deg[-1] < hi - 1e-9 * max(1.0, abs(hi)):
            frames_deg = np.append(frames_deg, hi)
        hold = {}
        for key, unit in (("hold_deg", np.pi / 180), ("hold", None)):
            table = st.get(key, {})
            ctx.keys(table, set(skel.coordinates) - {j}, f"{where}.{key}")
            for hj, hv in table.items():
                if hj in hold:
                    raise ctx.err(f"{where}.{key}.{hj}", "is held twice (hold and hold_deg)")
                jt_ = skel.joints[hj].type
                if unit is not None and jt_ != "hinge":
                    raise ctx.err(f"{where}.{key}.{hj}", "is a slide: hold it in [sweeps] hold (a length)")
                f_ = unit if unit is not None else (scale if jt_ == "slide" else 1.0)
                hold[hj] = float(ctx.vec(hv, 1, f"{where}.{key}.{hj}", f_)[0])
                jr_ = skel.joints[hj].range
                if not jr_[0] - 1e-9 <= hold[hj] <= jr_[1] + 1e-9:
                    raise ctx.err(f"{where}.{key}.{hj}", "lies outside the joint's range")
        sweeps[sname] = Sweep(sname, j, np.deg2rad(frames_deg), hold)

    defaults = data.get("defaults", {})
    ctx.keys(defaults, _PARAM_KEYS, "[defaults]")
    muscles = {}
    auto_via = []
    tables = data.get("muscles", {})
    for mname, base_spec in built["muscles"].items():
        muscles[mname] = base_spec
        if mname not in tables:  # a builder's muscle the scene file says nothing of: [defaults] still apply
            try:
                params = base_spec.params.replace(**defaults) if defaults else base_spec.params
            except WarpMuscleError as exc:
                raise ctx.err("[defaults]", str(exc)) from None
            muscles[mname] = dataclasses.replace(
                base_spec, params=params, network_reference=_written_counts(written, mname, base_spec.params, params))
    for mname, mt in data.get("muscles", {}).items():
        where = f"muscles.{mname}"
        ctx.keys(mt, _MUSCLE_KEYS, where)
        prev = muscles.get(mname)
        pvals = {**defaults, **({} if prev is None else {}), **{k: v for k, v in mt.items() if k in _PARAM_KEYS}}
        try:
            params = (prev.params if prev else PreprocessParams()).replace(**pvals) if pvals else \
                (prev.params if prev else PreprocessParams())
        except WarpMuscleError as exc:
            raise ctx.err(where, str(exc)) from None
        if prev is not None:
            changes = {"params": params}
            for k in ("origin", "insertion"):
                if k in mt:
                    ob, sel = _attachment(mt[k], bodies, ctx, f"{where}.{k}", units, base, name)
                    changes[f"{k}_body"], changes[k] = ob, sel
            if "generator" in mt:
                changes["generator"] = {**(prev.generator or {}), **_generator(mt, ctx, where)}
            changes["network_reference"] = _reference(mt, ctx, where) or _written_counts(written, mname, prev.params,
                                                                                         params)
            if "surface_reference" in mt:
                changes["surface_reference"] = _surface_reference(mt, ctx, where)
            if "sesamoid_bodies" in mt:
                changes["sesamoid_bodies"] = _sesamoids(mt, bodies, ctx, where)
            muscles[mname] = dataclasses.replace(prev, **changes)
            continue
        for k in ("origin", "insertion"):
            if k not in mt:
                raise ctx.err(where, f"needs '{k}'")
        if "mesh" not in mt and "generator" not in mt:
            raise ctx.err(where, "needs 'mesh' or 'generator'")
        ob, osel = _attachment(mt["origin"], bodies, ctx, where + ".origin", units, base, name)
        ib, isel = _attachment(mt["insertion"], bodies, ctx, where + ".insertion", units, base, name)
        munits = mt.get("units", units)
        if munits not in UNITS:
            raise ctx.err(where + ".units", f"must be one of {sorted(UNITS)}, got {munits!r}")
        path_pts = [_point(p, bodies, ctx, f"{where}.path[{k}]", scale) for k, p in enumerate(mt.get("path", []))]
        vp = mt.get("via_points", [])
        if vp == "auto":
            auto_via.append(mname)
            vp = []
        elif not isinstance(vp, list):
            raise ctx.err(where + ".via_points", f"must be a list of {{ body, pos }} tables or \"auto\", got {vp!r}")
        vias = [_point(p, bodies, ctx, f"{where}.via_points[{k}]", scale) for k, p in enumerate(vp)]
        clear = None
        if "clear_bones" in mt:
            clear = float(ctx.vec(mt["clear_bones"], 1, where + ".clear_bones", UNITS[munits])[0])
            if not 0 <= clear <= 0.01:
                raise ctx.err(where + ".clear_bones", f"must be a length in [0, 10] mm (the overlap of a "
                              f"segmentation seam, pushed out at rest), got {clear * 1e3:g} mm")
        muscles[mname] = MuscleSpec(
            name=mname, origin_body=ob, insertion_body=ib, origin=osel, insertion=isel, params=params,
            network_reference=_reference(mt, ctx, where) or _written_counts(written, mname, PreprocessParams(), params),
            mesh=_mesh_path(mt["mesh"], base, ctx, where + ".mesh", name) if "mesh" in mt else None,
            units=munits, keep_largest=bool(mt.get("keep_largest", True)), repair=bool(mt.get("repair", False)),
            generator=_generator(mt, ctx, where) if "generator" in mt else None, path=path_pts, via_points=vias,
            source="scene", clear_bones=clear,
            surface_reference=_surface_reference(mt, ctx, where), sesamoid_bodies=_sesamoids(mt, bodies, ctx, where))
    for mname, m in muscles.items():
        for b in m.sesamoid_bodies:
            if b in (m.origin_body, m.insertion_body):
                raise ctx.err(f"muscles.{mname}.sesamoid_bodies", f"'{b}' is the muscle's origin or insertion body; "
                              "a sesamoid body lies between them")
        for k in ("origin_body", "insertion_body"):
            if getattr(m, k) not in bodies:
                raise ctx.err(f"muscles.{mname}", f"{k.replace('_', ' ')} '{getattr(m, k)}' does not exist"
                              f"{suggest(getattr(m, k), bodies)}")
        for k in ("origin", "insertion"):
            extra = getattr(m, k).get("bodies", ())
            moved_with = [jn for jn in skel.coordinates
                          if len({b in _moved(skel, jn) for b in (getattr(m, k + "_body"), *extra)}) > 1]
            if moved_with:
                raise ctx.err(f"muscles.{mname}.{k}.body", f"bodies {[getattr(m, k + '_body'), *extra]} are not "
                              f"fixed to each other (joint '{moved_with[0]}' moves one and not the other); an "
                              "area on several bones must move as one")
    if not muscles:
        raise ctx.err("muscles", "the scene has no muscle")
    scene = Scene(name=name, description=sc.get("description", ""), path=path, bodies=bodies, skeleton=skel,
                  sweeps=sweeps, muscles=muscles, text=text, credits=built.get("credits", ""), fits=ctx.fits,
                  mesh_pose=mesh_pose)
    if mesh_cache is not None:
        scene.use_mesh_cache(mesh_cache)
    for mname in auto_via:
        pts, facts = auto_via_points(scene, mname)
        scene.muscles[mname] = dataclasses.replace(scene.muscles[mname], via_points=pts)
        scene.via_rule[mname] = facts
    return scene


def _moved(skel: Skeleton, joint: str) -> set:
    roots = {j.body for j in skel.joints.values() if j.name == joint or j.coupled_to == joint}
    moved = set()
    for name in skel.order:
        b = skel.bodies[name]
        if name in roots or (b.parent is not None and b.parent in moved):
            moved.add(name)
    return moved


def _anatomy(val, ctx, where):
    if val is None:
        return None
    if val not in _ANATOMY:
        raise ctx.err(where, f"must be one of {list(_ANATOMY)}, got {val!r}{suggest(str(val), _ANATOMY)}")
    return val


def _text(p: Path) -> str:
    raw = p.read_bytes()
    try:
        return raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        line = raw[:exc.start].count(b"\n") + 1
        raise SceneError(f"{p}: not UTF-8 text (byte {exc.start}, line {line}); a scene is TOML, which is UTF-8") from None


def _read(name_or_path):
    p = Path(os.fspath(name_or_path))
    if p.suffix == ".toml" or p.exists():
        if not p.is_file():
            raise SceneError(f"{p}: {not_a_file(p, 'scene file')}")
        return _text(p), p.resolve()
    cand = scene_dir() / f"{name_or_path}.toml"
    if not cand.is_file():
        raise SceneError(f"unknown scene '{name_or_path}'{suggest(str(name_or_path), list_scenes())}; "
                         f"bundled scenes: {', '.join(list_scenes())}; or give a path to a .toml file")
    return cand.read_text(), cand


def _reference(mt: dict, ctx, where: str) -> tuple | None:
    """A muscle table's ``network_reference = [n_fibres, n_slices]``: the counts at which its fibre
    network's coefficients hold (sim.network_scaling "continuum"), when they are not the counts it
    is simulated at (a muscle that needs a finer network than the one its parameters were set for,
    e.g. lower_limb's sartorius: 200 fibres of the 100-fibre muscle). None where absent."""
    if "network_reference" not in mt:
        return None
    v = mt["network_reference"]
    ok = (isinstance(v, list) and len(v) == 2 and all(isinstance(x, int) and not isinstance(x, bool) for x in v)
          and v[0] >= 1 and v[1] >= 2)
    if not ok:
        raise ctx.err(where + ".network_reference", f"must be [n_fibres, n_slices], integers >= 1 and >= 2, got {v!r}")
    return int(v[0]), int(v[1])


def _sesamoids(mt: dict, bodies: dict, ctx, where: str) -> tuple:
    """``sesamoid_bodies``: a list of the scene's bodies with a mesh (the surface near each is held)."""
    ses = mt.get("sesamoid_bodies", [])
    if not isinstance(ses, list) or not all(isinstance(b, str) for b in ses):
        raise ctx.err(where + ".sesamoid_bodies", f"must be a list of body names, got {ses!r}")
    for b in ses:
        if b not in bodies:
            raise ctx.err(where + ".sesamoid_bodies", f"unknown body '{b}'{suggest(b, bodies)}")
        if bodies[b].mesh is None:
            raise ctx.err(where + ".sesamoid_bodies", f"body '{b}' has no mesh to hold the muscle to")
    return tuple(ses)


def _generator(mt: dict, ctx, where: str) -> dict:
    """A muscle table's ``generator`` (a table; its surface resolution ``n_around`` / ``n_along``
    whole numbers >= 6 / 8, as the builder's), checked so that a bad value is named here rather
    than failing inside the tube's construction."""
    g = mt["generator"]
    if not isinstance(g, dict):
        raise ctx.err(where + ".generator", f"must be a table such as {{ n_around = 48, n_along = 128 }}, got {g!r}")
    for key, least in (("n_around", 6), ("n_along", 8)):
        v = g.get(key, least)
        if isinstance(v, bool) or not isinstance(v, int) or v < least:
            raise ctx.err(f"{where}.generator.{key}", f"must be a whole number >= {least}, got {v!r}")
    return dict(g)


def _surface_reference(mt: dict, ctx, where: str) -> int | None:
    """A muscle table's ``surface_reference``: the surface vertex count at which its springs' N/m
    hold (an integer >= 4); None where absent."""
    if "surface_reference" not in mt:
        return None
    v = mt["surface_reference"]
    if not (isinstance(v, int) and not isinstance(v, bool) and v >= 4):
        raise ctx.err(where + ".surface_reference", f"must be a vertex count, an integer >= 4, got {v!r}")
    return int(v)


def _written_counts(written: dict, mname: str, base, params) -> tuple:
    """(n_fibres, n_slices) of muscle ``mname`` in the scene as written (before overrides), by the
    same rule as its parameters ([defaults], then its own table, over ``base``); ``params``' own
    counts where the written value is not a usable count (an override repaired it)."""
    defaults = written.get("defaults", {}) if isinstance(written.get("defaults"), dict) else {}
    mt = written.get("muscles", {}).get(mname, {}) if isinstance(written.get("muscles"), dict) else {}
    mt = mt if isinstance(mt, dict) else {}
    out = []
    for key, fallback in (("n_fibres", base.n_fibres), ("n_slices", base.n_slices)):
        v = mt.get(key, defaults.get(key, fallback))
        ok = isinstance(v, int) and not isinstance(v, bool) and v >= (1 if key == "n_fibres" else 2)
        out.append(int(v) if ok else int(getattr(params, key)))
    return tuple(out)


def _set_dotted(data, key, val, ctx):
    parts = key.split(".")
    d = data
    for p in parts[:-1]:
        d = d.setdefault(p, {})
        if not isinstance(d, dict):
            raise SceneError(f"{ctx.file}: override '{key}': '{p}' is not a table")
    d[parts[-1]] = val


def _mesh_path(spec: str, base: Path, ctx: _Ctx, where: str, scene: str) -> str:
    if spec.startswith("shared:"):
        root = shared_data_dir()
        if root is None:
            raise ctx.err(where, f"scene '{scene}' needs the shared data folder (../shared/data, or set "
                          "WARPMUSCLE_SHARED_DATA); it is absent here", SceneUnavailable)
        p = root / spec[len("shared:"):]
        if not p.is_file():
            raise ctx.err(where, f"{p} not found in the shared data folder", SceneUnavailable)
        return str(p)
    if spec.startswith("data:"):
        p = bundled_data_dir() / spec[len("data:"):]
        if not p.is_file():
            raise ctx.err(where, f"{p} is not in the package's bundled data "
                          f"({', '.join(sorted(q.name for q in bundled_data_dir().iterdir() if q.is_dir())) or 'empty'})")
        return str(p)
    if spec.startswith("myosuite:"):
        from .myosuite import mesh_dir

        p = Path(mesh_dir()) / spec[len("myosuite:"):]
    else:
        p = Path(spec)
        if not p.is_absolute():
            p = base / p
    if not p.is_file():
        raise ctx.err(where, f"mesh file {p}: is a folder, not a file" if p.is_dir() else f"mesh file {p} not found")
    return str(p)


def _fitted(val, what, bodies, base, ctx, where, skel, scene, scale):
    """A vector, or a fitted anatomical feature {fit = "femoral_head"|"knee_condyles", body = ...}."""
    if isinstance(val, dict):
        ctx.keys(val, {"fit", "body", "towards", "landmark", "acetabulum"}, f"{where}.{what}")
        fit, body = val.get("fit"), val.get("body")
        if body not in bodies or bodies[body].mesh is None:
            raise ctx.err(f"{where}.{what}.body", f"body {body!r} with a mesh does not exist{suggest(str(body), bodies)}")
        b = bodies[body]
        from . import anatomy

        key = (fit, body)
        if key not in ctx.cache and fit in ("femoral_head", "knee_condyles"):
            mesh = read_mesh(b.mesh, units=b.units, keep_largest=True, require_closed=False, name=body)
            ctx.cache[key] = (anatomy.femoral_head_centre(mesh) if fit == "femoral_head"
                              else anatomy.knee_axis(mesh))
        if fit == "femoral_head":
            centre, radius, info = ctx.cache[key]
            rec = {"fit": fit, "body": body, "centre_m": np.asarray(centre, float).tolist(), "radius_m": float(radius),
                   "rms_m": float(info.get("rms_residual", np.nan)) if isinstance(info, dict) else None}
            rec["vertices"] = int(info.get("n_vertices", 0)) if isinstance(info, dict) else None
            if "landmark" in val:
                lm = ctx.vec(val["landmark"], 3, f"{where}.{what}.landmark", scale)
                rec["landmark_m"] = lm.tolist()
                rec["landmark_distance_m"] = float(np.linalg.norm(lm - centre))
            if "acetabulum" in val:
                hip = val["acetabulum"]
                if hip not in bodies or bodies[hip].mesh is None:
                    raise ctx.err(f"{where}.{what}.acetabulum", f"body {hip!r} with a mesh does not exist"
                                  f"{suggest(str(hip), bodies)}")
                hb = bodies[hip]
                hmesh = read_mesh(hb.mesh, units=hb.units, keep_largest=True, require_closed=False, name=hip)
                try:
                    ac, ar, ainfo = anatomy.acetabulum_centre(hmesh, centre, radius)
                except WarpMuscleError as exc:
                    raise ctx.err(f"{where}.{what}.acetabulum", str(exc)) from None
                rec.update(acetabulum_centre_m=np.asarray(ac, float).tolist(), acetabulum_radius_m=float(ar),
                           acetabulum_rms_m=ainfo["rms_residual"],
                           acetabulum_distance_m=ainfo["distance_to_head_centre"])
            ctx.fits[f"{where}.{what}"] = rec
            return np.asarray(centre, float)
        if fit == "knee_condyles":
            point, axis, info = ctx.cache[key]
            ctx.fits[f"{where}.{what}"] = {"fit": fit, "body": body, "point_m": np.asarray(point, float).tolist(),
                                           "axis": np.asarray(axis, float).tolist()}
            if what == "anchor":
                return np.asarray(point, float)
            axis = np.asarray(axis, float)
            if "towards" in val and np.dot(axis, ctx.vec(val["towards"], 3, f"{where}.{what}.towards")) < 0:
                axis = -axis
            return axis
        raise ctx.err(f"{where}.{what}.fit", f"unknown fit {fit!r}{suggest(str(fit), ['femoral_head', 'knee_condyles'])}")
    return ctx.vec(val, 3, f"{where}.{what}", scale)


def _attachment(val, bodies, ctx, where, units, base, scene_name):
    """An attachment table: ``body`` (one body, or a list of bodies fixed to each other: the area
    moves with the first and is selected against all their bones) and one selection rule."""
    ctx.keys(val, _ATTACH_KEYS | {"units"}, where)
    body = val.get("body")
    if body is None:
        raise ctx.err(where, "needs 'body'")
    names = body if isinstance(body, list) else [body]
    if not names or not all(isinstance(b, str) for b in names):
        raise ctx.err(where + ".body", f"must be a body name or a list of body names, got {body!r}")
    for b in names:
        if b not in bodies:
            raise ctx.err(where + ".body", f"body '{b}' does not exist{suggest(b, bodies)}")
    if len(set(names)) != len(names):
        raise ctx.err(where + ".body", f"names a body twice: {names}")
    sel = {k: v for k, v in val.items() if k != "body"}
    sel.setdefault("units", units)
    if sel["units"] not in UNITS:
        raise ctx.err(where + ".units", f"must be one of {sorted(UNITS)}, got {sel['units']!r}")
    if len(names) > 1:
        sel["bodies"] = names[1:]
    rules = [k for k in ("bone_distance", "ids", "point", "end", "path_end", "bone", "landmark") if k in sel]
    if not rules:
        raise ctx.err(where, "needs a selection: bone_distance, ids, point + radius, end + distance, "
                      "bone = \"PATH:D\" or landmark + radius")
    if len(rules) > 1:
        raise ctx.err(where, f"has {len(rules)} selection rules ({', '.join(rules)}); give one")
    rule = rules[0]
    for key in ("end_fraction", "tip_fraction"):
        if key in sel:
            if rule != "bone_distance":
                raise ctx.err(f"{where}.{key}", "applies to the bone_distance rule only")
            f = sel[key]
            if isinstance(f, bool) or not isinstance(f, (int, float)) or not 0 < f <= 1:
                raise ctx.err(f"{where}.{key}", f"must be a fraction in (0, 1], got {f!r}")
    if rule == "bone_distance":
        d = sel["bone_distance"]
        if isinstance(d, bool) or not isinstance(d, (int, float)) or not np.isfinite(d) or d <= 0:
            raise ctx.err(where + ".bone_distance", f"must be a positive length, got {d!r}")
        for b in names:
            if bodies[b].mesh is None:
                raise ctx.err(where + ".bone_distance", f"body '{b}' has no mesh to measure the distance to")
    elif rule == "ids" and isinstance(sel["ids"], str):
        spec = sel["ids"]
        if not spec.startswith("@"):
            raise ctx.err(where + ".ids", f"must be a list of vertex ids or \"@file\", got {spec!r}")
        p = Path(spec[1:])
        p = p if p.is_absolute() else base / p
        try:
            tokens = p.read_text().replace(",", " ").split()
        except (OSError, UnicodeDecodeError) as exc:
            raise ctx.err(where + ".ids", f"cannot read vertex ids from {p}: {exc}") from None
        try:
            sel["ids"] = [int(t) for t in tokens]
        except ValueError:
            bad = next(t for t in tokens if not t.lstrip("-").isdigit())
            raise ctx.err(where + ".ids", f"{p}: {bad!r} is not a vertex id (whole numbers separated by "
                          "spaces, commas or new lines)") from None
        sel["ids_file"] = str(p)
    elif rule == "ids":
        ids = sel["ids"]
        if not isinstance(ids, list) or not all(isinstance(i, int) and not isinstance(i, bool) for i in ids):
            raise ctx.err(where + ".ids", "must be a list of whole numbers or \"@file\"")
    elif rule == "bone":
        spec = sel["bone"]
        if not isinstance(spec, str) or ":" not in spec:
            raise ctx.err(where + ".bone", f"must be \"PATH:D\" (a bone mesh and a distance), got {spec!r}")
        mpath, _, d = spec.rpartition(":")
        try:
            dist = float(d)
        except ValueError:
            dist = float("nan")
        if not np.isfinite(dist) or dist <= 0:
            raise ctx.err(where + ".bone", f"the distance after the last ':' must be a positive length, got {d!r}")
        sel["bone"] = _mesh_path(mpath, base, ctx, where + ".bone", scene_name)
        sel["distance"] = dist
        sel.setdefault("bone_units", sel["units"])
    elif rule == "landmark":
        if not isinstance(sel["landmark"], str):
            raise ctx.err(where + ".landmark", f"must be a landmark name, got {sel['landmark']!r}")
        r = sel.get("radius")
        if isinstance(r, bool) or not isinstance(r, (int, float)) or not np.isfinite(r) or r <= 0:
            raise ctx.err(where + ".radius", f"a landmark area needs a positive radius, got {r!r}")
    return names[0], sel


def _point(val, bodies, ctx, where, scale):
    ctx.keys(val, {"body", "pos"}, where)
    if val.get("body") not in bodies:
        raise ctx.err(where + ".body", f"body {val.get('body')!r} does not exist{suggest(str(val.get('body')), bodies)}")
    return val["body"], ctx.vec(val.get("pos"), 3, where + ".pos", scale)


def _rest_bones_key(scene: Scene) -> str:
    """SHA-256 of the code version and every bone's rest geometry, once per scene: the part of the
    mesh-cache keys that every muscle's clearing and attachment areas share."""
    if "rest" not in scene._bones_digest:
        import hashlib

        from .h5.common import code_version

        h = hashlib.sha256(code_version().encode())
        for v, f in _rest_bones(scene):
            h.update(np.ascontiguousarray(v, float).tobytes())
            h.update(np.ascontiguousarray(f, np.int64).tobytes())
            h.update(b"|")
        scene._bones_digest["rest"] = h.hexdigest()
    return scene._bones_digest["rest"]


def _rest_bones(scene: Scene, exclude=()) -> list:
    """(vertices in the rest pose [m], faces) of every body with a mesh, in scene order."""
    rest = scene.skeleton.poses()
    return [(rest[body].apply(scene.bone_mesh(body).vertices)[0], scene.bone_mesh(body).faces)
            for body, bs in scene.bodies.items() if bs.mesh is not None and body not in exclude]


def generate_muscle_mesh(scene: Scene, spec: MuscleSpec) -> Mesh:
    """A generated muscle surface (``spec.generator``): a fusiform tube swept along the muscle's
    rest-pose path, sized to ``volume`` [m^3], then cleared of every bone by at least ``clearance``
    [m] (default 1 mm) with the bones' signed distance fields (:func:`warpmuscle.geometry.clear_bones`).
    Deterministic. Facts about the result go to ``scene.generated[spec.name]``."""
    from .geometry import bone_surfaces, clear_bones, clear_centre_line, fusiform_profile, fusiform_surface

    g = dict(spec.generator)
    kind = g.pop("kind", "fusiform")
    if kind != "fusiform":
        raise SceneError(f"scene '{scene.name}', muscle '{spec.name}': unknown generator kind '{kind}'")
    if len(spec.path) < 2:
        raise SceneError(f"scene '{scene.name}', muscle '{spec.name}': a generated muscle needs a path of >= 2 points")
    path = scene.path_world(spec.name)[0]
    centres, radii = fusiform_profile(path, volume=float(g.get("volume", 0)) or None, max_radius=g.get("max_radius"),
                                      tendon_radius_ratio=float(g.get("tendon_radius_ratio", 0.25)),
                                      n_along=int(g.get("n_along", 48)),
                                      through_path=bool(g.get("through_path", True)),
                                      smoothing_reference=SMOOTHING_REFERENCE)
    clearance = float(g.get("clearance", 0.001))
    bones = _rest_bones(scene, exclude=g.get("ignore_bones", ()))
    pad = radii.max() + 0.05
    centre_moves, shrunk = clear_centre_line(bone_surfaces(bones, centres.min(axis=0) - pad, centres.max(axis=0) + pad),
                                             centres, radii, clearance)
    v, f = fusiform_surface(centres, radii, n_around=int(g.get("n_around", 24)))
    moved, max_move = clear_bones(bone_surfaces(bones, v.min(axis=0) - 0.05, v.max(axis=0) + 0.05), v, clearance)
    mesh = clean_mesh(v, f, units="m", name=spec.name, source=f"generated ({kind}) along the {spec.source} path")
    # end-section radii: the attachment areas are the end caps (see attachment_ids)
    ends = scene.path_world(spec.name)[0][[0, -1]]
    for key, p in zip(("start_radius", "end_radius"), ends):
        d = np.linalg.norm(mesh.vertices - p, axis=1)
        g[key] = float(np.sort(d)[min(len(d) - 1, int(g.get("n_around", 24)))])
    scene.generated[spec.name] = {"kind": kind, "vertices_moved_out_of_bones": int(moved),
                                   "centre_line_largest_move_m": float(centre_moves), "sections_thinned": int(shrunk),
                                   "largest_move_m": float(max_move), **g}
    return mesh


#: A generated tube's centre line is smoothed as at this many sections whatever its ``n_along``
#: (``geometry.fusiform_profile``'s ``smoothing_reference``), so the surface resolution changes
#: the discretisation, not the line: until the twenty-second session the same 20 passes smoothed a
#: 192-section sartorius over a quarter of the 48-section one's length (its corner at the knee cut
#: far less), and the mesh factor's finer rows were partly another muscle.
SMOOTHING_REFERENCE = 48

#: Defaults of the ``bone_distance`` rule (see :func:`attachment_ids`).
END_FRACTION = 0.35
TIP_FRACTION = 0.05
#: Largest gap [m] between a muscle's end and its bone that the ``bone_distance`` rule bridges.
MAX_END_GAP = 0.015


def attachment_ids(scene: Scene, muscle: str):
    """Origin and insertion vertex ids of a scene muscle, resolving the scene-level rules.

    ``bone_distance = d``: the area where the muscle's end meets its bone. The muscle's length is
    measured along its principal axis; its *end* is the ``end_fraction`` (default 0.35) of that
    length at the end nearer the bone, and its *tip* the last ``tip_fraction`` (default 0.10). The
    area is the surface patches (connected on the mesh) within ``gap + d`` of the bone that lie in
    the end and reach into the tip, where ``gap`` is the tip's own distance from the bone (0 when the
    mesh touches the bone there; segmented data often stops a few millimetres short, up to
    :data:`MAX_END_GAP`). So a patch where the muscle only passes over the bone (mid-muscle, or on a
    neighbouring feature such as the femoral head for an insertion at the lesser trochanter) is
    never chosen; the patches dropped and the gap are in :func:`attachment_details`. With several
    bodies (``body = [a, b]``) the distance is to the nearest of their bones.

    ``landmark = NAME, radius = r``: the vertices within ``r`` of the muscle's surface point nearest
    the named landmark (:meth:`Scene.landmarks`).

    ``path_end``: generated muscles: the end cap around the path's end point.

    Other selections (``ids``, ``point``, ``end``, ``bone = "PATH:D"``) are those of
    :func:`warpmuscle.preprocess.attachments.select_vertices`.
    """
    o, i, _ = _resolve_attachments(scene, muscle)
    return o, i


def attachment_details(scene: Scene, muscle: str) -> tuple[dict, dict]:
    """What the origin and insertion rules found: for each, ``rule`` and rule facts (``gap_m``,
    ``distance_m``, ``patches_dropped`` for ``bone_distance``; ``landmark_gap_m`` for a landmark)."""
    return _resolve_attachments(scene, muscle)[2]


def _resolve_attachments(scene: Scene, muscle: str):
    if muscle in scene._attach_cache:
        return scene._attach_cache[muscle]
    spec = scene.muscle(muscle)
    folder = scene._settings.get("mesh_cache")
    if folder is not None and all("bone_distance" in sel or "landmark" in sel for sel in (spec.origin, spec.insertion)):
        # the rules that search the bones (2 s of bp3d_leg's load), kept on disk under everything they read
        import json

        mesh = scene.muscle_mesh(muscle)

        def build():
            o, i, infos = _find_attachments(scene, muscle)
            return {"origin": np.asarray(o, np.int64), "insertion": np.asarray(i, np.int64),
                    "infos": json.dumps(infos)}

        key = [_rest_bones_key(scene), repr((spec.origin_body, spec.origin, spec.insertion_body, spec.insertion)),
               mesh.vertices, mesh.faces]
        z = cached_arrays(folder, "attachments", key, build)
        scene._attach_cache[muscle] = (z["origin"], z["insertion"], tuple(json.loads(z["infos"])))
    else:
        scene._attach_cache[muscle] = _find_attachments(scene, muscle)
    return scene._attach_cache[muscle]


def _find_attachments(scene: Scene, muscle: str):
    from .preprocess.attachments import attachment_areas

    spec = scene.muscle(muscle)
    mesh = scene.muscle_mesh(muscle)
    sels, infos = [], []
    for end, body, sel in (("origin", spec.origin_body, spec.origin), ("insertion", spec.insertion_body, spec.insertion)):
        info = {"rule": next((k for k in ("bone_distance", "landmark", "path_end", "ids", "point", "end", "bone")
                              if k in sel), "?")}
        if "bone_distance" in sel:
            ids, facts = _bone_distance_area(scene, muscle, end, [body, *sel.get("bodies", ())], sel)
            info.update(facts)
            sels.append({"ids": ids})
        elif "landmark" in sel:
            marks = scene.landmarks()
            name = sel["landmark"]
            if name not in marks:
                raise SceneError(f"scene '{scene.name}', muscle '{muscle}' {end}: no landmark '{name}'"
                                 f"{suggest(name, marks)}; the scene knows: {', '.join(marks) or 'none'} (mark a "
                                 "body with anatomy = \"femur\" etc.)")
            lm = marks[name]["pos"]
            d = np.linalg.norm(mesh.vertices - lm, axis=1)
            near = int(np.argmin(d))
            r = float(sel["radius"]) * UNITS[sel.get("units", "m")]
            sels.append({"ids": np.flatnonzero(np.linalg.norm(mesh.vertices - mesh.vertices[near], axis=1) <= r)})
            info.update(landmark=name, landmark_gap_m=float(d[near]), radius_m=r)
        elif "path_end" in sel:
            # generated muscles: the vertices around the path's end point, within radius_factor
            # times the end section's radius (their cap and the first ring)
            pts = scene.path_world(muscle)[0]
            start = sel["path_end"] == "origin"
            p = pts[0] if start else pts[-1]
            dist = np.linalg.norm(mesh.vertices - p, axis=1)
            g = scene.generated.get(muscle, {})
            r = float(sel.get("radius", 0.0)) * UNITS[sel.get("units", "m")] or 1.05 * g.get(
                "start_radius" if start else "end_radius", float(np.sort(dist)[min(len(dist) - 1, 24)]))
            sels.append({"ids": np.flatnonzero(dist <= r).tolist()})
        else:
            plain = {k: v for k, v in sel.items() if k not in ("end_fraction", "tip_fraction", "bodies", "ids_file")}
            if isinstance(plain.get("bone"), str):
                plain["bone"] = read_mesh(plain["bone"], units=plain.pop("bone_units", plain.get("units", "m")),
                                          keep_largest=True, require_closed=False)
            sels.append(plain)
        infos.append(info)
    o, i = attachment_areas(mesh, sels[0], sels[1])
    return o, i, (infos[0], infos[1])


def _axial(vertices):
    """Each vertex's position along the principal axis, as a fraction 0..1, and the length [m]."""
    from .preprocess.attachments import principal_axis

    s = vertices @ principal_axis(vertices)
    length = max(float(np.ptp(s)), 1e-300)
    return (s - s.min()) / length, length


def _bone_distance_area(scene: Scene, muscle: str, end: str, bodies: list, sel: dict):
    """The ``bone_distance`` rule (see :func:`attachment_ids`): ids and facts."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    from .preprocess.attachments import distance_to_surface

    mesh = scene.muscle_mesh(muscle)
    v = mesh.vertices
    d = float(sel["bone_distance"]) * UNITS[sel.get("units", "m")]
    frac = float(sel.get("end_fraction", END_FRACTION))
    tip = float(sel.get("tip_fraction", TIP_FRACTION))
    rest = scene.skeleton.poses()
    dist = np.full(len(v), np.inf)
    for body in bodies:
        bm = scene.bone_mesh(body)
        bone = Mesh(rest[body].apply(bm.vertices)[0], bm.faces, body, bm.report)
        dist = np.minimum(dist, distance_to_surface(bone, v, max_distance=d + MAX_END_GAP))
    s, length = _axial(v)
    where = f"scene '{scene.name}', muscle '{muscle}' {end} on {'+'.join(bodies)}"
    ends = {}
    for side, from_end in (("min", s), ("max", 1.0 - s)):
        t = from_end <= tip
        ends[side] = (from_end, float(dist[t].min()))
    # the end nearer the bone: the one whose tip is closer to it
    side = min(ends, key=lambda k: ends[k][1])
    from_end, gap = ends[side]
    if gap > MAX_END_GAP:
        raise SceneError(f"{where}: neither end of the muscle comes within {MAX_END_GAP * 1e3:.0f} mm of the bone "
                         f"(its tips are {ends['min'][1] * 1e3:.1f} and {ends['max'][1] * 1e3:.1f} mm away); select "
                         "the area another way (ids, point + radius, landmark + radius)")
    cand = (dist <= gap + d) & (from_end <= frac)
    # patches: connected components of the candidate vertices on the mesh's edges
    f = mesh.faces
    e = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    e = e[cand[e[:, 0]] & cand[e[:, 1]]]
    g = coo_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(len(v), len(v)))
    _, label = connected_components(g, directed=False)
    idx = np.flatnonzero(cand)
    keep, dropped = [], []
    for lab in np.unique(label[idx]):
        members = idx[label[idx] == lab]
        if (from_end[members] <= tip).any():
            keep.append(members)
        else:
            dropped.append({"vertices": int(len(members)),
                            "from_end_mm": float(from_end[members].min() * length * 1e3),
                            "centroid_m": v[members].mean(axis=0).tolist()})
    if not keep:
        raise SceneError(f"{where}: no vertex within {(gap + d) * 1e3:.1f} mm of the bone reaches the muscle's "
                         f"tip (the last {tip:.0%} of its length)")
    ids = np.sort(np.concatenate(keep))
    return ids, {"distance_m": d, "gap_m": gap, "muscle_end": side, "end_fraction": frac, "tip_fraction": tip,
                 "patches_dropped": dropped, "bones": list(bodies)}


#: Parameters of the automatic via-point rule (see :func:`auto_via_points`).
VIA_STATIONS = 24
VIA_SMOOTHING = 3
VIA_TOLERANCE = 0.006
VIA_MIN_TURN_DEG = 15.0
VIA_BONE_DISTANCE = 0.01


def auto_via_points(scene: Scene, muscle: str, *, stations: int = VIA_STATIONS, smoothing: int = VIA_SMOOTHING,
                    tolerance: float = VIA_TOLERANCE, min_turn_deg: float = VIA_MIN_TURN_DEG,
                    bone_distance: float = VIA_BONE_DISTANCE):
    """Via points where the muscle's centre line turns around a bone or runs along one it does not
    attach to, at rest; no hand-placed point.

    Rule: the muscle's centre line is the polyline from the origin area's centroid through the
    centroids of the surface vertices in ``stations`` (24) equal slabs across the straight line
    from the origin to the insertion centroid, to the insertion centroid, smoothed by ``smoothing``
    (3) passes of ``p_k <- (p_{k-1} + 2 p_k + p_{k+1}) / 4``. Slabs that hold attachment vertices
    are left out (the line's ends are the areas' centroids). Douglas-Peucker with ``tolerance``
    (6 mm) keeps the line's corners; a corner becomes a via point when the line turns there by at
    least ``min_turn_deg`` (15 deg) and the muscle's surface in that slab comes within
    ``bone_distance`` (10 mm, measured to the nearest bone vertex) of a bone: the via point is the
    corner, fixed to the body of that bone. Then every bone that is the nearest bone of at least
    three consecutive slabs and is not one the muscle attaches to (the femur under a hamstring or
    the gracilis, the hip bone under the psoas) gets a via point at the middle of that run, fixed to
    it, unless a corner already sits on that bone: without one, a line across two joints would be
    tied only to its end bones. Via points are ordered along the line. Returns
    ``([(body, pos in the body frame [m])], facts)``.
    """
    from scipy.spatial import cKDTree

    mesh = scene.muscle_mesh(muscle)
    o, i = attachment_ids(scene, muscle)
    v = mesh.vertices
    a, b = v[o].mean(axis=0), v[i].mean(axis=0)
    d = b - a
    u = (v - a) @ d / float(d @ d)
    attached = np.zeros(len(v), bool)
    attached[o] = attached[i] = True
    spec = scene.muscle(muscle)
    attached_bodies = {spec.origin_body, spec.insertion_body, *spec.origin.get("bodies", ()),
                       *spec.insertion.get("bodies", ())}
    cents, members = [a], [None]
    for k in range(stations):
        sl = (u >= k / stations) & (u < (k + 1) / stations)
        if sl.sum() >= 3 and not (sl & attached).any():
            cents.append(v[sl].mean(axis=0))
            members.append(sl)
    cents.append(b)
    members.append(None)
    line = np.array(cents)
    for _ in range(smoothing):
        line[1:-1] = 0.25 * (line[:-2] + 2 * line[1:-1] + line[2:])
    keep = _douglas_peucker(line, tolerance)
    rest = scene.skeleton.poses()
    trees = {body: cKDTree(rest[body].apply(scene.bone_mesh(body).vertices)[0])
             for body, bs in scene.bodies.items() if bs.mesh is not None}
    out, facts = [], {"rule": "centre-line corners near a bone", "stations": stations, "smoothing": smoothing,
                      "tolerance_m": tolerance, "min_turn_deg": min_turn_deg, "bone_distance_m": bone_distance,
                      "corners": []}
    found = []  # (station index, body, rest point)
    for j in range(1, len(keep) - 1):
        k0, k, k1 = keep[j - 1], keep[j], keep[j + 1]
        t0, t1 = line[k] - line[k0], line[k1] - line[k]
        turn = float(np.degrees(np.arccos(np.clip(t0 @ t1 / (np.linalg.norm(t0) * np.linalg.norm(t1)), -1, 1))))
        slab = v[members[k]]
        near = [(float(tree.query(slab)[0].min()), body) for body, tree in trees.items()]
        gap, body = min(near) if near else (np.inf, None)
        corner = {"point_m": line[k].tolist(), "turn_deg": turn, "bone": body, "bone_gap_m": gap, "via_point": False}
        if turn >= min_turn_deg and gap <= bone_distance:
            found.append((k, body, line[k]))
            corner["via_point"] = True
        facts["corners"].append(corner)
    # bones the centre line runs along without attaching there
    nearest = [None] + [min(trees, key=lambda b, sl=sl: float(tree_min(trees[b], v[sl]))) for sl in members[1:-1]] + [None]
    facts["runs"] = []
    k = 1
    while k < len(nearest) - 1:
        k_end = k
        while k_end + 1 < len(nearest) - 1 and nearest[k_end + 1] == nearest[k]:
            k_end += 1
        body = nearest[k]
        if k_end - k + 1 >= 3 and body not in attached_bodies and not any(b == body for _, b, _ in found):
            mid = (k + k_end) // 2
            found.append((mid, body, line[mid]))
            facts["runs"].append({"bone": body, "stations": k_end - k + 1, "point_m": line[mid].tolist()})
        k = k_end + 1
    for _, body, p in sorted(found, key=lambda t: t[0]):
        out.append((body, rest[body].inverse_apply(p[None, None])[0, 0]))
    return out, facts


def tree_min(tree, points) -> float:
    """Smallest distance from ``points`` to the points of a k-d tree."""
    return float(tree.query(points)[0].min())


def _douglas_peucker(points: np.ndarray, tol: float) -> list:
    """Indices of the points Douglas-Peucker keeps (first and last always)."""
    def rec(lo, hi):
        if hi <= lo + 1:
            return []
        seg = points[hi] - points[lo]
        n = np.linalg.norm(seg)
        rel = points[lo + 1:hi] - points[lo]
        if n < 1e-12:
            dist = np.linalg.norm(rel, axis=1)
        else:
            dist = np.linalg.norm(rel - np.outer(rel @ seg / n ** 2, seg), axis=1)
        k = int(np.argmax(dist))
        if dist[k] <= tol:
            return []
        mid = lo + 1 + k
        return rec(lo, mid) + [mid] + rec(mid, hi)
    return [0] + rec(0, len(points) - 1) + [len(points) - 1]


def _vertex_areas(mesh: Mesh) -> np.ndarray:
    tri = mesh.vertices[mesh.faces]
    a = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    out = np.zeros(len(mesh.vertices))
    np.add.at(out, mesh.faces.reshape(-1), np.repeat(a / 3.0, 3))
    return out


#: An area whose centroid lies farther than this fraction of the muscle's length from the muscle's
#: nearer end is reported as not at an end.
END_WARNING_FRACTION = 0.25


def attachment_report(scene: Scene, muscles=None) -> list[dict]:
    """One row per attachment area of every muscle (or of ``muscles``): where it is, how big, and
    whether it sits at an end of the muscle.

    Row keys: ``muscle``, ``end`` (origin/insertion), ``body`` (with any extra bones: ``bones``),
    ``rule``, ``vertices``, ``area_m2`` (the area's share of the surface: a third of each adjacent
    triangle), ``centroid_m`` (rest frame), ``from_end_m`` (the centroid's distance along the
    muscle's principal axis from the nearer end of the muscle) and ``from_end_fraction`` (that
    distance over the muscle's length), ``bone_gap_m`` (the area's smallest distance from its bone(s);
    None without a bone mesh), ``landmark`` and ``landmark_m`` (the nearest landmark on the area's
    bones, and its distance from the centroid; None when the scene knows none there), the rule's
    facts (:func:`attachment_details`) and ``warnings`` (a list of sentences: an area not at an end,
    both areas at the same end, patches the rule dropped, a muscle that does not reach its bone).
    """
    from .preprocess.attachments import distance_to_surface

    marks = scene.landmarks()
    rest = scene.skeleton.poses()
    rows = []
    for name in (muscles or list(scene.muscles)):
        spec = scene.muscle(name)
        mesh = scene.muscle_mesh(name)
        o, i, infos = _resolve_attachments(scene, name)
        s, length = _axial(mesh.vertices)
        areas = _vertex_areas(mesh)
        sides = []
        for end, body, sel, ids, info in (("origin", spec.origin_body, spec.origin, o, infos[0]),
                                          ("insertion", spec.insertion_body, spec.insertion, i, infos[1])):
            bones = [body, *sel.get("bodies", ())]
            c = mesh.vertices[ids].mean(axis=0)
            sc = float(np.mean(s[ids]))
            frac = min(sc, 1.0 - sc)
            sides.append("min" if sc < 0.5 else "max")
            gap = None
            with_mesh = [b for b in bones if scene.bodies[b].mesh is not None]
            if with_mesh:
                gap = min(float(distance_to_surface(Mesh(rest[b].apply(scene.bone_mesh(b).vertices)[0],
                                                         scene.bone_mesh(b).faces, b, scene.bone_mesh(b).report),
                                                    mesh.vertices[ids]).min()) for b in with_mesh)
            near = [(float(np.linalg.norm(m["pos"] - c)), k) for k, m in marks.items() if m["body"] in bones]
            lm_d, lm = min(near) if near else (None, None)
            warn = []
            if frac > END_WARNING_FRACTION:
                warn.append(f"the area is not at an end of the muscle: its centroid is {frac:.0%} of the muscle's "
                            f"length ({frac * length * 1e3:.0f} mm) from the nearer end")
            for p in info.get("patches_dropped", ()):
                warn.append(f"dropped a patch of {p['vertices']} vertices near the bone {p['from_end_mm']:.0f} mm "
                            "from the end (the muscle passes over the bone there; not its attachment)")
            if info.get("gap_m", 0.0) > 1e-3:
                warn.append(f"the muscle's end stops {info['gap_m'] * 1e3:.1f} mm short of the bone (segmentation); "
                            f"the area is within {(info['gap_m'] + info['distance_m']) * 1e3:.1f} mm of it")
            if gap is not None and gap > 5e-3:
                warn.append(f"the area is {gap * 1e3:.1f} mm from the bone of '{'+'.join(with_mesh)}' it moves with "
                            "(the bone it arises from may be missing from the data)")
            if info.get("landmark_gap_m", 0.0) > 5e-3:
                warn.append(f"the muscle comes no closer than {info['landmark_gap_m'] * 1e3:.1f} mm to landmark "
                            f"'{info['landmark']}'")
            rows.append({"muscle": name, "end": end, "body": body, "bones": bones, "vertices": int(len(ids)),
                         "area_m2": float(areas[ids].sum()), "centroid_m": c.tolist(),
                         "from_end_m": float(frac * length), "from_end_fraction": float(frac),
                         "bone_gap_m": gap, "landmark": lm, "landmark_m": lm_d, **info, "warnings": warn})
        if sides[0] == sides[1]:
            for r in rows[-2:]:
                r["warnings"].append("origin and insertion lie at the same end of the muscle")
    return rows


def scene_report_lines(scene: Scene) -> list[str]:
    """What ``scene info`` prints after the muscles: each loaded muscle's real-data handling (sliver
    shells dropped, handles, vertices pushed out of bones at rest), its automatic via points, and
    the attachment report (:func:`attachment_report_lines`)."""
    out = ["real data:"]
    for name, spec in scene.muscles.items():
        if spec.generator is not None:
            continue
        rep = scene.muscle_mesh(name).report
        comps = rep.components
        parts = [f"{rep.faces} faces"]
        if len(comps) > 1:
            parts.append(f"{len(comps) - 1} sliver shells dropped ({rep.component_faces_dropped} faces: "
                         f"{', '.join(str(c) for c in comps[1:])})")
        if rep.genus:
            parts.append(f"genus {rep.genus:g} (handles left to the field/contour stage)")
        if name in scene.cleared:
            c = scene.cleared[name]
            parts.append(f"{c['vertices_moved']} vertices pushed out of bones at rest (up to "
                         f"{c['largest_move_m'] * 1e3:.1f} mm; now >= {c['closest_after_m'] * 1e3:.2f} mm outside)")
        if name in scene.repairs:
            parts.append(f"repaired: {scene.repairs[name].get('summary', '')}")
        out.append(f"  {name:14s} " + "; ".join(parts))
        if name in scene.via_rule:
            vp = [c for c in scene.via_rule[name]["corners"] if c["via_point"]]
            out.append(f"  {'':14s} via points ({scene.via_rule[name]['rule']}): "
                       + (", ".join(f"{c['bone']} (turn {c['turn_deg']:.0f} deg, {c['bone_gap_m'] * 1e3:.1f} mm "
                                    "from it)" for c in vp) or "none (straight centre line)"))
    if len(out) == 1:
        out = []
    out.append("attachment areas:")
    return out + attachment_report_lines(attachment_report(scene))


def attachment_report_lines(rows: list[dict]) -> list[str]:
    """:func:`attachment_report` rows as text lines (millimetres), for ``scene info``."""
    out = []
    for r in rows:
        c = np.round(np.asarray(r["centroid_m"]) * 1e3, 1).tolist()
        gap = "no bone mesh" if r["bone_gap_m"] is None else f"{r['bone_gap_m'] * 1e3:.1f} mm from bone"
        lm = "" if r["landmark"] is None else f", {r['landmark_m'] * 1e3:.1f} mm from {r['landmark']}"
        out.append(f"  {r['muscle']:14s} {r['end']:9s} on {'+'.join(r['bones'])}: {r['rule']}, {r['vertices']} vertices, "
                   f"{r['area_m2'] * 1e4:.2f} cm2, centroid {c} mm, {r['from_end_m'] * 1e3:.0f} mm from the "
                   f"muscle's end, {gap}{lm}")
        for w in r["warnings"]:
            out.append(f"  {'':14s} warning: {w}")
    return out
