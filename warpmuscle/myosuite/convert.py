"""The MyoSuite leg converted into warpmuscle form: :class:`~warpmuscle.kinematics.Skeleton`
kinematics (knee couplings included), bone meshes placed in their body frames, and muscle paths
(MyoSuite's tendons, plus gait2392's for the three muscles MyoSuite lacks), with the helpers that
move and measure those paths.

Part of :mod:`warpmuscle.myosuite` (read its docstring for what was found in the model).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..errors import WarpMuscleError, suggest
from ..kinematics import Body, Joint, Skeleton, quat_to_matrix
from .assets import MyoSuiteModelError, _id, _mujoco, _name, load_mujoco_model, model_path, models_dir

__all__ = ["SPECIFIC_TENSION", "MYOSUITE_MUSCLES", "GAIT2392_MUSCLES", "GAIT2392_SOURCE", "GAIT2392_PIRIFORMIS",
           "PathPoint", "MusclePath", "BoneMesh", "MyoLeg", "load_leg", "site_path_world", "polyline_length",
           "muscle_volume"]


#: Specific tension of skeletal muscle [Pa] used to size a muscle volume as
#: ``V = F_max * L_opt / SPECIFIC_TENSION`` (``PCSA = F_max / sigma``, ``V = PCSA * L_opt``):
#: 25 N/cm^2 = 0.25 MPa, the study's choice and a classic value for skeletal muscle. Models whose
#: forces were derived from MRI muscle volumes used a higher specific tension (about 60 N/cm^2, e.g.
#: Rajagopal et al. 2016, MyoSuite's source), so 0.25 MPa gives volumes up to ~2.4 times theirs.
SPECIFIC_TENSION = 0.25e6

#: The MyoSuite muscles read by :func:`load_leg` (without the side suffix).
MYOSUITE_MUSCLES = ("bflh", "bfsh", "grac", "psoas", "iliacus", "piri", "recfem", "sart")

#: Where :data:`GAIT2392_MUSCLES` comes from.
GAIT2392_SOURCE = ("OpenSim gait2392 (Delp et al. 1990; Anderson & Pandy 1999/2001): "
                   "github.com/opensim-org/opensim-models, "
                   "Models/Gait2392_Simbody/gait2392_thelen2003muscle.osim "
                   "(commit 07927ac79c41c9503f7b8250fbf99f59f767767d), Thelen2003Muscle elements "
                   "gem_r, pect_r, quad_fem_r: GeometryPath/PathPointSet PathPoint <location> [m] "
                   "and <body>, <max_isometric_force> [N], <optimal_fiber_length> [m], "
                   "<tendon_slack_length> [m], <pennation_angle_at_optimal> [rad]")

#: Right-side muscles of the study that MyoSuite lacks, copied from gait2392 (see
#: :data:`GAIT2392_SOURCE`). Points are in OpenSim's ``pelvis`` and ``femur_r`` frames, origin
#: first; every point is a plain PathPoint (no conditional or moving points, no wrapping objects).
#: gait2392's femur_r frame is MyoSuite's (its piriformis femoral point equals MyoSuite's
#: ``piri-P3_r``); MyoSuite's (Rajagopal's) pelvis points were redefined (MyoSuite ``piri-P1_r`` is
#: (-0.1018, -0.0065, 0.0135), gait2392 ``peri_r-P1`` (-0.1396, 0.0003, 0.0235)), so the pelvis
#: points below are used as published. Distances from MyoSuite's bone mesh surfaces (measured in
#: ``tests/test_myosuite.py``): origins on r_pelvis.stl gem 15.5 mm, pect 4.4 mm, quad_fem 1.7 mm;
#: insertions on r_femur.stl gem 2.0 mm, pect 1.3 mm, quad_fem 2.0 mm. The left side is the mirror
#: ``z -> -z`` (as gait2392's ``*_l`` muscles are, e.g. ``quad_fem_l``).
GAIT2392_MUSCLES = {
    "gem_r": {
        "full_name": "inferior gemellus",
        "points": [("gem_r-P1", "pelvis", (-0.1133, -0.082, 0.0714)),
                   ("gem_r-P2", "femur_r", (-0.0142, -0.0033, 0.0443))],
        "max_isometric_force": 164.0,
        "optimal_fiber_length": 0.024,
        "tendon_slack_length": 0.039,
        "pennation_angle_at_optimal": 0.0,
    },
    "pect_r": {
        "full_name": "pectineus",
        "points": [("pect_r-P1", "pelvis", (-0.0431, -0.0768, 0.0451)),
                   ("pect_r-P2", "femur_r", (-0.0122, -0.0822, 0.0253))],
        "max_isometric_force": 266.0,
        "optimal_fiber_length": 0.1,
        "tendon_slack_length": 0.033,
        "pennation_angle_at_optimal": 0.0,
    },
    "quad_fem_r": {
        "full_name": "quadratus femoris",
        "points": [("quad_fem_r-P1", "pelvis", (-0.1143, -0.1151, 0.052)),
                   ("quad_fem_r-P2", "femur_r", (-0.0381, -0.0359, 0.0366))],
        "max_isometric_force": 381.0,
        "optimal_fiber_length": 0.054,
        "tendon_slack_length": 0.024,
        "pennation_angle_at_optimal": 0.0,
    },
}

#: gait2392's piriformis (``peri_r``) path, for checking frames against MyoSuite's ``piri_r``.
GAIT2392_PIRIFORMIS = [("peri_r-P1", "pelvis", (-0.1396, 0.0003, 0.0235)),
                       ("peri_r-P2", "pelvis", (-0.1193, -0.0276, 0.0657)),
                       ("peri_r-P3", "femur_r", (-0.0148, -0.0036, 0.0437))]

_LEG_BODIES = ("pelvis", "femur", "tibia", "patella")


# ----------------------------------------------------------------------------------- data types


@dataclass(frozen=True)
class PathPoint:
    """A muscle path point fixed in a body: ``pos`` [m] in that body's frame."""

    name: str
    body: str
    pos: np.ndarray

    def __post_init__(self):
        object.__setattr__(self, "pos", np.asarray(self.pos, float).reshape(3))


