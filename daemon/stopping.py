"""Signals that ask a long-running command (monitor, dashboard, router) to stop, as one Event.

Python lets only the main thread install signal handlers; a command run from another thread (a
test calling it in-process) keeps the handlers it found and is stopped through the Event itself.
"""

from __future__ import annotations

import contextlib
import signal
import threading
from collections.abc import Iterator

__all__ = ["stop_on"]


@contextlib.contextmanager
def stop_on(stop: threading.Event, *signals: int) -> Iterator[threading.Event]:
    """Within the block, each of `signals` (default SIGTERM) sets `stop`; the old handlers come back after."""
    previous = {}
    if threading.current_thread() is threading.main_thread():
        for sig in signals or (signal.SIGTERM,):
            previous[sig] = signal.signal(sig, lambda *_: stop.set())
    try:
        yield stop
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
