"""The flight-record format: one self-contained MCAP per flight (`flights/<id>/flight.mcap`).

The daemon writes it, the pipeline reads it and the tests fake it, so its topics, metadata records and
keys are named here once. A record holds:

- the machine's IMU samples (`IMU_TOPIC`) and the daemon's attitude estimate (`ATTITUDE_TOPIC`), plus
  whatever else the daemon copies from its continuous recording;
- every photo as a foxglove.CompressedImage on `IMAGE_TOPIC`, each followed by its capture message
  (CAMERA_IMAGE_CAPTURED and the file's size and CRC) on `CAPTURE_TOPIC` at the same time; the reader
  pairs each capture with the photo written just before it;
- metadata records: "flight" (`FlightMetadata`), "camera" (`CameraMetadata`), "imu" (`ImuMetadata`) and
  "machine" (`MachineMetadata`), each a string → string map as MCAP metadata requires.
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterable
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import BinaryIO

import numpy as np
from mcap.exceptions import McapError
from mcap.reader import make_reader
from mcap.records import Channel, Message, Schema
from mcap.writer import CompressionType, Writer

from . import schemas
from .errors import SlopemapError

__all__ = [
    "ATTITUDE_TOPIC", "CAPTURE_TOPIC", "IMAGE_TOPIC", "IMU_TOPIC", "META_CAMERA", "META_FLIGHT", "META_IMU",
    "META_MACHINE", "CameraMetadata", "FlightMetadata", "FlightRecord", "FlightRecordError",
    "FlightRecordWriter", "ImuMetadata", "ImuSeries", "MachineMetadata", "RecordedPhoto", "read_flight_record",
]

IMU_TOPIC = schemas.IMU_TOPIC
ATTITUDE_TOPIC = schemas.ATTITUDE_TOPIC
IMAGE_TOPIC = "/camera/image"
CAPTURE_TOPIC = "/camera/capture"
READ_TOPICS = (IMAGE_TOPIC, CAPTURE_TOPIC, IMU_TOPIC, ATTITUDE_TOPIC)
"""What the pipeline reads back; everything else in a record is there for people (Foxglove)."""

PROFILE = "slopemap"
META_FLIGHT = "flight"
META_CAMERA = "camera"
META_IMU = "imu"
META_MACHINE = "machine"


class FlightRecordError(SlopemapError):
    """A flight record that cannot be opened ("no_flight_record") or is not MCAP ("bad_flight_record")."""

    def __init__(self, reason: str, code: str):
        super().__init__(reason)
        self.code = code


# -- metadata records -------------------------------------------------------------------------------

class _Record:
    """A metadata record as a dataclass: optional fields left as None are not written."""

    def to_record(self) -> dict[str, str]:
        out = {}
        for f in fields(self):
            v = getattr(self, f.name)
            if v is not None:
                out[f.name] = v if isinstance(v, str) else json.dumps(v) if isinstance(v, (list, tuple)) else str(v)
        return out

    @classmethod
    def from_record(cls, record: dict[str, str] | None):
        """The known keys of `record` (strings, as stored); unknown keys are ignored."""
        record = record or {}
        return cls(**{f.name: record[f.name] for f in fields(cls) if f.name in record})


@dataclass(frozen=True)
class FlightMetadata(_Record):
    """The "flight" record: which flight, when, and how complete the record is."""

    id: str | None = None
    system_id: int | str | None = None
    start_ns: int | str | None = None
    end_ns: int | str | None = None
    window_start_ns: int | str | None = None
    """Start of the copied recording window (a margin before arming: the machine standing still)."""
    window_end_ns: int | str | None = None
    photos: int | str | None = None
    photos_missing: list[int] | str | None = None
    """Image indices the UAV reported but the daemon could not download (JSON list)."""
    link_losses: int | str | None = None
    reason: str | None = None


@dataclass(frozen=True)
class CameraMetadata(_Record):
    """The "camera" record: CAMERA_INFORMATION as JSON, and a calibration file's text when configured."""

    information: str | None = None
    calibration: str | None = None


@dataclass(frozen=True)
class ImuMetadata(_Record):
    """The "imu" record: the mounting rotation (sensor → machine, a 3×3 JSON matrix) and the protocol."""

    mounting_matrix: list | str | None = None
    protocol: str | None = None


@dataclass(frozen=True)
class MachineMetadata(_Record):
    """The "machine" record: the marker layout file's text and the terrain's climb limit."""

    marker_layout_toml: str | None = None
    climb_limit_deg: float | str | None = None


# -- writing ----------------------------------------------------------------------------------------

