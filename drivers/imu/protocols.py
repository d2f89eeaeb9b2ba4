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
