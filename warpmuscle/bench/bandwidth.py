"""Memory bandwidth of this machine (a STREAM-like triad in numpy and as a Warp kernel) and the
share of it the Warp spring-force pass reaches under an explicit byte model; the time of each stage
of one semi-implicit step (``bench throughput`` section 4)."""

from __future__ import annotations

import math
import time

import numpy as np
import warp as wp

from ..kernels import bench as KB
from ..kernels import softbody as K
from ..sim import SolverSemiImplicit
from .timing import best_per_call, sync

__all__ = ["SPRING_BYTES", "spring_bytes", "numpy_bandwidth", "warp_bandwidth", "spring_pass_time",
           "kernel_breakdown"]

#: byte model of one spring in the force pass (float32 / int32; see spring_bytes())
SPRING_BYTES = {
    "indices i, j (2 x int32)": 8, "rest length": 4, "stiffness": 4, "damping": 4, "world id": 4,
    "q[i], q[j] read (2 x vec3)": 24, "qd[i], qd[j] read (2 x vec3)": 24,
    "f[i], f[j] atomic add, read + write (2 x 2 x vec3)": 48,
}


def spring_bytes() -> int:
    """Logical bytes one spring moves in ``eval_spring_forces`` (120 B): every operand counted
    once per spring, the per-world rows (status, stiffness scale) not (they stay in L1)."""
    return int(sum(SPRING_BYTES.values()))


def numpy_bandwidth(mbytes: float = 200.0, repeats: int = 5) -> dict:
    """STREAM-like triad ``a = b + s c`` on float64 arrays of ``mbytes`` each, single-threaded numpy.
    Done in 64k-element blocks through a cached temporary so each array is touched once per pass;
    counted as STREAM does: 3 x 8 B per element (read b, c; write a; write-allocate not counted)."""
    n = int(mbytes * 1e6 / 8)
    b = np.full(n, 1.0)
    c = np.full(n, 2.0)
    a = np.zeros(n)
    blk = 1 << 16
    tmp = np.empty(blk)
    s = 3.0
    best = math.inf
    for _ in range(repeats):
        t = time.perf_counter()
        for k in range(0, n, blk):
            e = min(k + blk, n)
            np.multiply(c[k:e], s, out=tmp[:e - k])
            np.add(tmp[:e - k], b[k:e], out=a[k:e])
        best = min(best, time.perf_counter() - t)
    assert a[0] == 7.0 and a[-1] == 7.0
    copy_best = math.inf
    for _ in range(repeats):
        t = time.perf_counter()
        np.copyto(a, b)
        copy_best = min(copy_best, time.perf_counter() - t)
    return {"array_mb": mbytes, "triad_gb_s": 3 * 8 * n / best / 1e9, "copy_gb_s": 2 * 8 * n / copy_best / 1e9}


def warp_bandwidth(device, mbytes: float = 200.0, repeats: int = 5) -> dict:
    """The same triad as a Warp kernel on ``device`` (float32 arrays of ``mbytes`` each, 3 x 4 B
    per element)."""
    n = int(mbytes * 1e6 / 4)
    a = wp.zeros(n, dtype=float, device=device)
    b = wp.full(n, 1.0, dtype=float, device=device)
    c = wp.full(n, 2.0, dtype=float, device=device)
    KB.launch_eval_triad(a, b, c, 3.0, device)
    sync(device)
    best = math.inf
    for _ in range(repeats):
        t = time.perf_counter()
        KB.launch_eval_triad(a, b, c, 3.0, device)
        sync(device)
        best = min(best, time.perf_counter() - t)
    del a, b, c
    return {"array_mb": mbytes, "triad_gb_s": 3 * 4 * n / best / 1e9}


def spring_pass_time(model, target_s: float) -> float:
    """Seconds per launch of ``eval_spring_forces`` alone, on the rest state."""
    s = model.state()
    ws = wp.zeros(model.world_count, dtype=wp.int32, device=model.device)  # every world stepping
    return best_per_call(lambda: K.launch_eval_spring_forces(model, s, s.particle_f, ws), model.device, target_s)[0]


def kernel_breakdown(model, dt: float, target_s: float) -> dict:
    """Seconds per launch of each stage of ``SolverSemiImplicit.step`` (the launchers that
    ``_Solver._forces`` and ``step`` call, one by one), of the sweep's one-pass particle update
    (``advance_semi_implicit``: integration, carry and damping, what ``warpmuscle run`` launches in
    place of ``integrate_semi_implicit``) and of the whole step."""
    m = model
    solver = SolverSemiImplicit(m)
    s, s1 = m.state(), m.state()
    c = m.control()
    ws, vol = solver.world_status, solver.world_volume
    solver.bones(c)
    bx = solver.bone_X
    stages = {
        "f.zero_()": lambda: s.particle_f.zero_(),
        "eval_bone_transforms": lambda: solver.bones(c),
        "eval_spring_forces": lambda: K.launch_eval_spring_forces(m, s, s.particle_f, ws),
        "eval_anchor_forces": lambda: K.launch_eval_anchor_forces(m, s, ws, bx, s.particle_f),
        "eval_world_volume": lambda: K.launch_eval_world_volume(m, s.particle_q, vol),
        "eval_pressure_forces": lambda: K.launch_eval_pressure_forces(m, s, vol, ws, s.particle_f),
        "integrate_semi_implicit": lambda: K.launch_integrate_semi_implicit(m, s, s1, ws, bx, dt),
        "advance_semi_implicit": lambda: K.launch_advance_semi_implicit(m, s, s1, ws, solver.substep, bx, dt, 100,
                                                                        None, solver.damping_factor(dt)),
        "whole step": lambda: solver.step(s, s1, c, dt),
    }
    solver.step(s, s1, c, dt)
    return {k: best_per_call(fn, m.device, target_s / (1 if k == "whole step" else 4))[0] for k, fn in stages.items()}
