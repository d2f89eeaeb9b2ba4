"""MAVLink FTP download throughput on loopback: `FtpClient` against `FtpServer` in another process.

    python bench/ftp.py [--size-mb 4] [--runs 3] [--decoder fast|pymavlink] [--rcvbuf BYTES]
    python bench/ftp.py --camera [--photos 4] [--big-photos 2] [--sessions 4]

``--camera``: photos from a slow camera, side by side in one run: the server throttled like MAVSDK's
camera server (one session, whole-file bursts of 239-byte packets, one every ~2.2 ms: see
drivers/sim/ftp_server.py) downloaded by burst on one session (the client before read_mode) and by
pipelined reads (``read_mode="read"``, what ``auto`` picks there); a server paced the same way per
session but giving ``--sessions`` sessions, through `FtpSessionPool`; and the camera's HTTP server
(`http_download`, the same number in parallel). ~350 KB photos and ~5 MB (12 MP) photos; MB/s is
all the photos' bytes over the wall time of fetching them all.

The server (the simulated UAV's camera) runs in a child process with its own pymavlink ``udpout``
connection, streaming bursts as fast as its Python loop can encode them; the client runs here with a
pymavlink ``udpin`` connection and a reader thread. ``--decoder fast`` takes FILE_TRANSFER_PROTOCOL
frames apart with `parse_ftp_frame` (what a daemon should do), ``pymavlink`` decodes every frame with
``recv_match`` (about 20 µs a frame). Loss, when asked for, is applied to both directions with
`LinkFaults`. Each case downloads a fresh random file ``--runs`` times; the rate is the file size over
the whole `FtpClient.download` call (open, bursts, gap reads, CRC check, rename). Medians are shown.
"""

from __future__ import annotations

import argparse
import multiprocessing
import os
import socket
import statistics
import sys
import tempfile
import threading
import time
from collections import deque
from dataclasses import dataclass
from pathlib import Path

from slopemap.drivers.mavlink.ftp_client import DownloadResult, FtpClient
from slopemap.drivers.mavlink.ftp_protocol import MAX_DATA, parse_ftp_frame
from slopemap.drivers.mavlink.mav import mavlink, mavutil
from slopemap.drivers.sim.faults import LinkFaults
from slopemap.drivers.sim.ftp_server import FtpServer

UAV_SYS, UAV_COMP = 1, 100
GCS_SYS, GCS_COMP = 254, 190


def _serve(port: int, size: int, runs: int, loss: float, seed: int, ready, stop, server_kw=None) -> None:
    """Child process: serve ``runs`` random files of ``size`` bytes as /DCIM/b<i>.jpg."""
    import random

    rng = random.Random(seed)
    files = {f"/DCIM/b{i}.jpg": rng.randbytes(size) for i in range(runs)}
    server = FtpServer(files, **(server_kw or {}))
    faults = LinkFaults(loss=loss, seed=seed + 1)
    conn = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=UAV_SYS, source_component=UAV_COMP)
    mav = conn.mav
    pending: deque = deque()
    next_heartbeat = 0.0
    ready.set()
    while not stop.is_set():
        now = time.monotonic()
        if now >= next_heartbeat:
            next_heartbeat = now + 0.5
            mav.heartbeat_send(mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA, 0, 0, 4)
        m = conn.recv_match(type="FILE_TRANSFER_PROTOCOL", blocking=not pending, timeout=0.05)
        if m is not None and m.target_system == UAV_SYS:
            pending.append(iter(server.handle(bytes(m.payload))))
        if not pending:
            for b in faults.flush():
                conn.write(b)
            continue
        for _ in range(16):
            p = next(pending[0], None)
            if p is None:
                pending.popleft()
                if not pending:
                    break
                continue
            pending.rotate(-1)
            for b in faults.apply(mav.file_transfer_protocol_encode(0, GCS_SYS, GCS_COMP, p).pack(mav)):
                conn.write(b)
    conn.close()


