"""Flight episodes from the autopilot's heartbeat and landed state: a pure, clocked state machine.

A flight starts when the autopilot arms and ends when it has stayed disarmed for a debounce time
and, where the autopilot streams EXTENDED_SYS_STATE, says it is on the ground. Heartbeat silence is
"link lost", never "landed": a radio dropout mid-survey must not split one flight into two. If the
link comes back disarmed, the flight ended during the outage and is closed then.

Fed typed telemetry and the host time; returns events. No I/O, no threads, no clock of its own, so
it is tested with exact sequences and replayed from tlogs. Each call takes two times: `t_ns`, the
wall clock (UTC, what a flight's start and end are stamped with) and `mono_ns`, the monotonic clock
at the same instant, on which every timeout and debounce runs, so a step of the wall clock (a site
computer without an RTC getting its time from NTP or GPS mid-flight) neither delays a landing nor
fakes a link loss. A replay, whose recorded times are its only clock, leaves `mono_ns` out.
"""

from __future__ import annotations

import enum
import time
from dataclasses import dataclass, field

from slopemap.drivers.mavlink.telemetry import (CameraCaptureStatus, CameraImageCaptured, ExtendedSysState,
                                                Heartbeat)

from .lifecycle import FlightState

IDLE = "idle"
"""The tracker's state between flights (no flight row exists for it)."""
ARMED, IN_AIR, LANDED = FlightState.ARMED, FlightState.IN_AIR, FlightState.LANDED


def flight_id(start_ns: int, system_id: int) -> str:
    """``20261214T101500Z-s1``: UTC start time and the UAV's system id, sortable. Two flights can
    share it (the same second, or a wall clock stepped back): the store makes it unique with a
    suffix (`unique_flight_id`)."""
    return time.strftime("%Y%m%dT%H%M%SZ", time.gmtime(start_ns / 1e9)) + f"-s{system_id}"


def unique_flight_id(base: str, taken) -> str:
    """`base`, or ``base-2``, ``base-3``… : the first that `taken(id)` says is free."""
    if not taken(base):
        return base
    n = 2
    while taken(f"{base}-{n}"):
        n += 1
    return f"{base}-{n}"


@dataclass
class Flight:
    id: str
    system_id: int
    start_ns: int
    end_ns: int | None = None
    airborne_ns: int | None = None
    state: FlightState = ARMED
    image_count_at_start: int | None = None
    image_count_at_end: int | None = None
    captures: dict[int, CameraImageCaptured] = field(default_factory=dict)
    link_losses: int = 0
    heights_heard: bool = False
    """A relative altitude or a landed state came while armed: the telemetry could have seen a
    take-off, so none seen (`airborne_ns` None) means the vehicle stayed on the ground."""

    @property
    def ground_only(self) -> bool:
        """Armed, and never left the ground as far as the telemetry could tell (see the tracker)."""
        return self.airborne_ns is None and self.heights_heard

    def expected_indexes(self) -> list[int]:
        """Image indexes that belong to this flight, including ones whose message never came.

        The captures' own indexes bracket the flight: every index from the first seen to the last
        seen, whatever the camera counts from (0 or 1). CAMERA_CAPTURE_STATUS.image_count at arming
        and at the end says how many shots were counted: where that is more than the bracket holds
        (the first or last message lost, or a camera that counts failed shots) the indexes just
        outside it are expected too. Those may never exist: an index never answered after the
        re-requests is "not taken", not a failure (`photos.PhotoRetriever`). No capture seen at all:
        the counted indexes, from the count at arming.
        """
        seen = sorted(self.captures)
        start, end = self.image_count_at_start, self.image_count_at_end
        counted = max(0, end - start) if start is not None and end is not None else None
        if not seen:
            return list(range(start, start + counted)) if counted else []
        lo, hi = seen[0], seen[-1]
        extra = max(0, counted - (hi - lo + 1)) if counted is not None else 0
        first = max(lo - extra, start if start is not None else lo - extra, 0)
        return list(range(min(first, lo), hi + 1 + extra))

    def missing_indexes(self) -> list[int]:
        return [i for i in self.expected_indexes() if i not in self.captures]


class TrackerKind(enum.StrEnum):
    """What the tracker saw; the UAV service turns each into a lifecycle event."""

    STARTED = "started"
    AIRBORNE = "airborne"
    LANDED = "landed"
    CAPTURE = "capture"
    LINK_LOST = "link_lost"
    LINK_REGAINED = "link_regained"


@dataclass(frozen=True)
class TrackerEvent:
    kind: TrackerKind
    flight: Flight | None
    t_ns: int
    detail: dict = field(default_factory=dict)


