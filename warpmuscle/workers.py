"""Worker processes for independent work (sweeps of a run, jobs of a parameter sweep). Warp's CPU
kernels run on one thread, so processes fill the cores; they are started with the spawn method
(safe with threads and Warp), keep Warp quiet, and exit when the process that started them dies
(a killed run leaves no orphans)."""

from __future__ import annotations

import contextlib
import os
import time

__all__ = ["process_pool", "worker_init", "default_workers"]


def default_workers() -> int:
    """The number of cores this process may use."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):  # pragma: no cover - not Linux
        return max(1, os.cpu_count() or 1)


def worker_init(parent_pid: int) -> None:
    """In each worker: quiet Warp, and exit when the parent dies."""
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


def process_pool(n: int):
    """A ``ProcessPoolExecutor`` of ``n`` spawned workers (see the module docstring)."""
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor

    return ProcessPoolExecutor(max_workers=n, mp_context=multiprocessing.get_context("spawn"),
                               initializer=worker_init, initargs=(os.getpid(),))