class FlightRecordWriter:
    """Writes a flight record to an open binary file; call `finish` once everything is in."""

    def __init__(self, f: BinaryIO, library: str = "slopemap flight record"):
        self._w = Writer(f, compression=CompressionType.ZSTD)
        self._w.start(profile=PROFILE, library=library)
        self._schema_ids: dict[tuple[str, str, bytes], int] = {}
        self._channel_ids: dict[tuple[str, str], int] = {}

    def channel(self, topic: str, message_encoding: str, schema: Schema | None) -> int:
        """The channel id for (topic, encoding), registering it (and its schema, once) the first time."""
        key = (topic, message_encoding)
        if key not in self._channel_ids:
            sid = 0
            if schema is not None:
                skey = (schema.name, schema.encoding, schema.data)
                if skey not in self._schema_ids:
                    self._schema_ids[skey] = self._w.register_schema(schema.name, schema.encoding, schema.data)
                sid = self._schema_ids[skey]
            self._channel_ids[key] = self._w.register_channel(topic, message_encoding, sid)
        return self._channel_ids[key]

    def spec_channel(self, spec: schemas.ChannelSpec) -> int:
        schema = Schema(id=0, name=spec.schema_name, encoding=spec.schema_encoding, data=spec.schema_data)
        return self.channel(spec.topic, spec.message_encoding, schema)

    def copy(self, schema: Schema | None, channel: Channel, message: Message) -> None:
        """A message from another MCAP file, on a channel like its own."""
        ch = self.channel(channel.topic, channel.message_encoding, schema)
        self._w.add_message(ch, message.log_time, message.data, message.publish_time)

    def add_message(self, channel_id: int, time_ns: int, data: bytes) -> None:
        """Bytes as they are on a registered channel (what `copy` does; tests write damaged messages)."""
        self._w.add_message(channel_id, time_ns, data, time_ns)

    def add_imu_sample(self, time_ns: int, sample: dict) -> None:
        """One `slopemap.ImuSample` (JSON) on `IMU_TOPIC`."""
        ch = self.spec_channel(schemas.imu_sample_channel(IMU_TOPIC))
        self._w.add_message(ch, time_ns, schemas.encode_json(sample), time_ns)

    def open_photo_channels(self) -> None:
        """Register the photo channels now (the daemon's records have them even with no photo)."""
        self.spec_channel(schemas.compressed_image_channel(IMAGE_TOPIC))
        self.spec_channel(schemas.capture_channel(CAPTURE_TOPIC))

    def add_photo(self, time_ns: int, data: bytes, capture: dict) -> None:
        """A photo and then its capture message, the order `read_flight_record` pairs them in."""
        img = self.spec_channel(schemas.compressed_image_channel(IMAGE_TOPIC))
        cap = self.spec_channel(schemas.capture_channel(CAPTURE_TOPIC))
        self._w.add_message(img, time_ns, schemas.compressed_image_message(time_ns, data), time_ns)
        self._w.add_message(cap, time_ns, schemas.encode_json(capture), time_ns)

    def add_metadata(self, name: str, record: dict[str, str] | _Record) -> None:
        self._w.add_metadata(name, record.to_record() if isinstance(record, _Record) else dict(record))

    def finish(self) -> None:
        self._w.finish()


# -- reading ----------------------------------------------------------------------------------------

@dataclass(frozen=True)
class RecordedPhoto:
    time_ns: int
    """Log time of the capture message (the capture time when the camera reported one)."""
    capture: dict
    """The capture message as written (image_index, file, bytes, crc32, time_utc_us, lat_deg, q …);
    empty when the message was not a JSON object (`problem` says so)."""
    data: bytes | None
    """The photo's bytes; None when the record has a capture message without a photo before it."""
    problem: str | None = None
    """Why this photo cannot be used, found while reading (a photo message that does not decode, a
    capture that is not a JSON object); None when the messages read."""


@dataclass(frozen=True)
class ImuSeries:
    """The IMU samples of a record in the sensor's axes; `mag_ut` is NaN where a sample has none."""

    t_ns: np.ndarray
    accel_g: np.ndarray
    gyro_dps: np.ndarray
    mag_ut: np.ndarray

    def __len__(self) -> int:
        return len(self.t_ns)

    @property
    def has_mag(self) -> bool:
        return bool(len(self) and np.isfinite(self.mag_ut).all())


@dataclass
class FlightRecord:
    path: Path
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    """Every metadata record as stored, by name."""
    photos: list[RecordedPhoto] = field(default_factory=list)
    imu: ImuSeries | None = None
    attitude: list[tuple[int, dict]] = field(default_factory=list)
    """The daemon's `slopemap.Attitude` messages, (log time, message)."""
    bad_messages: list[str] = field(default_factory=list)
    """IMU and attitude messages left out because they do not decode, each with its reason."""

    @property
    def flight(self) -> FlightMetadata:
        return FlightMetadata.from_record(self.metadata.get(META_FLIGHT))

    @property
    def camera(self) -> CameraMetadata:
        return CameraMetadata.from_record(self.metadata.get(META_CAMERA))

    @property
    def imu_metadata(self) -> ImuMetadata:
        return ImuMetadata.from_record(self.metadata.get(META_IMU))

    @property
    def machine(self) -> MachineMetadata:
        return MachineMetadata.from_record(self.metadata.get(META_MACHINE))


