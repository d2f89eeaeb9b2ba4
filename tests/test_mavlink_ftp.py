"""MAVLink FTP: the payload codec, and the client against the simulated server over real UDP sockets
on 127.0.0.1 with pymavlink connections, through injected link faults."""

from __future__ import annotations

import json
import multiprocessing
import random
import socket
import struct
import threading
import time
import zlib
from collections import deque
from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from slopemap.core.errors import ProtocolError
from slopemap.drivers.mavlink.ftp_client import (
    FtpCancelledError,
    FtpClient,
    FtpCrcMismatchError,
    FtpFileNotFoundError,
    FtpSizeMismatchError,
    FtpTimeoutError,
    RangeSet,
)
from slopemap.drivers.mavlink.ftp_protocol import (
    MAX_DATA,
    FtpEntry,
    FtpPayload,
    NakError,
    Opcode,
    format_directory_entry,
    mavftp_crc32,
    parse_directory_listing,
    parse_ftp_frame,
    request,
)
from slopemap.drivers.mavlink.mav import mavlink, mavutil
from slopemap.drivers.sim.faults import LinkFaults
from slopemap.drivers.sim.ftp_server import FtpServer

from harness.net import free_udp_port

UAV_SYS, UAV_COMP = 1, 100
RCVBUF = 4 * 1024 * 1024
GCS_SYS, GCS_COMP = 254, 190


# -- harness: the two ends of a UDP link ------------------------------------------------------------


class UavEnd:
    """The simulated UAV's side: a pymavlink ``udpout`` connection and a pump thread that feeds
    FILE_TRANSFER_PROTOCOL requests to the server and streams its replies through ``faults``, taking
    new requests between burst packets. ``rate_pps`` paces the replies (the
    server sets the pace); heartbeats let the GCS's ``udpin`` learn our address."""

    def __init__(self, server: FtpServer, port: int, faults: LinkFaults | None = None, *,
                 rate_pps: float = 0.0) -> None:
        self.server = server
        self.faults = faults or LinkFaults()
        self.rate_pps = rate_pps
        self.conn = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=UAV_SYS,
                                               source_component=UAV_COMP)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="uav-ftp", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        conn, mav = self.conn, self.conn.mav
        pending: deque = deque()
        next_heartbeat = 0.0
        interval = 1.0 / self.rate_pps if self.rate_pps else 0.0
        next_send = time.monotonic()
        while not self._stop.is_set():
            now = time.monotonic()
            if now >= next_heartbeat:
                next_heartbeat = now + 0.5
                mav.heartbeat_send(mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA, 0, 0, 4)
            m = conn.recv_match(type="FILE_TRANSFER_PROTOCOL", blocking=not pending, timeout=0.05)
            if m is not None and m.target_system == UAV_SYS:
                pending.append(iter(self.server.handle(bytes(m.payload))))
            if not pending:
                for b in self.faults.flush():
                    conn.write(b)
                continue
            for _ in range(1 if interval else 16):
                # Round-robin over the replies in progress: a command's ACK is not held up behind
                # a burst that is still streaming (to a client that may be gone).
                p = next(pending[0], None)
                if p is None:
                    pending.popleft()
                    if not pending:
                        break
                    continue
                pending.rotate(-1)
                frame = mav.file_transfer_protocol_encode(0, GCS_SYS, GCS_COMP, p).pack(mav)
                for b in self.faults.apply(frame):
                    conn.write(b)
            if not interval:
                time.sleep(0)  # let the GCS reader (same process, same GIL) drain its socket
            else:
                next_send += interval
                delay = next_send - time.monotonic()
                if delay > 0:
                    time.sleep(delay)
                else:
                    next_send = time.monotonic()

    def close(self) -> None:
        self._stop.set()
        self._thread.join(2)
        self.conn.close()


