"""MAVLink FTP payloads: the 251 bytes inside FILE_TRANSFER_PROTOCOL, shared by client and server.

Layout (https://mavlink.io/en/services/ftp.html), little-endian::

    0  seq_number u16   reply = request + 1; a burst counts up one per packet
    2  session    u8
    3  opcode     u8    `Opcode`
    4  size       u8    bytes used in data (a request's read length, a reply's data length)
    5  req_opcode u8    in replies: the opcode answered
    6  burst_complete u8
    7  padding    u8
    8  offset     u32   file offset, or directory entry index for ListDirectory
    12 data       239 bytes

A NAK carries its `NakError` in ``data[0]`` (and errno in ``data[1]`` after ``FailErrno``).
This module is pure: bytes in, typed values out, no I/O. The client's per-packet path does not build
`FtpPayload` objects; it unpacks the header with `HEADER` directly because it runs thousands of
times per second. For the same reason `parse_ftp_frame` takes a whole FILE_TRANSFER_PROTOCOL
frame apart in a few microseconds, where pymavlink's generic decoder spends about 20 (it unpacks
the 251 payload bytes into 251 Python ints).
"""

from __future__ import annotations

import struct
import zlib
from dataclasses import dataclass
from enum import IntEnum
from typing import NamedTuple

from ...core.errors import ProtocolError
from .mav import mavlink

PAYLOAD_LEN = 251
HEADER_LEN = 12
MAX_DATA = PAYLOAD_LEN - HEADER_LEN  # 239

HEADER = struct.Struct("<HBBBBBxI")
"""seq, session, opcode, size, req_opcode, burst_complete, (padding), offset."""

_PADDING = bytes(MAX_DATA)


class Opcode(IntEnum):
    NONE = 0
    TERMINATE_SESSION = 1
    RESET_SESSIONS = 2
    LIST_DIRECTORY = 3
    OPEN_FILE_RO = 4
    READ_FILE = 5
    CREATE_FILE = 6
    WRITE_FILE = 7
    REMOVE_FILE = 8
    CREATE_DIRECTORY = 9
    REMOVE_DIRECTORY = 10
    OPEN_FILE_WO = 11
    TRUNCATE_FILE = 12
    RENAME = 13
    CALC_FILE_CRC32 = 14
    BURST_READ_FILE = 15
    ACK = 128
    NAK = 129


class NakError(IntEnum):
    NONE = 0
    FAIL = 1
    FAIL_ERRNO = 2
    INVALID_DATA_SIZE = 3
    INVALID_SESSION = 4
    NO_SESSIONS_AVAILABLE = 5
    EOF = 6
    UNKNOWN_COMMAND = 7
    FILE_EXISTS = 8
    FILE_PROTECTED = 9
    FILE_NOT_FOUND = 10


@dataclass(frozen=True, slots=True)
class FtpPayload:
    """One FTP payload. ``size`` is a field of its own, not ``len(data)``: a ReadFile request says how
    many bytes it wants in ``size`` and sends no data."""

    seq: int
    session: int
    opcode: int
    size: int
    req_opcode: int = 0
    burst_complete: int = 0
    offset: int = 0
    data: bytes = b""

    def pack(self) -> bytes:
        """The 251 payload bytes, data zero-padded (MAVLink 2 trims the trailing zeros on the wire)."""
        if len(self.data) > MAX_DATA:
            raise ProtocolError(f"FTP data of {len(self.data)} bytes exceeds {MAX_DATA}")
        return (
            HEADER.pack(self.seq & 0xFFFF, self.session, self.opcode, self.size, self.req_opcode,
                        self.burst_complete, self.offset)
            + self.data
            + _PADDING[len(self.data):]
        )

    @classmethod
    def unpack(cls, payload: bytes) -> FtpPayload:
        """Decode a payload. Shorter than the header, or shorter than its own ``size`` says, is a
        `ProtocolError` (pymavlink re-extends MAVLink 2's trimmed zeros, so a real one is 251 bytes)."""
        if len(payload) < HEADER_LEN:
            raise ProtocolError(f"FTP payload of {len(payload)} bytes is shorter than its {HEADER_LEN}-byte header")
        seq, session, opcode, size, req_opcode, burst_complete, offset = HEADER.unpack_from(payload)
        if size > MAX_DATA:
            raise ProtocolError(f"FTP payload size field {size} exceeds {MAX_DATA}")
        if len(payload) < HEADER_LEN + size:
            raise ProtocolError(f"FTP payload of {len(payload)} bytes is shorter than its size field {size} needs")
        return cls(seq, session, opcode, size, req_opcode, burst_complete, offset,
                   bytes(payload[HEADER_LEN:HEADER_LEN + size]))

    @property
    def nak_error(self) -> int | None:
        """The error code of a NAK (an `int` when the server sends a code we do not know)."""
        if self.opcode != Opcode.NAK:
            return None
        if not self.data:
            return NakError.NONE
        code = self.data[0]
        return NakError(code) if code in _NAK_VALUES else code

    @property
    def nak_errno(self) -> int | None:
        """errno after ``FailErrno`` (sent as ``data[1]``), else None."""
        if self.opcode == Opcode.NAK and self.data[:1] == bytes([NakError.FAIL_ERRNO]) and len(self.data) > 1:
            return self.data[1]
        return None


_NAK_VALUES = frozenset(int(e) for e in NakError)


def request(seq: int, opcode: Opcode, *, session: int = 0, size: int | None = None, offset: int = 0,
            data: bytes = b"") -> bytes:
    """A packed request; ``size`` defaults to ``len(data)`` (paths are sent without a terminating 0)."""
    return FtpPayload(seq, session, opcode, len(data) if size is None else size, 0, 0, offset, data).pack()