@dataclass
class MusclePath:
    """A muscle's path and strength parameters.

    Attributes
    ----------
    name : str
        e.g. ``"piri_r"`` (MyoSuite's actuator name) or ``"gem_r"`` (gait2392's).
    points : list of PathPoint
        Ordered path points, origin first; MyoSuite sites or gait2392 PathPoints.
    wrap_geoms : tuple of str
        Names of MuJoCo wrapping geoms in the tendon path (empty: the path is the polyline through
        ``points``, exactly MuJoCo's tendon length).
    source : str
        ``"myosuite"`` or ``"gait2392"``.
    tendon : str or None
        The MuJoCo spatial tendon (``"piri_r_tendon"``); None for gait2392 muscles.
    f_max : float
        Maximum isometric force [N].
    l_opt : float
        Optimal fibre length [m] (MyoSuite: MuJoCo's derived ``L0``; see the module docstring).
    l_slack : float
        Tendon (slack) length [m] (MyoSuite: MuJoCo's ``LT``; gait2392: ``tendon_slack_length``).
    params_source : str
        Where ``f_max``, ``l_opt`` and ``l_slack`` were read.
    """

    name: str
    points: list
    wrap_geoms: tuple = ()
    source: str = "myosuite"
    tendon: str | None = None
    f_max: float = float("nan")
    l_opt: float = float("nan")
    l_slack: float = float("nan")
    params_source: str = ""

    @property
    def sites_only(self) -> bool:
        """True when no wrapping geometry is in the path."""
        return len(self.wrap_geoms) == 0

    @property
    def bodies(self) -> list[str]:
        """Body of each path point."""
        return [p.body for p in self.points]

    def volume(self, sigma: float = SPECIFIC_TENSION) -> float:
        """Muscle volume ``F_max * L_opt / sigma`` [m^3]; see :func:`muscle_volume`."""
        return muscle_volume(self.f_max, self.l_opt, sigma)


