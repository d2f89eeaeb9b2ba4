"""inspect_file / format_report on finished, unfinished (being written) and truncated recordings."""

from __future__ import annotations

import time
from pathlib import Path

import pytest

from slopemap.daemon.inspect_mcap import InspectError, format_report, inspect_file
from slopemap.daemon.recorder import McapRecorder
from slopemap.core.schemas import encode_json, event_channel, frame_transform_channel, imu_sample_channel

T0 = 1_800_000_000_000_000_000
MS = 1_000_000
S = 1_000_000_000


def sample(i: int) -> bytes:
    return encode_json({"protocol": "rt-binary", "gyro_dps": {"x": 0, "y": 0, "z": 0},
                        "accel_g": {"x": 0, "y": 0, "z": 1}, "counter": i})


def record_with_gap(directory: Path) -> Path:
    """/imu at 100 Hz for 1 s, a 2 s hole, 1 s more; /events at 1 Hz with one 2.5 s interval."""
    recorder = McapRecorder(directory, prefix="gap", chunk_size=4_000, metadata={"slopemap": {"site": "s"}})
    imu = recorder.add_channel(imu_sample_channel())
    events = recorder.add_channel(event_channel())
    recorder.add_channel(frame_transform_channel())  # registered, never written
    recorder.start()
    times = [T0 + i * 10 * MS for i in range(100)] + [T0 + 3 * S + i * 10 * MS for i in range(100)]
    for i, t in enumerate(times):
        recorder.write(imu, t, sample(i))
    for t in [T0, T0 + 1 * S, T0 + 2 * S, T0 + 4500 * MS]:
        recorder.write(events, t, encode_json({"level": "info", "event": "e", "message": "", "fields": {}}))
    recorder.stop()
    [path] = directory.glob("*.mcap")
    return path


def test_finished_file_reports_counts_rates_and_the_deliberate_gap(tmp_path: Path) -> None:
    report = inspect_file(record_with_gap(tmp_path))

    assert report.finished and report.truncation is None and report.status == "finished"
    assert report.messages == 204
    assert report.metadata_names == ["slopemap"]
    assert (report.start_ns, report.end_ns) == (T0, T0 + 4500 * MS)
    assert report.duration_s == pytest.approx(4.5)
    by_topic = {c.topic: c for c in report.channels}
    assert set(by_topic) == {"/imu", "/events", "/tf"}

    imu = by_topic["/imu"]
    assert (imu.schema_name, imu.messages, imu.gaps) == ("slopemap.ImuSample", 200, 1)
    assert (imu.first_log_time_ns, imu.last_log_time_ns) == (T0, T0 + 3990 * MS)
    assert imu.largest_gap_s == pytest.approx(2.01)
    assert imu.rate_hz == pytest.approx(199 / 3.99)

    # 3 × the 1 s median is 3 s, so a 2.5 s interval at 1 Hz is not a gap.
    events = by_topic["/events"]
    assert (events.messages, events.gaps, events.largest_gap_s) == (4, 0, pytest.approx(2.5))

    tf = by_topic["/tf"]
    assert (tf.schema_name, tf.messages, tf.rate_hz, tf.gaps) == ("foxglove.FrameTransform", 0, None, 0)

    text = format_report(report)
    assert "finished" in text and "unfinished" not in text
    for needle in ("/imu", "/events", "/tf", "slopemap.ImuSample", "2.010", "slopemap"):
        assert needle in text


def test_unfinished_file_being_written_is_read_up_to_the_last_flush(tmp_path: Path) -> None:
    recorder = McapRecorder(tmp_path, prefix="live", flush_interval_s=0.05)
    imu = recorder.add_channel(imu_sample_channel())
    recorder.start()
    try:
        for i in range(150):
            recorder.write(imu, T0 + i * 10 * MS, sample(i))
        deadline = time.monotonic() + 5

        def flushed() -> bool:
            stats = recorder.snapshot()
            return stats.messages == 150 and (stats.last_flush_monotonic or 0) >= stats.last_write_monotonic

        while not flushed():
            assert time.monotonic() < deadline, "no flush"
            time.sleep(0.01)
        active = recorder.snapshot().current_path
        assert active is not None and active.name.endswith(".mcap.active")

        report = inspect_file(active)
    finally:
        recorder.stop()

    assert not report.finished
    assert report.messages == 150
    assert report.status.startswith("unfinished, read 150 messages up to the truncation")
    [imu_report] = report.channels
    assert (imu_report.messages, imu_report.gaps) == (150, 0)
    assert imu_report.rate_hz == pytest.approx(100.0)
    assert "unfinished, read 150 messages" in format_report(report)


def test_truncated_file_reports_what_was_readable(tmp_path: Path) -> None:
    source = record_with_gap(tmp_path / "src")
    data = source.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) // 2])

    report = inspect_file(cut)

    assert not report.finished and report.truncation
    assert 0 < report.messages < 204
    assert "unfinished" in format_report(report)


def test_non_mcap_and_missing_files_raise_inspect_error(tmp_path: Path) -> None:
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"\x00" * 100)
    with pytest.raises(InspectError, match="not an MCAP"):
        inspect_file(junk)
    with pytest.raises(InspectError, match="no such file"):
        inspect_file(tmp_path / "missing.mcap")
