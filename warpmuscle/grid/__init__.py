"""Parameter sweeps (``warpmuscle sweep``, :func:`warpmuscle.sweep`): a grid (and lists) of runs over
any scene, preprocessing, solver or study parameter, packed into as few simulations as possible,
spread over worker processes or a Dask cluster, written cell by cell into one HDF5 file that a
rerun resumes (docs/sweeps.md).

- :mod:`.spec`: the sweep file -> cells -> jobs (packing),
- :mod:`.execute`: running the jobs (in process, worker processes, Dask) and writing the cells,
- :mod:`warpmuscle.h5.lock`: one writer per output file (shared with `warpmuscle run`).

Parameter names and values are parsed by :mod:`warpmuscle.config`; the file's layout is
:mod:`warpmuscle.h5.grid`.
"""

from ..h5.grid import cell_moment_arms, is_grid_file, read_cells
from .execute import DONE, GridResult, code_version, run_job, sweep
from ..h5.lock import OutputLock
from .spec import OPTION_DEFAULTS, SPEC_TABLES, Cell, Job, SweepSpec, build_cell, load_spec, plan

__all__ = ["sweep", "GridResult", "SweepSpec", "Cell", "Job", "OutputLock", "load_spec", "build_cell", "plan",
           "run_job", "code_version", "read_cells", "cell_moment_arms", "is_grid_file", "DONE", "OPTION_DEFAULTS",
           "SPEC_TABLES"]
