"""A MAVLink link to the UAV: one reader thread, a GCS heartbeat, stream-rate requests, clock sync.

Works with any pymavlink URL (``udpin:0.0.0.0:14550``, ``udpout:host:port``, ``tcp:host:port``,
``/dev/ttyUSB0,57600``). Every frame that arrives is handed out raw (the exact wire bytes, corrupt
ones included) before it is interpreted, so a decoding bug never loses what was received.
Vehicle and autopilot type are not filtered on: some autopilots say GENERIC. A listening UDP
socket (``udpin:``, ``udp:``) is bound without SO_REUSEADDR (`ExclusiveUdpIn`): a second listener on
the port is refused with EADDRINUSE instead of silently taking every datagram.
"""

from __future__ import annotations

import errno
import logging
import select
import socket
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from typing import Callable

from .ftp_protocol import parse_ftp_frame
from .mav import mavlink, mavutil
from .telemetry import Heartbeat

log = logging.getLogger(__name__)

MessageCallback = Callable[[object, int], None]
RawCallback = Callable[[bytes, int], None]
EventCallback = Callable[[str, str, dict], None]
FtpCallback = Callable[[int, int, int, bytes], None]
"""(source system, source component, target system, 251-byte FTP payload)"""


def _bad_bytes(msg) -> bytes:
    return bytes(msg.data) if isinstance(msg.data, (bytes, bytearray)) else bytes(bytearray(msg.data))

UTC_OFFSET_SAMPLES = 10
"""SYSTEM_TIME samples (1 Hz) the host-clock offset is estimated from."""

DEFAULT_STREAM_RATES_HZ = {
    "GLOBAL_POSITION_INT": 5.0, "ATTITUDE": 5.0, "GPS_RAW_INT": 2.0, "EXTENDED_SYS_STATE": 1.0,
    "SYS_STATUS": 1.0, "BATTERY_STATUS": 1.0, "SYSTEM_TIME": 1.0,
}


def parse_url(url: str) -> tuple[str, dict]:
    """pymavlink's device string and options from our URL (serial as ``DEVICE,BAUD``)."""
    if url.startswith(("udpin:", "udpout:", "udp:", "tcp:", "tcpin:", "udpbcast:")):
        return url, {}
    if "," in url:
        dev, baud = url.rsplit(",", 1)
        if not baud.isdigit():
            raise ValueError(f"serial MAVLink URL {url!r}: baud {baud!r} is not a number")
        return dev, {"baud": int(baud)}
    if url.startswith("/dev/"):
        return url, {"baud": 57600}
    raise ValueError(f"MAVLink URL {url!r}: expected udpin:HOST:PORT, udpout:HOST:PORT, tcp:HOST:PORT "
                     "or /dev/DEVICE,BAUD")


def bind_udp_exclusive(host: str, port: int) -> socket.socket:
    """A UDP socket bound to (host, port) *without* SO_REUSEADDR, so a second bind of the port (a
    second daemon, or anything else listening for the UAV) fails loudly instead of silently taking
    every datagram from the first."""
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        sock.bind((host, port))
    except OSError as e:
        sock.close()
        if e.errno == errno.EADDRINUSE:
            raise OSError(errno.EADDRINUSE, f"UDP port {port} on {host or '0.0.0.0'} is already in use (another "
                                            "slopemap, or another program listening for this UAV?)") from e
        raise
    return sock


class ExclusiveUdpIn(mavutil.mavudp):
    """pymavlink's ``udpin:`` connection on a socket bound without SO_REUSEADDR.

    pymavlink sets SO_REUSEADDR before it binds a ``udpin:`` socket. On Linux that lets a second
    socket bind the same port, and the kernel then delivers every datagram to the newest one: the
    first program goes deaf with no error. Here the socket is bound first (`bind_udp_exclusive`) and
    handed to pymavlink's own class, built as an unbound ``udpout`` and turned into a server, so its
    behaviour (replies go to every client heard from) is unchanged."""

    def __init__(self, address: str, **kwargs):
        host, sep, port = address.rpartition(":")
        if not sep or not port.isdigit():
            raise ValueError(f"UDP address {address!r}: expected HOST:PORT")
        sock = bind_udp_exclusive(host, int(port))
        try:
            super().__init__(address, input=False, **kwargs)
        except BaseException:
            sock.close()
            raise
        self.port.close()
        sock.setblocking(False)
        self.port, self.fd, self.udp_server = sock, sock.fileno(), True