@dataclass
class BoneMesh:
    """A bone mesh file and its placement in its body's frame: ``x_body = R @ (scale * v_file) + t``.

    Attributes
    ----------
    geom : str
        The MuJoCo mesh geom, e.g. ``"femur_r"``.
    body : str
        The body it belongs to.
    file : pathlib.Path
        Absolute path of the STL in ``myo_sim/models/meshes``.
    R : ndarray (3, 3)
        Rotation, ``R(geom_quat) @ R(mesh_quat)^T`` (identity for this model).
    t : ndarray (3,)
        Translation [m], ``geom_pos - R @ mesh_pos`` (zero for this model).
    scale : ndarray (3,)
        MuJoCo's mesh ``scale`` (ones for this model).
    geom_pos, geom_quat : ndarray (3,), (4,)
        The compiled geom pose in the body frame: the frame of MuJoCo's recentred ``mesh_vert``
        (``x_body = R(geom_quat) @ mesh_vert + geom_pos``).
    """

    geom: str
    body: str
    file: Path
    R: np.ndarray
    t: np.ndarray
    scale: np.ndarray = field(default_factory=lambda: np.ones(3))
    geom_pos: np.ndarray = field(default_factory=lambda: np.zeros(3))
    geom_quat: np.ndarray = field(default_factory=lambda: np.array([1.0, 0.0, 0.0, 0.0]))

    def to_body(self, vertices) -> np.ndarray:
        """Body-frame positions [m] of file vertices ``(n, 3)``."""
        v = np.asarray(vertices, float) * self.scale
        return v @ self.R.T + self.t

    def load(self):
        """The mesh as ``(vertices (n, 3) in the body frame [m], faces (m, 3))``, read with trimesh."""
        import trimesh

        tm = trimesh.load(self.file, force="mesh", process=False)
        return self.to_body(np.asarray(tm.vertices)), np.asarray(tm.faces)


@dataclass
class MyoLeg:
    """One leg of the MyoSuite model in warpmuscle form (see :func:`load_leg`).

    Attributes
    ----------
    side : str
        ``"r"`` or ``"l"``.
    skeleton : Skeleton
        Bodies ``pelvis`` (fixed root), ``femur_<s>``, ``tibia_<s>``, ``patella_<s>``; independent
        joints ``hip_flexion_<s>``, ``hip_adduction_<s>``, ``hip_rotation_<s>``, ``knee_angle_<s>``;
        the seven knee joints coupled to ``knee_angle_<s>``. Values are MuJoCo ``qpos - qpos0``
        (= ``qpos`` here).
    meshes : dict
        body -> list of :class:`BoneMesh` (pelvis: this side's half only; tibia: tibia and fibula).
    muscles : dict
        name -> :class:`MusclePath`: the eight MyoSuite muscles, then the three gait2392 ones.
    model_file : pathlib.Path
        The composed MJCF (:func:`model_path`).
    qpos0 : dict
        MuJoCo ``qpos0`` of every Skeleton joint (all 0 in this model).
    """

    side: str
    skeleton: Skeleton
    meshes: dict
    muscles: dict
    model_file: Path
    qpos0: dict

    @property
    def coordinates(self) -> list[str]:
        """The independent joints (those a sweep may drive)."""
        return self.skeleton.coordinates

    def muscle(self, name: str) -> MusclePath:
        """The muscle ``name`` (with or without the side suffix)."""
        key = _muscle_key(name, self.side, self.muscles)
        return self.muscles[key]


# ----------------------------------------------------------------------------------- conversion


def _side(side: str) -> str:
    s = str(side).lower()
    if s in ("r", "right"):
        return "r"
    if s in ("l", "left"):
        return "l"
    raise WarpMuscleError(f"side must be 'r' or 'l', got {side!r}")


def _muscle_key(name: str, side: str, names) -> str:
    name = str(name)
    for cand in (name, f"{name}_{side}", name.removesuffix("_tendon")):
        if cand in names:
            return cand
    raise WarpMuscleError(f"no muscle '{name}' in the {side} MyoSuite leg{suggest(name, names)}; "
                          f"available: {sorted(names)}")


def _quat_mat(q) -> np.ndarray:
    return quat_to_matrix(np.asarray(q, float))


def _root_pose(m, body_id: int):
    """World pose of a body at qpos0 (its own and its ancestors' joints at their reference)."""
    mujoco = _mujoco()
    d = mujoco.MjData(m)
    d.qpos[:] = m.qpos0
    mujoco.mj_kinematics(m, d)
    return d.xpos[body_id].copy(), d.xquat[body_id].copy()


