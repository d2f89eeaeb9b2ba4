"""Real cameras and autopilots, not the reference ones: indexes from 1, counted failed shots, photos
padded after the JPEG end marker, bare file names, http URLs, empty URLs, armings that never leave
the ground, flights without a camera, and a real ArduSub log replayed at the daemon over UDP."""

import sqlite3
import threading
from pathlib import Path

import pytest

from slopemap.daemon.flights import Flight, FlightTracker
from slopemap.daemon.lifecycle import FlightState
from slopemap.daemon.photos import FileUrl, parse_file_url
from slopemap.drivers.mavlink.telemetry import CameraCaptureStatus, CameraImageCaptured, ExtendedSysState, Heartbeat
from slopemap.drivers.sim.faults import CameraQuirks
from slopemap.drivers.sim.uav import SimulatedUav, ground_arming_mission, survey_mission

from harness.config import uav_config
from harness.daemon import Daemon
from harness.net import free_udp_port
from harness.shared_data import shared_file
from harness.tlog import replay_tlog, tlog_frames

S = 1_000_000_000


def cap(index: int, url: str = "", result: int = 1) -> CameraImageCaptured:
    return CameraImageCaptured(1, 100, 0, 0, 0, 35.0, 139.0, 50.0, 20.0, (1, 0, 0, 0), index, result, url)


# -- file_url forms -------------------------------------------------------------------------------
@pytest.mark.parametrize("url, want", [
    ("mftp://[;comp=101]/DCIM/IMG_0001.JPG", FileUrl("ftp", "/DCIM/IMG_0001.JPG", 101)),
    ("mftp://;comp=101/DCIM/IMG_0001.JPG", FileUrl("ftp", "/DCIM/IMG_0001.JPG", 101)),
    ("mftp:///DCIM/IMG_0001.JPG", FileUrl("ftp", "/DCIM/IMG_0001.JPG", 100)),
    ("/DCIM/IMG_0001.JPG", FileUrl("ftp", "/DCIM/IMG_0001.JPG", 100)),
    ("DJI_0003.JPG", FileUrl("relative", "DJI_0003.JPG", 100)),
    ("100MEDIA/DJI_0003.JPG", FileUrl("relative", "100MEDIA/DJI_0003.JPG", 100)),
    ("mftp://DCIM/DJI_0003.JPG", FileUrl("relative", "DCIM/DJI_0003.JPG", 100)),
    ("http://127.0.0.1:8080/DCIM/a.jpg", FileUrl("http", "http://127.0.0.1:8080/DCIM/a.jpg", 100)),
    ("HTTPS://cam.local/a.jpg", FileUrl("http", "HTTPS://cam.local/a.jpg", 100)),
    ("rtsp://cam/x/IMG_9.JPG", FileUrl("relative", "IMG_9.JPG", 100)),
    ("", FileUrl("none", "", 100)),
    ("\0\0", FileUrl("none", "", 100)),
])
def test_every_file_url_form_has_a_kind_and_none_raises(url, want):
    assert parse_file_url(url, 100) == want


# -- image_count and the captures' own indexes ---------------------------------------------------
def fly_captures(indexes, count_at_start: int, count_at_end: int) -> Flight:
    tr = FlightTracker()
    tr.on_capture_status(CameraCaptureStatus(1, 100, count_at_start, 0), 0)
    tr.on_heartbeat(Heartbeat(1, 1, 2, 3, 128, 0, 4), 1 * S)
    for i in indexes:
        tr.on_capture(cap(i, f"/DCIM/IMG_{i:04d}.JPG"), 2 * S)
    tr.on_capture_status(CameraCaptureStatus(1, 100, count_at_end, 0), 3 * S)
    for t in range(4, 9):
        tr.on_heartbeat(Heartbeat(1, 1, 2, 3, 0, 0, 4), t * S)
    [f] = tr.finished
    return f


def test_a_camera_counting_from_1_expects_no_phantom_photo():
    f = fly_captures(range(1, 6), 0, 5)  # MAVSDK's camera: indexes 1..5, count 5
    assert f.expected_indexes() == [1, 2, 3, 4, 5] and f.missing_indexes() == []


