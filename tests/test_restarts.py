"""Every durable state resumes after a restart; processing is bounded; a lost database is rebuilt.

Real parts: a real sqlite file, real pipeline children (a Python that hangs, ignoring SIGTERM), the
real daemon as a child process over a corrupt database, real UDP sockets on 127.0.0.1.
"""

import json
import os
import sqlite3
import sys
import threading
import time
import zlib

from harness.config import uav_config
from harness.daemon import Daemon
from harness.net import free_udp_port
from mcap.writer import Writer

from slopemap.core import flight_record as fr
from slopemap.daemon import jobs as jobs_mod
from slopemap.daemon.config import load_config
from slopemap.daemon.flights import Flight, TrackerKind
from slopemap.daemon.jobs import PipelineJobs
from slopemap.daemon.lifecycle import (ClockOffset, DatabaseRebuilt, EventBus, FlightFailed, FlightRecorded,
                                       FlightRetry, FlightState)
from slopemap.daemon.recorder import McapRecorder
from slopemap.daemon.store import Store
from slopemap.daemon.store_recovery import open_store
from slopemap.daemon.uav import UavService
from slopemap.drivers.mavlink.telemetry import CameraImageCaptured

S = 1_000_000_000


def wait(cond, timeout: float = 20.0) -> bool:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if cond():
            return True
        time.sleep(0.05)
    return bool(cond())


def cap(index: int, t_s: float) -> CameraImageCaptured:
    return CameraImageCaptured(1, 100, 0, int(t_s * 1e6), 0, 35.0, 139.0, 50.0, 20.0, (1, 0, 0, 0), index, 1,
                               f"mftp://[;comp=100]/DCIM/IMG_{index:04d}.JPG")


# -- processing: attempts and timeouts ---------------------------------------------------------------
HANG = ("import os, signal, sys, time\n"
        "signal.signal(signal.SIGTERM, signal.SIG_IGN)\n"
        "open(sys.argv[1], 'a').write(f'{os.getpid()}\\n')\n"
        "time.sleep(600)\n")


def _jobs(tmp_path, **kw):
    store = Store(tmp_path / "slopemap.db")
    events = []
    jobs = PipelineJobs(store, tmp_path / "flights", bus=EventBus([events.append]), **kw)
    return store, jobs, events


def test_a_flight_found_in_processing_after_3_crashed_attempts_is_failed_with_the_reason(tmp_path):
    store, jobs, events = _jobs(tmp_path)
    store.upsert_flight(id="F", system_id=1, start_ns=0, state=FlightState.RECORDED)
    for _ in range(3):  # three starts, each killed with the daemon (nothing ended the attempt)
        store.start_attempt("F")
        store.set_flight_state("F", FlightState.PROCESSING)
    jobs.start()
    try:
        assert wait(lambda: store.flight("F").state == FlightState.FAILED)
        assert "never finished in 3 attempts" in store.flight("F").reason
        assert [e for e in events if isinstance(e, FlightFailed)]
    finally:
        jobs.stop()
        store.close()


def test_a_hung_pipeline_child_is_killed_counted_and_retried_then_failed(tmp_path, monkeypatch):
    pids = tmp_path / "pids"
    hang = tmp_path / "hang.py"
    hang.write_text(HANG)
    monkeypatch.setattr(jobs_mod, "child_command", lambda record, out, conf, batch=False: [sys.executable, str(hang), str(pids)])
    (tmp_path / "flights" / "F" / "photos").mkdir(parents=True)
    store, jobs, events = _jobs(tmp_path, max_attempts=2, timeout_s=lambda photos: 1.0 + photos, kill_grace_s=0.5)
    (tmp_path / "flights" / "F" / "photos" / "0001.jpg").write_bytes(b"x")
    store.upsert_flight(id="F", system_id=1, start_ns=0, state=FlightState.RECORDED)
    jobs.start()
    try:
        assert wait(lambda: store.flight("F").state == FlightState.FAILED, 30)
        row = store.flight("F")
        assert "timed out after 2 s (1 photos) and was killed" in row.reason and row.attempts == 2
        [retry] = [e for e in events if isinstance(e, FlightRetry)]
        assert retry.attempt == 1 and retry.max_attempts == 2
        for pid in map(int, pids.read_text().split()):
            assert wait(lambda: not _alive(pid), 5), f"hung child {pid} still running"
    finally:
        jobs.stop()
        store.close()


