"""McapRecorder, recover_active_files and the channel schemas, on real files in tmp_path."""

from __future__ import annotations

import base64
import errno
import json
import logging
import math
import os
import signal
import subprocess
import sys
import textwrap
import threading
import time
from pathlib import Path

import pytest
from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform
from google.protobuf import descriptor_pb2, descriptor_pool, message_factory
from mcap.reader import make_reader

from slopemap.daemon import recorder as recorder_module
from slopemap.daemon.recorder import (
    McapRecorder,
    RecorderError,
    RecoveryError,
    recover_active_files,
)
from slopemap.core.schemas import (
    ChannelSpec,
    EncodingError,
    SchemaError,
    attitude_channel,
    encode_json,
    event_channel,
    frame_transform_channel,
    frame_transform_message,
    health_channel,
    imu_sample_channel,
    json_channel,
    raw_bytes_channel,
    raw_bytes_message,
)

from harness.timing import deadline, wait_for

META = {"slopemap": {"site": "test-site", "config_digest": "abc123", "version": "0.1.0"}}


def imu_payload(counter: int) -> bytes:
    return encode_json(
        {
            "protocol": "rt-binary",
            "gyro_dps": {"x": 0.1, "y": -0.2, "z": 0.3},
            "accel_g": {"x": 0.01, "y": 0.02, "z": 0.99},
            "temperature_c": 25.5,
            "counter": counter,
        }
    )


def tf_payload(i: int) -> bytes:
    message = FrameTransform(parent_frame_id="world", child_frame_id="machine")
    message.translation.x = float(i)
    message.rotation.w = 1.0
    return message.SerializeToString()


def wait_until(predicate, timeout: float = 5.0, what: str = "the recorder's condition") -> None:
    wait_for(predicate, timeout, what, interval=0.01)


def read_all(path: Path):
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        messages = [(channel.topic, message) for _, channel, message in reader.iter_messages()]
        metadata = {record.name: record.metadata for record in reader.iter_metadata()}
    return summary, messages, metadata


def finished_files(directory: Path) -> list[Path]:
    return sorted(directory.glob("*.mcap"))


# ------------------------------------------------------------------------------- round trip


def test_round_trip_keeps_every_message_in_order_with_schemas_and_metadata(tmp_path: Path) -> None:
    finished: list[Path] = []
    recorder = McapRecorder(tmp_path, prefix="site", metadata=META, on_file_finished=finished.append)
    imu = recorder.add_channel(imu_sample_channel("/imu"))
    raw = recorder.add_channel(raw_bytes_channel("/imu/raw"))
    tf = recorder.add_channel(frame_transform_channel("/tf"))
    recorder.start()
    assert recorder.alive
    events = recorder.add_channel(event_channel("/events"))  # after start: must still be recorded

    t0 = 1_700_000_000_000_000_000
    expected = []
    for i in range(600):
        t = t0 + i * 1_000_000
        channel, topic, data = [
            (imu, "/imu", imu_payload(i)),
            (raw, "/imu/raw", raw_bytes_message(bytes([i % 256]) * 28, "/dev/ttyUSB0")),
            (tf, "/tf", tf_payload(i)),
            (events, "/events", encode_json({"level": "info", "event": "tick", "message": str(i), "fields": {}})),
        ][i % 4]
        assert recorder.write(channel, t, data, publish_time_ns=t - 5)
        expected.append((topic, t, data))
    recorder.stop()
    assert not recorder.alive

    [path] = finished_files(tmp_path)
    assert finished == [path]
    assert not list(tmp_path.glob("*.active"))
    assert path.name.startswith("site_") and path.name.endswith("Z.mcap")

    summary, messages, metadata = read_all(path)
    assert [(topic, m.log_time, m.data) for topic, m in messages] == expected
    assert all(m.publish_time == m.log_time - 5 for _, m in messages)
    encodings = {s.name: s.encoding for s in summary.schemas.values()}
    assert encodings == {
        "slopemap.ImuSample": "jsonschema",
        "slopemap.RawBytes": "jsonschema",
        "foxglove.FrameTransform": "protobuf",
        "slopemap.Event": "jsonschema",
    }
    channel_encodings = {c.topic: c.message_encoding for c in summary.channels.values()}
    assert channel_encodings == {"/imu": "json", "/imu/raw": "json", "/tf": "protobuf", "/events": "json"}
    assert metadata == META

    stats = recorder.snapshot()
    assert (stats.messages, stats.dropped, stats.files_finished, stats.error) == (600, 0, 1, None)
    assert stats.bytes == sum(len(d) for _, _, d in expected)


