"""A real autopilot's telemetry log (.tlog) replayed at the daemon over real UDP on 127.0.0.1.

Each MAVLink frame goes out as its own datagram at its recorded time (compressed by `speed`), from one
socket, exactly as a telemetry radio's bridge would forward it; what the daemon sends back is read and
dropped. Only the frames between `start_s` and `end_s` of log time (from its first frame) are sent."""

import socket
import time
from pathlib import Path

from pymavlink import mavutil


def tlog_frames(path: Path, start_s: float = 0.0, end_s: float = float("inf")) -> list[tuple[float, bytes]]:
    """(log time from the first frame, raw frame) of every decodable frame in the window."""
    conn = mavutil.mavlink_connection(str(path), robust_parsing=True)
    out, first = [], None
    while (msg := conn.recv_match()) is not None:
        if msg.get_type() == "BAD_DATA":
            continue
        first = msg._timestamp if first is None else first
        t = msg._timestamp - first
        if start_s <= t <= end_s:
            out.append((t, bytes(msg.get_msgbuf())))
    conn.close()
    return out


def replay_tlog(frames: list[tuple[float, bytes]], port: int, speed: float = 1.0) -> int:
    """Send `frames` to 127.0.0.1:`port` at their pace / `speed`; the number of datagrams sent."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        sock.setblocking(False)
        t0, log0 = time.monotonic(), frames[0][0] if frames else 0.0
        for t, data in frames:
            wait = t0 + (t - log0) / speed - time.monotonic()
            if wait > 0:
                time.sleep(wait)  # pacing a replay: the clock is the recording's, not a condition to wait on
            sock.sendto(data, ("127.0.0.1", port))
            try:
                while sock.recv(65535):
                    pass
            except BlockingIOError:
                pass
    return len(frames)
