"""MAVLink FTP client: list, size, CRC32 and verified, resumable downloads of the UAV's photos.

Transport-agnostic: ``send`` transmits one 251-byte FTP payload to the target (the caller wraps it in
FILE_TRANSFER_PROTOCOL with the target ids) and the MAVLink reader thread hands every FTP payload
from the target to `FtpClient.on_payload`. The blocking methods run on one worker thread.

Why it is not pymavlink's ``mavftp`` (both behaviours checked against a real server):

- Some servers send the EOF NAK with offset 0, so ``cmd_get`` hangs on a file whose size is a
  multiple of the burst size. Here the size comes from OpenFileRO and the file is done when the
  received byte ranges cover it; an EOF NAK only ends a burst, its offset is never read.
- After a read, a session-less command can be answered with another session id. Replies to
  commands are matched by seq_number (reply = request + 1) and req_opcode, never by session.
- It reached 0.04-0.11 MB/s. Here the server and the link set the pace: the worker takes each
  burst packet off a queue, unpacks the 12-byte header with one struct call, writes the data with
  one ``pwrite`` and records the range; no per-packet sleeps, objects or logging.

Reliability: data is accepted by offset (duplicates and reordering cost nothing); holes left by
loss are filled with pipelined ReadFile requests, the file's tail with a new burst; each request is
re-sent with a fresh seq (a re-sent seq can collide with a server's cached last reply and be
answered with a stale packet forever) after ``timeout_s``, or after four measured round trips when
that is shorter (holes are filled in rounds, and a fixed 0.3 s a round would dominate a lossy
download on a fast link); a download gives up only after
``stall_timeout_s`` without progress, so a link that drops out for seconds only pauses it. Data goes
to ``dest.part`` with a sidecar ``dest.part.json`` of the received ranges, saved about twice a
second after an fsync of the data, so a download cut by a crash or restart resumes where it
stopped. Only a file whose length and CRC32 match the server's is renamed to ``dest``.

Slow servers: a server may pace its bursts (MAVSDK's camera server: one 239-byte packet every few
ms, ~0.11 MB/s) while answering each ReadFile at once; ``read_mode="auto"`` measures both on the
first file large enough (`FtpClient._maybe_probe`) and keeps the faster, and `FtpSessionPool`
downloads several files at once on servers that give several sessions (the limit is probed).
Sources for what each server does: drivers/sim/ftp_server.py.
"""

from __future__ import annotations

import json
import logging
import os
import queue
import struct
import threading
import time
from bisect import bisect_right
from collections import deque
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path

from ...core.errors import DeviceError, ProtocolError
from .ftp_protocol import (
    HEADER,
    HEADER_LEN,
    MAX_DATA,
    FtpEntry,
    FtpPayload,
    NakError,
    Opcode,
    encode_path,
    mavftp_crc32,
    parse_directory_listing,
    request,
)

log = logging.getLogger(__name__)

_U32 = struct.Struct("<I")
_ENOENT = 2
_SIDECAR_VERSION = 1
_MIN_READ_TIMEOUT_S = 0.02
_MIN_COMMAND_TIMEOUT_S = 0.05


# -- errors ----------------------------------------------------------------------------------------


class FtpError(DeviceError):
    """A MAVLink FTP operation that did not complete; ``dest`` was not written."""


class FtpTimeoutError(FtpError):
    """No answer (a command after its retries, a download after ``stall_timeout_s`` without progress)."""


class FtpNakError(FtpError):
    """The server refused: ``error`` is the `NakError` (or the unknown code), ``errno`` after FailErrno."""

    def __init__(self, message: str, *, opcode: int, error: int, errno: int | None = None) -> None:
        super().__init__(message)
        self.opcode = opcode
        self.error = error
        self.errno = errno


class FtpFileNotFoundError(FtpNakError):
    """The remote path does not exist (NAK FileNotFound, or FailErrno with ENOENT)."""


class FtpNoSessionError(FtpNakError):
    """OpenFileRO refused for want of a free session (NoSessionsAvailable, or Fail from a server with
    one file open at a time) where resetting the server's sessions is not ours to do."""


class FtpSizeMismatchError(FtpError):
    """The file's length is not what it should be (caller's expectation, open size, or EOF position)."""


class FtpCrcMismatchError(FtpError):
    """The downloaded bytes' CRC32 differs from the server's: the ``.part`` file is discarded."""


class FtpCancelledError(FtpError):
    """The caller's cancel event was set; the ``.part`` file is kept for a resume."""


# -- results ---------------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class DownloadResult:
    remote_path: str
    path: Path
    size: int
    crc32: int
    resumed_bytes: int
    """Bytes already in ``dest.part`` from an interrupted download."""
    received_bytes: int
    """New bytes written by this call (``size - resumed_bytes`` once complete)."""
    packets: int
    """Data packets taken, duplicates included."""
    duplicate_packets: int
    bursts: int
    gap_reads: int
    """ReadFile requests sent for holes (retransmissions included)."""
    retransmits: int
    """Requests re-sent after a timeout, and bursts re-issued after going silent."""
    reopens: int
    """Times the server lost our session (restart, idle timeout after a long link drop)."""
    seconds: float

    @property
    def mb_per_s(self) -> float:
        return self.received_bytes / 1e6 / self.seconds if self.seconds > 0 else 0.0


# -- received ranges -------------------------------------------------------------------------------


