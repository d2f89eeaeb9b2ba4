"""Reads an IMU from a serial port with pyserial, surviving the device vanishing and coming back.

A USB IMU on a construction machine gets unplugged, shaken loose or reset. The reader therefore never
gives up: when the port fails it reports ``imu.disconnected``, forgets partial frames, and reopens the
same path (a stable udev name) until the device is back, reporting ``imu.connected`` again. The raw
bytes go to the consumer before parsing, so a parser bug can never lose what came off the wire.
"""

from __future__ import annotations

import logging
import threading
import time
from dataclasses import dataclass
from typing import Callable

import serial

from .parser import ImuParser
from .sample import ImuSample

log = logging.getLogger(__name__)

BytesCallback = Callable[[bytes, int], None]
SamplesCallback = Callable[[list[ImuSample], int], None]
EventCallback = Callable[[str, str, dict], None]
"""(level, event name, fields)"""


@dataclass(slots=True)
class ReaderStats:
    connected: bool = False
    connects: int = 0
    disconnects: int = 0
    bytes: int = 0
    samples: int = 0
    last_data_monotonic: float = 0.0
    errors: int = 0
    last_loop_monotonic: float = 0.0
    """Updated every read loop, data or not: the watchdog's sign of life."""


CLOCK_STEP_NS = 1_000_000_000
"""A read this far before the previous sample means the wall clock was stepped back."""


def sample_times(read_ns: int, count: int, period_ns: int, after_ns: int | None = None) -> list[int]:
    """Host times for the `count` samples of one read made at `read_ns`, each later than `after_ns`
    (the time given to the last sample of the previous read).

    The device has no clock of its own, so the earlier samples of a read are stamped back from the
    read time at the nominal rate. When the reader was not scheduled for a while, the kernel hands
    over a backlog in pieces: a read can then hold more samples than fit between the previous read
    and this one, and stamping back at the nominal rate would put them before samples already
    recorded, so a recording read in time order would have them out of order. Such a read is
    spread evenly over the time since the previous sample instead; times never go backwards.

    A read more than `CLOCK_STEP_NS` before the previous sample is not a backlog but the wall clock
    stepped back (no RTC, NTP catching up): the samples follow the new clock like every other channel,
    or a flight flown in the hour after the step would find no IMU inside its window.
    """
    if count <= 0:
        return []
    first = read_ns - (count - 1) * period_ns
    if after_ns is None or first > after_ns or read_ns < after_ns - CLOCK_STEP_NS:
        return [first + i * period_ns for i in range(count)]
    span = read_ns - after_ns
    if span < count:  # a small step back: keep the order, one nanosecond apart
        return [after_ns + i + 1 for i in range(count)]
    return [after_ns + (i + 1) * span // count for i in range(count)]


class SerialImuReader:
    """One thread that owns the port: open, read, parse, hand out; reopen after a failure."""

    def __init__(self, port: str, baud: int, parser: ImuParser, *, on_bytes: BytesCallback,
                 on_samples: SamplesCallback, on_event: EventCallback, reconnect_interval_s: float = 0.5,
                 read_timeout_s: float = 0.05, read_coalesce_s: float = 0.02):
        self.port = port
        self.baud = baud
        self.parser = parser
        self._on_bytes = on_bytes
        self._on_samples = on_samples
        self._on_event = on_event
        self.reconnect_interval_s = reconnect_interval_s
        self.read_timeout_s = read_timeout_s
        self.read_coalesce_s = read_coalesce_s
        self.stats = ReaderStats()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="imu-reader", daemon=True)

    def start(self) -> None:
        self._thread.start()

    def stop(self, timeout: float = 2.0) -> None:
        self._stop.set()
        self._thread.join(timeout)

    @property
    def alive(self) -> bool:
        return self._thread.is_alive()

    def _open(self) -> serial.Serial | None:
        try:
            return serial.Serial(self.port, self.baud, timeout=self.read_timeout_s)
        except (serial.SerialException, OSError, ValueError) as e:
            return e  # type: ignore[return-value]

    def _run(self) -> None:
        waiting_reported = False
        while not self._stop.is_set():
            self.stats.last_loop_monotonic = time.monotonic()
            ser = self._open()
            if not isinstance(ser, serial.Serial):
                if not waiting_reported:
                    self._on_event("warning", "imu.waiting", {"port": self.port, "reason": str(ser)})
                    waiting_reported = True
                self._stop.wait(self.reconnect_interval_s)
                continue
            waiting_reported = False
            self.stats.connected = True
            self.stats.connects += 1
            self._on_event("info", "imu.connected", {"port": self.port, "baud": self.baud,
                                                      "connects": self.stats.connects})
            reason = self._read_until_failure(ser)
            self.stats.connected = False
            try:
                ser.close()
            except Exception:  # closing a vanished device may fail too; nothing to save there
                pass
            self.parser.reset()
            if reason is not None:
                self.stats.disconnects += 1
                self._on_event("warning", "imu.disconnected", {"port": self.port, "reason": reason,
                                                                "disconnects": self.stats.disconnects})
                self._stop.wait(self.reconnect_interval_s)

    def _read_until_failure(self, ser: serial.Serial) -> str | None:
        """Read until stop (returns None) or until the port fails (returns why)."""
        while not self._stop.is_set():
            self.stats.last_loop_monotonic = time.monotonic()
            try:
                data = ser.read(1)
                if data and ser.in_waiting:
                    data += ser.read(ser.in_waiting)
            except (serial.SerialException, OSError) as e:
                return str(e) or type(e).__name__
            if not data:
                continue
            t = time.time_ns()
            self.stats.bytes += len(data)
            self.stats.last_data_monotonic = time.monotonic()
            try:
                self._on_bytes(data, t)
                samples = self.parser.feed(data)
                if samples:
                    self.stats.samples += len(samples)
                    self._on_samples(samples, t)
            except Exception:
                # A bug downstream must not stop the reading: the raw bytes were handed out first.
                self.stats.errors += 1
                log.exception("IMU data handling failed; reading goes on")
            # Bytes keep arriving in the kernel's buffer meanwhile; taking them in a few larger
            # reads rather than one wake-up per frame is most of the reader's CPU saving.
            self._stop.wait(self.read_coalesce_s)
        return None
