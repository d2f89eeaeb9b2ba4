"""A flight's lifecycle: its states, the transitions between them, its events, and the bus they travel on.

Three things live here and nowhere else:

- `FlightState`: the states a flight row in ``slopemap.db`` can be in (the same strings as stored, so
  an existing database still loads), and `TRANSITIONS`, the only changes allowed between them.
  `check_transition` is called by the store on every state change; an illegal one raises
  `IllegalTransition` (and is logged), it is never applied.
- The events: one frozen dataclass per kind, with typed fields. Every event has a dotted `name`
  (``flight.landed``, the ``event=`` of its log line and of its ``/events`` record), a `level`, the
  host time `t_ns` it happened at, and `fields()`, the key/value details written to the log, the
  recording and (for flight events) zenoh.
- `EventBus`: one in-process bus in python-can's Notifier/Listener shape. Components publish typed
  events; the log, the recorder's ``/events`` channel, the zenoh publisher, the pipeline jobs and the
  service's own bookkeeping listen.

Pure: no I/O beyond the log line of a listener that failed or of a refused transition.
"""

from __future__ import annotations

import dataclasses
import enum
import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar, Protocol, runtime_checkable

from slopemap.core.errors import SlopemapError

log = logging.getLogger("slopemap.daemon.lifecycle")


# -- states ---------------------------------------------------------------------------------------
class FlightState(enum.StrEnum):
    """Where a flight is, as stored in the ``flights`` table (the values are the stored strings).

    What a restarted daemon does in each state:

    - ``armed``, ``in_air``: the newest such flight is resumed (same id, its captures reloaded); a
      disarmed heartbeat then ends it as usual, and silence past ``mavlink.open_flight_timeout_s``
      closes it. Older open flights are closed as landed at the next one's start.
    - ``landed``: the photo retriever carries on downloading and re-requesting captures; the answers
      join the flight again.
    - ``images_complete``: the flight record is written again (the photos are all there). A record
      that cannot be written (disk full) leaves the flight here, retried with backoff: its
      recordings stay protected from retention.
    - ``recorded``, ``queued``: the pipeline job runs.
    - ``processing``: the attempt the daemon died in counts; the job runs again, finished stages
      skipped, until ``pipeline.max_attempts`` crashed attempts make it ``failed``.
    - ``done``, ``degraded``, ``failed``: nothing, until a reprocess request queues it again.
      ``degraded`` is a map that was made but falls short (no marker seen, too few photos
      registered): published with the pipeline's reasons and the missing photos.
    - ``no_photos``, ``ground_only``: final. The arming was recorded (its flight record kept) but is
      not a survey: it never left the ground (`flights.FlightTracker` says how that is decided), or
      no photo came of it. Never sent to the pipeline.
    """

    ARMED = "armed"
    IN_AIR = "in_air"
    LANDED = "landed"
    IMAGES_COMPLETE = "images_complete"
    RECORDED = "recorded"
    QUEUED = "queued"
    PROCESSING = "processing"
    DONE = "done"
    DEGRADED = "degraded"
    FAILED = "failed"
    NO_PHOTOS = "no_photos"
    GROUND_ONLY = "ground_only"


S = FlightState
TRANSITIONS: dict[FlightState, frozenset[FlightState]] = {
    S.ARMED: frozenset({S.ARMED, S.IN_AIR, S.LANDED}),
    S.IN_AIR: frozenset({S.IN_AIR, S.LANDED}),
    S.LANDED: frozenset({S.IMAGES_COMPLETE}),
    S.IMAGES_COMPLETE: frozenset({S.RECORDED, S.FAILED, S.NO_PHOTOS, S.GROUND_ONLY}),
    S.RECORDED: frozenset({S.PROCESSING}),
    S.QUEUED: frozenset({S.PROCESSING}),
    S.PROCESSING: frozenset({S.PROCESSING, S.QUEUED, S.DONE, S.DEGRADED, S.FAILED}),
    S.DONE: frozenset({S.QUEUED}),
    S.DEGRADED: frozenset({S.QUEUED}),
    S.FAILED: frozenset({S.QUEUED}),
    S.NO_PHOTOS: frozenset(),
    S.GROUND_ONLY: frozenset(),
}
"""From each state, the states a flight may move to. Staying put is allowed where a component
re-asserts the state it found (a link event while in the air, a job restarted mid-processing).
``processing`` → ``queued`` is a crashed or timed-out attempt waiting for its retry."""