def _leg_bodies(m, side: str) -> list[int]:
    mujoco = _mujoco()
    ids = [_id(m, mujoco.mjtObj.mjOBJ_BODY, "pelvis", "body")]
    for b in _LEG_BODIES[1:]:
        bid = _id(m, mujoco.mjtObj.mjOBJ_BODY, f"{b}_{side}", "body")
        chain = []
        while bid != ids[0]:
            if bid == 0:
                raise MyoSuiteModelError(f"body '{b}_{side}' does not descend from the pelvis")
            chain.append(bid)
            bid = int(m.body_parentid[bid])
        for c in reversed(chain):
            if c not in ids:
                ids.append(c)
    return ids


def _couplings(m) -> dict:
    """joint1 id -> (joint2 id, polycoef) of the active joint equalities."""
    mujoco = _mujoco()
    out = {}
    active = getattr(m, "eq_active0", np.ones(m.neq, bool))
    for e in range(m.neq):
        if int(m.eq_type[e]) != int(mujoco.mjtEq.mjEQ_JOINT) or not active[e]:
            continue
        out[int(m.eq_obj1id[e])] = (int(m.eq_obj2id[e]), tuple(float(c) for c in m.eq_data[e][:5]))
    return out


def _skeleton(m, body_ids: list[int]):
    mujoco = _mujoco()
    coup = _couplings(m)
    bodies, joints, qpos0 = [], [], {}
    root = body_ids[0]
    for bid in body_ids:
        name = _name(m, mujoco.mjtObj.mjOBJ_BODY, bid)
        if bid == root:
            pos, quat = _root_pose(m, bid)
            bodies.append(Body(name, None, pos, quat))
            continue
        parent = _name(m, mujoco.mjtObj.mjOBJ_BODY, m.body_parentid[bid])
        bodies.append(Body(name, parent, m.body_pos[bid].copy(), m.body_quat[bid].copy()))
        for j in range(m.body_jntadr[bid], m.body_jntadr[bid] + m.body_jntnum[bid]):
            jname = _name(m, mujoco.mjtObj.mjOBJ_JOINT, j)
            jt = int(m.jnt_type[j])
            if jt == int(mujoco.mjtJoint.mjJNT_HINGE):
                kind = "hinge"
            elif jt == int(mujoco.mjtJoint.mjJNT_SLIDE):
                kind = "slide"
            else:
                raise MyoSuiteModelError(f"joint '{jname}' of body '{name}' is a ball or free joint; "
                                         "only hinges and slides below the pelvis are supported")
            rng = tuple(float(x) for x in m.jnt_range[j]) if m.jnt_limited[j] else (-np.inf, np.inf)
            coupled_to, poly = None, ()
            if j in coup:
                j2, poly = coup[j]
                if j2 < 0:
                    raise MyoSuiteModelError(f"joint '{jname}' is locked by an equality without joint2; "
                                             "not supported")
                coupled_to = _name(m, mujoco.mjtObj.mjOBJ_JOINT, j2)
            joints.append(Joint(jname, name, kind, m.jnt_axis[j].copy(), m.jnt_pos[j].copy(), rng,
                                coupled_to, poly))
            qpos0[jname] = float(m.qpos0[m.jnt_qposadr[j]])
    try:
        skel = Skeleton(bodies, joints)
    except WarpMuscleError as e:
        raise MyoSuiteModelError(f"the MyoSuite leg does not form a warpmuscle Skeleton: {e}") from e
    return skel, qpos0


