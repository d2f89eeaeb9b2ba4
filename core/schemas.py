"""Channel definitions for the MCAP recording, so every channel opens in Foxglove.

Every channel the recorder writes carries a schema, so Foxglove decodes it without our code:
well-known foxglove protobuf schemas for geometry and images, JSON schema for our own messages
(IMU samples, attitude, raw bytes, events). A :class:`ChannelSpec` is all the recorder needs to register a channel in each
file it writes; the helpers below build them so callers never hand-write schema bytes.

JSON messages follow one convention: an optional field that is unknown is *omitted*, never
written as ``null``, so each field keeps the single type its schema names (Foxglove's plot and
raw-message panels rely on that).
"""

from __future__ import annotations

import base64
import functools
import dataclasses
import json
import math
import re
import sys
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from google.protobuf import descriptor_pb2
from google.protobuf.descriptor import FileDescriptor

from .errors import SlopemapError

__all__ = [
    "ATTITUDE",
    "ATTITUDE_TOPIC",
    "EVENT",
    "EVENTS_TOPIC",
    "HEALTH",
    "HEALTH_TOPIC",
    "IMU_SAMPLE",
    "IMU_TOPIC",
    "RAW_BYTES",
    "ChannelSpec",
    "EncodingError",
    "SchemaError",
    "attitude_channel",
    "attitude_schema",
    "camera_calibration_message",
    "encode_json",
    "event_channel",
    "event_schema",
    "mavlink_text_byte_fields",
    "foxglove_channel",
    "frame_transform_channel",
    "frame_transform_message",
    "frame_transforms_message",
    "grid_message",
    "health_channel",
    "health_schema",
    "imu_sample_channel",
    "imu_sample_schema",
    "json_channel",
    "point_cloud_message",
    "protobuf_channel",
    "raw_bytes_channel",
    "raw_bytes_message",
    "raw_bytes_schema",
    "set_pose",
]

IMU_SAMPLE = "slopemap.ImuSample"
RAW_BYTES = "slopemap.RawBytes"
ATTITUDE = "slopemap.Attitude"
EVENT = "slopemap.Event"
HEALTH = "slopemap.Health"

IMU_TOPIC = "/imu"
ATTITUDE_TOPIC = "/imu/attitude"
"""The machine attitude the service records (and the flight record copies)."""
EVENTS_TOPIC = "/events"
HEALTH_TOPIC = "/daemon/health"


class SchemaError(SlopemapError):
    """A channel definition that cannot be turned into a valid MCAP schema."""


class EncodingError(SlopemapError, ValueError):
    """A message that cannot be encoded faithfully (e.g. it holds NaN, which JSON cannot carry)."""


@dataclass(frozen=True)
class ChannelSpec:
    """Everything needed to register one channel (and its schema) in an MCAP file.

    Frozen and hashable so the recorder can compare specs and re-register the same channel in
    every split file.
    """

    topic: str
    schema_name: str
    schema_encoding: str
    schema_data: bytes
    message_encoding: str

    def __post_init__(self) -> None:
        if not self.topic:
            raise SchemaError("channel topic must not be empty")
        if not self.message_encoding:
            raise SchemaError(f"channel {self.topic!r}: message_encoding must not be empty")
        if not isinstance(self.schema_data, bytes):
            raise SchemaError(f"channel {self.topic!r}: schema_data must be bytes")
        # Foxglove cannot decode a channel without a schema; we never write one.
        if not self.schema_name or not self.schema_encoding or not self.schema_data:
            raise SchemaError(f"channel {self.topic!r}: a schema (name, encoding, data) is required")


# --------------------------------------------------------------------------------------------
# Generic builders


def json_channel(topic: str, schema_name: str, json_schema: Mapping[str, Any]) -> ChannelSpec:
    """A JSON-encoded channel described by a JSON schema (MCAP ``jsonschema`` encoding)."""
    if not isinstance(json_schema, Mapping) or json_schema.get("type") != "object":
        raise SchemaError(f"channel {topic!r}: a JSON schema with \"type\": \"object\" is required")
    # sort_keys makes the bytes deterministic, so identical specs compare equal.
    data = json.dumps(json_schema, sort_keys=True, separators=(",", ":")).encode("utf-8")
    return ChannelSpec(
        topic=topic,
        schema_name=schema_name,
        schema_encoding="jsonschema",
        schema_data=data,
        message_encoding="json",
    )


