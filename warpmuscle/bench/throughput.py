"""Simulator speed: the batched semi-implicit Warp step against world count, mesh size, numpy and PyBullet.

Run:  python benchmarks/benchmark_simulator.py [--quick] [--device cpu|cuda] [--worlds 1,64] [--json out.json]

About 2.5 min by default and 25 s with ``--quick`` on a 2-core machine (PyBullet's loadSoftBody alone
takes ~9 s on the 5k mesh); progress goes to stderr, the table to stdout.

Measured side by side in one run, all on this machine:

1. ``SolverSemiImplicit.step`` throughput (spring-steps/s = springs x steps / s, particle-steps/s)
   against world count (1 ... 1024 copies of the generated ~1.2k-vertex example muscle, made with
   ``ModelBuilder.replicate``; ``--quick`` stops at 64) and against mesh size (the example muscle at
   ~1k / 5k / 20k vertices, and the LHDL psoas when ../shared/data is present), each surface-only
   and with the fibre network of :func:`warpmuscle.preprocess` (100 fibres x 20 slices). Every step
   is timed uncaptured (a Python ``wp.launch`` per kernel) and, where this Warp supports it on the
   device, replayed from a graph (``wp.ScopedCapture`` + ``wp.capture_launch``).
2. A plain numpy step (the same spring, anchor and pressure forces, ``np.bincount`` accumulation,
   the same symplectic Euler) on the Model's own arrays, checked against the Warp step, and timed.
3. PyBullet's mass-spring soft body (``loadSoftBody(useMassSpring=1, useBendingSprings=1)`` in a
   ``RESET_USE_DEFORMABLE_WORLD``, DIRECT mode, the same dt and step count, the attached vertices
   anchored), the thesis's engine, timed per step on the same meshes (and, for reference, at its
   default step of 1/240 s, where its CG solve costs more per step and the anchored body explodes).
4. The memory bandwidth of this machine (a STREAM-like triad, single-threaded numpy, and the same
   triad as a Warp kernel on the device) and the share of it the Warp spring-force pass reaches
   under an explicit byte model (:data:`SPRING_BYTES`), with the time of each stage of the step.

On ``--device cuda`` the models live on the GPU; numpy and PyBullet still run on the CPU (for the
ratios) and the bandwidth reference is the Warp triad on the GPU.

The targets: Warp at least 10x numpy and at least 100x PyBullet per muscle-step. Warp CPU kernels
run on one thread (NVIDIA/warp #1309), so every CPU figure here is single-core.
Also importable: :func:`run` returns everything as a dict, and :class:`SimulatorSuite` is an
asv-style suite (params, setup, time_*).

This module times the Warp step and runs the whole benchmark; the contenders live beside it:
:mod:`.numpy_ref` (the numpy step), :mod:`.pybullet_ref` (PyBullet), :mod:`.bandwidth` (triad and
spring-pass byte model; the triad kernel is ``warpmuscle.kernels.bench``), :mod:`.timing`.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np
import warp as wp

import warpmuscle as wm
from warpmuscle.examples import EXAMPLE_ATTACHMENTS
from warpmuscle.geometry import capsule
from warpmuscle.preprocess import PreprocessParams, attachment_areas, load_mesh, preprocess
from warpmuscle.sim import ModelBuilder, SimParams, SolverSemiImplicit, WorldSpec, stability_bound

from .bandwidth import SPRING_BYTES, kernel_breakdown, numpy_bandwidth, spring_bytes, spring_pass_time, warp_bandwidth
from .numpy_ref import NumpySemiImplicit, numpy_check, numpy_step_time  # noqa: F401  (re-exported)
from .pybullet_ref import pybullet_available, pybullet_time
from .timing import best_interleaved, sync


def _shared():
    from ..scene import shared_data_dir

    return shared_data_dir() or Path("/nonexistent")


SHARED = _shared()
PSOAS = SHARED / "lhdl" / "LHDL_R_psoas.stl"

WORLDS = [1, 4, 16, 64, 256, 1024]
WORLDS_QUICK = [1, 4, 16, 64]
WORLDS_QUICK_CUDA = [1, 16, 256, 1024]  #: a GPU only fills up with many worlds
BATCH = 64  #: world count of the "batched" per-muscle figures
DT_MAX = 1.0e-4  #: [s] the sweeps' default step; lowered to half the stability bound where needed

# ----------------------------------------------------------------------------- cases


def mesh_cases(quick: bool = False):
    """(name, mesh thunk, origin selection, insertion selection) for the mesh-size sweep."""
    o, i = EXAMPLE_ATTACHMENTS["origin"], EXAMPLE_ATTACHMENTS["insertion"]
    out = [("example 1k", lambda: wm.example_muscle(24, 40), o, i),
           ("example 5k", lambda: wm.example_muscle(48, 96), o, i),
           ("example 20k", lambda: wm.example_muscle(96, 200), o, i)]
    if PSOAS.exists():
        out.append(("LHDL psoas", lambda: load_mesh(PSOAS, units="mm", keep_largest=True),
                    {"end": "max", "distance": 15, "units": "mm", "axis": [0, 0, 1]},
                    {"end": "min", "distance": 10, "units": "mm", "axis": [0, 0, 1]}))
    return out


class Muscle:
    """A benchmarked muscle: mesh, attached end vertices, fibre network (lazy)."""

    def __init__(self, name, make, origin, insertion):
        self.name = name
        self.mesh = make()
        self.origin_sel, self.insertion_sel = origin, insertion
        o, i = attachment_areas(self.mesh, origin, insertion)
        self.ends = np.unique(np.concatenate([o, i]))
        self._fibres = None
        self.preprocess_s = None

    def fibres(self):
        if self._fibres is None:
            t = time.perf_counter()
            self._fibres = preprocess(self.mesh, self.origin_sel, self.insertion_sel,
                                      PreprocessParams(n_fibres=100, n_slices=20))
            self.preprocess_s = time.perf_counter() - t
        return self._fibres


def build_model(muscle: Muscle, worlds: int, fibres: bool, device):
    """``worlds`` copies of the muscle (surface-only or with its fibre network), its end vertices
    fixed to a tiny dummy capsule bone at rest; returns (model, build seconds)."""
    t = time.perf_counter()
    b = ModelBuilder()
    cv, cf = capsule(length=0.01, radius=0.002, n_around=8, n_along=2, n_cap=2)
    b.add_bone("dummy", cv, cf)
    spec = WorldSpec(muscle.name, muscle.mesh.vertices, muscle.mesh.faces,
                     attachments=[(muscle.ends, 0, (np.eye(3), np.zeros(3)))],
                     params=SimParams(gravity=(0.0, 0.0, -9.81)), fibres=muscle.fibres() if fibres else None)
    b.replicate(spec, [spec.params] * worlds)
    model = b.finalize(device)
    return model, time.perf_counter() - t


def choose_dt(model) -> float:
    """DT_MAX, or half the explicit stability bound where that is smaller (per mesh, not per copy)."""
    rep = stability_bound(model, DT_MAX)
    bound = min(rep.dt_max, rep.dt_damping)
    return float(min(DT_MAX, 0.5 * bound))


# ----------------------------------------------------------------------------- Warp step


def capture_support(device) -> tuple[bool, str]:
    """Whether this Warp can capture graphs on ``device`` (tried for real by :func:`warp_step_times`)."""
    if not (hasattr(wp, "ScopedCapture") and hasattr(wp, "capture_launch")):
        return False, f"Warp {wp.__version__} has no wp.ScopedCapture / wp.capture_launch"
    dev = wp.get_device(device)
    if not hasattr(dev, "is_capturing"):
        return False, f"Warp {wp.__version__}: device has no is_capturing (no graph capture)"
    return True, ""


def warp_step_times(model, dt: float, target_s: float, capture: bool = True) -> dict:
    """Per-step seconds of ``SolverSemiImplicit.step``, uncaptured and graph-captured.

    Steps go in pairs s0 -> s1 -> s0, so the captured graph (two steps) replays on the same
    buffers; the captured result is checked bit for bit against the uncaptured one first."""
    dev = model.device
    solver = SolverSemiImplicit(model)
    s0, s1 = model.state(), model.state()
    control = model.control()

    def pair():
        solver.step(s0, s1, control, dt)
        solver.step(s1, s0, control, dt)

    t = time.perf_counter()
    solver.step(s0, s1, control, dt)  # first launch: module load (compiles if not cached)
    sync(dev)
    first = time.perf_counter() - t
    out = {"first_step_s": first}
    fns = {"uncaptured_s": pair}
    out["captured_s"], out["capture_note"], out["capture_exact"] = None, "", None
    ok, why = capture_support(dev) if capture else (False, "not requested")
    if ok:
        try:
            # reference: two uncaptured steps from a copy of the current state
            q_ref, qd_ref = wp.clone(s0.particle_q), wp.clone(s0.particle_qd)
            pair()
            want = s0.particle_q.numpy().copy(), s0.particle_qd.numpy().copy()
            wp.copy(s0.particle_q, q_ref)
            wp.copy(s0.particle_qd, qd_ref)
            with wp.ScopedCapture(device=dev) as cap:
                pair()
            graph = cap.graph
            wp.capture_launch(graph)
            sync(dev)
            got = s0.particle_q.numpy(), s0.particle_qd.numpy()
            out["capture_exact"] = bool(np.array_equal(got[0], want[0]) and np.array_equal(got[1], want[1]))
            if not out["capture_exact"]:
                err = float(np.abs(got[0] - want[0]).max())
                out["capture_note"] = f"captured graph differs from uncaptured steps (max |dq| {err:.3g} m)"
            fns["captured_s"] = lambda: wp.capture_launch(graph)
        except Exception as e:  # noqa: BLE001 - fall back to uncaptured
            out["capture_note"] = f"capture failed: {type(e).__name__}: {e}"
    else:
        out["capture_note"] = why
    for k, v in best_interleaved(fns, dev, target_s).items():
        out[k] = v / 2  # a call is two steps
    out["final_finite"] = bool(np.isfinite(s0.particle_q.numpy()).all())
    return out


def sweep_loop_times(model, dt: float, target_s: float) -> dict:
    """Seconds per substep of the loop ``warpmuscle run`` uses (:class:`warpmuscle.sim.sweep.SweepLoop`:
    one settle window of substeps, damping, contacts, the device-side settle test), replayed from
    its captured graph and launched kernel by kernel, interleaved."""
    from ..sim.sweep import SweepLoop, SweepSettings

    out = {}
    loops = {}
    for captured in (True, False):
        st = SweepSettings(dt=dt, dt_bound_fraction=0.0, capture=captured)  # timed at this dt
        loop = SweepLoop(model, st)
        pose = np.tile([0, 0, 0, 0, 0, 0, 1.0], (max(model.bone_count, 1), 1))
        loop.control.set_poses(pose, pose)
        loop.solver.begin_window(loop.s0)
        loop.block()
        loop.block()  # the first captured block records the graph
        loops["captured_s" if captured else "uncaptured_s"] = loop
    best = best_interleaved({k: v.block for k, v in loops.items()}, model.device, target_s)
    window = SweepSettings().check_interval
    for k, v in best.items():
        out[k] = v / window
    out["window_substeps"] = window
    return out


def warp_fixed_steps(model, dt: float, steps: int) -> float:
    """Seconds per step of exactly ``steps`` uncaptured Warp steps (after a warm-up step)."""
    solver = SolverSemiImplicit(model)
    s0, s1 = model.state(), model.state()
    control = model.control()
    solver.step(s0, s1, control, dt)
    sync(model.device)
    t = time.perf_counter()
    for _ in range(steps):
        solver.step(s0, s1, control, dt)
        s0, s1 = s1, s0
    sync(model.device)
    return (time.perf_counter() - t) / steps


# ----------------------------------------------------------------------------- the run


def machine() -> dict:
    import importlib.metadata as md

    info = {"platform": platform.platform(), "processor": platform.processor() or platform.machine(),
            "cpu_count": os.cpu_count(), "python": platform.python_version(), "numpy": np.__version__,
            "warp": wp.__version__}
    try:
        info["pybullet"] = md.version("pybullet")
    except md.PackageNotFoundError:
        info["pybullet"] = None
    try:
        with open("/proc/cpuinfo") as fh:
            for line in fh:
                if line.startswith("model name"):
                    info["cpu_model"] = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    return info


def _row(label, variant, model, dt, build_s, times, spring_s=None):
    t_best = min(x for x in (times["uncaptured_s"], times["captured_s"]) if x is not None)
    return {"case": label, "variant": variant, "worlds": model.world_count, "particles": model.particle_count,
            "springs": model.spring_count, "triangles": int(model.tri_indices.shape[0]), "dt_s": dt,
            "build_s": build_s, **times, "best_s": t_best,
            "spring_steps_per_s": model.spring_count / t_best, "particle_steps_per_s": model.particle_count / t_best,
            "per_muscle_step_s": t_best / model.world_count}


def run(quick: bool = False, device: str = "cpu", log=print, worlds: list | None = None) -> dict:
    """Everything; ``log`` gets a progress line per measurement (None: silent); ``worlds``
    overrides the world counts of the sweep."""
    log = log or (lambda *a, **k: None)
    wp.init()
    dev = wp.get_device(device)
    device = str(dev)
    t_run = time.perf_counter()
    target = 0.3 if quick else 1.0  # seconds of timed stepping per measurement and mode
    np_target = 0.2 if quick else 0.5
    out = {"quick": quick, "device": device, "machine": machine(), "byte_model": SPRING_BYTES,
           "capture": dict(zip(("supported", "note"), capture_support(device)))}
    cases = mesh_cases(quick)
    muscles = {}

    def muscle(name):
        if name not in muscles:
            c = next(c for c in cases if c[0] == name)
            muscles[name] = Muscle(*c)
        return muscles[name]

    dts = {}

    def dt_of(name, fibres):
        key = (name, fibres)
        if key not in dts:
            m1, _ = build_model(muscle(name), 1, fibres, device)
            dts[key] = choose_dt(m1)
        return dts[key]

    # 1. world count
    if worlds is None:
        worlds = (WORLDS_QUICK_CUDA if dev.is_cuda else WORLDS_QUICK) if quick else WORLDS
    worlds = sorted(set(int(w) for w in worlds))
    base = "example 1k"
    rows_w = []
    keep = {}
    np_limit = 2_000_000 if quick else 8_000_000  # springs: numpy is timed up to this model size
    for fibres in (False, True):
        variant = "fibres" if fibres else "surface"
        dt = dt_of(base, fibres)
        for W in worlds:
            model, build_s = build_model(muscle(base), W, fibres, device)
            times = warp_step_times(model, dt, target)
            r = _row(base, variant, model, dt, build_s, times)
            if model.spring_count <= np_limit and not (fibres and W > 256):
                r["numpy_s"] = numpy_step_time(model, dt, np_target)
            rows_w.append(r)
            log(f"  worlds {W:5d} {variant:8s}: {r['best_s'] * 1e3:9.3f} ms/step "
                f"({time.perf_counter() - t_run:.0f} s)")
            if W == worlds[-1] and not fibres:
                keep["spring_pass_model"] = model
            if W == BATCH and not fibres:
                keep["batch_1k"] = r
            del model
    out["worlds"] = rows_w

    # 2. mesh size (one world each) + numpy check
    rows_m = []
    for name, *_ in cases:
        for fibres in (False, True):
            variant = "fibres" if fibres else "surface"
            dt = dt_of(name, fibres)
            model, build_s = build_model(muscle(name), 1, fibres, device)
            times = warp_step_times(model, dt, target)
            r = _row(name, variant, model, dt, build_s, times)
            r["vertices"] = int(muscle(name).mesh.vertex_count)
            r["numpy_s"] = numpy_step_time(model, dt, np_target)
            r["numpy_addat_s"] = numpy_step_time(model, dt, np_target / 2, accumulate="add.at")
            r["numpy_check"] = numpy_check(model, dt)
            r["sweep_loop"] = sweep_loop_times(model, dt, target)
            rows_m.append(r)
            log(f"  mesh {name:12s} {variant:8s}: {r['best_s'] * 1e3:9.3f} ms/step, numpy {r['numpy_s'] * 1e3:8.2f} ms "
                f"({time.perf_counter() - t_run:.0f} s)")
    # a multi-world check too (per-world offsets, shared parameter rows)
    model, _ = build_model(muscle(base), 4, True, device)
    out["numpy_check_4_worlds"] = numpy_check(model, dt_of(base, True))
    del model
    out["mesh"] = rows_m
    out["preprocess_s"] = {n: m.preprocess_s for n, m in muscles.items() if m.preprocess_s is not None}

    # 3. PyBullet
    ok, why = pybullet_available()
    pb_rows = []
    pb_names = ["example 1k"] + ([] if quick else ["example 5k"]) + (["LHDL psoas"] if PSOAS.exists() and not quick else [])
    pb_steps = 20 if quick else 40
    out["pybullet_note"] = why if not ok else (
        "example 20k skipped: PyBullet's loadSoftBody takes ~7 s for 5k vertices and grows ~quadratically "
        "(minutes at 20k)" + ("; --quick: example 1k only" if quick else ""))
    if ok:
        for name in pb_names:
            dt = dt_of(name, False)
            model, _ = build_model(muscle(name), 1, False, device)
            pb = pybullet_time(muscle(name), model, dt, pb_steps)
            w1 = warp_fixed_steps(model, dt, pb_steps)
            row1 = next(r for r in rows_m if r["case"] == name and r["variant"] == "surface")
            del model
            if name == base and "batch_1k" in keep:
                batch = keep["batch_1k"]
            else:
                model, build_s = build_model(muscle(name), BATCH, False, device)
                batch = _row(name, "surface", model, dt, build_s, warp_step_times(model, dt, target))
                del model
            pb_rows.append({"case": name, "vertices": int(muscle(name).mesh.vertex_count), "dt_s": dt,
                            "pybullet": pb, "warp_same_steps_s": w1, "warp_1_world_best_s": row1["best_s"],
                            "warp_batched_worlds": batch["worlds"], "warp_batched_per_muscle_s": batch["per_muscle_step_s"]})
            log(f"  pybullet {name:12s}: {pb['step_s'] * 1e3:8.2f} ms/step (load {pb['load_s']:.1f} s) "
                f"({time.perf_counter() - t_run:.0f} s)")
    out["pybullet"] = pb_rows

    # 4. bandwidth and the spring pass
    out["bandwidth_numpy"] = numpy_bandwidth(200.0, repeats=3 if quick else 5)
    out["bandwidth_warp"] = warp_bandwidth(device, 200.0, repeats=3 if quick else 5)
    sm = keep.pop("spring_pass_model")
    t_sp = spring_pass_time(sm, target)
    out["kernels"] = {"worlds": sm.world_count, **kernel_breakdown(sm, dts[(base, False)], target)}
    step_row = next(r for r in rows_w if r["worlds"] == sm.world_count and r["variant"] == "surface")
    logical = sm.spring_count * spring_bytes()
    compulsory = sm.spring_count * 24 + sm.particle_count * 48
    out["spring_pass"] = {"worlds": sm.world_count, "springs": sm.spring_count, "particles": sm.particle_count,
                          "time_s": t_sp, "springs_per_s": sm.spring_count / t_sp,
                          "share_of_step": t_sp / step_row["uncaptured_s"],
                          "logical_bytes": logical, "logical_gb_s": logical / t_sp / 1e9,
                          "compulsory_bytes": compulsory, "compulsory_gb_s": compulsory / t_sp / 1e9,
                          "working_set_mb": (sm.spring_count * 24 + sm.particle_count * 36) / 1e6}
    del sm
    out["wall_s"] = time.perf_counter() - t_run
    return out


# ----------------------------------------------------------------------------- report


def _ms(x):
    return "      -" if x is None else f"{x * 1e3:7.3f}"


def _ratio(a, b):
    return "     -" if a is None or b is None else f"{a / b:6.1f}"


def report(res: dict) -> str:
    L = []
    mc = res["machine"]
    L.append(f"warpmuscle simulator benchmark ({'--quick' if res['quick'] else 'default'}, device {res['device']})")
    L.append(f"machine: {mc['platform']}, {mc.get('cpu_model', mc['processor'])}, {mc['cpu_count']} CPUs, "
             f"Python {mc['python']}, numpy {mc['numpy']}, warp {mc['warp']}, pybullet {mc['pybullet']}")
    L.append("note: Warp CPU kernels run on ONE thread (NVIDIA/warp #1309); numpy and PyBullet here are single-threaded "
             "too, so every CPU figure is single-core")
    cap = res["capture"]
    L.append(f"graph capture on {res['device']}: {'supported' if cap['supported'] else 'NOT supported: ' + cap['note']}")
    head = (f"{'case':12s} {'variant':8s} {'worlds':>6s} {'particles':>9s} {'springs':>9s} {'dt[s]':>7s} {'build[s]':>8s} "
            f"{'step[ms]':>8s} {'capt[ms]':>8s} {'unc/cap':>7s} {'Mspr-st/s':>9s} {'Mpart-st/s':>10s} "
            f"{'us/muscle':>9s} {'numpy[ms]':>9s} {'warp/np':>7s}")

    def line(r):
        return (f"{r['case']:12s} {r['variant']:8s} {r['worlds']:6d} {r['particles']:9d} {r['springs']:9d} "
                f"{r['dt_s']:7.1e} {r['build_s']:8.2f} {_ms(r['uncaptured_s']):>8s} {_ms(r['captured_s']):>8s} "
                f"{_ratio(r['uncaptured_s'], r['captured_s']):>7s} {r['spring_steps_per_s'] / 1e6:9.1f} "
                f"{r['particle_steps_per_s'] / 1e6:10.2f} {r['per_muscle_step_s'] * 1e6:9.1f} "
                f"{_ms(r.get('numpy_s')):>9s} {_ratio(r.get('numpy_s'), r['best_s']):>7s}")

    L.append("")
    L.append("1. SolverSemiImplicit.step against world count (replicated example 1k muscle); "
             "throughput and warp/np from the faster of uncaptured/captured")
    L.append(head)
    L += [line(r) for r in res["worlds"]]
    L.append("")
    L.append("   ... against mesh size (one world each)")
    L.append(head)
    L += [line(r) for r in res["mesh"]]
    notes = {r["capture_note"] for r in res["worlds"] + res["mesh"] if r["capture_note"]}
    exact = all(r["capture_exact"] in (True, None) for r in res["worlds"] + res["mesh"])
    L.append(f"   captured graph == uncaptured steps bit for bit: {exact}" + (f"; notes: {'; '.join(notes)}" if notes else ""))
    L.append("   the loop `warpmuscle run` uses (SweepLoop: a 100-substep settle window with damping, contacts and the "
             "device-side settle test), per substep [ms]: " + ", ".join(
                 f"{r['case']} {r['variant']} captured {_ms(r['sweep_loop']['captured_s']).strip()} / "
                 f"uncaptured {_ms(r['sweep_loop']['uncaptured_s']).strip()}" for r in res["mesh"] if "sweep_loop" in r))
    L.append(f"   first step (module load / compile) {max(r['first_step_s'] for r in res['worlds']):.2f} s at most; "
             f"preprocessing (fibres) {', '.join(f'{k} {v:.2f} s' for k, v in res['preprocess_s'].items())}")
    L.append("")
    L.append("2. numpy step (np.bincount accumulation, float32) vs Warp on the same Model arrays, 10 steps from rest:")
    L.append(f"   {'case':12s} {'variant':8s} {'max|dq|[m]':>10s} {'tol[m]':>9s} {'moved[m]':>9s} {'max|dv|':>9s} "
             f"{'max|v|':>9s} {'same':>5s} {'numpy[ms]':>9s} {'add.at[ms]':>10s} {'warp[ms]':>9s} {'warp/np':>7s} "
             f"{'w/add.at':>8s}")
    checks = [(r["case"], r["variant"], r["numpy_check"], r) for r in res["mesh"]]
    checks.append(("example 1k", "fib x4w", res["numpy_check_4_worlds"], None))
    for case, var, c, r in checks:
        tail = (f"{_ms(r['numpy_s']):>9s} {_ms(r['numpy_addat_s']):>10s} {_ms(r['best_s']):>9s} "
                f"{_ratio(r['numpy_s'], r['best_s']):>7s} {_ratio(r['numpy_addat_s'], r['best_s']):>8s}" if r else "")
        L.append(f"   {case:12s} {var:8s} {c['max_dq_m']:10.2e} {c['tol_m']:9.1e} {c['moved_m']:9.2e} "
                 f"{c['max_dv_m_s']:9.2e} {c['max_v_m_s']:9.2e} {str(c['ok']):>5s} {tail}")
    rat = [r["numpy_s"] / r["best_s"] for r in res["worlds"] + res["mesh"] if r.get("numpy_s")]
    one = [r["numpy_s"] / r["best_s"] for r in res["mesh"] if r.get("numpy_s")]
    L.append("   numpy = one np.bincount per component over all spring/anchor/triangle contributions (the fast way); "
             "add.at = the same with np.add.at")
    if rat:
        L.append(f"   warp/numpy per muscle-step: one world {min(one):.1f}x .. {max(one):.1f}x, all rows {min(rat):.1f}x .. "
                 f"{max(rat):.1f}x; target >= 10x: {'met' if min(rat) >= 10 else 'NOT met'} "
                 f"({sum(x >= 10 for x in rat)}/{len(rat)} rows reach it)")
    L.append("")
    L.append("3. PyBullet 3.2.7 mass-spring soft body AT REST (useMassSpring=1, useBendingSprings=1, deformable world, "
             "DIRECT, ends anchored to the world, spring stiffness and damping from the Warp model, same dt and step "
             "count): a per-step cost of a body that does not move, NOT the real job; the per-sweep comparison on the "
             "moving psoas with settled frames is `warpmuscle bench peers`")
    if not res["pybullet"]:
        L.append(f"   skipped: {res['pybullet_note']}")
    else:
        L.append(f"   {'case':12s} {'verts':>6s} {'steps':>5s} {'load[s]':>7s} {'pb[ms]':>8s} {'warp1[ms]':>9s} "
                 f"{'pb/warp1':>8s} {'warpB[us/mus]':>13s} {'pb/warpB':>8s} {'moved[m]':>9s} {'pb@1/240s[ms]':>13s} "
                 f"{'moved[m]':>9s}")
        for r in res["pybullet"]:
            pb = r["pybullet"]
            w1 = min(r["warp_same_steps_s"], r["warp_1_world_best_s"])
            L.append(f"   {r['case']:12s} {r['vertices']:6d} {pb['steps']:5d} {pb['load_s']:7.2f} {pb['step_s'] * 1e3:8.2f} "
                     f"{w1 * 1e3:9.3f} {pb['step_s'] / w1:8.1f} {r['warp_batched_per_muscle_s'] * 1e6:13.1f} "
                     f"{pb['step_s'] / r['warp_batched_per_muscle_s']:8.1f} {pb['max_move_m']:9.2e} "
                     f"{pb['step_s_dt_1_240'] * 1e3:13.2f} {pb['max_move_m_dt_1_240']:9.2e}")
        best1 = min(r["pybullet"]["step_s"] / min(r["warp_same_steps_s"], r["warp_1_world_best_s"]) for r in res["pybullet"])
        bestB = min(r["pybullet"]["step_s"] / r["warp_batched_per_muscle_s"] for r in res["pybullet"])
        L.append("   pb@1/240s: the same body stepped on at PyBullet's default dt (its CG does more work per step; "
                 "moved >> 1 m means it exploded, bullet3 #4070)")
        L.append(f"   warp1 = one world (best of uncaptured/captured/{res['pybullet'][0]['pybullet']['steps']}-step run); "
                 f"warpB = per muscle-step at {res['pybullet'][0]['warp_batched_worlds']} worlds")
        L.append(f"   target >= 100x per muscle-step: one world {'met' if best1 >= 100 else 'NOT met'} (min {best1:.0f}x), "
                 f"batched {'met' if bestB >= 100 else 'NOT met'} (min {bestB:.0f}x)")
        eng = res["pybullet"][0]["pybullet"]["engine"]
        L.append(f"   PyBullet engine: {', '.join(f'{k}={v}' for k, v in eng.items())} (its deformable world solves the "
                 f"springs implicitly with CG; Warp's step is explicit)")
        L.append(f"   note: {res['pybullet_note']}")
    L.append("")
    bn, bw, sp = res["bandwidth_numpy"], res["bandwidth_warp"], res["spring_pass"]
    L.append("4. memory bandwidth and the spring-force pass")
    L.append(f"   numpy STREAM-like triad a = b + s*c, 3 x {bn['array_mb']:.0f} MB float64, single thread: "
             f"{bn['triad_gb_s']:.2f} GB/s (copy {bn['copy_gb_s']:.2f} GB/s), counted 24 B/element")
    L.append(f"   Warp triad kernel on {res['device']}, 3 x {bw['array_mb']:.0f} MB float32: {bw['triad_gb_s']:.2f} GB/s")
    L.append(f"   spring pass (eval_spring_forces alone) at {sp['worlds']} worlds: {sp['springs']} springs in "
             f"{sp['time_s'] * 1e3:.2f} ms = {sp['springs_per_s'] / 1e6:.1f} M springs/s, "
             f"{100 * sp['share_of_step']:.0f}% of the uncaptured step; working set {sp['working_set_mb']:.0f} MB")
    L.append(f"   byte model per spring ({spring_bytes()} B): " + ", ".join(f"{k} {v}" for k, v in SPRING_BYTES.items()))
    L.append(f"   -> logical traffic {sp['logical_gb_s']:.2f} GB/s = {sp['logical_gb_s'] / bn['triad_gb_s']:.2f} of the "
             f"numpy triad, {sp['logical_gb_s'] / bw['triad_gb_s']:.2f} of the Warp triad")
    L.append(f"   compulsory traffic (spring arrays once, 24 B/spring, + q, qd read, f read+write once, 48 B/particle): "
             f"{sp['compulsory_gb_s']:.2f} GB/s = {sp['compulsory_gb_s'] / bn['triad_gb_s']:.2f} of the numpy triad, "
             f"{sp['compulsory_gb_s'] / bw['triad_gb_s']:.2f} of the Warp triad")
    kb = dict(res["kernels"])
    kw = kb.pop("worlds")
    whole = kb.pop("whole step")
    L.append(f"   stages of one step at {kw} worlds (ms, share of the whole {whole * 1e3:.2f} ms uncaptured step): "
             + ", ".join(f"{k} {v * 1e3:.2f} ({100 * v / whole:.0f}%)" for k, v in kb.items()))
    L.append(f"total benchmark time {res['wall_s']:.0f} s")
    return "\n".join(L)


# ----------------------------------------------------------------------------- asv


class SimulatorSuite:
    """asv-style suite: one Warp step of the replicated example 1k muscle, by world count."""

    params = [1, 16, 256]
    param_names = ["worlds"]

    def setup(self, worlds):
        self.model, _ = build_model(Muscle(*mesh_cases()[0]), worlds, False, "cpu")
        self.solver = SolverSemiImplicit(self.model)
        self.s0, self.s1 = self.model.state(), self.model.state()
        self.control = self.model.control()
        self.solver.step(self.s0, self.s1, self.control, DT_MAX)

        from ..sim.sweep import SweepLoop, SweepSettings

        self.loop = SweepLoop(self.model, SweepSettings(dt=DT_MAX, dt_bound_fraction=0.0))
        self.loop.solver.begin_window(self.loop.s0)
        self.loop.block()
        self.loop.block()

    def time_step(self, worlds):
        self.solver.step(self.s0, self.s1, self.control, DT_MAX)

    def time_sweep_window(self, worlds):
        """One captured settle window of the loop ``warpmuscle run`` uses (100 substeps)."""
        self.loop.block()


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="worlds up to 64, shorter timings, PyBullet on 1k only (< 1 min)")
    ap.add_argument("--device", default="cpu", help="Warp device of the models (cpu, cuda, cuda:0)")
    ap.add_argument("--worlds", help="comma-separated world counts of the sweep (default 1,4,...,1024; "
                                     "--quick: up to 64, on cuda 1,16,256,1024)")
    ap.add_argument("--json", help="write the figures here")
    args = ap.parse_args(argv)
    wp.config.quiet = True
    worlds = [int(w) for w in args.worlds.split(",")] if args.worlds else None
    res = run(args.quick, args.device, log=lambda s: print(s, file=sys.stderr, flush=True), worlds=worlds)
    print(report(res))
    if args.json:
        res["command"] = " ".join(sys.argv)
        Path(args.json).write_text(json.dumps(res, indent=2, default=float))


if __name__ == "__main__":
    main()


def figure(res: dict):
    """Spring-steps/s against world count (surface and fibres) and per-muscle-step time against mesh
    size, with numpy's on the same arrays."""
    from ..plots import _figure

    fig = _figure(figsize=(12, 4.5), layout="constrained")
    a1, a2 = fig.subplots(1, 2)
    for variant in ("surface", "fibres"):
        rows = [r for r in res["worlds"] if r["variant"] == variant]
        a1.plot([r["worlds"] for r in rows], [r["spring_steps_per_s"] / 1e6 for r in rows], "o-", label=f"Warp, {variant}")
        rn = [r for r in rows if r.get("numpy_s")]
        a1.plot([r["worlds"] for r in rn], [r["springs"] / r["numpy_s"] / 1e6 for r in rn], "x--",
                label=f"numpy, {variant}")
    a1.set_xscale("log", base=2)
    a1.set_xlabel("Worlds in one batch")
    a1.set_ylabel("M spring-steps / s (one CPU thread)")
    a1.legend(fontsize=8)
    rows = res["mesh"]
    labels = [f"{r['case']}\n{r['variant']}" for r in rows]
    x = np.arange(len(rows))
    a2.bar(x - 0.2, [r["best_s"] * 1e3 for r in rows], 0.4, label="Warp")
    a2.bar(x + 0.2, [(r.get("numpy_s") or np.nan) * 1e3 for r in rows], 0.4, label="numpy")
    a2.set_xticks(x, labels, fontsize=7)
    a2.set_ylabel("ms per step (one world)")
    a2.set_yscale("log")
    a2.legend(fontsize=8)
    return fig

