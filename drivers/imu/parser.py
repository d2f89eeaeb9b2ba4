"""The interface every IMU protocol parser implements.

A parser is incremental: bytes arrive from the serial port in arbitrary pieces (a USB packet may end
mid-frame), so `feed` keeps what it cannot decode yet and returns only whole, valid samples.
"""

from __future__ import annotations

import abc
from typing import ClassVar

from .sample import ImuSample, ParserStats


class ImuParser(abc.ABC):
    """Bytes in, `ImuSample` out. Never raises on bad input: it counts it in `stats`."""

    name: ClassVar[str]
    """Protocol name used in config (``imu.protocol``) and recorded with every sample."""
    nominal_rate_hz: ClassVar[float]
    """The device's usual output rate, for health reporting and simulation."""

    def __init__(self) -> None:
        self.stats = ParserStats()

    @abc.abstractmethod
    def feed(self, data: bytes) -> list[ImuSample]:
        """Consume `data` and return the samples completed by it, in order."""

    @abc.abstractmethod
    def reset(self) -> None:
        """Forget partial frames and counter history (after a reconnect); keep `stats`."""
