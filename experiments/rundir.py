"""One process per run directory, and file-system failures reported in one line.

`acquire(run_dir)` takes `<run_dir>/.lock` (an exclusive `fcntl.flock`, the holder's PID written
in it) for as long as the process lives or until `release()`: a second process that wants the same
directory, for a fresh run or a resume, is refused with `RunDirBusy`, naming the holder's PID. The
kernel drops a flock when its process dies, however it dies, so a lock is never stuck; a lock file
that still names a process that did not release it (killed, or a second Ctrl-C) is taken over
with a message. A clean release empties the file. Within one process `acquire` is reentrant.

`doing(operation, path)` turns an `OSError` (a read-only or vanished directory, a file where a
folder is expected, a full disk) into `FileSystemError`, whose message names the operation and
the path: the CLIs print it as one line and exit with status `EXIT_IO`.
"""

from __future__ import annotations

import atexit
import contextlib
import errno
import fcntl
import logging
import os
from pathlib import Path

log = logging.getLogger("experiments")

LOCK_NAME = ".lock"
EXIT_IO = 4  # a file or folder could not be read or written: stopped, earlier checkpoints kept


class RunDirBusy(ValueError):
    """Another live process holds the run directory."""


class FileSystemError(Exception):
    """An OSError, with the operation that failed and the path it was working on."""

    def __init__(self, operation: str, path: str | os.PathLike, cause: OSError):
        self.operation, self.path, self.cause = operation, Path(path), cause
        reason = cause.strerror or str(cause) or type(cause).__name__
        where = (
            f" ({cause.filename})" if cause.filename and str(cause.filename) != str(path) else ""
        )
        super().__init__(f"cannot {operation} {path}: {reason}{where}")


@contextlib.contextmanager
def doing(operation: str, path: str | os.PathLike):
    """Re-raises an OSError inside the block as FileSystemError(operation, path)."""
    try:
        yield
    except FileSystemError:
        raise
    except OSError as e:
        raise FileSystemError(operation, path, e) from e


def _read_pid(fd: int) -> int | None:
    os.lseek(fd, 0, os.SEEK_SET)
    text = os.read(fd, 64).decode(errors="replace").strip()
    return int(text) if text.isdigit() else None


class RunDirLock:
    def __init__(self, run_dir: Path, fd: int | None):
        self.run_dir, self.path, self.fd, self.count = run_dir, run_dir / LOCK_NAME, fd, 1

    def release(self) -> None:
        """Drops one hold; the last one empties the lock file and unlocks it."""
        self.count -= 1
        if self.count > 0 or self.fd is None:
            return
        _HELD.pop(_key(self.run_dir), None)
        with contextlib.suppress(OSError):  # a vanished directory: nothing left to clean
            os.ftruncate(self.fd, 0)
        with contextlib.suppress(OSError):
            fcntl.flock(self.fd, fcntl.LOCK_UN)
        os.close(self.fd)
        self.fd = None


_HELD: dict[str, RunDirLock] = {}


@atexit.register
def _release_all() -> None:
    """A normal exit (sys.exit included) empties the lock files; os._exit and a kill leave the PID
    in them, and the next process says it takes the lock over."""
    for lock in list(_HELD.values()):
        lock.count = 1
        lock.release()


def _key(run_dir: Path) -> str:
    return os.path.realpath(run_dir)


def acquire(run_dir: str | os.PathLike) -> RunDirLock:
    """Locks `run_dir` (created if missing) for this process; RunDirBusy if another holds it."""
    run_dir = Path(run_dir)
    held = _HELD.get(_key(run_dir))
    if held is not None:
        held.count += 1
        return held
    path = run_dir / LOCK_NAME
    with doing("create the run directory", run_dir):
        run_dir.mkdir(parents=True, exist_ok=True)
    with doing("open the lock file", path):
        fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        holder = _read_pid(fd)
        os.close(fd)
        who = f"process {holder}" if holder is not None else "another process"
        raise RunDirBusy(
            f"{run_dir} is in use by {who} (it holds {path}); wait for it to end or stop it, "
            "then run this again"
        ) from None
    except OSError as e:
        os.close(fd)
        if e.errno in (errno.ENOLCK, errno.EOPNOTSUPP, errno.ENOSYS):  # e.g. some NFS mounts
            log.warning(
                f"warning: {run_dir} cannot be locked here ({e.strerror}); nothing stops "
                "a second process from writing into it"
            )
            lock = RunDirLock(run_dir, None)
            return lock
        raise FileSystemError("lock", path, e) from e
    try:
        previous = _read_pid(fd)
        if previous is not None and previous != os.getpid():
            import psutil

            state = "it no longer holds it" if psutil.pid_exists(previous) else "no longer running"
            log.warning(f"{run_dir}: taking over the lock left by process {previous} ({state})")
        with doing("write the lock file", path):
            os.ftruncate(fd, 0)
            os.lseek(fd, 0, os.SEEK_SET)
            os.write(fd, f"{os.getpid()}\n".encode())
            os.fsync(fd)
    except BaseException:
        os.close(fd)
        raise
    lock = RunDirLock(run_dir, fd)
    _HELD[_key(run_dir)] = lock
    return lock
