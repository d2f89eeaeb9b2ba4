"""The message every IMU parser produces, whatever the protocol on the wire."""

from __future__ import annotations

import math
from dataclasses import dataclass, field


@dataclass(frozen=True, slots=True)
class ImuSample:
    """One IMU measurement, in the sensor's own axes and in fixed units.

    Units are normalised at the parser so that nothing downstream needs to know the protocol:
    angular rate in degrees per second, specific force in g (a sensor at rest, z up, reads
    (0, 0, +1)), magnetic field in microtesla, temperature in degrees Celsius.
    Axes are the sensor's own; the configured mounting rotation turns them into the machine frame.
    """

    protocol: str
    """Parser name, e.g. ``rt-usb``, ``rt-bt``, ``rt-ascii``, ``witmotion``, ``vectornav``."""
    gyro_dps: tuple[float, float, float]
    accel_g: tuple[float, float, float]
    mag_ut: tuple[float, float, float] | None = None
    temperature_c: float | None = None
    counter: int | None = None
    """The device's frame counter, when the protocol has one (RT: uint8, wraps at 256)."""
    battery_v: float | None = None
    device_euler_deg: tuple[float, float, float] | None = None
    """Roll, pitch, yaw computed by the device itself, when it reports them (WitMotion, VectorNav)."""
    raw: bytes = field(default=b"", repr=False)
    """The exact frame bytes this sample was decoded from."""

    def to_json_dict(self) -> dict:
        """The JSON form recorded on the ``/imu`` channel (raw bytes go to ``/imu/raw``)."""
        d = {
            "protocol": self.protocol,
            "gyro_dps": {"x": self.gyro_dps[0], "y": self.gyro_dps[1], "z": self.gyro_dps[2]},
            "accel_g": {"x": self.accel_g[0], "y": self.accel_g[1], "z": self.accel_g[2]},
        }
        if self.mag_ut is not None:
            d["mag_ut"] = {"x": self.mag_ut[0], "y": self.mag_ut[1], "z": self.mag_ut[2]}
        if self.temperature_c is not None:
            d["temperature_c"] = self.temperature_c
        if self.counter is not None:
            d["counter"] = self.counter
        if self.battery_v is not None:
            d["battery_v"] = self.battery_v
        if self.device_euler_deg is not None:
            r, p, y = self.device_euler_deg
            d["device_euler_deg"] = {"roll": r, "pitch": p, "yaw": y}
        return d


MAX_RATE_DPS = 10_000.0
MAX_ACCEL_G = 100.0
MAX_FIELD_UT = 10_000.0


def plausible(gyro_dps, accel_g, mag_ut=None, temperature_c=None) -> bool:
    """Whether decoded values could come from a real IMU: finite and within generous physical bounds.

    Text protocols without a checksum (RT ASCII) or with a weak one can decode a corrupted line into
    numbers such as 1e308, which would poison every filter downstream for good; binary int16 fields
    cannot, but the check is cheap wherever values are parsed from text.
    """
    def ok(values, bound) -> bool:
        return all(math.isfinite(v) and abs(v) <= bound for v in values)

    return (ok(gyro_dps, MAX_RATE_DPS) and ok(accel_g, MAX_ACCEL_G)
            and (mag_ut is None or ok(mag_ut, MAX_FIELD_UT))
            and (temperature_c is None or (math.isfinite(temperature_c) and -100.0 <= temperature_c <= 200.0)))


@dataclass(slots=True)
class ParserStats:
    """What a parser has seen so far; the reader reports these as link health."""

    frames: int = 0
    """Frames decoded."""
    dropped: int = 0
    """Frames the device sent that we never decoded, from counter gaps (protocols with a counter)."""
    bad_frames: int = 0
    """Frames rejected: wrong checksum, unparsable line, impossible field."""
    discarded_bytes: int = 0
    """Bytes thrown away while searching for the next frame (garbage, partial frames)."""
