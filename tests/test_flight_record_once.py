"""The flight record is written once per flight, whoever reaches it first.

A restarted daemon rebuilds the records of flights it finds in ``images_complete`` while its photo
retriever is already running and may finish (and record) a flight itself. The lifecycle refuses a
second ``recorded`` → ``recorded`` move, so the late writer must see that the flight has moved on
instead of writing the record again and failing the start-up.
"""

import time

from harness.config import uav_config
from harness.net import free_udp_port
from harness.timing import wait_for

from slopemap.daemon.config import load_config
from slopemap.daemon.lifecycle import EventBus, FlightNoPhotos, FlightRecorded, FlightState
from slopemap.daemon.recorder import McapRecorder
from slopemap.daemon.store import Store
from slopemap.daemon.uav import UavService


def _service(tmp_path):
    cfg = load_config(uav_config(tmp_path, free_udp_port()))
    data = cfg.storage.data_dir
    (data / "recordings").mkdir(parents=True)
    store = Store(data / "slopemap.db")
    recorder = McapRecorder(data / "recordings", prefix="t")
    events = []
    bus = EventBus([events.append])
    uav = UavService(cfg, recorder, store, bus=bus, recordings_dir=data / "recordings")
    return uav, store, recorder, events


def test_a_flight_already_recorded_is_not_recorded_again(tmp_path):
    uav, store, recorder, events = _service(tmp_path)
    try:
        start = time.time_ns() - int(600e9)
        store.upsert_flight(id="F1", system_id=1, start_ns=start, end_ns=start + int(60e9),
                            state=FlightState.RECORDED)
        uav._on_images_complete("F1")        # the start-up pass, late: the retriever recorded it
        assert store.flight("F1").state == FlightState.RECORDED
        assert not (uav.flights_dir / "F1" / "flight.mcap").exists()
        assert not [e for e in events if isinstance(e, FlightRecorded)]
    finally:
        store.close()
        recorder.stop()


def test_a_flight_in_images_complete_is_recorded_by_the_first_caller(tmp_path):
    uav, store, recorder, events = _service(tmp_path)
    try:
        start = time.time_ns() - int(600e9)
        store.upsert_flight(id="F2", system_id=1, start_ns=start, end_ns=start + int(60e9),
                            state=FlightState.IMAGES_COMPLETE)
        uav._on_images_complete("F2")
        uav._on_images_complete("F2")        # the second caller finds it recorded
        # Without a photo the record is kept and the flight ends `no_photos` (never processed).
        assert store.flight("F2").state == FlightState.NO_PHOTOS
        assert (uav.flights_dir / "F2" / "flight.mcap").exists()
        assert len([e for e in events if isinstance(e, (FlightRecorded, FlightNoPhotos))]) == 1
    finally:
        store.close()
        recorder.stop()


def test_a_record_that_fails_for_a_reason_space_cannot_fix_is_failed_after_a_few_tries(tmp_path, monkeypatch):
    """A disk-full record is retried for as long as it takes (its recordings stay protected); a record
    whose bytes fail the same way each time must not pin those recordings for ever."""
    from slopemap.daemon import uav as uav_mod
    from slopemap.daemon.lifecycle import FlightFailed, FlightRecordRetry

    monkeypatch.setattr(uav_mod, "RECORD_RETRY_FIRST_S", 0.01)
    monkeypatch.setattr(uav_mod, "RECORD_MAX_FAILURES", 3)
    monkeypatch.setattr(uav_mod, "write_flight_record", lambda *a, **k: (_ for _ in ()).throw(ValueError("bad capture")))
    uav, store, recorder, events = _service(tmp_path)
    try:
        start = time.time_ns() - int(600e9)
        store.upsert_flight(id="F3", system_id=1, start_ns=start, end_ns=start + int(60e9),
                            state=FlightState.IMAGES_COMPLETE)
        uav._on_images_complete("F3")
        wait_for(lambda: store.flight("F3").state == FlightState.FAILED, 20, "the flight to be failed")
        assert "bad capture" in store.flight("F3").reason
        assert len([e for e in events if isinstance(e, FlightRecordRetry)]) == 2
        assert len([e for e in events if isinstance(e, FlightFailed)]) == 1
    finally:
        store.close()
        recorder.stop()


def test_a_new_flight_never_takes_the_folder_of_a_flight_whose_row_was_lost(tmp_path):
    """After a database was lost, a folder can outlive its row: its photos must not join a new flight."""
    store = Store(tmp_path / "slopemap.db")
    try:
        (tmp_path / "flights" / "20261216T101500Z-s1").mkdir(parents=True)
        store.upsert_flight(id="20261216T101500Z-s1-2", system_id=1, start_ns=0, state=FlightState.DONE)
        assert store.unused_flight_id("20261216T101500Z-s1", tmp_path / "flights") == "20261216T101500Z-s1-3"
        assert store.unused_flight_id("20261216T101501Z-s1", tmp_path / "flights") == "20261216T101501Z-s1"
    finally:
        store.close()


def test_the_photos_a_lost_link_missed_are_expected_before_the_flight_is_landed(tmp_path):
    """The retriever records a `landed` flight as soon as none of its rows is pending: the captures the
    camera's count says are missing must be rows by then, or the flight is recorded without them."""
    from slopemap.daemon.flights import Flight, TrackerKind
    from slopemap.drivers.mavlink.telemetry import CameraImageCaptured

    uav, store, recorder, _ = _service(tmp_path)
    try:
        t0 = time.time_ns() - int(120e9)
        caps = {i: CameraImageCaptured(1, 100, 0, 0, 0, 35.0, 139.0, 50.0, 20.0, (1, 0, 0, 0), i, 1,
                                       f"/DCIM/IMG_{i:04d}.JPG") for i in (0, 1, 2)}
        f = Flight("F4", 1, t0, end_ns=t0 + int(60e9), image_count_at_start=0, image_count_at_end=5, captures=caps)
        store.upsert_flight(id="F4", system_id=1, start_ns=t0, state=FlightState.ARMED)
        for c in caps.values():
            store.add_capture("F4", c)
        seen_when_landed = []
        upsert = store.upsert_flight

        def watching(**kw):
            if kw["state"] == FlightState.LANDED:
                seen_when_landed.extend(r.image_index for r in store.captures(kw["id"]))
            return upsert(**kw)

        store.upsert_flight = watching
        uav._on_flight_state(TrackerKind.LANDED, f, {})
        assert seen_when_landed == [0, 1, 2, 3, 4]
    finally:
        store.close()
        recorder.stop()