def protobuf_channel(topic: str, message_class: type) -> ChannelSpec:
    """A protobuf channel whose schema is the FileDescriptorSet of ``message_class``.

    MCAP readers rebuild the message type from the schema alone, so the set must hold the
    message's own .proto file and every file it imports (e.g. ``google/protobuf/timestamp.proto``),
    dependencies first.
    """
    descriptor = getattr(message_class, "DESCRIPTOR", None)
    if descriptor is None or not hasattr(descriptor, "file"):
        raise SchemaError(f"channel {topic!r}: {message_class!r} is not a protobuf message class")
    return ChannelSpec(
        topic=topic,
        schema_name=descriptor.full_name,
        schema_encoding="protobuf",
        schema_data=_file_descriptor_set(descriptor.file),
        message_encoding="protobuf",
    )


def _file_descriptor_set(root: FileDescriptor) -> bytes:
    fds = descriptor_pb2.FileDescriptorSet()
    seen: set[str] = set()

    def add(file: FileDescriptor) -> None:
        if file.name in seen:
            return
        seen.add(file.name)
        for dependency in file.dependencies:
            add(dependency)
        file.CopyToProto(fds.file.add())

    add(root)
    return fds.SerializeToString()


def frame_transform_channel(topic: str = "/tf") -> ChannelSpec:
    """foxglove.FrameTransform, which Foxglove's 3D panel uses to place frames."""
    from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform

    return protobuf_channel(topic, FrameTransform)


# --------------------------------------------------------------------------------------------
# JSON schemas of our own messages. Functions return fresh dicts so no caller can mutate a
# shared schema and silently change what every later file records.


def _number(description: str) -> dict[str, Any]:
    return {"type": "number", "description": description}


def _vector3(description: str, unit: str) -> dict[str, Any]:
    return {
        "type": "object",
        "description": description,
        "properties": {axis: _number(f"{axis} [{unit}]") for axis in ("x", "y", "z")},
        "required": ["x", "y", "z"],
    }


def imu_sample_schema() -> dict[str, Any]:
    """Schema of one decoded IMU sample (device frame, units in the field names)."""
    return {
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "title": IMU_SAMPLE,
        "description": "One decoded IMU sample in the IMU's own frame.",
        "type": "object",
        "properties": {
            "protocol": {
                "type": "string",
                "description": "Protocol the sample was decoded from (e.g. rt-binary, rt-ascii).",
            },
            "gyro_dps": _vector3("Angular rate", "deg/s"),
            "accel_g": _vector3("Specific force", "g"),
            "mag_ut": _vector3("Magnetic field", "uT"),
            "temperature_c": _number("Sensor temperature [degC]"),
            "counter": {"type": "integer", "description": "Device frame counter (wraps)."},
            "battery_v": _number("Battery voltage [V] (Bluetooth units)"),
            "device_euler_deg": {
                "type": "object",
                "description": "Attitude computed by the device itself, when it sends one [deg].",
                "properties": {
                    name: _number(f"{name} [deg]") for name in ("roll", "pitch", "yaw")
                },
                "required": ["roll", "pitch", "yaw"],
            },
        },
        "required": ["protocol", "gyro_dps", "accel_g"],
    }


def raw_bytes_schema() -> dict[str, Any]:
    """Schema of a raw byte chunk (serial IMU stream, MAVLink frame) kept beside parsed data."""
    return {
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "title": RAW_BYTES,
        "description": "Bytes exactly as received, so nothing is lost to a parser bug.",
        "type": "object",
        "properties": {
            "data": {
                "type": "string",
                "contentEncoding": "base64",
                "description": "The received bytes, base64-encoded.",
            },
            "source": {"type": "string", "description": "Where the bytes came from (port, URL)."},
            "bytes": {"type": "integer", "description": "Number of bytes in data (decoded)."},
        },
        "required": ["data", "source", "bytes"],
    }


