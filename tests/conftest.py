"""Shared set-up for the whole suite.

The test tools live in `tests/harness/` (daemon runner, free ports, configs, MCAP reading, simulated
flights, the project's own source for the layering check); `pyproject.toml` puts `tests/` on pytest's
`pythonpath`, so tests import them as `from harness.daemon import Daemon`.
"""

import warnings

import pytest

from harness.daemon import kill_leftover_daemons


@pytest.fixture(autouse=True)
def no_daemon_outlives_its_test():
    """Kill any `slopemap run` child a test left behind (an assertion before its `finally`), so the
    next test does not meet its ports, its data folder or its CPU load."""
    yield
    for tail in kill_leftover_daemons():
        warnings.warn(f"a daemon outlived its test and was killed; its last log lines:\n{tail}", stacklevel=1)