def ack(req: FtpPayload, *, data: bytes = b"", offset: int | None = None, session: int | None = None,
        seq: int | None = None, burst_complete: int = 0) -> bytes:
    """A packed ACK answering ``req``."""
    return FtpPayload((req.seq + 1 if seq is None else seq) & 0xFFFF, req.session if session is None else session,
                      Opcode.ACK, len(data), req.opcode, burst_complete,
                      req.offset if offset is None else offset, data).pack()


def nak(req: FtpPayload, error: NakError, *, errno: int | None = None, offset: int | None = None,
        session: int | None = None, seq: int | None = None, burst_complete: int = 0) -> bytes:
    """A packed NAK answering ``req`` with ``error`` (and errno for ``FailErrno``)."""
    data = bytes([error]) if errno is None else bytes([error, errno])
    return FtpPayload((req.seq + 1 if seq is None else seq) & 0xFFFF, req.session if session is None else session,
                      Opcode.NAK, len(data), req.opcode, burst_complete,
                      req.offset if offset is None else offset, data).pack()


def encode_path(path: str) -> bytes:
    """A remote path as sent in ``data``. Names are bytes on the UAV; surrogateescape lets a name we
    decoded from a listing go back byte-identical."""
    raw = path.encode("utf-8", "surrogateescape")
    if len(raw) > MAX_DATA:
        raise ValueError(f"remote path is {len(raw)} bytes, MAVLink FTP allows {MAX_DATA}: {path!r}")
    return raw


def decode_path(raw: bytes) -> str:
    """A path from a request's data: up to the first 0 byte (some clients send one)."""
    return raw.split(b"\0", 1)[0].decode("utf-8", "surrogateescape")


def mavftp_crc32(data: bytes, crc: int = 0) -> int:
    """The CRC32 MAVLink FTP servers report for CalcFileCRC32 (checked against a real server):
    zlib's CRC-32 without its initial and final inversion. Pass the previous value as ``crc`` to
    continue over a file read in chunks."""
    return zlib.crc32(data, crc ^ 0xFFFFFFFF) ^ 0xFFFFFFFF


@dataclass(frozen=True, slots=True)
class FtpEntry:
    """One directory entry; ``size`` is 0 for directories."""

    name: str
    is_dir: bool
    size: int = 0


def parse_directory_listing(data: bytes) -> tuple[list[FtpEntry], int]:
    """Entries of one ListDirectory ACK, and how many raw entries it held.

    Entries are ``F<name>\\t<size>\\0``, ``D<name>\\0`` or ``S\\0`` (skip: a placeholder some servers
    send for entries they will not describe). A skip is not returned but counts: the next request's
    offset is an entry index, so the count, not ``len(entries)``, advances it.
    """
    entries: list[FtpEntry] = []
    count = 0
    for raw in data.split(b"\0"):
        if not raw:
            continue
        count += 1
        kind, rest = raw[:1], raw[1:]
        if kind == b"F":
            name, sep, size_txt = rest.partition(b"\t")
            try:
                size = int(size_txt) if sep else 0
            except ValueError:
                raise ProtocolError(f"directory entry {raw!r} has a malformed size") from None
            entries.append(FtpEntry(name.decode("utf-8", "surrogateescape"), False, size))
        elif kind == b"D":
            entries.append(FtpEntry(rest.decode("utf-8", "surrogateescape"), True, 0))
        elif kind == b"S":
            pass
        else:
            raise ProtocolError(f"directory entry {raw!r} has unknown kind {kind!r}")
    return entries, count


def format_directory_entry(entry: FtpEntry) -> bytes:
    """One entry as a server sends it, 0-terminated."""
    name = entry.name.encode("utf-8", "surrogateescape")
    if entry.is_dir:
        return b"D" + name + b"\0"
    return b"F" + name + b"\t" + str(entry.size).encode() + b"\0"


# -- fast path for whole MAVLink 2 frames ----------------------------------------------------------

_FTP_MSG_ID = mavlink.MAVLINK_MSG_ID_FILE_TRANSFER_PROTOCOL
_FTP_CRC_EXTRA = bytes([mavlink.MAVLink_file_transfer_protocol_message.crc_extra])
_FTP_BODY_LEN = 3 + PAYLOAD_LEN  # target_network, target_system, target_component, payload
_x25crc = mavlink.x25crc  # pymavlink's CRC-16/MCRF4XX, in C via fastcrc (a pymavlink dependency)


class FtpFrame(NamedTuple):
    sysid: int
    compid: int
    target_system: int
    target_component: int
    payload: bytes
    """The 251 FTP payload bytes (MAVLink 2's trimmed zeros restored)."""


def parse_ftp_frame(frame: bytes) -> FtpFrame | None:
    """The FTP payload of ``frame`` if it is exactly one unsigned MAVLink 2 FILE_TRANSFER_PROTOCOL
    frame with a good CRC, else None (anything else, signed frames included, is left to pymavlink).

    A UDP datagram from pymavlink or an autopilot holds one frame, so a reader can try this first
    on each datagram and hand the rest to ``mav.parse_buffer``."""
    n = len(frame)
    if n < 12 or frame[0] != 0xFD or frame[2] != 0 or frame[7] != _FTP_MSG_ID or frame[8] or frame[9]:
        return None
    plen = frame[1]
    if n != 12 + plen or plen > _FTP_BODY_LEN:
        return None
    if _x25crc(frame[1:10 + plen] + _FTP_CRC_EXTRA).crc != frame[10 + plen] | (frame[11 + plen] << 8):
        return None
    body = frame[10:10 + plen]
    if plen < _FTP_BODY_LEN:
        body += bytes(_FTP_BODY_LEN - plen)
    return FtpFrame(frame[5], frame[6], body[1], body[2], body[3:])