def test_a_clean_stop_mid_processing_is_not_a_crashed_attempt(tmp_path, monkeypatch):
    hang = tmp_path / "hang.py"
    hang.write_text(HANG)
    monkeypatch.setattr(jobs_mod, "child_command",
                        lambda record, out, conf, batch=False: [sys.executable, str(hang), str(tmp_path / "pids")])
    store, jobs, _ = _jobs(tmp_path, kill_grace_s=0.5)
    store.upsert_flight(id="F", system_id=1, start_ns=0, state=FlightState.RECORDED)
    jobs.start()
    try:
        assert wait(lambda: (tmp_path / "pids").exists())
    finally:
        jobs.stop()
    row = store.flight("F")
    assert row.state == FlightState.PROCESSING and row.attempts == 0
    assert wait(lambda: not _alive(int((tmp_path / "pids").read_text())), 5)  # the child did not outlive it
    store.close()


def test_a_ctrl_c_meant_for_the_daemon_does_not_reach_the_pipeline_child(tmp_path):
    """The child has its own session: a terminal's SIGINT to the daemon's process group would kill it,
    and a killed child counts as a crashed attempt (three Ctrl-Cs would fail the flight)."""
    child = jobs_mod.spawn_low_priority([sys.executable, "-c", "import time; time.sleep(30)"])
    try:
        assert os.getpgid(child.pid) != os.getpgid(0) and os.getsid(child.pid) == child.pid
    finally:
        jobs_mod.signal_group(child, 9)
        child.wait(10)


def test_a_kill_reaches_the_pipeline_childs_own_workers(tmp_path):
    pids = tmp_path / "pids"
    code = ("import subprocess, sys, time\n"
            f"w = subprocess.Popen([sys.executable, '-c', 'import time; time.sleep(60)'])\n"
            f"open({str(pids)!r}, 'w').write(str(w.pid))\n"
            "time.sleep(60)\n")
    child = jobs_mod.spawn_low_priority([sys.executable, "-c", code])
    assert wait(lambda: pids.exists() and pids.read_text())
    worker = int(pids.read_text())
    jobs_mod.signal_group(child, 9)
    child.wait(10)
    assert wait(lambda: not _alive(worker), 10), "the child's worker outlived the kill"


def test_the_jobs_thread_survives_a_store_that_cannot_be_written(tmp_path, monkeypatch):
    """A database on a full disk: the job is tried again later, the thread (and the watchdog) live on."""
    store, jobs, _ = _jobs(tmp_path)
    store.upsert_flight(id="F", system_id=1, start_ns=0, state=FlightState.RECORDED)
    calls = []

    def full(flight_id):
        calls.append(flight_id)
        raise sqlite3.OperationalError("database or disk is full")

    monkeypatch.setattr(store, "start_attempt", full)
    monkeypatch.setattr(jobs_mod, "JOB_ERROR_PAUSE_S", 0.1)
    jobs.start()
    try:
        assert wait(lambda: len(calls) >= 2), "the job was not tried again"
        assert jobs.alive
    finally:
        jobs.stop()
        store.close()


def test_no_pipeline_child_starts_once_the_daemon_is_stopping(tmp_path, monkeypatch):
    """stop() during the feature warmer's hand-over (up to seconds): the child must not start after."""
    started = []
    monkeypatch.setattr(jobs_mod, "spawn_low_priority", lambda *a, **k: started.append(a) or 1 / 0)
    in_hook, release = threading.Event(), threading.Event()

    def hook(flight_id):
        in_hook.set()
        release.wait(10)

    store, jobs, _ = _jobs(tmp_path, before_process=hook)
    store.upsert_flight(id="F", system_id=1, start_ns=0, state=FlightState.RECORDED)
    jobs.start()
    assert in_hook.wait(10)
    stopper = threading.Thread(target=jobs.stop, kwargs={"timeout": 10})
    stopper.start()
    assert wait(lambda: jobs._stop.is_set(), 5)
    release.set()
    stopper.join(15)
    assert not started and store.flight("F").state == FlightState.RECORDED and store.flight("F").attempts == 0
    store.close()


def _alive(pid: int) -> bool:
    try:
        os.waitpid(pid, os.WNOHANG)
    except ChildProcessError:
        pass
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    return not open(f"/proc/{pid}/stat").read().split(") ")[1].startswith("Z")


# -- an unreadable database ---------------------------------------------------------------------------
def _record(path, **meta):
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "wb") as f:
        w = Writer(f)
        w.start(profile="slopemap", library="test")
        w.add_metadata(fr.META_FLIGHT, fr.FlightMetadata(**meta).to_record())
        w.finish()


