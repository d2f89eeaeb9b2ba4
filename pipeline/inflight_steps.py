"""What the in-flight worker spends, step by step, and the features child that runs beside it.

`Clock` sums wall and CPU seconds per step (features, markers, db_add, pairs, matching, grow,
preview): the worker prints them at the end of the flight (``{"profile": ...}``) so a benchmark can
see which step keeps it behind the photos.

`Describer` is the second core. The worker's own loop is serial (features, markers, database,
matching, growth) and COLMAP's SIFT runs on one thread, so while one photo is matched or the model
grows, the next photos' features can be described by a child process: the features-only worker
(`python -m slopemap.pipeline.features`, the one the daemon runs without in-flight SfM) is sent
each photo path as soon as it arrives, and the worker waits for the child's line saying the photo is
described before it reads the features from the shared cache. Waiting is on a condition the child's
reader thread signals: no polling. If the child dies, or was never started, the worker describes
the photo itself (`FeatureCache.features_for` on a miss): the same features either way.
"""

from __future__ import annotations

import ctypes
import signal
import subprocess
import sys
import threading
import time
from contextlib import contextmanager
from pathlib import Path

from ..core.child_messages import json_messages

__all__ = ["Clock", "Describer"]


class Clock:
    """Wall and CPU (this process, all threads) seconds per named step."""

    def __init__(self) -> None:
        self.steps: dict[str, list[float]] = {}

    @contextmanager
    def __call__(self, step: str):
        w, c = time.perf_counter(), time.process_time()
        try:
            yield
        finally:
            s = self.steps.setdefault(step, [0.0, 0.0, 0])
            s[0] += time.perf_counter() - w
            s[1] += time.process_time() - c
            s[2] += 1

    def report(self) -> dict:
        return {k: {"wall_s": round(v[0], 2), "cpu_s": round(v[1], 2), "calls": int(v[2])}
                for k, v in self.steps.items()}


def _die_with_parent() -> None:
    """In the child: SIGTERM when the worker dies (a SIGTERM or SIGKILL to it ends it at once, and
    an orphan describing photos would take a core from the pipeline after the landing)."""
    try:
        ctypes.CDLL(None, use_errno=True).prctl(1, int(signal.SIGTERM), 0, 0, 0)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass


class Describer:
    """The features-only worker as a child: `send(path)` at arrival, `wait(name)` before use."""

    def __init__(self, cache_dir: Path, preset: str):
        self.done: set[str] = set()
        self.cond = threading.Condition()
        self.alive = True
        try:
            self.proc = subprocess.Popen([sys.executable, "-m", "slopemap.pipeline.features", str(cache_dir), preset],
                                         stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL,
                                         text=True, preexec_fn=_die_with_parent)
        except OSError as e:
            print(f"inflight: features child not started ({e}): describing in this process", file=sys.stderr)
            self.proc, self.alive = None, False
            return
        self.reader = threading.Thread(target=self._read, name="features-child", daemon=True)
        self.reader.start()

    def _read(self) -> None:
        for msg in json_messages(self.proc.stdout):
            if msg.get("photo"):
                with self.cond:
                    self.done.add(str(msg["photo"]))  # described or failed: either way the worker goes on
                    self.cond.notify_all()
        with self.cond:
            self.alive = False
            self.cond.notify_all()

    def send(self, path: Path) -> None:
        if not self.alive:
            return
        try:
            self.proc.stdin.write(f"{path}\n")
            self.proc.stdin.flush()
        except (BrokenPipeError, OSError, ValueError):
            with self.cond:
                self.alive = False
                self.cond.notify_all()

    def wait(self, name: str) -> None:
        """Until the child has answered for `name`, or is gone (then the caller describes it)."""
        with self.cond:
            self.cond.wait_for(lambda: name in self.done or not self.alive)

    def close(self) -> None:
        if self.proc is None:
            return
        try:
            self.proc.stdin.close()
        except OSError:
            pass
        try:
            self.proc.wait(10)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()
