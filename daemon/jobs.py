"""Post-flight processing as durable jobs, each in a lower-priority child process.

A flight whose record is written is processed by the pipeline (`slopemap.pipeline.process_record`)
in a child process at nice 10 and idle I/O priority, so recording never starves, and a crash in
pycolmap fails the job, not the daemon. The job state lives in the store: a daemon restarted mid-job
runs it again, and the pipeline skips every stage whose outputs already exist. Each attempt is counted
in the store before it starts, so one that takes the daemon down with it (out of memory, a power cut)
still counts: after `max_attempts` crashed or timed-out attempts the flight is failed, with the
reason. An attempt runs at most `timeout_s(photos)`; then the child is terminated, then killed. Progress comes back as
JSON lines on the child's stdout and goes out as `FlightProgress` events on the bus. The jobs listen
to the same bus: a `FlightRecorded` event wakes them.
"""

from __future__ import annotations

import json
import logging
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Callable

from ..core.atomic import is_temporary
from ..core.child_messages import json_messages
from ..pipeline.report import operator_summary
from .lifecycle import (PENDING_STATES, REPROCESSABLE_STATES, Event, EventBus, FlightDegraded, FlightDone, FlightFailed,
                        FlightProcessing, FlightProgress, FlightRecorded, FlightRetry, FlightState,
                        IllegalTransition, degraded_reasons)
from .logs import child_line_level
from .store import Store

log = logging.getLogger(__name__)

REPROCESS_REASON = "reprocess requested"
JOB_ERROR_PAUSE_S = 5.0
"""How long the jobs thread waits after a job could not be run at all (the database unwritable)."""


CHILD_NICE = 10
"""How much lower than the daemon the pipeline's children run (recording never waits for the CPU)."""
CHILD_OOM_SCORE_ADJ = 500
"""The children's `oom_score_adj`: out of memory, the kernel kills a child before the recorder."""

_refusals_reported: set[str] = set()


def low_priority(cmd: list[str]) -> list[str]:
    """`cmd` in the idle I/O class (the recorder's fsyncs go first). `ionice -t` runs `cmd` even when
    the class cannot be set (a system call filter refusing `ioprio_set`): I/O priority is a nicety."""
    return ["ionice", "-t", "-c", "3", *cmd] if shutil.which("ionice") else cmd


def lower_priority() -> None:
    """preexec_fn of the pipeline's children: nice +10 and a raised `oom_score_adj`; never raises.

    Why in the child, between fork and exec, and not from the parent with `os.setpriority(pid)`:
    nice is per thread, and the child starts threads (OpenBLAS, pycolmap) that a late call from the
    parent would miss. Why it swallows every `OSError`: a preexec_fn that raises makes `Popen` raise
    `SubprocessError`, and a sandbox that refuses `setpriority` (systemd's `~@resources`) would fail
    the job, not just its priority. It makes plain system calls only, no logging and no locks (a
    preexec_fn runs in a forked copy of a threaded daemon); the parent checks afterwards what took
    effect (`check_lowered`) and says so once."""
    try:
        os.nice(CHILD_NICE)
    except OSError:
        pass
    try:
        fd = os.open("/proc/self/oom_score_adj", os.O_WRONLY)
        try:
            os.write(fd, str(CHILD_OOM_SCORE_ADJ).encode())
        finally:
            os.close(fd)
    except OSError:
        pass


def check_lowered(pid: int, parent_nice: int) -> list[str]:
    """What `lower_priority` could not do for the child `pid`; the first time each, one warning."""
    refused = []
    try:
        if os.getpriority(os.PRIO_PROCESS, pid) < min(parent_nice + CHILD_NICE, 19):
            refused.append("nice")
        if int(Path(f"/proc/{pid}/oom_score_adj").read_text()) < CHILD_OOM_SCORE_ADJ:
            refused.append("oom_score_adj")
    except (OSError, ValueError):
        return []  # the child is gone already: nothing to lower
    for what in refused:
        if what not in _refusals_reported:
            _refusals_reported.add(what)
            log.warning("could not lower the pipeline's %s (refused by the system; a system call filter "
                        "without setpriority?): it runs at the daemon's; said once", what)
    return refused