class FlightTracker:
    """Turns one UAV's telemetry into flights. Call `tick` regularly (link loss, debounce).

    Take-off: EXTENDED_SYS_STATE saying ``takeoff`` or ``in_air``; from an autopilot that does not
    stream it, GLOBAL_POSITION_INT's relative altitude above 1 m. An armed window in which one of
    those came and none said airborne never left the ground (`Flight.ground_only`); one with neither
    message cannot tell, and counts as a flight.

    `open_flight_timeout_s`: an open flight whose UAV has not been heard for this long (a link that
    never came back, or a flight resumed after a restart whose UAV is gone) is closed as landed at the
    last time it was heard; 0 keeps it open for ever."""

    FINISHED_KEPT = 8
    """Finished flights kept for late (re-requested) captures."""

    def __init__(self, *, disarm_debounce_s: float = 2.0, link_timeout_s: float = 3.0,
                 landed_state_max_age_s: float = 5.0, open_flight_timeout_s: float = 0.0):
        self.disarm_debounce_ns = int(disarm_debounce_s * 1e9)
        self.link_timeout_ns = int(link_timeout_s * 1e9)
        self.landed_state_max_age_ns = int(landed_state_max_age_s * 1e9)
        self.open_flight_timeout_ns = int(open_flight_timeout_s * 1e9)
        self.system_id: int | None = None
        self.flight: Flight | None = None
        self.finished: list[Flight] = []
        self._armed = False
        self._disarmed_since: tuple[int, int] | None = None
        """(wall, monotonic) of the first disarmed heartbeat: the end stamp, and the debounce start."""
        self._last_heard: tuple[int, int] | None = None
        """(wall, monotonic) of the last autopilot heartbeat (or of the resume)."""
        self._link_lost = False
        self._landed_state: ExtendedSysState | None = None
        self._landed_state_mono = 0
        self._image_count: int | None = None

    @property
    def state(self) -> str:
        return self.flight.state if self.flight else IDLE

    @property
    def link_lost(self) -> bool:
        return self._link_lost

    def resume(self, flight: Flight, t_ns: int, mono_ns: int | None = None) -> None:
        """Continue a flight that was open when the daemon stopped. Until a heartbeat says otherwise
        the UAV is taken to be still armed, and to have been heard now: silence from here on is a
        link loss, and past `open_flight_timeout_s` closes the flight."""
        self.flight = flight
        self.system_id = flight.system_id
        if flight.state == IN_AIR and flight.airborne_ns is None:
            flight.airborne_ns = flight.start_ns  # airborne before the restart (the time is not stored)
        self._armed = True
        self._last_heard = (t_ns, t_ns if mono_ns is None else mono_ns)

    def resume_finished(self, flight: Flight) -> None:
        """A landed flight still collecting photos: a re-requested capture answered now joins it.
        It does not choose the UAV the tracker follows (the next autopilot heard does): a replacement
        UAV with another system id must still start flights after a restart."""
        self.finished.append(flight)
        del self.finished[:-self.FINISHED_KEPT]

    def _streams_landed_state(self, mono_ns: int) -> bool:
        return self._landed_state is not None and mono_ns - self._landed_state_mono <= self.landed_state_max_age_ns

    def on_heartbeat(self, hb: Heartbeat, t_ns: int, mono_ns: int | None = None) -> list[TrackerEvent]:
        m = t_ns if mono_ns is None else mono_ns
        if not hb.is_autopilot:
            return []
        if self.system_id is None:
            self.system_id = hb.system_id
        if hb.system_id != self.system_id:
            return []
        events: list[TrackerEvent] = []
        self._last_heard = (t_ns, m)
        if self._link_lost:
            self._link_lost = False
            events.append(TrackerEvent(TrackerKind.LINK_REGAINED, self.flight, t_ns, {"armed": hb.armed}))
        self._armed = hb.armed
        if hb.armed:
            self._disarmed_since = None
            if self.flight is None:
                self.flight = Flight(flight_id(t_ns, hb.system_id), hb.system_id, t_ns,
                                     image_count_at_start=self._image_count)
                events.append(TrackerEvent(TrackerKind.STARTED, self.flight, t_ns))
        elif self.flight is not None and self._disarmed_since is None:
            self._disarmed_since = (t_ns, m)
        events += self.tick(t_ns, m)
        return events

    def on_extended_sys_state(self, ess: ExtendedSysState, t_ns: int, mono_ns: int | None = None) -> list[TrackerEvent]:
        m = t_ns if mono_ns is None else mono_ns
        if self.system_id is not None and ess.system_id != self.system_id:
            return []
        self._landed_state, self._landed_state_mono = ess, m
        f = self.flight
        if f is not None:
            f.heights_heard = True
        if f is not None and f.state == ARMED and ess.landed_state_name in ("in_air", "takeoff"):
            f.state, f.airborne_ns = IN_AIR, t_ns
            return [TrackerEvent(TrackerKind.AIRBORNE, f, t_ns)]
        return self.tick(t_ns, m)

    def on_relative_altitude(self, rel_alt_m: float, t_ns: int, threshold_m: float = 1.0,
                             mono_ns: int | None = None) -> list[TrackerEvent]:
        """Airborne detection for autopilots that do not stream EXTENDED_SYS_STATE."""
        m = t_ns if mono_ns is None else mono_ns
        f = self.flight
        if f is not None:
            f.heights_heard = True
        if f is not None and f.state == ARMED and rel_alt_m > threshold_m and not self._streams_landed_state(m):
            f.state, f.airborne_ns = IN_AIR, t_ns
            return [TrackerEvent(TrackerKind.AIRBORNE, f, t_ns)]
        return []

    def on_capture_status(self, st: CameraCaptureStatus, t_ns: int) -> None:
        if self.system_id is not None and st.system_id != self.system_id:
            return
        self._image_count = st.image_count
        if self.flight is not None and self.flight.image_count_at_start is None:
            # First status after arming: photos taken before it are not this flight's.
            self.flight.image_count_at_start = st.image_count - len(self.flight.captures)

    def on_capture(self, cap: CameraImageCaptured, t_ns: int) -> list[TrackerEvent]:
        """A CAMERA_IMAGE_CAPTURED (new or re-requested)."""
        if self.system_id is not None and cap.system_id != self.system_id:
            return []
        target = self._capture_owner(cap)
        if target is None or cap.image_index in target.captures:
            return []
        target.captures[cap.image_index] = cap
        return [TrackerEvent(TrackerKind.CAPTURE, target, t_ns, {"image_index": cap.image_index})]

    def _capture_owner(self, cap: CameraImageCaptured) -> Flight | None:
        """The flight a capture belongs to. The open one when the camera's count says so; else a
        finished flight still missing that index (a re-request answered after landing, or after a
        restart, possibly while a newer flight is open); else the open one; else the last finished
        flight if the index or the time (≤ 60 s after its end) fits; else none."""
        f = self.flight
        if f is not None and f.image_count_at_start is not None and cap.image_index >= f.image_count_at_start:
            return f
        for old in reversed(self.finished):
            if cap.image_index in old.missing_indexes():
                return old
        if f is not None:
            return f
        if self.finished:
            last = self.finished[-1]
            if cap.image_index in last.expected_indexes() or (
                    last.end_ns is not None and cap.time_utc_us * 1000 <= last.end_ns + int(60e9)):
                return last
        return None

    def tick(self, t_ns: int, mono_ns: int | None = None) -> list[TrackerEvent]:
        m = t_ns if mono_ns is None else mono_ns
        events: list[TrackerEvent] = []
        heard = self._last_heard
        if not self._link_lost and heard is not None and m - heard[1] > self.link_timeout_ns:
            self._link_lost = True
            if self.flight is not None:
                self.flight.link_losses += 1
            events.append(TrackerEvent(TrackerKind.LINK_LOST, self.flight, t_ns, {"silent_s": (m - heard[1]) / 1e9}))
        f = self.flight
        if f is not None and self._link_lost and self.open_flight_timeout_ns \
                and m - heard[1] > self.open_flight_timeout_ns:
            silent_s = round((m - heard[1]) / 1e9)
            return events + [self._close(f, heard[0], t_ns, {"closed": f"no heartbeat for {silent_s} s"})]
        if f is None or self._armed or self._disarmed_since is None or self._link_lost:
            return events
        if m - self._disarmed_since[1] < self.disarm_debounce_ns:
            return events
        if self._streams_landed_state(m) and not self._landed_state.on_ground:
            return events  # disarmed but not yet reported on the ground: wait
        events.append(self._close(f, self._disarmed_since[0], t_ns, {}))
        return events

    def _close(self, f: Flight, end_ns: int, t_ns: int, detail: dict) -> TrackerEvent:
        f.state = LANDED
        f.end_ns = end_ns
        f.image_count_at_end = self._image_count
        self.flight = None
        self._disarmed_since = None
        self.resume_finished(f)
        return TrackerEvent(TrackerKind.LANDED, f, t_ns, detail)