def test_a_count_above_the_captures_expects_the_indexes_just_outside_them():
    f = fly_captures(range(0, 5), 0, 6)  # a failed shot counted: nothing before index 0
    assert f.missing_indexes() == [5]
    f = fly_captures(range(1, 6), 0, 6)  # the first message lost, or a failed shot: either side
    assert f.missing_indexes() == [0, 6]
    f = fly_captures([10, 11, 13], 10, 14)  # a gap inside the bracket: the count adds nothing
    assert f.missing_indexes() == [12]


def test_an_answered_end_of_the_bracket_drops_the_other_side(tmp_path):
    from slopemap.daemon.store import Store

    f = fly_captures(range(1, 6), 0, 6)  # index 0's message lost, or a phantom after 5: both expected
    store = Store(tmp_path / "db.sqlite")
    store.upsert_flight(id=f.id, system_id=1, start_ns=0, state=FlightState.ARMED)
    for i in f.missing_indexes():
        store.expect_capture(f.id, i)
    f.captures[0] = cap(0, "/DCIM/IMG_0000.JPG")  # the re-request answered: index 0 was real
    store.add_capture(f.id, f.captures[0])
    assert store.forget_expected(f.id, set(f.expected_indexes())) == [6]
    assert [r.image_index for r in store.captures(f.id)] == [0]
    store.close()


def test_an_arming_that_never_takes_off_is_ground_only_and_one_without_heights_cannot_tell():
    tr = FlightTracker()
    tr.on_heartbeat(Heartbeat(1, 1, 2, 3, 128, 0, 4), 1 * S)
    tr.on_relative_altitude(0.2, 2 * S)
    for t in range(5, 10):
        tr.on_heartbeat(Heartbeat(1, 1, 2, 3, 0, 0, 4), t * S)
    assert tr.finished[-1].ground_only
    tr.on_heartbeat(Heartbeat(1, 1, 2, 3, 128, 0, 4), 20 * S)
    tr.on_extended_sys_state(ExtendedSysState(1, 1), 21 * S)  # on the ground, all along
    for t in range(25, 30):
        tr.on_heartbeat(Heartbeat(1, 1, 2, 3, 0, 0, 4), t * S)
    assert tr.finished[-1].ground_only
    tr.on_heartbeat(Heartbeat(1, 1, 2, 3, 128, 0, 4), 40 * S)  # no altitude, no landed state
    for t in range(45, 50):
        tr.on_heartbeat(Heartbeat(1, 1, 2, 3, 0, 0, 4), t * S)
    assert not tr.finished[-1].ground_only
    tr.on_heartbeat(Heartbeat(1, 1, 2, 3, 128, 0, 4), 60 * S)
    tr.on_relative_altitude(0.2, 61 * S)
    tr.on_relative_altitude(12.0, 62 * S)
    for t in range(65, 70):
        tr.on_heartbeat(Heartbeat(1, 1, 2, 3, 0, 0, 4), t * S)
    assert not tr.finished[-1].ground_only


def test_a_flight_resumed_in_the_air_after_a_restart_is_not_ground_only():
    tr = FlightTracker()
    tr.resume(Flight("F", 1, 0, state=FlightState.IN_AIR), 10 * S)
    tr.on_relative_altitude(0.1, 11 * S)  # heard again only on the ground, after it landed
    for t in range(12, 18):
        tr.on_heartbeat(Heartbeat(1, 1, 2, 3, 0, 0, 4), t * S)
    assert tr.finished[-1].id == "F" and not tr.finished[-1].ground_only


