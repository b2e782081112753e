"""MuJoCo's own answers for the MyoSuite leg, the reference the study is verified against: body
poses, tendon lengths and tendon-Jacobian moment arms over a sweep of one coordinate, with the
other coordinates at ``qpos0`` and the knee's coupled joints set from their polynomials.

Part of :mod:`warpmuscle.myosuite` (read its docstring for the sign conventions).
"""

from __future__ import annotations

import numpy as np

from ..errors import WarpMuscleError, suggest
from ..kinematics import Pose
from .assets import _id, _mujoco, _name, load_mujoco_model
from .convert import MyoLeg, load_leg

__all__ = ["mujoco_qpos", "mujoco_poses", "mujoco_tendon_lengths", "mujoco_moment_arms"]


# ----------------------------------------------------------------------------------- MuJoCo sweeps


def _sweep(leg: MyoLeg, joint: str, angles) -> dict:
    if joint not in leg.skeleton.joints:
        raise WarpMuscleError(f"joint '{joint}' is not in the {leg.side} MyoSuite leg"
                              f"{suggest(joint, leg.skeleton.joints)}; coordinates: {leg.coordinates}")
    return {joint: np.atleast_1d(np.asarray(angles, float))}


def mujoco_qpos(leg: MyoLeg, q: dict | None = None) -> np.ndarray:
    """MuJoCo ``qpos`` rows for Skeleton coordinates: coupled knee joints from their polynomials.

    Parameters
    ----------
    leg : MyoLeg
    q : dict
        Independent joint -> scalar or ``(frames,)`` values [rad or m]; others stay at 0.

    Returns
    -------
    ndarray (frames, nq)
        ``qpos0`` everywhere (the other leg, the foot and any root at their reference), plus
        ``qpos0 + value`` for every Skeleton joint, coupled ones included.
    """
    m = load_mujoco_model()
    q = q or {}
    frames = max([np.size(v) for v in q.values()] + [1])
    vals = leg.skeleton.joint_values(q, frames)
    out = np.broadcast_to(m.qpos0, (frames, m.nq)).copy()
    mujoco = _mujoco()
    for jname, v in vals.items():
        j = _id(m, mujoco.mjtObj.mjOBJ_JOINT, jname, "joint")
        out[:, m.jnt_qposadr[j]] = m.qpos0[m.jnt_qposadr[j]] + v
    return out


def _run(leg: MyoLeg, q: dict, fn):
    mujoco = _mujoco()
    m = load_mujoco_model()
    d = mujoco.MjData(m)
    rows = []
    for qpos in mujoco_qpos(leg, q):
        d.qpos[:] = qpos
        mujoco.mj_kinematics(m, d)
        mujoco.mj_comPos(m, d)
        mujoco.mj_tendon(m, d)
        rows.append(fn(m, d))
    return rows


def mujoco_poses(leg: MyoLeg, q: dict | None = None) -> dict[str, Pose]:
    """MuJoCo's own world poses (``xmat``, ``xpos``) of the leg's bodies, for given coordinates.

    Parameters
    ----------
    leg : MyoLeg
    q : dict
        As for :meth:`Skeleton.poses`.

    Returns
    -------
    dict
        body -> :class:`warpmuscle.kinematics.Pose` over frames.
    """
    mujoco = _mujoco()
    m = load_mujoco_model()
    ids = {b: _id(m, mujoco.mjtObj.mjOBJ_BODY, b, "body") for b in leg.skeleton.bodies}
    rows = _run(leg, q or {}, lambda m, d: {b: (d.xmat[i].reshape(3, 3).copy(), d.xpos[i].copy())
                                            for b, i in ids.items()})
    return {b: Pose(np.stack([r[b][0] for r in rows]), np.stack([r[b][1] for r in rows])) for b in ids}


def _tendon_id(m, leg: MyoLeg, tendon: str) -> int:
    mujoco = _mujoco()
    names = [_name(m, mujoco.mjtObj.mjOBJ_TENDON, i) for i in range(m.ntendon)]
    t = str(tendon)
    for cand in (t, f"{t}_tendon", f"{t}_{leg.side}_tendon"):
        if cand in names:
            return names.index(cand)
    raise WarpMuscleError(f"no MuJoCo tendon '{tendon}' in the MyoSuite leg{suggest(t + '_tendon', names)}"
                          " (gait2392 muscles have no MuJoCo tendon)")