def test_protobuf_schema_alone_decodes_the_recorded_frame_transform(tmp_path: Path) -> None:
    recorder = McapRecorder(tmp_path, prefix="tf")
    tf = recorder.add_channel(frame_transform_channel())
    recorder.start()
    recorder.write(tf, 1_000, tf_payload(7))
    recorder.stop()

    [path] = finished_files(tmp_path)
    with open(path, "rb") as f:
        [(schema, channel, message)] = list(make_reader(f).iter_messages())
    # A fresh pool proves the FileDescriptorSet is self-contained (timestamp.proto included).
    pool = descriptor_pool.DescriptorPool()
    for file_proto in descriptor_pb2.FileDescriptorSet.FromString(schema.data).file:
        pool.Add(file_proto)
    cls = message_factory.GetMessageClass(pool.FindMessageTypeByName(schema.name))
    decoded = cls.FromString(message.data)
    assert (channel.topic, decoded.child_frame_id, decoded.translation.x) == ("/tf", "machine", 7.0)


# ------------------------------------------------------------------------------- splitting


def assert_files_self_contained(files: list[Path], topics: set[str]) -> list[tuple[str, object]]:
    everything = []
    for path in files:
        summary, messages, metadata = read_all(path)
        assert {c.topic for c in summary.channels.values()} == topics, path
        assert metadata == META, path
        assert messages, f"{path} is empty"
        everything += messages
    return everything


def test_split_by_size_gives_independently_readable_files(tmp_path: Path) -> None:
    recorder = McapRecorder(
        tmp_path, prefix="size", split_bytes=40_000, chunk_size=8_000, compression="none", metadata=META
    )
    imu = recorder.add_channel(imu_sample_channel())
    att = recorder.add_channel(attitude_channel())
    tf = recorder.add_channel(frame_transform_channel())
    recorder.start()
    n = 3000
    for i in range(n):
        # The queue is large enough for all of them, so none may be dropped.
        assert recorder.write(imu, 1_000 + i, imu_payload(i))
    recorder.stop()

    files = finished_files(tmp_path)
    assert len(files) >= 4, files
    messages = assert_files_self_contained(files, {"/imu", "/imu/attitude", "/tf"})
    assert [m.log_time for _, m in messages] == [1_000 + i for i in range(n)]
    sizes = [p.stat().st_size for p in files]
    assert max(sizes) < 40_000 + 8_000 + 4_000, sizes
    assert recorder.snapshot().files_finished == len(files)
    assert len({p.name for p in files}) == len(files)  # _NNN suffix keeps same-second names apart


def test_split_by_duration_gives_independently_readable_files(tmp_path: Path) -> None:
    recorder = McapRecorder(tmp_path, prefix="dur", split_seconds=0.4, flush_interval_s=0.1, metadata=META)
    imu = recorder.add_channel(imu_sample_channel())
    tf = recorder.add_channel(frame_transform_channel())
    recorder.start()
    count = 0
    deadline = time.monotonic() + 1.5
    while time.monotonic() < deadline:
        recorder.write(imu, time.time_ns(), imu_payload(count))
        count += 1
        time.sleep(0.005)
    recorder.stop()

    files = finished_files(tmp_path)
    assert 3 <= len(files) <= 5, files
    messages = assert_files_self_contained(files, {"/imu", "/tf"})
    assert len(messages) == count
    assert [json.loads(m.data)["counter"] for _, m in messages] == list(range(count))


# ------------------------------------------------------------------------------- crash and recovery

