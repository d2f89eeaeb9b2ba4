"""VectorNav ASCII output (VN-100 and relatives), the ``$VNYMR`` sentence.

``$VNYMR,yaw,pitch,roll,magx,magy,magz,accx,accy,accz,gyrox,gyroy,gyroz*XX<CR><LF>`` at 40 Hz by default,
with XX the hex XOR of every byte between ``$`` and ``*`` (the NMEA rule). Units on the wire: yaw,
pitch, roll in degrees; magnetic field in gauss (x100 -> uT); acceleration in m/s^2 (/9.80665 -> g);
angular rate in rad/s (-> deg/s).

Quirks that shape the parser:

* Axes are kept as the sensor reports them. VectorNav's body frame is x forward, y right, z down,
  so a level unit at rest reads accz = -9.81 m/s^2, i.e. accel_g = (0, 0, -1); no remapping is
  done here, the configured mounting rotation turns the sensor frame into the machine frame.
* Other sentences (``$VNRRG`` replies, other ``$VN...`` outputs) are skipped and counted as
  discarded bytes, not as bad frames; a ``$VNYMR`` with a wrong checksum, a missing field or an
  unparsable number is a bad frame. Only the 8-bit XOR checksum mode is supported; a unit set to
  16-bit CRC (4 hex digits) gives bad frames.
* A ``$`` before the line end means the sentence was cut short: it is rejected and the new ``$``
  starts the next one. A sentence longer than `MAX_SENTENCE_BYTES` is not waited for.
"""

from __future__ import annotations

import math
import re
from functools import reduce
from operator import xor

from .parser import ImuParser
from .sample import ImuSample, plausible

SENTENCE = b"VNYMR"
STANDARD_GRAVITY = 9.80665
UT_PER_GAUSS = 100.0
MAX_SENTENCE_BYTES = 200
"""A $VNYMR sentence is about 125 bytes."""

_END = re.compile(rb"[\r\n$]")
_NAME = re.compile(rb"\$([A-Za-z0-9]*)")
_FRAME = re.compile(rb"\$(VNYMR(?:,[^,*]*){12})\*([0-9A-Fa-f]{2})")
_NUM = re.compile(rb"\s*[-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d{1,3})?\s*")


def nmea_checksum(body: bytes) -> int:
    """XOR of the bytes between ``$`` and ``*``."""
    return reduce(xor, body, 0)


class VectorNavParser(ImuParser):
    """Incremental parser for VectorNav ``$VNYMR`` sentences."""

    name = "vectornav"
    nominal_rate_hz = 40.0

    def __init__(self) -> None:
        super().__init__()
        self._buf = bytearray()

    def reset(self) -> None:
        self._buf.clear()

    def feed(self, data: bytes) -> list[ImuSample]:
        buf = self._buf
        buf += data
        out: list[ImuSample] = []
        pos = 0
        while True:
            i = buf.find(b"$", pos)
            stop = len(buf) if i < 0 else i
            # Line ends between sentences are expected; anything else there is garbage.
            skipped = buf[pos:stop]
            self.stats.discarded_bytes += len(skipped) - skipped.count(b"\r") - skipped.count(b"\n")
            pos = stop
            if i < 0:
                break
            m = _END.search(buf, i + 1, i + 1 + MAX_SENTENCE_BYTES)
            if m is None:
                if len(buf) < i + 1 + MAX_SENTENCE_BYTES:
                    break  # the line end has not arrived yet
                end = i + 1 + MAX_SENTENCE_BYTES
            else:
                end = m.start()
            self._sentence(bytes(buf[i:end]), out)
            pos = end
        del buf[:pos]
        return out

    def _sentence(self, s: bytes, out: list[ImuSample]) -> None:
        name = _NAME.match(s)
        if name is None or name.group(1) != SENTENCE:
            self.stats.discarded_bytes += len(s)
            return
        m = _FRAME.fullmatch(s)
        if m is None or nmea_checksum(m.group(1)) != int(m.group(2), 16):
            self._reject(s)
            return
        fields = m.group(1).split(b",")[1:]
        if not all(_NUM.fullmatch(f) for f in fields):
            self._reject(s)
            return
        yaw, pitch, roll, mx, my, mz, ax, ay, az, gx, gy, gz = (float(f) for f in fields)
        gyro = (math.degrees(gx), math.degrees(gy), math.degrees(gz))
        accel = (ax / STANDARD_GRAVITY, ay / STANDARD_GRAVITY, az / STANDARD_GRAVITY)
        mag = (mx * UT_PER_GAUSS, my * UT_PER_GAUSS, mz * UT_PER_GAUSS)
        if not (plausible(gyro, accel, mag) and all(math.isfinite(a) and abs(a) <= 360 for a in (yaw, pitch, roll))):
            self._reject(s)
            return
        self.stats.frames += 1
        out.append(ImuSample(
            protocol=self.name,
            gyro_dps=gyro,
            accel_g=accel,
            mag_ut=mag,
            device_euler_deg=(roll, pitch, yaw),
            raw=s,
        ))

    def _reject(self, s: bytes) -> None:
        self.stats.bad_frames += 1
        self.stats.discarded_bytes += len(s)
