"""Kinematic skeletons: bodies in a tree, moved by hinge and slide joints, some coupled to others.

This is MuJoCo's kinematics for a tree of bodies without free joints, so that a MuJoCo model (the
MyoSuite leg) and a hand-written scene give the same bone poses:

- a body's frame at zero joint values is its parent's frame composed with ``(pos, quat)``;
- then its joints apply in order, each in the current body frame: a hinge rotates by its value
  about ``axis`` through ``anchor``; a slide translates by its value along ``axis``;
- a joint is either *independent* (a coordinate a sweep can drive, such as ``hip_flexion_r``) or
  *coupled*: its value is a polynomial in another joint's value, ``value = sum_k c_k q^k`` (MuJoCo's
  joint equality ``polycoef``, the knee's translations and rotations).

Quaternions are ``(w, x, y, z)``; angles in radians; lengths in metres.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .errors import ParameterError, suggest

__all__ = ["Joint", "Body", "Skeleton", "quat_to_matrix", "axis_angle_matrix", "Pose"]


def quat_to_matrix(q) -> np.ndarray:
    """Rotation matrix of a unit quaternion ``(w, x, y, z)``; batched over leading dimensions."""
    q = np.asarray(q, float)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = np.moveaxis(q, -1, 0)
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
        np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
        np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1),
    ], -2)


def axis_angle_matrix(axis, angle) -> np.ndarray:
    """(..., 3, 3) rotation by ``angle`` (array) about the unit ``axis`` (Rodrigues)."""
    a = np.asarray(axis, float)
    a = a / np.linalg.norm(a)
    th = np.asarray(angle, float)[..., None, None]
    K = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + np.sin(th) * K + (1 - np.cos(th)) * (K @ K)


@dataclass
class Joint:
    """A hinge or slide joint of a body; see the module docstring."""

    name: str
    body: str
    type: str = "hinge"  #: "hinge" or "slide"
    axis: np.ndarray = field(default_factory=lambda: np.array([0.0, 0.0, 1.0]))  #: in the body frame
    anchor: np.ndarray = field(default_factory=lambda: np.zeros(3))  #: hinge point in the body frame [m]
    range: tuple = (-np.inf, np.inf)  #: [rad] or [m]
    coupled_to: str | None = None  #: the joint whose value drives this one
    polynomial: tuple = ()  #: value = sum_k polynomial[k] * q^k of the driving joint

    def __post_init__(self):
        self.axis = np.asarray(self.axis, float).reshape(3)
        self.anchor = np.asarray(self.anchor, float).reshape(3)
        n = np.linalg.norm(self.axis)
        if not np.isfinite(n) or n < 1e-12:
            raise ParameterError(f"joint '{self.name}': axis {self.axis.tolist()} has zero length")
        self.axis = self.axis / n
        if self.type not in ("hinge", "slide"):
            raise ParameterError(f"joint '{self.name}': type must be 'hinge' or 'slide', got {self.type!r}")
        if (self.coupled_to is None) != (len(self.polynomial) == 0):
            raise ParameterError(f"joint '{self.name}': a coupled joint needs both coupled_to and polynomial")
        lo, hi = self.range
        if not lo <= hi:
            shown = (f"[{np.rad2deg(lo):g}, {np.rad2deg(hi):g}] deg" if self.type == "hinge"
                     else f"[{float(lo):g}, {float(hi):g}] m")
            raise ParameterError(f"joint '{self.name}': range {shown} is empty (the lower limit must come first)")


@dataclass
class Body:
    """A rigid body: its frame relative to its parent's at zero joint values."""

    name: str
    parent: str | None = None
    pos: np.ndarray = field(default_factory=lambda: np.zeros(3))
    quat: np.ndarray = field(default_factory=lambda: np.array([1.0, 0.0, 0.0, 0.0]))

    def __post_init__(self):
        self.pos = np.asarray(self.pos, float).reshape(3)
        self.quat = np.asarray(self.quat, float).reshape(4)
        if np.linalg.norm(self.quat) < 1e-12:
            raise ParameterError(f"body '{self.name}': quaternion has zero length")


@dataclass
class Pose:
    """World transforms of one body over frames: ``x_world = R @ x_body + t``."""

    R: np.ndarray  #: (frames, 3, 3)
    t: np.ndarray  #: (frames, 3) [m]

    def apply(self, points) -> np.ndarray:
        """(frames, n, 3) world positions of body-frame ``points`` (n, 3)."""
        return np.einsum("fij,nj->fni", self.R, np.asarray(points, float)) + self.t[:, None, :]

    def inverse_apply(self, points) -> np.ndarray:
        """Body-frame positions of world ``points`` (frames, n, 3) or (n, 3)."""
        p = np.asarray(points, float)
        if p.ndim == 2:
            p = np.broadcast_to(p, (len(self.t),) + p.shape)
        return np.einsum("fji,fnj->fni", self.R, p - self.t[:, None, :])


