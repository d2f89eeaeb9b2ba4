"""Flight episodes from the autopilot's heartbeat and landed state: a pure, clocked state machine.

A flight starts when the autopilot arms and ends when it has stayed disarmed for a debounce time
and, where the autopilot streams EXTENDED_SYS_STATE, says it is on the ground. Heartbeat silence is
"link lost", never "landed": a radio dropout mid-survey must not split one flight into two. If the
link comes back disarmed, the flight ended during the outage and is closed then.

Fed typed telemetry and the host time; returns events. No I/O, no threads, no clock of its own, so
it is tested with exact sequences and replayed from tlogs.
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
    """``20261214T101500Z-s1``: UTC start time and the UAV's system id, unique and sortable."""
    return time.strftime("%Y%m%dT%H%M%SZ", time.gmtime(start_ns / 1e9)) + f"-s{system_id}"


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

    def expected_indexes(self) -> list[int]:
        """Image indexes that belong to this flight, including ones whose message never came.

        CAMERA_CAPTURE_STATUS.image_count counts every photo the camera took; its values at arming
        and at the end bracket this flight's indexes. Without them, gaps between seen indexes.
        """
        seen = sorted(self.captures)
        lo = self.image_count_at_start if self.image_count_at_start is not None else (seen[0] if seen else 0)
        if self.image_count_at_end is not None:
            hi = self.image_count_at_end - 1
        else:
            hi = seen[-1] if seen else lo - 1
        if seen:
            lo, hi = min(lo, seen[0]), max(hi, seen[-1])
        return list(range(lo, hi + 1))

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
    """Turns one UAV's telemetry into flights. Call `tick` regularly (link loss, debounce)."""

    def __init__(self, *, disarm_debounce_s: float = 2.0, link_timeout_s: float = 3.0,
                 landed_state_max_age_s: float = 5.0):
        self.disarm_debounce_ns = int(disarm_debounce_s * 1e9)
        self.link_timeout_ns = int(link_timeout_s * 1e9)
        self.landed_state_max_age_ns = int(landed_state_max_age_s * 1e9)
        self.system_id: int | None = None
        self.flight: Flight | None = None
        self.finished: list[Flight] = []
        self._armed = False
        self._disarmed_since: int | None = None
        self._last_heartbeat_ns: int | None = None
        self._link_lost = False
        self._landed_state: ExtendedSysState | None = None
        self._landed_state_ns = 0
        self._image_count: int | None = None

    @property
    def state(self) -> str:
        return self.flight.state if self.flight else IDLE

    @property
    def link_lost(self) -> bool:
        return self._link_lost

    def resume(self, flight: Flight) -> None:
        """Continue a flight that was open when the daemon stopped. Until a heartbeat says otherwise
        the UAV is taken to be still armed; a disarmed heartbeat then ends the flight as usual."""
        self.flight = flight
        self.system_id = flight.system_id
        self._armed = True

    def _streams_landed_state(self, t_ns: int) -> bool:
        return self._landed_state is not None and t_ns - self._landed_state_ns <= self.landed_state_max_age_ns

    def on_heartbeat(self, hb: Heartbeat, t_ns: int) -> list[TrackerEvent]:
        if not hb.is_autopilot:
            return []
        if self.system_id is None:
            self.system_id = hb.system_id
        if hb.system_id != self.system_id:
            return []
        events: list[TrackerEvent] = []
        self._last_heartbeat_ns = t_ns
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
            self._disarmed_since = t_ns
        events += self.tick(t_ns)
        return events

    def on_extended_sys_state(self, ess: ExtendedSysState, t_ns: int) -> list[TrackerEvent]:
        if self.system_id is not None and ess.system_id != self.system_id:
            return []
        self._landed_state, self._landed_state_ns = ess, t_ns
        f = self.flight
        if f is not None and f.state == ARMED and ess.landed_state_name in ("in_air", "takeoff"):
            f.state, f.airborne_ns = IN_AIR, t_ns
            return [TrackerEvent(TrackerKind.AIRBORNE, f, t_ns)]
        return self.tick(t_ns)

    def on_relative_altitude(self, rel_alt_m: float, t_ns: int, threshold_m: float = 1.0) -> list[TrackerEvent]:
        """Airborne detection for autopilots that do not stream EXTENDED_SYS_STATE."""
        f = self.flight
        if f is not None and f.state == ARMED and rel_alt_m > threshold_m and not self._streams_landed_state(t_ns):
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
        """A CAMERA_IMAGE_CAPTURED (new or re-requested). Captures outside a flight go to the last one
        if it is still collecting (re-requests answered after landing), else they are ignored."""
        if self.system_id is not None and cap.system_id != self.system_id:
            return []
        target = self.flight
        if target is None and self.finished:
            last = self.finished[-1]
            if cap.image_index in last.expected_indexes() or (
                    last.end_ns is not None and cap.time_utc_us * 1000 <= last.end_ns + int(60e9)):
                target = last
        if target is None:
            return []
        if cap.image_index in target.captures:
            return []
        target.captures[cap.image_index] = cap
        return [TrackerEvent(TrackerKind.CAPTURE, target, t_ns, {"image_index": cap.image_index})]

    def tick(self, t_ns: int) -> list[TrackerEvent]:
        events: list[TrackerEvent] = []
        if (not self._link_lost and self._last_heartbeat_ns is not None
                and t_ns - self._last_heartbeat_ns > self.link_timeout_ns):
            self._link_lost = True
            if self.flight is not None:
                self.flight.link_losses += 1
            events.append(TrackerEvent(TrackerKind.LINK_LOST, self.flight, t_ns,
                                      {"silent_s": (t_ns - self._last_heartbeat_ns) / 1e9}))
        f = self.flight
        if f is None or self._armed or self._disarmed_since is None or self._link_lost:
            return events
        if t_ns - self._disarmed_since < self.disarm_debounce_ns:
            return events
        if self._streams_landed_state(t_ns) and not self._landed_state.on_ground:
            return events  # disarmed but not yet reported on the ground: wait
        f.state = LANDED
        f.end_ns = self._disarmed_since
        f.image_count_at_end = self._image_count
        self.finished.append(f)
        self.flight = None
        self._disarmed_since = None
        events.append(TrackerEvent(TrackerKind.LANDED, f, t_ns))
        return events
