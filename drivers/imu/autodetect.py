"""Find out which IMU protocol a serial port speaks, then parse it.

Until it locks, `AutoDetectParser` feeds every byte to one candidate parser of each protocol. A
candidate wins when it has decoded `LOCK_AFTER` samples in a row with no bad frame among them; the
parser then delegates everything to that very candidate. Because the winner has seen every byte
from the start, nothing that arrives after lock-on is lost, and the samples it decoded before
lock-on (up to `MAX_EARLY_SAMPLES`) are returned at lock time.

Why this is safe: the protocols do not decode each other. RT binary needs ``FF FF 52 54`` and a
counter, WitMotion an 8-bit sum on 11-byte packets plus a packet right behind, VectorNav a
``$VNYMR`` line with an XOR checksum, RT ASCII a line of exactly 11 strict numbers; a stream of one
kind gives the other candidates bad frames or nothing. Candidates are fed in slices of
`SLICE_BYTES` so that "no bad frame in between" is judged close to frame by frame (a slice that
holds both a bad frame and samples counts as bad: it only delays lock-on).
"""

from __future__ import annotations

from collections import deque

from .parser import ImuParser
from .rt_ascii import RtAsciiParser
from .rt_binary import RtBinaryParser
from .sample import ImuSample, ParserStats
from .vectornav import VectorNavParser
from .witmotion import WitMotionParser

CANDIDATES: tuple[type[ImuParser], ...] = (RtBinaryParser, RtAsciiParser, WitMotionParser, VectorNavParser)
"""Every concrete protocol, in order of preference should two lock on the same slice."""
LOCK_AFTER = 5
SLICE_BYTES = 16
MAX_EARLY_SAMPLES = 1000


class _Candidate:
    __slots__ = ("parser", "streak", "early")

    def __init__(self, parser: ImuParser) -> None:
        self.parser = parser
        self.streak = 0
        self.early: deque[ImuSample] = deque(maxlen=MAX_EARLY_SAMPLES)

    def feed(self, data: bytes) -> None:
        bad_before = self.parser.stats.bad_frames
        samples = self.parser.feed(data)
        self.early.extend(samples)
        if self.parser.stats.bad_frames != bad_before:
            self.streak = 0
        else:
            self.streak += len(samples)


class AutoDetectParser(ImuParser):
    """Detects the protocol from the bytes themselves; `detected` names it once locked."""

    name = "auto"
    nominal_rate_hz = 100.0
    """Until lock-on; afterwards the instance reports the detected protocol's rate."""

    def __init__(self) -> None:
        self._delegate: ImuParser | None = None
        super().__init__()
        self._candidates = [_Candidate(cls()) for cls in CANDIDATES]

    @property
    def stats(self) -> ParserStats:  # type: ignore[override]
        """Before lock-on: nothing decoded yet. After: the detected parser's own counts."""
        return self._delegate.stats if self._delegate is not None else self._own_stats

    @stats.setter
    def stats(self, value: ParserStats) -> None:
        self._own_stats = value

    @property
    def detected(self) -> str | None:
        """Name of the locked protocol (``rt-binary``, ``rt-ascii``, ``witmotion``, ``vectornav``)."""
        return self._delegate.name if self._delegate is not None else None

    def feed(self, data: bytes) -> list[ImuSample]:
        if self._delegate is not None:
            return self._delegate.feed(data)
        for start in range(0, len(data), SLICE_BYTES):
            piece = data[start:start + SLICE_BYTES]
            for cand in self._candidates:
                cand.feed(piece)
            winner = next((c for c in self._candidates if c.streak >= LOCK_AFTER), None)
            if winner is not None:
                self._lock(winner)
                assert self._delegate is not None
                return list(winner.early) + self._delegate.feed(data[start + SLICE_BYTES:])
        return []

    def _lock(self, winner: _Candidate) -> None:
        self._delegate = winner.parser
        self.nominal_rate_hz = winner.parser.nominal_rate_hz  # type: ignore[misc]
        self._candidates = []

    def reset(self) -> None:
        """After a reconnect the same device is expected: keep the detected protocol."""
        if self._delegate is not None:
            self._delegate.reset()
            return
        for cand in self._candidates:
            cand.parser.reset()
            cand.streak = 0
            cand.early.clear()