class GcsEnd:
    """Our side: a pymavlink ``udpin`` connection, an `FtpClient`, and the reader thread that hands
    it FTP payloads. ``fast=True`` takes FTP frames apart with `parse_ftp_frame` and leaves the rest
    to pymavlink; ``fast=False`` decodes everything with pymavlink's ``recv_match``."""

    def __init__(self, port: int, faults: LinkFaults | None = None, *, fast: bool = True,
                 make_client=None, **client_kw) -> None:
        self.faults = faults or LinkFaults()
        self.conn = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=GCS_SYS,
                                               source_component=GCS_COMP)
        # Room for a burst while the reader waits for the GIL (the kernel caps it at rmem_max).
        self.conn.port.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, RCVBUF)
        client_kw.setdefault("stall_timeout_s", 8.0)
        self.client = make_client(self._send) if make_client else FtpClient(self._send, **client_kw)
        self._send_lock = threading.Lock()
        self._stop = threading.Event()
        self._heard = threading.Event()
        self._thread = threading.Thread(target=self._run_fast if fast else self._run_pymavlink,
                                        name="gcs-reader", daemon=True)
        self._thread.start()

    def wait_for_uav(self) -> GcsEnd:
        assert self._heard.wait(5), "no heartbeat from the simulated UAV"
        return self

    def _send(self, payload: bytes) -> None:
        with self._send_lock:
            frame = self.conn.mav.file_transfer_protocol_encode(0, UAV_SYS, UAV_COMP, payload).pack(self.conn.mav)
            for b in self.faults.apply(frame):
                self.conn.write(b)

    def _run_fast(self) -> None:
        conn = self.conn
        on_payload = self.client.on_payload
        while not self._stop.is_set():
            data = conn.recv()  # mavudp.recv: one datagram, and remembers the peer for udpin
            if not data:
                conn.select(0.05)
                continue
            frame = parse_ftp_frame(data)
            if frame is not None:
                if frame.target_system == GCS_SYS:
                    on_payload(frame.payload)
                continue
            for m in conn.mav.parse_buffer(data) or ():
                if m.get_type() == "HEARTBEAT":
                    self._heard.set()

    def _run_pymavlink(self) -> None:
        conn = self.conn
        while not self._stop.is_set():
            m = conn.recv_match(type=["FILE_TRANSFER_PROTOCOL", "HEARTBEAT"], blocking=True, timeout=0.1)
            if m is None:
                continue
            if m.get_type() == "HEARTBEAT":
                self._heard.set()
            elif m.target_system == GCS_SYS:
                self.client.on_payload(bytes(m.payload))

    def close(self) -> None:
        self._stop.set()
        self._thread.join(2)
        self.conn.close()


class Link:
    def __init__(self, server: FtpServer, *, up: LinkFaults | None = None, down: LinkFaults | None = None,
                 rate_pps: float = 0.0, fast: bool = True, make_client=None, **client_kw) -> None:
        self.port = free_udp_port()
        self.up = up or LinkFaults()
        self.down = down or LinkFaults()
        self.gcs = GcsEnd(self.port, self.up, fast=fast, make_client=make_client, **client_kw)
        self.uav = UavEnd(server, self.port, self.down, rate_pps=rate_pps)
        self.gcs.wait_for_uav()
        self.client = self.gcs.client

    def close(self) -> None:
        self.gcs.close()
        self.uav.close()


@pytest.fixture
def links():
    made: list[Link] = []

    def make(server: FtpServer, **kw) -> Link:
        link = Link(server, **kw)
        made.append(link)
        return link

    yield make
    for link in made:
        link.close()


def photo(n: int, seed: int) -> bytes:
    return random.Random(seed).randbytes(n)


def assert_no_leftovers(path: Path) -> None:
    assert not path.exists()
    assert not path.with_name(path.name + ".part").exists()
    assert not path.with_name(path.name + ".part.json").exists()


# -- codec ------------------------------------------------------------------------------------------


def test_payload_packs_known_bytes():
    raw = FtpPayload(0x1234, 7, Opcode.READ_FILE, 3, 0, 0, 0x01020304, b"abc").pack()
    assert len(raw) == 251
    assert raw[:15] == bytes.fromhex("341207050300000004030201616263")
    assert raw[15:] == bytes(236)


