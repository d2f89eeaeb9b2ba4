"""Site memory and the change step, without SfM (docs/architecture.md, sections 5.4, 5.7 and 6).

`SiteMemory` on a real folder: which maps it accepts, that a reprocessed old flight never becomes
newer than a later one, that a flight reprocessed into a failure leaves it, that ``current.json`` is
rebuilt from ``flights/`` when missing. `ChangeJobs` with real child processes standing in for the
change step (small Python programs that write what `pipeline.change_child` writes): a change done,
a refusal, a change left pending by a stop and run again at the next start. A real `Publisher` and
`Monitor` over zenoh on 127.0.0.1: the change reaches a live monitor, a late joiner gets it by
query, its files are fetched from ``change/``, and names outside it are refused. Every wait has a
deadline.
"""

from __future__ import annotations

import json
import sys
import threading
from pathlib import Path

import pytest

from slopemap.daemon.change_jobs import ChangeJobs
from slopemap.daemon.dashboard import _flight_rows
from slopemap.daemon.lifecycle import (EventBus, FlightChangeDone, FlightChangeFailed, FlightChangeStarted,
                                       FlightState)
from slopemap.daemon.monitor import ClientSettings, FetchError, Monitor, change_text, fetch_file
from slopemap.daemon.publisher import KeySpace, Publisher, PublisherSettings, split_product_name
from slopemap.daemon.site_memory import SiteMemory, flight_time_ns

from harness.net import free_tcp_port
from harness.timing import wait_for

A, B, C = "20261216T090000Z-s1", "20261216T100000Z-s1", "20261216T110000Z-s1"
CHANGE = {"cut_m3": 12.34, "fill_m3": 4.12, "net_m3": -8.22, "regions": [{"id": 1}, {"id": 2}, {"id": 3}],
          "alignment": {"method": "terrain", "rms_m": 0.021, "machine_moved": True,
                        "machine_shift_m": [3.0, 0.3, 0.1], "machine_turn_deg": 19.8}}


def _flight(data: Path, fid: str, status: str = "ok") -> Path:
    d = data / "flights" / fid
    d.mkdir(parents=True, exist_ok=True)
    (d / "report.json").write_text(json.dumps({"status": status}))
    return d


def test_accepted_maps_order_by_flight_time_not_by_processing(tmp_path):
    mem = SiteMemory(tmp_path, "s")
    assert mem.record(A, "ok").change == "none"  # the first map: nothing to compare with
    assert mem.record(B, "degraded").change == "pending"  # a degraded map (GPS scale) is still a map
    assert mem.record(C, "failed") is None
    assert mem.current().id == B
    mem.record(A, "ok")  # A reprocessed after B: still older than B
    assert mem.current().id == B and mem.previous(B).id == A and mem.previous(A) is None
    doc = json.loads(mem.path.read_text())
    assert doc["current"]["id"] == B and doc["current"]["dir"].endswith(f"flights/{B}")
    assert doc["current"]["time"] == "2026-12-16T10:00:00Z" and [h["id"] for h in doc["history"]] == [A, B]
    mem.record(B, "failed")  # B reprocessed into a failure: it leaves the site memory
    assert mem.current().id == A and mem.previous(B) is None
    assert flight_time_ns("not-an-id", 5) == 5


def test_site_memory_is_rebuilt_from_the_flights_when_missing(tmp_path):
    _flight(tmp_path, A)
    _flight(tmp_path, B, "degraded")
    _flight(tmp_path, C, "failed")
    (tmp_path / "flights" / A / "change").mkdir()
    mem = SiteMemory(tmp_path, "s")
    assert mem.ensure() == 2
    assert [(f.id, f.change) for f in mem.history()] == [(A, "none"), (B, "pending")]  # B's change: run now
    assert mem.ensure() == -1  # there: left alone
    mem.path.write_text("{not json")
    assert mem.history() == []  # an unreadable file reads as empty, with a warning, never a crash


