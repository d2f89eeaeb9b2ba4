"""A MAVLink FTP server for the simulated UAV's camera: read-only files from a mapping.

It answers like the autopilots do (ArduPilot's GCS_FTP was the reference): the reply's seq is the
request's + 1 and a burst counts up one per packet; a burst ends with ``burst_complete`` on its last
data packet, and when it reaches the end of the file with a NAK EOF; a re-sent request (same bytes)
gets the cached reply again instead of being executed twice. Write commands are NAKed
(UnknownCommand): the camera's card is read-only to us.

Two behaviours of real third-party servers are reproduced on request so that the client is tested
against them:

- ``quirk_eof_offset_zero``: the EOF NAK carries offset 0 rather than the offset that hit EOF (this
  is what makes pymavlink's ``cmd_get`` hang on files whose size is a multiple of the burst size);
- ``quirk_foreign_session_after_read``: once a file has been read, replies to session-less commands
  (ListDirectory, CalcFileCRC32, ResetSessions) carry another session id than the request's.

``flavour="mavsdk"`` serves like MAVSDK's ``MavlinkFtpServer`` (src/mavsdk/core/mavlink_ftp_server.cpp,
used by its camera server plugin), the third-party camera server that gave 0.11 MB/s:

- one session: its state is a single ``_session_info`` (one ifstream); OpenFileRO closes whatever
  was open (``_reset()``) and ACKs with session 0, so a second open silently ends the first download;
  a read or burst naming another session than 0 resets too (here: NAK Fail);
- a burst is the whole rest of the file (``burst_complete`` only on the packet that reaches the
  end, no EOF NAK after it), sent by a burst thread, one ``_send_burst_packet`` per loop turn;
- pacing: up to March 2024 the burst was a ``call_every`` work item sending one packet per 10 ms
  (100 packets/s, ~24 kB/s: MAVSDK PR #2250, which replaced it with the unpaced thread); MAVSDK
  PR #3067 ("core: slow down FTP burst") then put a delay back between packets. The figure measured
  with such a camera, 0.11 MB/s, is one 239-byte packet every ~2.2 ms, so ``burst_interval_s``
  defaults to 239 / 0.11e6 s here; the delay's exact value in #3067 was not found in the sources
  searched, only its effect;
- ReadFile is answered at once on the receiving thread and honours the requested size (up to 239):
  pipelined reads are not paced by the burst delay. (In MAVSDK reads and the burst share the file
  position, so a read while a burst runs corrupts the burst; not modelled: our client never mixes.)

For comparison (same searches): ArduPilot's GCS_FTP.cpp keeps a few session slots but one worker
thread runs every request, so a burst (up to 2000 packets, of the requested size, paced only on
UARTs without flow control at 3x the packet's air time) blocks the other sessions; a new session
while the oldest slot was active in the last 3 s gets NoSessionsAvailable, and older ArduPilot
(one fd) NAKs a second OpenFileRO with Fail. PX4's mavlink_ftp.cpp has one session (multiple
sessions were removed in 2015, PX4 PR #2026), streams bursts of ~35 KB as the MAVLink buffer allows,
and always sends 239-byte packets whatever size is asked (PX4-Autopilot #28727, "BurstReadFile ignores requested chunk size").

Transport is not here: `FtpServer.handle` takes one request payload and returns the reply payloads;
for a burst it is a lazy generator so the caller paces (or drops) the packets and keeps taking
requests while it streams. A new request on the burst's session, closing it, or a reset stops it.
"""

from __future__ import annotations

import logging
import random
import struct
import threading
import time
from collections.abc import Callable, Iterable, Iterator, Mapping
from dataclasses import dataclass, field

from ...core.errors import ProtocolError
from ..mavlink.ftp_protocol import (
    HEADER,
    MAX_DATA,
    FtpEntry,
    FtpPayload,
    NakError,
    Opcode,
    ack,
    decode_path,
    format_directory_entry,
    mavftp_crc32,
    nak,
)

log = logging.getLogger(__name__)

FilesSource = Mapping[str, bytes] | Callable[[], Mapping[str, bytes]]

_U32 = struct.Struct("<I")
_PADDING = bytes(MAX_DATA)

