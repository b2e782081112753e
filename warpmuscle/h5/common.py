"""HDF5 conventions shared by every file kind warpmuscle writes (see docs/hdf5.md).

Root attributes carry the format version, package versions, git revision, UTC time and command
line; every dataset carries a ``unit`` attribute (``"1"`` for dimensionless, ``"index"`` for ids) and
``dims`` (dimension labels); numeric arrays are gzip+shuffle compressed. Files are written to a
temporary name in the same folder and renamed into place, so an interrupted write never leaves a
truncated file under the real name.
"""

from __future__ import annotations

import contextlib
import datetime as _dt
import functools
import os
import subprocess
import sys
import tempfile

import numpy as np

from ..errors import OutputError
from ..paths import check_output_path, describe_write_error, is_disk_full

__all__ = ["check_output_path", "FORMAT_VERSION", "newer_format", "root_attributes", "write_array", "atomic_h5", "package_versions",
           "git_revision", "code_version", "source_digest", "library_versions", "file_format", "text"]

#: version of every file kind's layout; 2: group ``fibres`` (was ``fibers``), British line names
#: (contour_centre, fibre_centroid, template_centre)
FORMAT_VERSION = "2"


def text(v) -> str:
    """An HDF5 string attribute or field as ``str`` (h5py gives ``bytes`` for fixed-length strings)."""
    return v.decode() if isinstance(v, bytes) else str(v)


def file_format(h5) -> str:
    """The ``format`` root attribute of an open file (``""`` when absent)."""
    return text(h5.attrs.get("format", ""))


def newer_format(h5) -> str | None:
    """The file's ``format_version`` when it is newer than this code reads (``None`` otherwise, or
    when it has none or not a number: older files are read as they are)."""
    v = text(h5.attrs.get("format_version", ""))
    try:
        return v if int(v) > int(FORMAT_VERSION) else None
    except ValueError:
        return None


def package_versions() -> dict:
    from importlib import metadata

    out = {"python": sys.version.split()[0]}
    for name in ("warpmuscle", "warp-lang", "numpy", "scipy", "trimesh", "h5py"):
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            out[name] = "not installed"
    return out


@functools.lru_cache(maxsize=1)
def git_revision() -> str:
    """The checkout's short revision, ``-dirty`` with uncommitted changes to tracked files; asked
    once per process (two git calls, ~8 ms: the code a process runs is the code it imported, and
    the caches key every cached muscle, bone and rest reference by it)."""
    here = os.path.dirname(os.path.abspath(__file__))
    try:
        out = subprocess.run(["git", "-C", here, "rev-parse", "--short", "HEAD"], capture_output=True,
                             text=True, timeout=5)
        if out.returncode == 0:
            dirty = subprocess.run(["git", "-C", here, "status", "--porcelain", "--untracked-files=no"],
                                   capture_output=True, text=True, timeout=5).stdout.strip()
            return out.stdout.strip() + ("-dirty" if dirty else "")
    except (OSError, subprocess.SubprocessError):
        pass
    return "unknown"


#: the libraries whose versions enter :func:`code_version` (the numbers are computed by them)
_COMPUTING_PACKAGES = ("warp-lang", "numpy", "scipy", "trimesh")


#: parts of the package that compute nothing a cache or checkpoint holds (the benchmark harness, the
#: command line, the report and its figures: they read results, they do not make them); an edit
#: of them keeps every cache
_NOT_COMPUTING = ("bench", "cli", "plots.py", "report.py")


def source_digest(roots, extra: str = "", exclude=(), suffixes=(".py",)) -> str:
    """A 12-hex digest of every file ending in one of ``suffixes`` under ``roots`` (relative path and
    bytes, in sorted order; ``__pycache__`` left out, and paths relative to the first root that
    start with one of ``exclude``; a root that is a file is that file) and ``extra``."""
    import hashlib

    h = hashlib.sha256(extra.encode())
    for k, root in enumerate(roots):
        if os.path.isfile(root):  # one file: its name and bytes
            with open(root, "rb") as fh:
                data = fh.read()
            h.update(f"{k}:{os.path.basename(root)}:{len(data)}:".encode())
            h.update(data)
            continue
        files = []
        for folder, dirs, names in os.walk(root):
            dirs[:] = sorted(d for d in dirs if d != "__pycache__")
            files += [os.path.join(folder, n) for n in names if n.endswith(tuple(suffixes))]
        if k == 0 and exclude:
            files = [f for f in files if not any(os.path.relpath(f, root) == e or
                                                 os.path.relpath(f, root).startswith(e + os.sep) for e in exclude)]
        for f in sorted(files):
            with open(f, "rb") as fh:
                data = fh.read()
            h.update(f"{k}:{os.path.relpath(f, root)}:{len(data)}:".encode())
            h.update(data)
    return h.hexdigest()[:12]


