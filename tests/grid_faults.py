"""Fault injection for the sweep tests: job functions that tests put in place of
``warpmuscle.grid.execute.run_job`` with monkeypatch. Worker processes import this module by name
(spawned workers unpickle the function by reference), so it must stay importable on its own."""

import multiprocessing
import os

from warpmuscle.grid.execute import run_job


def run_job_dying_at_stiffness_1000(payload):
    """In a worker process, a job holding a cell with ``sim.stiffness_frequency = 1000`` dies at once
    (as a crash or the out-of-memory killer would); everything else runs normally."""
    if multiprocessing.parent_process() is not None:
        if any(c["params"].get("sim.stiffness_frequency") == 1000 for c in payload["cells"]):
            os._exit(70)
    return run_job(payload)
