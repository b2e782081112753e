"""Executing a sweep's jobs: in this process, on worker processes, or on a Dask cluster; each job
is one :func:`warpmuscle.study.run_study` call (its variants as worlds of one batch), its cells
written into the sweep file as the job completes (docs/sweeps.md)."""

from __future__ import annotations

import contextlib
import dataclasses
import io
import os
import socket
import time
import traceback
import uuid
from dataclasses import dataclass

import numpy as np

from .. import progress as P
from ..config import short
from ..errors import GridError, suggest
from ..h5.common import check_output_path, code_version, text
from ..h5.grid import GridWriter, existing_cells
from ..h5.lock import OutputLock, clean_temporaries
from .spec import load_spec, plan

__all__ = ["GridResult", "DONE", "sweep", "run_job", "code_version"]

DONE = ("ok", "diverged")  #: statuses a rerun keeps


def _payload(job, ctx: dict, progress: bool) -> dict:
    label = {s: lab for lab, s in job.variants}
    return {"job": job.id, "scene": job.scene, "scene_overrides": job.scene_overrides, "config": job.config,
            "variants": job.variants,
            "cells": [{"id": c.id, "variant": label[c.config.sim], "config": c.config, "params": c.params}
                      for c in job.cells],
            "progress": progress, **ctx}


def _summary_rms(rows, line, method) -> float:
    v = [r["rms_cm"] for r in rows if r["line"] == line and r["method"] == method and np.isfinite(r["rms_cm"])]
    return float(np.sqrt(np.mean(np.square(v)))) if v else float("nan")


def _failure(cell_id, exc, wall=0.0, tb=None) -> dict:
    msg = f"{type(exc).__name__}: {exc}" if isinstance(exc, BaseException) else str(exc)
    return {"id": cell_id, "status": "failed", "error": msg, "traceback": tb or "", "wall_time_s": wall, "h5": None,
            "summary_rms_cm": float("nan"), "muscle_frames": 0, "batch_wall_time_s": wall, "pid": os.getpid(),
            "host": socket.gethostname()}


def _run_bytes(result, scene, config, command) -> bytes:
    """A run file's content in memory (copied into the cell's group by the writer)."""
    import h5py

    from ..h5.run import write_run_group

    buf = io.BytesIO()
    with h5py.File(buf, "w") as h5:
        write_run_group(h5, result, scene, config, command)
    return buf.getvalue()


def run_job(payload: dict) -> list:
    """Compute one job (a batch of cells: one :func:`~warpmuscle.study.run_study` with the batch's
    variants and the union of its cells' thresholds) and return per cell a dict with its status and,
    when it completed, its results as the bytes of a ``warpmuscle-run`` HDF5 file. Runs in a worker
    process (or the main one); never raises for a cell's error: the error is the cell's result."""
    from ..scene import load_scene
    from ..study import run_study

    t0 = time.perf_counter()
    cells = payload["cells"]
    try:
        sc = load_scene(payload["scene"], payload["scene_overrides"] or None)
        union = tuple(sorted({float(t) for c in cells for t in c["config"].thresholds_deg}))
        cfg = dataclasses.replace(payload["config"], thresholds_deg=union)
        results = run_study(sc, cfg, variants=dict(payload["variants"]), progress=payload.get("progress", False))
    except Exception as exc:  # the whole batch failed: every cell of it did
        wall = time.perf_counter() - t0
        tb = traceback.format_exc()
        return [_failure(c["id"], exc, wall, tb) for c in cells]
    shared = time.perf_counter() - t0
    out = []
    for c in cells:
        t_cell = time.perf_counter()
        try:
            res = results[c["variant"]].with_thresholds(c["config"].thresholds_deg)
            data = _run_bytes(res, sc, c["config"], payload.get("command"))
            diverged = sorted(res.diverged)
            out.append({"id": c["id"], "status": "diverged" if diverged else "ok",
                        "error": ("diverged: " + ", ".join(diverged)) if diverged else "", "traceback": "",
                        "wall_time_s": shared / len(cells) + (time.perf_counter() - t_cell), "h5": data,
                        "batch_wall_time_s": shared,
                        "summary_rms_cm": _summary_rms(res.metrics, payload["summary_line"], payload["summary_method"]),
                        "muscle_frames": int(sum(len(f.angles) for f in res.frames.values())),
                        "pid": os.getpid(), "host": socket.gethostname()})
        except Exception as exc:
            out.append(_failure(c["id"], exc, time.perf_counter() - t_cell, traceback.format_exc()))
    return out


