"""The change after each flight: a new flight's map against the site's accepted map before it.

When a flight's processing ends, `PipelineJobs` hands it over here (`after_map`) once its result is
published: the site memory (`site_memory.SiteMemory`) takes it in or drops it, and an accepted map
with an accepted map before it gets its change computed, by `pipeline.change_child` in a child at
the pipeline's low priority (nice +10, idle I/O), in this class's own thread: the map never waits
on the change, and a crash of the change fails the change, not the daemon. Outputs go to
``flights/<id>/change/`` (``change.json``, ``dod.tif``, ``dod.png``; ``refused.json`` when the
maps cannot be compared). The change's state is kept in the site memory ("pending" until it ends),
so a daemon stopped or killed while a change runs runs it again at its next start; each run starts
from an empty ``change/`` folder, so a rerun is the same as a first run.
"""

from __future__ import annotations

import collections
import json
import logging
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Callable

from ..core.atomic import write_text
from ..core.child_messages import json_messages
from .jobs import ChildWatchdog, PipelineJobs, signal_group, spawn_low_priority
from .lifecycle import EventBus, FlightChangeDone, FlightChangeFailed, FlightChangeStarted, FlightState
from .logs import child_line_level
from .publisher import change_headline
from .site_memory import SiteFlight, SiteMemory, read_change_dir

log = logging.getLogger(__name__)

CHANGE_DIR = "change"
REFUSED_FILE = "refused.json"
CHANGE_TIMEOUT_S = 600.0
"""One change at most (two tiny maps take seconds, two site maps well under a minute)."""

_STATUS = {FlightState.DONE: "ok", FlightState.DEGRADED: "degraded"}


def change_command(old_dir: Path, new_dir: Path, out_dir: Path, preset: str) -> list[str]:
    return [sys.executable, "-m", "slopemap.pipeline.change_child", str(old_dir), str(new_dir), str(out_dir), preset]


def change_on_disk(flights_dir: Path, flight_id: str, previous: str) -> dict | None:
    """``slopemap.change/1`` fields of a flight's written change or refusal (late joiners after a
    restart), with ``status`` "done" or "refused" as the files say (`site_memory.read_change_dir`:
    change.json's own status first), or None when it has neither."""
    state, data = read_change_dir(Path(flights_dir) / flight_id / CHANGE_DIR)
    if state is None or data is None:
        return None
    return {**data, "flight": flight_id, "previous_flight": data.get("previous_flight", previous), "status": state}