def test_payload_unpacks_known_bytes():
    raw = bytes.fromhex("0100" "05" "80" "02" "05" "01" "00" "efbeadde" "6869") + bytes(237)
    p = FtpPayload.unpack(raw)
    assert p == FtpPayload(1, 5, Opcode.ACK, 2, Opcode.READ_FILE, 1, 0xDEADBEEF, b"hi")


def test_payload_unpack_rejects_short_and_oversized():
    with pytest.raises(ProtocolError):
        FtpPayload.unpack(bytes(11))
    with pytest.raises(ProtocolError):  # size says 10 bytes of data, only 2 present
        FtpPayload.unpack(struct.pack("<HBBBBBxI", 1, 0, 128, 10, 5, 0, 0) + b"ab")
    with pytest.raises(ProtocolError):
        FtpPayload.unpack(struct.pack("<HBBBBBxI", 1, 0, 128, 240, 5, 0, 0) + bytes(239))
    with pytest.raises(ProtocolError):
        FtpPayload(0, 0, 0, 0, data=bytes(240)).pack()


def test_nak_error_and_errno_decode():
    nak = FtpPayload.unpack(struct.pack("<HBBBBBxI", 9, 0, 129, 2, 4, 0, 0) + bytes([2, 13]) + bytes(237))
    assert nak.nak_error == NakError.FAIL_ERRNO and nak.nak_errno == 13
    eof = FtpPayload.unpack(struct.pack("<HBBBBBxI", 9, 0, 129, 1, 5, 0, 0) + bytes([6]) + bytes(238))
    assert eof.nak_error == NakError.EOF and eof.nak_errno is None


def test_opcode_and_error_values_are_the_standard_ones():
    assert [Opcode.TERMINATE_SESSION, Opcode.LIST_DIRECTORY, Opcode.OPEN_FILE_RO, Opcode.READ_FILE,
            Opcode.CALC_FILE_CRC32, Opcode.BURST_READ_FILE, Opcode.ACK, Opcode.NAK] == [1, 3, 4, 5, 14, 15, 128, 129]
    assert [NakError.EOF, NakError.UNKNOWN_COMMAND, NakError.FILE_NOT_FOUND] == [6, 7, 10]


def test_crc32_is_zlib_without_inversions():
    assert mavftp_crc32(b"123456789") == 0x2DFD2D88
    assert mavftp_crc32(b"123456789") == zlib.crc32(b"123456789", 0xFFFFFFFF) ^ 0xFFFFFFFF
    assert mavftp_crc32(b"6789", mavftp_crc32(b"12345")) == mavftp_crc32(b"123456789")
    assert mavftp_crc32(b"") == 0


def test_directory_listing_parses_files_dirs_and_skips():
    data = b"Fimg1.jpg\t1234\0Dsub\0S\0Fa b.jpg\t0\0"
    entries, count = parse_directory_listing(data + bytes(10))
    assert entries == [FtpEntry("img1.jpg", False, 1234), FtpEntry("sub", True), FtpEntry("a b.jpg", False, 0)]
    assert count == 4  # the skip counts towards the next offset
    assert format_directory_entry(FtpEntry("img1.jpg", False, 1234)) == b"Fimg1.jpg\t1234\0"
    with pytest.raises(ProtocolError):
        parse_directory_listing(b"Xweird\0")


