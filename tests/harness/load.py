"""Keep every core busy while tests run, as a shared CI machine does.

The suite must pass when it is not the only thing on the machine. This module starts one busy process
per core (a plain Python loop, so nothing needs installing; `stress-ng --cpu N` does the same if the
host has it) and stops exactly those processes afterwards.

As a command, it runs a pytest selection under that load, several times, and reports the pass count::

    python tests/harness/load.py [--workers N] [--repeat K] -- tests/test_daemon_e2e.py -k sigterm

`tests/run_busy.sh` is the same command with the repository's venv.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import signal
import subprocess
import sys
import time
from collections.abc import Iterator

BUSY_LOOP = "while True: pass"


def start_load(workers: int | None = None) -> list[subprocess.Popen]:
    """One busy-looping child per core (or `workers` of them); their niceness is the caller's."""
    n = workers if workers is not None else (os.cpu_count() or 1)
    return [subprocess.Popen([sys.executable, "-c", BUSY_LOOP], stdin=subprocess.DEVNULL,
                             stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL) for _ in range(n)]


def stop_load(procs: list[subprocess.Popen]) -> None:
    """Stop the load processes this module started, by their own ids, and reap them."""
    for p in procs:
        if p.poll() is None:
            p.send_signal(signal.SIGKILL)
    for p in procs:
        p.wait(10)


@contextlib.contextmanager
def busy(workers: int | None = None) -> Iterator[list[subprocess.Popen]]:
    """Every core busy for the duration of the `with` block."""
    procs = start_load(workers)
    try:
        yield procs
    finally:
        stop_load(procs)


def _parse(argv: list[str]) -> tuple[argparse.Namespace, list[str]]:
    if "--" in argv:
        i = argv.index("--")
        own, pytest_args = argv[:i], argv[i + 1:]
    else:
        own, pytest_args = [], argv
    ap = argparse.ArgumentParser(description="run a pytest selection with every core busy")
    ap.add_argument("--workers", type=int, default=None, help="busy processes (default: one per core)")
    ap.add_argument("--repeat", type=int, default=1, help="run the selection this many times")
    return ap.parse_args(own), pytest_args


def main(argv: list[str] | None = None) -> int:
    """Run the pytest selection `--repeat` times under load; exit 0 only if every run passed."""
    args, pytest_args = _parse(sys.argv[1:] if argv is None else argv)
    passed = 0
    with busy(args.workers) as procs:
        print(f"load: {len(procs)} busy process(es), pids {[p.pid for p in procs]}", flush=True)
        for k in range(args.repeat):
            t0 = time.monotonic()
            rc = subprocess.call([sys.executable, "-m", "pytest", *pytest_args])
            passed += rc == 0
            print(f"load: run {k + 1}/{args.repeat}: {'passed' if rc == 0 else f'FAILED (rc {rc})'} "
                  f"in {time.monotonic() - t0:.0f} s", flush=True)
    print(f"load: {passed}/{args.repeat} runs passed", flush=True)
    return 0 if passed == args.repeat else 1


if __name__ == "__main__":
    sys.exit(main())