def _meshes(m, body_ids: list[int], side: str) -> dict:
    mujoco = _mujoco()
    out = {}
    for g in range(m.ngeom):
        if int(m.geom_type[g]) != int(mujoco.mjtGeom.mjGEOM_MESH) or int(m.geom_bodyid[g]) not in body_ids:
            continue
        gname = _name(m, mujoco.mjtObj.mjOBJ_GEOM, g)
        if not gname.endswith(f"_{side}"):
            continue  # the pelvis carries both halves; keep this side's
        mid = int(m.geom_dataid[g])
        adr = int(m.mesh_pathadr[mid])
        raw = bytes(m.paths[adr:m.paths.index(b"\0", adr)]).decode()
        f = Path(raw)
        if not f.is_absolute():
            f = models_dir() / f
        Rg, Rm = _quat_mat(m.geom_quat[g]), _quat_mat(m.mesh_quat[mid])
        R = Rg @ Rm.T
        t = m.geom_pos[g] - R @ m.mesh_pos[mid]
        scale = np.asarray(m.mesh_scale[mid], float).copy() if hasattr(m, "mesh_scale") else np.ones(3)
        body = _name(m, mujoco.mjtObj.mjOBJ_BODY, m.geom_bodyid[g])
        out.setdefault(body, []).append(BoneMesh(gname, body, f, R, t, scale, m.geom_pos[g].copy(),
                                                    m.geom_quat[g].copy()))
    return out


def _myosuite_muscle(m, name: str) -> MusclePath:
    mujoco = _mujoco()
    tname = f"{name}_tendon"
    tid = _id(m, mujoco.mjtObj.mjOBJ_TENDON, tname, "tendon")
    points, wraps = [], []
    for k in range(m.tendon_adr[tid], m.tendon_adr[tid] + m.tendon_num[tid]):
        wt, oid = int(m.wrap_type[k]), int(m.wrap_objid[k])
        if wt == int(mujoco.mjtWrap.mjWRAP_SITE):
            points.append(PathPoint(_name(m, mujoco.mjtObj.mjOBJ_SITE, oid),
                                    _name(m, mujoco.mjtObj.mjOBJ_BODY, m.site_bodyid[oid]),
                                    m.site_pos[oid].copy()))
        elif wt in (int(mujoco.mjtWrap.mjWRAP_SPHERE), int(mujoco.mjtWrap.mjWRAP_CYLINDER)):
            wraps.append(_name(m, mujoco.mjtObj.mjOBJ_GEOM, oid))
        else:
            raise MyoSuiteModelError(f"tendon '{tname}' has a {mujoco.mjtWrap(wt).name} element; "
                                     "only sites and wrapping geoms are supported")
    aid = _id(m, mujoco.mjtObj.mjOBJ_ACTUATOR, name, "muscle actuator")
    g = m.actuator_gainprm[aid]
    lr = m.actuator_lengthrange[aid]
    f_max, l0, lt = float(g[2]), float("nan"), float("nan")
    if g[1] > g[0] and lr[1] > lr[0]:
        l0 = float((lr[1] - lr[0]) / (g[1] - g[0]))
        lt = float(lr[0] - g[0] * l0)
    src = ("MuJoCo muscle actuator '%s' (myolegs_muscle.xml): F_max = gainprm[2]; "
           "L_opt = L0 = (lengthrange1 - lengthrange0)/(range1 - range0), l_slack = LT = "
           "lengthrange0 - range0*L0 (mju_muscleGain)" % name)
    if np.allclose(g[:2], (0.1, 1.8)):
        src += "; note range = (0.1, 1.8), apparently bounds rather than a fit: L0 is uncertain"
    return MusclePath(name, points, tuple(wraps), "myosuite", tname, f_max, l0, lt, src)


def _gait2392_muscle(name_r: str, side: str) -> MusclePath:
    rec = GAIT2392_MUSCLES[name_r]
    if side == "r":
        pts = [PathPoint(n, b, p) for n, b, p in rec["points"]]
        return MusclePath(name_r, pts, (), "gait2392", None, rec["max_isometric_force"],
                          rec["optimal_fiber_length"], rec["tendon_slack_length"], GAIT2392_SOURCE)
    # gait2392's left muscles are the z -> -z mirror of the right ones (e.g. quad_fem_l)
    pts = [PathPoint(n.replace("_r-", "_l-"), b[:-2] + "_l" if b.endswith("_r") else b,
                     np.asarray(p, float) * (1.0, 1.0, -1.0)) for n, b, p in rec["points"]]
    return MusclePath(name_r[:-2] + "_l", pts, (), "gait2392", None, rec["max_isometric_force"],
                      rec["optimal_fiber_length"], rec["tendon_slack_length"],
                      GAIT2392_SOURCE + " (right side mirrored z -> -z)")