def _fake_child(script: str):
    """A change step standing in for `pipeline.change_child`: `script` runs with OLD NEW OUT in argv."""
    return lambda old, new, out, preset: [sys.executable, "-c", script, str(old), str(new), str(out)]


WRITES_CHANGE = ("import json, sys, pathlib; out = pathlib.Path(sys.argv[3]); "
                 f"(out / 'change.json').write_text(json.dumps({CHANGE!r})); (out / 'dod.png').write_bytes(b'png'); "
                 "print(json.dumps({'stage': 'change', 'frac': 1.0, 'msg': 'done'}))")
REFUSES = ("import json; print(json.dumps({'stage': 'change', 'frac': 1.0, 'msg': 'refused', 'refused': "
           "{'code': 'not_aligned', 'reason': 'alignment rms 0.12 m > 0.05 m on 40 stable cells'}})); "
           "raise SystemExit(1)")


class _Events:
    def __init__(self):
        self.events, self.cond = [], threading.Condition()

    def __call__(self, ev):
        with self.cond:
            self.events.append(ev)
            self.cond.notify_all()

    def wait(self, kind, timeout=30.0):
        return wait_for(lambda: next((e for e in self.events if isinstance(e, kind)), None), timeout,
                        f"a {kind.__name__} event")


def _jobs(tmp_path, script):
    events = _Events()
    mem = SiteMemory(tmp_path, "s")
    return ChangeJobs(mem, bus=EventBus([events]), command=_fake_child(script), kill_grace_s=2), mem, events


def test_a_change_after_an_accepted_map_with_one_before_it(tmp_path):
    _flight(tmp_path, A)
    _flight(tmp_path, B)
    jobs, mem, events = _jobs(tmp_path, WRITES_CHANGE)
    jobs.start()
    try:
        jobs.after_map(A, FlightState.DONE)
        jobs.after_map(B, FlightState.DONE)
        done = events.wait(FlightChangeDone)
    finally:
        jobs.stop()
    started = [e for e in events.events if isinstance(e, FlightChangeStarted)]
    assert [(e.flight, e.previous_flight) for e in started] == [(B, A)]  # A, the first map: no change
    assert (done.cut_m3, done.fill_m3, done.regions, done.alignment, done.alignment_rms_m) == (12.34, 4.12, 3,
                                                                                             "terrain", 0.021)
    assert done.machine_shift_m == pytest.approx(3.0166, abs=1e-3) and 0 <= done.change_after_map_s < 30
    assert "change" not in done.fields() and done.change["regions"] == CHANGE["regions"]
    assert mem.current().id == B and mem.current().change == "done"


def test_an_older_flight_reprocessed_queues_the_next_flights_change_again(tmp_path):
    """B's change is against A's map: when A is reprocessed (a new map), B's change is computed again,
    against the new A; when A is reprocessed into a failure, B's change is against nothing before it."""
    for f in (A, B, C):
        _flight(tmp_path, f)
    jobs, mem, events = _jobs(tmp_path, WRITES_CHANGE)
    jobs.start()
    try:
        for f in (A, B, C):
            jobs.after_map(f, FlightState.DONE)
        wait_for(lambda: sum(isinstance(e, FlightChangeDone) for e in events.events) == 2, 30.0, "B's and C's change")
        jobs.after_map(A, FlightState.DONE)  # A reprocessed
        wait_for(lambda: sum(isinstance(e, FlightChangeDone) for e in events.events) == 3, 30.0, "B's change again")
        started = [(e.flight, e.previous_flight) for e in events.events if isinstance(e, FlightChangeStarted)]
        assert started == [(B, A), (C, B), (B, A)]  # C's change is against B, which did not change
        assert {f.id: f.change for f in mem.history()} == {A: "none", B: "done", C: "done"}
        jobs.after_map(A, FlightState.FAILED)  # A now fails: B has no map before it
        assert {f.id: f.change for f in mem.history()} == {B: "none", C: "done"}
    finally:
        jobs.stop()
    assert mem.follow_up(C) is None  # the newest flight: nothing after it


