"""The in-flight path end to end in the real daemon: the simulated `tiny` site flies at a daemon with
the pipeline on (``pipeline.inflight``, the default) and zenoh listening on 127.0.0.1, an operator's
zenoh session follows the site, and

- a ``flights/<id>/preview`` (``slopemap.preview/1``) arrives while the UAV is still in the air, with
  photos already registered in the growing model;
- the final map's result arrives over zenoh, with the daemon's after-landing timeline;
- the report says the in-flight state was used (``sfm.inflight.used``).

One flight serves every test of the module (a flight and its processing take minutes here).
"""

from __future__ import annotations

import json

import pytest

from slopemap.drivers.sim.imu import SimulatedImu
from slopemap.drivers.sim.site.site import Site
from slopemap.drivers.sim.uav import SimulatedUav

from harness.config import tiny_site_config
from harness.daemon import Daemon
from harness.net import free_tcp_port, free_udp_port
from harness import wire as harness_wire
from harness.timing import wait_for

pytestmark = [pytest.mark.slow, pytest.mark.timeout(600)]

PREFIX = "slopemap/tinysite"
STILL_BEFORE_ARM_S = 3.0


class Wire(harness_wire.Wire):
    """The site's flights/ key space and its machine attitude."""

    def __init__(self, endpoint: str):
        super().__init__(endpoint, (f"{PREFIX}/flights/**", f"{PREFIX}/machine/attitude"))

    def still_for(self) -> float:
        """Seconds of stillness behind the latest attitude (0 when it says the machine moves)."""
        att = self.of("/machine/attitude")
        if not att or not att[-1][2].get("stationary"):
            return 0.0
        return float((att[-1][2].get("gravity") or {}).get("window_s") or 0.0)


@pytest.fixture(scope="module")
def flown(tmp_path_factory):
    """Fly `tiny` at the daemon until the flight is done; the data dir, the wire samples, the log."""
    tmp = tmp_path_factory.mktemp("inflight")
    site = Site.load("tiny")
    files = site.write(tmp / "site")
    port, tcp = free_udp_port(), free_tcp_port()
    link = tmp / "imu.pty"
    cfg = tiny_site_config(tmp, port, link, files)
    cfg.write_text(cfg.read_text() + f'[zenoh]\nenabled = true\nlisten = ["tcp/127.0.0.1:{tcp}"]\n')
    imu = SimulatedImu(link, site.imu_settings()).start()
    daemon = Daemon(cfg)
    uav = SimulatedUav(f"udpout:127.0.0.1:{port}", site.uav_mission(), time_scale=2.0)
    wire = None
    try:
        assert daemon.wait_for("event=daemon.ready"), daemon.log()
        wire = Wire(f"tcp/127.0.0.1:{tcp}")
        # The machine stands still before the UAV arms (the slope data): until the daemon's attitude
        # says it has seen STILL_BEFORE_ARM_S of stillness, however long the IMU took to start.
        wait_for(lambda: wire.still_for() >= STILL_BEFORE_ARM_S, 30, "the daemon to see the machine stand still")
        uav.start()
        assert daemon.wait_for("event=flight.done", timeout=400), daemon.log()[-6000:]
        wait_for(lambda: wire.of("/result"), 10, "the flight's result on the wire")
        assert daemon.terminate() == 0
        yield tmp / "data", wire, daemon.log()
    finally:
        uav.stop()
        imu.stop()
        if wire is not None:
            wire.close()
        if daemon.proc.poll() is None:
            daemon.kill()


def test_the_final_map_arrives_over_zenoh_with_the_after_landing_timeline(flown):
    data, wire, log = flown
    [(_, key, res)] = wire.of("/result")[-1:]
    assert res["schema"] == "slopemap.result/1" and res["summary"]["state"] == "done", res
    tl = res["summary"]["timeline"]
    # Each step after the one before it; the photos came down before the record was written.
    steps = [tl[k] for k in ("last_photo_s", "record_written_s", "child_started_s", "child_first_stage_s",
                             "child_done_s", "published_s")]
    assert steps == sorted(steps), tl
    assert 0 < tl["published_s"] <= res["summary"]["after_disarm_s"] + 0.5, (tl, res["summary"])


def test_a_preview_arrives_while_the_uav_is_in_the_air(flown):
    data, wire, log = flown
    previews = wire.of("/preview")
    ended = [t for t, _, ev in wire.of("/events") if ev.get("kind") == "ended"]
    assert previews, "no flights/<id>/preview arrived"
    assert ended, "the landing was not seen on the wire"
    in_air = [p for t, _, p in previews if t < ended[0]]
    assert in_air, f"{len(previews)} preview(s), none before the landing"
    assert in_air[-1]["schema"] == "slopemap.preview/1" and in_air[-1]["registered"] > 0, in_air[-1]
    assert len(in_air[-1]["cloud"]["points"]) <= 2000


def test_the_report_says_the_in_flight_state_was_used(flown):
    data, wire, log = flown
    [report_path] = list((data / "flights").glob("*/report.json"))
    report = json.loads(report_path.read_text())
    assert report["status"] == "ok", report.get("failure")
    assert report["sfm"]["inflight"]["used"] is True, report["sfm"].get("inflight")
