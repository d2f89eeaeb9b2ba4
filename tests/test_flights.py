"""Flight episodes from heartbeats and landed state: exact sequences, and real autopilot tlogs."""

from pathlib import Path

import pytest

from harness.shared_data import shared_data

from slopemap.daemon.flights import Flight, FlightTracker, flight_id, unique_flight_id
from slopemap.daemon.lifecycle import FlightState
from slopemap.drivers.mavlink.telemetry import (CameraCaptureStatus, CameraImageCaptured, ExtendedSysState,
                                                Heartbeat, decode)

S = 1_000_000_000
DATA = shared_data() or Path("/nonexistent")


def hb(armed: bool, sysid: int = 1, autopilot: int = 3) -> Heartbeat:
    return Heartbeat(sysid, 1, 2, autopilot, 128 if armed else 0, 0, 4)


def ess(state: str) -> ExtendedSysState:
    return ExtendedSysState(1, {"on_ground": 1, "in_air": 2, "takeoff": 3, "landing": 4}[state])


def cap(index: int, t_s: float = 0.0) -> CameraImageCaptured:
    return CameraImageCaptured(1, 100, 0, int(t_s * 1e6), 0, 35.0, 139.0, 50.0, 20.0, (1, 0, 0, 0), index, 1,
                               f"mftp://[;comp=100]/DCIM/IMG_{index:04d}.JPG")


def run(tracker: FlightTracker, script) -> list[str]:
    kinds = []
    for t, item in script:
        if isinstance(item, Heartbeat):
            evs = tracker.on_heartbeat(item, int(t * S))
        elif isinstance(item, ExtendedSysState):
            evs = tracker.on_extended_sys_state(item, int(t * S))
        elif item == "tick":
            evs = tracker.tick(int(t * S))
        else:
            raise AssertionError(item)
        kinds += [e.kind for e in evs]
    return kinds


def heartbeats(t0: float, t1: float, armed: bool, step: float = 1.0):
    t = t0
    while t < t1:
        yield t, hb(armed)
        t += step


def test_arm_fly_land_disarm_is_one_flight():
    tr = FlightTracker(disarm_debounce_s=2.0)
    script = [*heartbeats(0, 3, False), *heartbeats(3, 20, True), (5, ess("takeoff")), (10, ess("in_air")),
              (19, ess("landing")), (20, ess("on_ground")), *heartbeats(20, 30, False), (25, ess("on_ground"))]
    script.sort(key=lambda x: x[0])
    assert run(tr, script) == ["started", "airborne", "landed"]
    [f] = tr.finished
    assert f.start_ns == 3 * S and f.end_ns == 20 * S and f.airborne_ns == 5 * S
    assert f.id == flight_id(3 * S, 1) == "19700101T000003Z-s1"


def test_a_short_disarm_blip_does_not_end_the_flight():
    tr = FlightTracker(disarm_debounce_s=2.0)
    script = [*heartbeats(0, 5, True), (5, hb(False)), (6, hb(True)), *heartbeats(7, 10, True),
              *heartbeats(10, 15, False)]
    assert run(tr, script) == ["started", "landed"]
    assert len(tr.finished) == 1 and tr.finished[0].end_ns == 10 * S


def test_link_loss_is_never_a_landing_and_the_flight_continues():
    tr = FlightTracker(link_timeout_s=3.0)
    script = [*heartbeats(0, 10, True), *[(t, "tick") for t in range(10, 40)],  # 30 s of silence
              *heartbeats(40, 50, True), *heartbeats(50, 56, False)]
    kinds = run(tr, script)
    assert kinds == ["started", "link_lost", "link_regained", "landed"]
    [f] = tr.finished
    assert f.link_losses == 1 and f.start_ns == 0 and f.end_ns == 50 * S


def test_link_back_disarmed_closes_the_flight_after_the_outage():
    tr = FlightTracker(link_timeout_s=3.0, disarm_debounce_s=2.0)
    script = [*heartbeats(0, 10, True), *[(t, "tick") for t in range(10, 20)], *heartbeats(20, 25, False)]
    assert run(tr, script) == ["started", "link_lost", "link_regained", "landed"]
    assert tr.finished[0].end_ns == 20 * S