OPEN_STATES = (S.ARMED, S.IN_AIR)
"""In the air (or about to be): resumed by a restarted daemon."""
COLLECTING_STATES = (S.ARMED, S.IN_AIR, S.LANDED)
"""Photos still being fetched."""
UNRECORDED_STATES = (S.ARMED, S.IN_AIR, S.LANDED, S.IMAGES_COMPLETE)
"""No flight record yet: the continuous recordings of its window are still needed."""
PENDING_STATES = (S.RECORDED, S.QUEUED, S.PROCESSING)
"""Waiting for (or in) the pipeline."""
REPROCESSABLE_STATES = (S.DONE, S.DEGRADED, S.FAILED)
"""Finished: may be queued again by a reprocess request."""
NOT_A_SURVEY_STATES = (S.NO_PHOTOS, S.GROUND_ONLY)
"""Recorded, final, never processed: an arming that was no survey."""
RETIRABLE_STATES = (S.DONE, S.DEGRADED, S.NO_PHOTOS, S.GROUND_ONLY)
"""Finished and published: the flight's folder is one retention may delete when the disk is full
(a failed flight's folder stays: someone has to look at it)."""
del S

GROUND_ONLY_REASON = "never left the ground"
NO_PHOTOS_REASON = "no photo was taken or retrieved"
"""How the reason of each begins, in the store and in the flight record (a database rebuilt from
``flights/`` finds the state again from it)."""


class IllegalTransition(SlopemapError):
    """A component tried to move a flight to a state it cannot reach from where it is."""

    def __init__(self, flight_id: str, old: FlightState, new: FlightState):
        self.flight_id, self.old, self.new = flight_id, old, new
        allowed = ", ".join(sorted(TRANSITIONS[old])) or "none"
        super().__init__(f"flight {flight_id}: {old} -> {new} is not a lifecycle transition (from {old}: {allowed})")


def check_transition(flight_id: str, old: str, new: str) -> FlightState:
    """The new state, checked against `TRANSITIONS`; raises (and logs) `IllegalTransition`."""
    old_state, new_state = FlightState(old), FlightState(new)
    if new_state not in TRANSITIONS[old_state]:
        err = IllegalTransition(flight_id, old_state, new_state)
        log.error("%s", err, extra={"event": "flight.illegal_transition",
                                    "fields": {"flight": flight_id, "from": str(old_state), "to": str(new_state)}})
        raise err
    return new_state


# -- events ---------------------------------------------------------------------------------------
@dataclass(frozen=True, kw_only=True)
class Event:
    """The base of every event: a dotted `name`, a `level`, and the host time it happened at."""

    name: ClassVar[str] = ""
    level: ClassVar[str] = "info"
    t_ns: int = field(default_factory=time.time_ns, compare=False)

    def fields(self) -> dict[str, Any]:
        """The details as written to the log and the recording: every field but `t_ns`, in order."""
        return {f.name: getattr(self, f.name) for f in dataclasses.fields(self)
                if f.name != "t_ns" and f.metadata.get("wire", True)}


def _local(default: Any = None) -> Any:
    """A field for the daemon's own use, left out of `fields()` (never logged, recorded or published)."""
    return field(default=default, compare=False, metadata={"wire": False})


@dataclass(frozen=True, kw_only=True)
class FlightEvent(Event):
    """An event about one flight; `flight` is its id ("" when no flight was open)."""

    flight: str


# The flight in the air (from the flight tracker).
@dataclass(frozen=True, kw_only=True)
class FlightStarted(FlightEvent):
    name = "flight.started"
    system_id: int


@dataclass(frozen=True, kw_only=True)
class FlightAirborne(FlightEvent):
    name = "flight.airborne"
    system_id: int


@dataclass(frozen=True, kw_only=True)
class FlightLanded(FlightEvent):
    name = "flight.landed"
    system_id: int
    duration_s: float
    photos: int
    expected: int
    link_losses: int


