"""RT Corporation 9-axis IMU binary protocol: RT-USB-9axisIMU2 (USB CDC) and RT-BT-9axisIMU (Bluetooth).

Frame layout (little-endian), from the vendor's driver and firmware::

    0-3   FF FF 52 54        header ("\\xff\\xffRT")
    4-5   39 41 | 39 43      product id: USB unit | Bluetooth unit
    6     firmware byte      USB: firmware version; BT: always 0x02
    7     counter            uint8, +1 per frame, wraps at 256
    8-13  accel x y z        int16, raw / 2048 = g
    14-15 temperature        int16
    16-21 gyro x y z         int16, raw / 16.4 = deg/s
    22-27 mag x y z          int16
    28-29 battery            uint16, raw / 13107 = V  (BT unit only: 30-byte frames)

Quirks that shape the parser:

* There is no checksum, so the header and the counter are all we have. Before the parser has
  locked (and after it lost the lock), a frame is accepted only when something confirms it: the
  next frame's header, product id and firmware byte follow immediately, or its counter continues
  the last accepted frame (or the last unconfirmed candidate, so that frame/garbage/frame still
  recovers both frames). Once locked, consecutive frames confirm themselves by their counter, so
  a live stream is decoded with no added latency.
* A frame cut short by lost bytes is followed by the next frame's header *inside* the 28-byte
  window; such a window is never accepted on counter continuity alone. (A cut in the last three
  bytes cannot be seen this way: the header's first bytes then look like mag z.)
* Magnetometer and temperature scales changed at firmware 6 (mag 0.3 -> 0.15 uT/LSB; temperature
  raw/340+35 -> raw/333.87+21). The BT unit reports firmware byte 0x02 but uses the new scales,
  so scales are chosen by product id first, then by firmware byte.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass

from .parser import ImuParser
from .sample import ImuSample

HEADER = b"\xff\xffRT"
USB_PRODUCT_ID = b"\x39\x41"
BT_PRODUCT_ID = b"\x39\x43"
USB_FRAME_LEN = 28
BT_FRAME_LEN = 30
BT_FIRMWARE = 0x02
NEW_SCALES_MIN_FIRMWARE = 6
USB_FIRMWARE_PLAUSIBLE = range(0x01, 0x80)
"""Firmware bytes taken as a real USB unit's version (seen: 5, 6, ... 0x12). An assumption: versions
are small positive integers; 0x00 and bytes with the top bit set are read as corruption."""

ACCEL_LSB_PER_G = 2048.0
GYRO_LSB_PER_DPS = 16.4
BATTERY_LSB_PER_V = 13107.0

FRAME = struct.Struct("<4s2sBB10h")
"""Header, product id, firmware, counter, then accel xyz, temperature, gyro xyz, mag xyz."""
BATTERY = struct.Struct("<H")

_KEY_END = 7
"""Bytes 0-6 (header, product id, firmware byte) are identical in consecutive frames of one unit."""


@dataclass(frozen=True, slots=True)
class RtScales:
    """The firmware-dependent scales (accel and gyro never changed)."""

    mag_ut_per_lsb: float
    temp_lsb_per_c: float
    temp_offset_c: float


NEW_SCALES = RtScales(mag_ut_per_lsb=0.15, temp_lsb_per_c=333.87, temp_offset_c=21.0)
OLD_SCALES = RtScales(mag_ut_per_lsb=0.3, temp_lsb_per_c=340.0, temp_offset_c=35.0)


def frame_length(product_id: bytes) -> int | None:
    """Frame length for a product id, or None for an id that is not an RT 9-axis unit."""
    if product_id == USB_PRODUCT_ID:
        return USB_FRAME_LEN
    if product_id == BT_PRODUCT_ID:
        return BT_FRAME_LEN
    return None


def scales_for(product_id: bytes, firmware: int) -> RtScales:
    """By product id first: the BT unit's firmware byte (0x02) says nothing about its scales."""
    if product_id == BT_PRODUCT_ID or firmware >= NEW_SCALES_MIN_FIRMWARE:
        return NEW_SCALES
    return OLD_SCALES


def _firmware_plausible(product_id: bytes, firmware: int) -> bool:
    if product_id == BT_PRODUCT_ID:
        return firmware == BT_FIRMWARE
    return firmware in USB_FIRMWARE_PLAUSIBLE


