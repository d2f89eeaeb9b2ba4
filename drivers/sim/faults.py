"""Link faults for simulated peers: loss, duplication, reordering and blackouts of whole datagrams.

A radio link loses packets at random, a mesh or a retrying modem duplicates them, and a link that
drops out for seconds loses everything in that window. `LinkFaults.apply` takes one datagram about to
be sent (or just received) and says what goes through now: nothing, the datagram, it twice, or it and
an earlier one it held back (a reorder). Decisions come from a seeded RNG so a failing test repeats.
"""

from __future__ import annotations

import random
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, replace


@dataclass(slots=True)
class FaultStats:
    """What `LinkFaults` did, datagram by datagram."""

    offered: int = 0
    passed: int = 0
    """Datagrams returned (a duplicate counts twice, a released held one once)."""
    lost: int = 0
    """Dropped by random loss."""
    blacked_out: int = 0
    """Dropped inside a blackout window (a held datagram lost there counts too)."""
    duplicated: int = 0
    reordered: int = 0
    """Held back and released after a later one."""


class LinkFaults:
    """Fault injection for one direction of a link. Thread-safe.

    ``loss``, ``duplicate`` and ``reorder`` are per-datagram probabilities. A reorder holds the
    datagram back and releases it right after the next one that passes; `flush` releases it when
    no next one comes (a pump calls it when idle), so a reorder never becomes a silent loss.
    Blackouts drop everything, the held datagram included, while ``clock()`` is inside a window.
    """

    def __init__(self, loss: float = 0.0, duplicate: float = 0.0, reorder: float = 0.0, seed: int = 0,
                 *, clock: Callable[[], float] = time.monotonic) -> None:
        for name, p in (("loss", loss), ("duplicate", duplicate), ("reorder", reorder)):
            if not 0.0 <= p <= 1.0:
                raise ValueError(f"{name} must be a probability in [0, 1], got {p}")
        self.loss = loss
        self.duplicate = duplicate
        self.reorder = reorder
        self._clock = clock
        self._rng = random.Random(seed)
        self._lock = threading.Lock()
        self._held: bytes | None = None
        self._windows: list[tuple[float, float]] = []
        self._stats = FaultStats()

    def blackout(self, seconds: float) -> None:
        """Drop everything from now for ``seconds``."""
        self.blackout_window(self._clock(), seconds)

    def blackout_window(self, start_monotonic: float, seconds: float) -> None:
        """Drop everything from ``start_monotonic`` (on this object's clock) for ``seconds``."""
        if seconds < 0:
            raise ValueError(f"blackout seconds must be >= 0, got {seconds}")
        with self._lock:
            self._windows.append((start_monotonic, start_monotonic + seconds))

    def in_blackout(self, now: float | None = None) -> bool:
        with self._lock:
            return self._in_blackout_locked(self._clock() if now is None else now)

    def _in_blackout_locked(self, now: float) -> bool:
        if self._windows:
            self._windows = [w for w in self._windows if w[1] > now]
        return any(start <= now < end for start, end in self._windows)

    def apply(self, packet: bytes) -> list[bytes]:
        """The datagrams to send now in place of ``packet`` (0, 1, 2 or 3 of them)."""
        with self._lock:
            st = self._stats
            st.offered += 1
            if self._in_blackout_locked(self._clock()):
                st.blacked_out += 1
                if self._held is not None:
                    st.blacked_out += 1
                    self._held = None
                return []
            rng = self._rng
            if self.loss and rng.random() < self.loss:
                st.lost += 1
                return []
            out = [packet]
            if self.duplicate and rng.random() < self.duplicate:
                st.duplicated += 1
                out.append(packet)
            if self._held is not None:
                out.append(self._held)
                self._held = None
            elif self.reorder and rng.random() < self.reorder:
                st.reordered += 1
                self._held = out.pop(0)
            st.passed += len(out)
            return out

    def flush(self) -> list[bytes]:
        """Release the held-back datagram, if any (unless a blackout is on: then it is lost)."""
        with self._lock:
            held, self._held = self._held, None
            if held is None:
                return []
            if self._in_blackout_locked(self._clock()):
                self._stats.blacked_out += 1
                return []
            self._stats.passed += 1
            return [held]

    @property
    def stats(self) -> FaultStats:
        """A copy of the counters."""
        with self._lock:
            return replace(self._stats)


# -- camera quirks ---------------------------------------------------------------------------------

FILE_URL_FORMS = ("mftp", "mftp_nocomp", "absolute", "bare", "http", "empty")
"""How a simulated camera writes CAMERA_IMAGE_CAPTURED.file_url: ``mftp://[;comp=N]/DCIM/x.JPG`` (the
MAVLink camera protocol's form), ``mftp:///DCIM/x.JPG`` (no component), ``/DCIM/x.JPG``, ``x.JPG`` (a
bare name relative to the storage root, as DJI's and some Sony payloads send), an ``http://127.0.0.1``
URL of the camera's own web server, or (``empty``) an empty string for every other photo, the others
with a bare name: a camera that names some files, from which the daemon learns its numbering."""


@dataclass(frozen=True)
class CameraQuirks:
    """What real MAVLink cameras do that the protocol's reference camera does not.

    - `index_base`: the first image_index (0 by the spec; MAVSDK's camera and many others start at 1).
    - `count_failed_shots`: CAMERA_CAPTURE_STATUS.image_count is this much above the photos announced
      once the first is taken (a camera that counts a shot that failed and was never announced).
    - `file_url_form`: one of `FILE_URL_FORMS`.
    - `pad_every`: every n-th photo (the n-th, 2n-th, …) carries bytes after its JPEG end marker,
      alternately random and zeros, `pad_bytes` of them (MAVSDK's camera pads like this).
    - `camera`: False for a vehicle without a camera (no camera heartbeat, status, captures or FTP).
    - `ftp_server`: the camera's FTP server, one of `ftp_server.FLAVOURS`: ``ardupilot`` (fast
      bursts) or ``mavsdk`` (MAVSDK's camera server: one session, bursts paced to ~0.11 MB/s).
    - `ftp_sessions`: sessions the ``ardupilot`` flavour gives at once (a camera that allows several).
    """

    index_base: int = 0
    count_failed_shots: int = 0
    file_url_form: str = "mftp"
    pad_every: int = 0
    pad_bytes: int = 4096
    camera: bool = True
    ftp_server: str = "ardupilot"
    ftp_sessions: int = 1

    def __post_init__(self) -> None:
        if self.file_url_form not in FILE_URL_FORMS:
            raise ValueError(f"file_url_form {self.file_url_form!r}: expected one of {', '.join(FILE_URL_FORMS)}")
        if self.ftp_server not in ("ardupilot", "mavsdk"):
            raise ValueError(f"ftp_server {self.ftp_server!r}: expected ardupilot or mavsdk")
        if self.ftp_sessions < 1:
            raise ValueError(f"CameraQuirks: ftp_sessions must be >= 1, got {self.ftp_sessions}")
        if self.index_base < 0 or self.count_failed_shots < 0 or self.pad_every < 0 or self.pad_bytes < 0:
            raise ValueError("CameraQuirks: index_base, count_failed_shots, pad_every and pad_bytes must be >= 0")

    def served_bytes(self, order: int, data: bytes, rng: random.Random) -> bytes:
        """The photo as the camera's card holds it: `data`, padded after EOI where the quirk says."""
        n = order + 1
        if not self.pad_every or n % self.pad_every:
            return data
        pad = rng.randbytes(self.pad_bytes) if (n // self.pad_every) % 2 else bytes(self.pad_bytes)
        return data + pad
