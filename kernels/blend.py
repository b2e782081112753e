"""The kinematic rung's per-point work (issue 16, docs/ladder.md): the screw blend of each point
between two bone motions, and the enclosed volume of a surface in every frame.

Both in double precision, as the numpy they replace: a thread per (frame, point) or per frame.
"""

from __future__ import annotations

import numpy as np
import warp as wp

wp.set_module_options({"enable_backward": False})

__all__ = ["apply_screw_blend", "eval_surface_volumes", "screw_blend", "surface_volumes"]


@wp.func
def _screw_series(t: wp.float64):
    """c1 = (1 - cos t) / t^2, c2 = (t - sin t) / t^3 (Taylor series below 1e-4)."""
    if t < wp.float64(1.0e-4):
        t2 = t * t
        return wp.float64(0.5) - t2 / wp.float64(24.0), wp.float64(1.0) / wp.float64(6.0) - t2 / wp.float64(120.0)
    return (wp.float64(1.0) - wp.cos(t)) / (t * t), (t - wp.sin(t)) / (t * t * t)


@wp.kernel
def apply_screw_blend(
    # Model:
    points: wp.array(dtype=wp.vec3d),
    segment: wp.array(dtype=int),
    power: wp.array(dtype=wp.float64),
    # per (segment, frame): the motion of the segment's first body, and the relative motion's screw
    outer_R: wp.array2d(dtype=wp.mat33d),
    outer_t: wp.array2d(dtype=wp.vec3d),
    axis: wp.array2d(dtype=wp.vec3d),
    angle: wp.array2d(dtype=wp.float64),
    twist: wp.array2d(dtype=wp.vec3d),
    twist_1: wp.array2d(dtype=wp.vec3d),
    twist_2: wp.array2d(dtype=wp.vec3d),
    # State out:
    out: wp.array2d(dtype=wp.vec3d),
):
    """out[f, i] = A_j(f) D_j(f)^w p_i, with j = segment[i], w = power[i] and the screw of D_j(f)
    given as its unit axis k, angle theta and twist v with phi x v and phi x (phi x v):
    D^w p = exp(w [phi]) p + w v + c1(w theta) w^2 (phi x v) + c2(w theta) w^3 (phi x (phi x v))."""
    f, i = wp.tid()
    j = segment[i]
    w = power[i]
    p = points[i]
    th = w * angle[j, f]
    c = wp.cos(th)
    s = wp.sin(th)
    k = axis[j, f]
    rot = p * c + wp.cross(k, p) * s + k * (wp.dot(k, p) * (wp.float64(1.0) - c))
    c1, c2 = _screw_series(th)
    x = rot + twist[j, f] * w + twist_1[j, f] * (c1 * w * w) + twist_2[j, f] * (c2 * w * w * w)
    out[f, i] = outer_R[j, f] * x + outer_t[j, f]


@wp.kernel
def eval_surface_volumes(
    # Model:
    faces: wp.array2d(dtype=int),
    # State in:
    x: wp.array2d(dtype=wp.vec3d),
    # State out:
    volume: wp.array(dtype=wp.float64),
):
    """volume[f] = sum over faces (a . (b x c)) / 6 of frame f's surface x[f] (a thread per frame)."""
    f = wp.tid()
    v = wp.float64(0.0)
    for n in range(faces.shape[0]):
        v += wp.dot(x[f, faces[n, 0]], wp.cross(x[f, faces[n, 1]], x[f, faces[n, 2]]))
    volume[f] = v / wp.float64(6.0)


