"""Moment arms of action lines (thesis Section 5), OpenSim sign r = -dL/dq [m]."""

from __future__ import annotations

from typing import Sequence

import numpy as np

from ..errors import ParameterError, suggest
from .constants import MOMENT_ARM_METHODS
from .curves import ActionLine
from .geometry import _apply_per_body, _unit, polyline_lengths
from .inputs import Kinematics

__all__ = ["moment_arm_fd", "smooth_poly", "frame_leverage", "moment_arm_fixed_topology", "moment_arm_virtual_work",
           "compute_moment_arms"]


def moment_arm_fd(lengths, angles) -> np.ndarray:
    """Moment arm by finite differences along the sweep (thesis eq. 14), OpenSim sign.

    ``r = -dL/dq`` [m] from ``np.gradient`` (second-order central differences inside, second-order
    one-sided at the ends; first order when F < 3). The thesis reported ``+dl/dtheta`` in cm.

    Parameters
    ----------
    lengths : (F, ...) float
        Lengths along the sweep [m].
    angles : (F,) float
        Joint angles [rad] (need not be uniform).

    Returns
    -------
    (F, ...) float
        Moment arms [m].
    """
    L = np.asarray(lengths, float)
    a = np.asarray(angles, float)
    if len(a) < 2:
        return np.full_like(L, np.nan)
    return -np.gradient(L, a, axis=0, edge_order=2 if len(a) >= 3 else 1)


def smooth_poly(values, angles, degree: int = 4) -> np.ndarray:
    """Least-squares polynomial in the angle through ``values`` (the thesis' "Poly" curves).

    Parameters
    ----------
    values : (F, ...) float
        E.g. moment arms [m]; NaN frames are left out of the fit.
    angles : (F,) float
        [rad]; mapped to [-1, 1] for conditioning.
    degree : int
        Polynomial degree (thesis: 4), lowered to F - 1 when there are fewer frames.

    Returns
    -------
    (F, ...) float
        The fitted polynomial at every frame (same unit as ``values``).
    """
    y = np.asarray(values, float)
    a = np.asarray(angles, float)
    span = np.ptp(a)
    x = (2 * (a - a.min()) / span - 1) if span > 0 else np.zeros_like(a)
    Y = y.reshape(len(a), -1)
    out = np.full_like(Y, np.nan)
    V = np.vander(x, min(degree, len(a) - 1) + 1, increasing=True)
    ok = np.isfinite(Y)
    full = ok.all(axis=0)
    if full.any():
        out[:, full] = V @ np.linalg.lstsq(V, Y[:, full], rcond=None)[0]
    for j in np.flatnonzero(~full):  # only columns with NaN frames
        m = ok[:, j]
        if m.sum() > 0:
            d = min(degree, int(m.sum()) - 1)
            out[:, j] = V[:, :d + 1] @ np.linalg.lstsq(V[m, :d + 1], Y[m, j], rcond=None)[0]
    return out.reshape(y.shape)


def frame_leverage(angles, degree: int = 4) -> np.ndarray:
    """(F,) how much each frame's length weighs in the smoothed finite-difference moment arm
    (:func:`moment_arm_fd` then :func:`smooth_poly`, the study's ``fd_poly``), relative to the
    median frame: the RMS over the sweep of the moment arm's change per unit change of that
    frame's length (the map is linear, so this is exact), divided by the median of those.

    On a uniform sweep the two frames at each end weigh 10-15x the median (19 frames: 9.8, 11.0,
    then 1.5 and below; 26 frames: 14.7, 15.3, 2.3): the one-sided differences at the ends and the
    polynomial's ends both lean on them. A length error at the last frame moves the whole curve's
    end."""
    a = np.asarray(angles, float)
    if len(a) < 2:
        return np.ones(len(a))
    M = smooth_poly(moment_arm_fd(np.eye(len(a)), a), a, degree)  # column k: the response to frame k
    s = np.sqrt(np.mean(M ** 2, axis=0))
    return s / np.median(s)