def load_leg(side: str = "r") -> MyoLeg:
    """Convert one leg of the installed MyoSuite model into warpmuscle kinematics, meshes and paths.

    Parameters
    ----------
    side : {"r", "l"}
        Which leg; the study uses the right one.

    Returns
    -------
    MyoLeg
        Skeleton (pelvis fixed at its MJCF pose, hips and knee with the knee's polynomial
        couplings), bone meshes with their body-frame placement, and the muscles
        ``bflh, bfsh, grac, psoas, iliacus, piri, recfem, sart`` (MyoSuite, ``source="myosuite"``)
        and ``gem, pect, quad_fem`` (``source="gait2392"``), each suffixed ``_<side>``.

    Raises
    ------
    MyoSuiteUnavailable
        Without ``mujoco`` or ``myo-sim``.
    MyoSuiteModelError
        If the installed model lacks an expected body, joint, tendon or actuator.
    """
    side = _side(side)
    m = load_mujoco_model()
    body_ids = _leg_bodies(m, side)
    skel, qpos0 = _skeleton(m, body_ids)
    meshes = _meshes(m, body_ids, side)
    muscles = {}
    for base in MYOSUITE_MUSCLES:
        mp = _myosuite_muscle(m, f"{base}_{side}")
        for p in mp.points:
            if p.body not in skel.bodies:
                raise MyoSuiteModelError(f"muscle '{mp.name}': site '{p.name}' is on body '{p.body}', "
                                         "outside the converted leg")
        muscles[mp.name] = mp
    for name_r in GAIT2392_MUSCLES:
        mp = _gait2392_muscle(name_r, side)
        muscles[mp.name] = mp
    return MyoLeg(side, skel, meshes, muscles, model_path(), qpos0)


# ----------------------------------------------------------------------------------- our paths


def site_path_world(leg: MyoLeg, muscle, q: dict | None = None) -> np.ndarray:
    """World positions of a muscle's path points, moved by the leg's :class:`Skeleton`.

    Parameters
    ----------
    leg : MyoLeg
    muscle : str or MusclePath
        e.g. ``"piri_r"`` / ``"piri"`` or a :class:`MusclePath` of ``leg``.
    q : dict
        Independent coordinate -> scalar or ``(frames,)`` values (others 0).

    Returns
    -------
    ndarray (frames, n_points, 3)
        Positions [m] in the world frame (MuJoCo's world: z up).
    """
    mp = muscle if isinstance(muscle, MusclePath) else leg.muscle(muscle)
    poses = leg.skeleton.poses(q or {})
    cols = []
    for p in mp.points:
        if p.body not in poses:
            raise WarpMuscleError(f"muscle '{mp.name}': point '{p.name}' is on body '{p.body}', not in the leg")
        cols.append(poses[p.body].apply(p.pos[None, :])[:, 0, :])
    return np.stack(cols, axis=1)


def polyline_length(points) -> np.ndarray:
    """Length of the polyline through ``points`` (..., n, 3) [m]; shape ``(...)``."""
    p = np.asarray(points, float)
    if p.ndim < 2 or p.shape[-1] != 3:
        raise WarpMuscleError(f"polyline_length needs (..., n, 3) points, got shape {p.shape}")
    return np.linalg.norm(np.diff(p, axis=-2), axis=-1).sum(axis=-1)


def muscle_volume(f_max: float, l_opt: float, sigma: float = SPECIFIC_TENSION) -> float:
    """Muscle volume from strength: ``V = F_max * L_opt / sigma`` [m^3].

    Physiological cross-sectional area is ``PCSA = F_max / sigma`` and volume ``PCSA * L_opt``
    (fibre length at optimum), with specific tension ``sigma = 0.25 MPa`` (25 N/cm^2) by default
    (:data:`SPECIFIC_TENSION`).

    Parameters
    ----------
    f_max : float
        Maximum isometric force [N].
    l_opt : float
        Optimal fibre length [m].
    sigma : float
        Specific tension [Pa].
    """
    if not (sigma > 0 and np.isfinite(f_max) and np.isfinite(l_opt)):
        raise WarpMuscleError(f"muscle_volume needs finite F_max, L_opt and sigma > 0; got {f_max}, {l_opt}, {sigma}")
    return float(f_max) * float(l_opt) / float(sigma)
