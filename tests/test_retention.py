"""Retention: oldest recordings go first, nothing an unfinished flight needs is ever deleted."""

import os
import time
from pathlib import Path

from slopemap.daemon.retention import Candidate, apply_retention, plan_retention, recording_span
from slopemap.daemon.store import Store

S = 1_000_000_000
MiB = 2**20


def rec(i: int, start_s: int, size: int = 100 * MiB) -> Candidate:
    return Candidate(Path(f"r{i}.mcap"), size, start_s * S, (start_s + 600) * S, "recording")


def test_nothing_deleted_under_the_limit():
    assert plan_retention([rec(0, 0)], [], used_bytes=50, total_bytes=100, max_use_percent=90) == []


def test_oldest_recordings_go_first_until_under_the_limit():
    cands = [rec(2, 1200), rec(0, 0), rec(1, 600), rec(3, 1800)]
    plan = plan_retention(cands, [], used_bytes=950 * MiB, total_bytes=1000 * MiB, max_use_percent=80)
    assert [c.path.name for c in plan] == ["r0.mcap", "r1.mcap"]  # 150 MiB over: two files of 100


def test_recordings_an_unrecorded_flight_needs_are_protected():
    cands = [rec(0, 0), rec(1, 600), rec(2, 1200)]
    flight_window = [(700 * S, 900 * S)]  # inside r1
    plan = plan_retention(cands, flight_window, used_bytes=10_000 * MiB, total_bytes=10_000 * MiB,
                          max_use_percent=10)
    assert [c.path.name for c in plan] == ["r0.mcap", "r2.mcap"]


def test_done_flights_go_only_after_every_recording():
    flight = Candidate(Path("flights/f0"), 500 * MiB, 0, 10 * S, "flight")
    plan = plan_retention([flight, rec(5, 3000)], [], used_bytes=1000 * MiB, total_bytes=1000 * MiB,
                          max_use_percent=75)
    assert [c.kind for c in plan] == ["recording", "flight"]


def test_apply_retention_deletes_real_files_and_keeps_protected_ones(tmp_path):
    recs = tmp_path / "recordings"
    recs.mkdir()
    flights = tmp_path / "flights"
    now = time.time()
    paths = []
    for i, age_h in enumerate((5, 4, 3)):
        t = now - age_h * 3600
        p = recs / f"site_{time.strftime('%Y%m%dT%H%M%SZ', time.gmtime(t))}.mcap"
        p.write_bytes(b"x" * 1000)
        os.utime(p, (t + 600, t + 600))
        paths.append(p)
    store = Store(tmp_path / "db.sqlite")
    # A flight 4 h ago whose photos are still downloading: its recording (paths[1]) must stay.
    store.upsert_flight(id="f-open", system_id=1, start_ns=int((now - 4 * 3600 + 300) * 1e9), state="landed",
                        end_ns=int((now - 4 * 3600 + 400) * 1e9))
    (flights / "f-done").mkdir(parents=True)
    (flights / "f-done" / "flight.mcap").write_bytes(b"y" * 1000)
    store.upsert_flight(id="f-done", system_id=1, start_ns=int((now - 6 * 3600) * 1e9), state="done",
                        end_ns=int((now - 6 * 3600 + 100) * 1e9))
    # Finished flights of every kind may go; a failed one stays for someone to look at.
    for i, state in enumerate(("degraded", "ground_only", "no_photos", "failed")):
        (flights / f"f-{state}").mkdir(parents=True)
        (flights / f"f-{state}" / "flight.mcap").write_bytes(b"y" * 1000)
        store.upsert_flight(id=f"f-{state}", system_id=1, start_ns=int((now - (7 + i) * 3600) * 1e9), state=state,
                            end_ns=int((now - (7 + i) * 3600 + 100) * 1e9))
    assert recording_span(paths[0])[0] // S == int(now - 5 * 3600)
    deleted = apply_retention(recs, flights, store, max_use_percent=0.0001)  # any use is too much
    assert {c.path for c in deleted} == {paths[0], paths[2], flights / "f-done", flights / "f-degraded",
                                         flights / "f-ground_only", flights / "f-no_photos"}
    assert (flights / "f-failed").exists()
    assert paths[1].exists() and not paths[0].exists() and not (flights / "f-done").exists()
    store.close()


def test_retention_also_frees_space_up_to_the_floor_under_the_percentage():
    """75 % used is under a 90 % limit, but 2 MiB free is under a 3 MiB floor: the oldest goes."""
    cands = [rec(0, 0, 6 * MiB), rec(1, 3600, 1 * MiB)]
    plan = plan_retention(cands, [], used_bytes=6 * MiB, total_bytes=8 * MiB, max_use_percent=90,
                          free_bytes=2 * MiB, min_free_bytes=3 * MiB)
    assert [c.start_ns for c in plan] == [cands[0].start_ns]


def test_retention_at_100_percent_deletes_nothing_even_below_the_floor():
    cands = [rec(0, 0, 6 * MiB)]
    assert plan_retention(cands, [], used_bytes=8 * MiB, total_bytes=8 * MiB, max_use_percent=100,
                          free_bytes=0, min_free_bytes=3 * MiB) == []
