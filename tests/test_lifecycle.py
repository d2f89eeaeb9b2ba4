"""The flight lifecycle: checked transitions, the event bus, and the event → zenoh kind table."""

import logging
import threading

import pytest

from slopemap.daemon.lifecycle import (TRANSITIONS, EventBus, FlightDone, FlightFailed, FlightLanded, FlightState,
                                       IllegalTransition, ImagesComplete, PhotoDownloaded, PhotoFailed,
                                       check_transition, job_result)
from slopemap.daemon.publisher import FLIGHT_EVENT_WIRE, KIND_STATE, flight_event_for
from slopemap.daemon.store import Store


def test_states_are_the_stored_strings():
    assert [s.value for s in FlightState] == ["armed", "in_air", "landed", "images_complete", "recorded", "queued",
                                              "processing", "done", "degraded", "failed", "no_photos",
                                              "ground_only"]
    assert set(TRANSITIONS) == set(FlightState)


def test_the_happy_path_and_a_reprocess_are_transitions():
    path = ["armed", "in_air", "landed", "images_complete", "recorded", "processing", "done", "queued", "processing",
            "failed", "queued"]
    for old, new in zip(path, path[1:]):
        assert check_transition("F", old, new) == new


def test_an_illegal_transition_raises_and_is_logged(caplog):
    with caplog.at_level(logging.ERROR), pytest.raises(IllegalTransition, match="done -> armed"):
        check_transition("F", "done", "armed")
    assert any(getattr(r, "event", "") == "flight.illegal_transition" for r in caplog.records)


def test_the_store_refuses_an_illegal_transition_and_keeps_the_state(tmp_path):
    store = Store(tmp_path / "db.sqlite")
    store.upsert_flight(id="F", system_id=1, start_ns=1, state=FlightState.ARMED)
    store.set_flight_state("F", FlightState.LANDED)
    with pytest.raises(IllegalTransition):
        store.set_flight_state("F", FlightState.DONE)
    with pytest.raises(IllegalTransition):
        store.upsert_flight(id="F", system_id=1, start_ns=1, state=FlightState.ARMED)
    assert store.flight("F").state is FlightState.LANDED
    store.close()


def test_a_failing_listener_does_not_stop_the_others(caplog):
    got = []

    def broken(event):
        raise RuntimeError("boom")

    bus = EventBus([broken, got.append])
    ev = ImagesComplete(flight="F", photos=3, failed=1)
    with caplog.at_level(logging.ERROR):
        bus.publish(ev)
    assert got == [ev] and "boom" in caplog.text
    assert ev.level == "warning" and ev.fields() == {"flight": "F", "photos": 3, "failed": 1}


def test_events_published_by_a_listener_come_after_the_current_one():
    bus = EventBus()
    order = []

    class Echo:
        def on_event(self, event):
            order.append(("echo", event.name))
            if isinstance(event, FlightDone):
                bus.publish(FlightFailed(flight="F", reason="x"))

    bus.add_listener(Echo())
    bus.add_listener(lambda e: order.append(("tail", e.name)))
    bus.publish(FlightDone(flight="F", summary={}))
    assert order == [("echo", "flight.done"), ("tail", "flight.done"), ("echo", "flight.failed"),
                     ("tail", "flight.failed")]


def test_publishing_from_many_threads_reaches_every_listener():
    seen = []
    lock = threading.Lock()

    def count(event):
        with lock:
            seen.append(event)

    bus = EventBus([count])
    threads = [threading.Thread(target=lambda: [bus.publish(FlightDone(flight="F", summary={})) for _ in range(200)])
               for _ in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert len(seen) == 800


def test_fields_keep_the_wire_names_and_leave_local_ones_out(tmp_path):
    ev = PhotoDownloaded(flight="F", image_index=2, size=10, seconds=0.5, done=1, total=3, path=tmp_path)
    assert ev.fields() == {"flight": "F", "image_index": 2, "bytes": 10, "seconds": 0.5, "done": 1, "total": 3}
    assert PhotoFailed(flight="F", image_index=2, reason="r").fields() == {"flight": "F", "image_index": 2,
                                                                          "reason": "r"}
    assert FlightFailed(flight="F", reason="r", summary={"status": "failed"}).fields() == {"flight": "F",
                                                                                          "reason": "r"}


def test_the_zenoh_table_covers_the_monitor_states():
    assert KIND_STATE["ended"] == "landed" and KIND_STATE["stage"] == "processing"
    assert KIND_STATE["reprocess_requested"] == "queued"
    assert FLIGHT_EVENT_WIRE[FlightLanded].kind == "ended"
    landed = FlightLanded(flight="F", system_id=1, duration_s=1.0, photos=2, expected=2, link_losses=0)
    assert flight_event_for(landed) == ("F", "ended", {"system_id": 1, "duration_s": 1.0, "photos": 2,
                                                       "expected": 2, "link_losses": 0})


def test_a_job_result_only_for_a_finished_job():
    assert job_result(FlightDone(flight="F", summary={"scale": 1.0})) == {"state": "done", "reason": "",
                                                                          "scale": 1.0}
    assert job_result(FlightFailed(flight="F", reason="r", summary={})) == {"state": "failed", "reason": "r"}
    assert job_result(FlightFailed(flight="F", reason="flight record: x")) is None
