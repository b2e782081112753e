"""Scenes: what is simulated, and nothing more than the study needs.

A scene is a TOML file (in the package's ``scenes/`` folder, loaded by name, or any path) naming
bodies (bone meshes and frames), joints (hinges and slides, some coupled to others by polynomials),
sweeps (a joint driven through a range) and muscles (a mesh file or a generator, origin and
insertion bodies with attachment selections, and preprocessing overrides). A ``[scene] builder``
names a Python builder module in ``warpmuscle.scenes`` that fills in generated parts (the default
``lower_limb`` scene reads the MyoSuite leg).

Mesh paths may be absolute, relative to the scene file, ``shared:<path>`` (the project's shared data
folder, see :func:`shared_data_dir`) or ``myosuite:<file>`` (a mesh of the installed ``myo-sim``).
All lengths in a scene file are in its ``units`` (``[scene] units``, default ``m``), angles in degrees
where the key ends in ``_deg``. Inside, everything is SI.

Frames: each body has a frame, placed relative to its parent's frame at zero joint values by
``pos``/``quat``; its bone mesh is given in that frame (``mesh_frame = "body"``) or in the scene's
rest (world) frame (``mesh_frame = "world"``, the default for segmented data whose meshes share
one scanner frame). Muscle meshes are always in the rest frame.
"""

from __future__ import annotations

import dataclasses
import importlib
import importlib.util
import os
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .errors import WarpMuscleError, suggest
from .kinematics import Body, Joint, Pose, Skeleton
from .preprocess.mesh import UNITS, Mesh, clean_mesh, load_mesh
from .preprocess.pipeline import PreprocessParams

__all__ = ["SceneError", "SceneUnavailable", "Scene", "BodySpec", "MuscleSpec", "Sweep", "load_scene",
           "list_scenes", "list_builders", "scene_dir", "shared_data_dir", "attachment_ids",
           "generate_muscle_mesh"]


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


@dataclass
class Sweep:
    """A joint driven through angles while all others stay at zero."""

    name: str
    joint: str
    angles: np.ndarray  #: (frames,) [rad]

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
    _bone_cache: dict = field(default_factory=dict, repr=False)
    _muscle_cache: dict = field(default_factory=dict, repr=False)
    _reach_cache: dict = field(default_factory=dict, repr=False)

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
            m = load_mesh(b.mesh, units=b.units, keep_largest=b.keep_largest, require_closed=False, name=body)
            if b.repair and not m.report.watertight:
                from .anatomy import repair_mesh

                m, self.repairs[body] = repair_mesh(m)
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

    def bone_mesh_world(self, body: str, q: dict | None = None) -> np.ndarray:
        """(frames, n, 3) bone vertices in the world for coordinates ``q`` (rest pose if None)."""
        return self.skeleton.poses(q)[body].apply(self.bone_mesh(body).vertices)

    def muscle_mesh(self, muscle: str) -> Mesh:
        """The muscle's surface in the rest frame [m] (loaded or generated)."""
        spec = self.muscle(muscle)
        if muscle not in self._muscle_cache:
            if spec.generator is not None:
                self._muscle_cache[muscle] = generate_muscle_mesh(self, spec)
            else:
                m = load_mesh(spec.mesh, units=spec.units, keep_largest=spec.keep_largest,
                              require_closed=not spec.repair, name=muscle)
                if spec.repair and not m.report.watertight:
                    from .anatomy import repair_mesh

                    m, self.repairs[muscle] = repair_mesh(m)
                self._muscle_cache[muscle] = m
        return self._muscle_cache[muscle]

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

    def sweep_q(self, sweep: str) -> dict:
        s = self.sweeps[sweep]
        return {s.joint: s.angles}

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
                bw = poses[body].apply(self.bone_mesh(body).vertices)
                blo, bhi = bw.min(axis=1), bw.max(axis=1)
                if ((blo <= mhi) & (bhi >= mlo)).all(axis=1).any():
                    out[body] = sw
        self._reach_cache[key] = out
        return dict(out)


# ----------------------------------------------------------------------------- loading

_SCENE_KEYS = {"name", "description", "units", "builder", "credits"}
_BODY_KEYS = {"mesh", "units", "parent", "pos", "quat", "mesh_frame", "keep_largest", "repair"}
_JOINT_KEYS = {"body", "type", "axis", "anchor", "range_deg", "range", "coupled_to", "polynomial"}
_SWEEP_KEYS = {"joint", "range_deg", "step_deg"}
_ATTACH_KEYS = {"body", "bone_distance", "end_fraction", "path_end", "ids", "point", "radius", "end", "distance", "axis"}
_PARAM_KEYS = {f.name for f in dataclasses.fields(PreprocessParams)}
_MUSCLE_KEYS = {"mesh", "units", "keep_largest", "repair", "generator", "origin", "insertion", "via_points",
                "path"} | _PARAM_KEYS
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
        return a * scale


