"""The potential energy of a state: which of two settled states of a muscle is the lower one.

A quasi-static sweep settles each frame where the forces balance, and where a muscle can rest in
more than one place the state it finds depends on the path (docs/simulator.md, "One pose, two
equilibria"). Both states are equilibria; their potential energies say which one is deeper. The
energy here is the one whose negative gradient the simulator's conservative forces are (tested
against them): springs ``k (|l| - l0)^2 / 2`` (with the pretensioned rest lengths), anchors
``k |target - x|^2 / 2``, the volume ``K (V - V0)^2 / (2 V0)`` (the pressure force is
``K (V0 - V) / V0 dV/dx``) and gravity ``-m g . x``. Damping dissipates and has no energy; the
bone contacts are constraints (a state that satisfies them has none); tethers
(``SimParams.tether_stiffness``) are not counted (their targets are the sweep's, not the model's).
"""

from __future__ import annotations

import numpy as np

from ..errors import ParameterError
from ..kinematics import quat_to_matrix
from .builder import SPRING_KINDS

__all__ = ["potential_energy", "ENERGY_TERMS"]

#: the terms :func:`potential_energy` returns, besides ``total``
ENERGY_TERMS = tuple(SPRING_KINDS) + ("anchors", "volume", "gravity")


def potential_energy(model, q, bone_poses) -> dict:
    """Per world, the potential energy [J] of positions ``q`` (particle_count, 3) [m] with the bones
    at ``bone_poses`` (bone_count, 7: Warp transforms, position then quaternion x, y, z, w, as the
    sweep's frames): ``{term: (world_count,) float64}`` for every term of :data:`ENERGY_TERMS` and
    their ``total``. Two states of one world at the same poses compare by ``total``."""
    q = np.asarray(q, float)
    if q.shape != (model.particle_count, 3) or not np.isfinite(q).all():
        raise ParameterError(f"positions must be finite, shape ({model.particle_count}, 3); got {q.shape}")
    W = model.world_count
    pw = model.particle_world.numpy()
    out = {}
    idx = model.spring_indices.numpy()
    if len(idx):
        L = np.linalg.norm(q[idx[:, 1]] - q[idx[:, 0]], axis=1)
        e = 0.5 * model.spring_stiffness.numpy().astype(float) * (L - model.spring_rest.numpy().astype(float)) ** 2
        sw = pw[idx[:, 0]]
        kind = np.asarray(model.spring_kind)
        for name, code in SPRING_KINDS.items():
            out[name] = np.bincount(sw[kind == code], weights=e[kind == code], minlength=W)
    else:
        out.update({name: np.zeros(W) for name in SPRING_KINDS})
    ap = model.anchor_particle.numpy()
    if len(ap):
        poses = np.asarray(bone_poses, float).reshape(-1, 7)
        if len(poses) != max(model.bone_count, 1):
            raise ParameterError(f"bone_poses must hold {model.bone_count} poses, got {len(poses)}")
        ab = model.anchor_bone.numpy()
        R = quat_to_matrix(poses[ab][:, [6, 3, 4, 5]])  # Warp's (x, y, z, w) as (w, x, y, z)
        target = np.einsum("nij,nj->ni", R, model.anchor_local.numpy().astype(float)) + poses[ab, :3]
        e = 0.5 * model.anchor_stiffness.numpy().astype(float) * np.sum((target - q[ap]) ** 2, axis=1)
        out["anchors"] = np.bincount(pw[ap], weights=e, minlength=W)
    else:
        out["anchors"] = np.zeros(W)
    tri = model.tri_indices.numpy()
    if len(tri):
        a, b, c = q[tri[:, 0]], q[tri[:, 1]], q[tri[:, 2]]
        V = np.bincount(model.tri_world.numpy(), weights=np.einsum("ij,ij->i", a, np.cross(b, c)) / 6.0, minlength=W)
        V0 = model.world_rest_volume.numpy().astype(float)
        K = np.broadcast_to(model.world_volume_stiffness.numpy().astype(float), (W,))
        out["volume"] = 0.5 * K / V0 * (V - V0) ** 2
    else:
        out["volume"] = np.zeros(W)
    g = model.world_gravity.numpy().astype(float).reshape(-1, 3)
    m = model.particle_mass.numpy().astype(float)
    out["gravity"] = np.bincount(pw, weights=-m * np.einsum("ij,ij->i", q, g[pw % len(g)]), minlength=W)
    out["total"] = sum(out[k] for k in ENERGY_TERMS)
    return out
