"""Test deadlines from one setting, and waits that poll a condition instead of sleeping.

A deadline in a test is an upper bound on how long something may take, never how long the test
waits: a wait returns as soon as its condition holds. The bounds are written for a quiet machine and
multiplied by one factor, the environment variable ``SLOPEMAP_TEST_TIMEOUT_SCALE``. Its default is
chosen so that the suite passes on a shared two-core CI machine with every core kept busy by other
work (tests/harness/load.py makes that load); set it higher for a slower machine, or to 1 to find
out quickly what hangs on a quiet one. pytest's per-test timeout (``timeout`` in pyproject.toml,
and any ``pytest.mark.timeout``) is scaled by the same factor in conftest.py.
"""

from __future__ import annotations

import os
import threading
import time
from typing import Callable, TypeVar

SCALE_ENV = "SLOPEMAP_TEST_TIMEOUT_SCALE"
DEFAULT_SCALE = 4.0
"""Measured on a two-core machine with both cores busy and other test runs beside them: the feature
worker (nice 10 by design, so the last to get a core) overran its 60 s bound in one run of three,
taking up to about twice it; four leaves room for that and for slower machines."""

T = TypeVar("T")


def scale() -> float:
    """The factor every test deadline is multiplied by (``SLOPEMAP_TEST_TIMEOUT_SCALE``)."""
    raw = os.environ.get(SCALE_ENV, "")
    if not raw.strip():
        return DEFAULT_SCALE
    try:
        value = float(raw)
    except ValueError:
        raise ValueError(f"{SCALE_ENV} must be a number, got {raw!r}") from None
    if not value > 0:
        raise ValueError(f"{SCALE_ENV} must be > 0, got {raw!r}")
    return value


def deadline(seconds: float) -> float:
    """`seconds` (a bound that holds on a quiet machine) scaled for this machine."""
    return seconds * scale()


def wait_for(condition: Callable[[], T] | threading.Event, seconds: float, what: str, *,
             interval: float = 0.02) -> T:
    """Wait until `condition` holds (a callable returning something true, or an Event that is set)
    and return what it returned; fail naming `what` once the scaled deadline has passed.

    `seconds` is the quiet-machine bound; the wait gives up after `deadline(seconds)`.
    """
    limit = deadline(seconds)
    if isinstance(condition, threading.Event):
        if not condition.wait(limit):
            raise AssertionError(f"timed out after {limit:.1f} s waiting for {what}")
        return True  # type: ignore[return-value]
    end = time.monotonic() + limit
    while True:
        value = condition()
        if value:
            return value
        if time.monotonic() >= end:
            raise AssertionError(f"timed out after {limit:.1f} s waiting for {what}")
        time.sleep(interval)