def test_fast_frame_parser_matches_pymavlink():
    mav = mavlink.MAVLink(None, srcSystem=UAV_SYS, srcComponent=UAV_COMP)
    for payload in (photo(251, 1), bytes(12) + b"ab" + bytes(237), bytes(251)):
        frame = mav.file_transfer_protocol_encode(0, GCS_SYS, GCS_COMP, payload).pack(mav)
        parsed = parse_ftp_frame(frame)
        assert parsed is not None and parsed.payload == payload
        assert (parsed.sysid, parsed.compid, parsed.target_system, parsed.target_component) == (1, 100, 254, 190)
        bad = bytearray(frame)
        bad[len(bad) // 2] ^= 0x01
        assert parse_ftp_frame(bytes(bad)) is None
    assert parse_ftp_frame(mav.heartbeat_encode(2, 3, 0, 0, 4).pack(mav)) is None
    assert parse_ftp_frame(b"\xfd\x01") is None


@given(st.lists(st.tuples(st.integers(0, 300), st.integers(0, 40)), max_size=40))
@settings(max_examples=200, deadline=None)
def test_rangeset_matches_a_set_of_bytes(adds):
    rs, model = RangeSet(), set()
    for start, length in adds:
        new = rs.add(start, start + length)
        before = len(model)
        model.update(range(start, start + length))
        assert new == len(model) - before
    assert rs.total == len(model)
    covered = set()
    for a, b in rs.pairs():
        covered.update(range(a, b))
    assert covered == model
    gaps = set()
    for a, b in rs.gaps(0, 400):
        gaps.update(range(a, b))
    assert gaps == set(range(400)) - model


# -- faults -----------------------------------------------------------------------------------------


def test_link_faults_reorder_holds_one_and_releases_it_after_the_next():
    f = LinkFaults(reorder=1.0)
    assert f.apply(b"1") == []
    assert f.apply(b"2") == [b"2", b"1"]
    assert f.apply(b"3") == []
    assert f.flush() == [b"3"]
    assert f.stats.reordered == 2 and f.stats.passed == 3


def test_link_faults_loss_duplicate_and_blackout_are_counted():
    clock = [100.0]
    f = LinkFaults(loss=0.3, duplicate=0.3, seed=4, clock=lambda: clock[0])
    out = [p for i in range(1000) for p in f.apply(bytes([i % 256]))]
    s = f.stats
    assert 200 < s.lost < 400 and 150 < s.duplicated < 300 and len(out) == s.passed == 1000 - s.lost + s.duplicated
    f.blackout_window(101.0, 2.0)
    assert f.apply(b"x")
    clock[0] = 102.0
    assert f.apply(b"x") == [] and f.in_blackout()
    clock[0] = 103.0
    assert not f.in_blackout()
    assert f.stats.blacked_out == 1


# -- server -----------------------------------------------------------------------------------------


def _open(server: FtpServer, path: str) -> FtpPayload:
    [reply] = server.handle(request(10, Opcode.OPEN_FILE_RO, data=path.encode()))
    return FtpPayload.unpack(reply)


def test_server_burst_ends_with_eof_nak_and_quirk_sends_offset_zero():
    for quirk, eof_offset in ((False, 2 * MAX_DATA), (True, 0)):
        server = FtpServer({"/f": bytes(2 * MAX_DATA)}, quirk_eof_offset_zero=quirk)
        opened = _open(server, "/f")
        assert opened.opcode == Opcode.ACK and struct.unpack("<I", opened.data)[0] == 2 * MAX_DATA
        replies = [FtpPayload.unpack(r) for r in server.handle(
            request(11, Opcode.BURST_READ_FILE, session=opened.session, size=MAX_DATA))]
        assert [r.opcode for r in replies] == [Opcode.ACK, Opcode.ACK, Opcode.NAK]
        assert [r.seq for r in replies] == [12, 13, 14]
        assert [r.burst_complete for r in replies] == [0, 0, 1]  # a full last packet is not "complete"
        assert replies[2].nak_error == NakError.EOF and replies[2].offset == eof_offset


def test_server_answers_session_less_commands_with_a_foreign_session_after_a_read():
    server = FtpServer({"/f": b"abc"}, quirk_foreign_session_after_read=True)
    sid = _open(server, "/f").session
    list(server.handle(request(11, Opcode.READ_FILE, session=sid, size=10)))
    [crc] = server.handle(request(12, Opcode.CALC_FILE_CRC32, session=0, data=b"/f"))
    crc = FtpPayload.unpack(crc)
    assert crc.opcode == Opcode.ACK and crc.session != 0 and crc.seq == 13
    assert struct.unpack("<I", crc.data)[0] == mavftp_crc32(b"abc")


def test_server_naks_writes_and_resends_the_reply_to_a_repeated_request():
    server = FtpServer({"/f": b"abc"})
    [r] = server.handle(request(1, Opcode.REMOVE_FILE, data=b"/f"))
    assert FtpPayload.unpack(r).nak_error == NakError.UNKNOWN_COMMAND
    first = _open(server, "/f")
    again = _open(server, "/f")  # same bytes: the lost-ACK retransmission gets the same session
    assert first == again and first.opcode == Opcode.ACK
    assert server.stats.resent_replies == 1


def test_command_without_reply_times_out_after_its_retries():
    sent = []
    client = FtpClient(sent.append, timeout_s=0.02, retries=3)
    with pytest.raises(FtpTimeoutError):
        client.list_directory("/")
    assert len(sent) == 4
    assert len({FtpPayload.unpack(p).seq for p in sent}) == 4  # each retry with a fresh seq


# -- client against server over UDP -----------------------------------------------------------------


SIZES = [0, 1, 238, 239, 240, 239 * 3, 239 * 40, 1_000_000]


def test_downloads_are_byte_identical_for_edge_sizes(links, tmp_path):
    files = {f"/DCIM/IMG_{i:04d}.JPG": photo(n, i) for i, n in enumerate(SIZES)}
    link = links(FtpServer(files))
    entries = {e.name: e for e in link.client.list_directory("/DCIM")}
    assert {f"/DCIM/{name}": e.size for name, e in entries.items()} == {k: len(v) for k, v in files.items()}
    for path, data in files.items():
        dest = tmp_path / path.rsplit("/", 1)[1]
        result = link.client.download(path, dest, expected_size=entries[dest.name].size)
        assert dest.read_bytes() == data
        assert result.size == len(data) and result.crc32 == mavftp_crc32(data)
        assert not dest.with_name(dest.name + ".part").exists()
        assert not dest.with_name(dest.name + ".part.json").exists()
    assert link.client.crc32("/DCIM/IMG_0007.JPG") == mavftp_crc32(files["/DCIM/IMG_0007.JPG"])
    assert link.client.file_size("/DCIM/IMG_0007.JPG") == 1_000_000


def test_download_with_pymavlink_decoding_on_the_reader(links, tmp_path):
    data = photo(300_000, 3)
    link = links(FtpServer({"/a.jpg": data}), fast=False)
    link.client.download("/a.jpg", tmp_path / "a.jpg")
    assert (tmp_path / "a.jpg").read_bytes() == data


def test_eof_nak_with_offset_zero_does_not_hang_on_burst_multiples(links, tmp_path):
    # Sizes that end exactly on a packet and on a burst boundary (burst_packets=8) are the ones that
    # hang pymavlink's cmd_get against such a server.
    files = {f"/f{n}": photo(n, n) for n in (239, 239 * 8, 239 * 16, 239 * 8 * 5 + 1, 5000)}
    link = links(FtpServer(files, quirk_eof_offset_zero=True, burst_packets=8))
    for path, data in files.items():
        t0 = time.monotonic()
        link.client.download(path, tmp_path / path[1:])
        assert (tmp_path / path[1:]).read_bytes() == data
        assert time.monotonic() - t0 < 2.0


def test_foreign_session_ids_after_a_read_are_tolerated(links, tmp_path):
    files = {"/DCIM/a.jpg": photo(50_000, 1), "/DCIM/b.jpg": photo(70_001, 2)}
    link = links(FtpServer(files, quirk_foreign_session_after_read=True, quirk_eof_offset_zero=True))
    for round_ in range(2):
        for path, data in files.items():
            dest = tmp_path / f"{round_}-{path.rsplit('/', 1)[1]}"
            link.client.download(path, dest)
            assert dest.read_bytes() == data
            assert link.client.crc32(path) == mavftp_crc32(data)
        assert len(link.client.list_directory("/DCIM")) == 2


def test_download_survives_loss_duplication_and_reordering(links, tmp_path):
    files = {"/DCIM/a.jpg": photo(400_000, 1), "/DCIM/b.jpg": photo(239 * 100, 2), "/DCIM/c.jpg": photo(5, 3)}
    up = LinkFaults(loss=0.10, duplicate=0.05, reorder=0.05, seed=1)
    down = LinkFaults(loss=0.10, duplicate=0.05, reorder=0.05, seed=2)
    link = links(FtpServer(files), up=up, down=down)
    assert len(link.client.list_directory("/DCIM")) == 3
    for path, data in files.items():
        dest = tmp_path / path.rsplit("/", 1)[1]
        result = link.client.download(path, dest)
        assert dest.read_bytes() == data
        assert result.received_bytes == len(data)
    assert down.stats.lost > 100 and down.stats.duplicated > 50 and down.stats.reordered > 50
    assert up.stats.lost > 5


def test_download_survives_a_five_second_link_drop(links, tmp_path):
    data = photo(1_500_000, 7)
    up, down = LinkFaults(), LinkFaults()
    link = links(FtpServer({"/DCIM/big.jpg": data}), up=up, down=down, rate_pps=4000, stall_timeout_s=15.0)
    dropped = []

    def progress(done: int, total: int) -> None:
        if not dropped and done > total * 0.2:
            dropped.append(done)
            up.blackout(5.0)
            down.blackout(5.0)

    t0 = time.monotonic()
    result = link.client.download("/DCIM/big.jpg", tmp_path / "big.jpg", progress=progress)
    assert dropped and time.monotonic() - t0 > 5.0
    assert (tmp_path / "big.jpg").read_bytes() == data
    assert result.retransmits > 5 and down.stats.blacked_out > 0


def test_cancelled_download_resumes_without_fetching_everything_again(links, tmp_path):
    data = photo(600_000, 11)
    server = FtpServer({"/DCIM/r.jpg": data})
    dest = tmp_path / "r.jpg"
    first = links(server, rate_pps=3000)
    cancel = threading.Event()

    def progress(done: int, total: int) -> None:
        if done > total * 0.3:
            cancel.set()

    with pytest.raises(FtpCancelledError):
        first.client.download("/DCIM/r.jpg", dest, progress=progress, cancel=cancel)
    first.close()
    assert not dest.exists()
    state = json.loads(dest.with_name("r.jpg.part.json").read_text())
    kept = sum(b - a for a, b in state["ranges"])
    assert 0.3 * len(data) < kept < len(data)

    second = links(server)
    result = second.client.download("/DCIM/r.jpg", dest)
    assert dest.read_bytes() == data
    assert result.resumed_bytes == kept and result.received_bytes == len(data) - kept
    assert not dest.with_name("r.jpg.part").exists() and not dest.with_name("r.jpg.part.json").exists()


def _download_in_child(port: int, remote: str, dest: str) -> None:
    """A client process that will be SIGKILLed mid-file (a daemon crash)."""
    gcs = GcsEnd(port).wait_for_uav()
    gcs.client.download(remote, Path(dest))


def test_download_killed_mid_file_resumes_from_the_part_file(links, tmp_path):
    data = photo(1_000_000, 12)
    server = FtpServer({"/DCIM/k.jpg": data}, max_sessions=1)
    port = free_udp_port()
    uav = UavEnd(server, port, rate_pps=2500)
    dest = tmp_path / "k.jpg"
    sidecar = tmp_path / "k.jpg.part.json"
    child = multiprocessing.get_context("spawn").Process(target=_download_in_child,
                                                         args=(port, "/DCIM/k.jpg", str(dest)))
    child.start()
    try:
        deadline = time.monotonic() + 20
        kept = 0
        while time.monotonic() < deadline and kept < 0.25 * len(data):
            time.sleep(0.05)
            try:
                kept = sum(b - a for a, b in json.loads(sidecar.read_text())["ranges"])
            except (OSError, ValueError):
                pass
        child.kill()  # SIGKILL: no finally, no TerminateSession; the server keeps its session
        child.join(5)
    finally:
        if child.is_alive():
            child.kill()
    assert 0.25 * len(data) <= kept < len(data) and not dest.exists()

    gcs = GcsEnd(port).wait_for_uav()
    try:
        result = gcs.client.download("/DCIM/k.jpg", dest)
    finally:
        gcs.close()
        uav.close()
    assert dest.read_bytes() == data
    assert result.resumed_bytes >= kept and result.received_bytes <= len(data) - kept


def test_file_changed_during_download_fails_the_crc_and_leaves_no_file(links, tmp_path):
    card = {"/DCIM/c.jpg": photo(100_000, 5)}
    link = links(FtpServer(lambda: card))
    dest = tmp_path / "c.jpg"

    def progress(done: int, total: int) -> None:
        card["/DCIM/c.jpg"] = photo(100_000, 6)  # rewritten on the card, same size

    with pytest.raises(FtpCrcMismatchError):
        link.client.download("/DCIM/c.jpg", dest, progress=progress)
    assert_no_leftovers(dest)


def test_missing_file_and_directory_are_clear_errors(links, tmp_path):
    link = links(FtpServer({"/DCIM/a.jpg": b"x"}))
    with pytest.raises(FtpFileNotFoundError) as exc:
        link.client.download("/DCIM/nope.jpg", tmp_path / "nope.jpg")
    assert exc.value.error == NakError.FILE_NOT_FOUND and "nope.jpg" in str(exc.value)
    assert_no_leftovers(tmp_path / "nope.jpg")
    with pytest.raises(FtpFileNotFoundError):
        link.client.list_directory("/NOPE")


def test_unexpected_size_is_refused(links, tmp_path):
    link = links(FtpServer({"/a.jpg": b"12345"}))
    with pytest.raises(FtpSizeMismatchError):
        link.client.download("/a.jpg", tmp_path / "a.jpg", expected_size=6)
    assert_no_leftovers(tmp_path / "a.jpg")


def test_long_listing_spans_several_packets(links):
    files = {f"/DCIM/{'IMG_LONG_NAME_' * 3}{i:04d}.JPG": bytes(i) for i in range(60)}
    files["/DCIM/sub/x.jpg"] = b"x"
    link = links(FtpServer(files))
    entries = link.client.list_directory("/DCIM/")
    assert len(entries) == 61 and entries[0] == FtpEntry("sub", True)
    assert {e.name: e.size for e in entries if not e.is_dir} == {k.rsplit("/", 1)[1]: len(v) for k, v in files.items()
                                                                 if "/sub/" not in k}
    assert [e.name for e in link.client.list_directory("/")] == ["DCIM"]


def test_download_reopens_when_the_server_forgets_the_session(links, tmp_path):
    # ArduPilot closes a session idle for 20 s, e.g. across a long link drop; a reboot does too.
    data = photo(300_000, 21)
    server = FtpServer({"/DCIM/s.jpg": data})
    link = links(server, rate_pps=3000)
    forgot = []

    def progress(done: int, total: int) -> None:
        if not forgot and done > total * 0.3:
            forgot.append(done)
            list(server.handle(request(60000, Opcode.RESET_SESSIONS)))

    result = link.client.download("/DCIM/s.jpg", tmp_path / "s.jpg", progress=progress)
    assert forgot and result.reopens == 1
    assert (tmp_path / "s.jpg").read_bytes() == data


class NoBurstServer(FtpServer):
    """A server without BurstReadFile (NAK UnknownCommand), as some minimal implementations are."""

    def handle(self, payload: bytes):
        req = FtpPayload.unpack(payload)
        if req.opcode == Opcode.BURST_READ_FILE:
            return [FtpPayload(req.seq + 1, req.session, Opcode.NAK, 1, req.opcode, 0, req.offset,
                               bytes([NakError.UNKNOWN_COMMAND])).pack()]
        return super().handle(payload)


def test_server_without_burst_support_is_read_packet_by_packet(links, tmp_path):
    data = photo(100_000, 22)
    link = links(NoBurstServer({"/DCIM/n.jpg": data}))
    result = link.client.download("/DCIM/n.jpg", tmp_path / "n.jpg")
    assert (tmp_path / "n.jpg").read_bytes() == data
    assert result.gap_reads >= len(data) // MAX_DATA