def spawn_low_priority(cmd: list[str], **popen_kw) -> subprocess.Popen:
    """`Popen(cmd)` for the pipeline and the feature worker: idle I/O, nice +10, first to go when
    memory runs out; a refused priority change is reported once and the child runs regardless."""
    parent_nice = os.getpriority(os.PRIO_PROCESS, 0)
    # Its own session: a Ctrl-C meant for the daemon must not kill the child (which would count as a
    # crashed attempt), and a kill reaches the child's own workers through its process group.
    proc = subprocess.Popen(low_priority(cmd), preexec_fn=lower_priority, start_new_session=True, **popen_kw)
    check_lowered(proc.pid, parent_nice)
    return proc


def signal_group(child: subprocess.Popen, sig: int) -> None:
    """`sig` to the child and every process it started (its session's process group)."""
    try:
        os.killpg(child.pid, sig)
    except ProcessLookupError:
        pass


def child_command(record: Path, out_dir: Path, conf: str, batch: bool = False) -> list[str]:
    """The pipeline child; `batch` (a reprocess): the in-flight model is not resumed."""
    return [sys.executable, "-m", "slopemap.daemon.pipeline_child", str(record), str(out_dir), conf] + \
        (["batch"] if batch else [])


class PipelineJobs:
    """The job worker; a bus listener (a recorded flight wakes it).

    `before_process(flight_id)` is a hand-over, not an event: it runs, and must return, before the
    flight's pipeline starts (the feature warmer stops describing that flight's photos)."""

    def __init__(self, store: Store, flights_dir: Path, *, bus: EventBus, conf: str = "fast",
                 before_process: Callable[[str], object] | None = None, max_attempts: int = 3,
                 timeout_s: Callable[[int], float] = lambda photos: 1800.0 + 20.0 * photos,
                 kill_grace_s: float = 10.0):
        """`timeout_s(photos)`: how long one attempt may run (`PipelineConfig.timeout_s`)."""
        self.store = store
        self.max_attempts = max_attempts
        self._timeout_s = timeout_s
        self.kill_grace_s = kill_grace_s
        self.flights_dir = flights_dir
        self.bus = bus
        self.conf = conf
        self._before_process = before_process
        self._wake = threading.Event()
        self._stop = threading.Event()
        self._child: subprocess.Popen | None = None
        self._marks: dict[str, int] = {}
        """Wall-clock times (ns) of the running job's steps (`TIMELINE_MARKS`)."""
        self._thread = threading.Thread(target=self._run, name="pipeline-jobs", daemon=True)
        self.current: str | None = None
        self.after_finish: Callable[[str, FlightState, int | None], object] | None = None
        """Told of each flight whose processing ended (id, state, start time), after its result is
        published: the site memory and the change step (`change_jobs.ChangeJobs.attach`)."""

    def start(self) -> None:
        self._thread.start()

    def stop(self, timeout: float = 15.0) -> None:
        """Stop the running job (it stays "processing" and runs again at the next start)."""
        self._stop.set()
        self._wake.set()
        child = self._child
        if child is not None and child.poll() is None:
            signal_group(child, signal.SIGTERM)
            try:  # a hung child ignores SIGTERM: it must not outlive the daemon
                child.wait(min(timeout, self.kill_grace_s))
            except subprocess.TimeoutExpired:
                signal_group(child, signal.SIGKILL)
        self._thread.join(timeout)

    @property
    def alive(self) -> bool:
        return self._thread.is_alive()

    def wake(self) -> None:
        self._wake.set()

    def on_event(self, event: Event) -> None:
        if isinstance(event, FlightRecorded):
            self.wake()

    def requeue(self, flight_id: str) -> bool:
        """Process a flight again (the reprocess command): only a finished or failed one."""
        row = self.store.flight(flight_id)
        if row is None or row.state not in REPROCESSABLE_STATES \
                or not (self.flights_dir / flight_id / "flight.mcap").exists():
            return False
        try:
            self.store.queue_again(flight_id, REPROCESS_REASON)
        except IllegalTransition:  # it moved on since we looked
            return False
        self.wake()
        return True

    def _run(self) -> None:
        while not self._stop.is_set():
            # Oldest first, but a flight whose attempts crashed goes after those that have not.
            pending = sorted(self.store.flights(PENDING_STATES), key=lambda f: (f.attempts, f.start_ns))
            if not pending:
                self._wake.wait(1.0)
                self._wake.clear()
                continue
            try:
                self._process(pending[0].id)
            except Exception:  # noqa: BLE001 - e.g. the database on a full disk: the thread must live on
                log.exception("pipeline job for %s could not be run; trying again in %.0f s",
                              pending[0].id, JOB_ERROR_PAUSE_S)
                self.current = None
                self._stop.wait(JOB_ERROR_PAUSE_S)

    def _process(self, flight_id: str) -> None:
        out = self.flights_dir / flight_id
        self.current = flight_id
        before = self.store.flight(flight_id)
        reprocess = before is not None and before.reason == REPROCESS_REASON
        if before is not None and before.state == FlightState.PROCESSING and before.attempts >= self.max_attempts:
            # Found in `processing` at start-up: the daemon died during every attempt (OOM, power, watchdog).
            self.current = None
            self._finish(flight_id, FlightState.FAILED, f"processing never finished in {before.attempts} attempts: "
                         "the daemon was killed during each (out of memory, power cut or watchdog?)", {})
            return
        if self._before_process is not None:
            try:
                self._before_process(flight_id)
            except Exception:  # noqa: BLE001
                log.exception("before-process hook failed for %s", flight_id)
        if self._stop.is_set():  # told to stop while the hook ran: no child may start now
            self.current = None
            return
        attempt = self.store.start_attempt(flight_id)
        self.bus.publish(FlightProcessing(flight=flight_id, conf=self.conf))
        t0 = time.monotonic()
        self._marks = {"child_started": time.time_ns()}
        try:
            self._child = spawn_low_priority(child_command(out / "flight.mcap", out, self.conf, batch=reprocess),
                                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        except (OSError, subprocess.SubprocessError) as e:
            self._finish(flight_id, FlightState.FAILED, f"cannot start the pipeline: {e}", {})
            return
        if self._stop.is_set():  # stop() ran while the child was being started and could not see it
            signal_group(self._child, signal.SIGTERM)
        photos = photo_count(out)
        watchdog = ChildWatchdog(self._child, self._timeout_s(photos), self.kill_grace_s)
        rc, stderr_tail = self._follow_child(flight_id)
        watchdog.cancel()
        self.current = None
        if self._stop.is_set():
            self.store.uncount_attempt(flight_id)  # a clean stop is no crashed attempt
            log.info("pipeline for %s stopped with the daemon; it runs again at the next start", flight_id)
            return
        if watchdog.fired:
            reason = f"pipeline timed out after {watchdog.timeout_s:.0f} s ({photos} photos) and was killed"
            self._retry_or_fail(flight_id, attempt, reason, round(time.monotonic() - t0, 1))
            return
        self._conclude(flight_id, attempt, rc, stderr_tail, t0,
                       before.end_ns if before is not None and not reprocess else None)

    def _conclude(self, flight_id: str, attempt: int, rc: int, stderr_tail: list[str], t0: float,
                  end_ns: int | None) -> None:
        """A child that exited by itself: done, crashed (a signal: retried) or failed (its report says why)."""
        report = self._read_report(self.flights_dir / flight_id)
        seconds = round(time.monotonic() - t0, 1)
        if rc == 0 and report.get("status") in ("ok", "degraded"):
            extra = {"processing_s": seconds}
            if end_ns:
                # The figure a crew waits on: landing (disarm) to the corrected map.
                extra["after_disarm_s"] = round((time.time_ns() - end_ns) / 1e9, 1)
                extra["timeline"] = after_landing_timeline(end_ns, {
                    "last_photo": self._last_photo_ns(flight_id), "record_written": _mtime_ns(
                        self.flights_dir / flight_id / "flight.mcap"), **self._marks, "published": time.time_ns()})
            degraded = report.get("status") == "degraded"
            self._finish(flight_id, FlightState.DEGRADED if degraded else FlightState.DONE, "", {**report, **extra})
            return
        if rc < 0:
            reason = f"pipeline crashed (signal {-rc}); last output: {' | '.join(stderr_tail[-3:])}"
            self._retry_or_fail(flight_id, attempt, reason, seconds, report)
            return
        failure = report.get("failure") or {}
        reason = failure.get("reason") or failure.get("message") or f"pipeline exited with {rc}: " + \
            " | ".join(stderr_tail[-3:])
        self._finish(flight_id, FlightState.FAILED, reason, {**report, "processing_s": seconds})

    def _retry_or_fail(self, flight_id: str, attempt: int, reason: str, seconds: float,
                       report: dict | None = None) -> None:
        """A crashed or hung attempt: queued again (after the flights that have not crashed) until
        `max_attempts`, then failed with the reason."""
        if attempt >= self.max_attempts:
            self._finish(flight_id, FlightState.FAILED, f"{reason} (attempt {attempt} of {self.max_attempts}; given up)",
                         {**(report or {}), "processing_s": seconds})
            return
        self.store.set_flight_state(flight_id, FlightState.QUEUED, f"attempt {attempt} failed: {reason}")
        self.bus.publish(FlightRetry(flight=flight_id, attempt=attempt, max_attempts=self.max_attempts, reason=reason))
        self.wake()

    def _follow_child(self, flight_id: str) -> tuple[int, list[str]]:
        """Progress lines to events (at most twice a second) until the child exits: (rc, stderr tail)."""
        child = self._child
        stderr_tail: list[str] = []
        err_thread = threading.Thread(target=self._drain, args=(child.stderr, stderr_tail, flight_id), daemon=True)
        err_thread.start()
        last = 0.0
        for p in json_messages(child.stdout):
            self._marks.setdefault("child_first_stage", time.time_ns())
            now = time.monotonic()
            if now - last >= 0.5 or p.get("frac", 0) >= 1.0:
                last = now
                self.bus.publish(FlightProgress(flight=flight_id, stage=p.get("stage", ""),
                                                percent=round(100 * float(p.get("frac", 0)), 1),
                                                message=p.get("msg", "")))
        rc = child.wait()
        self._marks["child_done"] = time.time_ns()
        err_thread.join(2)
        self._child = None
        return rc, stderr_tail

    def _last_photo_ns(self, flight_id: str) -> int | None:
        """When the flight's last photo was written (its file's mtime), or None without photos."""
        times = [_mtime_ns(Path(c.local_path)) for c in self.store.captures(flight_id)
                 if c.status == "done" and c.local_path]
        return max((t for t in times if t is not None), default=None)

    @staticmethod
    def _drain(stream, tail: list[str], flight_id: str = "") -> None:
        """The child's stderr (COLMAP's warnings, Python's): each line logged at its own level, the last 20 kept."""
        for line in stream:
            text = line.rstrip()
            tail.append(text)
            del tail[:-20]
            if text:
                log.log(child_line_level(text), text, extra={"event": "pipeline.output", "fields": {"flight": flight_id}})

    @staticmethod
    def _read_report(out: Path) -> dict:
        try:
            return json.loads((out / "report.json").read_text())
        except (OSError, ValueError):
            return {}

    def _finish(self, flight_id: str, state: FlightState, reason: str, report: dict) -> None:
        self._publish_end(flight_id, state, reason, report)
        if self.after_finish is not None:  # after the publish: the map never waits on what follows it
            row = self.store.flight(flight_id)
            try:
                self.after_finish(flight_id, state, row.start_ns if row is not None else None)
            except Exception:  # noqa: BLE001 - the site memory's disk full: the map is out regardless
                log.exception("after-finish hook failed for %s", flight_id)

    def _publish_end(self, flight_id: str, state: FlightState, reason: str, report: dict) -> None:
        if state == FlightState.DEGRADED:
            degraded, missing = degradation(report)
            self.store.set_flight_state(flight_id, state, "; ".join(degraded_reasons(degraded)))
            self.bus.publish(FlightDegraded(flight=flight_id, summary=summarise(report), degraded=degraded,
                                            missing=missing))
            return
        self.store.set_flight_state(flight_id, state, reason)
        if state == FlightState.DONE:
            self.bus.publish(FlightDone(flight=flight_id, summary=summarise(report)))
        else:
            self.bus.publish(FlightFailed(flight=flight_id, reason=reason, summary=summarise(report)))


def photo_count(out: Path) -> int:
    """Photos of a flight on disk (what its processing time scales with)."""
    try:
        return sum(1 for p in (out / "photos").iterdir() if p.is_file() and not is_temporary(p.name))
    except OSError:
        return 0


class ChildWatchdog:
    """Kills a child that runs past `timeout_s`: SIGTERM, then SIGKILL after `grace_s`.

    A hung pycolmap would otherwise hold the one job slot for ever and every later flight behind it."""

    def __init__(self, child: subprocess.Popen, timeout_s: float, grace_s: float):
        self.child, self.timeout_s, self.grace_s = child, timeout_s, grace_s
        self.fired = False
        self._timer = threading.Timer(timeout_s, self._fire)
        self._timer.daemon = True
        self._timer.start()

    def cancel(self) -> None:
        self._timer.cancel()

    def _fire(self) -> None:
        if self.child.poll() is not None:
            return
        self.fired = True
        log.warning("pipeline child %d ran past %.0f s: terminating it", self.child.pid, self.timeout_s)
        signal_group(self.child, signal.SIGTERM)
        try:
            self.child.wait(self.grace_s)
        except subprocess.TimeoutExpired:
            log.warning("pipeline child %d ignored SIGTERM for %.0f s: killing it", self.child.pid, self.grace_s)
            signal_group(self.child, signal.SIGKILL)


def degradation(report: dict) -> tuple[list[dict], list[str]]:
    """A degraded report's reasons (``[{code, reason, ...}]``, entries that are not objects dropped)
    and every photo any of them lists as ``missing``, in order, once."""
    raw = report.get("degraded")
    degraded = [d for d in raw if isinstance(d, dict)] if isinstance(raw, list) else []
    if not degraded:
        degraded = [{"code": "unspecified", "reason": "the pipeline said degraded without a reason"}]
    missing: list[str] = []
    for d in degraded:
        names = d.get("missing")
        for name in names if isinstance(names, list) else ():
            if str(name) not in missing:
                missing.append(str(name))
    return degraded, missing


def summarise(report: dict) -> dict:
    """The few figures an operator wants first, from a pipeline report (missing ones left out), and
    the daemon's after-landing `timeline` when the job measured one."""
    out = operator_summary(report)
    if isinstance(report.get("timeline"), dict):
        out["timeline"] = report["timeline"]
    return out


TIMELINE_MARKS = ("last_photo", "record_written", "child_started", "child_first_stage", "child_done", "published")
"""The after-landing steps a job times (`after_landing_timeline`), in the order they happen."""


def after_landing_timeline(disarm_ns: int, marks: dict[str, int | None]) -> dict[str, float]:
    """Seconds from the disarm to each step of `TIMELINE_MARKS` (``<mark>_s``; a step not measured is
    left out): where the crew's wait for the map goes (the photos, the record, the child's start and
    imports, the pipeline, the publish). A photo downloaded in the air gives a negative figure."""
    return {f"{k}_s": round((marks[k] - disarm_ns) / 1e9, 2) for k in TIMELINE_MARKS
            if isinstance(marks.get(k), int)}


def _mtime_ns(path: Path) -> int | None:
    try:
        return path.stat().st_mtime_ns
    except OSError:
        return None
