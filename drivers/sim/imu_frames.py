"""IMU frame encoders: the inverse of the parsers in `slopemap.drivers.imu`, for the simulated IMU.

Each encoder turns a true measurement into the exact bytes the real device would send, quantised
as the device does (``round`` to the nearest LSB, clipped to int16), and keeps the device's own
frame counter. `skip` advances the counter without output, which is how the device side of a lost
frame looks. Scale factors are imported from the parsers so that the two cannot drift apart; the
parsers' known-answer tests pin the factors themselves.
"""

from __future__ import annotations

import abc
import math
from dataclasses import dataclass
from typing import ClassVar

from ..imu import rt_binary as rtb
from ..imu import vectornav as vn
from ..imu import witmotion as wit
from ..imu.rt_ascii import COUNTER_MODULUS as ASCII_COUNTER_MODULUS

Vec3 = tuple[float, float, float]


@dataclass(frozen=True, slots=True)
class ImuTruth:
    """What the sensor would measure, in the units of `ImuSample`."""

    gyro_dps: Vec3
    accel_g: Vec3
    mag_ut: Vec3
    temperature_c: float
    euler_deg: Vec3 | None = None
    """Roll, pitch, yaw for devices that report attitude; None: derived by `device_euler_deg`."""


def device_euler_deg(truth: ImuTruth) -> Vec3:
    """The attitude an attitude-reporting device would send: `truth.euler_deg`, or else roll and
    pitch from the gravity direction and yaw from the horizontal magnetic field (a simulation's
    stand-in for the device's own filter, good enough at rest)."""
    if truth.euler_deg is not None:
        return truth.euler_deg
    ax, ay, az = truth.accel_g
    roll = math.atan2(ay, az)
    pitch = math.atan2(-ax, math.hypot(ay, az))
    mx, my, mz = truth.mag_ut
    # Tilt-compensate the field before taking the heading.
    bx = mx * math.cos(pitch) + (my * math.sin(roll) + mz * math.cos(roll)) * math.sin(pitch)
    by = my * math.cos(roll) - mz * math.sin(roll)
    yaw = math.atan2(-by, bx)
    return (math.degrees(roll), math.degrees(pitch), math.degrees(yaw))


def _i16(x: float) -> int:
    return max(-32768, min(32767, round(x)))


def _wrap_deg(a: float) -> float:
    return (a + 180.0) % 360.0 - 180.0


class ImuFrameEncoder(abc.ABC):
    """Stateful encoder of one protocol: `encode` one truth into one frame (or packet group)."""

    name: ClassVar[str]
    rate_hz: ClassVar[float]
    counter_modulus: ClassVar[int] = 256

    def __init__(self, start_counter: int = 0) -> None:
        self.counter = start_counter % self.counter_modulus

    def encode(self, truth: ImuTruth) -> bytes:
        data = self._encode(truth, self.counter)
        self.skip()
        return data

    def skip(self) -> None:
        """Advance the counter as if a frame had been sent and lost."""
        self.counter = (self.counter + 1) % self.counter_modulus

    @abc.abstractmethod
    def _encode(self, truth: ImuTruth, counter: int) -> bytes: ...


class RtUsbEncoder(ImuFrameEncoder):
    """RT-USB-9axisIMU2 binary frames; the firmware byte picks the mag/temperature scales."""

    name = "rt-usb"
    rate_hz = 100.0

    def __init__(self, firmware: int = 0x12, start_counter: int = 0) -> None:
        super().__init__(start_counter)
        self.firmware = firmware

    def _product(self) -> tuple[bytes, int]:
        return rtb.USB_PRODUCT_ID, self.firmware

    def _encode(self, truth: ImuTruth, counter: int) -> bytes:
        pid, fw = self._product()
        s = rtb.scales_for(pid, fw)
        a = [_i16(v * rtb.ACCEL_LSB_PER_G) for v in truth.accel_g]
        g = [_i16(v * rtb.GYRO_LSB_PER_DPS) for v in truth.gyro_dps]
        m = [_i16(v / s.mag_ut_per_lsb) for v in truth.mag_ut]
        t = _i16((truth.temperature_c - s.temp_offset_c) * s.temp_lsb_per_c)
        return rtb.FRAME.pack(rtb.HEADER, pid, fw, counter, *a, t, *g, *m)


class RtBtEncoder(RtUsbEncoder):
    """RT-BT-9axisIMU: the USB frame with the BT product id, firmware byte 0x02 and a battery word."""

    name = "rt-bt"
    rate_hz = 20.0

    def __init__(self, battery_v: float = 3.7, start_counter: int = 0) -> None:
        super().__init__(firmware=rtb.BT_FIRMWARE, start_counter=start_counter)
        self.battery_v = battery_v

    def _product(self) -> tuple[bytes, int]:
        return rtb.BT_PRODUCT_ID, rtb.BT_FIRMWARE

    def _encode(self, truth: ImuTruth, counter: int) -> bytes:
        battery = max(0, min(0xFFFF, round(self.battery_v * rtb.BATTERY_LSB_PER_V)))
        return super()._encode(truth, counter) + rtb.BATTERY.pack(battery)