def test_disarmed_but_still_reported_in_the_air_waits_for_the_ground():
    tr = FlightTracker(disarm_debounce_s=1.0)
    script = [*heartbeats(0, 5, True), (1, ess("in_air")), *[(t, ess("in_air")) for t in (5, 6, 7)],
              *heartbeats(5, 9, False), (9, ess("on_ground")), (9.5, "tick")]
    script.sort(key=lambda x: x[0])
    kinds = run(tr, script)
    assert kinds == ["started", "airborne", "landed"]


def test_autopilot_without_extended_sys_state_lands_on_disarm_alone():
    tr = FlightTracker(disarm_debounce_s=2.0)
    kinds = run(tr, [*heartbeats(0, 10, True), *heartbeats(10, 14, False)])
    assert tr.on_relative_altitude(5.0, 1 * S) == []  # already landed: nothing
    assert kinds == ["started", "landed"]


def test_gcs_and_camera_heartbeats_are_ignored_generic_autopilots_are_not():
    tr = FlightTracker()
    assert tr.on_heartbeat(Heartbeat(255, 190, 6, 8, 128, 0, 4), 0) == []  # a GCS, "armed" flag set
    assert tr.on_heartbeat(Heartbeat(1, 100, 30, 8, 128, 0, 4), 0) == []  # a camera
    assert [e.kind for e in tr.on_heartbeat(hb(True, autopilot=0), S)] == ["started"]  # GENERIC


def test_missing_captures_come_from_the_camera_count():
    tr = FlightTracker()
    tr.on_capture_status(CameraCaptureStatus(1, 100, 40, 0), 0)
    tr.on_heartbeat(hb(True), 1 * S)
    for i in (40, 41, 43, 44):
        tr.on_capture(cap(i, 2 + i), (2 + i) * S)
    assert tr.on_capture(cap(41), 50 * S) == []  # a duplicate
    tr.on_capture_status(CameraCaptureStatus(1, 100, 46, 0), 60 * S)
    for t in range(61, 65):
        tr.on_heartbeat(hb(False), t * S)
    [f] = tr.finished
    assert f.expected_indexes() == list(range(40, 46))
    assert f.missing_indexes() == [42, 45]
    # A re-requested capture answered after landing joins the flight it belongs to.
    assert [e.kind for e in tr.on_capture(cap(45, 47), 70 * S)] == ["capture"]
    assert f.missing_indexes() == [42]


def replay(path: Path) -> tuple[FlightTracker, int, float]:
    from slopemap.drivers.mavlink.mav import mavutil

    conn = mavutil.mavlink_connection(str(path), robust_parsing=True)
    tr = FlightTracker()
    first = None
    bad = 0
    while True:
        msg = conn.recv_match()
        if msg is None:
            break
        if msg.get_type() == "BAD_DATA":
            bad += 1
            continue
        t = int(msg._timestamp * 1e9)
        first = first if first is not None else t
        typed = decode(msg)
        if isinstance(typed, Heartbeat):
            tr.on_heartbeat(typed, t)
        elif isinstance(typed, ExtendedSysState):
            tr.on_extended_sys_state(typed, t)
        tr.tick(t)
    tr.tick(t + 10 * S)
    return tr, bad, first


@pytest.mark.skipif(not (DATA / "ardusub-small.tlog").exists(), reason="shared/data not beside the clone")
def test_replay_of_a_real_tlog_gives_the_right_flight_window():
    tr, bad, first = replay(DATA / "ardusub-small.tlog")
    assert len(tr.finished) == 1 and tr.flight is None
    f = tr.finished[0]
    assert f.system_id == 1
    assert abs((f.start_ns - first) / S - 206.7) < 1.0
    assert abs((f.end_ns - first) / S - 222.7) < 1.0


@pytest.mark.skipif(not (DATA / "ardusub-corrupt-bytes.tlog").exists(), reason="shared/data not beside the clone")
def test_replay_of_a_corrupt_tlog_never_crashes_and_finds_no_flight():
    tr, bad, _ = replay(DATA / "ardusub-corrupt-bytes.tlog")
    assert bad > 1000
    assert tr.finished == [] and tr.flight is None