# -- through the real daemon ---------------------------------------------------------------------
def run_daemon(tmp_path: Path, until: str, fly, *, pipeline: bool = False, timeout: float = 120.0,
               stop: threading.Event | None = None) -> Daemon:
    """The daemon, `fly(port)` against it (in a thread), until a log line with `until`; stopped cleanly.
    `stop` (the flight's, `fly_sim`) is set before the flight's thread is joined: a simulated UAV flies
    on until told to stop (joining it first waited out the join's 30 s on every test)."""
    port = free_udp_port()
    daemon = Daemon(uav_config(tmp_path, port, pipeline=pipeline))
    flying = None
    try:
        assert daemon.wait_for("event=daemon.ready"), daemon.log()
        flying = threading.Thread(target=fly, args=(port,), daemon=True)
        flying.start()
        assert daemon.wait_for(until, timeout=timeout), daemon.log()[-6000:]
        assert daemon.terminate() == 0, daemon.log()[-3000:]
    finally:
        if daemon.proc.poll() is None:
            daemon.kill()
        if stop is not None:
            stop.set()
        if flying is not None:
            flying.join(30)
            assert not flying.is_alive(), "the simulated flight did not stop"
    return daemon


def fly_sim(mission, stop: threading.Event, holder: list, **kw):
    def fly(port: int) -> None:
        uav = SimulatedUav(f"udpout:127.0.0.1:{port}", mission, **kw)
        holder.append(uav)
        uav.start()
        stop.wait(180)
        uav.stop()
    return fly


def flight_rows(tmp_path: Path):
    db = sqlite3.connect(tmp_path / "data" / "slopemap.db")
    flights = db.execute("SELECT id, state, reason FROM flights").fetchall()
    caps = db.execute("SELECT image_index, status, local_path, error FROM captures ORDER BY image_index").fetchall()
    return flights, caps


def trouble(log: str) -> list[str]:
    """Error lines, and warnings about a flight or a photo."""
    return [line for line in log.splitlines() if "level=error" in line or (
        "level=warning" in line and ("event=flight." in line or "event=photo." in line))]


def fly_quirky_camera(tmp_path: Path, quirks: CameraQuirks, n: int = 9, until: str = "event=flight.recorded"):
    mission = survey_mission(n, photo_size_range=(20_000, 40_000), seed=3)
    stop, holder = threading.Event(), []
    try:
        daemon = run_daemon(tmp_path, until, fly_sim(mission, stop, holder, time_scale=2.0, camera_quirks=quirks),
                            stop=stop)
    finally:
        stop.set()
    return mission, holder[0], daemon


# Padded photos, indexes from 1 and bare names: flown through the pipeline in test_camera_quirks_map.py.


def test_http_urls_are_downloaded_and_a_counted_failed_shot_is_not_taken_not_failed(tmp_path):
    """One flight, two quirks: a camera with a web server whose count also counts a failed shot."""
    quirks = CameraQuirks(file_url_form="http", count_failed_shots=1)
    mission, uav, daemon = fly_quirky_camera(tmp_path, quirks, n=4)
    _, caps = flight_rows(tmp_path)
    assert [(i, s) for i, s, _, _ in caps] == [(0, "done"), (1, "done"), (2, "done"), (3, "done"), (4, "not_taken")]
    for c in mission.captures:
        [local] = [Path(p) for _, _, p, _ in caps if p and p.endswith(c.name)]
        assert local.read_bytes() == c.data
    assert uav._http.requests >= 4
    log = daemon.log()
    assert "event=photo.not_taken" in log and "image_index=4" in log
    assert any("event=flight.images_complete" in line and "failed=0" in line and "not_taken=1" in line
               for line in log.splitlines()), log
    assert trouble(log) == []


def test_empty_urls_are_found_by_the_cameras_numbering(tmp_path):
    mission, uav, daemon = fly_quirky_camera(tmp_path, CameraQuirks(file_url_form="empty", index_base=1), n=6)
    _, caps = flight_rows(tmp_path)
    assert [s for _, s, _, _ in caps] == ["done"] * 6, caps
    by_index = {i: Path(p).read_bytes() for i, _, p, _ in caps}
    assert [by_index[i + 1] for i in range(6)] == [c.data for c in mission.captures]  # each the right photo


def test_arming_5_s_on_the_ground_is_recorded_ground_only_and_never_processed(tmp_path):
    stop, holder = threading.Event(), []
    try:
        daemon = run_daemon(tmp_path, "event=flight.ground_only",
                            fly_sim(ground_arming_mission(5.0), stop, holder), pipeline=True, stop=stop)
    finally:
        stop.set()
    [(fid, state, reason)], caps = flight_rows(tmp_path)
    assert state == "ground_only" and "never left the ground" in reason and caps == []
    assert (tmp_path / "data" / "flights" / fid / "flight.mcap").exists()
    log = daemon.log()
    assert "event=flight.processing" not in log and "event=flight.failed" not in log
    assert trouble(log) == []


