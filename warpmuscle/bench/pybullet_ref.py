"""PyBullet's mass-spring soft body on the same mesh and step: the thesis's engine, timed per step
(``bench throughput`` section 3). At rest, with PyBullet's own stiffness units: a per-step cost
figure, not the per-sweep comparison of the real job."""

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
    bending springs, the end vertices anchored to the world), ``steps`` steps of ``dt`` timed."""
    import pybullet as p
    from scipy.spatial import cKDTree

    V, F = np.asarray(muscle.mesh.vertices, float), np.asarray(muscle.mesh.faces, np.int64)
    prm = model.params[0]
    kind = model.spring_kind
    damping = model.spring_damping.numpy()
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
                                springElasticStiffness=prm.surface_stiffness * prm.stiffness_scale,
                                springDampingStiffness=float(damping[kind == 0][0]),
                                springBendingStiffness=prm.bending_stiffness * prm.stiffness_scale,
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
    return {"load_s": load, "step_s": per, "steps": steps, "nodes": len(nodes), "anchors": int(len(np.unique(near))),
            "finite": bool(np.isfinite(after).all()), "max_move_m": float(np.abs(after - nodes).max()),
            "step_s_dt_1_240": per_ref, "max_move_m_dt_1_240": float(np.abs(after_ref - nodes).max()),
            "engine": {k: eng.get(k) for k in ("fixedTimeStep", "numSubSteps", "numSolverIterations",
                                               "numNonContactInnerIterations")}}
