"""Names that reach the file system, and the checks every output path passes before any work.

A name that comes from a scene, a sweep file or an HDF5 file (muscles, sweeps, bodies, cells) never
becomes part of a path as it is: :func:`safe_filename` keeps ``A-Z a-z 0-9 _ -`` and writes every
other byte as ``%XX`` (so ``..``, ``/`` and a leading dot cannot appear), and shortens long names
with a hash. Checkpoint files are named by a hash only (``warpmuscle.h5.partial``).
"""

from __future__ import annotations

import errno
import hashlib
import os
import shutil

from .errors import OutputError, WarpMuscleError

__all__ = ["NAME_CHARS", "safe_filename", "check_output_path", "check_output_folder", "check_cache_dir",
           "check_name_length", "is_disk_full", "describe_write_error", "MAX_NAME_BYTES"]

#: the characters a name keeps in a file name; every other byte is written as %XX
NAME_CHARS = "A-Z a-z 0-9 _ -"
#: longest output file name accepted (leaves room for ``.NAME.partial`` and temporary suffixes)
MAX_NAME_BYTES = 200


def check_path_arg(value, fn: str, what: str, error=None, optional: bool = False) -> None:
    """An argument of the Python API that names a file or folder must be text or a path (not None,
    a number, a loaded object): ``fn: what must be a path (str or os.PathLike), got int``."""
    if (value is None and optional) or isinstance(value, (str, os.PathLike)):
        return
    from .errors import ParameterError

    raise (error or ParameterError)(f"{fn}: {what} must be a path (str or os.PathLike), got {type(value).__name__}")


def not_a_file(path, what: str = "file") -> str:
    """Why ``path`` cannot be read as a file: "<what> not found", or that it is a folder."""
    return "is a folder, not a file" if os.path.isdir(os.fspath(path)) else f"{what} not found"


def safe_filename(name: str, max_len: int = 80) -> str:
    """``name`` as a file-name component: ``A-Za-z0-9_-`` kept, other bytes ``%XX``; longer than
    ``max_len`` characters: truncated plus ``-`` and 12 hex digits of its SHA-256."""
    raw = str(name).encode("utf-8", "surrogatepass")
    out = "".join(chr(b) if (chr(b).isascii() and (chr(b).isalnum() or chr(b) in "_-")) else f"%{b:02X}" for b in raw)
    out = out or "%00"
    if len(out) > max_len:
        out = out[:max_len - 13] + "-" + hashlib.sha256(raw).hexdigest()[:12]
    return out


def check_name_length(path, error=OutputError) -> None:
    """Refuse a path whose file name (or whole path) is longer than the file system takes."""
    path = os.fspath(path)
    name = os.path.basename(os.path.abspath(path))
    n = len(os.fsencode(name))
    if n > MAX_NAME_BYTES:
        raise error(f"{path[:60]}...: file name of {n} bytes is too long (at most {MAX_NAME_BYTES})")
    if len(os.fsencode(os.path.abspath(path))) > 4000:
        raise error(f"{path[:60]}...: path of {len(path)} characters is too long (at most 4000)")


def check_output_path(path, error=None, kind: str | None = None) -> None:
    """Refuse, before any work, an output file path whose folder is missing or unwritable, that is a
    folder, whose name is too long, or (``kind`` given: ``"run"``, ``"grid"``, ``"preprocess"``)
    that exists and is not a warpmuscle file of that kind, checked by its ``format`` marker."""
    error = error or WarpMuscleError
    path = os.fspath(path)
    if not path:
        raise error("the output path is empty")
    check_name_length(path, error)
    folder = os.path.dirname(os.path.abspath(path)) or "."
    if not os.path.isdir(folder):
        raise error(f"{path}: output folder {folder} does not exist")
    if not os.access(folder, os.W_OK | os.X_OK):
        raise error(f"{path}: output folder {folder} is not writable")
    if os.path.isdir(path):
        raise error(f"{path}: is a folder, not a file")
    if kind is not None and os.path.lexists(path):
        found = file_kind(path)
        from .h5.schema import FORMATS

        if found != FORMATS[kind]:
            what = {"run": "run", "grid": "sweep", "preprocess": "preprocessing"}.get(kind, kind)
            raise error(f"{path}: exists and is not a warpmuscle {what} file ({found or 'not an HDF5 file'}); "
                        "refusing to replace it: choose another --output or remove it")


