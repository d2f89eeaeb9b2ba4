"""The real daemon (`slopemap run`) as a child process, so end-to-end tests see exactly what the field
sees: its own process, its own signals, its log on stdout."""

import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path


class Daemon:
    """`slopemap run` as a child process, with its log lines collected as they come.

    Every instance is remembered in `started` so that conftest.py can kill any daemon a failing test
    left running; a stray daemon would hold its ports and data folder into the next test.
    """

    started: list["Daemon"] = []

    def __init__(self, config: Path, env: dict | None = None):
        self.lines: list[str] = []
        self.proc = subprocess.Popen([sys.executable, "-m", "slopemap.daemon.cli", "run", "--config", str(config)],
                                     stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                                     env={**os.environ, **(env or {})})
        self._t = threading.Thread(target=self._pump, daemon=True)
        self._t.start()
        Daemon.started.append(self)

    def _pump(self):
        for line in self.proc.stdout:
            self.lines.append(line.rstrip("\n"))

    def wait_for(self, text: str, timeout: float = 20.0) -> bool:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            if any(text in l for l in self.lines):
                return True
            if self.proc.poll() is not None:
                time.sleep(0.2)
                return any(text in l for l in self.lines)
            time.sleep(0.05)
        return False

    def terminate(self, timeout: float = 20.0) -> int:
        self.proc.send_signal(signal.SIGTERM)
        rc = self.proc.wait(timeout)
        self._t.join(2)
        return rc

    def kill(self):
        self.proc.kill()
        self.proc.wait(10)
        self._t.join(2)

    def log(self) -> str:
        return "\n".join(self.lines)


def kill_leftover_daemons() -> list[str]:
    """Kill and reap every daemon still running; the log tails of those that were, for the report."""
    leftovers = []
    while Daemon.started:
        daemon = Daemon.started.pop()
        if daemon.proc.poll() is None:
            daemon.kill()
            leftovers.append(daemon.log()[-2000:])
    return leftovers
