"""Raw byte streams kept alongside the decoded messages, batched into a few messages a second.

Every byte from the serial IMU and every MAVLink frame is recorded as it arrived, so a parser bug
never loses data. One recorded message per read or per frame would mean thousands of tiny messages
a second during a photo download; batching by time (50 ms) and size keeps the record exact (frames
are simply concatenated, in order) at a fraction of the cost. A crash loses at most the open batch,
far less than the recorder's own flush interval.
"""

from __future__ import annotations

import threading
import time
from typing import Callable

from ..core import schemas


class RawBatcher:
    """Thread-safe: `add` from the reader thread, `flush_if_due` from the supervisor, `flush` at stop."""

    def __init__(self, write: Callable[[int, bytes], object], source: str, *, max_age_s: float = 0.05,
                 max_bytes: int = 16384):
        self._write = write
        self.source = source
        self.max_age_ns = int(max_age_s * 1e9)
        self.max_bytes = max_bytes
        self._buf = bytearray()
        self._t0 = 0
        """Wall time of the batch's first bytes: its log time."""
        self._t0_mono = 0
        """Monotonic time of the same: its age (a step of the wall clock must not hold a batch)."""
        self._lock = threading.Lock()

    def add(self, data: bytes, t_ns: int) -> None:
        with self._lock:
            mono = time.monotonic_ns()
            if not self._buf:
                self._t0, self._t0_mono = t_ns, mono
            self._buf += data
            if len(self._buf) >= self.max_bytes or mono - self._t0_mono >= self.max_age_ns:
                self._flush_locked()

    def flush_if_due(self, now_ns: int | None = None) -> None:
        """`now_ns` is ignored (the age is on the monotonic clock); kept for existing callers."""
        with self._lock:
            if self._buf and time.monotonic_ns() - self._t0_mono >= self.max_age_ns:
                self._flush_locked()

    def flush(self) -> None:
        with self._lock:
            if self._buf:
                self._flush_locked()

    def _flush_locked(self) -> None:
        self._write(self._t0, schemas.raw_bytes_message(bytes(self._buf), self.source))
        self._buf.clear()
