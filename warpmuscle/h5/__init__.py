"""Every HDF5 file warpmuscle writes or reads, one module per file kind (docs/hdf5.md):

- :mod:`.run`: run files (``warpmuscle run``, ``warpmuscle.run``, and each sweep cell's group),
- :mod:`.grid`: sweep files (``warpmuscle sweep``),
- :mod:`.preprocess`: preprocessing files (``warpmuscle preprocess`` and the preprocessing cache),
- :mod:`.partial`: the per-sweep checkpoints of an interrupted ``warpmuscle run``,

with the layouts as data in :mod:`.schema` and the shared conventions (root attributes, units,
dimension labels, compression, atomic writes) in :mod:`.common`.
"""

from .common import (FORMAT_VERSION, atomic_h5, check_output_path, file_format, git_revision, package_versions,
                     root_attributes, text, write_array)

__all__ = ["FORMAT_VERSION", "atomic_h5", "check_output_path", "file_format", "git_revision", "package_versions",
           "root_attributes", "text", "write_array"]
