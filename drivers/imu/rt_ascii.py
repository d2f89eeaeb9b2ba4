"""RT-USB-9axisIMU2 ASCII mode (the unit's factory default).

One line per sample, 11 comma-separated fields::

    counter, gyro x y z [rad/s], accel x y z [g], mag x y z [uT], temperature [degC]

Quirks that shape the parser:

* Line ends may be CR, LF or CRLF, so any run of CR/LF ends a line and empty lines are skipped.
* The counter's range is not documented; it is assumed to be the same uint8 as the binary mode's
  (wraps at 256), so gaps are counted modulo 256 and a gap of 256 lines or more is undercounted.
* A unit left in binary mode, or a wrong baud rate, gives a stream with few or no line ends, so a
  line longer than `MAX_LINE_BYTES` is thrown away (one bad frame) rather than buffered; the parser
  then skips to the next line end. The same rule applies however the bytes were split into reads.
* A line hit by garbage is lost as a whole (its counter gap shows it as dropped as well): a line
  protocol cannot tell garbage from the first field. Numbers are matched strictly (no nan, inf or
  ``1_0``), so binary noise does not slip through ``float()``.
"""

from __future__ import annotations

import math
import re

from .parser import ImuParser
from .sample import ImuSample, plausible

MAX_LINE_BYTES = 256
"""A real line is about 90 bytes; anything much longer is not this protocol."""
COUNTER_MODULUS = 256

_EOL = re.compile(rb"[\r\n]")
_NUM = rb"\s*([-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d{1,3})?)\s*"
_LINE = re.compile(rb"\s*(\d{1,9})\s*" + (rb"," + _NUM) * 10)


class RtAsciiParser(ImuParser):
    """Incremental parser for the RT unit's ASCII lines."""

    name = "rt-ascii"
    nominal_rate_hz = 100.0

    def __init__(self) -> None:
        super().__init__()
        self._buf = bytearray()
        self._skipping = False
        """Inside an over-long line: throw bytes away up to the next line end."""
        self._last_counter: int | None = None

    def reset(self) -> None:
        self._buf.clear()
        self._skipping = False
        self._last_counter = None

    def feed(self, data: bytes) -> list[ImuSample]:
        buf = self._buf
        buf += data
        out: list[ImuSample] = []
        start = 0
        while (m := _EOL.search(buf, start)) is not None:
            line = bytes(buf[start:m.start()])
            start = m.end()
            if self._skipping:
                self._skipping = False
                self.stats.discarded_bytes += len(line)
            elif len(line) > MAX_LINE_BYTES:
                self._reject(line)
            elif line.strip():
                self._decode(line, out)
        del buf[:start]
        if len(buf) > MAX_LINE_BYTES:
            if not self._skipping:
                self.stats.bad_frames += 1
            self._skipping = True
            self.stats.discarded_bytes += len(buf)
            buf.clear()
        return out

    def _reject(self, line: bytes) -> None:
        self.stats.bad_frames += 1
        self.stats.discarded_bytes += len(line)

    def _decode(self, line: bytes, out: list[ImuSample]) -> None:
        m = _LINE.fullmatch(line)
        if m is None:
            self._reject(line)
            return
        counter = int(m.group(1))
        v = [float(x) for x in m.groups()[1:]]
        gyro = (math.degrees(v[0]), math.degrees(v[1]), math.degrees(v[2]))
        if not plausible(gyro, v[3:6], v[6:9], v[9]):
            self._reject(line)
            return
        if self._last_counter is not None:
            self.stats.dropped += (counter - self._last_counter - 1) % COUNTER_MODULUS
        self._last_counter = counter
        self.stats.frames += 1
        out.append(ImuSample(
            protocol=self.name,
            gyro_dps=gyro,
            accel_g=(v[3], v[4], v[5]),
            mag_ut=(v[6], v[7], v[8]),
            temperature_c=v[9],
            counter=counter,
            raw=line,
        ))