def _flights_dir(tmp_path):
    flights = tmp_path / "data" / "flights"
    _record(flights / "20260101T100000Z-s1" / "flight.mcap", id="20260101T100000Z-s1", system_id=1,
            start_ns=1767261600 * S, end_ns=1767261900 * S)
    (flights / "20260101T100000Z-s1" / "report.json").write_text(json.dumps({"status": "ok"}))
    _record(flights / "20260101T110000Z-s1" / "flight.mcap", id="20260101T110000Z-s1", system_id=1,
            start_ns=1767265200 * S, end_ns=1767265500 * S)
    (flights / "20260101T120000Z-s1" / "photos").mkdir(parents=True)
    (flights / "20260101T120000Z-s1" / "photos" / "0001_IMG.JPG").write_bytes(b"jpeg")
    return flights


def test_a_corrupt_database_is_moved_aside_and_rebuilt_from_the_flight_folders(tmp_path):
    flights = _flights_dir(tmp_path)
    db = tmp_path / "data" / "slopemap.db"
    junk = b"this is not a database, it is what a power cut left" * 100
    db.write_bytes(junk)
    events = []
    store = open_store(db, flights, events.append)
    try:
        states = {f.id: f.state for f in store.flights()}
        assert states == {"20260101T100000Z-s1": FlightState.DONE, "20260101T110000Z-s1": FlightState.RECORDED,
                          "20260101T120000Z-s1": FlightState.FAILED}
        assert store.flight("20260101T110000Z-s1").end_ns == 1767265500 * S
        assert "capture list is lost" in store.flight("20260101T120000Z-s1").reason
        [moved] = list(db.parent.glob("slopemap.db.corrupt-*"))
        assert moved.read_bytes() == junk                      # kept as it was, never deleted
        [ev] = [e for e in events if isinstance(e, DatabaseRebuilt)]
        assert ev.flights == 3 and "not a database" in ev.reason
    finally:
        store.close()
    reopened = Store(db)  # the new file is a good one
    assert len(reopened.flights()) == 3
    reopened.close()


def test_the_daemon_records_over_a_corrupt_database(tmp_path):
    _flights_dir(tmp_path)
    db = tmp_path / "data" / "slopemap.db"
    db.write_bytes(b"\x00garbage" * 512)
    d = Daemon(uav_config(tmp_path, free_udp_port()))
    try:
        assert d.wait_for("daemon.ready", 60), d.log()
        assert "store.rebuilt" in d.log()
        rec = tmp_path / "data" / "recordings"
        assert wait(lambda: list(rec.glob("*.mcap.active")), 30), d.log()
        [active] = rec.glob("*.mcap.active")
        size = active.stat().st_size
        assert wait(lambda: active.stat().st_size > size, 30), d.log()   # recording, as ever
    finally:
        assert d.terminate() == 0, d.log()
    assert list(rec.glob("*.mcap")), d.log()
    assert {f.id for f in Store(db).flights()} >= {"20260101T110000Z-s1"}


# -- the UAV side: open, landed and images_complete flights ---------------------------------------------
def _uav(tmp_path, setup=None):
    cfg = load_config(uav_config(tmp_path, free_udp_port()))
    data = cfg.storage.data_dir
    (data / "recordings").mkdir(parents=True)
    store = Store(data / "slopemap.db")
    if setup is not None:
        setup(store)
    recorder = McapRecorder(data / "recordings", prefix="t")
    events = []
    uav = UavService(cfg, recorder, store, bus=EventBus([events.append]), recordings_dir=data / "recordings")
    return uav, store, recorder, events


def test_every_open_and_landed_flight_resumes(tmp_path):
    def setup(store):
        store.upsert_flight(id="OLD", system_id=1, start_ns=100 * S, state=FlightState.IN_AIR)
        store.upsert_flight(id="NEW", system_id=1, start_ns=900 * S, state=FlightState.ARMED)
        store.upsert_flight(id="L", system_id=1, start_ns=10 * S, end_ns=50 * S, state=FlightState.LANDED,
                            image_count_at_start=0, image_count_at_end=3)
        store.add_capture("L", cap(0, 11))
        store.add_capture("L", cap(2, 13))
        store.expect_capture("L", 1)

    uav, store, recorder, events = _uav(tmp_path, setup)
    try:
        old = store.flight("OLD")
        assert old.state == FlightState.LANDED and old.end_ns == 900 * S and "NEW" in old.reason
        assert uav.tracker.flight.id == "NEW"
        # A re-requested capture answered after the restart joins the landed flight, not the open one.
        evs = uav.tracker.on_capture(cap(1, 12), time.time_ns())
        assert [(e.kind, e.flight.id) for e in evs] == [(TrackerKind.CAPTURE, "L")]
        uav._handle_flight_events(evs)
        assert [c.capture is not None for c in store.captures("L")] == [True, True, True]
    finally:
        store.close()
        recorder.stop()


