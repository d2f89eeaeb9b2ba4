"""The done-when of a third-party camera: a simulated flight of the `tiny` site whose camera pads
every third photo after its JPEG end marker, counts image indexes from 1 and sends bare file names
maps with every photo, through the real daemon, its photo retrieval and its pipeline job."""

import json
import sqlite3
import time
from pathlib import Path

import pytest

from slopemap.drivers.sim.faults import CameraQuirks
from slopemap.drivers.sim.imu import SimulatedImu
from slopemap.drivers.sim.site.site import Site
from slopemap.drivers.sim.uav import SimulatedUav

from harness.config import tiny_site_config
from harness.daemon import Daemon
from harness.net import free_udp_port
from harness.timing import wait_for

pytestmark = [pytest.mark.slow, pytest.mark.timeout(600)]


def test_a_padding_camera_counting_from_1_with_bare_names_maps_with_every_photo(tmp_path):
    site = Site.load("tiny")
    files = site.write(tmp_path / "site")
    port = free_udp_port()
    link = tmp_path / "imu.pty"
    imu = SimulatedImu(link, site.imu_settings()).start()
    daemon = Daemon(tiny_site_config(tmp_path, port, link, files))
    mission = site.uav_mission()
    quirks = CameraQuirks(index_base=1, file_url_form="bare", pad_every=3)
    uav = SimulatedUav(f"udpout:127.0.0.1:{port}", mission, time_scale=2.0, camera_quirks=quirks)
    try:
        assert daemon.wait_for("event=daemon.ready"), daemon.log()
        time.sleep(3.0)  # the machine stands still before the UAV arms: the slope data
        uav.start()
        assert daemon.wait_for("event=flight.recorded", timeout=120), daemon.log()[-4000:]
        assert daemon.wait_for("event=flight.processing", timeout=60), daemon.log()[-4000:]
        wait_for(lambda: any(f"event=flight.{end} " in line for line in daemon.lines
                             for end in ("done", "degraded", "failed")), 300, "the end of the flight's processing")
        assert daemon.terminate() == 0
    finally:
        uav.stop()
        imu.stop()
        if daemon.proc.poll() is None:
            daemon.kill()
    n = len(mission.captures)
    padded = [c.name for c in mission.captures if len(uav.served_photo(c.name)) > len(c.data)]
    assert len(padded) == n // 3 >= 1
    db = sqlite3.connect(tmp_path / "data" / "slopemap.db")
    [(fid, state)] = db.execute("SELECT id, state FROM flights").fetchall()
    statuses = [s for (s,) in db.execute("SELECT status FROM captures ORDER BY image_index")]
    assert statuses == ["done"] * n
    # Every photo as the camera served it, the trailer after the end marker kept byte for byte.
    paths = {Path(p).name: Path(p) for (p,) in db.execute("SELECT local_path FROM captures")}
    for c in mission.captures:
        [local] = [q for name, q in paths.items() if name.endswith(c.name)]
        assert local.read_bytes() == uav.served_photo(c.name)
    indexes = [i for (i,) in db.execute("SELECT image_index FROM captures ORDER BY image_index")]
    assert indexes == list(range(1, n + 1))
    report = json.loads((tmp_path / "data" / "flights" / fid / "report.json").read_text())
    assert report["sfm"]["images"] == n and report["sfm"]["registered"] == n, report["sfm"]
    log = daemon.log()
    assert "event=photo.failed" not in log and "failed=0" in next(
        line for line in log.splitlines() if "event=flight.images_complete" in line)
    assert state in ("done", "degraded"), daemon.log()[-4000:]