def open_connection(device: str, **kwargs):
    """pymavlink's connection for `device`, listening UDP sockets opened exclusively (`ExclusiveUdpIn`)."""
    for scheme in ("udpin:", "udp:"):  # pymavlink's ``udp:`` listens too
        if device.startswith(scheme):
            kwargs.pop("baud", None)
            return ExclusiveUdpIn(device[len(scheme):], **kwargs)
    return mavutil.mavlink_connection(device, **kwargs)


@dataclass(frozen=True)
class DatagramContents:
    ftp: object | None
    """The FTP frame when the datagram is exactly one (the fast path), else None."""
    messages: list
    """pymavlink messages decoded from it (BAD_DATA entries for bytes that are not frames)."""
    cut_bytes: int
    """Bytes of a frame cut off at the end of the datagram."""


def decode_datagram(data: bytes) -> DatagramContents:
    """Everything in one UDP datagram, parsed on its own with a fresh parser (2.5 µs to make).

    Never raises for bad input: corrupt bytes come back as BAD_DATA messages or `cut_bytes`."""
    ftp = parse_ftp_frame(data)
    if ftp is not None:
        return DatagramContents(ftp, [], 0)
    parser = mavlink.MAVLink(None)
    parser.robust_parsing = True
    messages = list(parser.parse_buffer(data) or ())
    return DatagramContents(None, messages, parser.buf_len())


@dataclass
class UavClock:
    """Maps the UAV's clocks onto host time (ns since the Unix epoch).

    TIMESYNC gives the offset of the autopilot's timesync clock; SYSTEM_TIME ties its boot clock to
    UTC. The estimate with the smallest round trip wins, because its midpoint is the least wrong.
    """

    timesync_offset_ns: int | None = None
    timesync_rtt_ns: int | None = None
    boot_epoch_host_ns: int | None = None
    """Host time at which the autopilot's time_boot_ms was zero."""
    utc_offsets_ns: deque = field(default_factory=lambda: deque(maxlen=UTC_OFFSET_SAMPLES))
    """The last SYSTEM_TIME samples of UAV UTC minus host UTC at receipt."""

    def on_timesync_reply(self, tc1_ns: int, ts1_ns: int, now_ns: int) -> None:
        rtt = now_ns - ts1_ns
        if rtt < 0:
            return
        if self.timesync_rtt_ns is None or rtt <= self.timesync_rtt_ns * 1.5:
            self.timesync_offset_ns = tc1_ns - (ts1_ns + now_ns) // 2
            self.timesync_rtt_ns = rtt if self.timesync_rtt_ns is None else min(rtt, self.timesync_rtt_ns)

    @property
    def utc_offset_ns(self) -> int | None:
        """The autopilot's UTC (GPS time) minus the host's, None before a SYSTEM_TIME with a GPS time.

        Each sample is low by its link latency, so the largest of the recent ones is the best; only
        recent ones, so a step of the host clock shows within `UTC_OFFSET_SAMPLES` messages."""
        return max(self.utc_offsets_ns) if self.utc_offsets_ns else None

    def on_system_time(self, time_unix_usec: int, time_boot_ms: int, now_ns: int) -> None:
        if time_unix_usec:
            self.utc_offsets_ns.append(time_unix_usec * 1000 - now_ns)
        epoch = now_ns - time_boot_ms * 1_000_000
        # The smallest epoch corresponds to the least-delayed message.
        self.boot_epoch_host_ns = epoch if self.boot_epoch_host_ns is None else min(self.boot_epoch_host_ns, epoch)

    def boot_ms_to_host_ns(self, time_boot_ms: int) -> int | None:
        return None if self.boot_epoch_host_ns is None else self.boot_epoch_host_ns + time_boot_ms * 1_000_000


@dataclass
class LinkStats:
    messages: int = 0
    bad_data: int = 0
    bytes: int = 0
    sent: int = 0
    send_errors: int = 0
    by_type: dict[str, int] = field(default_factory=dict)
    last_message_monotonic: float = 0.0
    last_loop_monotonic: float = 0.0


