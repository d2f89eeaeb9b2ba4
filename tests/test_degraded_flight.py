"""A map that was made but falls short (no marker seen, too few photos registered) ends `degraded`:
the pipeline's reasons and the missing photos go into the store, the `flight.degraded` event, the
published result and the monitor, and a database rebuilt from flights/ finds the state again."""

import json
import sys
import time

from slopemap.daemon import jobs as jobs_mod
from slopemap.daemon.jobs import PipelineJobs
from slopemap.daemon.lifecycle import EventBus, FlightDegraded, FlightState, job_result
from slopemap.daemon.monitor import FlightView, MonitorState
from slopemap.daemon.publisher import FLIGHT_EVENT_WIRE, KIND_STATE, flight_event_for
from slopemap.daemon.store import Store
from slopemap.daemon.store_recovery import _flight_from_folder

REPORT = {"status": "degraded", "schema_version": 3,
          "degraded": [{"code": "no_markers", "reason": "no marker seen: scaled and levelled from GPS only",
                        "expected_error_m": 2.5},
                       {"code": "few_registered", "reason": "7 of 9 photos registered",
                        "missing": ["IMG_0004.JPG", "IMG_0008.JPG"]}],
          "sfm": {"registered": 7, "images": 9, "points": 1200}}

CHILD = ("import json, sys, pathlib\n"
         "out = pathlib.Path(sys.argv[1])\n"
         "(out / 'report.json').write_text(sys.argv[2])\n")


def wait(cond, timeout: float = 20.0) -> bool:
    end = time.monotonic() + timeout
    while time.monotonic() < end and not cond():
        time.sleep(0.05)
    return bool(cond())


def test_a_degraded_report_ends_the_job_degraded_with_its_reasons_and_missing_photos(tmp_path, monkeypatch):
    child = tmp_path / "child.py"
    child.write_text(CHILD)
    monkeypatch.setattr(jobs_mod, "child_command",
                        lambda record, out, conf, batch=False: [sys.executable, str(child), str(out), json.dumps(REPORT)])
    (tmp_path / "flights" / "F").mkdir(parents=True)
    store = Store(tmp_path / "slopemap.db")
    events = []
    jobs = PipelineJobs(store, tmp_path / "flights", bus=EventBus([events.append]))
    store.upsert_flight(id="F", system_id=1, start_ns=0, state=FlightState.RECORDED)
    jobs.start()
    try:
        assert wait(lambda: store.flight("F").state == FlightState.DEGRADED)
    finally:
        jobs.stop()
    row = store.flight("F")
    assert "no_markers: no marker seen" in row.reason and "few_registered: 7 of 9" in row.reason
    [ev] = [e for e in events if isinstance(e, FlightDegraded)]
    assert ev.level == "info" and ev.missing == ["IMG_0004.JPG", "IMG_0008.JPG"]
    assert ev.fields()["missing"] == 2 and "no_markers" in ev.fields()["reasons"]
    result = job_result(ev)
    assert result["state"] == "degraded" and result["missing"] == ["IMG_0004.JPG", "IMG_0008.JPG"]
    assert [d["code"] for d in result["degraded"]] == ["no_markers", "few_registered"]
    assert result["photos_registered"] == 7
    fid, kind, payload = flight_event_for(ev)
    assert (fid, kind) == ("F", "degraded") and payload["missing"] == ev.missing
    json.dumps(payload)  # it goes on the wire as JSON
    assert jobs.requeue("F") is False  # no flight.mcap here; a degraded flight is reprocessable otherwise
    store.close()


def test_the_monitor_shows_the_new_final_states_with_their_reasons():
    assert KIND_STATE["degraded"] == FlightState.DEGRADED
    assert KIND_STATE["no_photos"] == FlightState.NO_PHOTOS and KIND_STATE["ground_only"] == FlightState.GROUND_ONLY
    fv = FlightView("F")
    fv.apply({"kind": "degraded", "degraded": REPORT["degraded"], "missing": ["IMG_0004.JPG"]}, time.time())
    text = MonitorState._flight_text(fv, time.time())
    assert "degraded" in text and "few_registered: 7 of 9 photos registered" in text
    fv = FlightView("G")
    fv.apply({"kind": "ground_only", "reason": "never left the ground (armed 5 s): not processed"}, time.time())
    assert "ground_only" in MonitorState._flight_text(fv, time.time())
    assert {w.kind for w in FLIGHT_EVENT_WIRE.values()} >= {"degraded", "no_photos", "ground_only", "photo_not_taken"}


def test_a_rebuilt_database_finds_a_degraded_flight_again(tmp_path, monkeypatch):
    from slopemap.daemon import store_recovery

    class Meta:
        start_ns, system_id, end_ns, link_losses, reason = "1", "1", "2", "0", ""

    monkeypatch.setattr(store_recovery, "_record_metadata", lambda path: Meta)
    folder = tmp_path / "20261216T101500Z-s1"
    folder.mkdir()
    (folder / "report.json").write_text(json.dumps(REPORT))
    row = _flight_from_folder(folder)
    assert row["state"] == FlightState.DEGRADED and "few_registered" in row["reason"]
    Meta.reason = "never left the ground (armed 5 s): not processed"
    (folder / "report.json").unlink()
    assert _flight_from_folder(folder)["state"] == FlightState.GROUND_ONLY