def load_scene(name_or_path, overrides: dict | None = None) -> Scene:
    """Load a bundled scene by name or a scene TOML by path, validate it and return a :class:`Scene`.

    ``overrides`` maps dotted keys to values (``{"muscles.psoas_r.n_slices": 10}``) applied to the
    parsed TOML before validation.
    """
    text, path = _read(name_or_path)
    ctx = _Ctx(str(path) if path else str(name_or_path))
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise SceneError(f"{ctx.file}: not valid TOML: {exc}") from None
    for key, val in (overrides or {}).items():
        _set_dotted(data, key, val, ctx)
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
            keep_largest=bool(bt.get("keep_largest", True)), repair=bool(bt.get("repair", False)))
    for bname, b in bodies.items():
        if b.parent is not None and b.parent not in bodies:
            raise ctx.err(f"bodies.{bname}.parent", f"body '{b.parent}' does not exist{suggest(b.parent, bodies)}")

    joints = list(built["joints"])
    skeleton_bodies = [Body(b.name, b.parent, b.pos, b.quat) for b in bodies.values()]
    pre = Skeleton(skeleton_bodies, []) if bodies else None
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
        n = int(round((hi - lo) / step)) + 1
        sweeps[sname] = Sweep(sname, j, np.deg2rad(np.linspace(lo, lo + (n - 1) * step, n)))

    defaults = data.get("defaults", {})
    ctx.keys(defaults, _PARAM_KEYS, "[defaults]")
    muscles = {}
    for mname, base_spec in built["muscles"].items():
        muscles[mname] = base_spec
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
                    ob, sel = _attachment(mt[k], bodies, ctx, f"{where}.{k}", units)
                    changes[f"{k}_body"], changes[k] = ob, sel
            if "generator" in mt:
                changes["generator"] = {**(prev.generator or {}), **mt["generator"]}
            muscles[mname] = dataclasses.replace(prev, **changes)
            continue
        for k in ("origin", "insertion"):
            if k not in mt:
                raise ctx.err(where, f"needs '{k}'")
        if "mesh" not in mt and "generator" not in mt:
            raise ctx.err(where, "needs 'mesh' or 'generator'")
        ob, osel = _attachment(mt["origin"], bodies, ctx, where + ".origin", units)
        ib, isel = _attachment(mt["insertion"], bodies, ctx, where + ".insertion", units)
        munits = mt.get("units", units)
        if munits not in UNITS:
            raise ctx.err(where + ".units", f"must be one of {sorted(UNITS)}, got {munits!r}")
        path_pts = [_point(p, bodies, ctx, f"{where}.path[{k}]", scale) for k, p in enumerate(mt.get("path", []))]
        vias = [_point(p, bodies, ctx, f"{where}.via_points[{k}]", scale) for k, p in enumerate(mt.get("via_points", []))]
        muscles[mname] = MuscleSpec(
            name=mname, origin_body=ob, insertion_body=ib, origin=osel, insertion=isel, params=params,
            mesh=_mesh_path(mt["mesh"], base, ctx, where + ".mesh", name) if "mesh" in mt else None,
            units=munits, keep_largest=bool(mt.get("keep_largest", True)), repair=bool(mt.get("repair", False)),
            generator=mt.get("generator"), path=path_pts, via_points=vias, source="scene")
    for mname, m in muscles.items():
        for k in ("origin_body", "insertion_body"):
            if getattr(m, k) not in bodies:
                raise ctx.err(f"muscles.{mname}", f"{k.replace('_', ' ')} '{getattr(m, k)}' does not exist"
                              f"{suggest(getattr(m, k), bodies)}")
    if not muscles:
        raise ctx.err("muscles", "the scene has no muscle")
    return Scene(name=name, description=sc.get("description", ""), path=path, bodies=bodies, skeleton=skel,
                 sweeps=sweeps, muscles=muscles, text=text, credits=built.get("credits", ""), fits=ctx.fits)


def _read(name_or_path):
    p = Path(os.fspath(name_or_path))
    if p.suffix == ".toml" or p.exists():
        if not p.is_file():
            raise SceneError(f"{p}: scene file not found")
        return p.read_text(), p.resolve()
    cand = scene_dir() / f"{name_or_path}.toml"
    if not cand.is_file():
        raise SceneError(f"unknown scene '{name_or_path}'{suggest(str(name_or_path), list_scenes())}; "
                         f"bundled scenes: {', '.join(list_scenes())}; or give a path to a .toml file")
    return cand.read_text(), cand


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
    if spec.startswith("myosuite:"):
        from .myosuite import mesh_dir

        p = Path(mesh_dir()) / spec[len("myosuite:"):]
    else:
        p = Path(spec)
        if not p.is_absolute():
            p = base / p
    if not p.is_file():
        raise ctx.err(where, f"mesh file {p} not found")
    return str(p)