def _screws(R: np.ndarray, t: np.ndarray):
    """Per motion (F, 3, 3), (F, 3): unit axis k, angle theta, twist v = V(phi)^-1 t, phi x v and
    phi x (phi x v) (host, float64), with V(phi) = I + c1 [phi] + c2 [phi]^2."""
    from scipy.spatial.transform import Rotation

    R = np.asarray(R, float)
    t = np.asarray(t, float)
    phi = Rotation.from_matrix(R).as_rotvec()
    theta = np.linalg.norm(phi, axis=1)
    small = theta < 1e-4
    ts = np.where(small, 1.0, theta)
    c1 = np.where(small, 0.5 - theta ** 2 / 24, (1 - np.cos(ts)) / ts ** 2)
    c2 = np.where(small, 1 / 6 - theta ** 2 / 120, (ts - np.sin(ts)) / ts ** 3)
    K = np.zeros((len(phi), 3, 3))
    K[:, 0, 1], K[:, 0, 2], K[:, 1, 2] = -phi[:, 2], phi[:, 1], -phi[:, 0]
    K[:, 1, 0], K[:, 2, 0], K[:, 2, 1] = phi[:, 2], -phi[:, 1], phi[:, 0]
    V = np.eye(3)[None] + c1[:, None, None] * K + c2[:, None, None] * (K @ K)
    v = np.linalg.solve(V, t[..., None])[..., 0]
    k = np.divide(phi, theta[:, None], out=np.zeros_like(phi), where=theta[:, None] > 1e-300)
    pv = np.cross(phi, v)
    return k, theta, v, pv, np.cross(phi, pv)


def screw_blend(points, segment, power, outer, relative) -> np.ndarray:
    """(F, n, 3) float64: point i of ``points`` (n, 3) moved by ``A_j D_j^w`` (j = ``segment[i]``,
    w = ``power[i]``); ``outer[j]`` = (R (F, 3, 3), t (F, 3)) is A_j, ``relative[j]`` D_j, or None
    for the identity (the point then moves rigidly with A_j, exactly). Launcher of
    :func:`apply_screw_blend` on the CPU."""
    p = np.ascontiguousarray(points, np.float64).reshape(-1, 3)
    seg = np.ascontiguousarray(segment, np.int32)
    J = len(outer)
    F = np.asarray(outer[0][0]).shape[0]
    R_out, t_out = np.empty((J, F, 3, 3)), np.empty((J, F, 3))
    k, th, v, v1, v2 = (np.zeros((J, F, 3)), np.zeros((J, F)), np.zeros((J, F, 3)), np.zeros((J, F, 3)),
                        np.zeros((J, F, 3)))
    for j in range(J):
        R_out[j], t_out[j] = np.broadcast_to(outer[j][0], (F, 3, 3)), np.broadcast_to(outer[j][1], (F, 3))
        if relative[j] is not None:
            k[j], th[j], v[j], v1[j], v2[j] = _screws(*relative[j])
    out = wp.empty((F, len(p)), dtype=wp.vec3d, device="cpu")
    if len(p) and F:
        a = lambda x, dt: wp.array(np.ascontiguousarray(x), dtype=dt, device="cpu")  # noqa: E731
        wp.launch(apply_screw_blend, dim=(F, len(p)), device="cpu",
                  inputs=[a(p, wp.vec3d), a(seg, int), a(np.asarray(power, np.float64), wp.float64),
                          a(R_out, wp.mat33d), a(t_out, wp.vec3d), a(k, wp.vec3d), a(th, wp.float64),
                          a(v, wp.vec3d), a(v1, wp.vec3d), a(v2, wp.vec3d)],
                  outputs=[out])
    return out.numpy().astype(np.float64, copy=False)


def surface_volumes(x: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(F,) enclosed volume [m^3] of the closed surfaces ``x`` (F, V, 3) with ``faces`` (m, 3);
    launcher of :func:`eval_surface_volumes` on the CPU."""
    x = np.ascontiguousarray(x, np.float64)
    vol = wp.zeros(x.shape[0], dtype=wp.float64, device="cpu")
    if x.shape[0]:
        wp.launch(eval_surface_volumes, dim=x.shape[0], device="cpu",
                  inputs=[wp.array(np.ascontiguousarray(faces, np.int32), dtype=int, device="cpu"),
                          wp.array(x, dtype=wp.vec3d, device="cpu")], outputs=[vol])
    return vol.numpy().astype(np.float64)