@dataclass
class GridResult:
    """What a sweep did (the output file holds the results)."""

    output: str
    cells: list  #: rows: {"index", "id", "params", "status", "wall_time_s", "summary_rms_cm", "error", "resumed"}
    computed: int
    resumed: int
    wall_time_s: float
    muscle_frames: int = 0
    took_over_lock: int | None = None

    @property
    def failed(self) -> list:
        return [r for r in self.cells if r["status"] == "failed"]

    @property
    def diverged(self) -> list:
        return [r for r in self.cells if r["status"] == "diverged"]

    @property
    def ok(self) -> bool:
        return not self.failed and not self.diverged and all(r["status"] == "ok" for r in self.cells)

    @property
    def exit_code(self) -> int:
        """0 when every cell is ok, 1 when any failed or diverged."""
        return 0 if self.ok else 1

    def summary(self) -> str:
        """The final line (counts, wall time, throughput) and one line per failed or diverged cell."""
        counts = {s: sum(r["status"] == s for r in self.cells) for s in ("ok", "diverged", "failed", "pending")}
        parts = ", ".join(f"{v} {k}" for k, v in counts.items() if v)
        rate = self.computed / self.wall_time_s if self.wall_time_s > 0 else 0.0
        mf = (f", {self.muscle_frames / self.wall_time_s:.1f} muscle-frames/s"
              if self.muscle_frames and self.wall_time_s > 0 else "")
        lines = [f"wrote {self.output}: {len(self.cells)} cells ({parts}); computed {self.computed} in "
                 f"{self.wall_time_s:.1f} s ({rate:.2f} cells/s{mf}); {self.resumed} kept from the file"]
        for r in self.failed:
            lines.append(f"  FAILED   cell {r['index'] + 1} {r['id']} ({short(r['varied']) or 'base'}): "
                         f"{r['error'].splitlines()[0] if r['error'] else ''}")
        for r in self.diverged:
            lines.append(f"  DIVERGED cell {r['index'] + 1} {r['id']} ({short(r['varied']) or 'base'}): {r['error']}")
        return "\n".join(lines)


def _worker_init(parent_pid: int) -> None:
    """Worker processes: quiet Warp, and exit when the parent dies (a killed sweep leaves no orphans)."""
    import threading

    with contextlib.suppress(Exception):
        import warp as wp

        wp.config.quiet = True

    def watch():
        while True:
            time.sleep(0.5)
            if os.getppid() != parent_pid:
                os._exit(0)

    threading.Thread(target=watch, daemon=True, name="warpmuscle-parent-watch").start()


def _run_inprocess(jobs, payload, on_done, quiet):
    for job in jobs:
        on_done(job, run_job(payload(job, not quiet)))