def _xyz(d: dict | None) -> tuple[float, float, float] | None:
    if not isinstance(d, dict):
        return None
    try:
        return float(d["x"]), float(d["y"]), float(d["z"])
    except (KeyError, TypeError, ValueError):
        return None


class _ImuCollector:
    """Gathers `/imu` samples into arrays, leaving out samples without accelerometer or gyro."""

    def __init__(self):
        self.t: list[int] = []
        self.acc: list[tuple[float, float, float]] = []
        self.gyr: list[tuple[float, float, float]] = []
        self.mag: list[tuple[float, float, float]] = []

    def add(self, time_ns: int, sample: dict) -> None:
        a, g = _xyz(sample.get("accel_g")), _xyz(sample.get("gyro_dps"))
        if a is None or g is None:
            return
        self.t.append(time_ns)
        self.acc.append(a)
        self.gyr.append(g)
        self.mag.append(_xyz(sample.get("mag_ut")) or (math.nan,) * 3)

    def series(self) -> ImuSeries:
        shape = (len(self.t), 3)
        return ImuSeries(np.asarray(self.t, dtype=np.int64), np.asarray(self.acc, dtype=float).reshape(shape),
                         np.asarray(self.gyr, dtype=float).reshape(shape),
                         np.asarray(self.mag, dtype=float).reshape(shape))


def _decode_image(data: bytes) -> bytes:
    """The photo bytes of a foxglove.CompressedImage; `ValueError` when the message does not decode."""
    from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
    from google.protobuf.message import DecodeError

    img = CompressedImage()
    try:
        img.ParseFromString(data)
    except DecodeError as e:
        raise ValueError(f"photo message does not decode (foxglove.CompressedImage): {e}") from None
    return bytes(img.data)


def _json_object(data: bytes, what: str) -> dict:
    """A message's JSON object; `ValueError` naming `what` when it is not JSON or not an object."""
    try:
        obj = json.loads(data)
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise ValueError(f"{what} is not JSON: {e}") from None
    if not isinstance(obj, dict):
        raise ValueError(f"{what} is not a JSON object (got a {type(obj).__name__})")
    return obj


class _MessageReader:
    """Pairs photos with captures and gathers IMU and attitude messages; a message that does not
    decode is left out with its reason (`bad`), never the whole record."""

    def __init__(self, record: FlightRecord):
        self.record = record
        self.pending: list[bytes | ValueError] = []
        self.imu = _ImuCollector()

    def add(self, topic: str, msg: Message) -> None:
        if topic == IMAGE_TOPIC:
            try:
                self.pending.append(_decode_image(msg.data))
            except ValueError as e:
                self.pending.append(e)
        elif topic == CAPTURE_TOPIC:
            self._capture(msg)
        else:
            try:
                obj = _json_object(msg.data, f"{topic} message at {msg.log_time} ns")
            except ValueError as e:
                self.record.bad_messages.append(str(e))
                return
            if topic == IMU_TOPIC:
                self.imu.add(msg.log_time, obj)
            else:
                self.record.attitude.append((msg.log_time, obj))

    def _capture(self, msg: Message) -> None:
        data = self.pending.pop() if self.pending else None
        problem = str(data) if isinstance(data, ValueError) else None
        try:
            capture = _json_object(msg.data, "capture message")
        except ValueError as e:
            capture, problem = {}, str(e)
        self.record.photos.append(RecordedPhoto(msg.log_time, capture, None if problem else data, problem))


def _read_messages(reader, record: FlightRecord) -> None:
    r = _MessageReader(record)
    for _schema, ch, msg in reader.iter_messages(topics=list(READ_TOPICS), log_time_order=False):
        r.add(ch.topic, msg)
    record.imu = r.imu.series()


def read_flight_record(path: str | Path) -> FlightRecord:
    """Everything the pipeline needs from a flight record, photos included (so read it once)."""
    path = Path(path)
    try:
        f = open(path, "rb")
    except OSError as e:
        raise FlightRecordError(f"flight record {str(path)!r}: cannot open: {e.strerror or e}",
                                "no_flight_record") from e
    record = FlightRecord(path)
    try:
        with f:
            reader = make_reader(f)
            for m in reader.iter_metadata():
                record.metadata[m.name] = dict(m.metadata)
            _read_messages(reader, record)
    except (McapError, ValueError, OSError, EOFError) as e:
        why = str(e) or ("the file is empty" if _size(path) == 0 else type(e).__name__)
        raise FlightRecordError(f"flight record {str(path)!r}: not a readable MCAP file: {why}",
                                "bad_flight_record") from e
    return record


def photo_order(photos: Iterable[RecordedPhoto]) -> list[RecordedPhoto]:
    """Photos by image index, then time: the UAV's numbering is the flight's order (an index that is
    not an integer sorts as 0)."""
    def index(p: RecordedPhoto) -> int:
        i = p.capture.get("image_index", 0)
        return i if isinstance(i, int) and not isinstance(i, bool) else 0

    return sorted(photos, key=lambda p: (index(p), p.time_ns))


def _size(path) -> int | None:
    try:
        return Path(path).stat().st_size
    except OSError:
        return None