def attitude_schema() -> dict[str, Any]:
    """Schema of the machine attitude estimate (AHRS plus the stationary gravity average)."""
    return {
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "title": ATTITUDE,
        "description": "Machine attitude; roll/pitch/yaw in degrees, M = Rz(yaw) Ry(pitch) Rx(roll).",
        "type": "object",
        "properties": {
            "roll_deg": _number("Roll [deg]"),
            "pitch_deg": _number("Pitch [deg]"),
            "yaw_deg": _number("Yaw [deg]"),
            "quaternion": {
                "type": "object",
                "description": "Same attitude as a unit quaternion.",
                "properties": {c: _number(c) for c in ("w", "x", "y", "z")},
                "required": ["w", "x", "y", "z"],
            },
            "source": {"type": "string", "description": "Estimator, e.g. \"ahrs\"."},
            "stationary": {"type": "boolean", "description": "Machine detected as stationary."},
            "gravity": {
                "type": "object",
                "description": "Gravity direction averaged while stationary (the slope input).",
                "properties": {
                    "roll_deg": _number("Roll from gravity [deg]"),
                    "pitch_deg": _number("Pitch from gravity [deg]"),
                    "roll_std_deg": _number("Standard deviation of roll [deg]"),
                    "pitch_std_deg": _number("Standard deviation of pitch [deg]"),
                    "samples": {"type": "integer", "description": "Samples averaged."},
                    "window_s": _number("Averaging window [s]"),
                },
                "required": ["roll_deg", "pitch_deg"],
            },
        },
        "required": ["roll_deg", "pitch_deg", "yaw_deg", "quaternion", "source", "stationary"],
    }


def event_schema() -> dict[str, Any]:
    """Schema of a daemon or link event (link lost, flight state change, recorder error...)."""
    return {
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "title": EVENT,
        "description": "A daemon or link event.",
        "type": "object",
        "properties": {
            "level": {"type": "string", "description": "debug, info, warning or error."},
            "event": {"type": "string", "description": "Machine-readable event name."},
            "message": {"type": "string", "description": "Human-readable text."},
            "fields": {
                "type": "object",
                "description": "Event-specific details.",
                "additionalProperties": True,
            },
        },
        "required": ["level", "event", "message"],
    }


def health_schema() -> dict[str, Any]:
    """Schema of the daemon's 1 Hz health record (the same content it publishes on zenoh).

    Open-ended on purpose (``additionalProperties``): health grows with the daemon, and an old
    schema must not make newer fields invisible.
    """
    counter = {"type": "integer"}
    return {
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "title": HEALTH,
        "description": "Daemon health snapshot.",
        "type": "object",
        "properties": {
            "uptime_s": _number("Seconds since the daemon started"),
            "imu_rate_hz": _number("IMU samples per second over the last period"),
            "disk_free_mib": _number("Free space in the recordings folder [MiB]"),
            "disk_low": {"type": "boolean", "description": "Free space below disk_low_mib: free some soon."},
            "disk_low_mib": _number("The disk-low threshold [MiB] (storage.disk_low_mib, at least min_free_mib)"),
            "recorder": {
                "type": "object",
                "description": "Recorder counters (McapRecorder.snapshot()).",
                "properties": {
                    "messages": counter,
                    "bytes": counter,
                    "dropped": counter,
                    "queue_depth": counter,
                    "file": {"type": "string"},
                    "error": {"type": "string"},
                },
                "additionalProperties": True,
            },
            "imu": {"type": "object", "description": "IMU link counters.", "additionalProperties": True},
        },
        "required": ["uptime_s"],
        "additionalProperties": True,
    }


def imu_sample_channel(topic: str = IMU_TOPIC) -> ChannelSpec:
    return json_channel(topic, IMU_SAMPLE, imu_sample_schema())


def raw_bytes_channel(topic: str) -> ChannelSpec:
    return json_channel(topic, RAW_BYTES, raw_bytes_schema())


def attitude_channel(topic: str = ATTITUDE_TOPIC) -> ChannelSpec:
    return json_channel(topic, ATTITUDE, attitude_schema())


def event_channel(topic: str = EVENTS_TOPIC) -> ChannelSpec:
    return json_channel(topic, EVENT, event_schema())


def health_channel(topic: str = HEALTH_TOPIC) -> ChannelSpec:
    return json_channel(topic, HEALTH, health_schema())


# --------------------------------------------------------------------------------------------
# Message encoding