CRASH_CHILD = textwrap.dedent(
    """
    import sys, time
    from pathlib import Path
    from slopemap.daemon.recorder import McapRecorder
    from slopemap.core.schemas import encode_json, imu_sample_channel

    recorder = McapRecorder(Path(sys.argv[1]), prefix="crash", metadata={"slopemap": {"site": "crash"}})
    imu = recorder.add_channel(imu_sample_channel())
    recorder.start()
    print("started", flush=True)
    i = 0
    tick = time.monotonic()
    while True:
        sample = {"protocol": "rt-binary", "gyro_dps": {"x": 0, "y": 0, "z": 0},
                  "accel_g": {"x": 0, "y": 0, "z": 1}, "counter": i}
        recorder.write(imu, time.time_ns(), encode_json(sample))
        i += 1
        tick += 0.005  # 200 msg/s
        time.sleep(max(0.0, tick - time.monotonic()))
    """
)


@pytest.mark.slow
def test_sigkill_loses_about_a_second_and_recovery_gives_a_valid_file(tmp_path: Path) -> None:
    child = subprocess.Popen(
        [sys.executable, "-c", CRASH_CHILD, str(tmp_path)], stdout=subprocess.PIPE, text=True
    )
    try:
        assert child.stdout is not None
        assert child.stdout.readline().strip() == "started"
        time.sleep(2.5)
        killed_at_ns = time.time_ns()
        child.send_signal(signal.SIGKILL)
        child.wait(timeout=10)
    finally:
        if child.poll() is None:
            child.kill()
            child.wait()
    [active] = list(tmp_path.glob("*.mcap.active"))
    with open(active, "rb") as f, pytest.raises(Exception):
        make_reader(f).get_summary()  # the checked fact: no footer, no seeking reader

    [result] = recover_active_files(tmp_path)

    assert not result.quarantined
    assert result.source == active and not active.exists()
    assert result.path == active.with_name(active.name.removesuffix(".active"))
    summary, messages, metadata = read_all(result.path)
    assert len(messages) == result.messages >= 200
    counters = [json.loads(m.data)["counter"] for _, m in messages]
    assert counters == list(range(len(counters)))  # a prefix: nothing missing in the middle
    assert result.last_log_time_ns == messages[-1][1].log_time
    assert killed_at_ns - result.last_log_time_ns < 1.5e9
    assert metadata["slopemap"] == {"site": "crash"}
    assert metadata["slopemap.recovery"]["messages"] == str(result.messages)
    assert {s.encoding for s in summary.schemas.values()} == {"jsonschema"}


def make_finished_recording(directory: Path, n: int = 400) -> Path:
    recorder = McapRecorder(directory, prefix="src", chunk_size=4_000, metadata=META)
    imu = recorder.add_channel(imu_sample_channel())
    recorder.start()
    for i in range(n):
        recorder.write(imu, 1_000_000 + i, imu_payload(i))
    recorder.stop()
    [path] = finished_files(directory)
    return path


def test_truncated_active_file_is_recovered_up_to_the_cut(tmp_path: Path) -> None:
    source = make_finished_recording(tmp_path / "src")
    data = source.read_bytes()
    active = tmp_path / "cut_20260101T000000Z.mcap.active"
    active.write_bytes(data[: int(len(data) * 0.6)])

    [result] = recover_active_files(tmp_path)

    assert not result.quarantined and result.reason.startswith("truncated")
    assert result.path == tmp_path / "cut_20260101T000000Z.mcap"
    assert not active.exists()
    _, messages, metadata = read_all(result.path)
    assert 0 < len(messages) == result.messages < 400
    assert [m.data for _, m in messages] == [imu_payload(i) for i in range(len(messages))]
    assert metadata["slopemap"] == META["slopemap"]