def _run_pool(jobs, workers, payload, on_done, on_died):
    import collections
    import multiprocessing
    from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
    from concurrent.futures.process import BrokenProcessPool

    ctx = multiprocessing.get_context("spawn")

    def pool(n):
        return ProcessPoolExecutor(max_workers=n, mp_context=ctx, initializer=_worker_init, initargs=(os.getpid(),))

    queue = collections.deque(jobs)
    ex = pool(workers)
    inflight = {}
    try:
        while queue or inflight:
            while queue and len(inflight) < workers:
                if inflight and (queue[0].solo or any(j.solo for j in inflight.values())):
                    break
                job = queue.popleft()
                inflight[ex.submit(run_job, payload(job, False))] = job
            done, _ = wait(list(inflight), return_when=FIRST_COMPLETED)
            broken = []
            for fut in done:
                job = inflight.pop(fut)
                try:
                    res = fut.result()
                except BrokenProcessPool:
                    broken.append(job)
                    continue
                except Exception as exc:  # e.g. a result that cannot be pickled
                    res = [_failure(c.id, exc, 0.0, traceback.format_exc()) for c in job.cells]
                on_done(job, res)
            if broken:
                # the pool is dead: every job still in it died with it (or finished just before)
                wait(list(inflight))
                for fut, job in list(inflight.items()):
                    try:
                        on_done(job, fut.result())
                    except BrokenProcessPool:
                        broken.append(job)
                    except Exception as exc:
                        on_done(job, [_failure(c.id, exc, 0.0, traceback.format_exc()) for c in job.cells])
                inflight.clear()
                ex.shutdown(wait=True, cancel_futures=True)
                for job in reversed(broken):
                    job.deaths += 1
                    if job.deaths >= 2:
                        on_died(job)
                    else:  # retried once, alone, so that a second death is surely its own
                        job.solo = True
                        queue.appendleft(job)
                ex = pool(workers)
    finally:
        ex.shutdown(wait=True, cancel_futures=True)


def _run_dask(jobs, scheduler, workers, payload, on_done, on_died):
    try:
        import dask
        import distributed
    except ImportError:
        raise GridError("--scheduler needs Dask: pip install 'warpmuscle[dask]' (dask[distributed])") from None
    import logging

    owned = []
    try:
        if isinstance(scheduler, distributed.Client):
            client = scheduler
        else:
            with dask.config.set({"distributed.scheduler.allowed-failures": 1}):
                if scheduler == "local":
                    cluster = distributed.LocalCluster(n_workers=workers, threads_per_worker=1, processes=True,
                                                       dashboard_address=None, silence_logs=logging.ERROR)
                    owned.append(cluster)
                    client = distributed.Client(cluster)
                elif hasattr(scheduler, "scheduler_address"):
                    client = distributed.Client(scheduler)
                else:
                    addr = str(scheduler)
                    if "://" not in addr and ":" not in addr:
                        raise GridError(f"--scheduler {addr}: give a scheduler address (tcp://host:8786) or "
                                         f"'local'{suggest(addr, ['local'])}")
                    try:
                        client = distributed.Client(addr, timeout="15s")
                    except (OSError, TimeoutError) as exc:
                        raise GridError(f"--scheduler {scheduler}: cannot reach the Dask scheduler ({exc})") from None
            owned.insert(0, client)
        futs = {client.submit(run_job, payload(j, False), key=f"warpmuscle-job-{j.id}-{uuid.uuid4().hex[:8]}",
                              pure=False): j for j in jobs}
        for fut in distributed.as_completed(list(futs)):
            job = futs[fut]
            try:
                res = fut.result()
            except distributed.KilledWorker:
                job.deaths = 2
                on_died(job)
                continue
            except Exception as exc:
                res = [_failure(c.id, exc, 0.0, traceback.format_exc()) for c in job.cells]
            on_done(job, res)
    finally:
        for o in owned:
            with contextlib.suppress(Exception):
                o.close()


