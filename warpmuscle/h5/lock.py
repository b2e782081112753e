"""The output lock: one writer per output file (``warpmuscle run``, ``warpmuscle.run`` and ``warpmuscle sweep``)."""

from __future__ import annotations

import contextlib
import os
import socket
import time
from pathlib import Path

from ..errors import OutputLocked, WarpMuscleError

__all__ = ["OutputLock", "OutputLocked", "clean_temporaries"]


def _pid_alive(pid: int) -> bool:
    if pid <= 0:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    except OSError:
        return False
    return True


class OutputLock:
    """``<output>.lock`` next to the output, holding the writer's PID (and host). A second writer is
    refused; a lock left by a dead process is taken over. Exclusion is by ``flock`` on the lock file
    (released by the kernel when its holder dies, even by SIGKILL); without ``fcntl`` by the PID."""

    def __init__(self, output):
        self.output = os.fspath(output)
        self.path = self.output + ".lock"
        self.fd = None
        self.took_over = None  #: PID of a dead holder whose lock was taken over

    def _refuse(self, info):
        pid = info.split()[0] if info.split() else "?"
        host = info.split()[1] if len(info.split()) > 1 else "?"
        return OutputLocked(f"{self.output}: another warpmuscle process (PID {pid} on {host}) is writing this file "
                           f"(lock {self.path}); wait for it to finish, or choose another --output")

    def acquire(self) -> "OutputLock":
        try:
            import fcntl
        except ImportError:  # pragma: no cover - not POSIX
            fcntl = None
        me = f"{os.getpid()} {socket.gethostname()} {time.strftime('%Y-%m-%dT%H:%M:%S')}\n"
        for _ in range(20):
            if fcntl is None:  # pragma: no cover
                try:
                    fd = os.open(self.path, os.O_CREAT | os.O_EXCL | os.O_RDWR, 0o644)
                except FileExistsError:
                    info = Path(self.path).read_text(errors="replace")
                    pid = int(info.split()[0]) if info.split() and info.split()[0].isdigit() else -1
                    if _pid_alive(pid):
                        raise self._refuse(info) from None
                    self.took_over = pid
                    with contextlib.suppress(OSError):
                        os.unlink(self.path)
                    continue
            else:
                try:
                    fd = os.open(self.path, os.O_CREAT | os.O_RDWR, 0o644)
                except OSError as exc:
                    raise WarpMuscleError(f"{self.output}: cannot create the lock file {self.path}: {exc}") from None
                try:
                    fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
                except OSError:
                    info = os.pread(fd, 200, 0).decode(errors="replace")
                    os.close(fd)
                    raise self._refuse(info) from None
                try:
                    same = os.fstat(fd).st_ino == os.stat(self.path).st_ino
                except FileNotFoundError:
                    same = False
                if not same:  # the previous holder removed it while we waited: start over
                    os.close(fd)
                    continue
                old = os.pread(fd, 200, 0).decode(errors="replace").split()
                if old and old[0].isdigit() and int(old[0]) != os.getpid():
                    self.took_over = int(old[0])
            os.ftruncate(fd, 0)
            os.pwrite(fd, me.encode(), 0)
            os.fsync(fd)
            self.fd = fd
            return self
        raise OutputLocked(f"{self.output}: could not take the lock {self.path}")

    def release(self) -> None:
        if self.fd is None:
            return
        with contextlib.suppress(OSError):
            if os.fstat(self.fd).st_ino == os.stat(self.path).st_ino:
                os.unlink(self.path)
        os.close(self.fd)
        self.fd = None

    def __enter__(self):
        return self.acquire()

    def __exit__(self, *exc):
        self.release()
        return False


def clean_temporaries(output) -> None:
    """Temporary files of an interrupted write of ``output`` (only ever ours: we hold the lock)."""
    output = os.fspath(output)
    folder = Path(os.path.abspath(output)).parent
    for p in folder.glob("." + Path(output).name + ".*.tmp"):
        with contextlib.suppress(OSError):
            p.unlink()
