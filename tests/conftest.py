"""Shared set-up for the whole suite.

The test tools live in `tests/harness/` (daemon runner, free ports, configs, MCAP reading, simulated
flights, the project's own source for the layering check); `pyproject.toml` puts `tests/` on pytest's
`pythonpath`, so tests import them as `from harness.daemon import Daemon`.

Every deadline is a quiet-machine bound scaled by one setting (`harness/timing.py`,
`SLOPEMAP_TEST_TIMEOUT_SCALE`); pytest-timeout's per-test limit is scaled here by the same factor.
"""

import warnings

import pytest

from harness.daemon import kill_leftover_daemons
from harness.timing import scale


def pytest_collection_modifyitems(config, items):
    """Scale each test's pytest-timeout limit (pyproject's `timeout`, or its own `timeout` mark) by the
    deadline factor, so a loaded machine slows the limit and the waits inside the test alike."""
    factor = scale()
    default = getattr(config, "_env_timeout", None)  # set by pytest-timeout from pyproject or --timeout
    for item in items:
        mark = item.get_closest_marker("timeout")
        base = (mark.args[0] if mark.args else mark.kwargs.get("timeout")) if mark is not None else None
        base = default if base is None else base
        if base:  # None or 0: no limit, which stays no limit
            kwargs = dict(mark.kwargs) if mark is not None else {}
            kwargs["timeout"] = float(base) * factor
            item.add_marker(pytest.mark.timeout(**kwargs), append=False)


@pytest.fixture(autouse=True)
def no_daemon_outlives_its_test():
    """Kill any `slopemap run` child a test left behind (an assertion before its `finally`), so the
    next test does not meet its ports, its data folder or its CPU load."""
    yield
    for tail in kill_leftover_daemons():
        warnings.warn(f"a daemon outlived its test and was killed; its last log lines:\n{tail}", stacklevel=1)
