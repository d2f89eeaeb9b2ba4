"""Writing the flight record (format: `slopemap.core.flight_record`) from what the daemon stored.

A flight record holds everything the pipeline needs to reproduce the products on any machine: the
flight's window of the continuous recording (IMU, attitude, telemetry, events) plus a margin before
arming (the machine standing still while the UAV gets ready is the best slope data), every photo as
a foxglove.CompressedImage at its capture time with its capture pose, the camera information, and
metadata naming the flight. It is assembled from files already on disk, so building it again after a
crash gives the same file; it is written as `.tmp` and renamed only once complete.
"""

from __future__ import annotations

import logging
import os
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

from mcap.records import Channel, Message, Schema
from mcap.stream_reader import StreamReader

from ..core import flight_record as fr
from ..core.atomic import fsync_dir
from ..core.flight_record import FlightRecordWriter
from .store import CaptureRow, FlightRow

log = logging.getLogger(__name__)

PRE_FLIGHT_S = 60.0
POST_FLIGHT_S = 5.0
COPIED_TOPIC_PREFIXES = ("/imu", "/tf", "/events", "/uav/", "/mavlink/", "/daemon/health")
"""What the flight record takes from the continuous recording. Raw MAVLink frames (`/mavlink/raw`)
stay out: they hold the FTP traffic, i.e. every photo a second time."""
SKIPPED_TOPICS = ("/mavlink/raw",)


@dataclass(frozen=True)
class FlightRecordSummary:
    path: Path
    messages: int
    photos: int
    start_ns: int
    end_ns: int


def iter_recorded(paths: list[Path], start_ns: int, end_ns: int) -> Iterator[tuple[Schema | None, Channel, Message]]:
    """Messages of the given MCAP files within [start_ns, end_ns], finished or still being written.

    A file being written ends in a partial chunk; the stream reader stops there, which is exactly
    "everything flushed so far".
    """
    for path in paths:
        schemas_by_id: dict[int, Schema] = {}
        channels: dict[int, Channel] = {}
        try:
            with open(path, "rb") as f:
                try:
                    for record in StreamReader(f).records:
                        if isinstance(record, Schema):
                            schemas_by_id[record.id] = record
                        elif isinstance(record, Channel):
                            channels[record.id] = record
                        elif isinstance(record, Message) and start_ns <= record.log_time <= end_ns:
                            ch = channels.get(record.channel_id)
                            if ch is not None:
                                yield schemas_by_id.get(ch.schema_id), ch, record
                except Exception as e:  # the unfinished tail of an .active file
                    if not path.name.endswith(".active"):
                        log.warning("%s: read stopped early: %s", path, e)
        except OSError as e:
            log.warning("%s: cannot read: %s", path, e)


def recordings_overlapping(directory: Path, start_ns: int, end_ns: int) -> list[Path]:
    """Continuous recordings that may hold messages in the window, oldest first (by file time)."""
    out = []
    for p in sorted(directory.glob("*.mcap")) + sorted(directory.glob("*.mcap.active")):
        try:
            if p.stat().st_mtime_ns < start_ns:
                continue  # last written before the window opened
        except OSError:
            continue
        out.append(p)
    return out


def write_flight_record(flight: FlightRow, captures: list[CaptureRow], recordings: Path, out_dir: Path,
                        *, extra_metadata: dict[str, dict[str, str]] | None = None,
                        pre_s: float = PRE_FLIGHT_S, post_s: float = POST_FLIGHT_S) -> FlightRecordSummary:
    """`extra_metadata`: records the pipeline needs that live in the daemon's config, not in the
    recording: "imu" (mounting matrix, protocol) and "machine" (the marker layout file's text, climb
    limit), so the record alone reproduces the products anywhere."""
    end = flight.end_ns if flight.end_ns is not None else flight.start_ns
    t0, t1 = flight.start_ns - int(pre_s * 1e9), end + int(post_s * 1e9)
    out_dir.mkdir(parents=True, exist_ok=True)
    final = out_dir / "flight.mcap"
    tmp = out_dir / "flight.mcap.tmp"
    done = [c for c in captures if c.status == "done" and c.capture is not None]
    with open(tmp, "wb") as f:
        w = FlightRecordWriter(f)
        count = _copy_window(w, recordings, t0, t1)
        count += _add_photos(w, flight, done)
        failed = [c.image_index for c in captures if c.status not in ("done", "not_taken")]
        w.add_metadata(fr.META_FLIGHT, fr.FlightMetadata(
            id=flight.id, system_id=flight.system_id, start_ns=flight.start_ns, end_ns=end, window_start_ns=t0,
            window_end_ns=t1, photos=len(done), photos_missing=failed, link_losses=flight.link_losses,
            reason=flight.reason))
        _add_config_metadata(w, flight, extra_metadata)
        w.finish()
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, final)
    fsync_dir(out_dir)
    return FlightRecordSummary(final, count, len(done), t0, t1)


def _copy_window(w: FlightRecordWriter, recordings: Path, t0: int, t1: int) -> int:
    count = 0
    for schema, ch, msg in iter_recorded(recordings_overlapping(recordings, t0, t1), t0, t1):
        if ch.topic in SKIPPED_TOPICS or not ch.topic.startswith(COPIED_TOPIC_PREFIXES):
            continue
        w.copy(schema, ch, msg)
        count += 1
    return count


def _add_photos(w: FlightRecordWriter, flight: FlightRow, done: list[CaptureRow]) -> int:
    w.open_photo_channels()
    for row in done:
        cap = row.capture
        t = cap.time_utc_us * 1000 if cap.time_utc_us else flight.start_ns
        data = Path(row.local_path).read_bytes()
        if len(data) != row.size:
            raise OSError(f"{row.local_path}: {len(data)} bytes on disk, {row.size} verified at download")
        info = {**cap.to_json_dict(), "file": Path(row.local_path).name, "bytes": row.size, "crc32": row.crc32}
        w.add_photo(t, data, info)
    return 2 * len(done)


def _add_config_metadata(w: FlightRecordWriter, flight: FlightRow,
                         extra_metadata: dict[str, dict[str, str]] | None) -> None:
    """The "camera" record (the UAV's CAMERA_INFORMATION joins the configured calibration) and the rest."""
    extra = dict(extra_metadata or {})
    camera = dict(extra.pop(fr.META_CAMERA, {}))
    if flight.camera_json:
        camera["information"] = flight.camera_json
    if camera:
        w.add_metadata(fr.META_CAMERA, camera)
    for name, record in extra.items():
        w.add_metadata(name, record)