def file_kind(path) -> str:
    """The ``format`` marker of an HDF5 file (``""`` when it is not one or has none); never raises."""
    try:
        with open(path, "rb") as fh:
            if fh.read(8) != b"\x89HDF\r\n\x1a\n":
                return ""
        import h5py

        from .h5.common import file_format

        with h5py.File(path, "r") as h5:
            return file_format(h5) or "an HDF5 file of no warpmuscle kind"
    except Exception:  # noqa: BLE001 - unreadable: not ours
        return ""


def check_output_folder(path, error=None) -> None:
    """Refuse an output folder that is a file, or whose parent is missing or unwritable, or that
    exists and is not writable (before any work)."""
    error = error or WarpMuscleError
    path = os.fspath(path)
    if not path:
        raise error("the output folder is empty")
    check_name_length(path, error)
    if os.path.exists(path) and not os.path.isdir(path):
        raise error(f"{path}: is a file, not a folder; choose another --output")
    if os.path.isdir(path):
        if not os.access(path, os.W_OK | os.X_OK):
            raise error(f"{path}: folder is not writable")
        return
    parent = os.path.dirname(os.path.abspath(path)) or "."
    if not os.path.isdir(parent):
        raise error(f"{path}: parent folder {parent} does not exist")
    if not os.access(parent, os.W_OK | os.X_OK):
        raise error(f"{path}: cannot create the folder: {parent} is not writable")


def check_cache_dir(path, error=None) -> None:
    """The preprocessing cache folder must be a folder we can write (created when missing)."""
    error = error or WarpMuscleError
    path = os.fspath(path)
    check_name_length(path, error)
    if os.path.exists(path) and not os.path.isdir(path):
        raise error(f"{path}: the preprocessing cache (--cache-dir) is a file, not a folder")
    try:
        os.makedirs(path, exist_ok=True)
    except OSError as exc:
        raise error(f"{path}: cannot create the preprocessing cache folder (--cache-dir): {exc.strerror}") from None
    if not os.access(path, os.W_OK | os.X_OK):
        raise error(f"{path}: the preprocessing cache folder (--cache-dir) is not writable")


def is_disk_full(exc: BaseException) -> bool:
    """Whether an OSError or an h5py RuntimeError says the device is full (or over quota)."""
    if isinstance(exc, OSError) and exc.errno in (errno.ENOSPC, errno.EDQUOT):
        return True
    text = str(exc)
    return "No space left" in text or "errno = 28" in text or "Disk quota exceeded" in text


def describe_write_error(path, exc: BaseException, written: int | None = None) -> str:
    """One line for a failed write of ``path``: what happened, the free space, what is needed."""
    path = os.fspath(path)
    folder = os.path.dirname(os.path.abspath(path)) or "."
    if is_disk_full(exc):
        try:
            free = shutil.disk_usage(folder).free
        except OSError:
            free = None
        need = f"; it needs more than {_size(written)}" if written else ""
        have = f" ({_size(free)} free)" if free is not None else ""
        return f"{path}: the disk is full{have}{need}; free some space and rerun"
    if isinstance(exc, OSError) and exc.errno in (errno.EACCES, errno.EPERM, errno.EROFS):
        return f"{path}: cannot write here ({exc.strerror}); choose another output"
    reason = exc.strerror if isinstance(exc, OSError) and exc.strerror else str(exc).splitlines()[0][:200]
    return f"{path}: cannot write ({type(exc).__name__}: {reason})"


def _size(n) -> str:
    n = float(n or 0)
    for unit in ("bytes", "KiB", "MiB", "GiB", "TiB"):
        if n < 1024 or unit == "TiB":
            return f"{n:.0f} {unit}" if unit == "bytes" else f"{n:.1f} {unit}"
        n /= 1024