class Gcs:
    """Our end: udpin connection, reader thread, `FtpClient`."""

    def __init__(self, port: int, loss: float, seed: int, decoder: str, rcvbuf: int, client=None) -> None:
        self.conn = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=GCS_SYS,
                                               source_component=GCS_COMP)
        if rcvbuf:
            self.conn.port.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, rcvbuf)
        self.rcvbuf = self.conn.port.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF)
        self.faults = LinkFaults(loss=loss, seed=seed)
        self.client = client(self._send) if client else FtpClient(self._send)
        self.heard = threading.Event()
        self._stop = threading.Event()
        target = self._read_fast if decoder == "fast" else self._read_pymavlink
        self._thread = threading.Thread(target=target, daemon=True)
        self._thread.start()

    def _send(self, payload: bytes) -> None:
        frame = self.conn.mav.file_transfer_protocol_encode(0, UAV_SYS, UAV_COMP, payload).pack(self.conn.mav)
        for b in self.faults.apply(frame):
            self.conn.write(b)

    def _read_fast(self) -> None:
        conn, on_payload = self.conn, self.client.on_payload
        while not self._stop.is_set():
            data = conn.recv()
            if not data:
                conn.select(0.05)
                continue
            frame = parse_ftp_frame(data)
            if frame is not None:
                if frame.target_system == GCS_SYS:
                    on_payload(frame.payload)
            elif any(m.get_type() == "HEARTBEAT" for m in conn.mav.parse_buffer(data) or ()):
                self.heard.set()

    def _read_pymavlink(self) -> None:
        conn = self.conn
        while not self._stop.is_set():
            m = conn.recv_match(type=["FILE_TRANSFER_PROTOCOL", "HEARTBEAT"], blocking=True, timeout=0.1)
            if m is None:
                continue
            if m.get_type() == "HEARTBEAT":
                self.heard.set()
            elif m.target_system == GCS_SYS:
                self.client.on_payload(bytes(m.payload))

    def close(self) -> None:
        self._stop.set()
        self._thread.join(2)
        self.conn.close()


@dataclass(frozen=True)
class Case:
    loss: float
    results: list[DownloadResult]

    @property
    def mb_per_s(self) -> float:
        return statistics.median(r.size / 1e6 / r.seconds for r in self.results)

    def median(self, attr: str) -> float:
        return statistics.median(getattr(r, attr) for r in self.results)


def run_case(size: int, runs: int, loss: float, decoder: str, rcvbuf: int, workdir: Path) -> tuple[Case, int]:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    ctx = multiprocessing.get_context("spawn")
    ready, stop = ctx.Event(), ctx.Event()
    gcs = Gcs(port, loss, seed=7, decoder=decoder, rcvbuf=rcvbuf)
    server = ctx.Process(target=_serve, args=(port, size, runs, loss, 11, ready, stop), daemon=True)
    server.start()
    try:
        if not ready.wait(60) or not gcs.heard.wait(10):
            raise SystemExit("the server process did not come up")
        results = []
        for i in range(runs):
            dest = workdir / f"b{i}-{loss}.jpg"
            results.append(gcs.client.download(f"/DCIM/b{i}.jpg", dest, expected_size=size))
            dest.unlink()
        return Case(loss, results), gcs.rcvbuf
    finally:
        stop.set()
        server.join(5)
        if server.is_alive():
            server.kill()
        gcs.close()


@dataclass(frozen=True)
class Strategy:
    name: str
    server_kw: dict
    client: object  # send -> client, or None for HTTP
    parallel: int