@functools.lru_cache(maxsize=1)
def code_version() -> str:
    """``warpmuscle.__version__ + "+" +`` a digest of the code that computes the numbers: every
    Python source file of the package (``warpmuscle``, its kernels and scene builders, read from
    where they are installed; not those of ``_NOT_COMPUTING``) and the versions of the libraries in
    ``_COMPUTING_PACKAGES``.
    Checkpoints, sweep cells and every cached muscle, bone and rest reference are reused only under
    the same. A digest of the sources, not the git revision: a commit of docs or benchmarks keeps
    the caches, an uncommitted edit of the code does not (a revision's ``-dirty`` named one key for
    every edit), and an install without git (``unknown``) no longer shares one key across code
    versions. The git revision stays in each file's attributes (provenance). Asked once per process
    (the code a process runs is the code it imported)."""
    from .. import __version__, kernels, scenes

    pkg = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    roots = [pkg] + [os.path.dirname(os.path.abspath(m.__file__)) for m in (kernels, scenes)]
    roots = list(dict.fromkeys(roots))
    return f"{__version__}+{source_digest(roots, library_versions(), exclude=_NOT_COMPUTING)}"


def library_versions() -> str:
    """The versions of ``_COMPUTING_PACKAGES``, as one string (``none`` for one not installed)."""
    from importlib import metadata

    out = []
    for name in _COMPUTING_PACKAGES:
        try:
            out.append(f"{name}={metadata.version(name)}")
        except metadata.PackageNotFoundError:
            out.append(f"{name}=none")
    return ";".join(out)


def root_attributes(h5, *, kind: str, seed=None, device: str = "cpu", command=None) -> None:
    """Write the standard root attributes to an open ``h5py.File``."""
    import json

    h5.attrs["format"] = f"warpmuscle-{kind}"
    h5.attrs["format_version"] = FORMAT_VERSION
    h5.attrs["package_versions"] = json.dumps(package_versions(), sort_keys=True)
    h5.attrs["git_revision"] = git_revision()
    h5.attrs["created_utc"] = _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds")
    h5.attrs["command_line"] = " ".join(command if command is not None else sys.argv)
    h5.attrs["device"] = device
    if seed is not None:
        h5.attrs["seed"] = int(seed)


def write_array(group, name: str, data, unit: str, dims, **attrs):
    """Create a dataset with ``unit`` and ``dims`` attributes (gzip+shuffle for numeric arrays)."""
    arr = np.asarray(data)
    kw = {}
    if arr.ndim and arr.size > 64 and arr.dtype.kind in "biuf":
        kw = dict(compression="gzip", compression_opts=4, shuffle=True)
    ds = group.create_dataset(name, data=arr, **kw)
    ds.attrs["unit"] = unit
    dims = [dims] if isinstance(dims, str) else list(dims)
    if len(dims) != arr.ndim:
        raise ValueError(f"dataset {name}: {len(dims)} dimension labels for {arr.ndim} dimensions")
    ds.attrs["dims"] = dims
    for k, v in attrs.items():
        ds.attrs[k] = v
    return ds


@contextlib.contextmanager
def atomic_h5(path, mode: str = "w"):
    """Open ``path`` for writing through a temporary file renamed into place on success."""
    import h5py

    path = os.fspath(path)
    folder = os.path.dirname(os.path.abspath(path))
    try:
        os.makedirs(folder, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix="." + os.path.basename(path) + ".", suffix=".tmp", dir=folder)
    except OSError as exc:
        raise OutputError(describe_write_error(path, exc) + " (nothing was replaced)") from None
    os.close(fd)
    try:
        with h5py.File(tmp, mode) as h5:
            yield h5
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)  # mkstemp makes 0600; give the file ordinary permissions
        os.replace(tmp, path)
    except BaseException as exc:
        written = None
        with contextlib.suppress(OSError):
            written = os.path.getsize(tmp)
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        if isinstance(exc, OSError) or (isinstance(exc, RuntimeError) and is_disk_full(exc)):
            raise OutputError(describe_write_error(path, exc, written) + " (nothing was replaced)") from exc
        raise
