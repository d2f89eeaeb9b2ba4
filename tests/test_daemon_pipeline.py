"""The whole chain in the real daemon: the simulated `tiny` site flies, the daemon records, downloads,
writes the flight record and processes it as a durable job in a lower-priority child process."""

import json
import re
import sqlite3
import time

import pytest

from slopemap.drivers.sim.imu import SimulatedImu
from slopemap.drivers.sim.site.site import Site
from slopemap.drivers.sim.uav import SimulatedUav

from harness.config import tiny_site_config
from harness.daemon import Daemon
from harness.net import free_udp_port

pytestmark = [pytest.mark.slow, pytest.mark.timeout(600)]  # its waits add up to 420 s


def fly_tiny_site_at_the_daemon(tmp_path):
    """Fly the `tiny` site at a daemon with the pipeline on, until the flight is processed; the site's
    files and the daemon's log."""
    site = Site.load("tiny")
    files = site.write(tmp_path / "site")
    port = free_udp_port()
    link = tmp_path / "imu.pty"
    cfg = tiny_site_config(tmp_path, port, link, files)
    imu = SimulatedImu(link, site.imu_settings()).start()
    daemon = Daemon(cfg)
    uav = SimulatedUav(f"udpout:127.0.0.1:{port}", site.uav_mission(), time_scale=2.0)
    try:
        assert daemon.wait_for("event=daemon.ready"), daemon.log()
        time.sleep(3.0)  # the machine stands still before the UAV arms: the slope data
        uav.start()
        assert daemon.wait_for("event=flight.recorded", timeout=120), daemon.log()[-4000:]
        assert daemon.wait_for("event=flight.done", timeout=300), daemon.log()[-6000:]
        assert daemon.terminate() == 0
    finally:
        uav.stop()
        imu.stop()
        if daemon.proc.poll() is None:
            daemon.kill()
    return files, daemon.log()


def test_tiny_site_flight_is_processed_by_the_daemon(tmp_path):
    files, log = fly_tiny_site_at_the_daemon(tmp_path)
    assert "event=flight.processing" in log and "event=flight.progress" in log
    db = sqlite3.connect(tmp_path / "data" / "slopemap.db")
    [(fid, state)] = db.execute("SELECT id, state FROM flights").fetchall()
    assert state == "done"
    out = tmp_path / "data" / "flights" / fid
    report = json.loads((out / "report.json").read_text())
    assert report["status"] == "ok", report.get("failure")
    assert (out / "model").is_dir() and (out / "report.html").exists()
    # Photos were described while the UAV flew; the pipeline took their features from the cache.
    assert "event=features.prepared" in log
    done_line = next(line for line in log.splitlines() if "event=flight.done" in line)
    after = float(re.search(r"after_disarm_s=([0-9.]+)", done_line).group(1))
    assert 0 < after < 300, done_line
    feats = report["sfm"]["features"]
    assert feats["from_cache"] + feats["extracted"] == report["sfm"]["images"]
    # Every photo the warmer described in flight is one the pipeline did not describe again. (How many
    # it gets through depends on idle CPU at nice 10: a figure for bench/, not a test on a busy machine.)
    prepared = next(line for line in log.splitlines() if "event=features.prepared" in line)
    described = int(re.search(r"\bdescribed=(\d+)", prepared).group(1))
    assert described >= 1 and feats["from_cache"] == described, (feats, prepared)
    from slopemap.pipeline.evaluate import evaluate

    ev = evaluate(out, files.truth, write=False)
    errors = [abs(g["error_pct"]) for g in ev["gauges"] if g["error_pct"] is not None]
    assert errors and max(errors) < 2.0, ev["gauges"]
