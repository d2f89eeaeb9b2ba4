"""The in-flight preview on the wire and on screens (docs/architecture.md, section 5.4).

A real `Publisher` (its own zenoh session on a free 127.0.0.1 port, scouting off) listening on a real
`EventBus`, and real `Monitor` sessions in this process: `FlightPreview` events published on the bus
reach ``<prefix>/flights/<id>/preview`` (rate-limited, the cloud thinned to 2,000 points), a monitor
that joins mid-flight gets the latest one by query, the monitor's text view and the dashboard's rows
show the preview line until the result replaces it. Every wait has a deadline; every session is
closed, pass or fail.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import pytest

from slopemap.daemon import publisher as publisher_mod
from slopemap.daemon.dashboard import _flight_rows
from slopemap.daemon.lifecycle import EventBus, FlightDone, FlightPreview
from slopemap.daemon.monitor import ClientSettings, Monitor, MonitorState, preview_text
from slopemap.daemon.publisher import KeySpace, Publisher, PublisherSettings, preview_fields

from harness.net import free_tcp_port
from harness.timing import wait_for

PREFIX = "slopemap/ptest"
KEYS = KeySpace(PREFIX)
FLIGHT = "20260101T100000Z-s1"


def preview(registered: int, *, points: int = 12345, cloud: int = 50, scale: bool = True) -> dict:
    return {"schema": "slopemap.preview/1", "flight": FLIGHT, "t_ns": time.time_ns(), "photos_received": 52,
            "photos_described": 50, "photos_matched": 40, "registered": registered, "points": points,
            "markers_seen": 3,
            "scale": {"metres_per_unit": 1.02, "marker_rms_m": 0.004, "corners": 12} if scale else None,
            "slope": {"mean_deg": 7.1, "median_deg": 7.0, "frame": "world", "cells": 400} if scale else None,
            "cloud": {"frame": "world", "points": [[i * 0.01, 0.0, 1.0] for i in range(cloud)]},
            "cpu_s": 12.5, "behind": 52 - registered}


@pytest.fixture
def site(tmp_path):
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    pub = Publisher(PublisherSettings(PREFIX, listen=(endpoint,)), data_dir=tmp_path).start()
    bus = EventBus([pub])
    try:
        yield endpoint, pub, bus
    finally:
        pub.close()


def _monitor(endpoint: str) -> Monitor:
    mon = Monitor(KEYS, ClientSettings((endpoint,))).open()
    wait_for(lambda: mon.state.alive, 10, "the monitor to see the publisher's alive token")
    return mon


def test_preview_text_reads_like_the_operator_wants():
    line = preview_text(preview_fields(FLIGHT, preview(34)))
    assert line == ("preview: 34/52 photos in the model, 12,345 points, markers seen 3, scale 1.02 m/unit ±0.004 m, "
                    "ground slope 7.1°, 18 behind")
    early = preview_text(preview_fields(FLIGHT, preview(0, points=0, scale=False)))
    assert early.startswith("preview: 0/52 photos in the model, 0 points") and "scale" not in early


def test_preview_fields_thin_a_big_cloud_and_keep_the_workers_time():
    p = preview(10, cloud=5000)
    f = preview_fields(FLIGHT, p)
    assert len(f["cloud"]["points"]) == 2000 and f["cloud"]["frame"] == "world"
    assert f["made_t_ns"] == p["t_ns"] and "t_ns" not in f and f["flight"] == FLIGHT


def test_a_hostile_preview_goes_out_as_standard_json_of_the_schema_only():
    inf, nan = float("inf"), float("nan")
    hostile = {**preview(10), "registered": nan, "points": inf, "behind": True, "photos_matched": "7",
               "cpu_s": -inf, "t_ns": nan, "junk": {"deep": [[[1]] * 10]}, "schema": "x" * 10_000,
               "scale": {"metres_per_unit": inf, "marker_rms_m": 0.01, "corners": 3.5, "extra": "y" * 10_000},
               "slope": {"mean_deg": 7.0, "median_deg": nan, "frame": "w" * 10_000, "cells": [1, 2]},
               "cloud": {"frame": "z" * 10_000, "points": [[nan, 0, 0], [1, 2, inf], [1, 2], "abc", [1, 2, 3],
                                                           [1, 2, [3]]] + [[0.5, 0.5, 0.5]] * 5000}}
    f = preview_fields(FLIGHT, hostile)
    text = json.dumps(f, allow_nan=False)  # raises on a NaN or an infinity left anywhere
    assert len(text) < 100_000
    assert set(f) == {"photos_received", "photos_described", "photos_matched", "registered", "points",
                      "markers_seen", "behind", "cpu_s", "scale", "slope", "cloud", "flight"}
    assert f["registered"] is f["points"] is f["behind"] is f["photos_matched"] is f["cpu_s"] is None
    assert f["photos_received"] == 52 and "made_t_ns" not in f
    assert f["scale"] == {"metres_per_unit": None, "marker_rms_m": 0.01, "corners": None}
    assert f["slope"] == {"mean_deg": 7.0, "median_deg": None, "frame": "w" * 32, "cells": None}
    pts = f["cloud"]["points"]
    assert len(pts) <= 2000 and [1.0, 2.0, 3.0] in pts and f["cloud"]["frame"] == "z" * 32
    assert all(len(p) == 3 and all(isinstance(c, float) for c in p) for p in pts)
    assert preview_fields(FLIGHT, {"cloud": None, "scale": "big"})["scale"] is None  # junk in place of parts


def test_bus_preview_reaches_a_live_monitor_rate_limited_and_a_late_joiner_gets_the_latest(site, monkeypatch):
    endpoint, pub, bus = site
    mon = _monitor(endpoint)
    try:
        t0 = time.monotonic()
        for n in range(1, 6):  # five previews at once: one goes out live, the latest is kept
            bus.publish(FlightPreview(flight=FLIGHT, preview=preview(n, cloud=3000)))
        assert time.monotonic() - t0 < 0.5, "publishing previews must not block the bus"
        wait_for(lambda: mon.state.flights.get(FLIGHT) and mon.state.flights[FLIGHT].preview, 10,
                 "the first preview to reach the monitor")
        fv = mon.state.flights[FLIGHT]
        assert fv.preview["registered"] == 1 and fv.preview["schema"] == "slopemap.preview/1"
        assert fv.preview["cloud_points"] == 2000
        assert pub.stats().rate_limited >= 4

        late = _monitor(endpoint)
        try:
            late.refresh()
            got = late.state.flights[FLIGHT].preview
            assert got is not None and got["registered"] == 5, got
            assert "preview: 5/52 photos in the model" in late.state.render()
        finally:
            late.close()
    finally:
        mon.close()


def test_after_the_rate_limit_the_next_preview_goes_out_live(tmp_path):
    now = [1000.0]  # the publisher's clock, stepped past the limit instead of waiting it out
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    pub = Publisher(PublisherSettings(PREFIX, listen=(endpoint,)), data_dir=tmp_path, clock=lambda: now[0]).start()
    bus = EventBus([pub])
    try:
        mon = _monitor(endpoint)
        try:
            bus.publish(FlightPreview(flight=FLIGHT, preview=preview(3)))
            wait_for(lambda: (mon.state.flights.get(FLIGHT) or None) and mon.state.flights[FLIGHT].preview, 10,
                     "the first preview")
            bus.publish(FlightPreview(flight=FLIGHT, preview=preview(5)))
            assert pub.stats().rate_limited == 1  # inside the limit: kept, not put
            now[0] += publisher_mod.PREVIEW_MIN_PERIOD_S
            bus.publish(FlightPreview(flight=FLIGHT, preview=preview(9)))
            wait_for(lambda: mon.state.flights[FLIGHT].preview["registered"] == 9, 10, "the second preview, live")
            assert pub.stats().rate_limited == 1
        finally:
            mon.close()
    finally:
        pub.close()


def test_the_result_replaces_the_preview_line_in_the_monitor_and_the_dashboard(site):
    endpoint, pub, bus = site
    mon = _monitor(endpoint)
    try:
        bus.publish(FlightPreview(flight=FLIGHT, preview=preview(34)))
        wait_for(lambda: FLIGHT in mon.state.flights and mon.state.flights[FLIGHT].preview, 10, "the preview")
        text = mon.state.render()
        assert "preview: 34/52 photos in the model, 12,345 points, markers seen 3" in text
        with mon.state.lock:
            row = next(r for r in _flight_rows(mon.state) if r["id"] == FLIGHT)
        assert row["preview"].startswith("preview: 34/52 photos in the model")
        snap = mon.state.snapshot()
        assert snap["flights"][0]["preview_text"].startswith("preview: 34/52")

        bus.publish(FlightDone(flight=FLIGHT, summary={"photos": 52, "registered": 52}))
        wait_for(lambda: FLIGHT in mon.state.results, 10, "the result")
        assert "preview:" not in mon.state.render()
        with mon.state.lock:
            row = next(r for r in _flight_rows(mon.state) if r["id"] == FLIGHT)
        assert row["preview"] == ""
    finally:
        mon.close()


def test_an_older_preview_reply_does_not_replace_a_newer_live_one():
    st = MonitorState(KEYS)
    new = {**preview_fields(FLIGHT, preview(20)), "schema": "slopemap.preview/1", "t_ns": 200, "seq": 2}
    old = {**preview_fields(FLIGHT, preview(10)), "schema": "slopemap.preview/1", "t_ns": 100, "seq": 1}
    st.on_message(KEYS.flight_preview(FLIGHT), new)
    st.on_message(KEYS.flight_preview(FLIGHT), old)
    assert st.flights[FLIGHT].preview["registered"] == 20


def test_monitor_help_tells_of_the_in_flight_preview():
    import os
    import subprocess
    import sys
    slopemap = Path(sys.executable).with_name("slopemap")
    out = subprocess.run([str(slopemap), "monitor", "--help"], capture_output=True, text=True, timeout=60,
                         env={**os.environ, "COLUMNS": "200"})
    assert out.returncode == 0, out.stderr
    assert "in-flight preview" in " ".join(out.stdout.split())