class MavlinkLink:
    """Owns one pymavlink connection. Callbacks run on the reader thread; `send_*` is thread-safe."""

    def __init__(self, url: str, *, system_id: int = 254, component_id: int = 190,
                 on_message: MessageCallback, on_raw: RawCallback, on_event: EventCallback,
                 on_ftp: FtpCallback | None = None, stream_rates_hz: dict[str, float] | None = None, heartbeat_interval_s: float = 1.0,
                 timesync_interval_s: float = 5.0, link_timeout_s: float = 3.0):
        self.url = url
        self.device, self._opts = parse_url(url)
        self.system_id = system_id
        self.component_id = component_id
        self._on_message = on_message
        self._on_raw = on_raw
        self._on_event = on_event
        self._on_ftp = on_ftp
        self.stream_rates_hz = DEFAULT_STREAM_RATES_HZ if stream_rates_hz is None else stream_rates_hz
        self.heartbeat_interval_s = heartbeat_interval_s
        self.timesync_interval_s = timesync_interval_s
        self.link_timeout_s = link_timeout_s
        self.clock = UavClock()
        self.stats = LinkStats()
        self.target_system: int | None = None
        self.autopilot_component: int | None = None
        self.last_autopilot_heartbeat_monotonic = 0.0
        self.link_up = False
        self._conn = None
        self._send_lock = threading.Lock()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="mavlink-reader", daemon=True)
        self._next_heartbeat = 0.0
        self._next_timesync = 0.0

    # -- lifecycle ------------------------------------------------------------------------------
    def open(self) -> None:
        """Open the connection now, so a bad URL or a busy port fails at start-up, loudly."""
        self._conn = open_connection(self.device, source_system=self.system_id,
                                     source_component=self.component_id, **self._opts)
        self._conn.mav.robust_parsing = True
        sock = getattr(self._conn, "port", None)
        if isinstance(sock, socket.socket) and sock.type == socket.SOCK_DGRAM:
            # A photo download arrives as bursts of thousands of datagrams; a big receive buffer rides
            # out moments when Python is busy elsewhere instead of dropping packets to re-request.
            try:
                sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4 << 20)
            except OSError:
                pass

    def start(self) -> None:
        if self._conn is None:
            self.open()
        self._thread.start()

    def stop(self, timeout: float = 2.0) -> None:
        self._stop.set()
        self._thread.join(timeout)
        if self._conn is not None:
            try:
                self._conn.close()
            except Exception:
                pass

    @property
    def alive(self) -> bool:
        return self._thread.is_alive()

    # -- sending ----------------------------------------------------------------------------------
    def send(self, msg) -> bool:
        """Send a pymavlink message object; False (and counted) when the link cannot take it."""
        with self._send_lock:
            try:
                self._conn.mav.send(msg)
                self.stats.sent += 1
                return True
            except (OSError, ValueError) as e:
                self.stats.send_errors += 1
                log.debug("MAVLink send failed: %s", e)
                return False

    def send_command_long(self, target_system: int, target_component: int, command: int, *params: float) -> bool:
        p = list(params) + [0.0] * (7 - len(params))
        return self.send(mavlink.MAVLink_command_long_message(target_system, target_component, command, 0, *p))

    def request_message(self, target_system: int, target_component: int, msg_id: int, param2: float = 0) -> bool:
        return self.send_command_long(target_system, target_component, mavlink.MAV_CMD_REQUEST_MESSAGE,
                                      float(msg_id), float(param2))

    def send_ftp(self, target_system: int, target_component: int, payload: bytes) -> bool:
        return self.send(mavlink.MAVLink_file_transfer_protocol_message(0, target_system, target_component,
                                                                        list(payload)))

    def _send_heartbeat(self) -> None:
        self.send(mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0,
                                                    mavlink.MAV_STATE_ACTIVE, 3))

    def request_streams(self) -> None:
        if self.target_system is None:
            return
        comp = self.autopilot_component or 1
        for name, hz in self.stream_rates_hz.items():
            msg_id = getattr(mavlink, f"MAVLINK_MSG_ID_{name}")
            interval_us = -1 if hz <= 0 else 1e6 / hz
            self.send_command_long(self.target_system, comp, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL,
                                   float(msg_id), float(interval_us))

    # -- reading ----------------------------------------------------------------------------------
    def _run(self) -> None:
        conn = self._conn
        sock = getattr(conn, "port", None)
        datagrams = isinstance(sock, socket.socket) and sock.type == socket.SOCK_DGRAM
        while not self._stop.is_set():
            now = time.monotonic()
            self.stats.last_loop_monotonic = now
            self._periodic(now)
            try:
                if datagrams:
                    self._read_datagrams(conn, sock)
                    continue
                msg = conn.recv_match(blocking=True, timeout=0.05)
            except Exception as e:  # a serial device unplugged, a socket error: report, wait, go on
                self._on_event("warning", "mavlink.read_error", {"url": self.url, "reason": str(e)})
                self._stop.wait(0.5)
                continue
            if msg is None:
                continue
            t = time.time_ns()
            try:
                raw = bytes(msg.get_msgbuf()) if msg.get_type() != "BAD_DATA" else _bad_bytes(msg)
                self._on_raw(raw, t)
                self._handle(msg, t, len(raw))
            except Exception:
                log.exception("MAVLink message handling failed; reading goes on")

    def _read_datagrams(self, conn, sock: socket.socket) -> None:
        """UDP: each datagram is parsed on its own, with a fresh parser.

        A datagram holds whole frames. Parsing datagrams as one stream (as pymavlink does) lets a
        truncated frame at the end of one swallow the frames of the next; here its bytes are simply
        counted as bad. Photo-download frames, thousands a second, take a fast path that skips
        pymavlink's generic decoder (a tenth of the cost), keeping the client, not the reader, the pace.
        """
        if not select.select([sock], [], [], 0.05)[0]:
            return
        for _ in range(512):  # drain what is queued, but come back for the periodic work
            data = conn.recv()
            if not data:
                return
            data = bytes(data)
            t = time.time_ns()
            self._on_raw(data, t)
            self.stats.bytes += len(data)
            try:
                contents = decode_datagram(data)
                if contents.ftp is not None:
                    ftp = contents.ftp
                    self._count("FILE_TRANSFER_PROTOCOL")
                    if self._on_ftp is not None:
                        self._on_ftp(ftp.sysid, ftp.compid, ftp.target_system, ftp.payload)
                for msg in contents.messages:
                    self._handle(msg, t, 0)
                if contents.cut_bytes:
                    self.stats.bad_data += 1
            except Exception:
                log.exception("MAVLink datagram handling failed; reading goes on")

    def _periodic(self, now: float) -> None:
        if now >= self._next_heartbeat:
            self._next_heartbeat = now + self.heartbeat_interval_s
            self._send_heartbeat()
        if self.link_up and now - self.last_autopilot_heartbeat_monotonic > self.link_timeout_s:
            self.link_up = False
            self._on_event("warning", "uav.link_lost", {"system_id": self.target_system,
                                                         "silent_s": round(now - self.last_autopilot_heartbeat_monotonic, 2)})
        if self.link_up and now >= self._next_timesync:
            self._next_timesync = now + self.timesync_interval_s
            self.send(mavlink.MAVLink_timesync_message(0, time.time_ns()))

    def _count(self, kind: str) -> None:
        st = self.stats
        st.messages += 1
        st.by_type[kind] = st.by_type.get(kind, 0) + 1
        st.last_message_monotonic = time.monotonic()

    def _handle(self, msg, t_ns: int, raw_len: int) -> None:
        """One decoded message (its raw bytes were already handed out, `raw_len` of them when counted here)."""
        kind = msg.get_type()
        self.stats.bytes += raw_len
        if kind == "BAD_DATA":
            self.stats.bad_data += 1
            return
        self._count(kind)
        if kind == "FILE_TRANSFER_PROTOCOL":
            if self._on_ftp is not None:
                self._on_ftp(msg.get_srcSystem(), msg.get_srcComponent(), msg.target_system, bytes(msg.payload))
            return
        if kind == "HEARTBEAT":
            self._on_heartbeat(msg)
        elif kind == "TIMESYNC" and msg.tc1 != 0 and msg.get_srcSystem() == self.target_system:
            self.clock.on_timesync_reply(msg.tc1, msg.ts1, t_ns)
        elif kind == "SYSTEM_TIME" and msg.get_srcSystem() == self.target_system:
            self.clock.on_system_time(msg.time_unix_usec, msg.time_boot_ms, t_ns)
        self._on_message(msg, t_ns)

    def _on_heartbeat(self, msg) -> None:
        hb = Heartbeat(msg.get_srcSystem(), msg.get_srcComponent(), msg.type, msg.autopilot, msg.base_mode,
                       msg.custom_mode, msg.system_status)
        if not hb.is_autopilot or hb.system_id == self.system_id:
            return
        if self.target_system is None:
            self.target_system = hb.system_id
            self.autopilot_component = hb.component_id
            self._on_event("info", "uav.discovered", {"system_id": hb.system_id, "component_id": hb.component_id,
                                                       "type": hb.type, "autopilot": hb.autopilot})
        if hb.system_id != self.target_system:
            return
        self.last_autopilot_heartbeat_monotonic = time.monotonic()
        if not self.link_up:
            self.link_up = True
            self._on_event("info", "uav.link_up", {"system_id": hb.system_id, "armed": hb.armed})
            self.request_streams()
            self._next_timesync = 0.0