def sweep(spec_or_path, output, workers: int = 1, scheduler=None, quiet: bool = True, *, overrides=None,
          fresh: bool = False, command=None) -> GridResult:
    """Run a sweep (a TOML path, a dict of the same tables, or a :class:`SweepSpec`) into ``output``.

    ``workers`` processes compute cells in parallel (1: in this process); ``scheduler`` runs them on
    Dask instead: ``"local"`` (an embedded LocalCluster of ``workers`` processes), a scheduler address,
    a ``distributed.Client`` or a cluster object. Every job's cells are written as it completes;
    rerunning resumes (cells already in ``output`` with the same parameters and code version are
    kept; ``fresh=True`` recomputes everything). ``overrides`` ({dotted key: value}) change the base.
    """
    t0 = time.perf_counter()
    output = os.fspath(output)
    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
        raise GridError(f"--workers = {workers!r}: must be an integer >= 1")
    spec = load_spec(spec_or_path, overrides)
    check_output_path(output, GridError)
    command = command if command is not None else ["warpmuscle.sweep", str(spec.source), "--output", output]
    version = code_version()
    run_id = uuid.uuid4().hex[:12]
    with OutputLock(output) as lock:
        clean_temporaries(output)
        existing = existing_cells(output)  # refuses to replace anything but a sweep file, even with fresh
        if fresh:
            existing = {}
        done = {cid for cid, a in existing.items() if text(a.get("status", "")) in DONE
                and text(a.get("code_version", "")) == version}
        cells = {c.id: c for c in spec.cells}
        pending = {cid for cid in cells if cid not in done}
        jobs = plan(spec.cells, pending, spec.options)
        writer = GridWriter(output, spec, command, fresh, version)
        created = not os.path.exists(output)
        writer.commit([], cells, {"run_id": run_id})  # the file lists every cell (pending ones too) from the start
        ctx = {"command": command, "run_id": run_id, "summary_line": spec.options["summary_line"],
               "summary_method": spec.options["summary_method"]}
        n_todo = sum(len(j.cells) for j in jobs)
        bar = P.bar(n_todo, "cells", "cell", quiet=quiet)
        stats = {"frames": 0, "computed": 0}
        batch_of = {c.id: j.batch for j in jobs for c in j.cells}

        def payload(job, bars):
            return _payload(job, ctx, bars)

        def on_done(job, results, attempts=None):
            attempts = {c.id: job.deaths + 1 if attempts is None else attempts for c in job.cells}
            writer.commit(results, cells, {"run_id": run_id, "attempts": attempts, "batch": batch_of})
            stats["frames"] += sum(r.get("muscle_frames", 0) for r in results)
            stats["computed"] += len(results)
            bad = [r for r in results if r["status"] != "ok"]
            bar.update(len(results))
            for r in bad:
                first = r["error"].splitlines()[0] if r["error"] else ""
                bar.write(f"cell {cells[r['id']].index + 1} {r['id']}: {r['status']}: {first}")

        def on_died(job):
            msg = (f"the worker process died {job.deaths} times running this cell's batch "
                   f"({len(job.cells)} cells); recorded as failed")
            on_done(job, [_failure(c.id, msg) for c in job.cells], attempts=job.deaths)

        try:
            if scheduler is not None:
                _run_dask(jobs, scheduler, workers, payload, on_done, on_died)
            elif workers == 1 or not jobs:
                _run_inprocess(jobs, payload, on_done, quiet)
            else:
                _run_pool(jobs, min(workers, max(len(jobs), 1)), payload, on_done, on_died)
        except BaseException:
            if created and stats["computed"] == 0:  # e.g. no scheduler: leave no empty file behind
                with contextlib.suppress(OSError):
                    os.unlink(output)
            raise
        finally:
            bar.close()
        rows = []
        for c in spec.cells:
            r = writer.rows[c.id]
            rows.append({"index": c.index, "id": c.id, "params": c.params, "varied": c.varied, "status": r["status"],
                         "wall_time_s": r["wall_time_s"], "summary_rms_cm": r["summary_rms_cm"], "error": r["error"],
                         "resumed": c.id in done})
        return GridResult(output=output, cells=rows, computed=stats["computed"], resumed=len(done & set(cells)),
                           wall_time_s=time.perf_counter() - t0, muscle_frames=stats["frames"],
                           took_over_lock=lock.took_over)
