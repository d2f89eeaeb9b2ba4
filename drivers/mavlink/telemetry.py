"""Typed views of the MAVLink messages slopemap acts on, in SI-ish units.

pymavlink hands out loosely typed message objects with wire units (degE7, mm, cdeg). The daemon's
flight logic and the pipeline want plain typed values, so each message we use is converted once,
here. Everything else is still recorded (raw and as generic JSON) but not interpreted.
"""

from __future__ import annotations

from dataclasses import dataclass

from .mav import mavlink

ARMED_FLAG = 128  # MAV_MODE_FLAG_SAFETY_ARMED
LANDED_STATE_NAMES = {0: "undefined", 1: "on_ground", 2: "in_air", 3: "takeoff", 4: "landing"}


@dataclass(frozen=True, slots=True)
class Heartbeat:
    system_id: int
    component_id: int
    type: int
    autopilot: int
    base_mode: int
    custom_mode: int
    system_status: int

    @property
    def armed(self) -> bool:
        return bool(self.base_mode & ARMED_FLAG)

    @property
    def is_gcs(self) -> bool:
        return self.type == mavlink.MAV_TYPE_GCS

    @property
    def is_camera(self) -> bool:
        return self.type == mavlink.MAV_TYPE_CAMERA

    @property
    def is_autopilot(self) -> bool:
        """A flight controller, whatever vehicle or autopilot type it claims (some say GENERIC)."""
        return self.autopilot != mavlink.MAV_AUTOPILOT_INVALID and not self.is_gcs and not self.is_camera


@dataclass(frozen=True, slots=True)
class GlobalPosition:
    system_id: int
    time_boot_ms: int
    lat_deg: float
    lon_deg: float
    alt_amsl_m: float
    rel_alt_m: float
    velocity_ned_mps: tuple[float, float, float]
    heading_deg: float | None


@dataclass(frozen=True, slots=True)
class GpsRaw:
    system_id: int
    fix_type: int
    lat_deg: float
    lon_deg: float
    alt_amsl_m: float
    hdop: float | None
    vdop: float | None
    satellites: int | None
    h_acc_m: float | None
    v_acc_m: float | None


@dataclass(frozen=True, slots=True)
class ExtendedSysState:
    system_id: int
    landed_state: int

    @property
    def on_ground(self) -> bool:
        return self.landed_state == mavlink.MAV_LANDED_STATE_ON_GROUND

    @property
    def landed_state_name(self) -> str:
        return LANDED_STATE_NAMES.get(self.landed_state, str(self.landed_state))


@dataclass(frozen=True, slots=True)
class CameraImageCaptured:
    system_id: int
    component_id: int
    time_boot_ms: int
    time_utc_us: int
    camera_id: int
    lat_deg: float
    lon_deg: float
    alt_amsl_m: float
    rel_alt_m: float
    q_wxyz: tuple[float, float, float, float]
    image_index: int
    capture_result: int
    file_url: str

    @property
    def ok(self) -> bool:
        return self.capture_result == 1

    def to_json_dict(self) -> dict:
        return {"system_id": self.system_id, "component_id": self.component_id, "time_boot_ms": self.time_boot_ms,
                "time_utc_us": self.time_utc_us, "camera_id": self.camera_id, "lat_deg": self.lat_deg,
                "lon_deg": self.lon_deg, "alt_amsl_m": self.alt_amsl_m, "rel_alt_m": self.rel_alt_m,
                "q": {"w": self.q_wxyz[0], "x": self.q_wxyz[1], "y": self.q_wxyz[2], "z": self.q_wxyz[3]},
                "image_index": self.image_index, "capture_result": self.capture_result, "file_url": self.file_url}

    @classmethod
    def from_json_dict(cls, d: dict) -> "CameraImageCaptured":
        q = d["q"]
        return cls(d["system_id"], d["component_id"], d["time_boot_ms"], d["time_utc_us"], d["camera_id"],
                   d["lat_deg"], d["lon_deg"], d["alt_amsl_m"], d["rel_alt_m"], (q["w"], q["x"], q["y"], q["z"]),
                   d["image_index"], d["capture_result"], d["file_url"])


@dataclass(frozen=True, slots=True)
class CameraCaptureStatus:
    system_id: int
    component_id: int
    image_count: int
    image_status: int


@dataclass(frozen=True, slots=True)
class CameraInformation:
    system_id: int
    component_id: int
    vendor: str
    model: str
    focal_length_mm: float
    sensor_size_mm: tuple[float, float]
    resolution_px: tuple[int, int]

    def to_json_dict(self) -> dict:
        return {"vendor": self.vendor, "model": self.model, "focal_length_mm": self.focal_length_mm,
                "sensor_size_mm": list(self.sensor_size_mm), "resolution_px": list(self.resolution_px)}


@dataclass(frozen=True, slots=True)
class StatusText:
    system_id: int
    severity: int
    text: str


def _text(v) -> str:
    if isinstance(v, (bytes, bytearray, list)):
        v = bytes(v).split(b"\0", 1)[0].decode("utf-8", "replace")
    return str(v).split("\0", 1)[0]


def _opt(v, scale: float, invalid) -> float | None:
    return None if v == invalid else v * scale


def decode(msg) -> object | None:
    """The typed form of a pymavlink message, or None for types slopemap does not interpret."""
    kind = msg.get_type()
    sysid, compid = msg.get_srcSystem(), msg.get_srcComponent()
    if kind == "HEARTBEAT":
        return Heartbeat(sysid, compid, msg.type, msg.autopilot, msg.base_mode, msg.custom_mode, msg.system_status)
    if kind == "GLOBAL_POSITION_INT":
        return GlobalPosition(sysid, msg.time_boot_ms, msg.lat * 1e-7, msg.lon * 1e-7, msg.alt * 1e-3,
                              msg.relative_alt * 1e-3, (msg.vx * 0.01, msg.vy * 0.01, msg.vz * 0.01),
                              _opt(msg.hdg, 0.01, 65535))
    if kind == "GPS_RAW_INT":
        return GpsRaw(sysid, msg.fix_type, msg.lat * 1e-7, msg.lon * 1e-7, msg.alt * 1e-3,
                      _opt(msg.eph, 0.01, 65535), _opt(msg.epv, 0.01, 65535),
                      None if msg.satellites_visible == 255 else msg.satellites_visible,
                      _opt(getattr(msg, "h_acc", 0), 1e-3, 0), _opt(getattr(msg, "v_acc", 0), 1e-3, 0))
    if kind == "EXTENDED_SYS_STATE":
        return ExtendedSysState(sysid, msg.landed_state)
    if kind == "CAMERA_IMAGE_CAPTURED":
        return CameraImageCaptured(sysid, compid, msg.time_boot_ms, msg.time_utc, msg.camera_id, msg.lat * 1e-7,
                                   msg.lon * 1e-7, msg.alt * 1e-3, msg.relative_alt * 1e-3,
                                   tuple(float(x) for x in msg.q), msg.image_index, msg.capture_result,
                                   _text(msg.file_url))
    if kind == "CAMERA_CAPTURE_STATUS":
        return CameraCaptureStatus(sysid, compid, msg.image_count, msg.image_status)
    if kind == "CAMERA_INFORMATION":
        return CameraInformation(sysid, compid, _text(msg.vendor_name), _text(msg.model_name), msg.focal_length,
                                 (msg.sensor_size_h, msg.sensor_size_v), (msg.resolution_h, msg.resolution_v))
    if kind == "STATUSTEXT":
        return StatusText(sysid, msg.severity, _text(msg.text))
    return None