class Skeleton:
    """Bodies and joints; :meth:`poses` gives every body's world pose for given coordinate values."""

    def __init__(self, bodies: list[Body], joints: list[Joint]):
        self.bodies = {}
        for b in bodies:
            if b.name in self.bodies:
                raise ParameterError(f"body '{b.name}' is defined twice")
            self.bodies[b.name] = b
        for b in bodies:
            if b.parent is not None and b.parent not in self.bodies:
                raise ParameterError(f"body '{b.name}': parent '{b.parent}' does not exist"
                                     f"{suggest(b.parent, self.bodies)}")
        self.order = self._topological()
        self.joints = {}
        for j in joints:
            if j.name in self.joints:
                raise ParameterError(f"joint '{j.name}' is defined twice")
            if j.body not in self.bodies:
                raise ParameterError(f"joint '{j.name}': body '{j.body}' does not exist{suggest(j.body, self.bodies)}")
            self.joints[j.name] = j
        for j in joints:
            if j.coupled_to is not None:
                if j.coupled_to not in self.joints:
                    raise ParameterError(f"joint '{j.name}': coupled_to '{j.coupled_to}' does not exist"
                                         f"{suggest(j.coupled_to, self.joints)}")
                if self.joints[j.coupled_to].coupled_to is not None:
                    raise ParameterError(f"joint '{j.name}': couples to '{j.coupled_to}', itself coupled")

    def _topological(self) -> list[str]:
        order, seen = [], set()

        def visit(name, stack=()):
            if name in seen:
                return
            if name in stack:
                chain = " -> ".join([*stack[stack.index(name):], name])
                raise ParameterError(f"body '{name}': parent chain forms a cycle ({chain}); one of these bodies "
                                     "must have another parent")
            b = self.bodies[name]
            if b.parent is not None:
                visit(b.parent, stack + (name,))
            seen.add(name)
            order.append(name)

        for name in self.bodies:
            visit(name)
        return order

    @property
    def coordinates(self) -> list[str]:
        """Names of the independent joints."""
        return [j.name for j in self.joints.values() if j.coupled_to is None]

    def joint_values(self, q: dict, frames: int) -> dict:
        """Values of every joint over frames, given independent coordinates (others default to 0)."""
        for k in q:
            if k not in self.joints:
                raise ParameterError(f"unknown joint '{k}'{suggest(k, self.joints)}")
            if self.joints[k].coupled_to is not None:
                raise ParameterError(f"joint '{k}' is coupled to '{self.joints[k].coupled_to}'; drive that one")
        vals = {}
        for j in self.joints.values():
            if j.coupled_to is None:
                vals[j.name] = np.broadcast_to(np.asarray(q.get(j.name, 0.0), float), (frames,)).copy()
        for j in self.joints.values():
            if j.coupled_to is not None:
                x = vals[j.coupled_to]
                vals[j.name] = np.polynomial.polynomial.polyval(x, np.asarray(j.polynomial, float))
        return vals

    def poses(self, q: dict | None = None) -> dict[str, Pose]:
        """World pose of every body; ``q`` maps independent joints to scalars or (frames,) arrays."""
        q = q or {}
        frames = max([np.size(v) for v in q.values()] + [1])
        vals = self.joint_values(q, frames)
        by_body = {}
        for j in self.joints.values():
            by_body.setdefault(j.body, []).append(j)
        out = {}
        for name in self.order:
            b = self.bodies[name]
            R = np.broadcast_to(quat_to_matrix(b.quat), (frames, 3, 3)).copy()
            t = np.broadcast_to(b.pos, (frames, 3)).copy()
            if b.parent is not None:
                P = out[b.parent]
                t = np.einsum("fij,fj->fi", P.R, t) + P.t
                R = P.R @ R
            for j in by_body.get(name, []):
                v = vals[j.name]
                if j.type == "slide":
                    t = t + np.einsum("fij,j->fi", R, j.axis) * v[:, None]
                else:
                    Rj = axis_angle_matrix(j.axis, v)
                    # rotate about the anchor: the anchor's world position stays where it is
                    anchor_w = np.einsum("fij,j->fi", R, j.anchor) + t
                    R = R @ Rj
                    t = anchor_w - np.einsum("fij,j->fi", R, j.anchor)
            out[name] = Pose(R, t)
        return out