def test_a_flight_without_a_camera_is_recorded_no_photos_and_never_processed(tmp_path):
    mission = survey_mission(4, seed=1)
    stop, holder = threading.Event(), []
    try:
        daemon = run_daemon(tmp_path, "event=flight.no_photos",
                            fly_sim(mission, stop, holder, time_scale=2.0, camera_quirks=CameraQuirks(camera=False)),
                            pipeline=True, stop=stop)
    finally:
        stop.set()
    [(fid, state, reason)], caps = flight_rows(tmp_path)
    assert state == "no_photos" and caps == []
    assert (tmp_path / "data" / "flights" / fid / "flight.mcap").exists()
    log = daemon.log()
    assert "event=flight.processing" not in log and "event=flight.failed" not in log
    assert trouble(log) == []


ARDUSUB = shared_file("ardusub-small.tlog")


@pytest.mark.skipif(ARDUSUB is None, reason="shared/data/ardusub-small.tlog not beside the clone")
def test_a_real_ardusub_log_replayed_over_udp_arms_16_s_never_takes_off_and_is_not_processed(tmp_path):
    frames = tlog_frames(ARDUSUB, 195.0, 240.0)  # armed 206.7-222.7 s of the log
    daemon = run_daemon(tmp_path, "event=flight.ground_only", lambda port: replay_tlog(frames, port, speed=3.0),
                        pipeline=True, timeout=90)
    [(fid, state, reason)], _ = flight_rows(tmp_path)
    assert state == "ground_only", reason
    log = daemon.log()
    landed = next(line for line in log.splitlines() if "event=flight.landed" in line)
    assert "duration_s=" in landed
    assert "event=flight.processing" not in log and "event=flight.failed" not in log
    assert trouble(log) == []


# -- http(s) file_urls: bounded tries, a size check, one-line reasons -----------------------------
def test_http_download_checks_the_size_and_gives_up_after_a_few_tries_with_one_reason(tmp_path):
    import http.server

    from slopemap.daemon.photos import PhotoSourceError, http_download
    from slopemap.drivers.sim.http_server import PhotoHttpServer

    served = PhotoHttpServer(lambda: {"/DCIM/a.jpg": b"\xff\xd8" + bytes(5000) + b"\xff\xd9"}).start()
    hits = []

    class Liar(http.server.BaseHTTPRequestHandler):
        def do_GET(self):  # noqa: N802
            hits.append(self.path)
            self.send_response(200)
            self.send_header("Content-Length", "9000")  # says 9000, sends 100, then closes
            self.end_headers()
            self.wfile.write(bytes(100))

        def log_message(self, *a):
            pass

    liar = http.server.ThreadingHTTPServer(("127.0.0.1", 0), Liar)
    threading.Thread(target=liar.serve_forever, daemon=True).start()
    cancel = threading.Event()
    try:
        http_download(served.url("/DCIM/a.jpg"), tmp_path / "a.jpg", cancel)
        assert (tmp_path / "a.jpg").read_bytes()[:2] == b"\xff\xd8" and (tmp_path / "a.jpg").stat().st_size == 5004
        with pytest.raises(PhotoSourceError, match=r"not downloaded after 1 tries: .*(404|no such photo)"):
            http_download(served.url("/DCIM/missing.jpg"), tmp_path / "m.jpg", cancel)
        port = liar.server_address[1]
        with pytest.raises(PhotoSourceError, match=r"not downloaded after 3 tries") as e:
            http_download(f"http://127.0.0.1:{port}/x.jpg", tmp_path / "x.jpg", cancel)
        assert "\n" not in str(e.value) and len(hits) == 3
        assert not (tmp_path / "x.jpg").exists() and not (tmp_path / "x.jpg.part").exists()
    finally:
        served.stop()
        liar.shutdown()
        liar.server_close()
