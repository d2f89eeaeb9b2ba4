"""The daemon's own seconds between the disarm and the pipeline child: the flight record waits for the
post-flight window to be *on disk*, which a forced recorder flush makes the window itself (5 s) plus a
small queueing margin, instead of the window plus a whole ``storage.flush_interval_s``; the record still
holds the whole window (the attitude's stillness may use it).

A real recorder on a real file, and the real daemon flying a simulated UAV whose recorder flushes only
every 20 s: the record comes within seconds of the window's end and still holds its messages.
"""

from __future__ import annotations

import sqlite3
import threading
from pathlib import Path

from mcap.reader import make_reader

from slopemap.core.schemas import encode_json, imu_sample_channel
from slopemap.daemon.flight_record import POST_FLIGHT_S, iter_recorded
from slopemap.daemon.recorder import McapRecorder
from slopemap.drivers.sim.uav import survey_mission

import harness.config
import harness.flight
from harness.flight import fly


def test_flush_now_puts_everything_written_before_it_in_the_file_at_once(tmp_path: Path) -> None:
    rec = McapRecorder(tmp_path, prefix="flush", flush_interval_s=60.0)
    imu = rec.add_channel(imu_sample_channel("/imu"))
    rec.start()
    try:
        for i in range(1, 201):
            assert rec.write(imu, i, encode_json({"counter": i}))
        assert rec.flush_now(timeout_s=5.0)
        [active] = list(tmp_path.glob("*.mcap.active"))
        got = [m.log_time for _, _, m in iter_recorded([active], 0, 10**12)]
        assert got == list(range(1, 201))  # without the forced flush: nothing before the 60 s interval
    finally:
        rec.stop()


def test_flush_now_answers_false_when_the_recorder_is_not_running(tmp_path: Path) -> None:
    rec = McapRecorder(tmp_path, prefix="idle")
    assert rec.flush_now(timeout_s=0.5) is False


def test_flush_requests_from_many_threads_are_all_answered(tmp_path: Path) -> None:
    rec = McapRecorder(tmp_path, prefix="many", flush_interval_s=60.0)
    ch = rec.add_channel(imu_sample_channel("/imu"))
    rec.start()
    answers: list[bool] = []
    try:
        def one(i: int) -> None:
            rec.write(ch, i + 1, encode_json({"i": i}))
            answers.append(rec.flush_now(timeout_s=10.0))

        threads = [threading.Thread(target=one, args=(i,)) for i in range(8)]
        for t in threads:
            t.start()
        for t in threads:
            t.join(15)
    finally:
        rec.stop()
    assert answers == [True] * 8


def test_the_record_is_written_right_after_the_post_flight_window_and_holds_it(tmp_path: Path, monkeypatch) -> None:
    # The harness config flushes every 0.5 s; this daemon flushes every 20 s (as a config sparing a slow
    # SD card might), so only a forced flush gets the window on disk before 20 s have passed.
    original = harness.config.uav_config

    def slow_flush(tmp: Path, port: int, extra: str = "", **kw) -> Path:
        cfg = original(tmp, port, extra, **kw)
        cfg.write_text(cfg.read_text().replace("flush_interval_s = 0.5", "flush_interval_s = 20.0"))
        return cfg

    monkeypatch.setattr(harness.flight, "uav_config", slow_flush)
    fly(tmp_path, survey_mission(4, seed=7), timeout=120)
    assert "flush_interval_s = 20.0" in (tmp_path / "slopemap.toml").read_text()
    data = tmp_path / "data"
    [(fid, end_ns)] = sqlite3.connect(data / "slopemap.db").execute("SELECT id, end_ns FROM flights").fetchall()
    record = data / "flights" / fid / "flight.mcap"
    written_after_s = (record.stat().st_mtime_ns - end_ns) / 1e9
    # Old code: 5 s + 20 s + 0.5 s. Here: the window, the queueing margin, the write (seconds of slack).
    assert POST_FLIGHT_S <= written_after_s < POST_FLIGHT_S + 8.0, written_after_s
    with open(record, "rb") as f:
        times = [m.log_time for _, ch, m in make_reader(f).iter_messages()
                 if ch.topic.startswith(("/uav/", "/mavlink/"))]
    assert max(times) >= end_ns + int((POST_FLIGHT_S - 1.5) * 1e9), (max(times) - end_ns) / 1e9
