"""Two flights of one site in the real daemon, and the change between them on the wire.

The simulated `tiny` site flies at a daemon with the pipeline and zenoh on (127.0.0.1); then the same
site after a pit was dug and a mound moved (`tiny-after-dig`, the machine left in place, so the same
IMU keeps standing) flies at the same daemon. An operator's zenoh session follows the site. Asserted:

- both maps are published (``flights/<id>/result``, done or degraded);
- the second flight's change (``flights/<id>/change``, ``slopemap.change/1``) arrives over zenoh,
  against the first flight, with cut and fill of the right size and the net volume of the right
  sign against the pair's truth (loose bounds here; ``bench/`` checks the 3 % target), within 30 s of
  the second map (`change_after_map_s`, and the arrival times on the wire);
- its files (``change/dod.png``) can be fetched over zenoh;
- ``sites/<site>/current.json`` names the second flight, with its change done.

One pair of flights serves every test of the module (two flights and their processing take minutes).
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from harness.config import tiny_site_config
from harness.daemon import Daemon
from harness.net import free_tcp_port, free_udp_port
from harness.timing import deadline, wait_for
from harness.wire import Wire

pytestmark = [pytest.mark.slow, pytest.mark.timeout(1200)]

PREFIX = "slopemap/tinysite"
AFTER = "tiny-after-dig"




def _wire(endpoint: str) -> Wire:
    """Every sample under the site's key space."""
    return Wire(endpoint, (f"{PREFIX}/**",))


def _fly(site, port: int, wire: Wire, results_before: int) -> None:
    """One flight of `site` at the daemon, until its map's result is on the wire."""
    from slopemap.drivers.sim.uav import SimulatedUav

    uav = SimulatedUav(f"udpout:127.0.0.1:{port}", site.uav_mission(), time_scale=2.0)
    uav.start()
    try:
        wait_for(lambda: len(wire.of("/result")) > results_before, 450, f"the map of the {site.scenario.name} flight")
    finally:
        uav.stop()


def _fetch_picture(wire: Wire, dest: Path) -> Path | None:
    """The change's ``change/dod.png`` fetched over zenoh while the daemon runs (None: no change made)."""
    from slopemap.daemon.monitor import fetch_file

    change = wire.of("/change")[0][2]
    if change.get("status") != "done":
        return None
    dest.mkdir()
    return fetch_file(None, PREFIX, change["flight"], "change/dod.png", dest, session=wire.session)


@pytest.fixture(scope="module")
def flown(tmp_path_factory):
    """`tiny`, then `tiny-after-dig`, at one daemon; the data dir, the wire, the log, the two sites."""
    from slopemap.drivers.sim.imu import SimulatedImu
    from slopemap.drivers.sim.site.site import Site

    tmp = tmp_path_factory.mktemp("change")
    before, after = Site.load("tiny"), Site.load(AFTER)
    files = before.write(tmp / "site")
    port, tcp = free_udp_port(), free_tcp_port()
    link = tmp / "imu.pty"
    cfg = tiny_site_config(tmp, port, link, files)
    cfg.write_text(cfg.read_text() + f'[zenoh]\nenabled = true\nlisten = ["tcp/127.0.0.1:{tcp}"]\n')
    imu = SimulatedImu(link, before.imu_settings()).start()
    daemon = Daemon(cfg)
    wire = None
    try:
        assert daemon.wait_for("event=daemon.ready"), daemon.log()
        wire = _wire(f"tcp/127.0.0.1:{tcp}")
        # The machine stands still before the UAV arms: the slope data.
        wait_for(lambda: any(a.get("stationary") for _, _, a in wire.of("/machine/attitude")), 30,
                 "the machine's attitude, standing still")
        _fly(before, port, wire, 0)
        _fly(after, port, wire, 1)
        wait_for(lambda: wire.of("/change"), 120, "the second flight's change on the wire")
        fetched = _fetch_picture(wire, tmp / "fetched")
        assert daemon.terminate() == 0
        yield tmp / "data", wire, daemon.log(), (before, after), fetched
    finally:
        imu.stop()
        if wire is not None:
            wire.close()
        if daemon.proc.poll() is None:
            daemon.kill()


def test_both_maps_are_published_and_the_change_arrives_against_the_first(flown):
    data, wire, log, _, _ = flown
    results = [r for _, _, r in wire.of("/result")]
    assert len(results) == 2 and all(r["summary"]["state"] in ("done", "degraded") for r in results), results
    first, second = (r["flight"] for r in results)
    [(t_change, key, change)] = wire.of("/change")
    assert key == f"{PREFIX}/flights/{second}/change" and change["schema"] == "slopemap.change/1", change
    assert change["status"] == "done", change.get("reason")
    assert change["flight"] == second and change["previous_flight"] == first
    assert {"change/dod.png", "change/dod.tif", "change/change.json"} <= {f["name"] for f in change["files"]}
    # The change never delays the map, and follows it within the target.
    t_map = wire.of("/result")[1][0]
    assert t_change > t_map and 0 < change["change_after_map_s"] <= deadline(30.0), change["change_after_map_s"]
    assert t_change - t_map <= deadline(30.0)
    assert "event=flight.change_done" in log and f"previous_flight={first}" in log


def test_the_volumes_have_the_right_sign_and_size(flown):
    from slopemap.drivers.sim.site.truth import change_truth

    data, wire, _, (before, after), _ = flown
    [(_, _, change)] = wire.of("/change")
    truth = change_truth(before, after, 0.1)
    for k in ("cut_m3", "fill_m3"):  # both positive, the sim's convention and the change's
        assert change[k] >= 0 and change[k] == pytest.approx(truth[k], rel=0.5, abs=1.0), (k, change[k], truth[k])
    if abs(truth["net_m3"]) > 1.0:
        assert (change["net_m3"] > 0) == (truth["net_m3"] > 0), (change["net_m3"], truth["net_m3"])
    assert len(change["regions"]) >= 1 and change["alignment"]["method"] == "markers"  # the machine stayed


def test_the_site_memory_names_the_second_flight(flown):
    data, wire, _, _, _ = flown
    first, second = (r["flight"] for _, _, r in wire.of("/result"))
    doc = json.loads((data / "sites" / "tinysite" / "current.json").read_text())
    assert doc["schema"] == "slopemap.site/1" and doc["current"]["id"] == second, doc
    assert [(h["id"], h["change"]) for h in doc["history"]] == [(first, "none"), (second, "done")]
    assert (data / "flights" / second / "change" / "change.json").is_file()


def test_the_change_picture_can_be_fetched_over_zenoh(flown):
    from slopemap.daemon.monitor import change_text

    data, wire, _, _, fetched = flown
    [(_, _, change)] = wire.of("/change")
    assert change_text(change).startswith(f"since {change['previous_flight']}: cut ")
    assert fetched is not None and fetched.read_bytes() == \
        (data / "flights" / change["flight"] / "change" / "dod.png").read_bytes()
