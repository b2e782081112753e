"""Timing helpers of the benchmarks: best-of-blocks per call, interleaved so a slow spell of this
(shared, noisy) machine hits every contender alike."""

from __future__ import annotations

import math
import time

import warp as wp

__all__ = ["sync", "best_per_call", "best_interleaved"]


def sync(device):
    wp.synchronize_device(device)


def best_per_call(fn, device, target_s: float, repeats: int = 5, min_calls: int = 1) -> tuple[float, int]:
    """Seconds per call of ``fn`` (best of ``repeats`` blocks, each about ``target_s / repeats``),
    and the number of calls made."""
    t = time.perf_counter()
    fn()
    sync(device)
    one = max(time.perf_counter() - t, 1e-7)
    n = max(min_calls, int(math.ceil(target_s / repeats / one)))
    best, calls = math.inf, 1
    for _ in range(repeats):
        t = time.perf_counter()
        for _ in range(n):
            fn()
        sync(device)
        best = min(best, (time.perf_counter() - t) / n)
        calls += n
    return best, calls


def best_interleaved(fns: dict, device, target_s: float, repeats: int = 5) -> dict:
    """Like :func:`best_per_call` for several functions, their timed blocks interleaved, so that
    a slow spell of this (shared, noisy) machine hits all of them alike."""
    n = {}
    for k, fn in fns.items():
        t = time.perf_counter()
        fn()
        sync(device)
        n[k] = max(1, int(math.ceil(target_s / repeats / max(time.perf_counter() - t, 1e-7))))
    best = dict.fromkeys(fns, math.inf)
    for _ in range(repeats):
        for k, fn in fns.items():
            t = time.perf_counter()
            for _ in range(n[k]):
                fn()
            sync(device)
            best[k] = min(best[k], (time.perf_counter() - t) / n[k])
    return best