class RangeSet:
    """Disjoint, sorted, merged half-open byte ranges ``[start, end)``.

    The common case (the next packet of a burst extends the range it follows) is one bisect and an
    assignment."""

    __slots__ = ("_starts", "_ends", "total")

    def __init__(self, pairs: Sequence[tuple[int, int]] = ()) -> None:
        self._starts: list[int] = []
        self._ends: list[int] = []
        self.total = 0
        for a, b in pairs:
            self.add(a, b)

    def add(self, start: int, end: int) -> int:
        """Add ``[start, end)``; returns how many bytes were new."""
        if end <= start:
            return 0
        starts, ends = self._starts, self._ends
        i = bisect_right(starts, start) - 1
        if i >= 0 and ends[i] >= start:
            if ends[i] >= end:
                return 0
            # Extends interval i; the next one may now touch it.
            if i + 1 == len(starts) or starts[i + 1] > end:
                new = end - ends[i]
                ends[i] = end
                self.total += new
                return new
            lo = i
        else:
            lo = i + 1
        hi = bisect_right(starts, end)  # intervals lo..hi-1 overlap or touch [start, end]
        if lo == hi:
            starts.insert(lo, start)
            ends.insert(lo, end)
            self.total += end - start
            return end - start
        new_start = min(start, starts[lo])
        new_end = max(end, ends[hi - 1])
        old = sum(ends[k] - starts[k] for k in range(lo, hi))
        starts[lo:hi] = [new_start]
        ends[lo:hi] = [new_end]
        new = (new_end - new_start) - old
        self.total += new
        return new

    def covers(self, start: int, end: int) -> bool:
        i = bisect_right(self._starts, start) - 1
        return i >= 0 and self._ends[i] >= end

    def gaps(self, lo: int, hi: int) -> list[tuple[int, int]]:
        """The parts of ``[lo, hi)`` not covered."""
        out: list[tuple[int, int]] = []
        pos = lo
        for a, b in zip(self._starts, self._ends):
            if b <= pos:
                continue
            if a >= hi:
                break
            if a > pos:
                out.append((pos, a))
            pos = max(pos, b)
        if pos < hi:
            out.append((pos, hi))
        return out

    def pairs(self) -> list[tuple[int, int]]:
        return list(zip(self._starts, self._ends))

    @property
    def max_end(self) -> int:
        return self._ends[-1] if self._ends else 0


# -- the client ------------------------------------------------------------------------------------


def _seq_at_or_after(seq: int, ref: int) -> bool:
    return ((seq - ref) & 0xFFFF) < 0x8000


@dataclass(slots=True)
class _LoopTimers:
    """When the read loop next does its per-tick work, saves the resume file and reports progress."""

    next_housekeeping: float = 0.0
    next_persist: float = 0.0
    next_progress: float = 0.0


@dataclass(slots=True)
class _Download:
    """State of one download's read loop."""

    remote_path: str
    size: int
    session: int
    seq_floor: int
    """Data packets older than this seq are from an earlier session with the same id."""
    ranges: RangeSet
    fd: int
    sidecar: Path
    last_progress: float
    resumed_bytes: int
    burst_active: bool = False
    burst_seq: int = 0
    burst_last_rx: float = 0.0
    burst_got_data: bool = False
    empty_eof_bursts: int = 0
    reads: dict[int, list] = field(default_factory=dict)
    """offset -> [seq, length, sent_at, retransmitted]: outstanding ReadFile requests."""
    read_seqs: dict[int, int] = field(default_factory=dict)
    """reply seq -> offset, for matching a NAK to the read it answers."""
    pending: deque = field(default_factory=deque)
    """(offset, length) holes not yet requested."""
    received_bytes: int = 0
    packets: int = 0
    duplicates: int = 0
    bursts: int = 0
    gap_reads: int = 0
    retransmits: int = 0
    reopens: int = 0
    beyond_eof: int = 0
    need_reopen: bool = False
    use_burst: bool = True
    """BurstReadFile for the tail (else pipelined ReadFile only): `ServerProfile.choose`."""
    plan_end: int = -1
    """Plan requests only below this offset (-1: the whole file): the read probe's span."""
    probe: str = ""
    """``auto``'s measurement in progress: "read" (the first bytes by reads), "burst", or none."""
    probe_t0: float = 0.0
    probe_total0: int = 0
    need_restart: bool = False
    reopen_why: str = "server lost session"
    """Stop a burst the slower way: close the session (MAVSDK's server streams on regardless of
    other requests) and reopen it."""


READ_MODES = ("burst", "read", "auto")
"""How a download asks for data: ``burst`` (BurstReadFile for the tail, ReadFile for holes),
``read`` (only pipelined ReadFile, ``read_window`` in flight), ``auto`` (measure both on the
server's first files and keep the faster: a server that paces its burst, as MAVSDK's camera server
does, answers pipelined reads many times faster; ArduPilot-like servers stream bursts fastest)."""

_MIN_SAMPLE_BYTES = 32 * MAX_DATA
"""A download shorter than this says too little about a mode's rate to count."""
_PROBE_BYTES = 128 * MAX_DATA
"""``auto`` on a server not measured yet: the first this many bytes of a file by pipelined reads,
then a burst for at least `_PROBE_BURST_S`; the faster reads the rest of the file and the next ones."""
_PROBE_BURST_S = 0.25


class ServerProfile:
    """What is learnt about one FTP server, shared by the clients that talk to it at once
    (`FtpSessionPool`): the next request seq (one space for all, so that no two requests in flight
    share a seq and a reply cannot be taken by the wrong client), whether it knows BurstReadFile,
    and each read mode's measured rate."""

    def __init__(self) -> None:
        self.seq = 0
        self._lock = threading.Lock()
        self.burst_supported = True
        self.rates: dict[str, float] = {}
        """mode -> bytes/s of the last download long enough to measure it."""

    def take_seq(self) -> int:
        with self._lock:
            seq = self.seq
            self.seq = (seq + 1) & 0xFFFF
            return seq

    def jump_seq(self, n: int) -> None:
        with self._lock:
            self.seq = (self.seq + n) & 0xFFFF

    def bump_to(self, seen: int) -> None:
        """Keep the next seq ahead of ``seen`` (a seq the server sent): see `_transact`. The check
        and the write are one step under the lock, else a `take_seq` between them on another pool
        member is undone and two requests in flight share a seq."""
        ahead = (seen + 16) & 0xFFFF
        with self._lock:
            if ((ahead - self.seq) & 0xFFFF) < 0x8000:
                self.seq = ahead

    def choose(self, mode: str) -> bool:
        """True to burst. ``auto``: burst until measured, then reads until measured, then the faster."""
        if mode == "read" or not self.burst_supported:
            return False
        if mode == "burst":
            return True
        rates = self.rates
        if "burst" not in rates or "read" not in rates:
            return False  # every server answers reads at once; some pace their bursts
        return rates["burst"] >= rates["read"]

    @property
    def measured(self) -> bool:
        return "burst" in self.rates and "read" in self.rates

    def record(self, burst: bool, received: int, seconds: float) -> None:
        if received < _MIN_SAMPLE_BYTES or seconds <= 0:
            return
        mode = "burst" if burst else "read"
        first = mode not in self.rates
        self.rates[mode] = received / seconds
        if first:
            log.info("FTP server: %s reads %.2f MB/s", mode, received / seconds / 1e6)