def test_garbage_and_empty_active_files_are_quarantined_not_deleted(tmp_path: Path) -> None:
    garbage = tmp_path / "garbage.mcap.active"
    garbage.write_bytes(b"this is not an mcap file at all" * 10)
    header_only = tmp_path / "header.mcap.active"
    header_only.write_bytes(make_finished_recording(tmp_path / "src").read_bytes()[:40])
    empty = tmp_path / "empty.mcap.active"
    empty.write_bytes(b"")

    results = {r.source.name: r for r in recover_active_files(tmp_path)}

    assert set(results) == {"garbage.mcap.active", "header.mcap.active", "empty.mcap.active"}
    for name, result in results.items():
        assert result.quarantined and result.messages == 0, result
        assert result.path == tmp_path / name.replace(".mcap.active", ".mcap.corrupt")
        assert result.path.exists()
    assert results["garbage.mcap.active"].path.read_bytes() == b"this is not an mcap file at all" * 10
    assert not list(tmp_path.glob("*.active")) and not list(tmp_path.glob("*.mcap"))


def test_recovery_leaves_the_file_of_a_running_recorder_alone(tmp_path: Path) -> None:
    recorder = McapRecorder(tmp_path, prefix="live")
    imu = recorder.add_channel(imu_sample_channel())
    recorder.start()
    try:
        recorder.write(imu, 1, imu_payload(0))
        wait_until(lambda: recorder.snapshot().messages == 1)
        assert recover_active_files(tmp_path) == []
        assert recorder.snapshot().current_path.exists()
    finally:
        recorder.stop()
    assert len(finished_files(tmp_path)) == 1


def test_recovery_of_a_missing_directory_is_a_no_op_and_of_a_file_an_error(tmp_path: Path) -> None:
    assert recover_active_files(tmp_path / "absent") == []
    (tmp_path / "file").write_text("x")
    with pytest.raises(RecoveryError):
        recover_active_files(tmp_path / "file")


# ------------------------------------------------------------------------------- back-pressure and errors


def test_write_never_blocks_when_the_writer_is_stalled_and_drops_are_counted(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture
) -> None:
    gate = threading.Event()
    original = recorder_module.Writer.add_message

    def stalled_add_message(self, *args, **kwargs):
        gate.wait(10)  # a disk that hangs
        return original(self, *args, **kwargs)

    monkeypatch.setattr(recorder_module.Writer, "add_message", stalled_add_message)
    recorder = McapRecorder(tmp_path, prefix="stall", queue_size=100)
    imu = recorder.add_channel(imu_sample_channel())
    recorder.start()
    caplog.set_level(logging.WARNING, logger="slopemap.daemon.recorder")

    accepted = []
    slowest = 0.0
    for i in range(1000):
        began = time.perf_counter()
        if recorder.write(imu, i, imu_payload(i)):
            accepted.append(i)
        slowest = max(slowest, time.perf_counter() - began)
    dropped = recorder.snapshot().dropped
    gate.set()
    recorder.stop()

    # Not a timing target: a blocking write() would take as long as the stalled writer (seconds).
    assert slowest < 0.5
    assert 100 <= len(accepted) < 1000
    assert dropped == 1000 - len(accepted)
    assert any("dropped" in r.getMessage() for r in caplog.records if r.levelno == logging.WARNING)
    [path] = finished_files(tmp_path)
    _, messages, _ = read_all(path)
    assert [m.log_time for _, m in messages] == accepted  # everything accepted was written


def _disk_that_fills_during_a_data_write(monkeypatch: pytest.MonkeyPatch, recorder: McapRecorder):
    """(armed, full): once `armed` is set, the disk fills during the next write into a file that
    already holds messages, and stays full until `full` is cleared.

    Filling it from the test thread raced with the writer: on a busy machine it could land between
    finishing one file and starting the next, so no file held data when the disk filled, and none
    stayed .active for recovery to find.
    """
    armed, full = threading.Event(), threading.Event()
    original = recorder_module._RecordingFile.write

    def write(self, data):
        opened = recorder._file
        if armed.is_set() and opened is not None and opened.sink is self and opened.messages > 0:
            full.set()
        if full.is_set():
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        return original(self, data)

    monkeypatch.setattr(recorder_module._RecordingFile, "write", write)
    return armed, full