def test_a_refusal_is_kept_with_its_reason(tmp_path):
    _flight(tmp_path, A)
    _flight(tmp_path, B)
    jobs, mem, events = _jobs(tmp_path, REFUSES)
    jobs.start()
    try:
        jobs.after_map(A, FlightState.DONE)
        jobs.after_map(B, FlightState.DEGRADED)
        failed = events.wait(FlightChangeFailed)
    finally:
        jobs.stop()
    assert failed.code == "not_comparable" and "rms 0.12 m" in failed.reason and failed.previous_flight == A
    refused = json.loads((tmp_path / "flights" / B / "change" / "refused.json").read_text())
    assert refused["code"] == "not_aligned" and refused["previous_flight"] == A
    assert mem.current().change == "refused"


def test_a_change_stopped_with_the_daemon_runs_again_at_the_next_start(tmp_path):
    _flight(tmp_path, A)
    _flight(tmp_path, B)
    jobs, mem, events = _jobs(tmp_path, "import time; print('{}', flush=True); time.sleep(60)")
    jobs.start()
    jobs.after_map(A, FlightState.DONE)
    jobs.after_map(B, FlightState.DONE)
    events.wait(FlightChangeStarted)
    jobs.stop(timeout=10)
    assert mem.current().change == "pending" and not any(isinstance(e, FlightChangeFailed) for e in events.events)
    again, mem2, events2 = _jobs(tmp_path, WRITES_CHANGE)
    again.start()
    try:
        done = events2.wait(FlightChangeDone)
    finally:
        again.stop()
    assert done.flight == B and mem2.current().change == "done"


def test_change_text_reads_like_the_operator_wants():
    line = change_text({**CHANGE, "status": "done", "previous_flight": A})
    assert line == (f"since {A}: cut 12.3 m³, fill 4.1 m³, 3 regions, machine moved 3.02 m / turned 19.8°, "
                    "aligned on terrain ±2.1 cm")
    assert change_text({"status": "refused", "previous_flight": A, "reason": "no overlap"}) == \
        f"since {A}: not compared: no overlap"
    assert split_product_name("change/dod.tif") == ("change", "dod.tif")
    assert isinstance(split_product_name("photos/x.jpg"), str) and isinstance(split_product_name("change/../x"), str)


PREFIX = "slopemap/ctest"


def test_the_change_on_the_wire_live_late_and_its_files(tmp_path):
    flight_dir = _flight(tmp_path, B)
    (flight_dir / "change").mkdir()
    (flight_dir / "change" / "dod.png").write_bytes(b"\x89PNG fake picture")
    (flight_dir / "change" / "change.json").write_text(json.dumps(CHANGE))
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    pub = Publisher(PublisherSettings(PREFIX, listen=(endpoint,)), data_dir=tmp_path,
                    list_flights=lambda: []).start()
    bus = EventBus([pub])
    mon = late = None
    try:
        mon = Monitor(KeySpace(PREFIX), ClientSettings((endpoint,))).open()
        wait_for(lambda: mon.state.alive, 10, "the monitor to see the daemon")
        # The alive token can reach the monitor before its subscription reaches the publisher: a put
        # seen proves the route (one put of the change alone could be lost to that race under load).
        wait_for(lambda: pub.publish_health({}) and mon.state.health, 20, "a health put at the monitor",
                 interval=0.2)
        bus.publish(FlightChangeDone(flight=B, previous_flight=A, cut_m3=12.34, fill_m3=4.12, net_m3=-8.22, regions=3,
                                     machine_shift_m=3.02, machine_turn_deg=19.8, alignment="terrain",
                                     alignment_rms_m=0.021, change_after_map_s=4.2, change=CHANGE))
        wait_for(lambda: (mon.state.flights.get(B) and mon.state.flights[B].change or {}).get("status") == "done",
                 10, "the change at the live monitor")
        ch = mon.state.flights[B].change
        assert ch["schema"] == "slopemap.change/1" and ch["previous_flight"] == A and ch["change_after_map_s"] == 4.2
        assert {f["name"] for f in ch["files"]} == {"change/dod.png", "change/change.json"}
        assert "machine moved 3.02 m" in mon.state.render()
        assert _flight_rows(mon.state)[0]["change"].startswith(f"since {A}: cut 12.3 m³")
        late = Monitor(KeySpace(PREFIX), ClientSettings((endpoint,))).open()
        wait_for(lambda: late.state.alive, 10, "the late monitor to see the daemon")
        late.refresh(PREFIX)
        assert late.state.flights[B].change["cut_m3"] == 12.34
        (tmp_path / "dl").mkdir()
        got = fetch_file(None, PREFIX, B, "change/dod.png", tmp_path / "dl", session=mon.session)
        assert got.read_bytes() == b"\x89PNG fake picture"
        with pytest.raises(FetchError):
            fetch_file(None, PREFIX, B, "photos/x.jpg", tmp_path / "dl", session=mon.session)
    finally:
        for m in (mon, late):
            if m is not None:
                m.close()
        pub.close()