class FtpClient:
    """MAVLink FTP client for one target. One operation at a time (a lock serialises callers).

    ``timeout_s``: silence after which a request is re-sent or a burst re-issued (a ReadFile for a
    hole is re-sent sooner once the round trip has been measured, see `_read_timeout`).
    ``retries``: re-sends of a stand-alone command (list, size, CRC) before `FtpTimeoutError`.
    ``burst_size``: data bytes per burst/read packet (239, the most a packet holds, is the fastest).
    ``stall_timeout_s``: inside a download, how long without any progress before giving up.
    ``read_window``: ReadFile requests in flight at once when filling holes (and in ``read`` mode).
    ``read_mode``: one of `READ_MODES`. ``server``: the `ServerProfile` shared with other clients of
    the same server (a `FtpSessionPool`); a client alone gets its own.
    ``reset_on_busy``: on NoSessionsAvailable, reset the server's sessions and open again (ours, left
    open by a crash); a pool member must not, the other sessions are its siblings' downloads.
    """

    def __init__(self, send: Callable[[bytes], None], *, timeout_s: float = 0.3, retries: int = 8,
                 burst_size: int = MAX_DATA, stall_timeout_s: float = 15.0, read_window: int = 32,
                 persist_interval_s: float = 0.5, read_mode: str = "burst",
                 server: ServerProfile | None = None) -> None:
        if not 1 <= burst_size <= MAX_DATA:
            raise ValueError(f"burst_size must be in 1..{MAX_DATA}, got {burst_size}")
        if read_mode not in READ_MODES:
            raise ValueError(f"read_mode {read_mode!r}: expected one of {', '.join(READ_MODES)}")
        self.read_mode = read_mode
        self.server = server or ServerProfile()
        self.reset_on_busy = True
        self.current_session: int | None = None
        """The session of the download running now (a pool routes data packets by it)."""
        if timeout_s <= 0 or stall_timeout_s <= 0:
            raise ValueError("timeout_s and stall_timeout_s must be > 0")
        self._send = send
        self.timeout_s = timeout_s
        self.retries = retries
        self.burst_size = burst_size
        self.stall_timeout_s = stall_timeout_s
        self.read_window = max(1, read_window)
        self.persist_interval_s = persist_interval_s
        self._rx: queue.SimpleQueue[bytes] = queue.SimpleQueue()
        self._lock = threading.Lock()
        self._active = False
        self._session_hint = 0
        self._srtt: float | None = None
        """Smoothed round trip (s) of reads and commands, learnt across downloads."""

    # -- transport ------------------------------------------------------------------------------

    def on_payload(self, payload: bytes | bytearray | Sequence[int]) -> None:
        """Hand over one FTP payload from the target (any thread). Dropped while no operation runs,
        so a server that keeps streaming after we are done cannot fill memory."""
        if self._active:
            self._rx.put(payload if type(payload) is bytes else bytes(payload))

    @contextmanager
    def _operation(self) -> Iterator[None]:
        with self._lock:
            self._drain()
            self._active = True
            try:
                yield
            finally:
                self._active = False
                self._drain()

    def _drain(self) -> None:
        try:
            while True:
                self._rx.get_nowait()
        except queue.Empty:
            pass

    def _next_seq(self) -> int:
        return self.server.take_seq()

    @property
    def _burst_supported(self) -> bool:
        return self.server.burst_supported

    def _transact(self, opcode: Opcode, *, session: int = 0, size: int | None = None, offset: int = 0,
                  data: bytes = b"", patient: bool = False, attempts: int | None = None,
                  cancel: threading.Event | None = None) -> FtpPayload:
        """Send a command until its reply comes. A reply is recognised by req_opcode and seq (the
        reply to any of the seqs we sent it with), not by session: see the module docstring.
        ``patient``: keep trying for ``stall_timeout_s`` (inside a download) instead of ``retries``."""
        max_attempts = (self.retries + 1) if attempts is None else attempts
        deadline = time.monotonic() + self.stall_timeout_s if patient else None
        replies: set[int] = set()
        sent = 0
        get = self._rx.get
        unpack = HEADER.unpack_from
        while True:
            seq = self._next_seq()
            replies.add((seq + 1) & 0xFFFF)
            self._send(request(seq, opcode, session=session, size=size, offset=offset, data=data))
            sent += 1
            sent_at = time.monotonic()
            wait = self._command_timeout(sent)
            end = sent_at + wait
            while (remaining := end - time.monotonic()) > 0:
                try:
                    p = get(timeout=remaining)
                except queue.Empty:
                    break
                if len(p) < HEADER_LEN:
                    continue
                rseq, _s, rop, _n, rreq, _b, _o = unpack(p)
                if rreq == opcode and rseq in replies and (rop == Opcode.ACK or rop == Opcode.NAK):
                    if sent == 1:
                        self._rtt_sample(time.monotonic() - sent_at)
                    try:
                        return FtpPayload.unpack(p)
                    except ProtocolError as exc:
                        log.warning("malformed FTP reply to %s: %s", opcode.name, exc)
            if cancel is not None and cancel.is_set():
                raise FtpCancelledError(f"{opcode.name} cancelled")
            if deadline is not None:
                if time.monotonic() >= deadline:
                    break
            elif sent >= max_attempts:
                break
            log.debug("FTP %s: no reply in %.3f s, re-sending (attempt %d)", opcode.name, wait, sent + 1)
        raise FtpTimeoutError(f"no reply to FTP {opcode.name} after {sent} attempts")

    # -- simple commands ------------------------------------------------------------------------

    def _reset_sessions(self, *, patient: bool = False) -> None:
        reply = self._transact(Opcode.RESET_SESSIONS, patient=patient)
        if reply.opcode == Opcode.NAK:
            _raise_nak(reply, "ResetSessions", "")

    def list_directory(self, path: str) -> list[FtpEntry]:
        """Entries of a remote directory (files with their sizes). Listings longer than one packet
        come in several, requested by entry index."""
        raw_path = encode_path(path)
        entries: list[FtpEntry] = []
        with self._operation():
            index = 0
            while True:
                reply = self._transact(Opcode.LIST_DIRECTORY, offset=index, data=raw_path)
                if reply.opcode == Opcode.NAK:
                    if reply.nak_error == NakError.EOF:
                        break
                    _raise_nak(reply, "ListDirectory", path)
                got, count = parse_directory_listing(reply.data)
                if count == 0:
                    break  # an empty ACK would otherwise repeat forever
                entries.extend(got)
                index += count
        return entries

    def file_size(self, path: str) -> int:
        """Size of a remote file, from OpenFileRO (the session is closed again)."""
        with self._operation():
            session, size, _ = self._open_ro(path, patient=False)
            self._terminate(session, attempts=self.retries + 1)
        return size

    def crc32(self, path: str) -> int:
        """The server's CRC32 of a remote file (see `mavftp_crc32`)."""
        with self._operation():
            return self._remote_crc(path, patient=False)

    def _remote_crc(self, path: str, *, patient: bool) -> int:
        reply = self._transact(Opcode.CALC_FILE_CRC32, data=encode_path(path), patient=patient)
        if reply.opcode == Opcode.NAK:
            _raise_nak(reply, "CalcFileCRC32", path)
        if len(reply.data) < 4:
            raise ProtocolError(f"CalcFileCRC32 ACK for {path!r} carries {len(reply.data)} bytes, expected 4")
        return _U32.unpack_from(reply.data)[0]

    def _open_ro(self, path: str, *, patient: bool, cancel: threading.Event | None = None) -> tuple[int, int, int]:
        """Open for reading: (session, size, reply seq). A server with no free session (ours left
        open by a lost reply or a crash) is reset and asked again."""
        raw_path = encode_path(path)
        for attempt in range(3):
            # Newer ArduPilot takes the session id from the request, older servers assign one; we
            # use whatever the ACK says and vary our proposal so stale packets of the last file
            # are less likely to share its id.
            self._session_hint = (self._session_hint + 1) & 0xFF
            # Jump our seq (and so the new session's seq floor) past packets still in flight from
            # the last file's burst, which may carry the same session id on some servers.
            self.server.jump_seq(0x1000)
            reply = self._transact(Opcode.OPEN_FILE_RO, session=self._session_hint, data=raw_path,
                                   patient=patient, cancel=cancel)
            if reply.opcode == Opcode.ACK:
                if len(reply.data) < 4:
                    raise ProtocolError(f"OpenFileRO ACK for {path!r} carries {len(reply.data)} bytes, expected 4")
                return reply.session, _U32.unpack_from(reply.data)[0], reply.seq
            error = reply.nak_error
            if error in (NakError.NO_SESSIONS_AVAILABLE, NakError.FAIL) and not self.reset_on_busy:
                raise FtpNoSessionError(f"FTP open of {path!r} refused: {_nak_name(error)}",
                                        opcode=reply.req_opcode, error=int(error or 0))
            if error in (NakError.NO_SESSIONS_AVAILABLE, NakError.FAIL) and attempt < 2:
                log.info("FTP open of %s refused (%s); resetting sessions", path, _nak_name(error))
                self._reset_sessions(patient=patient)
                continue
            _raise_nak(reply, "OpenFileRO", path)
        raise AssertionError("unreachable")

    def _terminate(self, session: int, *, attempts: int) -> None:
        """Close a session; failure is only logged (the server times idle sessions out, and the next
        open resets sessions if it must)."""
        try:
            reply = self._transact(Opcode.TERMINATE_SESSION, session=session, attempts=attempts)
        except FtpTimeoutError:
            log.warning("FTP TerminateSession %d: no reply", session)
            return
        if reply.opcode == Opcode.NAK:
            log.debug("FTP TerminateSession %d: NAK %s", session, _nak_name(reply.nak_error))

    # -- download -------------------------------------------------------------------------------

    def download(self, remote_path: str, dest: Path, *, expected_size: int | None = None,
                 progress: Callable[[int, int], None] | None = None,
                 cancel: threading.Event | None = None) -> DownloadResult:
        """Download ``remote_path`` to ``dest``, verified by length and CRC32, resuming from
        ``dest.part`` if an earlier attempt was interrupted. ``progress(bytes_done, size)`` is called
        a few times a second on this thread. Raises an `FtpError` subclass; on
        `FtpCrcMismatchError` and `FtpSizeMismatchError` the partial file is deleted, on the others
        it is kept for the next attempt."""
        dest = Path(dest)
        part = dest.with_name(dest.name + ".part")
        sidecar = dest.with_name(dest.name + ".part.json")
        t0 = time.monotonic()
        with self._operation():
            session, size, open_seq = self._open_ro(remote_path, patient=True, cancel=cancel)
            dl: _Download | None = None
            try:
                if expected_size is not None and size != expected_size:
                    raise FtpSizeMismatchError(
                        f"{remote_path}: server opened {size} bytes, expected {expected_size}")
                self.current_session = session
                dl = self._start(remote_path, size, session, open_seq, part, sidecar)
                self._receive_measured(dl, progress, cancel)
            except BaseException as exc:
                self.current_session = None
                # One quick try only: the link may be what failed.
                self._terminate(dl.session if dl else session, attempts=1)
                self._abandon(dl, part, sidecar, discard=isinstance(exc, FtpSizeMismatchError))
                raise
            self._terminate(dl.session, attempts=self.retries + 1)
            self.current_session = None
            try:
                crc = self._verify(dl)
                os.fsync(dl.fd)
            except (FtpCrcMismatchError, FtpSizeMismatchError):
                self._abandon(dl, part, sidecar, discard=True)
                raise
            except BaseException:
                # Complete but unverified (say the CRC reply never came): keep it, the next
                # attempt only asks for the CRC.
                self._abandon(dl, part, sidecar, discard=False)
                raise
            os.close(dl.fd)
            os.replace(part, dest)
            _fsync_dir(dest.parent)
            sidecar.unlink(missing_ok=True)
        if progress is not None:
            progress(size, size)
        result = DownloadResult(remote_path, dest, size, crc, dl.resumed_bytes, dl.received_bytes,
                                dl.packets, dl.duplicates, dl.bursts, dl.gap_reads, dl.retransmits,
                                dl.reopens, time.monotonic() - t0)
        log.info("FTP %s: %d bytes in %.2f s (%.2f MB/s, %d resumed, %d duplicates, %d gap reads, %d retransmits)",
                 remote_path, size, result.seconds, result.mb_per_s, dl.resumed_bytes, dl.duplicates,
                 dl.gap_reads, dl.retransmits)
        return result

    def _start(self, remote_path: str, size: int, session: int, open_seq: int, part: Path,
               sidecar: Path) -> _Download:
        ranges = _load_resume(part, sidecar, remote_path, size)
        fd = os.open(part, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            if ranges is None:
                sidecar.unlink(missing_ok=True)
                os.ftruncate(fd, 0)
                ranges = RangeSet()
            else:
                log.info("FTP %s: resuming with %d of %d bytes", remote_path, ranges.total, size)
            os.ftruncate(fd, size)
        except BaseException:
            os.close(fd)
            raise
        return _Download(remote_path, size, session, open_seq, ranges, fd, sidecar, time.monotonic(), ranges.total)

    def _abandon(self, dl: _Download | None, part: Path, sidecar: Path, *, discard: bool) -> None:
        """After a failure: delete a partial file that can never become right, else save it for a resume."""
        if dl is not None:
            if not discard:
                self._persist(dl)
            os.close(dl.fd)
        if discard:
            _discard(part, sidecar)

    def _verify(self, dl: _Download) -> int:
        if dl.beyond_eof:
            raise FtpSizeMismatchError(
                f"{dl.remote_path}: server sent data beyond the {dl.size} bytes it opened (the file changed)")
        length = os.fstat(dl.fd).st_size
        if length != dl.size:
            raise FtpSizeMismatchError(f"{dl.remote_path}: local file has {length} bytes, server {dl.size}")
        local = _file_crc(dl.fd, dl.size)
        remote = self._remote_crc(dl.remote_path, patient=True)
        if local != remote:
            raise FtpCrcMismatchError(
                f"{dl.remote_path}: CRC32 of the {dl.size} bytes received is {local:08x}, server says {remote:08x}")
        return local

    def _persist(self, dl: _Download) -> None:
        """Save the received ranges for a resume. The data is fsynced first so the sidecar never
        claims bytes a power cut could still take away."""
        try:
            os.fsync(dl.fd)
            sidecar = dl.sidecar
            tmp = sidecar.with_name(sidecar.name + ".tmp")
            tmp.write_text(json.dumps({"version": _SIDECAR_VERSION, "remote_path": dl.remote_path,
                                       "size": dl.size, "ranges": dl.ranges.pairs()}))
            os.replace(tmp, sidecar)
        except OSError as exc:
            log.warning("FTP %s: cannot save resume state %s: %s", dl.remote_path, dl.sidecar, exc)

    def _receive(self, dl: _Download, progress: Callable[[int, int], None] | None,
                 cancel: threading.Event | None) -> None:
        """The read loop: take packets until the ranges cover the file."""
        monotonic = time.monotonic
        get = self._rx.get
        timers = _LoopTimers(next_persist=monotonic() + self.persist_interval_s)
        tick = self._tick()
        while dl.ranges.total < dl.size:
            now = monotonic()
            if now >= timers.next_housekeeping:
                tick = self._tick()
                timers.next_housekeeping = now + tick
                self._every_tick(dl, timers, now, progress, cancel)
            try:
                p = get(timeout=tick)
            except queue.Empty:
                continue
            self._take_batch(dl, p)
            if not dl.burst_active and len(dl.reads) < self.read_window:
                # Keep the read window full and start the next burst at once, not at the next tick:
                # waiting here is what would make the client, not the link, set the pace.
                self._refill(dl, monotonic())

    def _receive_measured(self, dl: _Download, progress: Callable[[int, int], None] | None,
                          cancel: threading.Event | None) -> None:
        """`_receive` in the read mode `ServerProfile` chooses (or probing both), and note its rate."""
        probing = self._maybe_probe(dl)
        if not probing:
            dl.use_burst = self.server.choose(self.read_mode)
        t_rx = time.monotonic()
        self._receive(dl, progress, cancel)
        if not probing:
            self.server.record(dl.use_burst, dl.received_bytes, time.monotonic() - t_rx)
        elif dl.probe == "burst":  # the burst finished the file before it was measured
            self.server.record(True, dl.ranges.total - dl.probe_total0, time.monotonic() - dl.probe_t0)

    def _maybe_probe(self, dl: _Download) -> bool:
        """``auto`` and the server not measured: read the first `_PROBE_BYTES` by ReadFile, then burst."""
        if (self.read_mode != "auto" or self.server.measured or not self._burst_supported
                or dl.size - dl.ranges.total < 4 * _PROBE_BYTES or dl.ranges.total):
            return False
        dl.use_burst, dl.plan_end, dl.probe = False, _PROBE_BYTES, "read"
        dl.probe_t0 = time.monotonic()
        return True

    def _probe_step(self, dl: _Download, now: float) -> None:
        """Move the probe on: reads done -> burst; burst measured -> keep it or go back to reads."""
        if dl.probe == "read" and dl.ranges.covers(0, dl.plan_end):
            self.server.record(False, dl.plan_end, now - dl.probe_t0)
            dl.probe, dl.plan_end, dl.use_burst = "burst", -1, True
            dl.probe_t0, dl.probe_total0 = now, dl.ranges.total
        elif dl.probe == "burst" and dl.burst_got_data and now - dl.probe_t0 >= max(_PROBE_BURST_S, 8 * (self._srtt or 0)):
            self.server.record(True, max(_MIN_SAMPLE_BYTES, dl.ranges.total - dl.probe_total0), now - dl.probe_t0)
            dl.probe = ""
            if not self.server.choose("auto"):
                log.info("FTP %s: bursts are slower than pipelined reads here; reading", dl.remote_path)
                dl.use_burst = False
                dl.need_restart = dl.burst_active

    def _every_tick(self, dl: _Download, timers: _LoopTimers, now: float,
                    progress: Callable[[int, int], None] | None, cancel: threading.Event | None) -> None:
        """Cancellation, stall, reopening, re-sends, the resume file and the progress callback."""
        ranges, size = dl.ranges, dl.size
        if cancel is not None and cancel.is_set():
            raise FtpCancelledError(f"{dl.remote_path}: cancelled at {ranges.total} of {size} bytes")
        if now - dl.last_progress > self.stall_timeout_s:
            raise FtpTimeoutError(
                f"{dl.remote_path}: no data for {self.stall_timeout_s:.0f} s at {ranges.total} of {size} bytes")
        if dl.probe:
            self._probe_step(dl, now)
        if dl.need_restart:
            dl.need_restart = False
            self._terminate(dl.session, attempts=self.retries + 1)  # a session left open is a slot lost
            dl.need_reopen, dl.reopen_why = True, "stopping the burst"
        if dl.need_reopen:
            self._reopen(dl, cancel)
            now = time.monotonic()
        self._housekeeping(dl, now)
        if now >= timers.next_persist:
            timers.next_persist = now + self.persist_interval_s
            self._persist(dl)
        if progress is not None and now >= timers.next_progress:
            timers.next_progress = now + 0.1
            progress(ranges.total, size)

    def _take_batch(self, dl: _Download, p: bytes) -> None:
        """`p` and up to 63 more queued packets (the hot path: one struct call, a few comparisons, one
        pwrite per packet, with everything it touches in locals)."""
        size, ranges, reads, fd = dl.size, dl.ranges, dl.reads, dl.fd
        server = self.server
        get_nowait = self._rx.get_nowait
        unpack = HEADER.unpack_from
        pwrite = os.pwrite
        monotonic = time.monotonic
        ACK, NAK = Opcode.ACK, Opcode.NAK
        BURST, READ = Opcode.BURST_READ_FILE, Opcode.READ_FILE
        batch = 0
        while True:
            if len(p) >= HEADER_LEN:
                seq, session, op, n, req, complete, offset = unpack(p)
                if session == dl.session and ((seq - dl.seq_floor) & 0xFFFF) < 0x8000:
                    if (seq - dl.seq_floor) & 0xFFFF > 0x4000:
                        dl.seq_floor = (seq - 0x2000) & 0xFFFF
                    if ((seq + 16 - server.seq) & 0xFFFF) < 0x8000:
                        # Keep our next seq ahead of the server's (the unlocked read only skips
                        # the lock when no bump is due; bump_to checks again under it).
                        server.bump_to(seq)
                    if op == ACK and (req == BURST or req == READ):
                        end = offset + n
                        if end > size:
                            dl.beyond_eof += 1
                            end = size
                        dl.packets += 1
                        if end > offset and not ranges.covers(offset, end):
                            pwrite(fd, p[HEADER_LEN:HEADER_LEN + end - offset], offset)
                            dl.received_bytes += ranges.add(offset, end)
                            dl.last_progress = monotonic()
                        else:
                            dl.duplicates += 1
                        if req == READ:
                            entry = reads.pop(offset, None)
                            if entry is not None and not entry[3]:
                                # Karn: only replies to reads sent once are round-trip samples.
                                self._rtt_sample(dl.last_progress - entry[2])
                        elif _seq_at_or_after(seq, dl.burst_seq):
                            dl.burst_last_rx = monotonic()
                            dl.burst_got_data = True
                            if complete or end >= size:
                                dl.burst_active = False
                    elif op == NAK and (req == BURST or req == READ):
                        self._on_read_nak(dl, seq, req, p)
            batch += 1
            if batch >= 64:
                break
            try:
                p = get_nowait()
            except queue.Empty:
                break

    def _housekeeping(self, dl: _Download, now: float) -> None:
        """Re-send timed-out reads, notice a silent burst, and plan the next requests."""
        timeout = self.timeout_s
        read_timeout = self._read_timeout()
        if dl.burst_active and now - dl.burst_last_rx > timeout:
            dl.burst_active = False
            dl.retransmits += 1
            log.debug("FTP %s: burst silent for %.2f s at %d bytes", dl.remote_path, timeout, dl.ranges.total)
        for offset, entry in list(dl.reads.items()):
            if dl.ranges.covers(offset, offset + entry[1]):
                del dl.reads[offset]
            elif now - entry[2] > read_timeout:
                dl.retransmits += 1
                self._send_read(dl, offset, entry[1], now, retransmit=True)
        self._refill(dl, now)

    def _refill(self, dl: _Download, now: float) -> None:
        if not dl.burst_active and not dl.reads and not dl.pending:
            self._plan(dl, now)
        while dl.pending and len(dl.reads) < self.read_window:
            offset, length = dl.pending.popleft()
            if not dl.ranges.covers(offset, offset + length):
                self._send_read(dl, offset, length, now)

    def _plan(self, dl: _Download, now: float) -> None:
        """Holes inside the file are filled with ReadFile requests (a burst would re-send all that
        follows them); a missing tail of more than a few packets gets a burst."""
        if dl.probe == "read":
            self._probe_step(dl, now)
        gaps = dl.ranges.gaps(0, dl.size if dl.plan_end < 0 else dl.plan_end)
        if not gaps:
            return
        chunk = self.burst_size
        tail_start, tail_end = gaps[-1]
        if dl.use_burst and self._burst_supported and tail_end == dl.size and tail_end - tail_start > 2 * chunk:
            interior = gaps[:-1]
        else:
            interior, tail_start = gaps, -1
        for a, b in interior:
            for off in range(a, b, chunk):
                dl.pending.append((off, min(chunk, b - off)))
        if not interior and tail_start >= 0:
            seq = self._next_seq()
            dl.burst_seq = (seq + 1) & 0xFFFF
            dl.burst_active = True
            dl.burst_last_rx = now
            dl.burst_got_data = False
            dl.bursts += 1
            self._send(request(seq, Opcode.BURST_READ_FILE, session=dl.session, size=chunk, offset=tail_start))

    def _rtt_sample(self, sample: float) -> None:
        srtt = self._srtt
        self._srtt = sample if srtt is None else srtt + (sample - srtt) * 0.125

    def _command_timeout(self, attempt: int) -> float:
        """Like `_read_timeout` but at least 50 ms and doubling with each attempt: a command can
        take the server a while (CalcFileCRC32 reads the whole file), and a fast re-send of it only
        queues more work there."""
        if self._srtt is None:
            return self.timeout_s
        return min(self.timeout_s, max(_MIN_COMMAND_TIMEOUT_S, 4 * self._srtt) * 2 ** (attempt - 1))

    def _read_timeout(self) -> float:
        """When to re-send a ReadFile: 4 smoothed round trips, at least 20 ms, at most ``timeout_s``.
        Holes are filled in rounds, so on a fast link a fixed 0.3 s per round of losses would
        dominate the download; reads are cheap and idempotent, so an early re-send costs little."""
        if self._srtt is None:
            return self.timeout_s
        return min(self.timeout_s, max(_MIN_READ_TIMEOUT_S, 4 * self._srtt))

    def _tick(self) -> float:
        return max(0.005, min(0.05, self.timeout_s / 3, self._read_timeout() / 2))

    def _send_read(self, dl: _Download, offset: int, length: int, now: float, *, retransmit: bool = False) -> None:
        seq = self._next_seq()
        old = dl.reads.get(offset)
        if old is not None:
            dl.read_seqs.pop((old[0] + 1) & 0xFFFF, None)
        dl.reads[offset] = [seq, length, now, retransmit]
        dl.read_seqs[(seq + 1) & 0xFFFF] = offset
        dl.gap_reads += 1
        self._send(request(seq, Opcode.READ_FILE, session=dl.session, size=length, offset=offset))

    def _on_read_nak(self, dl: _Download, seq: int, req: int, p: bytes) -> None:
        """A NAK to one of our reads or bursts. EOF ends a burst (its offset is not trusted: some
        servers send 0); inside the opened size it means the file shrank. A lost session is reopened."""
        error = p[HEADER_LEN] if len(p) > HEADER_LEN else NakError.NONE
        if req == Opcode.READ_FILE:
            offset = dl.read_seqs.pop(seq, None)
            if offset is None:
                return  # a NAK to a read we no longer wait for
            dl.reads.pop(offset, None)
        elif not _seq_at_or_after(seq, dl.burst_seq):
            return  # the end of an earlier burst
        else:
            dl.burst_active = False
        if error == NakError.EOF:
            if req == Opcode.READ_FILE:
                raise FtpSizeMismatchError(
                    f"{dl.remote_path}: server reports end of file at {offset}, before the {dl.size} bytes it opened")
            if not dl.burst_got_data:
                dl.empty_eof_bursts += 1
                if dl.empty_eof_bursts > self.retries:
                    raise FtpSizeMismatchError(
                        f"{dl.remote_path}: server reports end of file before the {dl.size} bytes it opened "
                        f"({dl.ranges.total} received)")
            else:
                dl.empty_eof_bursts = 0
            return
        if req == Opcode.BURST_READ_FILE and error == NakError.UNKNOWN_COMMAND:
            log.warning("FTP server does not support BurstReadFile; reading packet by packet")
            self.server.burst_supported = False
            dl.use_burst = False
            return
        if error in (NakError.INVALID_SESSION, NakError.FILE_NOT_FOUND):
            # ArduPilot answers a read on a closed session with FileNotFound: reopen, and let the
            # open say whether the file is really gone.
            dl.need_reopen = True
            return
        _raise_nak(FtpPayload.unpack(p), Opcode(req).name, dl.remote_path)

    def _reopen(self, dl: _Download, cancel: threading.Event | None) -> None:
        log.info("FTP %s: %s %d; reopening", dl.remote_path, dl.reopen_why, dl.session)
        dl.reopen_why = "server lost session"
        session, size, open_seq = self._open_ro(dl.remote_path, patient=True, cancel=cancel)
        dl.reopens += 1
        dl.need_reopen = False
        if size != dl.size:
            self._terminate(session, attempts=1)
            raise FtpSizeMismatchError(f"{dl.remote_path}: reopened with {size} bytes, was {dl.size}")
        dl.session, dl.seq_floor = session, open_seq
        self.current_session = session
        dl.reads.clear()
        dl.read_seqs.clear()
        dl.pending.clear()
        dl.burst_active = False
        dl.last_progress = time.monotonic()


# -- several sessions at once ------------------------------------------------------------------------


class FtpSessionPool:
    """Up to ``sessions`` `FtpClient`s on one server, one session each, so that several files
    download at once: on a server that paces each session (or each burst) the rates add up, and
    everywhere the per-file round trips (open, CRC, terminate) overlap the other files' data.

    The server's limit is learnt before the first parallel download (`probe`): the file is opened
    by one member after another until the server refuses (NoSessionsAvailable, or Fail from a
    one-file server such as older ArduPilot) or answers with a session id already in use (MAVSDK's
    server has one session and gives id 0 to every open, closing the previous file). The sessions it
    opened are closed again (no reset: another client's session is not ours to end); ``limit`` is
    what worked. A refusal later (another client took a slot) lowers
    the limit to the sessions in use. With a limit of 1 the pool is one client, as before, and
    resets a busy server's sessions as a lone client does. Data packets are routed to the member
    whose session they carry; command replies go to every member busy with an operation (each takes
    only the seqs it sent: `ServerProfile` keeps one seq space). Same interface as `FtpClient`.
    """

    def __init__(self, send: Callable[[bytes], None], *, sessions: int = 4, **client_kw) -> None:
        if sessions < 1:
            raise ValueError(f"sessions must be >= 1, got {sessions}")
        self.server = ServerProfile()
        self.members = [FtpClient(send, server=self.server, **client_kw) for _ in range(sessions)]
        self.limit = sessions
        self.probed = sessions == 1
        self.peak_in_use = 0
        self._free = list(self.members)
        self._in_use = 0
        self._probing = False
        self._cond = threading.Condition()

    def on_payload(self, payload: bytes | bytearray | Sequence[int]) -> None:
        p = payload if type(payload) is bytes else bytes(payload)
        if len(p) >= HEADER_LEN and p[5] in (Opcode.BURST_READ_FILE, Opcode.READ_FILE):
            sid = p[2]
            for m in self.members:
                if m.current_session == sid:
                    m.on_payload(p)
                    return
        for m in self.members:
            m.on_payload(p)

    @contextmanager
    def _member(self) -> Iterator[FtpClient]:
        with self._cond:
            while not self._free or self._in_use >= self.limit or self._probing:
                self._cond.wait()
            m = self._free.pop(0)
            self._in_use += 1
            self.peak_in_use = max(self.peak_in_use, self._in_use)
        try:
            yield m
        finally:
            with self._cond:
                self._free.insert(0, m)
                self._in_use -= 1
                self._cond.notify_all()

    def probe(self, remote_path: str) -> int:
        """Learn how many sessions the server gives at once by opening ``remote_path`` that often.
        The opens run outside the condition's lock (a round trip may take seconds on a slow link);
        `_member` callers wait meanwhile, as they do for a busy pool."""
        with self._cond:
            while self._probing or (not self.probed and self._in_use):
                self._cond.wait()
            if self.probed:
                return self.limit
            self._probing = True
        found = 0
        try:
            found = _probe_sessions(self.members, remote_path)
        finally:
            with self._cond:
                self._probing = False
                if found:  # else the file could not be opened at all: ask again with the next one
                    self.probed, self.limit = True, found
                    for m in self.members:
                        m.reset_on_busy = found == 1
                    log.info("FTP server gives %d session(s) at once; downloading %d file(s) in parallel",
                             found, found)
                self._cond.notify_all()
        return self.limit

    def download(self, remote_path: str, dest: Path, **kw) -> DownloadResult:
        if not self.probed:
            self.probe(remote_path)
        while True:
            with self._member() as m:
                try:
                    return m.download(remote_path, dest, **kw)
                except FtpNoSessionError:
                    with self._cond:
                        self.limit = max(1, self._in_use - 1)
                        log.warning("FTP server refused a session; %d file(s) at once from now on", self.limit)
                        if self.limit == 1:
                            for other in self.members:
                                other.reset_on_busy = True

    def list_directory(self, path: str) -> list[FtpEntry]:
        with self._member() as m:
            return m.list_directory(path)

    def file_size(self, path: str) -> int:
        with self._member() as m:
            return m.file_size(path)

    def crc32(self, path: str) -> int:
        with self._member() as m:
            return m.crc32(path)


def _probe_sessions(members: list[FtpClient], remote_path: str) -> int:
    """Open ``remote_path`` with one member after another (none busy); close the sessions it opened;
    how many at once the server allowed. A lost reply or a missing file ends the probe at what worked.

    The server's sessions are not reset: another client (a ground station) may hold one. Only the
    first open may reset them, where a lone client would (refused at once: the sessions may be ours,
    left open by a crash); the later opens count the free sessions around whoever holds the rest."""
    opened: list[tuple[FtpClient, int]] = []
    try:
        for i, m in enumerate(members):
            m.reset_on_busy = i == 0
            try:
                with m._operation():
                    session, _size, _ = m._open_ro(remote_path, patient=False)
            except FtpError as exc:
                log.debug("FTP session probe: open %d refused: %s", len(opened) + 1, exc)
                break
            finally:
                m.reset_on_busy = False
            if any(s == session for _, s in opened):
                break  # the server reused a session id: it closed the earlier one (one session)
            opened.append((m, session))
    finally:
        for m, session in opened:
            with m._operation():
                m._terminate(session, attempts=2)
    return len(opened)


# -- helpers ---------------------------------------------------------------------------------------


def _nak_name(error: int | None) -> str:
    return error.name if isinstance(error, NakError) else f"code {error}"


def _raise_nak(reply: FtpPayload, what: str, path: str) -> None:
    error = reply.nak_error
    errno = reply.nak_errno
    message = f"FTP {what} {path!r}: NAK {_nak_name(error)}" + (f" (errno {errno})" if errno is not None else "")
    cls = FtpFileNotFoundError if (error == NakError.FILE_NOT_FOUND or errno == _ENOENT) else FtpNakError
    raise cls(message, opcode=reply.req_opcode, error=int(error or 0), errno=errno)


def _load_resume(part: Path, sidecar: Path, remote_path: str, size: int) -> RangeSet | None:
    """The ranges an interrupted download left, if they belong to this file and are consistent."""
    if not part.exists() or not sidecar.exists():
        return None
    try:
        doc = json.loads(sidecar.read_text())
        if doc.get("version") != _SIDECAR_VERSION or doc.get("remote_path") != remote_path or doc.get("size") != size:
            log.info("FTP %s: resume state %s is for another file or size; starting over", remote_path, sidecar)
            return None
        pairs = [(int(a), int(b)) for a, b in doc["ranges"]]
    except (OSError, ValueError, KeyError, TypeError) as exc:
        log.warning("FTP %s: unreadable resume state %s (%s); starting over", remote_path, sidecar, exc)
        return None
    if any(not 0 <= a < b <= size for a, b in pairs):
        log.warning("FTP %s: resume state %s has ranges outside the file; starting over", remote_path, sidecar)
        return None
    ranges = RangeSet(pairs)
    if part.stat().st_size < ranges.max_end:
        log.warning("FTP %s: %s is shorter than its resume state; starting over", remote_path, part)
        return None
    return ranges


def _discard(part: Path, sidecar: Path) -> None:
    part.unlink(missing_ok=True)
    sidecar.unlink(missing_ok=True)


def _file_crc(fd: int, size: int) -> int:
    crc = 0
    offset = 0
    while offset < size:
        chunk = os.pread(fd, min(1 << 20, size - offset), offset)
        if not chunk:
            break
        crc = mavftp_crc32(chunk, crc)
        offset += len(chunk)
    return crc


def _fsync_dir(path: Path) -> None:
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)