FLAVOURS = ("ardupilot", "mavsdk")
MAVSDK_BURST_INTERVAL_S = MAX_DATA / 0.11e6
"""One 239-byte packet every ~2.2 ms: the 0.11 MB/s measured from a MAVSDK camera server."""


@dataclass(slots=True)
class _Session:
    session_id: int
    path: str
    data: bytes
    """Snapshot at open: a file that changes on the card afterwards is still read consistently, and
    its changed CRC (CalcFileCRC32 looks at the current file) shows the client it changed."""
    burst_epoch: int = 0
    """Bumped by any later request on the session; a running burst stops when it differs."""
    open: bool = True


@dataclass(slots=True)
class ServerStats:
    requests: int = 0
    by_opcode: dict[int, int] = field(default_factory=dict)
    resent_replies: int = 0
    burst_packets: int = 0
    naks: int = 0
    max_open_sessions: int = 0
    """The most sessions open at once (a client that downloads several files in parallel)."""
    displaced_sessions: int = 0
    """Sessions closed by another OpenFileRO (the MAVSDK flavour has one session)."""


class FtpServer:
    """Serves ``files`` (absolute paths such as ``/DCIM/IMG_0001.JPG``; directories are implied by the
    paths) over MAVLink FTP. ``files`` may be a callable, asked on every request, for a card that
    fills up during a flight.

    ``burst_packets``: data packets per burst, 0 for the whole rest of the file in one burst.
    ``max_sessions``: open files at once; a client that vanished mid-file (a crash) leaves its session
    open, so the next open gets NoSessionsAvailable until it resets sessions, as on PX4.
    ``rng_seed``: session ids are drawn at random so that no client may assume 0.
    ``burst_interval_s``: the burst generator waits this long between packets (its caller blocks in
    ``next``), as a server that paces its burst thread; reads are not paced.
    ``flavour``: ``"ardupilot"`` (the default behaviour above) or ``"mavsdk"`` (see the module
    docstring: one session displaced by the next open, session id 0, paced whole-file bursts).
    `handle` is thread-safe.
    """

    def __init__(self, files: FilesSource, *, quirk_eof_offset_zero: bool = False,
                 quirk_foreign_session_after_read: bool = False, burst_packets: int = 0,
                 rng_seed: int = 0, max_sessions: int = 1, burst_interval_s: float | None = None,
                 flavour: str = "ardupilot") -> None:
        if burst_packets < 0:
            raise ValueError(f"burst_packets must be >= 0, got {burst_packets}")
        if max_sessions < 1:
            raise ValueError(f"max_sessions must be >= 1, got {max_sessions}")
        if flavour not in FLAVOURS:
            raise ValueError(f"flavour {flavour!r}: expected one of {', '.join(FLAVOURS)}")
        self.flavour = flavour
        self.mavsdk = flavour == "mavsdk"
        if burst_interval_s is None:
            burst_interval_s = MAVSDK_BURST_INTERVAL_S if self.mavsdk else 0.0
        if burst_interval_s < 0:
            raise ValueError(f"burst_interval_s must be >= 0, got {burst_interval_s}")
        self.burst_interval_s = burst_interval_s
        if self.mavsdk:
            burst_packets, max_sessions = 0, 1
        self._files = files
        self.quirk_eof_offset_zero = quirk_eof_offset_zero
        self.quirk_foreign_session_after_read = quirk_foreign_session_after_read
        self.burst_packets = burst_packets
        self.max_sessions = max_sessions
        self._rng = random.Random(rng_seed)
        self._lock = threading.Lock()
        self._sessions: dict[int, _Session] = {}
        self._last_read_session: int | None = None
        self._last_request: bytes | None = None
        self._last_replies: list[bytes] = []
        self.stats = ServerStats()

    # -- dispatch -------------------------------------------------------------------------------

    def handle(self, payload: bytes) -> Iterable[bytes]:
        """Reply payloads for one request payload (a generator for BurstReadFile)."""
        try:
            req = FtpPayload.unpack(bytes(payload))
        except ProtocolError as exc:
            log.debug("ignoring malformed FTP request: %s", exc)
            return []
        if req.opcode in (Opcode.ACK, Opcode.NAK):
            return []  # not a request (our own reply echoed back, or a peer confused)
        with self._lock:
            self.stats.requests += 1
            self.stats.by_opcode[req.opcode] = self.stats.by_opcode.get(req.opcode, 0) + 1
            raw = bytes(payload)
            if raw == self._last_request and req.opcode != Opcode.BURST_READ_FILE:
                # A retransmission whose reply was lost: answer it again rather than executing it
                # twice (a second OpenFileRO would otherwise find the first one's session busy).
                self.stats.resent_replies += 1
                return list(self._last_replies)
            session = self._sessions.get(req.session)
            if session is not None:
                session.burst_epoch += 1
            if req.opcode == Opcode.BURST_READ_FILE:
                self._last_request, self._last_replies = None, []
                return self._burst(req, session)
            replies = self._dispatch(req, session)
            self.stats.naks += sum(1 for r in replies if r[3] == Opcode.NAK)
            self._last_request, self._last_replies = raw, replies
            return replies

    def _dispatch(self, req: FtpPayload, session: _Session | None) -> list[bytes]:
        op = req.opcode
        if op == Opcode.NONE:
            return [ack(req)]
        if op == Opcode.RESET_SESSIONS:
            for s in self._sessions.values():
                s.open = False
            self._sessions.clear()
            return [ack(req, session=self._reply_session(req))]
        if op == Opcode.TERMINATE_SESSION:
            if session is None:
                return [nak(req, NakError.INVALID_SESSION)]
            session.open = False
            del self._sessions[req.session]
            return [ack(req)]
        if op == Opcode.LIST_DIRECTORY:
            return [self._list(req)]
        if op == Opcode.OPEN_FILE_RO:
            return [self._open(req)]
        if op == Opcode.READ_FILE:
            return [self._read(req, session)]
        if op == Opcode.CALC_FILE_CRC32:
            data = self._snapshot().get(_normalise(decode_path(req.data)))
            if data is None:
                return [nak(req, NakError.FILE_NOT_FOUND, session=self._reply_session(req))]
            return [ack(req, data=_U32.pack(mavftp_crc32(data)), offset=0, session=self._reply_session(req))]
        return [nak(req, NakError.UNKNOWN_COMMAND)]

    # -- commands -------------------------------------------------------------------------------

    def _snapshot(self) -> Mapping[str, bytes]:
        return self._files() if callable(self._files) else self._files

    def _reply_session(self, req: FtpPayload) -> int:
        """The session id a reply to a session-less command carries (the quirk answers with another)."""
        if self.quirk_foreign_session_after_read and self._last_read_session is not None:
            other = self._last_read_session
            if other == req.session:
                other = (other + 1 + self._rng.randrange(254)) % 256
            return other
        return req.session

    def _list(self, req: FtpPayload) -> bytes:
        path = _normalise(decode_path(req.data))
        entries = _directory(self._snapshot(), path)
        if entries is None:
            return nak(req, NakError.FILE_NOT_FOUND, session=self._reply_session(req))
        if req.offset >= len(entries):
            return nak(req, NakError.EOF, session=self._reply_session(req))
        out = bytearray()
        for entry in entries[req.offset:]:
            raw = format_directory_entry(entry)
            if len(out) + len(raw) > MAX_DATA:
                break
            out += raw
        if not out:  # a single name too long for a packet: skip it, it still counts as an entry
            out = bytearray(b"S\0")
        return ack(req, data=bytes(out), session=self._reply_session(req))

    def _open(self, req: FtpPayload) -> bytes:
        path = _normalise(decode_path(req.data))
        data = self._snapshot().get(path)
        if data is None:
            return nak(req, NakError.FILE_NOT_FOUND)
        if self.mavsdk:
            # MAVSDK: one ifstream; a new open closes the old file (whoever was reading it).
            self.stats.displaced_sessions += len(self._sessions)
            for s in self._sessions.values():
                s.open = False
            self._sessions.clear()
        if len(self._sessions) >= self.max_sessions:
            return nak(req, NakError.NO_SESSIONS_AVAILABLE)
        free = [i for i in range(256) if i not in self._sessions]
        sid = 0 if self.mavsdk else self._rng.choice(free)
        self._sessions[sid] = _Session(sid, path, bytes(data))
        self.stats.max_open_sessions = max(self.stats.max_open_sessions, len(self._sessions))
        return ack(req, data=_U32.pack(len(data)), offset=0, session=sid)

    def _read(self, req: FtpPayload, session: _Session | None) -> bytes:
        if session is None:
            return nak(req, NakError.FAIL if self.mavsdk else NakError.INVALID_SESSION)
        self._last_read_session = session.session_id
        data = session.data
        if req.offset >= len(data):
            return nak(req, NakError.EOF, offset=0 if self.quirk_eof_offset_zero else req.offset)
        return ack(req, data=data[req.offset:req.offset + min(req.size or MAX_DATA, MAX_DATA)])

    def _burst(self, req: FtpPayload, session: _Session | None) -> Iterator[bytes]:
        """Stream from ``req.offset``: ``burst_packets`` packets (0: to the end), then NAK EOF if the
        end was reached. Built lazily; stops when the session sees another request or closes."""
        if session is None:
            self.stats.naks += 1
            return iter([nak(req, NakError.FAIL if self.mavsdk else NakError.INVALID_SESSION)])
        self._last_read_session = session.session_id
        return self._burst_packets(req, session, session.burst_epoch)

    def _burst_packets(self, req: FtpPayload, session: _Session, epoch: int) -> Iterator[bytes]:
        data = session.data
        chunk = min(req.size or MAX_DATA, MAX_DATA)
        limit = self.burst_packets
        header = HEADER.pack
        offset = req.offset
        seq = req.seq + 1
        sent = 0
        total = len(data)
        sid = session.session_id
        interval = self.burst_interval_s
        due = time.monotonic()
        while offset < total:
            if interval:
                # The server's own pace (a burst thread's delay), not the link's: the pump waits.
                due += interval
                pause = due - time.monotonic()
                if pause > 0:
                    time.sleep(pause)
                else:
                    due = time.monotonic()
            if session.burst_epoch != epoch or not session.open:
                return
            piece = data[offset:offset + chunk]
            sent += 1
            # As ArduPilot: burst_complete on a short packet or the burst's last; a file that ends on
            # a full packet gets it only on the NAK EOF that follows.
            last = len(piece) < chunk or (limit and sent >= limit)
            if self.mavsdk:
                last = offset + len(piece) >= total
            # Hand-packed (not FtpPayload.pack): this is the simulated UAV's hot loop.
            yield header(seq & 0xFFFF, sid, Opcode.ACK, len(piece), Opcode.BURST_READ_FILE,
                         1 if last else 0, offset) + piece + _PADDING[len(piece):]
            self.stats.burst_packets += 1
            seq += 1
            offset += len(piece)
            if limit and sent >= limit and offset < total:
                return
        if session.burst_epoch != epoch or not session.open or self.mavsdk:
            return  # MAVSDK ends a burst with burst_complete on its last data packet, no EOF NAK
        self.stats.naks += 1
        yield nak(req, NakError.EOF, seq=seq, burst_complete=1,
                  offset=0 if self.quirk_eof_offset_zero else offset)


def _normalise(path: str) -> str:
    """Absolute, no trailing slash (``/`` stays ``/``)."""
    path = "/" + path.strip("/")
    return path


def _directory(files: Mapping[str, bytes], path: str) -> list[FtpEntry] | None:
    """Entries directly under ``path`` (sorted, directories first), or None if it is no directory."""
    prefix = "/" if path == "/" else path + "/"
    dirs: set[str] = set()
    found: dict[str, int] = {}
    exists = path == "/"
    for name, data in files.items():
        full = _normalise(name)
        if not full.startswith(prefix):
            continue
        exists = True
        rest = full[len(prefix):]
        head, sep, _ = rest.partition("/")
        if sep:
            dirs.add(head)
        else:
            found[head] = len(data)
    if not exists:
        return None
    return [FtpEntry(d, True) for d in sorted(dirs)] + [FtpEntry(n, False, s) for n, s in sorted(found.items())]