def test_after_a_restart_the_change_is_read_back_from_disk(tmp_path):
    """A monitor joining a restarted daemon asks ``flights/*/change``: the changes on disk answer."""
    from slopemap.daemon.change_jobs import change_on_disk
    from slopemap.daemon.store import Store

    flight_dir = _flight(tmp_path, B)
    (flight_dir / "change").mkdir()
    (flight_dir / "change" / "change.json").write_text(json.dumps(CHANGE))
    store = Store(None)
    store.upsert_flight(id=B, system_id=1, start_ns=flight_time_ns(B), state=FlightState.DONE)
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    pub = Publisher(PublisherSettings(PREFIX, listen=(endpoint,)), data_dir=tmp_path, list_flights=store.flights,
                    load_change=lambda fid: change_on_disk(tmp_path / "flights", fid, A)).start()
    mon = None
    try:
        mon = Monitor(KeySpace(PREFIX), ClientSettings((endpoint,))).open()
        wait_for(lambda: mon.state.alive, 10, "the monitor to see the daemon")
        mon.refresh(PREFIX)
        ch = mon.state.flights[B].change
        assert ch["status"] == "done" and ch["previous_flight"] == A and ch["cut_m3"] == 12.34, ch
        assert [f["name"] for f in ch["files"]] == ["change/change.json"]
    finally:
        if mon is not None:
            mon.close()
        pub.close()
        store.close()


def test_a_refusal_by_the_real_change_step_reads_back_as_refused_after_a_restart(tmp_path):
    """The real `pipeline.change_child` on two folders that are no maps: it refuses, writing change.json
    with status "refused"; the site memory rebuilt from disk and a late joiner both read "refused"."""
    from slopemap.daemon.change_jobs import change_on_disk

    _flight(tmp_path, A)
    _flight(tmp_path, B)
    events = _Events()
    jobs = ChangeJobs(SiteMemory(tmp_path, "s"), bus=EventBus([events]), kill_grace_s=2)
    jobs.start()
    try:
        jobs.after_map(A, FlightState.DONE)
        jobs.after_map(B, FlightState.DONE)
        failed = events.wait(FlightChangeFailed, timeout=60)
    finally:
        jobs.stop()
    assert failed.code == "not_comparable", failed
    written = json.loads((tmp_path / "flights" / B / "change" / "change.json").read_text())
    assert written["status"] == "refused" and written["code"] == "not_a_map"
    (tmp_path / "sites" / "s" / "current.json").unlink()       # a restart that rebuilds the site memory
    mem = SiteMemory(tmp_path, "s")
    assert mem.ensure() == 2
    assert [(f.id, f.change) for f in mem.history()] == [(A, "none"), (B, "refused")]
    late = change_on_disk(tmp_path / "flights", B, A)
    assert late["status"] == "refused" and late["code"] == "not_a_map" and late["reason"], late