@dataclass(frozen=True, kw_only=True)
class FlightResumed(FlightEvent):
    name = "flight.resumed"
    level = "warning"
    photos: int


@dataclass(frozen=True, kw_only=True)
class FlightLinkLost(FlightEvent):
    name = "flight.link_lost"
    level = "warning"
    silent_s: float


@dataclass(frozen=True, kw_only=True)
class FlightLinkRegained(FlightEvent):
    name = "flight.link_regained"
    armed: bool


# Photos (from the UAV service and the photo retriever).
@dataclass(frozen=True, kw_only=True)
class PhotoCaptured(FlightEvent):
    name = "photo.captured"
    image_index: int
    file_url: str
    photos: int
    """Captures of the flight seen so far."""


@dataclass(frozen=True, kw_only=True)
class PhotoCaptureRequested(FlightEvent):
    name = "photo.capture_requested"
    image_index: int
    request: int


@dataclass(frozen=True, kw_only=True)
class PhotoDownloaded(FlightEvent):
    name = "photo.downloaded"
    image_index: int
    size: int
    seconds: float
    done: int
    total: int
    path: Path | None = _local()
    """Where the verified photo is (for the feature warmer)."""

    def fields(self) -> dict[str, Any]:
        return {"flight": self.flight, "image_index": self.image_index, "bytes": self.size,
                "seconds": self.seconds, "done": self.done, "total": self.total}


@dataclass(frozen=True, kw_only=True)
class PhotoRetry(FlightEvent):
    name = "photo.retry"
    level = "warning"
    image_index: int
    attempt: int
    reason: str


@dataclass(frozen=True, kw_only=True)
class PhotoFailed(FlightEvent):
    """Given up: after `attempt` downloads, or (attempt None) because the capture message never came."""

    name = "photo.failed"
    level = "error"
    image_index: int
    attempt: int | None = None
    reason: str

    def fields(self) -> dict[str, Any]:
        out = super().fields()
        if self.attempt is None:
            del out["attempt"]
        return out


@dataclass(frozen=True, kw_only=True)
class PhotoNotTaken(FlightEvent):
    """An index the camera's numbering or count implied, never answered after `requests` re-requests
    (or announced as a failed shot): the camera took no photo there. Not a failure: cameras count
    from 0 or 1, and some count failed shots."""

    name = "photo.not_taken"
    image_index: int
    requests: int
    reason: str


@dataclass(frozen=True, kw_only=True)
class PhotoWaitingForSpace(FlightEvent):
    """A download stopped by a full disk: not an attempt, the photo stays pending. Retention runs at
    once; the download is tried again after `retry_in_s` (growing while the disk stays full)."""

    name = "photo.waiting_for_space"
    level = "warning"
    image_index: int
    free_mib: float
    retry_in_s: float
    reason: str


@dataclass(frozen=True, kw_only=True)
class ImagesComplete(FlightEvent):
    name = "flight.images_complete"
    photos: int
    failed: int
    not_taken: int = 0
    """Indexes the camera never took a photo at (`PhotoNotTaken`); left out of the fields when 0."""

    def fields(self) -> dict[str, Any]:
        out = super().fields()
        if not self.not_taken:
            del out["not_taken"]
        return out

    @property
    def level(self) -> str:  # type: ignore[override]
        return "warning" if self.failed else "info"


# The flight record and the pipeline.
@dataclass(frozen=True, kw_only=True)
class FlightRecorded(FlightEvent):
    name = "flight.recorded"
    path: Path
    photos: int
    messages: int

    def fields(self) -> dict[str, Any]:
        return {**super().fields(), "path": str(self.path)}


@dataclass(frozen=True, kw_only=True)
class FlightRecordRetry(FlightEvent):
    """The flight record could not be written; the flight stays ``images_complete`` (so retention
    keeps the recordings it is made from) and the record is tried again after `retry_in_s`."""

    name = "flight.record_retry"
    level = "warning"
    attempt: int
    retry_in_s: float
    reason: str


@dataclass(frozen=True, kw_only=True)
class FlightProcessing(FlightEvent):
    name = "flight.processing"
    conf: str


