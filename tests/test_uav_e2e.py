"""The real daemon (`slopemap run`, its own process) against the simulated UAV on real UDP sockets:
a whole flight gives exactly one flight with every photo, byte-identical, in a complete flight record."""


import pytest

from slopemap.drivers.sim.faults import LinkFaults
from slopemap.drivers.sim.uav import SimulatedUav, survey_mission

from harness.config import uav_config
from harness.daemon import Daemon
from harness.flight import check_flight, fly
from harness.net import free_udp_port
from harness.timing import wait_for

pytestmark = pytest.mark.slow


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
        wait_for(lambda: any(p.stat().st_size for p in (tmp_path / "data" / "flights").glob("*/photos/*.part")),
                 5.0, "the next photo part way through (a .part file with data)", interval=0.01)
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
