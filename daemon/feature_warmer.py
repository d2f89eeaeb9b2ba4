"""Photos described while the UAV is still flying, so the map is ready sooner after it lands.

Photos come down over MAVLink FTP one by one during the flight; describing one (SIFT) takes about a
second of one core. Left to the pipeline, the 81 photos of a survey cost most of a minute after the
landing. Here each downloaded photo's path goes to a child process (`python -m
slopemap.pipeline.features`, nice 10, idle I/O class) that writes its features into the flight's
feature cache, ``flights/<id>/features/``; the pipeline later loads them from there. The cache is
keyed by the photo's bytes and the preset's settings, so nothing here can make the map wrong: a photo
the worker missed, or described with other settings, is simply described again by the pipeline.

With ``pipeline.inflight`` the child is the in-flight SfM worker instead (`python -m
slopemap.pipeline.inflight FLIGHT_DIR PRESET`): it is told the flight's camera and marker metadata
first (what the record will carry, so its camera prior is the pipeline's), then each photo with its
capture message and the machine's latest still attitude; it matches and maps as the photos arrive and
its ``{"preview": ...}`` lines become `FlightPreview` events. That worker runs the features-only
worker as its own child (the second core: features ahead while it matches and maps); stopping a
flight signals the worker's process group, so both end. The pipeline resumes its model only when
its settings and camera prior agree, so here too nothing can make the map wrong.

One child per flight, started at its first photo (with the photos already on disk, for a daemon
restarted mid-flight). When every photo is down (`ImagesComplete`) the in-flight worker is told so
(`{"complete": true}`) and runs the final refinement while the record is written. When the flight's
processing starts the child is stopped (the pipeline, with every core, describes whatever is left),
after up to `final_wait_s` for a refinement under way; a child that dies is reported once and not
restarted for that flight.
"""

from __future__ import annotations

import json
import logging
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path

from slopemap.core.child_messages import json_messages

from .jobs import signal_group, spawn_low_priority
from .lifecycle import (Event, EventBus, FeaturesPrepared, FeaturesUnavailable, FeaturesWorkerDied, FlightPreview,
                        ImagesComplete, PhotoDownloaded)

log = logging.getLogger(__name__)


def worker_command(cache_dir: Path, preset: str, inflight: bool = False) -> list[str]:
    """The features-only worker (the flight's cache folder), or the in-flight SfM worker (its folder)."""
    if inflight:
        return [sys.executable, "-m", "slopemap.pipeline.inflight", str(cache_dir.parent), preset]
    return [sys.executable, "-m", "slopemap.pipeline.features", str(cache_dir), preset]


def inflight_metadata(calibration: Path | None, marker_layout: Path | None, camera_json: str) -> dict:
    """The record's "camera" and "machine" metadata as the daemon will write them (`UavService`):
    the in-flight worker derives its camera prior and marker layout from these. A file it cannot read
    is left out here; the record then lacks it too, or has it and the pipeline's key check decides."""
    def text(p: Path | None) -> str | None:
        try:
            return p.read_text() if p is not None else None
        except OSError:
            return None

    return {"camera": {"information": camera_json or None, "calibration": text(calibration)},
            "machine": {"marker_layout_toml": text(marker_layout)}}


def capture_lookup(store) -> Callable[[str, Path], dict | None]:
    """`capture_of` for the warmer from the daemon's store: the capture message of a downloaded photo."""
    def capture_of(flight_id: str, path: Path) -> dict | None:
        for row in store.captures(flight_id):
            if row.capture is not None and row.local_path and Path(row.local_path) == Path(path):
                return {**row.capture.to_json_dict(), "file": Path(path).name}
        return None

    return capture_of