def _fitted(val, what, bodies, base, ctx, where, skel, scene, scale):
    """A vector, or a fitted anatomical feature {fit = "femoral_head"|"knee_condyles", body = ...}."""
    if isinstance(val, dict):
        ctx.keys(val, {"fit", "body", "towards", "landmark"}, f"{where}.{what}")
        fit, body = val.get("fit"), val.get("body")
        if body not in bodies or bodies[body].mesh is None:
            raise ctx.err(f"{where}.{what}.body", f"body {body!r} with a mesh does not exist{suggest(str(body), bodies)}")
        b = bodies[body]
        from . import anatomy

        key = (fit, body)
        if key not in ctx.cache and fit in ("femoral_head", "knee_condyles"):
            mesh = load_mesh(b.mesh, units=b.units, keep_largest=True, require_closed=False, name=body)
            ctx.cache[key] = (anatomy.femoral_head_centre(mesh) if fit == "femoral_head"
                              else anatomy.knee_axis(mesh))
        if fit == "femoral_head":
            centre, radius, info = ctx.cache[key]
            rec = {"fit": fit, "body": body, "centre_m": np.asarray(centre, float).tolist(), "radius_m": float(radius),
                   "rms_m": float(info.get("rms", np.nan)) if isinstance(info, dict) else None}
            if "landmark" in val:
                lm = ctx.vec(val["landmark"], 3, f"{where}.{what}.landmark", scale)
                rec["landmark_m"] = lm.tolist()
                rec["landmark_distance_m"] = float(np.linalg.norm(lm - centre))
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


def _attachment(val, bodies, ctx, where, units):
    ctx.keys(val, _ATTACH_KEYS | {"units"}, where)
    body = val.get("body")
    if body is None:
        raise ctx.err(where, "needs 'body'")
    if body not in bodies:
        raise ctx.err(where + ".body", f"body '{body}' does not exist{suggest(body, bodies)}")
    sel = {k: v for k, v in val.items() if k != "body"}
    sel.setdefault("units", units)
    if not set(sel) - {"units", "end_fraction"}:
        raise ctx.err(where, "needs a selection: bone_distance, ids, point + radius, or end + distance")
    return body, sel


def _point(val, bodies, ctx, where, scale):
    ctx.keys(val, {"body", "pos"}, where)
    if val.get("body") not in bodies:
        raise ctx.err(where + ".body", f"body {val.get('body')!r} does not exist{suggest(str(val.get('body')), bodies)}")
    return val["body"], ctx.vec(val.get("pos"), 3, where + ".pos", scale)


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
                                      n_along=int(g.get("n_along", 48)))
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


def attachment_ids(scene: Scene, muscle: str):
    """Origin and insertion vertex ids of a scene muscle, resolving scene-level rules.

    ``bone_distance = d``: muscle vertices within ``d`` of the attachment body's bone surface (rest
    pose), kept to the muscle's end nearer that bone: the ``end_fraction`` (default 0.35) of the
    muscle's length along its principal axis at that end.
    """
    from .preprocess.attachments import attachment_areas, distance_to_surface, principal_axis

    spec = scene.muscle(muscle)
    mesh = scene.muscle_mesh(muscle)
    rest = scene.skeleton.poses()
    sels = []
    for body, sel in ((spec.origin_body, spec.origin), (spec.insertion_body, spec.insertion)):
        if "bone_distance" in sel:
            d = float(sel["bone_distance"]) * UNITS[sel.get("units", "m")]
            bone_w = rest[body].apply(scene.bone_mesh(body).vertices)[0]
            bone = Mesh(bone_w, scene.bone_mesh(body).faces, body, scene.bone_mesh(body).report)
            dist = distance_to_surface(bone, mesh.vertices, max_distance=d)
            axis = principal_axis(mesh.vertices)
            s = mesh.vertices @ axis
            s = (s - s.min()) / max(np.ptp(s), 1e-300)
            frac = float(sel.get("end_fraction", 0.35))
            near = dist <= d
            if not near.any():
                raise SceneError(f"scene '{scene.name}', muscle '{muscle}': no vertex within {d * 1e3:.1f} mm "
                                 f"of bone '{body}' (closest {dist.min() * 1e3:.1f} mm)")
            low = near & (s <= frac)
            high = near & (s >= 1 - frac)
            # the end nearer the bone: the end whose candidates are closer on average
            pick = low if (low.sum() and (not high.sum() or dist[low].mean() <= dist[high].mean())) else high
            if pick.sum() == 0:
                pick = near
            sels.append({"ids": np.flatnonzero(pick).tolist()})
        elif "path_end" in sel:
            # generated muscles: the vertices around the path's end point, within radius_factor
            # times the end section's radius (their cap and the first ring)
            pts = scene.path_world(muscle)[0]
            start = sel["path_end"] == "origin"
            p = pts[0] if start else pts[-1]
            dist = np.linalg.norm(mesh.vertices - p, axis=1)
            info = scene.generated.get(muscle, {})
            r = float(sel.get("radius", 0.0)) * UNITS[sel.get("units", "m")] or 1.05 * info.get(
                "start_radius" if start else "end_radius", float(np.sort(dist)[min(len(dist) - 1, 24)]))
            sels.append({"ids": np.flatnonzero(dist <= r).tolist()})
        else:
            sels.append({k: v for k, v in sel.items() if k != "end_fraction"})
    return attachment_areas(mesh, sels[0], sels[1])
