"""Flight episodes from heartbeats and landed state: exact sequences, and real autopilot tlogs."""

from pathlib import Path

import pytest

from slopemap.daemon.flights import FlightTracker, flight_id
from slopemap.drivers.mavlink.telemetry import (CameraCaptureStatus, CameraImageCaptured, ExtendedSysState,
                                                Heartbeat, decode)

S = 1_000_000_000
DATA = Path(__file__).resolve().parents[2] / "shared" / "data"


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