def _noisy_change(n: int) -> dict:
    """A change.json of a noisy map: `n` tiny regions, and the blocks only the files need."""
    regions = [{"id": i + 1, "kind": "fill", "area_m2": 0.5, "volume_m3": round(0.01 + i * 1e-4, 5),
                "volume_sigma_m3": 0.01, "max_abs_m": 0.12, "centroid_w": [1.0, 2.0], "bbox_w": [0, 0, 1, 1]}
               for i in range(n)]
    return {**CHANGE, "status": "ok", "regions": regions, "georeference": {"crs": "x" * 5000},
            "dod_grid_w": {"x_min": 0}, "picture": {"scale_m": 1.0}}


def test_a_noisy_change_makes_a_small_message(tmp_path):
    """5000 regions make no 1 MB message: the 100 largest and a count of the rest, live and from disk."""
    from slopemap.daemon.change_jobs import change_on_disk

    for fid in (B, C):
        (_flight(tmp_path, fid) / "change").mkdir()
    (tmp_path / "flights" / B / "change" / "change.json").write_text(json.dumps(_noisy_change(5000)))
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    pub = Publisher(PublisherSettings(PREFIX, listen=(endpoint,)), data_dir=tmp_path,
                    list_flights=lambda: [{"id": B}, {"id": C}],
                    load_change=lambda fid: change_on_disk(tmp_path / "flights", fid, A)).start()
    mon = None
    try:
        pub.publish_change(C, {**_noisy_change(5000), "previous_flight": B, "status": "done"})
        mon = Monitor(KeySpace(PREFIX), ClientSettings((endpoint,))).open()
        wait_for(lambda: mon.state.alive, 10, "the monitor to see the daemon")
        mon.refresh(PREFIX)
        for fid in (B, C):
            ch = mon.state.flights[fid].change
            assert ch is not None, fid
            assert len(ch["regions"]) == 100 and ch["regions_total"] == 5000 and ch["regions_left_out"] == 4900
            vols = [r["volume_m3"] for r in ch["regions"]]
            assert vols == sorted(vols, reverse=True) and vols[0] == pytest.approx(0.01 + 4999e-4)
            assert "georeference" not in ch and "picture" not in ch
            assert len(json.dumps(ch)) < 64 * 1024
            assert "5000 regions" in change_text(ch)
    finally:
        if mon is not None:
            mon.close()
        pub.close()


def test_a_reason_off_the_wire_prints_without_control_characters():
    line = change_text({"status": "refused", "previous_flight": "a\x1b[2Jb",
                        "reason": "no\x1b[31m over\nlap\x07" + "x" * 5000})
    assert "\x1b" not in line and "\n" not in line and "\x07" not in line
    assert line.startswith("since a?[2Jb: not compared: no?[31m over lap?") and len(line) < 700


def test_a_change_that_cannot_be_written_fails_and_says_why(tmp_path):
    """The change folder cannot be made (here a file stands where it goes; a full disk alike): the change
    fails with the reason, published, and is "failed", not "pending" for ever."""
    _flight(tmp_path, A)
    (_flight(tmp_path, B) / "change").write_text("in the way")
    jobs, mem, events = _jobs(tmp_path, WRITES_CHANGE)
    jobs.start()
    try:
        jobs.after_map(A, FlightState.DONE)
        jobs.after_map(B, FlightState.DONE)
        failed = events.wait(FlightChangeFailed)
        assert jobs.alive  # the worker lives on for the next flight
    finally:
        jobs.stop()
    assert failed.code == "failed" and failed.previous_flight == A and "cannot write" in failed.reason, failed
    assert str(tmp_path / "flights" / B / "change") in failed.reason
    assert mem.current().change == "failed"
