"""The real daemon (`slopemap run`) as a child process, so end-to-end tests see exactly what the field
sees: its own process, its own signals, its log on stdout."""

import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

from .timing import deadline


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
        """Whether a log line containing `text` came within `timeout` (a quiet-machine bound, scaled)."""
        end = time.monotonic() + deadline(timeout)
        while time.monotonic() < end:
            if any(text in l for l in self.lines):
                return True
            if self.proc.poll() is not None:
                self._t.join(deadline(2.0))  # the daemon has exited: its last lines are in the pipe
                return any(text in l for l in self.lines)
            time.sleep(0.05)
        return False

    def terminate(self, timeout: float = 20.0) -> int:
        self.proc.send_signal(signal.SIGTERM)
        rc = self.proc.wait(deadline(timeout))
        self._t.join(deadline(2))
        return rc

    def kill(self):
        self.proc.kill()
        self.proc.wait(deadline(10))
        self._t.join(deadline(2))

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