def test_disk_full_is_reported_recording_resumes_and_finished_files_survive(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture
) -> None:
    recorder = McapRecorder(
        tmp_path, prefix="full", split_bytes=20_000, chunk_size=4_000, flush_interval_s=0.05,
        retry_interval_s=0.2,
    )
    fill_armed, disk_full = _disk_that_fills_during_a_data_write(monkeypatch, recorder)
    imu = recorder.add_channel(imu_sample_channel())
    recorder.start()
    i = 0
    end = time.monotonic() + deadline(20)
    while recorder.snapshot().files_finished < 1:
        assert time.monotonic() < end, "no file was ever finished"
        recorder.write(imu, i, imu_payload(i))
        i += 1
        time.sleep(0.0005)  # paces the producer (about 2000 messages/s); no wait for anything
    finished_before = {path: path.read_bytes() for path in finished_files(tmp_path)}

    fill_armed.set()
    end = time.monotonic() + deadline(20)
    while recorder.snapshot().error is None:
        assert time.monotonic() < end, "the full disk was never reported"
        recorder.write(imu, i, imu_payload(i))
        i += 1
        time.sleep(0.001)  # pacing, as above
    failed = recorder.snapshot()
    assert "disk full" in failed.error and failed.write_errors >= 1
    assert any("RECORDING FAILED" in r.getMessage() for r in caplog.records if r.levelno == logging.ERROR)
    for _ in range(50):
        recorder.write(imu, i, imu_payload(i))  # must not raise while the disk is full
        i += 1
    wait_until(lambda: recorder.snapshot().dropped > 0, what="messages counted as dropped on the full disk")

    fill_armed.clear()
    disk_full.clear()
    wait_until(lambda: recorder.snapshot().error is None, what="recording to resume once there is room")
    recorder.write(imu, i, imu_payload(i))
    recorder.stop()

    assert finished_before and all(path.read_bytes() == data for path, data in finished_before.items())
    for path in finished_files(tmp_path):
        read_all(path)  # every finished file is still valid
    # The file that hit ENOSPC stays .active; recovery salvages or quarantines it, never deletes.
    leftovers = recover_active_files(tmp_path)
    assert len(leftovers) >= 1 and all(r.path.exists() for r in leftovers)
    assert not list(tmp_path.glob("*.active"))


def test_write_after_stop_is_refused_and_counted(tmp_path: Path) -> None:
    recorder = McapRecorder(tmp_path, prefix="stopped")
    imu = recorder.add_channel(imu_sample_channel())
    recorder.start()
    recorder.stop()
    assert recorder.write(imu, 1, imu_payload(0)) is False
    assert recorder.snapshot().dropped == 1
    with pytest.raises(RecorderError):
        recorder.start()


def test_misuse_and_bad_settings_are_refused(tmp_path: Path) -> None:
    with pytest.raises(RecorderError, match="chunk_size"):
        McapRecorder(tmp_path, prefix="x", chunk_size=2 * 1024 * 1024)
    with pytest.raises(RecorderError, match="compression"):
        McapRecorder(tmp_path, prefix="x", compression="gzip")  # type: ignore[arg-type]
    with pytest.raises(RecorderError, match="metadata"):
        McapRecorder(tmp_path, prefix="x", metadata={"slopemap": {"n": 1}})  # type: ignore[dict-item]
    recorder = McapRecorder(tmp_path, prefix="x")
    imu = recorder.add_channel(imu_sample_channel("/imu"))
    assert recorder.add_channel(imu_sample_channel("/imu")) == imu
    with pytest.raises(RecorderError, match="already registered"):
        recorder.add_channel(attitude_channel("/imu"))
    with pytest.raises(RecorderError, match="unknown channel"):
        recorder.write(99, 1, b"{}")
    with pytest.raises(TypeError):
        recorder.write(imu, 1, "not bytes")  # type: ignore[arg-type]


# ------------------------------------------------------------------------------- schemas


def test_encode_json_is_compact_and_refuses_nan_naming_the_field() -> None:
    assert encode_json({"a": 1, "b": [1.5, "x"]}) == b'{"a":1,"b":[1.5,"x"]}'
    with pytest.raises(EncodingError, match=r"\$\.gravity\.roll_deg"):
        encode_json({"gravity": {"roll_deg": math.nan}})


