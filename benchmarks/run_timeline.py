"""Where the wall time of ``warpmuscle run`` goes, process by process: each process's start, and the
start and end of its scene load, preprocessing, model build, sweep, line analysis and units, on
one clock, then per phase the time summed over processes and when the first sweep started. The
run is the real one (``warpmuscle run`` with the arguments given); the phases are timed by
wrapping those functions in every process through a ``sitecustomize`` on ``PYTHONPATH``, which
adds the package's import (about 1 s) to each process's start, as the run pays it anyway.

    python benchmarks/run_timeline.py -- --scene lhdl_hip -o /tmp/t.h5 --quiet --fresh

Compare two versions by running it from each (``PYTHONPATH`` to a worktree first is kept: the
tracer is put in front of it).
"""

from __future__ import annotations

import os
import re
import subprocess
import sys
import tempfile
import time
from collections import defaultdict

PHASES = [("warpmuscle.scene", "load_scene"), ("warpmuscle.simulate", "preprocess_scene"),
          ("warpmuscle.simulate", "build_scene_model"), ("warpmuscle.sim.sweep", "run_sweep"),
          ("warpmuscle.lines.analysis", "analyse_muscle"), ("warpmuscle.study", "_unit_job"),
          ("warpmuscle.h5.run", "write_run")]

TRACER = '''
import os, sys, time, functools
_T0 = float(os.environ["WARPMUSCLE_TIMELINE_T0"])
def _log(msg):
    sys.stderr.write(f"@@ {time.time() - _T0:.3f} {os.getpid()} {msg}\\n")
_log("start")
import importlib
for _mod, _name in PHASES:
    _m = importlib.import_module(_mod)
    _f = getattr(_m, _name)
    def _wrap(*a, _f=_f, _n=_name, **k):
        _log("> " + _n)
        try:
            return _f(*a, **k)
        finally:
            _log("< " + _n)
    functools.update_wrapper(_wrap, _f)
    for _mm in list(sys.modules.values()):
        if getattr(_mm, "__name__", "").startswith("warpmuscle") and getattr(_mm, _name, None) is _f:
            setattr(_mm, _name, _wrap)
'''


def main(argv=None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv[:1] == ["--"]:
        argv = argv[1:]
    with tempfile.TemporaryDirectory() as tmp:
        with open(os.path.join(tmp, "sitecustomize.py"), "w") as f:
            # the run and its spawned workers, not the helpers Python runs with -c alone (the
            # multiprocessing resource tracker, glfw's version probe when mujoco is imported)
            f.write("import sys as _sys\n"
                    "if __import__('os').environ.get('WARPMUSCLE_TIMELINE_T0') and (_sys.argv[:1] != ['-c'] or "
                    "'--multiprocessing-fork' in _sys.argv):\n"
                    f"    PHASES = {PHASES!r}\n"
                    + "\n".join("    " + line for line in TRACER.strip("\n").splitlines()) + "\n")
        env = dict(os.environ, WARPMUSCLE_TIMELINE_T0=repr(time.time()),
                   PYTHONPATH=os.pathsep.join([tmp] + [p for p in [os.environ.get("PYTHONPATH")] if p]))
        t0 = time.perf_counter()
        run = subprocess.run([sys.executable, "-m", "warpmuscle.cli", "run", *argv], env=env,
                             capture_output=True, text=True)
        wall = time.perf_counter() - t0
    events = [(float(m[1]), int(m[2]), m[3]) for m in re.finditer(r"^@@ (\S+) (\d+) (.*)$", run.stderr, re.M)]
    other = [line for line in run.stderr.splitlines() if not line.startswith("@@ ")]
    if run.returncode not in (0, 1) or not events:
        sys.stdout.write(run.stdout)
        sys.stderr.write("\n".join(other) + "\n")
        return run.returncode or 1
    pids = list(dict.fromkeys(p for _, p, _ in events))
    names = {p: ("parent" if k == 0 else f"worker {k}") for k, p in enumerate(pids)}
    print(f"warpmuscle run {' '.join(argv)}: {wall:.1f} s wall, exit {run.returncode}\n")
    print("   time  process   event")
    open_at, total, first_sweep = {}, defaultdict(float), None
    for t, p, what in events:
        if what == "start":
            print(f"{t:7.2f}  {names[p]:9s} process up")
            continue
        mark, name = what.split(" ", 1)
        if mark == ">":
            open_at[(p, name)] = t
            if name == "run_sweep" and first_sweep is None:
                first_sweep = t
        else:
            dt = t - open_at.pop((p, name), t)
            total[name] += dt
            print(f"{t:7.2f}  {names[p]:9s} {name} ({dt:.2f} s)")
    print("\nphase              summed over processes")
    for _, name in PHASES:
        if name in total:
            print(f"  {name:18s} {total[name]:7.2f} s")
    if first_sweep is not None:
        print(f"\nthe first sweep started {first_sweep:.2f} s after the command")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