class _Worker:
    def __init__(self, flight_id: str, proc: subprocess.Popen, bus: EventBus | None = None):
        self.flight_id = flight_id
        self.proc = proc
        self.bus = bus
        self.attitude: dict | None = None
        self.previews = 0
        self.sent = 0
        self.described = 0
        self.failed = 0
        self.seconds = 0.0
        self.refining = False
        """The in-flight worker started its final refinement (`{"refining": true}`)."""
        self.refined = False
        """It ended that refinement (`{"refined": ...}`)."""
        self.settled = threading.Event()
        """Set when the refinement ended, or when the worker's stdout closed (it exited): nothing more to wait for."""
        self.reader = threading.Thread(target=self._read, name=f"features-{flight_id}", daemon=True)
        self.reader.start()

    def _read(self) -> None:
        try:
            self._read_messages()
        finally:
            self.settled.set()

    def _read_messages(self) -> None:
        for msg in json_messages(self.proc.stdout):
            if isinstance(msg.get("preview"), dict):
                self.previews += 1
                if self.bus is not None:
                    self.bus.publish(FlightPreview(flight=self.flight_id, preview=msg["preview"]))
                continue
            if msg.get("refining") is True:
                self.refining = True
                continue
            if isinstance(msg.get("refined"), dict):
                self.refined = True
                self.settled.set()
                log.info("flight %s: the in-flight model is refined (%s photos, %s s)", self.flight_id,
                         msg["refined"].get("registered"), msg["refined"].get("seconds"))
                continue
            if not msg.get("photo"):
                continue  # the in-flight worker's "done" and "profile" lines
            if "error" in msg:
                self.failed += 1
                log.warning("features of %s: %s", msg.get("photo"), msg["error"])
            else:
                self.described += 1
                self.seconds += float(msg.get("seconds", 0.0))


