"""One daemon per data folder: an exclusive lock on ``<data_dir>/slopemap.lock``, which holds the PID.

Two daemons on one data folder each read half of the IMU's bytes, share one database, one set of
downloads and one pipeline queue: neither record is whole. The service therefore takes this lock
before it opens anything else (recorder, database, sockets, devices). The lock is `fcntl.flock` on an
open file, so the kernel releases it when the holder dies however it dies (SIGKILL, power cut): a
stale lock file never blocks a restart, and the file is never deleted (deleting it would let two
daemons lock two different files of one name). The descriptor is close-on-exec, so a pipeline child
never inherits the lock and outlives it.
"""

from __future__ import annotations

import fcntl
import os
from pathlib import Path

from slopemap.core.errors import SlopemapError

LOCK_NAME = "slopemap.lock"


class DataDirLocked(SlopemapError):
    """Another daemon holds the data folder; the message names its PID."""


class DataDirLock:
    def __init__(self, data_dir: Path):
        self.data_dir = Path(data_dir)
        self.path = self.data_dir / LOCK_NAME
        self._fd: int | None = None

    def acquire(self) -> None:
        """Take the lock or raise `DataDirLocked` (held) / `OSError` (the folder cannot be made)."""
        self.data_dir.mkdir(parents=True, exist_ok=True)
        fd = os.open(self.path, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = _read_pid(fd)
            os.close(fd)
            raise DataDirLocked(f"another slopemap (pid {holder}) is already running on {self.data_dir} "
                                f"(it holds {self.path}); stop it, or give this one its own storage.data_dir")
        except BaseException:
            os.close(fd)
            raise
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
        os.fsync(fd)
        self._fd = fd

    def release(self) -> None:
        if self._fd is not None:
            os.close(self._fd)  # closing the descriptor releases the lock
            self._fd = None

    @property
    def held(self) -> bool:
        return self._fd is not None


def _read_pid(fd: int) -> str:
    """The PID the holder wrote ("unknown" while it is still writing it)."""
    try:
        text = os.pread(fd, 32, 0).decode("ascii", "replace").strip()
    except OSError:
        return "unknown"
    return text if text.isdigit() else "unknown"