def decode_frame(frame: bytes) -> ImuSample:
    """Decode one whole, already validated frame (28 bytes USB, 30 bytes BT)."""
    _, pid, fw, counter, ax, ay, az, t, gx, gy, gz, mx, my, mz = FRAME.unpack_from(frame)
    s = scales_for(pid, fw)
    battery_v = None
    if pid == BT_PRODUCT_ID:
        (battery_raw,) = BATTERY.unpack_from(frame, USB_FRAME_LEN)
        battery_v = battery_raw / BATTERY_LSB_PER_V
    return ImuSample(
        protocol="rt-bt" if pid == BT_PRODUCT_ID else "rt-usb",
        gyro_dps=(gx / GYRO_LSB_PER_DPS, gy / GYRO_LSB_PER_DPS, gz / GYRO_LSB_PER_DPS),
        accel_g=(ax / ACCEL_LSB_PER_G, ay / ACCEL_LSB_PER_G, az / ACCEL_LSB_PER_G),
        mag_ut=(mx * s.mag_ut_per_lsb, my * s.mag_ut_per_lsb, mz * s.mag_ut_per_lsb),
        temperature_c=t / s.temp_lsb_per_c + s.temp_offset_c,
        counter=counter,
        battery_v=battery_v,
        raw=bytes(frame),
    )


class RtBinaryParser(ImuParser):
    """Incremental parser for both RT binary units; `ImuSample.protocol` says which one spoke."""

    name = "rt-binary"
    nominal_rate_hz = 100.0

    def __init__(self) -> None:
        super().__init__()
        self._buf = bytearray()
        self._reset_state()

    def _reset_state(self) -> None:
        self._buf.clear()
        self._last_key: bytes | None = None
        """Product id and firmware byte of the last accepted frame: the unit we are locked on."""
        self._last_counter: int | None = None
        self._pending: bytes | None = None
        """A well-formed frame nothing has confirmed yet; the next frame's counter may still do so."""

    def reset(self) -> None:
        self._reset_state()

    def feed(self, data: bytes) -> list[ImuSample]:
        buf = self._buf
        buf += data
        out: list[ImuSample] = []
        pos = 0
        while True:
            i = buf.find(HEADER, pos)
            if i < 0:
                # Keep a tail that may be the start of a header split across reads.
                keep = max(pos, len(buf) - (len(HEADER) - 1))
                self.stats.discarded_bytes += keep - pos
                pos = keep
                break
            self.stats.discarded_bytes += i - pos
            pos = i
            if len(buf) < i + _KEY_END:
                break
            pid = bytes(buf[i + 4:i + 6])
            length = frame_length(pid)
            if length is None or not _firmware_plausible(pid, buf[i + 6]):
                self.stats.bad_frames += 1
                self.stats.discarded_bytes += 1
                pos = i + 1
                continue
            if len(buf) < i + length:
                break
            frame = bytes(buf[i:i + length])
            cut_short = buf.find(HEADER, i + 1, i + length) >= 0
            if not cut_short and self._continues(self._last_key, self._last_counter, frame):
                self._drop_pending()
                self._accept(frame, out)
                pos = i + length
                continue
            pending = self._pending
            if not cut_short and pending is not None and self._continues(pending[:_KEY_END], pending[7], frame):
                self._pending = None
                self._accept(pending, out)
                self._accept(frame, out)
                pos = i + length
                continue
            ahead_end = i + length + _KEY_END
            if len(buf) < ahead_end:
                break  # only the next frame's start can decide: wait for it
            if buf[i + length:ahead_end] == frame[:_KEY_END]:
                self._drop_pending()
                self._accept(frame, out)
                pos = i + length
            elif cut_short:
                self.stats.bad_frames += 1
                self.stats.discarded_bytes += 1
                pos = i + 1  # the header inside the window starts the real next frame
            else:
                self._drop_pending()
                self._pending = frame
                pos = i + length
        del buf[:pos]
        return out

    @staticmethod
    def _continues(key: bytes | None, counter: int | None, frame: bytes) -> bool:
        return key is not None and counter is not None and frame[4:_KEY_END] == key[4:_KEY_END] \
            and frame[7] == (counter + 1) & 0xFF

    def _drop_pending(self) -> None:
        if self._pending is not None:
            self.stats.bad_frames += 1
            self.stats.discarded_bytes += len(self._pending)
            self._pending = None

    def _accept(self, frame: bytes, out: list[ImuSample]) -> None:
        key, counter = frame[:_KEY_END], frame[7]
        if key == self._last_key and self._last_counter is not None:
            # uint8 counter: a gap of 256 or more frames is undercounted by a multiple of 256.
            self.stats.dropped += (counter - self._last_counter - 1) & 0xFF
        self._last_key, self._last_counter = key, counter
        self.stats.frames += 1
        out.append(decode_frame(frame))
