"""The real daemon (`slopemap run`, its own process) against the simulated UAV on real UDP sockets:
a whole flight gives exactly one flight with every photo, byte-identical, in a complete flight record."""

import json
import socket
import sqlite3
import time
from pathlib import Path

import pytest
from mcap.reader import make_reader

from slopemap.drivers.sim.faults import LinkFaults
from slopemap.drivers.sim.uav import SimulatedUav, survey_mission

from test_daemon_e2e import Daemon

pytestmark = pytest.mark.slow


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def uav_config(tmp_path: Path, port: int, extra: str = "") -> Path:
    cfg = tmp_path / "slopemap.toml"
    cfg.write_text(f"""
[site]
name = "uavtest"
[storage]
data_dir = "{tmp_path / 'data'}"
min_free_mib = 1
flush_interval_s = 0.5
[imu]
enabled = false
[mavlink]
enabled = true
url = "udpin:127.0.0.1:{port}"
[pipeline]
enabled = false      # these photos are random bytes; the pipeline has its own end-to-end tests
{extra}
""")
    return cfg


def fly(tmp_path: Path, mission, *, timeout: float = 120.0, config_extra: str = "", link_drop=None, **uav_kw):
    """Run the daemon, fly `mission` at it, wait for the flight record, stop the daemon cleanly."""
    port = free_udp_port()
    daemon = Daemon(uav_config(tmp_path, port, extra=config_extra))
    uav = None
    try:
        assert daemon.wait_for("event=daemon.ready"), daemon.log()
        uav = SimulatedUav(f"udpout:127.0.0.1:{port}", mission, **uav_kw)
        if link_drop is not None:
            uav.link_drop(*link_drop)
        uav.start()
        assert daemon.wait_for("event=flight.recorded", timeout=timeout), daemon.log()[-6000:]
        assert daemon.terminate() == 0, daemon.log()[-3000:]
    finally:
        if uav is not None:
            uav.stop()
        if daemon.proc.poll() is None:
            daemon.kill()
    return daemon


def check_flight(tmp_path: Path, mission) -> dict:
    data = tmp_path / "data"
    db = sqlite3.connect(data / "slopemap.db")
    flights = db.execute("SELECT id, state, end_ns FROM flights").fetchall()
    assert len(flights) == 1, flights
    fid, state, end_ns = flights[0]
    assert state == "recorded" and end_ns
    rows = db.execute("SELECT image_index, status, local_path FROM captures WHERE flight_id = ? "
                      "ORDER BY image_index", (fid,)).fetchall()
    assert [r[1] for r in rows] == ["done"] * len(mission.captures), rows
    originals = {c.name: c.data for c in mission.captures}
    for idx, _, path in rows:
        name = Path(path).name.split("_", 1)[1]
        assert Path(path).read_bytes() == originals[name], f"photo {idx} differs from the original"
    record = data / "flights" / fid / "flight.mcap"
    with open(record, "rb") as f:
        reader = make_reader(f)
        images = [m.data for _, _, m in reader.iter_messages(topics=["/camera/image"])]
        captures = [json.loads(m.data) for _, _, m in reader.iter_messages(topics=["/camera/capture"])]
        topics = {c.topic for c in reader.get_summary().channels.values()}
        meta = {m.name: m.metadata for m in reader.iter_metadata()}
    from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage

    decoded = sorted(CompressedImage.FromString(b).data for b in images)
    assert decoded == sorted(originals.values())
    assert sorted(c["image_index"] for c in captures) == list(range(len(mission.captures)))
    assert {"/uav/position", "/mavlink/HEARTBEAT", "/mavlink/CAMERA_IMAGE_CAPTURED"} <= topics
    assert meta["flight"]["id"] == fid and meta["flight"]["photos"] == str(len(mission.captures))
    assert json.loads(meta["flight"]["photos_missing"]) == []
    return {"id": fid, "topics": topics, "meta": meta}


def test_a_whole_flight_gives_one_flight_with_every_photo(tmp_path):
    mission = survey_mission(20, seed=1)
    fly(tmp_path, mission, time_scale=2.0)
    check_flight(tmp_path, mission)


def test_lossy_link_and_a_5_s_drop_mid_download_still_get_every_photo(tmp_path):
    mission = survey_mission(20, seed=2)
    uav_faults = LinkFaults(loss=0.10, duplicate=0.02, reorder=0.02, seed=5)
    # Mid-flight, while photos are downloading as they are taken: 5 s of silence both ways.
    daemon = fly(tmp_path, mission, timeout=150, faults=uav_faults, link_drop=(mission.captures[8].t_s, 5.0))
    check_flight(tmp_path, mission)
    log = daemon.log()
    assert "event=flight.link_lost" in log and "event=flight.link_regained" in log
    assert log.count("event=flight.started") == 1


def test_captures_whose_messages_were_missed_are_requested_again(tmp_path):
    mission = survey_mission(12, seed=3)
    daemon = fly(tmp_path, mission, time_scale=2.0, miss_capture_messages={2, 5, 11})
    check_flight(tmp_path, mission)
    assert "event=photo.capture_requested" in daemon.log()


def test_daemon_killed_mid_download_resumes_after_restart(tmp_path):
    """SIGKILL while photos download over a slow radio; the restarted daemon finishes the same flight."""
    mission = survey_mission(8, seed=4, photo_size_range=(300_000, 400_000))
    port = free_udp_port()
    cfg = uav_config(tmp_path, port)
    uav = SimulatedUav(f"udpout:127.0.0.1:{port}", mission, link_rate_bytes_s=400_000)
    first = Daemon(cfg)
    second = None
    try:
        assert first.wait_for("event=daemon.ready"), first.log()
        uav.start()
        assert first.wait_for("event=photo.downloaded", timeout=60), first.log()[-4000:]
        time.sleep(0.4)  # the next photo is part way through
        first.kill()
        second = Daemon(cfg)
        assert second.wait_for("event=flight.recorded", timeout=120), second.log()[-6000:]
        assert second.terminate() == 0
    finally:
        uav.stop()
        for d in (first, second):
            if d is not None and d.proc.poll() is None:
                d.kill()
    check_flight(tmp_path, mission)
    log = second.log()
    assert "event=recorder.recovered" in log
    # Killed in the air (photos download while flying): the same flight carries on, not a new one.
    assert "event=flight.resumed" in log and "event=flight.started" not in log


def test_directory_image_source_matches_photos_by_name(tmp_path):
    """For UAVs whose photos come off an SD card: the capture list from MAVLink, the files from a folder."""
    mission = survey_mission(6, seed=6)
    card = tmp_path / "sdcard" / "DCIM"
    card.mkdir(parents=True)
    for c in mission.captures:
        (card / c.name).write_bytes(c.data)
    (card / "NOTES.TXT").write_text("not a photo")
    fly(tmp_path, mission, timeout=90, time_scale=2.0,
        config_extra=f'[images]\nsource = "directory"\ndirectory = "{card.parent}"\n')
    check_flight(tmp_path, mission)