def moment_arm_fixed_topology(line: ActionLine, kin: Kinematics, h: float = 1e-4) -> np.ndarray:
    """Moment arm with each frame's point set frozen in its bone frames, OpenSim sign.

    At every frame the carriers are fixed in their bones (``line.carrier_body``), the bones are
    moved to the poses at ``q +- h`` through ``Kinematics.poses``, and
    ``r = -(L(q + h) - L(q - h)) / (2 h)`` [m] (the thesis' ``+dl/dtheta`` with the sign flipped).
    Deformable lines freeze each frame's points in the bone :func:`~.curves.frozen_bodies` gives
    (the nearest bone surface at that frame with ``MuscleFrames.bones``, else half arc length);
    Bezier lines move their control points and resample the curve with the same segments.

    Parameters
    ----------
    line : ActionLine
    kin : Kinematics
    h : float
        Joint step [rad].

    Returns
    -------
    (F, B) float
        Moment arms [m].
    """
    R, t = kin.frame_stack(line.body_names)
    (Rp, tp), (Rm, tm) = kin.shifted_stack(line.body_names, h)
    Rt = np.swapaxes(R, -1, -2)
    L = []
    for Rs, ts in ((Rp, tp), (Rm, tm)):
        A = Rs @ Rt
        c = ts - np.einsum("bfij,bfj->bfi", A, t)
        L.append(polyline_lengths(line.points(_apply_per_body(line.carriers, line.carrier_body, A, c))))
    return -(L[0] - L[1]) / (2 * h)


def moment_arm_virtual_work(line: ActionLine, kin: Kinematics, h: float = 1e-4) -> np.ndarray:
    """Analytic virtual-work moment arm of the frozen point set, OpenSim sign.

    The same quantity as :func:`moment_arm_fixed_topology` (the derivative of the frozen length),
    computed analytically: kept as that method's test, not as a method of the tables.

    With ``e_k`` the unit vector of segment ``k`` of the polyline, each point ``i`` carries the unit
    tension ``u_out - u_in = e_i - e_{i-1}`` (zero beyond the ends), and
    ``dL/dq = sum_i (u_in - u_out) . dp_i/dq``, so ``r = -dL/dq = sum_i (u_out - u_in) . dp_i/dq``:
    the virtual work of the unit tension on the bones per unit joint rotation; for a hinge
    ``dp/dq = axis x (p - c)`` and this is the moment of the unit tension about the axis
    (OpenSim's approach). ``dp/dq`` of a bone point comes from the pose derivative
    (:meth:`Kinematics.velocity_field`: analytic when ``pose_derivatives`` is given, else central
    differences of the poses with step ``h``). Bezier lines apply it to their fine polyline, whose
    point velocities are the Bernstein combinations of the control points' velocities.

    Returns
    -------
    (F, B) float
        Moment arms [m].
    """
    W, dt = kin.velocity_field(line.body_names, h)
    R, t = kin.frame_stack(line.body_names)
    c = dt - np.einsum("bfij,bfj->bfi", W, t)  # v(p) = W p + (dt - W t)
    v = _apply_per_body(line.carriers, line.carrier_body, W, c)
    p = line.points()
    if line.weights is not None:
        v = np.einsum("pc,fbcx->fbpx", line.weights, v)
    e = _unit(np.diff(p, axis=-2))  # (F, B, P-1, 3)
    z = np.zeros(e.shape[:-2] + (1, 3))
    tension = np.concatenate([e, z], axis=-2) - np.concatenate([z, e], axis=-2)  # u_out - u_in
    return (tension * v).sum(axis=(-1, -2))


def compute_moment_arms(lines: dict, kin: Kinematics, *, h: float = 1e-4, degree: int = 4,
                        methods: Sequence[str] = MOMENT_ARM_METHODS) -> dict:
    """Moment arms [m] (OpenSim sign) of every line by every method.

    Returns
    -------
    dict
        ``{line: {method: (F, B) array}}`` with methods among ``MOMENT_ARM_METHODS``: ``fd`` (raw
        finite differences along the sweep, of ``ActionLine.fd_lengths`` where a line sets them),
        ``fd_poly`` (``fd`` smoothed by a ``degree`` polynomial) and ``fixed_topology``.
    """
    bad = [m for m in methods if m not in MOMENT_ARM_METHODS]
    if bad:
        raise ParameterError(f"unknown moment-arm method '{bad[0]}'{suggest(bad[0], MOMENT_ARM_METHODS)}")
    out = {}
    for name, line in lines.items():
        d = {}
        if "fd" in methods or "fd_poly" in methods:
            fd = moment_arm_fd(line.lengths if line.fd_lengths is None else line.fd_lengths, kin.angles)
            if "fd" in methods:
                d["fd"] = fd
            if "fd_poly" in methods:
                d["fd_poly"] = smooth_poly(fd, kin.angles, degree)
        if "fixed_topology" in methods:
            d["fixed_topology"] = moment_arm_fixed_topology(line, kin, h)
        out[name] = d
    return out
