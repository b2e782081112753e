"""The semi-implicit step in plain numpy on a Model's own arrays: the reference the Warp step is
checked against and timed against (``bench throughput`` section 2)."""

from __future__ import annotations

import math

import numpy as np

from ..sim import SolverSemiImplicit
from .timing import best_per_call

__all__ = ["NumpySemiImplicit", "numpy_check", "numpy_step_time"]


def _quat_slerp(a, b, t):
    d = float(np.dot(a, b))
    if d < 0:
        b, d = -b, -d
    if d > 0.9995:
        q = a + t * (b - a)
        return q / np.linalg.norm(q)
    th = math.acos(min(d, 1.0))
    return (math.sin((1 - t) * th) * a + math.sin(t * th) * b) / math.sin(th)


def _quat_matrix(q):
    x, y, z, w = q
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


class NumpySemiImplicit:
    """The semi-implicit step of :class:`SolverSemiImplicit` in plain numpy (float32 like Warp),
    on the arrays of a Model (read once with ``.numpy()``): spring forces with damping (eq. 7, 10),
    anchor springs, volume pressure, symplectic Euler with node damping (eq. 8, 9, 11), bone-attached
    particles following their bone. Forces accumulate with one ``np.bincount`` per component over
    the concatenated spring, anchor and triangle contributions (``accumulate="add.at"``: one
    ``np.add.at`` instead). Worlds are all live (no divergence flags), as in the benchmark."""

    def __init__(self, model, accumulate: str = "bincount"):
        m = model
        self.accumulate = accumulate
        f32 = np.float32
        idx = m.spring_indices.numpy()
        self.N = m.particle_count
        self.si, self.sj = idx[:, 0].astype(np.intp), idx[:, 1].astype(np.intp)
        self.k = m.spring_stiffness.numpy().astype(f32)  # [N/m] per spring
        self.rest = m.spring_rest.numpy().astype(f32)
        self.damp = m.spring_damping.numpy().astype(f32)[:, None]
        self.ap = m.anchor_particle.numpy().astype(np.intp)
        self.ab = m.anchor_bone.numpy().astype(np.intp)
        self.al = m.anchor_local.numpy().astype(f32)
        self.ak = m.anchor_stiffness.numpy().astype(f32)[:, None]
        tri = m.tri_indices.numpy().astype(np.intp)
        self.t0, self.t1, self.t2 = tri[:, 0], tri[:, 1], tri[:, 2]
        self.tw = m.tri_world.numpy().astype(np.intp)
        self.W = m.world_count
        self.V0 = m.world_rest_volume.numpy().astype(f32)
        kv = m.world_volume_stiffness.numpy()
        self.Kv = kv[np.arange(self.W) % len(kv)].astype(f32)
        pw = m.particle_world.numpy()
        from ..kernels.softbody import inertia_arrays

        inv_inertia, gravity_scale = inertia_arrays(m)  # (the inverse masses and ones without mass scaling)
        self.im = inv_inertia.numpy().astype(f32)[:, None]
        self.gs = gravity_scale.numpy().astype(f32)[:, None]
        self.bone = m.particle_bone.numpy()
        self.attached = np.flatnonzero(self.bone >= 0)
        self.local = m.particle_local.numpy().astype(f32)
        g = m.world_gravity.numpy()
        self.g = np.where(self.gs != 1, g[pw % len(g)] * self.gs, g[pw % len(g)]).astype(f32)
        c = m.world_node_damping.numpy()
        self.cim = (c[pw % len(c)][:, None] * self.im).astype(f32)
        ds = m.world_dt_scale.numpy()
        self.dts = ds[pw % len(ds)].astype(f32)[:, None]
        self.acc = np.concatenate([self.si, self.sj, self.ap, self.t0, self.t1, self.t2])

    @staticmethod
    def bone_frames(pose_prev, pose_next, alpha):
        """(B, 3, 3) rotations and (B, 3) translations of interp(prev, next, alpha)."""
        R, T = [], []
        for a, b in zip(np.asarray(pose_prev, float), np.asarray(pose_next, float)):
            T.append(a[:3] + alpha * (b[:3] - a[:3]))
            R.append(_quat_matrix(_quat_slerp(a[3:], b[3:], alpha)))
        return np.asarray(R, np.float32), np.asarray(T, np.float32)

    def step(self, q, qd, R, T, dt):
        """One step from (q, qd) with bone frames (R, T); returns (q', qd')."""
        d = q[self.sj] - q[self.si]
        l = np.sqrt(np.einsum("ij,ij->i", d, d))
        good = l >= np.float32(1e-12)
        s = np.where(good, self.k * (l - self.rest) / np.where(good, l, np.float32(1)), np.float32(0))
        fs = d * s[:, None] + (qd[self.sj] - qd[self.si]) * (self.damp * good[:, None])
        target = np.einsum("aij,aj->ai", R[self.ab], self.al) + T[self.ab]
        fa = (target - q[self.ap]) * self.ak
        x0, x1, x2 = q[self.t0], q[self.t1], q[self.t2]
        vol = np.bincount(self.tw, weights=np.einsum("ij,ij->i", x0, np.cross(x1, x2)), minlength=self.W) / 6.0
        p = (self.Kv * (self.V0 - vol.astype(np.float32)) / self.V0)[self.tw]
        n = np.cross(x1 - x0, x2 - x0) * (p / np.float32(6))[:, None]
        w = np.concatenate([fs, -fs, fa, n, n, n])
        if self.accumulate == "add.at":
            f = np.zeros_like(q)
            np.add.at(f, self.acc, w)
        else:
            f = np.empty_like(q)
            for c in range(3):
                f[:, c] = np.bincount(self.acc, weights=w[:, c], minlength=self.N)
        h = np.float32(dt) * self.dts
        v = qd + h * (f * self.im + self.g - qd * self.cim)
        q_new = q + h * v
        if len(self.attached):
            a = self.attached
            x = np.einsum("aij,aj->ai", R[self.bone[a]], self.local[a]) + T[self.bone[a]]
            v[a] = (x - q[a]) / h[a]
            q_new[a] = x
        return q_new, v


