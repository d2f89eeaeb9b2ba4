"""WitMotion standard serial protocol (WT901, HWT901B, WT901C and relatives).

Every packet is 11 bytes: ``55 TYPE d0 .. d7 SUM`` with SUM = (sum of the first 10 bytes) & 0xFF and
the data as four int16 little-endian words. The types used here (WT901 datasheet, section 5.1):

    0x51 acceleration  ax ay az T   g = raw / 32768 * 16 (the +-16 g range), T degC = raw / 100
    0x52 angular rate  wx wy wz -   deg/s = raw / 32768 * 2000 (the +-2000 deg/s range)
    0x53 angle         roll pitch yaw version   deg = raw / 32768 * 180
    0x54 magnetic      hx hy hz T   unit not given for this packet; WitMotion's register read-out
                                    of the same values says milligauss, so uT = raw * 0.1 (assumed)

Other valid types (0x50 time, 0x55-0x5A ports, pressure, GPS, quaternion) are checked and skipped.

Quirks that shape the parser:

* One measurement is spread over several packets sent back to back in ascending type order, and
  which types are sent is a device setting. A sample is emitted once per such group: the group
  closes when a packet's type is not above the previous one's (the sequence restarted), or at once
  when the group's last type arrives. The last type starts as 0x54 (the factory output set is
  0x51-0x54) and is raised to the highest last type seen before a restart; a lowered setting only
  costs one group of latency, since the restart still closes the group. A closed group becomes a
  sample only if it holds both an acceleration and an angular-rate packet.
* `stats.frames` counts samples (groups), not packets, so that it compares with `nominal_rate_hz`.
* There is no counter, so `dropped` stays 0 and `ImuSample.counter` is None.
* The 8-bit sum is weak and 0x55 is common in data, so after a resynchronisation a packet is only
  accepted when the next one starts right behind it (0x55 and a known type); in sync, packets are
  accepted as they complete.
"""

from __future__ import annotations

import struct

from .parser import ImuParser
from .sample import ImuSample

SYNC = 0x55
PACKET_LEN = 11
ACCEL, GYRO, ANGLE, MAG = 0x51, 0x52, 0x53, 0x54
KNOWN_TYPES = frozenset(range(0x50, 0x5B))
DEFAULT_LAST_TYPE = MAG

ACCEL_G_PER_LSB = 16.0 / 32768.0
GYRO_DPS_PER_LSB = 2000.0 / 32768.0
ANGLE_DEG_PER_LSB = 180.0 / 32768.0
MAG_UT_PER_LSB = 0.1
"""Assumed: 1 LSB = 1 mG = 0.1 uT (see the module docstring)."""
TEMP_C_PER_LSB = 0.01

PACKET = struct.Struct("<BB4hB")


def checksum(packet_head: bytes) -> int:
    """The WitMotion sum over the first 10 bytes of a packet."""
    return sum(packet_head[:PACKET_LEN - 1]) & 0xFF


class WitMotionParser(ImuParser):
    """Incremental parser that turns groups of WitMotion packets into samples."""

    name = "witmotion"
    nominal_rate_hz = 100.0

    def __init__(self) -> None:
        super().__init__()
        self._buf = bytearray()
        self._in_sync = False
        self._last_type = DEFAULT_LAST_TYPE
        self._group: dict[int, tuple[int, int, int, int]] = {}
        self._group_raw = bytearray()
        self._group_top = -1
        """Type of the group's latest packet."""

    def reset(self) -> None:
        self._buf.clear()
        self._in_sync = False
        self._clear_group()

    def feed(self, data: bytes) -> list[ImuSample]:
        buf = self._buf
        buf += data
        out: list[ImuSample] = []
        pos = 0
        while True:
            i = buf.find(SYNC, pos)
            if i < 0:
                i = len(buf)
            if i > pos:
                self.stats.discarded_bytes += i - pos
                self._in_sync = False
                pos = i
            if len(buf) < i + PACKET_LEN:
                break
            if buf[i + 1] not in KNOWN_TYPES:
                self._skip_byte()
                pos = i + 1
                continue
            if checksum(buf[i:i + PACKET_LEN]) != buf[i + PACKET_LEN - 1]:
                self.stats.bad_frames += 1
                self._skip_byte()
                pos = i + 1
                continue
            if not self._in_sync:
                if len(buf) < i + PACKET_LEN + 2:
                    break
                if buf[i + PACKET_LEN] != SYNC or buf[i + PACKET_LEN + 1] not in KNOWN_TYPES:
                    self._skip_byte()
                    pos = i + 1
                    continue
                self._in_sync = True
            self._packet(bytes(buf[i:i + PACKET_LEN]), out)
            pos = i + PACKET_LEN
        del buf[:pos]
        return out

    def _skip_byte(self) -> None:
        self.stats.discarded_bytes += 1
        self._in_sync = False

    def _packet(self, packet: bytes, out: list[ImuSample]) -> None:
        _, ptype, w0, w1, w2, w3, _ = PACKET.unpack(packet)
        if self._group_raw and ptype <= self._group_top:
            self._last_type = max(self._last_type, self._group_top)
            self._close_group(out)
        self._group[ptype] = (w0, w1, w2, w3)
        self._group_raw += packet
        self._group_top = ptype
        if ptype == self._last_type:
            self._close_group(out)

    def _clear_group(self) -> None:
        self._group = {}
        self._group_raw = bytearray()
        self._group_top = -1

    def _close_group(self, out: list[ImuSample]) -> None:
        g, raw = self._group, bytes(self._group_raw)
        self._clear_group()
        if ACCEL not in g or GYRO not in g:
            return
        ax, ay, az, t = g[ACCEL]
        gx, gy, gz, _ = g[GYRO]
        mag = None
        if MAG in g:
            mx, my, mz, _ = g[MAG]
            mag = (mx * MAG_UT_PER_LSB, my * MAG_UT_PER_LSB, mz * MAG_UT_PER_LSB)
        euler = None
        if ANGLE in g:
            roll, pitch, yaw, _ = g[ANGLE]
            euler = (roll * ANGLE_DEG_PER_LSB, pitch * ANGLE_DEG_PER_LSB, yaw * ANGLE_DEG_PER_LSB)
        self.stats.frames += 1
        out.append(ImuSample(
            protocol=self.name,
            gyro_dps=(gx * GYRO_DPS_PER_LSB, gy * GYRO_DPS_PER_LSB, gz * GYRO_DPS_PER_LSB),
            accel_g=(ax * ACCEL_G_PER_LSB, ay * ACCEL_G_PER_LSB, az * ACCEL_G_PER_LSB),
            mag_ut=mag,
            temperature_c=t * TEMP_C_PER_LSB,
            device_euler_deg=euler,
            raw=raw,
        ))
