"""Photos from a slow camera: the simulated server throttled like MAVSDK's camera server (one session,
whole-file bursts of 239-byte packets paced by its burst thread), and the client's answers to it:
pipelined reads chosen by measurement, and several sessions where a server gives them. Real UDP on
127.0.0.1 through the harness of test_mavlink_ftp. Speeds are printed as bench figures, never
asserted: the assertions are about behaviour (which requests were used, how many sessions at once)."""

from __future__ import annotations

import threading

from slopemap.drivers.mavlink.ftp_client import FtpSessionPool
from slopemap.drivers.mavlink.ftp_protocol import Opcode
from slopemap.drivers.sim.ftp_server import FtpServer

from test_mavlink_ftp import Link, links, photo  # noqa: F401  (links is a fixture)

PHOTO = 40_000


def _files(n: int, size: int = PHOTO) -> dict[str, bytes]:
    return {f"/DCIM/IMG_{i:04d}.JPG": photo(size, 100 + i) for i in range(n)}


def test_mavsdk_flavour_has_one_session_displaced_by_the_next_open():
    server = FtpServer(_files(2), flavour="mavsdk", burst_interval_s=0.0)
    from slopemap.drivers.mavlink.ftp_protocol import FtpPayload, encode_path, request
    a = FtpPayload.unpack(list(server.handle(request(1, Opcode.OPEN_FILE_RO, data=encode_path("/DCIM/IMG_0000.JPG"))))[0])
    b = FtpPayload.unpack(list(server.handle(request(3, Opcode.OPEN_FILE_RO, data=encode_path("/DCIM/IMG_0001.JPG"))))[0])
    assert a.opcode == b.opcode == Opcode.ACK and a.session == b.session == 0
    assert server.stats.displaced_sessions == 1 and server.stats.max_open_sessions == 1
    burst = [FtpPayload.unpack(p) for p in server.handle(request(5, Opcode.BURST_READ_FILE, session=0, size=239))]
    assert all(p.opcode == Opcode.ACK for p in burst)  # no EOF NAK: burst_complete on the last packet
    assert burst[-1].burst_complete and not any(p.burst_complete for p in burst[:-1])
    assert sum(len(p.data) for p in burst) == PHOTO


def test_burst_from_a_mavsdk_paced_server_is_slow_and_auto_switches_to_reads(links, tmp_path):
    files = _files(3)
    server = FtpServer(files, flavour="mavsdk")
    link = links(server, read_mode="auto")
    results = []
    for path, data in files.items():
        dest = tmp_path / path.rsplit("/", 1)[1]
        results.append(link.client.download(path, dest))
        assert dest.read_bytes() == data
    burst, read, best = results
    print(f"\nMAVSDK-paced server, {PHOTO} B photos: burst {burst.mb_per_s:.3f} MB/s, "
          f"pipelined reads {read.mb_per_s:.3f} MB/s, then {best.mb_per_s:.3f} MB/s")
    assert burst.bursts >= 1 and read.bursts == 0 and read.gap_reads >= PHOTO // 239
    rates = link.client.server.rates
    assert set(rates) == {"burst", "read"}
    assert best.bursts == (0 if rates["read"] > rates["burst"] else best.bursts)
    assert rates["read"] > rates["burst"]  # the paced burst loses to reads answered at once


def test_pool_uses_several_sessions_where_the_server_gives_them(tmp_path):
    files = _files(8)
    server = FtpServer(files, max_sessions=3, burst_interval_s=0.0005)
    with _PoolLink(server, sessions=4) as pool:
        _download_all(pool, files, tmp_path)
        assert pool.limit == 3
        assert pool.peak_in_use == 3 and server.stats.max_open_sessions == 3
        assert server.stats.displaced_sessions == 0


def test_pool_against_a_one_session_mavsdk_server_downloads_one_at_a_time(tmp_path):
    files = _files(4)
    server = FtpServer(files, flavour="mavsdk", burst_interval_s=0.0)
    with _PoolLink(server, sessions=4) as pool:
        _download_all(pool, files, tmp_path)
        assert pool.limit == 1 and pool.peak_in_use == 1
        # Only the probe's second open displaced a session; no download lost its file to another.
        assert server.stats.displaced_sessions == 1


def _download_all(pool: FtpSessionPool, files: dict[str, bytes], tmp_path) -> None:
    errors: list[BaseException] = []

    def one(path: str) -> None:
        try:
            pool.download(path, tmp_path / path.rsplit("/", 1)[1])
        except BaseException as exc:  # reported below
            errors.append(exc)

    threads = [threading.Thread(target=one, args=(p,)) for p in files]
    for t in threads:
        t.start()
    for t in threads:
        t.join(60)
    assert not errors, errors
    for path, data in files.items():
        assert (tmp_path / path.rsplit("/", 1)[1]).read_bytes() == data


class _PoolLink:
    """A `Link` whose client is swapped for a pool fed by the same reader thread."""

    def __init__(self, server: FtpServer, **pool_kw) -> None:
        self.link = Link(server, make_client=lambda send: FtpSessionPool(send, stall_timeout_s=8.0, **pool_kw))
        self.pool = self.link.client

    def __enter__(self) -> FtpSessionPool:
        return self.pool

    def __exit__(self, *exc) -> None:
        self.link.close()