class RtAsciiEncoder(ImuFrameEncoder):
    """RT-USB-9axisIMU2 ASCII lines (gyro in rad/s), CRLF-terminated."""

    name = "rt-ascii"
    rate_hz = 100.0
    counter_modulus = ASCII_COUNTER_MODULUS

    def _encode(self, truth: ImuTruth, counter: int) -> bytes:
        gx, gy, gz = (math.radians(v) for v in truth.gyro_dps)
        ax, ay, az = truth.accel_g
        mx, my, mz = truth.mag_ut
        return (f"{counter},{gx:.6f},{gy:.6f},{gz:.6f},{ax:.6f},{ay:.6f},{az:.6f},"
                f"{mx:.3f},{my:.3f},{mz:.3f},{truth.temperature_c:.2f}\r\n").encode("ascii")


class WitMotionEncoder(ImuFrameEncoder):
    """WitMotion packets 0x51 (accel), 0x52 (gyro), 0x53 (angle), 0x54 (mag) per sample.
    The protocol has no counter; the encoder's only counts for `skip` symmetry."""

    name = "witmotion"
    rate_hz = 100.0

    @staticmethod
    def packet(ptype: int, words: list[int]) -> bytes:
        """One 11-byte packet with its checksum."""
        head = wit.PACKET.pack(wit.SYNC, ptype, *words, 0)[:wit.PACKET_LEN - 1]
        return head + bytes([wit.checksum(head)])

    def _encode(self, truth: ImuTruth, counter: int) -> bytes:
        t = _i16(truth.temperature_c / wit.TEMP_C_PER_LSB)
        acc = [_i16(v / wit.ACCEL_G_PER_LSB) for v in truth.accel_g]
        gyr = [_i16(v / wit.GYRO_DPS_PER_LSB) for v in truth.gyro_dps]
        ang = [_i16(_wrap_deg(v) / wit.ANGLE_DEG_PER_LSB) for v in device_euler_deg(truth)]
        mag = [_i16(v / wit.MAG_UT_PER_LSB) for v in truth.mag_ut]
        return (self.packet(wit.ACCEL, [*acc, t]) + self.packet(wit.GYRO, [*gyr, 0])
                + self.packet(wit.ANGLE, [*ang, 0]) + self.packet(wit.MAG, [*mag, t]))


class VectorNavEncoder(ImuFrameEncoder):
    """VectorNav ``$VNYMR`` sentences in the device's fixed-width number format, XOR checksum."""

    name = "vectornav"
    rate_hz = 40.0

    def _encode(self, truth: ImuTruth, counter: int) -> bytes:
        roll, pitch, yaw = (_wrap_deg(v) for v in device_euler_deg(truth))
        mx, my, mz = (v / vn.UT_PER_GAUSS for v in truth.mag_ut)
        ax, ay, az = (v * vn.STANDARD_GRAVITY for v in truth.accel_g)
        gx, gy, gz = (math.radians(v) for v in truth.gyro_dps)
        body = (f"VNYMR,{yaw:+08.3f},{pitch:+08.3f},{roll:+08.3f},{mx:+07.4f},{my:+07.4f},{mz:+07.4f},"
                f"{ax:+07.3f},{ay:+07.3f},{az:+07.3f},{gx:+09.6f},{gy:+09.6f},{gz:+09.6f}").encode("ascii")
        return b"$" + body + f"*{vn.nmea_checksum(body):02X}\r\n".encode("ascii")


ENCODERS: dict[str, type[ImuFrameEncoder]] = {
    cls.name: cls for cls in (RtUsbEncoder, RtBtEncoder, RtAsciiEncoder, WitMotionEncoder, VectorNavEncoder)
}
ENCODER_NAMES: tuple[str, ...] = tuple(ENCODERS)
"""``rt-usb``, ``rt-bt``, ``rt-ascii``, ``witmotion``, ``vectornav``."""


def make_encoder(name: str, **kwargs) -> ImuFrameEncoder:
    """A fresh encoder; keyword arguments go to its constructor (``firmware``, ``battery_v``,
    ``start_counter``)."""
    try:
        cls = ENCODERS[name]
    except KeyError:
        raise ValueError(f"unknown IMU encoder {name!r}; expected one of {', '.join(ENCODER_NAMES)}") from None
    return cls(**kwargs)