def numpy_check(model, dt: float, steps: int = 10) -> dict:
    """Run ``steps`` Warp and numpy steps from rest with a slightly moved bone (so the bone
    transform is exercised); the largest position and velocity differences."""
    rot = np.array([0.0, 0.0, math.sin(0.5e-4), math.cos(0.5e-4)])  # 1e-4 rad about z
    pose = np.concatenate([[1e-5, 0.0, 0.0], rot])[None].repeat(model.bone_count, 0)
    solver = SolverSemiImplicit(model)
    s0, s1 = model.state(), model.state()
    control = model.control()
    control.set_poses(pose, pose)
    ref = NumpySemiImplicit(model)
    R, T = ref.bone_frames(pose, pose, 1.0)
    q, qd = model.particle_q0.numpy().copy(), np.zeros((model.particle_count, 3), np.float32)
    for _ in range(steps):
        solver.step(s0, s1, control, dt)
        s0, s1 = s1, s0
        q, qd = ref.step(q, qd, R, T, dt)
    qw, vw = s0.particle_q.numpy(), s0.particle_qd.numpy()
    dq = float(np.abs(qw - q).max())
    dv = float(np.abs(vw - qd).max())
    moved = float(np.abs(qw - model.particle_q0.numpy()).max())
    tol = 1e-8 + 32 * float(np.finfo(np.float32).eps) * float(np.abs(qw).max())  # 32 float32 ulp of the coordinates
    return {"steps": steps, "max_dq_m": dq, "max_dv_m_s": dv, "max_v_m_s": float(np.abs(vw).max()),
            "moved_m": moved, "tol_m": tol, "ok": bool(dq <= tol and np.isfinite(qw).all())}


def numpy_step_time(model, dt: float, target_s: float, accumulate: str = "bincount") -> float:
    ref = NumpySemiImplicit(model, accumulate)
    R, T = ref.bone_frames(model.control().pose_prev.numpy(), model.control().pose_next.numpy(), 1.0)
    st = {"q": model.particle_q0.numpy().copy(), "qd": np.zeros((model.particle_count, 3), np.float32)}

    def one():
        st["q"], st["qd"] = ref.step(st["q"], st["qd"], R, T, dt)

    return best_per_call(one, "cpu", target_s, repeats=3)[0]


# ----------------------------------------------------------------------------- PyBullet