@dataclass(frozen=True, kw_only=True)
class FlightRetry(FlightEvent):
    """A processing attempt crashed or timed out; the flight is queued for attempt `attempt` + 1."""

    name = "flight.retry"
    level = "warning"
    attempt: int
    max_attempts: int
    reason: str


@dataclass(frozen=True, kw_only=True)
class FlightProgress(FlightEvent):
    name = "flight.progress"
    stage: str
    percent: float
    message: str


@dataclass(frozen=True, kw_only=True)
class FlightDone(FlightEvent):
    name = "flight.done"
    summary: dict[str, Any]
    """The pipeline report's headline figures (`jobs.summarise`), flattened into the fields."""

    def fields(self) -> dict[str, Any]:
        return {"flight": self.flight, **self.summary}


@dataclass(frozen=True, kw_only=True)
class FlightDegraded(FlightEvent):
    """A map was made but falls short; `degraded` is the pipeline's list of ``{code, reason, ...}``
    and `missing` the photos that are not in the map. Info, not an error: the map is usable, labelled."""

    name = "flight.degraded"
    summary: dict[str, Any]
    degraded: list[dict[str, Any]]
    missing: list[str]

    def fields(self) -> dict[str, Any]:
        return {"flight": self.flight, **self.summary, "reasons": "; ".join(degraded_reasons(self.degraded)),
                "missing": len(self.missing)}


def degraded_reasons(degraded: list[dict[str, Any]]) -> list[str]:
    """``code: reason`` of each entry of a report's ``degraded`` list, for a person."""
    return [f"{d.get('code', '?')}: {d.get('reason', '')}".rstrip(": ") for d in degraded]


@dataclass(frozen=True, kw_only=True)
class FlightNoPhotos(FlightEvent):
    """Armed and flown, but no photo came of it: recorded, not processed (not a failure)."""

    name = "flight.no_photos"
    path: Path
    reason: str

    def fields(self) -> dict[str, Any]:
        return {**super().fields(), "path": str(self.path)}


@dataclass(frozen=True, kw_only=True)
class FlightGroundOnly(FlightEvent):
    """Armed, never left the ground: recorded, not processed (not a failure)."""

    name = "flight.ground_only"
    path: Path
    photos: int
    reason: str

    def fields(self) -> dict[str, Any]:
        return {**super().fields(), "path": str(self.path)}


@dataclass(frozen=True, kw_only=True)
class FlightFailed(FlightEvent):
    name = "flight.failed"
    level = "error"
    reason: str
    summary: dict[str, Any] | None = _local()
    """Set when processing failed: the report's figures, published as the flight's result."""


# Feature warming (photos described during the flight).
@dataclass(frozen=True, kw_only=True)
class FeaturesUnavailable(FlightEvent):
    name = "features.unavailable"
    level = "warning"
    reason: str


@dataclass(frozen=True, kw_only=True)
class FeaturesWorkerDied(FlightEvent):
    name = "features.worker_died"
    level = "warning"
    returncode: int | None
    described: int
    note: str = "the pipeline describes the remaining photos itself"


@dataclass(frozen=True, kw_only=True)
class FeaturesPrepared(FlightEvent):
    name = "features.prepared"
    photos_sent: int
    described: int
    failed: int
    cpu_seconds: float


@dataclass(frozen=True, kw_only=True)
class FlightPreview(FlightEvent):
    """The in-flight map so far (`pipeline.inflight`): published every few photos while the UAV flies.

    `preview` is the worker's preview dict, schema ``slopemap.preview/1`` (docs/architecture.md 5.4):
    photos received/described/matched/registered, points, markers seen, scale and slope once the
    markers are seen, and a subsampled cloud. The cloud stays off the log line."""

    name = "flight.preview"
    level = "info"
    preview: dict[str, Any]

    def fields(self) -> dict[str, Any]:
        p = self.preview
        return {"flight": self.flight, **{k: p.get(k) for k in ("photos_received", "registered", "points",
                                                                "markers_seen") if k in p}}


# The change between a flight and the site's accepted flight before it (daemon/change_jobs.py).
@dataclass(frozen=True, kw_only=True)
class FlightChangeStarted(FlightEvent):
    """The change of `flight` against `previous_flight` (the site's accepted map before it) started,
    after `flight`'s own map was published."""

    name = "flight.change_started"
    previous_flight: str