def encode_json(obj: Any) -> bytes:
    """Compact UTF-8 JSON for a JSON channel; dataclass instances are converted field by field.

    NaN and infinity are refused (:class:`EncodingError`) rather than written: they are not JSON,
    and Foxglove and most JSON parsers reject the whole message.
    """
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        obj = dataclasses.asdict(obj)
    try:
        text = json.dumps(obj, separators=(",", ":"), ensure_ascii=False, allow_nan=False)
    except ValueError as exc:
        raise EncodingError(f"cannot encode as JSON: {exc} (in {_find_non_finite(obj)})") from exc
    except TypeError as exc:
        raise EncodingError(f"cannot encode as JSON: {exc}") from exc
    return text.encode("utf-8")


def _find_non_finite(obj: Any, path: str = "$") -> str:
    """Path of the first NaN/inf, so the error names the offending field."""
    if isinstance(obj, float) and not math.isfinite(obj):
        return path
    if isinstance(obj, Mapping):
        for key, value in obj.items():
            found = _find_non_finite(value, f"{path}.{key}")
            if found:
                return found
    elif isinstance(obj, (list, tuple)):
        for index, value in enumerate(obj):
            found = _find_non_finite(value, f"{path}[{index}]")
            if found:
                return found
    return ""


def frame_transform_message(
    log_time_ns: int,
    parent_frame_id: str,
    child_frame_id: str,
    quaternion: tuple[float, float, float, float],
    translation: tuple[float, float, float] = (0.0, 0.0, 0.0),
) -> bytes:
    """Serialized foxglove.FrameTransform for :func:`frame_transform_channel`.

    ``quaternion`` is (w, x, y, z), the order our attitude code uses; foxglove stores x, y, z, w
    fields, so the order is spelled out here once rather than at every call site.
    """
    from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform

    w, x, y, z = quaternion
    message = FrameTransform(parent_frame_id=parent_frame_id, child_frame_id=child_frame_id)
    message.timestamp.FromNanoseconds(int(log_time_ns))
    message.translation.x, message.translation.y, message.translation.z = translation
    message.rotation.w, message.rotation.x, message.rotation.y, message.rotation.z = w, x, y, z
    return message.SerializeToString()


def raw_bytes_message(data: bytes, source: str) -> bytes:
    """Encode received bytes as a :data:`RAW_BYTES` message."""
    return encode_json(
        {"data": base64.b64encode(data).decode("ascii"), "source": source, "bytes": len(data)}
    )


# --------------------------------------------------------------------------------------------
# The UAV side: position, photos, and every MAVLink message type as its own JSON channel.

CAPTURE = "slopemap.CameraCapture"

_MAVLINK_JSON_TYPES = {
    "float": "number", "double": "number", "char": "string",
    **{f"{s}int{n}_t": "integer" for s in ("", "u") for n in (8, 16, 32, 64)},
}


_MAVLINK_TEXT_BYTES = {("CAMERA_INFORMATION", "vendor_name"), ("CAMERA_INFORMATION", "model_name")}
"""Used only when the dialect's XML is not beside pymavlink's generated module (`mavlink_text_byte_fields`)."""

_TEXT_WORDS = re.compile(r"\b(name|names|uri|url|path|string|text)\b", re.IGNORECASE)
"""What a ``uint8_t[N]`` field's XML description says when the bytes are text."""


def mavlink_text_byte_fields(msg_class: Any) -> frozenset[tuple[str, str]]:
    """(message, field) of every ``uint8_t[N]`` field of `msg_class`'s dialect that holds text.

    MAVLink declares some text as ``uint8_t[N]`` rather than ``char[N]`` (CAMERA_INFORMATION's vendor and
    model names, RESOURCE_REQUEST's uri and storage path): pymavlink decodes them as lists of integers.
    Which ones is read from the dialect's own XML (pymavlink installs it beside the generated module,
    includes followed): a field whose description calls it a name, URI, URL, path, string or text.
    Opaque bytes (a UID, log or RTCM data, an OpenDroneID that may be a binary UUID) do not say so and
    stay number lists. A ``char[N]`` field needs nothing: pymavlink already gives it as ``str``."""
    module = sys.modules.get(getattr(msg_class, "__module__", ""))
    path = Path(getattr(module, "__file__", "") or "").with_suffix(".xml")
    return _text_byte_fields(str(path)) if path.is_file() else frozenset(_MAVLINK_TEXT_BYTES)


