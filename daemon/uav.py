"""The UAV half of the daemon: MAVLink in, recorded telemetry, flights, photos, flight records.

Data flows one way: the MAVLink link hands every frame to the recorder (raw, batched) and every
decoded message to its own channel; telemetry feeds the flight tracker; flight events go to the
durable store, go out on the event bus and wake the photo retriever; a flight whose photos are
complete gets its flight record, and a `FlightRecorded` event tells whoever is next (the pipeline).
"""

from __future__ import annotations

import dataclasses
import json
import logging
import threading
import time
from pathlib import Path

from slopemap.drivers.mavlink.connection import MavlinkLink
from slopemap.drivers.mavlink.ftp_client import FtpSessionPool
from slopemap.drivers.mavlink.mav import mavlink
from slopemap.drivers.mavlink.telemetry import (CameraCaptureStatus, CameraImageCaptured, CameraInformation,
                                                ExtendedSysState, GlobalPosition, GpsRaw, Heartbeat, decode)

from ..core import schemas
from .config import Config
from .flight_record import POST_FLIGHT_S, write_flight_record
from .flights import Flight, FlightTracker, TrackerEvent, TrackerKind
from .lifecycle import (CameraCalibrationUnreadable, ClockOffset, DeviceEvent, EventBus, FlightAirborne,
                        FlightFailed, FlightGroundOnly, FlightLanded, FlightLinkLost, FlightLinkRegained,
                        FlightNoPhotos, FlightRecorded, GROUND_ONLY_REASON, NO_PHOTOS_REASON, FlightRecordRetry, FlightResumed, FlightStarted, FlightState, IllegalTransition, MarkerLayoutUnreadable,
                        OPEN_STATES, PhotoCaptured)
from .photos import DirectoryPhotoSource, FtpPhotoSource, PhotoRetriever, is_disk_full
from .rawlog import RawBatcher
from .recorder import McapRecorder
from .store import FlightRow, Store
from .uav_frames import CALIBRATION_TOPIC, UavFrames

log = logging.getLogger("slopemap.daemon.uav")

NOT_DECODED_TO_JSON = {"FILE_TRANSFER_PROTOCOL"}
"""Kept raw only: FTP frames are the photos themselves (recorded as images) and would cost far more
to write as JSON arrays than everything else together."""

RECORD_RETRY_FIRST_S = 5.0
RECORD_RETRY_MAX_S = 300.0
RECORD_MAX_FAILURES = 5
"""A record failing for a reason other than space or I/O is tried this often, then the flight fails."""
"""A flight record that could not be written is tried again after 5 s, 10 s, … at most every 5 min."""


QUEUE_LATENCY_S = 1.0
"""A message stamped at t is in the recorder's queue by t + this: the IMU reader stamps a read's
samples at most at the read's own time and queues them at once, MAVLink messages are stamped on
arrival; the margin is for a reader descheduled between stamping and queueing. 1 s, not less: on a
machine at load 10 (the pipeline's workers, a busy companion computer) a reader waits well over
0.3 s for a core now and then, and what it queues late would be missing from the end of the
post-flight window in flight.mcap; the record must be complete. The cost is these seconds once
after each landing, before the flight record (the jobs after it are what take minutes)."""


def wait_for_window(ready_at_ns: int, most_s: float) -> None:
    """Sleep until the wall clock reaches `ready_at_ns`, but never longer than `most_s` on the
    monotonic clock: a wall clock stepped back after the landing must not hold the record for hours."""
    left_s = min(most_s, max(0.0, (ready_at_ns - time.time_ns()) / 1e9))
    deadline = time.monotonic() + left_s
    while time.monotonic() < deadline:
        time.sleep(min(0.1, max(0.0, deadline - time.monotonic())))


def final_state(row: FlightRow, photos: int) -> tuple[FlightState, str]:
    """Where a recorded flight goes next, and why: an arming that never left the ground, or a flight
    without a single photo, is kept (its record written) but is no survey, so it is never processed."""
    if row.ground_only:
        armed_s = ((row.end_ns or row.start_ns) - row.start_ns) / 1e9
        return FlightState.GROUND_ONLY, f"{GROUND_ONLY_REASON} (armed {armed_s:.0f} s): not processed"
    if photos == 0:
        return FlightState.NO_PHOTOS, f"{NO_PHOTOS_REASON}: nothing to process"
    return FlightState.RECORDED, ""