@dataclass(frozen=True, kw_only=True)
class FlightChangeDone(FlightEvent):
    """The change is written (``flights/<id>/change/``): its headline figures (`change_headline`) as
    fields; `change` is the whole ``change.json`` (regions and alignment), for the publisher only.
    `change_after_map_s`: seconds from the flight's map being published to this."""

    name = "flight.change_done"
    previous_flight: str
    cut_m3: float | None
    fill_m3: float | None
    net_m3: float | None
    regions: int
    machine_shift_m: float | None
    machine_turn_deg: float | None
    alignment: str
    alignment_rms_m: float | None
    change_after_map_s: float
    change: dict[str, Any] | None = _local()


@dataclass(frozen=True, kw_only=True)
class FlightChangeFailed(FlightEvent):
    """No change for `flight`: `code` "not_comparable" (the pipeline refused: not aligned, no
    overlap, not a map; `reason` says which) or "failed" (the step itself crashed or timed out)."""

    name = "flight.change_failed"
    level = "warning"
    previous_flight: str
    code: str
    reason: str


# Configuration a flight record wanted but could not read.
@dataclass(frozen=True, kw_only=True)
class CameraCalibrationUnreadable(Event):
    name = "flight.camera_calibration_unreadable"
    level = "error"
    path: str
    reason: str


@dataclass(frozen=True, kw_only=True)
class MarkerLayoutUnreadable(Event):
    name = "flight.marker_layout_unreadable"
    level = "error"
    path: str
    reason: str


# The daemon itself.
@dataclass(frozen=True, kw_only=True)
class RetentionDeleted(Event):
    name = "retention.deleted"
    level = "warning"
    kind: str
    path: str
    size: int

    def fields(self) -> dict[str, Any]:
        return {"kind": self.kind, "path": self.path, "bytes": self.size}


@dataclass(frozen=True, kw_only=True)
class DatabaseRebuilt(Event):
    """``slopemap.db`` could not be used: moved aside (never deleted) and rebuilt from ``flights/``."""

    name = "store.rebuilt"
    level = "error"
    reason: str
    moved_to: str
    flights: int
    """Flights found again in ``flights/``."""


@dataclass(frozen=True, kw_only=True)
class DatabaseUnavailable(Event):
    """The database cannot be written now (a full disk, an I/O error, no new file can be made): the
    flights are kept in memory, from a copy of the file where it is readable, until the next start."""

    name = "store.unavailable"
    level = "error"
    reason: str


@dataclass(frozen=True, kw_only=True)
class ClockOffset(Event):
    """The host clock is far from the autopilot's GPS time (SYSTEM_TIME): said once per daemon run."""

    name = "uav.clock_offset"
    level = "warning"
    offset_s: float
    """GPS time minus host time."""
    threshold_s: float


@dataclass(frozen=True, kw_only=True)
class DiskLow(Event):
    """Free space fell below ``storage.disk_low_mib``: still recording, but free some space before
    ``storage.min_free_mib`` is reached."""

    name = "disk.low"
    level = "warning"
    free_mib: float
    threshold_mib: float


@dataclass(frozen=True, kw_only=True)
class DiskOk(Event):
    name = "disk.ok"
    free_mib: float
    threshold_mib: float


@dataclass(frozen=True, kw_only=True)
class ZenohStarted(Event):
    name = "zenoh.started"
    key_prefix: str
    mode: str
    listen: str


@dataclass(frozen=True, kw_only=True)
class ZenohStartFailed(Event):
    name = "zenoh.start_failed"
    level = "error"
    reason: str


@dataclass(frozen=True, kw_only=True)
class SimImuStarted(Event):
    name = "sim.imu_started"
    link: str
    protocol: str
    roll_deg: float
    pitch_deg: float


@dataclass(frozen=True, kw_only=True)
class ImuProtocol(Event):
    name = "imu.protocol"
    protocol: str
    rate_hz: float


@dataclass(frozen=True, kw_only=True)
class DaemonStopping(Event):
    name = "daemon.stopping"
    reader: dict[str, Any]
    """The IMU reader's counters, flattened into the fields."""

    def fields(self) -> dict[str, Any]:
        return dict(self.reader)


