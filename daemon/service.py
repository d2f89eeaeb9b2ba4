"""The daemon: starts the drivers and the recorder, supervises them, and stops cleanly.

Concurrency model: threads. Each driver owns one reader thread; the recorder owns one writer thread;
between them is the recorder's bounded queue, whose `write` never blocks. The main thread only
supervises: health records, the status line, systemd's watchdog, and the shutdown path (SIGTERM or
SIGINT set an event; the main loop then stops readers first and the recorder last, so every byte read
is written and every file is finished).

Events go through one `lifecycle.EventBus`. Its listeners, in order: the log (`logs.EventLog`), the
service's own bookkeeping (flights recorded and processed, ``stop_after_flights``), the ``/events``
channel (`recorder.EventRecorder`), the feature warmer, the pipeline jobs and the zenoh publisher.
"""

from __future__ import annotations

import json
import logging
import platform
import shutil
import signal
import socket
import sys
import threading
import time
from importlib import metadata as importlib_metadata
from pathlib import Path
from typing import TextIO

from slopemap.core.errors import SlopemapError
from slopemap.drivers.imu.attitude import AttitudeEstimate, AttitudeEstimator
from slopemap.drivers.imu.protocols import SAMPLE_RATES_HZ, make_parser
from slopemap.drivers.imu.serial_reader import SerialImuReader, sample_times

from ..core import schemas
from .change_jobs import ChangeJobs, change_on_disk
from .config import Config
from .datalock import DataDirLock, DataDirLocked
from .feature_warmer import FeatureWarmer, capture_lookup, inflight_metadata
from .jobs import PipelineJobs, summarise
from .lifecycle import (DaemonStopping, DeviceEvent, DiskLow, DiskOk, Event, EventBus, FlightGroundOnly,
                        FlightNoPhotos, FlightRecorded, FlightRecordRetry, ImuProtocol, PhotoWaitingForSpace,
                        RetentionDeleted, SimImuStarted, ZenohStarted, ZenohStartFailed, job_result)
from .logs import EventLog, log_event
from .publisher import Publisher, PublisherSettings, uav_state_fields
from .rawlog import RawBatcher
from .recorder import EventRecorder, McapRecorder, recover_active_files
from .retention import apply_retention
from .sdnotify import SystemdNotifier
from .store import Store
from .site_memory import SiteMemory
from .uav_frames import machine_in_world
from .store_recovery import open_store
from .uav import UavService

log = logging.getLogger("slopemap.daemon")

ATTITUDE_PERIOD_S = 0.1
HEALTH_PERIOD_S = 1.0
RETENTION_PERIOD_S = 60.0
RETENTION_SOONEST_S = 5.0
"""Retention asked for at once (a write hit a full disk, free space under the floor) runs at most this often."""
VERSIONED_PACKAGES = ("slopemap", "mcap", "pyserial", "pymavlink", "pycolmap", "numpy", "imufusion",
                      "opencv-python-headless", "eclipse-zenoh")


def package_versions() -> dict[str, str]:
    out = {"python": platform.python_version()}
    for name in VERSIONED_PACKAGES:
        try:
            out[name] = importlib_metadata.version(name)
        except importlib_metadata.PackageNotFoundError:
            out[name] = "not installed"
    return out


def recordings_dir(cfg: Config) -> Path:
    return cfg.storage.data_dir / "recordings"


IMU_TOPICS = ("/imu", "/imu/raw")
"""The recorder's IMU topics: the samples and the raw bytes they came from."""


def imu_recorder_dropped(snap) -> int:
    """IMU messages the recorder refused (its queue full, stopped, or the disk failing): health's
    ``imu.recorder_dropped``; ``imu.dropped`` (the sensor's counter gaps: frames lost on the line or
    in the OS's serial buffer) and ``imu.bad_frames`` (corrupt frames resynchronised past) are the
    parser's, ``recorder.dropped`` counts every topic."""
    by_topic = getattr(snap, "dropped_by_topic", {}) or {}
    return sum(by_topic.get(t, 0) for t in IMU_TOPICS)