def _tendon_jacobian(m, d, tid: int) -> np.ndarray:
    """Row ``tid`` of the tendon Jacobian dL/dqvel (nv,), dense or sparse ``ten_J`` alike."""
    J = np.asarray(d.ten_J)
    if J.size == m.ntendon * m.nv and not hasattr(m, "ten_J_rownnz"):
        return J.reshape(m.ntendon, m.nv)[tid].copy()
    row = np.zeros(m.nv)
    if hasattr(m, "ten_J_rownnz"):
        adr, nnz = int(m.ten_J_rowadr[tid]), int(m.ten_J_rownnz[tid])
        row[np.asarray(m.ten_J_colind[adr:adr + nnz])] = J.reshape(-1)[adr:adr + nnz]
        return row
    adr, nnz = int(d.ten_J_rowadr[tid]), int(d.ten_J_rownnz[tid])  # older MuJoCo: sparsity in data
    row[np.asarray(d.ten_J_colind[adr:adr + nnz])] = J.reshape(-1)[adr:adr + nnz]
    return row


def mujoco_tendon_lengths(tendon: str, joint: str, angles, side: str = "r") -> np.ndarray:
    """MuJoCo's tendon length ``data.ten_length`` over a sweep of one coordinate.

    Every other degree of freedom is at ``qpos0`` (0 here) and the knee's coupled joints are set
    from their polynomials directly in ``qpos`` (no constraint solver), then ``mj_kinematics``,
    ``mj_comPos`` and ``mj_tendon`` run; wrapping geoms are honoured as MuJoCo does.

    Parameters
    ----------
    tendon : str
        ``"piri_r"``, ``"piri_r_tendon"`` or ``"piri"`` (side added).
    joint : str
        An independent coordinate of the leg, e.g. ``"hip_flexion_r"`` or ``"knee_angle_r"``
        (positive = flexion for both).
    angles : array_like (frames,)
        Coordinate values [rad].
    side : {"r", "l"}

    Returns
    -------
    ndarray (frames,)
        Tendon (muscle-tendon unit) lengths [m].
    """
    leg = load_leg(side)
    m = load_mujoco_model()
    tid = _tendon_id(m, leg, tendon)
    return np.array(_run(leg, _sweep(leg, joint, angles), lambda m, d: float(d.ten_length[tid])))


def mujoco_moment_arms(tendon: str, joint: str, angles, coordinate: str | None = None, side: str = "r",
                       convention: str = "mujoco", total: bool = True) -> np.ndarray:
    """Moment arms of a MuJoCo tendon about a coordinate, from the tendon Jacobian ``data.ten_J``.

    MuJoCo's tendon Jacobian (``ten_J``; ``actuator_moment`` equals it for a tendon actuator of gear
    1) is ``dL/dq``: positive when the tendon *lengthens* as the coordinate grows. OpenSim's moment
    arm is ``-dL/dq`` (positive when the muscle's pull *increases* the coordinate).

    Parameters
    ----------
    tendon : str
        As for :func:`mujoco_tendon_lengths`.
    joint : str
        The coordinate swept over ``angles`` (others at 0, coupled joints from their polynomials).
    angles : array_like (frames,)
        Values of ``joint`` [rad].
    coordinate : str, optional
        The coordinate the moment arm is about; default ``joint``.
    side : {"r", "l"}
    convention : {"mujoco", "opensim"}
        ``"mujoco"`` returns ``dL/dq``; ``"opensim"`` returns ``-dL/dq``.
    total : bool
        With the default True, the derivative along the knee coupling,
        ``dL/dq = J[q] + sum_c J[c] * dpoly_c/dq`` over the joints coupled to ``coordinate`` (what a
        finite difference of :func:`mujoco_tendon_lengths` gives,
        the physically meaningful moment arm when the coupled joints follow the coordinate);
        False returns MuJoCo's partial ``J[q]`` alone.

    Returns
    -------
    ndarray (frames,)
        Moment arms [m] (for a hinge; dimensionless for a slide).
    """
    if convention not in ("mujoco", "opensim"):
        raise WarpMuscleError(f"convention must be 'mujoco' or 'opensim', got {convention!r}")
    mujoco = _mujoco()
    leg = load_leg(side)
    m = load_mujoco_model()
    tid = _tendon_id(m, leg, tendon)
    coordinate = coordinate or joint
    if coordinate not in leg.coordinates:
        raise WarpMuscleError(f"'{coordinate}' is not an independent coordinate of the {leg.side} leg"
                              f"{suggest(coordinate, leg.coordinates)}")
    q = _sweep(leg, joint, angles)
    frames = len(q[joint])
    vals = leg.skeleton.joint_values(q, frames)
    dof = lambda name: int(m.jnt_dofadr[_id(m, mujoco.mjtObj.mjOBJ_JOINT, name, "joint")])  # noqa: E731
    terms = [(dof(coordinate), np.ones(frames))]
    if total:
        for j in leg.skeleton.joints.values():
            if j.coupled_to == coordinate:
                dpoly = np.polynomial.polynomial.polyder(np.asarray(j.polynomial, float))
                terms.append((dof(j.name), np.polynomial.polynomial.polyval(vals[coordinate], dpoly)))
    rows = np.array(_run(leg, q, lambda m, d: _tendon_jacobian(m, d, tid)))
    out = sum(rows[:, k] * w for k, w in terms)
    return -out if convention == "opensim" else out