@functools.lru_cache(maxsize=8)
def _text_byte_fields(xml_path: str) -> frozenset[tuple[str, str]]:
    import xml.etree.ElementTree as ET

    out: set[tuple[str, str]] = set()
    todo, seen = [Path(xml_path)], set()
    while todo:
        p = todo.pop()
        if p in seen or not p.is_file():
            continue
        seen.add(p)
        root = ET.parse(p).getroot()
        todo += [p.parent / (inc.text or "").strip() for inc in root.iter("include")]
        for m in root.iter("message"):
            for f in m.iter("field"):
                if (f.get("type") or "").startswith("uint8_t[") and _TEXT_WORDS.search(f.text or ""):
                    out.add((m.get("name"), f.get("name")))
    return frozenset(out)


def _mavlink_fields(msg_class: Any) -> list[tuple[str, str, int]]:
    """(name, JSON type, array length or 0) of each field, in XML order.

    pymavlink's ``fieldnames`` and ``fieldtypes`` are in XML order but ``array_lengths`` is in wire
    order (``ordered_fieldnames``: sorted by type size, extensions last), so the lengths are paired by
    name; pairing them by position gives half the fields another field's shape."""
    lengths = dict(zip(msg_class.ordered_fieldnames, getattr(msg_class, "array_lengths", None)
                       or [0] * len(msg_class.ordered_fieldnames)))
    out = []
    for name, ftype in zip(msg_class.fieldnames, msg_class.fieldtypes):
        text = ftype == "char" or (msg_class.msgname, name) in mavlink_text_byte_fields(msg_class)
        out.append((name, "string" if text else _MAVLINK_JSON_TYPES.get(ftype, "number"), lengths.get(name, 0)))
    return out


def mavlink_message_schema(msg_class: Any) -> dict[str, Any]:
    """A JSON schema for one pymavlink message class, from its field names, types and array lengths,
    so each decoded MAVLink type records (and plots in Foxglove) with its real field types.

    Integer and text fields are required: pymavlink gives every field, extension fields a MAVLink 1
    frame or a trimmed MAVLink 2 payload lacks included (as zeros). Float fields (and float arrays)
    are not: one that is NaN ("unknown" in MAVLink) is left out of the JSON (`mavlink_message_json`)."""
    properties: dict[str, Any] = {"_system_id": {"type": "integer"}, "_component_id": {"type": "integer"}}
    required = ["_system_id", "_component_id"]
    for name, base, length in _mavlink_fields(msg_class):
        if base == "string":
            properties[name] = {"type": "string", **({"maxLength": length} if length else {})}
        elif length:
            properties[name] = {"type": "array", "items": {"type": base}, "minItems": length, "maxItems": length}
        else:
            properties[name] = {"type": base}
        if base != "number":
            required.append(name)
    return {"$schema": "https://json-schema.org/draft/2020-12/schema",
            "title": f"mavlink.{msg_class.msgname}", "type": "object", "properties": properties,
            "required": required}


def mavlink_message_channel(msg_class: Any) -> ChannelSpec:
    return json_channel(f"/mavlink/{msg_class.msgname}", f"mavlink.{msg_class.msgname}",
                        mavlink_message_schema(msg_class))


def mavlink_message_json(msg: Any) -> bytes:
    """A decoded pymavlink message as JSON, each field of the type `mavlink_message_schema` gives it:
    text as strings (cut at the first NUL), NaN floats and float arrays holding a NaN left out."""
    d: dict[str, Any] = {"_system_id": msg.get_srcSystem(), "_component_id": msg.get_srcComponent()}
    for name, base, _length in _mavlink_fields(type(msg)):
        v = getattr(msg, name)
        if base == "string":
            v = _mavlink_text(v)
        elif isinstance(v, float) and not math.isfinite(v):
            continue
        elif isinstance(v, list):
            if not all(not isinstance(x, float) or math.isfinite(x) for x in v):
                continue
            v = list(v)
        d[name] = v
    return encode_json(d)


def _mavlink_text(v: Any) -> str:
    """A text field as pymavlink gives it (str, bytes, or a list of byte values) as a string."""
    if isinstance(v, str):
        return v.split("\0", 1)[0]
    raw = bytes(v) if isinstance(v, (bytes, bytearray)) else bytes(int(x) & 0xFF for x in v)
    return raw.split(b"\0", 1)[0].decode("utf-8", "replace")


