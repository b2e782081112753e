"""Where the kernels of a real ``warpmuscle run`` spend its time, kernel by kernel, over the whole
run: the run itself (the arguments given) in this one process (``-j 1``), its windows launched
kernel by kernel instead of replayed from captured graphs (``--set sweep.capture=false``: the same
launches in the same order, bit for bit, tested in tests/sim), every ``wp.launch`` timed. Warp's
CPU launch returns when the kernel has run; each launch is recorded first (``record_cmd=True``:
its arguments packed, untimed) and then its replay alone is timed, the kernel's time plus a replay's
own cost, which a kernel of no work (``count_substep``, one thread) shows.

    python benchmarks/sweep_kernels.py -- --scene lhdl_hip --muscles iliacus -o /tmp/k.h5 --quiet --fresh

Why this and not only ``benchmarks/substep_kernels.py``: that one times each stage on one state
(settled at the sweep's first two frames), where the real sweep goes through every frame's states.
On ``lhdl_hip``'s iliacus it put the bone contacts at 480 us a substep; over the real sweep they
average 190 (26th session, benchmarks/README.md). The uncaptured run is slower than the real one
(the launches' Python cost, here taken off); the kernels' own times are the same.
"""

from __future__ import annotations

import sys
import time
from collections import Counter, defaultdict


def main(argv=None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv[:1] == ["--"]:
        argv = argv[1:]
    import warp as wp

    import warpmuscle.kernels.launch as kl
    from warpmuscle.cli import main as cli_main

    spent = defaultdict(float)
    count = Counter()
    last = {}
    launch = wp.launch

    def timed(kernel, *a, **k):
        if k.get("record_cmd"):
            return launch(kernel, *a, **k)
        cmd = launch(kernel, *a, record_cmd=True, **k)  # the arguments packed, not timed
        t0 = time.perf_counter()
        cmd.launch()
        spent[kernel.key] += time.perf_counter() - t0
        count[kernel.key] += 1

    wp.launch, kl.wp.launch = timed, timed
    try:
        t0 = time.perf_counter()
        rc = cli_main(["run", *argv, "--set", "sweep.capture=false", "-j", "1"])
        wall = time.perf_counter() - t0
    finally:
        wp.launch, kl.wp.launch = launch, launch
    if rc not in (0, 1) or not count:  # 1: written, with flagged frames; anything else: no run to report
        return rc
    total = sum(spent.values())
    substeps = count.get("count_substep", 0)
    floor = spent["count_substep"] / substeps if substeps else 0.0
    print(f"warpmuscle run {' '.join(argv)} (uncaptured, one process): {wall:.1f} s, {sum(count.values())} launches, "
          f"{total:.1f} s in the kernels; {substeps} substeps"
          + (f"; a launch of no work (count_substep) {floor * 1e6:.1f} us" if substeps else ""))
    print(f"\n{'kernel':34s} {'launches':>9s} {'s':>8s} {'share':>6s} {'us/launch':>10s}"
          + (f" {'us/substep':>11s}" if substeps else ""))
    for key in sorted(spent, key=lambda q: -spent[q]):
        if spent[key] < 1e-4 * total:
            continue
        line = (f"{key:34s} {count[key]:9d} {spent[key]:8.2f} {spent[key] / max(total, 1e-12):6.1%} "
                f"{spent[key] / count[key] * 1e6:10.1f}")
        if substeps:
            line += f" {spent[key] / substeps * 1e6:11.1f}"
        print(line)
    return rc


if __name__ == "__main__":
    sys.exit(main())
