"""The protocol names accepted in config (``imu.protocol``) and the parser for each."""

from __future__ import annotations

from .autodetect import CANDIDATES, AutoDetectParser
from .parser import ImuParser

PROTOCOLS: dict[str, type[ImuParser]] = {cls.name: cls for cls in (AutoDetectParser, *CANDIDATES)}
"""``auto``, ``rt-binary``, ``rt-ascii``, ``witmotion``, ``vectornav``."""


def make_parser(name: str) -> ImuParser:
    """A fresh parser for a protocol name; `ValueError` names the valid ones."""
    try:
        cls = PROTOCOLS[name]
    except KeyError:
        raise ValueError(f"unknown IMU protocol {name!r}; expected one of {', '.join(PROTOCOLS)}") from None
    return cls()


SAMPLE_RATES_HZ: dict[str, float] = {"rt-usb": 100.0, "rt-bt": 20.0, "rt-ascii": 100.0, "witmotion": 100.0,
                                     "vectornav": 40.0}
"""The factory output rate of each device, keyed by `ImuSample.protocol` (one parser serves both RT
binary units, at different rates); used when ``imu.rate_hz`` is 0."""

DEVICES: tuple[str, ...] = tuple(SAMPLE_RATES_HZ)
"""The IMU devices slopemap knows, by the name of their output (what the simulator can emulate too)."""