def test_a_new_flight_never_merges_into_an_older_row_with_the_same_id(tmp_path):
    def setup(store):
        store.upsert_flight(id="20260101T100000Z-s1", system_id=1, start_ns=0, state=FlightState.DONE)

    uav, store, recorder, events = _uav(tmp_path, setup)
    try:
        f = Flight("20260101T100000Z-s1", 1, 5 * S)  # the clock stepped back onto the older flight's second
        uav._on_flight_state(TrackerKind.STARTED, f, {})
        assert f.id == "20260101T100000Z-s1-2"
        assert store.flight("20260101T100000Z-s1-2").state == FlightState.ARMED
        assert store.flight("20260101T100000Z-s1").state == FlightState.DONE
    finally:
        store.close()
        recorder.stop()


def test_images_complete_is_recorded_after_a_restart_without_holding_up_the_start(tmp_path):
    now = time.time_ns()

    photo = tmp_path / "IMG_0000.JPG"
    photo.write_bytes(b"\xff\xd8" + bytes(100) + b"\xff\xd9")

    def setup(store):
        store.upsert_flight(id="IC", system_id=1, start_ns=now - 60 * S, end_ns=now, state=FlightState.IMAGES_COMPLETE)
        store.add_capture("IC", cap(0, (now - 30 * S) / S))  # one photo: a flight without any ends `no_photos`
        store.photo_done("IC", 0, str(photo), photo.stat().st_size, zlib.crc32(photo.read_bytes()))

    uav, store, recorder, events = _uav(tmp_path, setup)
    recorder.start()
    try:
        t0 = time.monotonic()
        uav.start()
        assert time.monotonic() - t0 < 2.0  # the record waits for the recorder: not on the main thread
        assert wait(lambda: store.flight("IC").state == FlightState.RECORDED, 30)
        assert [e for e in events if isinstance(e, FlightRecorded)]
    finally:
        uav.stop()
        store.close()
        recorder.stop()


# -- clocks ---------------------------------------------------------------------------------------------
def test_a_host_clock_far_from_gps_time_is_reported_once_and_recorded(tmp_path):
    uav, store, recorder, events = _uav(tmp_path)
    try:
        assert uav._record_metadata()["clock"]["gps_minus_host_s"] == "unknown"
        host = time.time_ns()
        for i in range(3):  # the site computer booted 3 h in the past (no RTC)
            uav.link.clock.on_system_time((host + 3 * 3600 * S) // 1000 + i * 1_000_000, 1000 * i, host + i * S)
            uav.tick()
        [ev] = [e for e in events if isinstance(e, ClockOffset)]
        assert abs(ev.offset_s - 3 * 3600) < 1 and ev.threshold_s == 2.0
        assert abs(float(uav._record_metadata()["clock"]["gps_minus_host_s"]) - 3 * 3600) < 1
        assert abs(uav.clock_offset_s() - 10800) < 1
    finally:
        store.close()
        recorder.stop()


def test_the_record_wait_is_bounded_when_the_wall_clock_steps_back():
    from slopemap.daemon.uav import wait_for_window

    done = threading.Event()
    t0 = time.monotonic()
    threading.Thread(target=lambda: (wait_for_window(time.time_ns() + 3600 * S, 0.5), done.set()), daemon=True).start()
    assert done.wait(10) and time.monotonic() - t0 < 5


def test_raw_batches_flush_on_time_whatever_the_wall_clock_does():
    from slopemap.daemon.rawlog import RawBatcher

    written = []
    raw = RawBatcher(lambda t, data: written.append(t), "test", max_age_s=0.05)
    t_wall = time.time_ns()
    raw.add(b"a", t_wall)
    raw.add(b"b", t_wall - 3600 * S)    # the wall clock stepped back an hour
    assert wait(lambda: raw.flush_if_due() or written, 5)
    assert written == [t_wall]          # stamped with the first bytes' wall time