def location_fix_channel(topic: str = "/uav/position") -> ChannelSpec:
    """foxglove.LocationFix: Foxglove's map panel draws the UAV's track from it."""
    from foxglove_schemas_protobuf.LocationFix_pb2 import LocationFix

    return protobuf_channel(topic, LocationFix)


def location_fix_message(time_ns: int, lat_deg: float, lon_deg: float, alt_m: float, frame_id: str = "uav",
                         horizontal_std_m: float | None = None, vertical_std_m: float | None = None) -> bytes:
    from foxglove_schemas_protobuf.LocationFix_pb2 import LocationFix

    fix = LocationFix(frame_id=frame_id, latitude=lat_deg, longitude=lon_deg, altitude=alt_m)
    fix.timestamp.FromNanoseconds(int(time_ns))
    if horizontal_std_m is not None and vertical_std_m is not None:
        h, v = horizontal_std_m ** 2, vertical_std_m ** 2
        fix.position_covariance.extend([h, 0, 0, 0, h, 0, 0, 0, v])
        fix.position_covariance_type = LocationFix.DIAGONAL_KNOWN
    return fix.SerializeToString()


def compressed_image_channel(topic: str = "/camera/image") -> ChannelSpec:
    """foxglove.CompressedImage: the survey photos, byte for byte as the camera wrote them."""
    from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage

    return protobuf_channel(topic, CompressedImage)


def compressed_image_message(time_ns: int, data: bytes, fmt: str = "jpeg", frame_id: str = "camera") -> bytes:
    from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage

    img = CompressedImage(frame_id=frame_id, data=data, format=fmt)
    img.timestamp.FromNanoseconds(int(time_ns))
    return img.SerializeToString()


def capture_schema() -> dict[str, Any]:
    return {
        "$schema": "https://json-schema.org/draft/2020-12/schema", "title": CAPTURE, "type": "object",
        "description": "One photo of the flight: the camera's CAMERA_IMAGE_CAPTURED and the local file.",
        "properties": {
            "image_index": {"type": "integer"}, "file_url": {"type": "string"},
            "file": {"type": "string", "description": "name of the photo in the flight's photos/ folder"},
            "bytes": {"type": "integer"}, "crc32": {"type": "integer"},
            "time_utc_us": {"type": "integer"}, "lat_deg": {"type": "number"}, "lon_deg": {"type": "number"},
            "alt_amsl_m": {"type": "number"}, "rel_alt_m": {"type": "number"},
            "q": {"type": "object", "properties": {k: {"type": "number"} for k in "wxyz"}},
            "capture_result": {"type": "integer"}, "system_id": {"type": "integer"},
            "component_id": {"type": "integer"}, "camera_id": {"type": "integer"},
            "time_boot_ms": {"type": "integer"},
        },
        "required": ["image_index", "file"],
    }


def capture_channel(topic: str = "/camera/capture") -> ChannelSpec:
    return json_channel(topic, CAPTURE, capture_schema())


# --------------------------------------------------------------------------------------------
# The map in Foxglove (products.mcap): cloud, grids, scene entities, transform tree, calibrations.


def _foxglove_class(name: str) -> type:
    """The foxglove_schemas_protobuf message class `name` (e.g. "PointCloud")."""
    import importlib

    return getattr(importlib.import_module(f"foxglove_schemas_protobuf.{name}_pb2"), name)


def foxglove_channel(topic: str, name: str) -> ChannelSpec:
    """A protobuf channel of the well-known schema ``foxglove.<name>`` (Grid, SceneUpdate, ...)."""
    return protobuf_channel(topic, _foxglove_class(name))


def set_pose(pose: Any, translation, quaternion) -> None:
    """`quaternion` (w, x, y, z), as everywhere in our code, into a foxglove Pose (x, y, z, w fields)."""
    pose.position.x, pose.position.y, pose.position.z = (float(v) for v in translation)
    w, x, y, z = (float(v) for v in quaternion)
    pose.orientation.w, pose.orientation.x, pose.orientation.y, pose.orientation.z = w, x, y, z