class FeatureWarmer:
    """A bus listener: every `PhotoDownloaded` photo is handed to its flight's worker."""

    def __init__(self, flights_dir: Path, preset: str, *, bus: EventBus, inflight: bool = False,
                 context_of: Callable[[str], dict] | None = None,
                 capture_of: Callable[[str, Path], dict | None] | None = None,
                 attitude: Callable[[], dict | None] | None = None,
                 preview_every: int = 8, preview_min_period_s: float = 10.0, final_wait_s: float = 20.0):
        """`inflight`: run the in-flight SfM worker; then `context_of(flight)` gives the record's
        camera/machine metadata (`inflight_metadata`), `capture_of(flight, photo path)` each photo's
        capture message, `attitude()` the machine's latest still attitude (roll/pitch/yaw) or None."""
        self.flights_dir = flights_dir
        self.preset = preset
        self.bus = bus
        self.inflight = inflight
        self.context_of, self.capture_of, self.attitude = context_of, capture_of, attitude
        self.preview_every, self.preview_min_period_s = preview_every, preview_min_period_s
        self.final_wait_s = final_wait_s
        self._lock = threading.Lock()
        self._workers: dict[str, _Worker] = {}
        self._closed: set[str] = set()  # flights handed over to the pipeline, or whose worker died

    def on_event(self, event: Event) -> None:
        if isinstance(event, PhotoDownloaded) and event.path is not None:
            self.add(event.flight, event.path)
        elif isinstance(event, ImagesComplete):
            self.complete(event.flight)

    def complete(self, flight_id: str) -> None:
        """Every photo of the flight is down: the in-flight worker may run its final refinement while
        the flight record is written (`pipeline.inflight.Worker.complete`)."""
        if not self.inflight:
            return
        with self._lock:
            w = self._workers.get(flight_id)
            if w is None or w.proc.poll() is not None:
                return
            try:
                w.proc.stdin.write(json.dumps({"complete": True}) + "\n")
                w.proc.stdin.flush()
            except (BrokenPipeError, OSError):
                self._report_dead(w)

    def add(self, flight_id: str, photo: Path) -> None:
        """A photo of `flight_id` is complete on disk: have it described (never blocks for long)."""
        with self._lock:
            w = self._workers.get(flight_id)
            todo = [photo]
            if w is None and flight_id not in self._closed:
                w = self._start(flight_id)
                # Photos already down before this worker (a daemon restarted mid-flight) go first.
                todo = [p for p in sorted(photo.parent.iterdir()) if p.is_file() and p != photo
                        and not p.name.endswith((".part", ".part.json"))] + todo
            if w is None:
                return
            if w.proc.poll() is not None:
                self._report_dead(w)
                return
            try:
                w.proc.stdin.write(self._lines(w, flight_id, todo))
                w.proc.stdin.flush()
                w.sent += len(todo)
            except (BrokenPipeError, OSError):
                self._report_dead(w)

    def _lines(self, w: _Worker, flight_id: str, photos: list[Path]) -> str:
        """Photo paths (features-only), or JSON photo lines with captures and attitude (in-flight)."""
        if not self.inflight:
            return "".join(f"{p}\n" for p in photos)
        out = []
        att = self.attitude() if self.attitude is not None else None
        if att is not None and att != w.attitude:
            w.attitude = att
            out.append(json.dumps({"attitude": {k: float(att[k]) for k in ("roll_deg", "pitch_deg", "yaw_deg")}}))
        for p in photos:
            cap = self.capture_of(flight_id, p) if self.capture_of is not None else None
            out.append(json.dumps({"photo": str(p), "capture": cap or {}}))
        return "".join(line + "\n" for line in out)

    def _context_line(self, flight_id: str) -> str:
        meta = self.context_of(flight_id) if self.context_of is not None else {}
        return json.dumps({"context": {"flight": flight_id, "metadata": meta, "preview_every": self.preview_every,
                                       "preview_min_period_s": self.preview_min_period_s}}) + "\n"

    def _start(self, flight_id: str) -> _Worker | None:
        cache = self.flights_dir / flight_id / "features"
        try:
            proc = spawn_low_priority(worker_command(cache, self.preset, self.inflight), stdin=subprocess.PIPE,
                                      stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
            if self.inflight:
                proc.stdin.write(self._context_line(flight_id))
        except (OSError, subprocess.SubprocessError) as e:
            self._closed.add(flight_id)
            self.bus.publish(FeaturesUnavailable(flight=flight_id, reason=str(e)))
            return None
        w = _Worker(flight_id, proc, self.bus)
        self._workers[flight_id] = w
        log.info("describing the photos of flight %s as they arrive (pid %d)", flight_id, proc.pid)
        return w

    def _report_dead(self, w: _Worker) -> None:
        self._workers.pop(w.flight_id, None)
        self._closed.add(w.flight_id)
        self.bus.publish(FeaturesWorkerDied(flight=w.flight_id, returncode=w.proc.returncode, described=w.described))

    def stop_flight(self, flight_id: str, timeout: float = 5.0, wait_refinement: bool = True) -> dict | None:
        """Stop the flight's worker (its processing is about to start); what it did, or None.

        A worker in its final refinement is given up to `final_wait_s` to finish it: the pipeline would
        start with the same refinement, from the beginning."""
        with self._lock:
            w = self._workers.pop(flight_id, None)
            self._closed.add(flight_id)
        if w is None:
            return None
        if wait_refinement and w.refining and not w.settled.is_set():
            t0 = time.monotonic()
            w.settled.wait(self.final_wait_s)
            log.info("flight %s: %s the in-flight refinement for %.1f s", flight_id,
                     "waited on" if w.refined else "gave up on", time.monotonic() - t0)
        if w.proc.poll() is None:
            signal_group(w.proc, signal.SIGTERM)  # the in-flight worker and its features child
        try:
            w.proc.wait(timeout)
        except subprocess.TimeoutExpired:
            w.proc.kill()
            w.proc.wait()
        w.reader.join(2.0)
        try:
            w.proc.stdin.close()
        except OSError:
            pass
        event = FeaturesPrepared(flight=flight_id, photos_sent=w.sent, described=w.described, failed=w.failed,
                                 cpu_seconds=round(w.seconds, 1))
        self.bus.publish(event)
        return event.fields()

    def stop(self) -> None:
        for fid in list(self._workers):
            self.stop_flight(fid, timeout=2.0, wait_refinement=False)

    def status(self) -> dict:
        with self._lock:
            return {fid: {"sent": w.sent, "described": w.described} for fid, w in self._workers.items()}