class StartupError(SlopemapError):
    """The daemon cannot start; the message says why and what to do."""


class Service:
    """One daemon instance for one config. `run()` blocks until stopped and returns an exit code."""

    def __init__(self, cfg: Config, *, status_interval_s: float | None = None,
                 duration_s: float | None = None, status_out: TextIO | None = None,
                 stop_after_flights: int | None = None):
        self.cfg = cfg
        self.status_interval_s = status_interval_s
        self.duration_s = duration_s
        self.stop_after_flights = stop_after_flights
        self.flights_recorded: list[tuple[str, Path]] = []
        self.flights_processed: list[tuple[str, dict]] = []
        self.flights_finished = 0
        self.status_out = status_out or sys.stdout
        self._stop = threading.Event()
        self.notifier = SystemdNotifier()
        self.recorder: McapRecorder | None = None
        self.reader: SerialImuReader | None = None
        self.sim = None
        self.uav: UavService | None = None
        self.jobs: PipelineJobs | None = None
        self.changes: ChangeJobs | None = None
        self.warmer: FeatureWarmer | None = None
        self.publisher: Publisher | None = None
        self.store: Store | None = None
        self.lock = DataDirLock(cfg.storage.data_dir)
        self.bus = EventBus([EventLog(log), self._on_bus_event])
        self.imu_raw: RawBatcher | None = None
        self._estimator: AttitudeEstimator | None = None
        self._last_imu_ns: int | None = None
        """Host time given to the last IMU sample recorded: the next read's samples come after it."""
        self._last_attitude_t = 0.0
        self.attitude: AttitudeEstimate | None = None
        self.bad_samples = 0
        self._started = time.monotonic()
        self._retention_now = threading.Event()
        """Set when a write hit a full disk or free space fell under the floor: retention runs at the
        supervisor's next turn (at most every RETENTION_SOONEST_S), not in up to 60 s."""
        self.disk_low = False
        self._mounting = cfg.imu.mounting()

    # -- lifecycle -----------------------------------------------------------------------------
    def request_stop(self, *_args) -> None:
        self._stop.set()

    def install_signal_handlers(self) -> None:
        signal.signal(signal.SIGTERM, self.request_stop)
        signal.signal(signal.SIGINT, self.request_stop)

    def run(self) -> int:
        try:
            self._start()
        except Exception as e:  # whatever failed, finish what was started and say why
            if not isinstance(e, StartupError):
                log.exception("start-up failed")
            log_event(log, "error", "daemon.start_failed", str(e) or type(e).__name__)
            self._shutdown()
            return 1
        self.notifier.ready(f"recording to {recordings_dir(self.cfg)}")
        log_event(log, "info", "daemon.ready", site=self.cfg.site.name, data_dir=str(self.cfg.storage.data_dir),
                  systemd=self.notifier.enabled)
        try:
            self._supervise()
        finally:
            self.notifier.stopping()
            self._shutdown()
        return 0

    def _start(self) -> None:
        cfg = self.cfg
        self._take_lock()
        rec_dir = self._prepare_recordings()
        # Always opened: retention must see every flight that still needs its recordings.
        # An unreadable file is moved aside and rebuilt from flights/: recording never waits on it.
        self.store = open_store(cfg.storage.data_dir / "slopemap.db", cfg.storage.data_dir / "flights",
                                self.bus.publish)
        self._retention(rec_dir)
        self._check_free_space(rec_dir)  # after retention, which may have made the room
        self.recorder = self._open_recorder(rec_dir)
        if cfg.mavlink.enabled:
            self._open_uav(rec_dir)
        self.recorder.start()
        if cfg.sim.imu:
            self._start_sim_imu()
        if self.uav is not None:
            if cfg.pipeline.enabled:
                self._start_jobs()
            self.uav.start()
        if cfg.zenoh.enabled:
            self._start_publisher()
        if self.changes is not None:  # a change left pending by the last run goes out on zenoh too
            self.changes.start()
        if cfg.imu.enabled:
            self._start_imu_reader()

    def _take_lock(self) -> None:
        """Before anything is opened: a second daemon on this data folder would split every record."""
        try:
            self.lock.acquire()
        except DataDirLocked as e:
            raise StartupError(str(e)) from e
        except OSError as e:
            raise StartupError(f"cannot lock the data folder {self.lock.path}: {e.strerror or e}") from e

    def _prepare_recordings(self) -> Path:
        """The recordings folder, with every leftover ``.active`` file recovered (whether there is room
        to record in is checked after the start-up retention: `_check_free_space`)."""
        cfg = self.cfg
        rec_dir = recordings_dir(cfg)
        try:
            rec_dir.mkdir(parents=True, exist_ok=True)
        except OSError as e:
            raise StartupError(f"cannot create the recordings folder {rec_dir}: {e.strerror or e}") from e
        # Recovering big leftovers can take longer than systemd's start timeout: ask for more.
        self.notifier.notify("EXTEND_TIMEOUT_USEC=120000000")
        for res in recover_active_files(rec_dir):
            level = "warning" if res.quarantined else "info"
            log_event(log, level, "recorder.recovered", path=str(res.path), messages=res.messages,
                      quarantined=res.quarantined, reason=res.reason or "")
        return rec_dir

    def _check_free_space(self, rec_dir: Path) -> None:
        """Refuse to record below the floor, but only once retention has had its chance to make room."""
        st = self.cfg.storage
        free_mib = shutil.disk_usage(rec_dir).free / 2**20
        if free_mib < st.min_free_mib:
            raise StartupError(f"only {free_mib:.0f} MiB free in {rec_dir} after retention, below "
                               f"storage.min_free_mib = {st.min_free_mib:.0f}; refusing to record (free space, "
                               "lower storage.max_disk_use_percent so retention deletes more, or lower the floor)")

    def _recording_metadata(self) -> dict[str, dict[str, str]]:
        cfg = self.cfg
        versions = package_versions()
        return {
            "slopemap": {"site": cfg.site.name, "description": cfg.site.description,
                         "config_source": cfg.source, "config_digest": cfg.digest,
                         "host": socket.gethostname(), "version": versions.get("slopemap", "")},
            "versions": versions,
            "imu": {"port": cfg.imu.port, "protocol": cfg.imu.protocol, "baud": str(cfg.imu.baud),
                    "mounting_matrix": repr(self._mounting.round(9).tolist())},
        }

    def _open_recorder(self, rec_dir: Path) -> McapRecorder:
        """The recorder with the daemon's own channels; from now on events are recorded too."""
        st = self.cfg.storage
        r = McapRecorder(rec_dir, prefix=self.cfg.site.name, split_seconds=st.split_seconds,
                         split_bytes=int(st.split_mib * 2**20), compression=st.compression,
                         flush_interval_s=st.flush_interval_s, metadata=self._recording_metadata(),
                         profile="slopemap")
        self.ch_events = r.add_channel(schemas.event_channel("/events"))
        self.ch_health = r.add_channel(schemas.health_channel("/daemon/health"))
        if self.cfg.imu.enabled:
            ch_imu_raw = r.add_channel(schemas.raw_bytes_channel("/imu/raw"))
            self.imu_raw = RawBatcher(lambda t, data: r.write(ch_imu_raw, t, data), self.cfg.imu.port)
            self.ch_imu = r.add_channel(schemas.imu_sample_channel("/imu"))
            self.ch_attitude = r.add_channel(schemas.attitude_channel("/imu/attitude"))
            self.ch_tf = r.add_channel(schemas.frame_transform_channel("/tf"))
        self.bus.add_listener(EventRecorder(r, self.ch_events))
        return r

    def _still_attitude(self) -> dict | None:
        """The machine's latest attitude while it stands still (the in-flight preview's slope)."""
        att = self.attitude
        return att.to_json_dict() if att is not None and att.stationary and not att.warming_up else None

    def _open_uav(self, rec_dir: Path) -> None:
        cfg = self.cfg
        if cfg.pipeline.enabled and cfg.pipeline.prepare_features:
            pc = cfg.pipeline
            self.warmer = FeatureWarmer(
                cfg.storage.data_dir / "flights", pc.preset, bus=self.bus, inflight=pc.inflight,
                context_of=lambda fid: inflight_metadata(cfg.images.camera_calibration, cfg.machine.marker_layout,
                                                         getattr(self.store.flight(fid), "camera_json", "")),
                capture_of=capture_lookup(self.store), attitude=self._still_attitude,
                preview_every=pc.preview_every, preview_min_period_s=pc.preview_min_period_s)
        try:
            self.uav = UavService(cfg, self.recorder, self.store, bus=self.bus, recordings_dir=rec_dir)
            self.uav.link.open()
        except (OSError, ValueError) as e:
            self.uav = None  # never started: nothing of it to stop
            raise StartupError(f"mavlink.url {cfg.mavlink.url!r}: cannot open: {e}") from e
        if self.warmer is not None:
            self.bus.add_listener(self.warmer)

    def _start_jobs(self) -> None:
        self.jobs = PipelineJobs(self.store, self.cfg.storage.data_dir / "flights", bus=self.bus,
                                 conf=self.cfg.pipeline.preset,
                                 before_process=self.warmer.stop_flight if self.warmer else None,
                                 max_attempts=self.cfg.pipeline.max_attempts, timeout_s=self.cfg.pipeline.timeout_s)
        self.bus.add_listener(self.jobs)
        memory = SiteMemory(self.cfg.storage.data_dir, self.cfg.site.name)
        memory.ensure()  # rebuilt from flights/ when missing, before any flight can end
        self.changes = ChangeJobs(memory, bus=self.bus, preset=self.cfg.pipeline.preset)
        self.changes.attach(self.jobs)  # started with the publisher listening (`_start`)
        self.jobs.start()

    def _start_imu_reader(self) -> None:
        imu = self.cfg.imu
        self.reader = SerialImuReader(
            imu.port, imu.baud, make_parser(imu.protocol), on_bytes=self._on_imu_bytes,
            on_samples=self._on_imu_samples, on_event=self._device_event,
            reconnect_interval_s=imu.reconnect_interval_s)
        self.reader.start()

    def _load_result(self, flight_id: str) -> dict | None:
        try:
            return summarise(json.loads((self.cfg.storage.data_dir / "flights" / flight_id / "report.json")
                                        .read_text()))
        except (OSError, ValueError):
            return None

    def _load_change(self, flight_id: str) -> dict | None:
        """A flight's change or refusal as written (the publisher's late joiners after a restart)."""
        if self.changes is None:
            return None
        prev = self.changes.memory.previous(flight_id)
        return change_on_disk(self.cfg.storage.data_dir / "flights", flight_id, prev.id if prev else "")

    def _start_publisher(self) -> None:
        try:
            self.publisher = Publisher(PublisherSettings.from_config(self.cfg), data_dir=self.cfg.storage.data_dir,
                                       list_flights=self.store.flights, load_result=self._load_result,
                                       load_change=self._load_change,
                                       on_reprocess=self.jobs.requeue if self.jobs else None).start()
        except Exception as e:  # remote monitoring is not worth losing the recording for
            self.publisher = None
            self.bus.publish(ZenohStartFailed(reason=str(e) or type(e).__name__))
            return
        self.bus.add_listener(self.publisher)
        self.bus.publish(ZenohStarted(key_prefix=self.cfg.key_prefix, mode=self.cfg.zenoh.mode,
                                      listen=",".join(self.cfg.zenoh.listen)))

    def _retention(self, rec_dir: Path) -> None:
        try:
            st = self.cfg.storage
            # Up to a quarter above the floor, so that one more minute of recording does not cross it again.
            deleted = apply_retention(rec_dir, st.data_dir / "flights", self.store,
                                      max_use_percent=st.max_disk_use_percent,
                                      min_free_bytes=int(st.min_free_mib * 1.25 * 2**20))
        except OSError as e:
            log_event(log, "error", "retention.failed", str(e))
            return
        for c in deleted:
            self.bus.publish(RetentionDeleted(kind=c.kind, path=str(c.path), size=c.size))

    def _on_bus_event(self, event: Event) -> None:
        """The service's own bookkeeping: what was recorded and processed, when to run retention, and
        when to stop."""
        if isinstance(event, (PhotoWaitingForSpace, FlightRecordRetry)):
            self._retention_now.set()
            return
        if isinstance(event, FlightRecorded):
            self.flights_recorded.append((event.flight, event.path))
            if self.jobs is None:
                self._flight_finished(event.flight)
            return
        if isinstance(event, (FlightGroundOnly, FlightNoPhotos)):  # recorded, and never processed
            self._flight_finished(event.flight)
            return
        result = job_result(event)
        if result is not None:
            self.flights_processed.append((event.flight, result))
            self._flight_finished(event.flight)

    def _device_event(self, level: str, name: str, fields: dict) -> None:
        """The drivers' callback: their reports onto the bus."""
        self.bus.publish(DeviceEvent.of(level, name, fields))

    def _publish_uav_state(self) -> None:
        uav, pub = self.uav, self.publisher
        if pub is None or uav.heartbeat is None:
            return
        hb = uav.heartbeat
        pub.publish_uav_state(hb.system_id, uav_state_fields(
            system_id=hb.system_id, link_up=uav.link.link_up, heartbeat=hb, position=uav.position,
            landed_state=uav.landed_state, flight=uav.tracker.flight))

    def _flight_finished(self, flight_id: str) -> None:
        """A flight is through everything this daemon does with it (recorded, and processed if enabled)."""
        self.flights_finished += 1
        if self.stop_after_flights and self.flights_finished >= self.stop_after_flights:
            log_event(log, "info", "daemon.flights_done", flights=self.flights_finished)
            self.request_stop()

    def _start_sim_imu(self) -> None:
        from slopemap.drivers.sim.imu import SimImuSettings, SimulatedImu

        s = self.cfg.sim
        self.sim = SimulatedImu(s.imu_link, SimImuSettings(
            protocol=s.imu_protocol, roll_deg=s.roll_deg, pitch_deg=s.pitch_deg, yaw_deg=s.yaw_deg)).start()
        self.bus.publish(SimImuStarted(link=s.imu_link, protocol=s.imu_protocol, roll_deg=s.roll_deg,
                                       pitch_deg=s.pitch_deg))

    def _shutdown(self) -> None:
        if self.reader is not None:
            self.reader.stop()
        if self.imu_raw is not None:
            self.imu_raw.flush()
        if self.sim is not None:
            self.sim.stop()
        if self.jobs is not None:
            self.jobs.stop()
        if self.changes is not None:
            self.changes.stop()
        if self.uav is not None:
            self.uav.stop()
        if self.warmer is not None:
            self.warmer.stop()
        if self.recorder is not None:
            if self.reader is not None:
                self.bus.publish(DaemonStopping(reader=self._reader_fields()))
            self.recorder.stop()
            snap = self.recorder.snapshot()
            log_event(log, "info", "recorder.stopped", messages=snap.messages, dropped=snap.dropped,
                      files=snap.files_finished, error=snap.error or "")
        if self.publisher is not None:
            self.publisher.close()
        if self.store is not None:
            self.store.close()
        self.lock.release()

    # -- data path (reader thread) -------------------------------------------------------------
    def _on_imu_bytes(self, data: bytes, t_ns: int) -> None:
        self.imu_raw.add(data, t_ns)

    def _on_imu_samples(self, samples, t_ns: int) -> None:
        rec = self.recorder
        est = self._estimator
        if est is None:
            rate = self.cfg.imu.rate_hz or SAMPLE_RATES_HZ.get(samples[0].protocol, 100.0)
            est = self._estimator = AttitudeEstimator(
                rate, self._mounting, self.cfg.imu.stationary_window_s, self.cfg.imu.stationary_gyro_dps,
                self.cfg.imu.stationary_accel_g)
            self.bus.publish(ImuProtocol(protocol=samples[0].protocol, rate_hz=rate))
        # A read can hold several frames; sample_times stamps them back from the read time, never
        # before the previous read's last sample.
        times = sample_times(t_ns, len(samples), int(1e9 / est.rate_hz), self._last_imu_ns)
        self._last_imu_ns = times[-1]
        for s, t_s in zip(samples, times):
            try:
                rec.write(self.ch_imu, t_s, schemas.encode_json(s.to_json_dict()))
            except schemas.EncodingError as e:
                self.bad_samples += 1
                log.warning("IMU sample not recordable (%s); its raw bytes are kept", e)
            est.update(s)
        now = time.monotonic()
        if now - self._last_attitude_t >= ATTITUDE_PERIOD_S:
            self._last_attitude_t = now
            att = est.estimate()
            if att is not None:
                self.attitude = att
                att_json = att.to_json_dict()
                rec.write(self.ch_attitude, t_ns, schemas.encode_json(att_json))
                if self.publisher is not None:
                    self.publisher.publish_attitude(att_json)
                rec.write(self.ch_tf, t_ns, schemas.frame_transform_message(t_ns, "world", "machine",
                                                                             machine_in_world(att.quaternion)))

    # -- supervision (main thread) -------------------------------------------------------------
    def _reader_fields(self) -> dict:
        rd = self.reader
        if rd is None:
            return {}
        ps = rd.parser.stats
        return {"imu_connected": rd.stats.connected, "imu_bytes": rd.stats.bytes, "imu_samples": rd.stats.samples,
                "imu_dropped": ps.dropped, "imu_bad_frames": ps.bad_frames,
                "imu_discarded_bytes": ps.discarded_bytes, "imu_disconnects": rd.stats.disconnects,
                # The loss counters under one name each (the bench and the monitor read these):
                "dropped": ps.dropped, "bad_frames": ps.bad_frames,
                "recorder_dropped": imu_recorder_dropped(self.recorder.snapshot())}

    def _uav_fields(self) -> dict:
        if self.uav is None:
            return {}
        st = self.uav.link.stats
        return {"link_up": self.uav.link.link_up, "messages": st.messages, "bad_data": st.bad_data,
                "bytes": st.bytes, "flight_state": self.uav.tracker.state,
                "clock_offset_s": self.uav.clock_offset_s()}

    def healthy(self) -> tuple[bool, str]:
        """Whether every worker is alive and making progress; the watchdog is petted only then."""
        now = time.monotonic()
        rec = self.recorder
        if rec is None:
            return False, "no recorder"
        snap = rec.snapshot()
        if not rec.alive:
            return False, "recorder thread died"
        if snap.last_write_monotonic and snap.queue_depth and now - snap.last_write_monotonic > 10:
            return False, "recorder stalled (queue not draining for 10 s)"
        if self.reader is not None:
            if not self.reader.alive:
                return False, "IMU reader thread died"
            if now - self.reader.stats.last_loop_monotonic > 10:
                return False, "IMU reader stalled for 10 s"
        if self.uav is not None:
            if not self.uav.alive:
                return False, "MAVLink reader or photo retriever thread died"
            if now - self.uav.link.stats.last_loop_monotonic > 10:
                return False, "MAVLink reader stalled for 10 s"
        if self.jobs is not None and not self.jobs.alive:
            return False, "pipeline job thread died"
        return True, "ok"

    def _supervise(self) -> None:
        next_health = next_status = next_watchdog = time.monotonic()
        next_retention = next_health + RETENTION_PERIOD_S
        last_samples, last_t = 0, time.monotonic()
        self.imu_rate_hz = 0.0
        deadline = time.monotonic() + self.duration_s if self.duration_s else None
        while not self._stop.wait(0.1):
            now = time.monotonic()
            if deadline is not None and now >= deadline:
                log_event(log, "info", "daemon.duration_reached", seconds=self.duration_s)
                break
            if self.imu_raw is not None:
                self.imu_raw.flush_if_due(time.time_ns())
            if self.uav is not None:
                self.uav.tick()
                self._publish_uav_state()
            last_retention = next_retention - RETENTION_PERIOD_S
            urgent = self._retention_now.is_set() and now - last_retention >= RETENTION_SOONEST_S
            if now >= next_retention or urgent:
                self._retention_now.clear()
                next_retention = now + RETENTION_PERIOD_S
                self._retention(recordings_dir(self.cfg))
            if now >= next_health:
                next_health += HEALTH_PERIOD_S
                if self.reader is not None:
                    n = self.reader.stats.samples
                    self.imu_rate_hz = (n - last_samples) / max(1e-6, now - last_t)
                    last_samples, last_t = n, now
                self._write_health(now)
            ok, why = self.healthy()
            if self.notifier.watchdog_interval_s and now >= next_watchdog:
                next_watchdog = now + self.notifier.watchdog_interval_s
                if ok:
                    self.notifier.watchdog()
                else:
                    log_event(log, "error", "daemon.unhealthy", why)
            if self.status_interval_s and now >= next_status:
                next_status = now + self.status_interval_s
                self._print_status()

    def _write_health(self, now: float) -> None:
        snap = self.recorder.snapshot()
        health = {"uptime_s": round(now - self._started, 3), "imu_rate_hz": round(self.imu_rate_hz, 2),
                  "recorder": {"messages": snap.messages, "bytes": snap.bytes, "dropped": snap.dropped,
                               "dropped_by_topic": dict(snap.dropped_by_topic),
                               "queue_depth": snap.queue_depth, "file": str(snap.current_path or ""),
                               "error": snap.error or ""},
                  "imu": self._reader_fields(),
                  "uav": self._uav_fields(),
                  **self._disk_fields()}
        self.recorder.write(self.ch_health, time.time_ns(), schemas.encode_json(health))
        if self.publisher is not None:
            self.publisher.publish_health(health)

    def _disk_fields(self) -> dict:
        """Free space and the ``disk_low`` state, published (``disk.low``/``disk.ok``) as it changes."""
        st = self.cfg.storage
        threshold = max(st.disk_low_mib, st.min_free_mib)
        free_mib = shutil.disk_usage(recordings_dir(self.cfg)).free / 2**20
        low = free_mib < threshold
        if free_mib < st.min_free_mib:  # the recorder is about to fail, if it has not: make room now
            self._retention_now.set()
        if low != self.disk_low:
            self.disk_low = low
            kind = DiskLow if low else DiskOk
            self.bus.publish(kind(free_mib=round(free_mib, 1), threshold_mib=threshold))
        return {"disk_free_mib": round(free_mib, 1), "disk_low": low, "disk_low_mib": threshold}

    def status_line(self) -> str:
        snap = self.recorder.snapshot()
        parts = []
        if self.reader is not None:
            rd = self.reader
            state = "connected" if rd.stats.connected else "NOT CONNECTED"
            ps = rd.parser.stats
            parts.append(f"imu {state} {self.imu_rate_hz:6.1f} Hz dropped {ps.dropped} bad {ps.bad_frames} "
                         f"unrecorded {imu_recorder_dropped(snap)}")
            att = self.attitude
            if att is not None:
                parts.append(f"ahrs roll {att.roll_deg:+6.2f}° pitch {att.pitch_deg:+6.2f}° yaw {att.yaw_deg:+7.2f}°")
                g = att.gravity
                if g is not None:
                    parts.append(f"still: roll {g.roll_deg:+7.3f}±{g.roll_sem_deg:.3f}° "
                                 f"pitch {g.pitch_deg:+7.3f}±{g.pitch_sem_deg:.3f}° ({g.window_s:.0f} s)")
                elif att.warming_up:
                    parts.append("settling (filling the stillness window)")
                else:
                    parts.append("MOVING: no stationary gravity estimate")
        if self.uav is not None:
            parts.append(self.uav.status_line())
        parts.append(f"rec {snap.messages} msgs dropped {snap.dropped} → {snap.current_path}")
        return " | ".join(parts)

    def _print_status(self) -> None:
        print(self.status_line(), file=self.status_out, flush=True)
