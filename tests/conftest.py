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
    _group_for_xdist(items)


SHARED_FIXTURES = ("tiny", "processed")
"""Session fixtures costly enough (rendering, SfM) that every test using them runs in one worker."""


def _group_for_xdist(items) -> None:
    """With pytest-xdist's ``--dist loadgroup`` (the Makefile's test command), tests of one module run
    in one worker, so module fixtures (a daemon flight, an SfM run) are made once, as without xdist;
    and every test using a `SHARED_FIXTURES` session fixture joins one group, so the tiny site is
    rendered and processed once for the whole run rather than once per worker."""
    for item in items:
        if item.get_closest_marker("xdist_group") is not None:
            continue
        shared = any(f in SHARED_FIXTURES for f in getattr(item, "fixturenames", ()))
        item.add_marker(pytest.mark.xdist_group("tiny-site" if shared else item.module.__name__))


@pytest.fixture(autouse=True)
def no_daemon_outlives_its_test():
    """Kill any `slopemap run` child a test left behind (an assertion before its `finally`), so the
    next test does not meet its ports, its data folder or its CPU load."""
    yield
    for tail in kill_leftover_daemons():
        warnings.warn(f"a daemon outlived its test and was killed; its last log lines:\n{tail}", stacklevel=1)


# -- the `tiny` simulated site, rendered and processed once per session --------------------------------
# Several test files check the products of one processed flight (pipeline end to end, dense points,
# GIS products, Foxglove scene, the report in a browser): rendering and SfM run once, not per file.
# Tests must not write into these folders: copy what they change.

@pytest.fixture(scope="session")
def tiny(tmp_path_factory):
    """(Site, folder) of the rendered `tiny` scenario."""
    from slopemap.drivers.sim.site.scenario import load_scenario
    from slopemap.drivers.sim.site.site import Site

    site = Site(load_scenario("tiny"), workers=2)
    d = tmp_path_factory.mktemp("tiny-site")
    site.write(d)
    return site, d


@pytest.fixture(scope="session")
def processed(tiny, tmp_path_factory):
    """(report, output folder, flight record, stage progress) of the `tiny` flight through `process_record`."""
    from harness.simrecord import write_sim_flight_record
    from slopemap.pipeline.process import process_record

    site, d = tiny
    rec = write_sim_flight_record(site, d, tmp_path_factory.mktemp("rec") / "flight.mcap")
    out = tmp_path_factory.mktemp("out")
    stages = []
    report = process_record(rec, out, "fast", progress=lambda s, f, m: stages.append((s, f)))
    return report, out, rec, stages