class UavService:
    def __init__(self, cfg: Config, recorder: McapRecorder, store: Store, *, bus: EventBus, recordings_dir: Path):
        self.cfg = cfg
        self.recorder = recorder
        self.store = store
        self.bus = bus
        self.recordings_dir = recordings_dir
        self.flights_dir = cfg.storage.data_dir / "flights"
        self.tracker = FlightTracker(open_flight_timeout_s=cfg.mavlink.open_flight_timeout_s)
        self._clock_warned = False
        self._tracker_lock = threading.Lock()
        self._recording_lock = threading.Lock()
        self._recording: set[str] = set()
        """Flights whose record is being written: the start-up pass and the retriever may both reach
        one flight, and only the first writes it."""
        self._record_attempts: dict[str, int] = {}
        self._record_timers: dict[str, threading.Timer] = {}
        """Flights whose record failed: attempts so far, and the timer of the next try."""
        self._channels: dict[str, int] = {}
        self.camera_info: CameraInformation | None = None
        self.position: GlobalPosition | None = None
        self.heartbeat: Heartbeat | None = None
        self.landed_state: ExtendedSysState | None = None
        self.gps: GpsRaw | None = None
        self.ch_raw = recorder.add_channel(schemas.raw_bytes_channel("/mavlink/raw"))
        self.ch_position = recorder.add_channel(schemas.location_fix_channel("/uav/position"))
        self.ch_tf = recorder.add_channel(schemas.frame_transform_channel("/tf"))
        self.ch_calibration = recorder.add_channel(schemas.foxglove_channel(CALIBRATION_TOPIC, "CameraCalibration"))
        self.frames = UavFrames()
        self.raw = RawBatcher(lambda t, data: recorder.write(self.ch_raw, t, data), cfg.mavlink.url)
        m = cfg.mavlink
        self.link = MavlinkLink(m.url, system_id=m.system_id, component_id=m.component_id,
                                on_message=self._on_message, on_raw=self.raw.add, on_event=self._on_link_event,
                                on_ftp=self._on_ftp)
        im = cfg.images
        fallback = None
        if im.source == "directory":
            source = DirectoryPhotoSource(im.directory)
        else:
            source = FtpPhotoSource(self.link, lambda send: FtpSessionPool(
                send, sessions=min(im.ftp_sessions, im.downloads), read_mode=im.ftp_read_mode), m.camera_component)
            fallback = DirectoryPhotoSource(im.directory) if im.directory is not None else None
        self.photo_source = source
        self.retriever = PhotoRetriever(store, self.flights_dir, source, bus=bus,
                                        on_images_complete=self._on_images_complete,
                                        request_missing=self._request_capture, downloads=im.downloads,
                                        fallback=fallback, slow_link_fallback_s=im.slow_link_fallback_s)
        self._resume_open_flight()

    # -- lifecycle ------------------------------------------------------------------------------
    def start(self) -> None:
        self.link.start()
        self.retriever.start()
        pending = [f.id for f in self.store.flights((FlightState.IMAGES_COMPLETE,))]
        if pending:
            # The daemon stopped between the last photo and the flight record: build it now, off the
            # main thread (start-up, and recording, never wait for it; the record waits for the recorder).
            threading.Thread(target=self._record_pending, args=(pending,), name="flight-records",
                             daemon=True).start()

    def _record_pending(self, flight_ids: list[str]) -> None:
        for fid in flight_ids:
            try:
                self._on_images_complete(fid)
            except Exception:  # noqa: BLE001 - one flight's trouble must not stop the others
                log.exception("flight record of %s at start-up failed", fid)

    def stop(self) -> None:
        for timer in list(self._record_timers.values()):
            timer.cancel()
        self.retriever.stop()
        self.link.stop()
        self.raw.flush()

    def tick(self) -> None:
        """From the supervisor: link-loss and landing debounce need a clock even without messages."""
        self.raw.flush_if_due(time.time_ns())
        with self._tracker_lock:
            events = self.tracker.tick(time.time_ns(), time.monotonic_ns())
        self._handle_flight_events(events)
        self._check_clock()

    def clock_offset_s(self) -> float | None:
        """The autopilot's GPS time minus the host clock (SYSTEM_TIME), None until known."""
        off = self.link.clock.utc_offset_ns
        return None if off is None else round(off / 1e9, 3)

    def _check_clock(self) -> None:
        """Say once when the host clock is far from GPS time: flight ids, recordings and the windows
        they are cut from are all in host time (a site computer without an RTC boots in the past)."""
        off, limit = self.clock_offset_s(), self.cfg.mavlink.clock_offset_warn_s
        if off is not None and not self._clock_warned and limit and abs(off) > limit:
            self._clock_warned = True
            self.bus.publish(ClockOffset(offset_s=off, threshold_s=limit))

    @property
    def alive(self) -> bool:
        return self.link.alive and self.retriever.alive

    def _resume_open_flight(self) -> None:
        """A restart in the middle of a flight: carry on with the same flight, not a new one.

        Only the newest open flight can still be in the air (the UAV armed again after the older
        ones): those are closed as landed at the next one's start. Landed flights go back into the
        tracker too, so a re-requested capture answered now joins them."""
        open_flights = self.store.flights(OPEN_STATES)
        for row, newer in zip(open_flights, open_flights[1:]):
            self.store.upsert_flight(id=row.id, system_id=row.system_id, start_ns=row.start_ns,
                                     state=FlightState.LANDED, end_ns=newer.start_ns,
                                     reason=f"closed at a restart: flight {newer.id} had started")
        with self._tracker_lock:
            for row in self.store.flights((FlightState.LANDED,)):
                self.tracker.resume_finished(self._flight_of(row))
            if open_flights:
                f = self._flight_of(open_flights[-1])
                self.tracker.resume(f, time.time_ns(), time.monotonic_ns())
        if open_flights:
            self.bus.publish(FlightResumed(flight=f.id, photos=len(f.captures)))

    def _flight_of(self, row: FlightRow) -> Flight:
        """The tracker's view of a stored flight, its captures reloaded."""
        f = Flight(row.id, row.system_id, row.start_ns, end_ns=row.end_ns, state=row.state,
                   image_count_at_start=row.image_count_at_start, image_count_at_end=row.image_count_at_end,
                   link_losses=row.link_losses)
        for c in self.store.captures(row.id):
            if c.capture is not None:
                f.captures[c.image_index] = c.capture
        return f

    # -- MAVLink in (reader thread) -------------------------------------------------------------
    def _channel(self, msg) -> int:
        kind = msg.get_type()
        ch = self._channels.get(kind)
        if ch is None:
            ch = self._channels[kind] = self.recorder.add_channel(schemas.mavlink_message_channel(type(msg)))
        return ch

    def _on_link_event(self, level: str, name: str, fields: dict) -> None:
        self.bus.publish(DeviceEvent.of(level, name, fields))
        if name == "uav.link_up":
            self.retriever.wake()
            cam = self.cfg.mavlink.camera_component
            if self.link.target_system is not None:
                self.link.request_message(self.link.target_system, cam, mavlink.MAVLINK_MSG_ID_CAMERA_INFORMATION)

    def _on_ftp(self, system_id: int, component_id: int, target_system: int, payload: bytes) -> None:
        if target_system == self.cfg.mavlink.system_id and isinstance(self.photo_source, FtpPhotoSource):
            self.photo_source.on_ftp_payload(system_id, component_id, payload)

    def _on_message(self, msg, t_ns: int) -> None:
        kind = msg.get_type()
        if kind not in NOT_DECODED_TO_JSON:
            try:
                boot = getattr(msg, "time_boot_ms", None)
                pub = self.link.clock.boot_ms_to_host_ns(boot) if boot is not None else None
                self.recorder.write(self._channel(msg), t_ns, schemas.mavlink_message_json(msg), pub or t_ns)
            except schemas.EncodingError as e:
                log.debug("MAVLink %s not recordable as JSON: %s", kind, e)
        if kind == "ATTITUDE" and msg.get_srcComponent() == mavlink.MAV_COMP_ID_AUTOPILOT1:
            self.frames.on_attitude(msg)
        typed = decode(msg)
        if typed is None:
            return
        events: list[TrackerEvent] = []
        mono = time.monotonic_ns()  # the arrival on the clock that timeouts use (t_ns stamps it)
        with self._tracker_lock:
            if isinstance(typed, Heartbeat):
                if typed.is_autopilot:
                    self.heartbeat = typed
                events = self.tracker.on_heartbeat(typed, t_ns, mono)
            elif isinstance(typed, ExtendedSysState):
                self.landed_state = typed
                events = self.tracker.on_extended_sys_state(typed, t_ns, mono)
            elif isinstance(typed, GlobalPosition):
                self.position = typed
                events = self.tracker.on_relative_altitude(typed.rel_alt_m, t_ns, mono_ns=mono)
                self.recorder.write(self.ch_position, t_ns, schemas.location_fix_message(
                    t_ns, typed.lat_deg, typed.lon_deg, typed.alt_amsl_m))
                self._record_frames(t_ns, typed)
            elif isinstance(typed, GpsRaw):
                self.gps = typed
            elif isinstance(typed, CameraCaptureStatus):
                self.tracker.on_capture_status(typed, t_ns)
            elif isinstance(typed, CameraImageCaptured):
                events = self.tracker.on_capture(typed, t_ns)
            elif isinstance(typed, CameraInformation):
                self.camera_info = typed
        self._handle_flight_events(events)

    def _record_frames(self, t_ns: int, fix: GlobalPosition) -> None:
        """The UAV and its camera in /tf (`uav_frames`), and the images' calibration once it is known."""
        for tf in self.frames.transforms(t_ns, fix.lat_deg, fix.lon_deg, fix.alt_amsl_m):
            self.recorder.write(self.ch_tf, t_ns, tf)
        cal = self.frames.calibration(t_ns, self.camera_info)
        if cal is not None:
            self.recorder.write(self.ch_calibration, t_ns, cal)

    def _request_capture(self, system_id: int, image_index: int) -> None:
        self.link.request_message(system_id, self.cfg.mavlink.camera_component,
                                  mavlink.MAVLINK_MSG_ID_CAMERA_IMAGE_CAPTURED, image_index)

    # -- flights ----------------------------------------------------------------------------------
    def _handle_flight_events(self, events: list[TrackerEvent]) -> None:
        for ev in events:
            try:
                self._handle_flight_event(ev)
            except IllegalTransition:
                log.warning("tracker event %s not applied (see the refused transition above)", ev.kind)

    def _handle_flight_event(self, ev: TrackerEvent) -> None:
        f = ev.flight
        if ev.kind in (TrackerKind.LINK_LOST, TrackerKind.LINK_REGAINED):
            self._on_link_change(ev)
        elif f is None:
            return
        elif ev.kind == TrackerKind.CAPTURE:
            self._on_capture(f, f.captures[ev.detail["image_index"]])
        else:
            self._on_flight_state(ev.kind, f, ev.detail)

    def _save_flight(self, f: Flight, state: FlightState, reason: str | None = None) -> None:
        self.store.upsert_flight(id=f.id, system_id=f.system_id, start_ns=f.start_ns, state=state,
                                 end_ns=f.end_ns, image_count_at_start=f.image_count_at_start,
                                 image_count_at_end=f.image_count_at_end, link_losses=f.link_losses,
                                 camera_component=self.cfg.mavlink.camera_component, reason=reason)
        if self.camera_info is not None:
            self.store.set_camera_info(f.id, json.dumps(self.camera_info.to_json_dict()))

    def _on_flight_state(self, kind: TrackerKind, f: Flight, detail: dict) -> None:
        """Started, airborne or landed: the row follows the tracker, then the event goes out."""
        if kind == TrackerKind.STARTED:
            f.id = self.store.unused_flight_id(f.id, self.flights_dir)  # never an older flight's row or folder
            self._save_flight(f, FlightState.ARMED)
            self.bus.publish(FlightStarted(flight=f.id, system_id=f.system_id))
        elif kind == TrackerKind.AIRBORNE:
            self._save_flight(f, FlightState.IN_AIR)
            self.bus.publish(FlightAirborne(flight=f.id, system_id=f.system_id))
        elif kind == TrackerKind.LANDED:
            # The missing captures first: the retriever completes a `landed` flight as soon as none of
            # its rows is pending, and would record it without the photos the link lost.
            for idx in f.missing_indexes():
                self.store.expect_capture(f.id, idx)
            self._save_flight(f, FlightState.LANDED, detail.get("closed"))
            if f.ground_only:
                self.store.set_ground_only(f.id)
            self.bus.publish(FlightLanded(flight=f.id, system_id=f.system_id,
                                          duration_s=round((f.end_ns - f.start_ns) / 1e9, 1),
                                          photos=len(f.captures), expected=len(f.expected_indexes()),
                                          link_losses=f.link_losses))
            self.retriever.wake()

    def _on_capture(self, f: Flight, cap: CameraImageCaptured) -> None:
        if self.store.flight(f.id) is None:
            self.store.upsert_flight(id=f.id, system_id=f.system_id, start_ns=f.start_ns, state=FlightState.ARMED)
        self.store.add_capture(f.id, cap)
        for idx in f.missing_indexes():
            self.store.expect_capture(f.id, idx)
        self.store.forget_expected(f.id, set(f.expected_indexes()))
        self.bus.publish(PhotoCaptured(flight=f.id, image_index=cap.image_index, file_url=cap.file_url,
                                       photos=len(f.captures)))
        self.retriever.wake()

    def _on_link_change(self, ev: TrackerEvent) -> None:
        f = ev.flight
        if f is not None:
            state = FlightState.IN_AIR if f.state == FlightState.IN_AIR else FlightState.ARMED
            self.store.upsert_flight(id=f.id, system_id=f.system_id, start_ns=f.start_ns, state=state,
                                     link_losses=f.link_losses)
        fid = f.id if f else ""
        if ev.kind == TrackerKind.LINK_LOST:
            self.bus.publish(FlightLinkLost(flight=fid, silent_s=round(ev.detail["silent_s"], 2)))
        else:
            self.bus.publish(FlightLinkRegained(flight=fid, armed=ev.detail["armed"]))

    def _on_images_complete(self, flight_id: str) -> None:
        """Runs on the retriever thread (or the start-up pass): the flight record, once per flight."""
        with self._recording_lock:
            if flight_id in self._recording:
                return
            self._recording.add(flight_id)
        try:
            row = self.store.flight(flight_id)
            if row is not None and row.state == FlightState.IMAGES_COMPLETE:
                self._write_record(row)
        finally:
            with self._recording_lock:
                self._recording.discard(flight_id)

    def _write_record(self, row: FlightRow) -> None:
        """Wait until the recorder has flushed past the flight window, then assemble the flight record."""
        flight_id = row.id
        self._wait_for_window_on_disk(row.end_ns or row.start_ns)
        captures = self.store.captures(flight_id)
        state, why = final_state(row, sum(1 for c in captures if c.status == "done"))
        try:
            # The reason goes into the record too: a database rebuilt from flights/ finds the state again.
            summary = write_flight_record(dataclasses.replace(row, reason=why) if why else row, captures,
                                          self.recordings_dir, self.flights_dir / flight_id,
                                          extra_metadata=self._record_metadata())
            # Inside the try: a database on the disk the record just filled must retry like the record.
            self.store.set_flight_state(flight_id, state, why or row.reason)
        except Exception as e:
            self._record_failed(flight_id, e)
            return
        self._record_attempts.pop(flight_id, None)
        self._record_timers.pop(flight_id, None)
        if state == FlightState.GROUND_ONLY:
            self.bus.publish(FlightGroundOnly(flight=flight_id, path=summary.path, photos=summary.photos, reason=why))
        elif state == FlightState.NO_PHOTOS:
            self.bus.publish(FlightNoPhotos(flight=flight_id, path=summary.path, reason=why))
        else:
            self.bus.publish(FlightRecorded(flight=flight_id, path=summary.path, photos=summary.photos,
                                            messages=summary.messages))

    def _wait_for_window_on_disk(self, end_ns: int) -> None:
        """Until the recording holds the post-flight window: the window's end, plus the time the
        readers take to queue what they stamped (`QUEUE_LATENCY_S`), then a flush forced now instead of
        the next one of ``storage.flush_interval_s`` (waited out when the recorder cannot flush)."""
        wait_s = POST_FLIGHT_S + QUEUE_LATENCY_S
        wait_for_window(end_ns + int(wait_s * 1e9), wait_s)
        interval_s = self.cfg.storage.flush_interval_s
        if not self.recorder.flush_now(timeout_s=interval_s + 1.0):
            wait_for_window(time.time_ns() + int((interval_s + 0.5) * 1e9), interval_s + 0.5)

    def _record_failed(self, flight_id: str, e: Exception) -> None:
        """Nothing is given up for a record that could not be written (a full disk, most likely): the
        flight stays ``images_complete``, so retention keeps the recordings the record is made from;
        the partial record goes (it only takes space) and the record is tried again with backoff."""
        if not isinstance(e, OSError):
            log.warning("flight %s: flight record failed", flight_id, exc_info=e)
        try:
            (self.flights_dir / flight_id / "flight.mcap.tmp").unlink(missing_ok=True)
        except OSError:
            pass
        n = self._record_attempts[flight_id] = self._record_attempts.get(flight_id, 0) + 1
        reason = ("disk full: " if is_disk_full(e) else "") + f"{type(e).__name__}: {e}"
        if not isinstance(e, OSError) and n >= RECORD_MAX_FAILURES:
            # Not space, not I/O: the same bytes fail the same way. Failing it ends the protection of
            # its recordings, so only after several tries; the photos stay in its folder.
            self._record_attempts.pop(flight_id, None)
            self._record_timers.pop(flight_id, None)
            self.store.set_flight_state(flight_id, FlightState.FAILED, f"flight record could not be written: {reason}")
            self.bus.publish(FlightFailed(flight=flight_id, reason=f"flight record: {reason}"))
            return
        delay = min(RECORD_RETRY_MAX_S, RECORD_RETRY_FIRST_S * 2 ** (n - 1))
        self.bus.publish(FlightRecordRetry(flight=flight_id, attempt=n, retry_in_s=delay, reason=reason))
        timer = threading.Timer(delay, self._on_images_complete, args=(flight_id,))
        timer.daemon = True
        self._record_timers[flight_id] = timer
        timer.start()

    def _record_metadata(self) -> dict[str, dict[str, str]]:
        cfg = self.cfg
        meta = {"imu": {"protocol": cfg.imu.protocol, "port": cfg.imu.port,
                        "mounting_matrix": json.dumps(cfg.imu.mounting().round(12).tolist())},
                "machine": {"climb_limit_deg": str(cfg.machine.climb_limit_deg)},
                "site": {"name": cfg.site.name, "description": cfg.site.description},
                "clock": self._clock_metadata()}
        if cfg.images.camera_calibration is not None:
            try:
                meta["camera"] = {"calibration": cfg.images.camera_calibration.read_text()}
            except OSError as e:
                self.bus.publish(CameraCalibrationUnreadable(path=str(cfg.images.camera_calibration), reason=str(e)))
        layout = cfg.machine.marker_layout
        if layout is not None:
            try:
                meta["machine"]["marker_layout_toml"] = layout.read_text()
                meta["machine"]["marker_layout_file"] = str(layout)
            except OSError as e:
                # The flight is still recorded; the pipeline then needs --markers and says so.
                self.bus.publish(MarkerLayoutUnreadable(path=str(layout), reason=str(e)))
        return meta

    def _clock_metadata(self) -> dict[str, str]:
        """How far the host clock (every time in the record) was from the autopilot's GPS time."""
        off = self.clock_offset_s()
        return {"gps_minus_host_s": "unknown" if off is None else f"{off:.3f}", "source": "SYSTEM_TIME",
                "warn_above_s": f"{self.cfg.mavlink.clock_offset_warn_s:g}"}

    def status_line(self) -> str:
        hb, pos = self.heartbeat, self.position
        if hb is None:
            return "uav: no autopilot heard yet"
        link = "up" if self.link.link_up else "LOST"
        parts = [f"uav s{hb.system_id} link {link} {'ARMED' if hb.armed else 'disarmed'}"]
        if pos is not None:
            parts.append(f"alt {pos.rel_alt_m:5.1f} m")
        f = self.tracker.flight
        if f is not None:
            parts.append(f"flight {f.id} {f.state} photos {len(f.captures)}")
        return " ".join(parts)