def point_cloud_message(time_ns: int, frame_id: str, xyz, rgb=None) -> bytes:
    """foxglove.PointCloud: x, y, z float32 then red, green, blue, alpha uint8 (16 bytes a point),
    the colour fields Foxglove's 3D panel reads; float32 keeps millimetres within a few km of the origin."""
    import numpy as np

    cls = _foxglove_class("PointCloud")
    field_cls = _foxglove_class("PackedElementField")
    xyz = np.asarray(xyz, dtype=np.float64).reshape(-1, 3)
    arr = np.zeros(len(xyz), dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("red", "u1"), ("green", "u1"),
                                     ("blue", "u1"), ("alpha", "u1")])
    arr["x"], arr["y"], arr["z"] = xyz[:, 0], xyz[:, 1], xyz[:, 2]
    rgb = np.full((len(xyz), 3), 200, np.uint8) if rgb is None else np.asarray(rgb).astype(np.uint8)
    arr["red"], arr["green"], arr["blue"], arr["alpha"] = rgb[:, 0], rgb[:, 1], rgb[:, 2], 255
    msg = cls(frame_id=frame_id, point_stride=16, data=arr.tobytes())
    msg.timestamp.FromNanoseconds(int(time_ns))
    msg.pose.orientation.w = 1.0
    for name, offset, kind in (("x", 0, "FLOAT32"), ("y", 4, "FLOAT32"), ("z", 8, "FLOAT32"), ("red", 12, "UINT8"),
                               ("green", 13, "UINT8"), ("blue", 14, "UINT8"), ("alpha", 15, "UINT8")):
        msg.fields.add(name=name, offset=offset, type=field_cls.NumericType.Value(kind))
    return msg.SerializeToString()


def grid_message(time_ns: int, frame_id: str, values, cell_m: float, translation, quaternion,
                 field: str) -> bytes:
    """foxglove.Grid of one float32 `field`: ``values[i, j]`` is the cell i cells along the pose's +y
    and j along its +x from the grid's origin corner (the pose); NaN where there is no data."""
    import numpy as np

    cls = _foxglove_class("Grid")
    field_cls = _foxglove_class("PackedElementField")
    v = np.ascontiguousarray(values, dtype="<f4")
    rows, cols = v.shape
    msg = cls(frame_id=frame_id, column_count=cols, row_stride=4 * cols, cell_stride=4, data=v.tobytes())
    msg.timestamp.FromNanoseconds(int(time_ns))
    msg.cell_size.x = msg.cell_size.y = float(cell_m)
    set_pose(msg.pose, translation, quaternion)
    msg.fields.add(name=field, offset=0, type=field_cls.NumericType.FLOAT32)
    return msg.SerializeToString()


def frame_transforms_message(time_ns: int, transforms) -> bytes:
    """foxglove.FrameTransforms: each of `transforms` is (parent, child, quaternion (w, x, y, z),
    translation), the child frame's pose in its parent (what tf means by parent → child)."""
    msg = _foxglove_class("FrameTransforms")()
    for parent, child, quaternion, translation in transforms:
        tf = msg.transforms.add(parent_frame_id=parent, child_frame_id=child)
        tf.timestamp.FromNanoseconds(int(time_ns))
        tf.translation.x, tf.translation.y, tf.translation.z = (float(v) for v in translation)
        w, x, y, z = (float(v) for v in quaternion)
        tf.rotation.w, tf.rotation.x, tf.rotation.y, tf.rotation.z = w, x, y, z
    return msg.SerializeToString()


def camera_calibration_message(time_ns: int, frame_id: str, width: int, height: int, K, D=(),
                               distortion_model: str = "plumb_bob") -> bytes:
    """foxglove.CameraCalibration of a camera without rectification: K (3×3, row-major), D in OpenCV's
    order (plumb_bob: k1, k2, p1, p2, k3; rational_polynomial: k1 … k6), R = I and P = [K | 0]."""
    import numpy as np

    k = np.asarray(K, dtype=float).reshape(3, 3)
    msg = _foxglove_class("CameraCalibration")(frame_id=frame_id, width=int(width), height=int(height),
                                               distortion_model=distortion_model)
    msg.timestamp.FromNanoseconds(int(time_ns))
    msg.K.extend(k.ravel().tolist())
    msg.D.extend(float(d) for d in D)
    msg.R.extend([1.0, 0, 0, 0, 1.0, 0, 0, 0, 1.0])
    msg.P.extend(np.hstack([k, np.zeros((3, 1))]).ravel().tolist())
    return msg.SerializeToString()
