"""Shared tools for the test suite: run the real daemon, pick free ports, write configs, read MCAP
topics back, fly a simulated UAV at a daemon, and read the project's own source for the layering check.

Tests import these modules directly (`from harness.daemon import Daemon`); `tests/` is on pytest's
`pythonpath` (pyproject.toml), so the package resolves however pytest is started.
"""