@dataclass(frozen=True, kw_only=True)
class DeviceEvent(Event):
    """A driver's own report (``imu.connected``, ``uav.link_up``, ...), carried as it came.

    Drivers sit below the daemon and report through a plain ``(level, name, fields)`` callback;
    `DeviceEvent.of` is that callback's shape, so a driver is handed ``lambda *a:
    bus.publish(DeviceEvent.of(*a))``."""

    event: str
    severity: str = "info"
    details: dict[str, Any] = field(default_factory=dict)

    @classmethod
    def of(cls, level: str, name: str, fields: dict[str, Any]) -> DeviceEvent:
        return cls(event=name, severity=level, details=dict(fields))

    @property
    def name(self) -> str:  # type: ignore[override]
        return self.event

    @property
    def level(self) -> str:  # type: ignore[override]
        return self.severity

    def fields(self) -> dict[str, Any]:
        return dict(self.details)


# -- the bus --------------------------------------------------------------------------------------
@runtime_checkable
class Listener(Protocol):
    """Anything with ``on_event(event)``; plain callables are accepted by `EventBus` too."""

    def on_event(self, event: Event) -> None: ...


class EventBus:
    """One in-process bus, shaped like python-can's ``Notifier``: ``add_listener``/``remove_listener``
    and ``publish``.

    Delivery is synchronous, in the publishing thread, to every listener in the order they were
    added. A listener that raises is logged and the others still get the event. An event published
    by a listener while it handles another one is delivered after that one has reached every
    listener, so every listener sees events in the same order.

    Thread-safety: `publish`, `add_listener` and `remove_listener` may be called from any thread
    (the MAVLink reader, the photo worker, the job thread and the supervisor all publish). Listeners
    are therefore called from several threads and must be thread-safe and quick (append to a queue,
    set an event); none may block on another thread that publishes.
    """

    def __init__(self, listeners: list[Listener | Callable[[Event], None]] | None = None):
        self._lock = threading.Lock()
        self._listeners: tuple[Callable[[Event], None], ...] = ()
        self._owners: tuple[object, ...] = ()
        self._local = threading.local()
        for listener in listeners or ():
            self.add_listener(listener)

    def add_listener(self, listener: Listener | Callable[[Event], None]) -> None:
        deliver = listener.on_event if isinstance(listener, Listener) else listener
        with self._lock:
            self._listeners += (deliver,)
            self._owners += (listener,)

    def remove_listener(self, listener: Listener | Callable[[Event], None]) -> None:
        with self._lock:
            i = self._owners.index(listener)
            self._listeners = self._listeners[:i] + self._listeners[i + 1:]
            self._owners = self._owners[:i] + self._owners[i + 1:]

    @property
    def listeners(self) -> tuple[object, ...]:
        return self._owners

    def publish(self, event: Event) -> None:
        pending: list[Event] | None = getattr(self._local, "pending", None)
        if pending is not None:  # published by a listener: after the current event
            pending.append(event)
            return
        pending = self._local.pending = [event]
        try:
            while pending:
                ev = pending.pop(0)
                for deliver in self._listeners:
                    self._deliver(deliver, ev)
        finally:
            self._local.pending = None

    @staticmethod
    def _deliver(deliver: Callable[[Event], None], event: Event) -> None:
        try:
            deliver(event)
        except Exception:  # one broken listener must not silence the others
            log.exception("event listener %r failed on %s", deliver, event.name)


def job_result(event: Event) -> dict[str, Any] | None:
    """The result a finished pipeline job publishes (``state``, ``reason`` and the summary), or None
    when `event` is not the end of a job (a flight record that failed is not: nothing was processed)."""
    if isinstance(event, FlightDone):
        return {"state": FlightState.DONE.value, "reason": "", **event.summary}
    if isinstance(event, FlightDegraded):
        return {"state": FlightState.DEGRADED.value, "reason": "; ".join(degraded_reasons(event.degraded)),
                **event.summary, "degraded": event.degraded, "missing": event.missing}
    if isinstance(event, FlightFailed) and event.summary is not None:
        return {"state": FlightState.FAILED.value, "reason": event.reason, **event.summary}
    return None