def _fetch_ftp(strategy: Strategy, size: int, photos: int, workdir: Path) -> float:
    """Wall seconds to fetch ``photos`` files of ``size`` bytes from a fresh server process."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    ctx = multiprocessing.get_context("spawn")
    ready, stop = ctx.Event(), ctx.Event()
    gcs = Gcs(port, 0.0, seed=7, decoder="fast", rcvbuf=0, client=strategy.client)
    server = ctx.Process(target=_serve, args=(port, size, photos, 0.0, 11, ready, stop, strategy.server_kw),
                         daemon=True)
    server.start()
    try:
        if not ready.wait(60) or not gcs.heard.wait(10):
            raise SystemExit("the server process did not come up")
        return _in_parallel(strategy.parallel, photos, lambda i: gcs.client.download(
            f"/DCIM/b{i}.jpg", workdir / f"b{i}.jpg", expected_size=size))
    finally:
        stop.set()
        server.join(5)
        if server.is_alive():
            server.kill()
        gcs.close()
        for p in workdir.glob("b*.jpg*"):
            p.unlink()


def _fetch_http(parallel: int, size: int, photos: int, workdir: Path) -> float:
    import random

    from slopemap.daemon.photos import http_download
    from slopemap.drivers.sim.http_server import PhotoHttpServer

    rng = random.Random(11)
    files = {f"/DCIM/b{i}.jpg": rng.randbytes(size) for i in range(photos)}
    http = PhotoHttpServer(lambda: files).start()
    cancel = threading.Event()
    try:
        return _in_parallel(parallel, photos, lambda i: http_download(
            http.url(f"/DCIM/b{i}.jpg"), workdir / f"h{i}.jpg", cancel))
    finally:
        http.stop()
        for p in workdir.glob("h*.jpg*"):
            p.unlink()


def _in_parallel(n: int, photos: int, fetch) -> float:
    from concurrent.futures import ThreadPoolExecutor

    t0 = time.monotonic()
    with ThreadPoolExecutor(max(1, n)) as pool:
        list(pool.map(fetch, range(photos)))
    return time.monotonic() - t0


def camera_main(args) -> int:
    from slopemap.drivers.mavlink.ftp_client import FtpSessionPool
    from slopemap.drivers.sim.ftp_server import MAVSDK_BURST_INTERVAL_S

    n = args.sessions
    strategies = [
        Strategy("MAVSDK server, burst, 1 session (before)", {"flavour": "mavsdk"},
                 lambda send: FtpClient(send, read_mode="burst"), 1),
        Strategy("MAVSDK server, pipelined reads, 1 session", {"flavour": "mavsdk"},
                 lambda send: FtpClient(send, read_mode="read"), 1),
        Strategy("MAVSDK server, auto (pool)", {"flavour": "mavsdk"},
                 lambda send: FtpSessionPool(send, sessions=n, read_mode="auto"), n),
        Strategy(f"paced per session, {n} sessions, burst", {"max_sessions": n, "burst_interval_s": MAVSDK_BURST_INTERVAL_S},
                 lambda send: FtpSessionPool(send, sessions=n, read_mode="burst"), n),
        Strategy(f"paced per session, {n} sessions, auto", {"max_sessions": n, "burst_interval_s": MAVSDK_BURST_INTERVAL_S},
                 lambda send: FtpSessionPool(send, sessions=n, read_mode="auto"), n),
        Strategy(f"HTTP, {n} at once", {}, None, n),
    ]
    sizes = [(350_000, args.photos), (5_000_000, args.big_photos)]
    print(f"slow camera on loopback: python {sys.version.split()[0]}, {os.cpu_count()} CPUs, "
          f"load average {os.getloadavg()[0]:.2f}")
    table: dict[str, list[str]] = {}
    with tempfile.TemporaryDirectory(prefix="ftp-cam-") as tmp:
        for size, photos in sizes:
            for st in strategies:
                if st.client is None:
                    seconds = _fetch_http(st.parallel, size, photos, Path(tmp))
                else:
                    seconds = _fetch_ftp(st, size, photos, Path(tmp))
                cell = f"{size * photos / 1e6 / seconds:7.2f} MB/s {seconds:6.1f} s"
                table.setdefault(st.name, []).append(cell)
                print(f"  {size / 1e6:.2f} MB x {photos}: {st.name}: {cell}", flush=True)
    print(f"\n{'strategy':<44} " + " ".join(f"{f'{s / 1e6:.2f} MB x {p}':>22}" for s, p in sizes))
    for name, cells in table.items():
        print(f"{name:<44} " + " ".join(f"{c:>22}" for c in cells))
    return 0


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--camera", action="store_true", help="the slow-camera comparison (see above)")
    ap.add_argument("--photos", type=int, default=8, help="--camera: ~350 KB photos per case")
    ap.add_argument("--big-photos", type=int, default=2, help="--camera: ~5 MB photos per case")
    ap.add_argument("--sessions", type=int, default=4, help="--camera: FTP sessions / HTTP requests at once")
    ap.add_argument("--size-mb", type=float, default=4.0)
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--decoder", choices=("fast", "pymavlink"), default="fast")
    ap.add_argument("--rcvbuf", type=int, default=0,
                    help="SO_RCVBUF for the client socket in bytes (0: the system default)")
    args = ap.parse_args(argv)
    if args.camera:
        return camera_main(args)
    size = int(args.size_mb * 1e6)
    print(f"MAVLink FTP on loopback: {size / 1e6:.1f} MB file, {args.runs} runs, burst packets of "
          f"{MAX_DATA} bytes, decoder={args.decoder}, python {sys.version.split()[0]}, {os.cpu_count()} CPUs")
    with tempfile.TemporaryDirectory(prefix="ftp-bench-") as tmp:
        rows = []
        for loss in (0.0, 0.05):
            case, rcvbuf = run_case(size, args.runs, loss, args.decoder, args.rcvbuf, Path(tmp))
            rows.append(case)
        print(f"client SO_RCVBUF {rcvbuf} bytes")
    print(f"{'loss':>6} {'MB/s':>7} {'s':>6} {'packets':>8} {'dups':>6} {'gap reads':>10} {'retrans':>8} {'bursts':>7}")
    for c in rows:
        print(f"{c.loss:>6.0%} {c.mb_per_s:>7.2f} {c.median('seconds'):>6.2f} {c.median('packets'):>8.0f} "
              f"{c.median('duplicate_packets'):>6.0f} {c.median('gap_reads'):>10.0f} "
              f"{c.median('retransmits'):>8.0f} {c.median('bursts'):>7.0f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