# -- clocks: the wall clock stamps, the monotonic clock times -------------------------------------
def run_clocked(tracker: FlightTracker, script) -> list[str]:
    """Like `run`, with (wall_s, mono_s, item): the two clocks given separately."""
    kinds = []
    for wall, mono, item in script:
        w, m = int(wall * S), int(mono * S)
        if isinstance(item, Heartbeat):
            evs = tracker.on_heartbeat(item, w, m)
        elif item == "tick":
            evs = tracker.tick(w, m)
        else:
            raise AssertionError(item)
        kinds += [e.kind for e in evs]
    return kinds


def test_a_wall_clock_step_back_after_disarm_still_lands_on_time():
    tr = FlightTracker(disarm_debounce_s=2.0)
    script = [(t, t, hb(True)) for t in range(1000, 1010)] + [(1010, 1010, hb(False))]
    # NTP steps the clock back an hour just after the disarm.
    script += [(t - 3600, t, hb(False)) for t in (1011, 1012)]
    assert run_clocked(tr, script) == ["started", "landed"]
    [f] = tr.finished
    assert f.end_ns == 1010 * S  # the disarm, stamped before the step


def test_a_wall_clock_step_forward_is_no_link_loss():
    tr = FlightTracker(link_timeout_s=3.0)
    script = [(t, t, hb(True)) for t in range(1000, 1005)]
    script += [(t + 3600, t, item) for t in range(1005, 1010) for item in (hb(True), "tick")]
    assert run_clocked(tr, script) == ["started"]
    assert tr.flight.link_losses == 0


def test_a_resumed_flight_whose_uav_is_never_heard_again_is_closed_after_the_timeout():
    tr = FlightTracker(link_timeout_s=3.0, open_flight_timeout_s=600.0)
    f = Flight("F", 1, 0, state=FlightState.IN_AIR)
    tr.resume(f, 1000 * S, 50 * S)
    assert [e.kind for e in tr.tick(1004 * S, 54 * S)] == ["link_lost"]
    assert tr.tick(1500 * S, 549 * S) == []
    [ev] = tr.tick(2000 * S, 651 * S)
    assert ev.kind == "landed" and ev.detail["closed"].startswith("no heartbeat for")
    assert f.state == FlightState.LANDED and f.end_ns == 1000 * S  # last heard: the resume
    assert tr.flight is None


def test_a_capture_re_requested_after_a_restart_joins_its_landed_flight_not_the_open_one():
    tr = FlightTracker()
    old = Flight("OLD", 1, 0, end_ns=100 * S, state=FlightState.LANDED, image_count_at_start=10,
                 image_count_at_end=14, captures={i: cap(i, 10 + i) for i in (10, 11, 13)})
    tr.resume_finished(old)
    tr.on_capture_status(CameraCaptureStatus(1, 100, 14, 0), 200 * S)
    tr.on_heartbeat(hb(True), 201 * S)               # a newer flight is open
    tr.on_capture(cap(14, 202), 202 * S)
    assert [e.flight.id for e in tr.on_capture(cap(12, 22), 203 * S)] == ["OLD"]
    assert old.missing_indexes() == [] and sorted(tr.flight.captures) == [14]


def test_a_landed_flight_resumed_after_a_restart_does_not_hide_a_replacement_uav():
    tr = FlightTracker()
    tr.resume_finished(Flight("OLD", 1, 0, end_ns=100 * S, state=FlightState.LANDED, image_count_at_start=0,
                              image_count_at_end=3, captures={0: cap(0)}))
    kinds = [e.kind for e in tr.on_heartbeat(hb(True, sysid=2), 200 * S)]
    assert kinds == ["started"] and tr.flight.system_id == 2


def test_flight_ids_get_a_suffix_on_collision():
    taken = {"20260101T000000Z-s1", "20260101T000000Z-s1-2"}
    assert unique_flight_id("20260101T000000Z-s1", taken.__contains__) == "20260101T000000Z-s1-3"
    assert unique_flight_id("20260101T000001Z-s1", taken.__contains__) == "20260101T000001Z-s1"