def test_raw_bytes_message_keeps_the_exact_bytes() -> None:
    data = bytes(range(256))
    decoded = json.loads(raw_bytes_message(data, "/dev/ttyUSB0"))
    assert base64.b64decode(decoded["data"]) == data
    assert (decoded["source"], decoded["bytes"]) == ("/dev/ttyUSB0", 256)
    schema = json.loads(raw_bytes_channel("/imu/raw").schema_data)
    assert schema["properties"]["data"]["contentEncoding"] == "base64"


def test_json_channels_carry_their_schema_and_are_deterministic() -> None:
    spec = imu_sample_channel("/imu")
    assert (spec.schema_name, spec.schema_encoding, spec.message_encoding) == (
        "slopemap.ImuSample", "jsonschema", "json",
    )
    schema = json.loads(spec.schema_data)
    assert schema["required"] == ["protocol", "gyro_dps", "accel_g"]
    assert {"mag_ut", "temperature_c", "counter", "battery_v", "device_euler_deg"} <= set(schema["properties"])
    assert imu_sample_channel("/imu") == spec
    attitude = json.loads(attitude_channel().schema_data)
    assert attitude["properties"]["gravity"]["properties"]["samples"]["type"] == "integer"
    with pytest.raises(SchemaError):
        json_channel("/x", "x", {"type": "array"})
    with pytest.raises(SchemaError):
        ChannelSpec("/x", "", "", b"", "json")


def test_frame_transform_schema_lists_dependencies_first() -> None:
    spec = frame_transform_channel()
    assert (spec.topic, spec.schema_name, spec.schema_encoding) == ("/tf", "foxglove.FrameTransform", "protobuf")
    names = [f.name for f in descriptor_pb2.FileDescriptorSet.FromString(spec.schema_data).file]
    assert names[-1] == "foxglove/FrameTransform.proto"
    assert "google/protobuf/timestamp.proto" in names and len(names) == len(set(names))


def test_frame_transform_message_maps_wxyz_to_foxglove_fields() -> None:
    decoded = FrameTransform.FromString(
        frame_transform_message(1_500_000_000, "world", "machine", (0.9, 0.1, 0.2, 0.3), (1.0, 2.0, 3.0))
    )
    assert (decoded.parent_frame_id, decoded.child_frame_id) == ("world", "machine")
    assert decoded.timestamp.ToNanoseconds() == 1_500_000_000
    assert (decoded.rotation.w, decoded.rotation.x, decoded.rotation.y, decoded.rotation.z) == (0.9, 0.1, 0.2, 0.3)
    assert (decoded.translation.x, decoded.translation.y, decoded.translation.z) == (1.0, 2.0, 3.0)


def test_health_channel_is_an_open_json_schema() -> None:
    spec = health_channel()
    schema = json.loads(spec.schema_data)
    assert (spec.topic, spec.schema_name, spec.schema_encoding) == ("/daemon/health", "slopemap.Health", "jsonschema")
    assert schema["additionalProperties"] is True and "recorder" in schema["properties"]


@pytest.mark.parametrize("compression", ["zstd", "lz4", "none"])
def test_every_compression_gives_a_readable_file(tmp_path: Path, compression: str) -> None:
    recorder = McapRecorder(tmp_path, prefix="c", compression=compression, chunk_size=2_000)  # type: ignore[arg-type]
    imu = recorder.add_channel(imu_sample_channel())
    recorder.start()
    for i in range(100):
        recorder.write(imu, i, imu_payload(i))
    recorder.stop()
    [path] = finished_files(tmp_path)
    _, messages, _ = read_all(path)
    assert [m.data for _, m in messages] == [imu_payload(i) for i in range(100)]


def test_active_file_that_was_finished_but_not_renamed_is_recovered_whole(tmp_path: Path) -> None:
    source = make_finished_recording(tmp_path / "src", n=50)
    active = tmp_path / "done_20260101T000000Z.mcap.active"
    active.write_bytes(source.read_bytes())  # the crash came between finish() and the rename

    [result] = recover_active_files(tmp_path)

    assert (result.quarantined, result.messages, result.last_log_time_ns) == (False, 50, 1_000_049)
    assert "footer" in result.reason
    assert len(read_all(result.path)[1]) == 50
