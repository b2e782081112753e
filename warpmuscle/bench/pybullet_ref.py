"""PyBullet's mass-spring soft body on the same mesh and step: the thesis's engine, timed per step
(``bench throughput`` section 3). The body hangs AT REST (nothing moves, ends anchored to the
world) with its spring stiffness and damping taken from warpmuscle's model: a per-step cost figure
only, not the comparison of the real job, which is ``warpmuscle bench peers``
(:mod:`warpmuscle.bench.peers`: the psoas on two bodies through the hip sweep, settled frames)."""

from __future__ import annotations

import os
import tempfile
import time

import numpy as np

__all__ = ["pybullet_available", "pybullet_time"]


def pybullet_available() -> tuple[bool, str]:
    try:
        import pybullet  # noqa: F401
    except Exception as e:  # noqa: BLE001
        return False, f"pybullet not importable ({type(e).__name__}: {e}); pip install pybullet==3.2.7"
    return True, ""


def pybullet_time(muscle, model, dt: float, steps: int, ref_steps: int = 10) -> dict:
    """PyBullet's mass-spring soft body on the muscle's surface (the thesis's setup: surface and
    bending springs, the end vertices anchored to the world), at rest, its springs' stiffness and
    damping those of world 0 of ``model``; ``steps`` steps of ``dt`` timed."""
    import pybullet as p
    from scipy.spatial import cKDTree

    V, F = np.asarray(muscle.mesh.vertices, float), np.asarray(muscle.mesh.faces, np.int64)
    prm = model.params[0]
    kind = np.asarray(model.spring_kind)
    damping = model.spring_damping.numpy()
    stiffness = model.spring_stiffness.numpy()
    w0 = np.asarray(model.spring_world.numpy()) == 0  # world 0's springs (the model may hold copies)
    k_surface = float(stiffness[w0 & (kind == 0)][0])  # uniform within a world (mass-normalised)
    k_bending = float(stiffness[w0 & (kind == 1)][0]) if (w0 & (kind == 1)).any() else 0.0
    with tempfile.TemporaryDirectory() as tmp:
        path = os.path.join(tmp, "muscle.obj")
        with open(path, "w") as fh:
            fh.write("".join(f"v {x:.9g} {y:.9g} {z:.9g}\n" for x, y, z in V))
            fh.write("".join(f"f {a + 1} {b + 1} {c + 1}\n" for a, b, c in F))
        cid = p.connect(p.DIRECT)
        try:
            p.resetSimulation(p.RESET_USE_DEFORMABLE_WORLD, physicsClientId=cid)
            p.setGravity(*prm.gravity, physicsClientId=cid)
            p.setPhysicsEngineParameter(fixedTimeStep=dt, physicsClientId=cid)
            t = time.perf_counter()
            sb = p.loadSoftBody(path, basePosition=[0, 0, 0], scale=1.0,
                                mass=float(model.particle_mass.numpy()[:model.surface_count[0]].sum()),
                                useNeoHookean=0, useMassSpring=1, useBendingSprings=1,
                                springElasticStiffness=k_surface,
                                springDampingStiffness=float(damping[w0 & (kind == 0)][0]),
                                springBendingStiffness=k_bending,
                                useSelfCollision=0, useFaceContact=0, frictionCoeff=0.5,
                                collisionMargin=prm.contact_margin, physicsClientId=cid)
            load = time.perf_counter() - t
            eng = p.getPhysicsEngineParameters(physicsClientId=cid)
            nodes = np.asarray(p.getMeshData(sb, -1, flags=p.MESH_DATA_SIMULATION_MESH, physicsClientId=cid)[1])
            _, near = cKDTree(nodes).query(V[muscle.ends])
            for k in np.unique(near):
                p.createSoftBodyAnchor(sb, int(k), -1, -1, physicsClientId=cid)
            for _ in range(3):
                p.stepSimulation(physicsClientId=cid)
            t = time.perf_counter()
            for _ in range(steps):
                p.stepSimulation(physicsClientId=cid)
            per = (time.perf_counter() - t) / steps
            after = np.asarray(p.getMeshData(sb, -1, flags=p.MESH_DATA_SIMULATION_MESH, physicsClientId=cid)[1])
            # for reference: the same body at PyBullet's default step 1/240 s (more CG work per step)
            p.setPhysicsEngineParameter(fixedTimeStep=1.0 / 240.0, physicsClientId=cid)
            p.stepSimulation(physicsClientId=cid)
            t = time.perf_counter()
            for _ in range(ref_steps):
                p.stepSimulation(physicsClientId=cid)
            per_ref = (time.perf_counter() - t) / ref_steps
            after_ref = np.asarray(p.getMeshData(sb, -1, flags=p.MESH_DATA_SIMULATION_MESH, physicsClientId=cid)[1])
        finally:
            p.disconnect(physicsClientId=cid)
    return {"load_s": load, "step_s": per, "at_rest": True, "surface_stiffness_N_per_m": k_surface,
            "bending_stiffness_N_per_m": k_bending, "steps": steps, "nodes": len(nodes), "anchors": int(len(np.unique(near))),
            "finite": bool(np.isfinite(after).all()), "max_move_m": float(np.abs(after - nodes).max()),
            "step_s_dt_1_240": per_ref, "max_move_m_dt_1_240": float(np.abs(after_ref - nodes).max()),
            "engine": {k: eng.get(k) for k in ("fixedTimeStep", "numSubSteps", "numSolverIterations",
                                               "numNonContactInnerIterations")}}