class ChangeJobs:
    """The change worker: one change at a time, in its own thread, after each accepted map."""

    def __init__(self, memory: SiteMemory, *, bus: EventBus, preset: str = "fast",
                 timeout_s: float = CHANGE_TIMEOUT_S, kill_grace_s: float = 10.0,
                 command: Callable[[Path, Path, Path, str], list[str]] = change_command):
        """`command(old_dir, new_dir, out_dir, preset)`: the child's command line (`change_command`)."""
        self.memory = memory
        self.command = command
        self.bus = bus
        self.preset = preset
        self.timeout_s = timeout_s
        self.kill_grace_s = kill_grace_s
        self._queue: collections.deque[tuple[str, int]] = collections.deque()
        self._cond = threading.Condition()
        self._stop = threading.Event()
        self._child: subprocess.Popen | None = None
        self._thread = threading.Thread(target=self._run, name="change-jobs", daemon=True)
        self.current: str | None = None

    def attach(self, jobs: PipelineJobs) -> None:
        """Be told by `jobs` of each flight whose processing ended (after its result is published)."""
        jobs.after_finish = self.after_map

    def start(self) -> None:
        """Queue the changes left pending (a daemon stopped mid-change), then start the thread."""
        for f in self.memory.history():
            if f.change == "pending":
                self._enqueue(f.id, _mtime_ns(Path(f.dir) / "report.json") or time.time_ns())
        self._thread.start()

    def stop(self, timeout: float = 15.0) -> None:
        """Stop; a change running stays "pending" and runs again at the next start."""
        self._stop.set()
        with self._cond:
            self._cond.notify_all()
        child = self._child
        if child is not None and child.poll() is None:
            signal_group(child, signal.SIGTERM)
            try:
                child.wait(min(timeout, self.kill_grace_s))
            except subprocess.TimeoutExpired:
                signal_group(child, signal.SIGKILL)
        if self._thread.ident is not None:  # never started when the daemon failed to start
            self._thread.join(timeout)

    @property
    def alive(self) -> bool:
        return self._thread.is_alive()

    def after_map(self, flight_id: str, state: FlightState, start_ns: int | None = None) -> None:
        """A flight's processing ended in `state`, its result published: into the site memory, and
        its change queued when it has a map before it. An older flight reprocessed (or processed late,
        after a newer one) also makes the next accepted flight's change stale: that one is queued
        again. Quick (small atomic writes)."""
        entry = self.memory.record(flight_id, _STATUS.get(state, str(state)), start_ns)
        if entry is not None and entry.change == "pending":
            self._enqueue(flight_id, time.time_ns())
        stale = self.memory.follow_up(flight_id, start_ns)
        if stale is not None:
            log.info("change of %s queued again: the map before it (%s) was remade", stale.id, flight_id,
                     extra={"event": "change.requeued", "fields": {"flight": stale.id, "previous_flight": flight_id}})
            self._enqueue(stale.id, time.time_ns())

    def _enqueue(self, flight_id: str, map_published_ns: int) -> None:
        with self._cond:
            if all(fid != flight_id for fid, _ in self._queue):
                self._queue.append((flight_id, map_published_ns))
            self._cond.notify()

    def _run(self) -> None:
        while not self._stop.is_set():
            with self._cond:
                while not self._queue and not self._stop.is_set():
                    self._cond.wait(1.0)
                if self._stop.is_set():
                    return
                flight_id, published_ns = self._queue.popleft()
            try:
                self._change(flight_id, published_ns)
            except Exception:  # noqa: BLE001 - a full disk, say: the thread must live on
                log.exception("change for %s could not be run", flight_id)
            self.current = None

    def _change(self, flight_id: str, published_ns: int) -> None:
        prev = self.memory.previous(flight_id)
        if prev is None:  # it left the history, or the map before it did, since it was queued
            self.memory.set_change(flight_id, "none")
            return
        new_dir = self.memory.flights_dir / flight_id
        out = new_dir / CHANGE_DIR
        try:
            self._run_and_record(flight_id, prev, new_dir, out, published_ns)
        except OSError as e:  # a full disk, a folder in the way: the change fails, said, not pending for ever
            self._failed(flight_id, prev.id, "failed", f"change step: cannot write {out}: {e.strerror or e}", "failed")

    def _run_and_record(self, flight_id: str, prev: SiteFlight, new_dir: Path, out: Path, published_ns: int) -> None:
        """Run the child into an empty `out` and record its end: done, refused or failed."""
        shutil.rmtree(out, ignore_errors=True)  # a rerun starts as a first run did
        out.mkdir(parents=True, exist_ok=True)
        self.current = flight_id
        self.bus.publish(FlightChangeStarted(flight=flight_id, previous_flight=prev.id))
        rc, refused, tail, fired = self._run_child(prev, new_dir, out)
        if self._stop.is_set():
            log.info("change for %s stopped with the daemon; it runs again at the next start", flight_id)
            return
        if rc == 0 and (out / "change.json").is_file():
            self._done(flight_id, prev.id, out, published_ns)
        elif rc == 1 and refused is not None:
            reason = str(refused.get("reason") or "the maps cannot be compared")
            write_text(out / REFUSED_FILE, json.dumps({"code": str(refused.get("code") or "change_failed"),
                                                       "reason": reason, "previous_flight": prev.id}) + "\n")
            self._failed(flight_id, prev.id, "not_comparable", reason, "refused")
        else:
            why = f"timed out after {self.timeout_s:.0f} s" if fired else \
                f"exited with {rc}" + (f": {' | '.join(tail[-3:])}" if tail else "")
            self._failed(flight_id, prev.id, "failed", f"change step {why}", "failed")

    def _run_child(self, prev: SiteFlight, new_dir: Path, out: Path) -> tuple[int, dict | None, list[str], bool]:
        """The child run to its end: (rc, its refusal or None, its stderr's last lines, timed out)."""
        try:
            child = spawn_low_priority(self.command(Path(prev.dir), new_dir, out, self.preset),
                                       stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        except (OSError, subprocess.SubprocessError) as e:
            return -1, None, [f"cannot start: {e}"], False
        self._child = child
        if self._stop.is_set():
            signal_group(child, signal.SIGTERM)
        watchdog = ChildWatchdog(child, self.timeout_s, self.kill_grace_s)
        tail: list[str] = []
        err = threading.Thread(target=_drain, args=(child.stderr, tail, new_dir.name), daemon=True)
        err.start()
        refused = None
        for p in json_messages(child.stdout):
            if isinstance(p.get("refused"), dict):
                refused = p["refused"]
        rc = child.wait()
        watchdog.cancel()
        err.join(2)
        self._child = None
        return rc, refused, tail, watchdog.fired

    def _done(self, flight_id: str, previous: str, out: Path, published_ns: int) -> None:
        change = change_on_disk(out.parent.parent, flight_id, previous) or {}
        after = round((time.time_ns() - published_ns) / 1e9, 2)
        self.memory.set_change(flight_id, "done")
        self.bus.publish(FlightChangeDone(flight=flight_id, previous_flight=previous, change_after_map_s=after,
                                          **change_headline(change), change={**change, "change_after_map_s": after}))

    def _failed(self, flight_id: str, previous: str, code: str, reason: str, state: str) -> None:
        try:
            self.memory.set_change(flight_id, state)
        except OSError as e:  # the site memory on the same full disk: still say the change failed
            log.error("change state of %s not saved (%s): %s", flight_id, state, e)
        self.bus.publish(FlightChangeFailed(flight=flight_id, previous_flight=previous, code=code, reason=reason))


def _drain(stream, tail: list[str], flight_id: str) -> None:
    for line in stream:
        text = line.rstrip()
        tail.append(text)
        del tail[:-20]
        if text:
            log.log(child_line_level(text), text, extra={"event": "change.output", "fields": {"flight": flight_id}})


def _mtime_ns(path: Path) -> int | None:
    try:
        return path.stat().st_mtime_ns
    except OSError:
        return None
