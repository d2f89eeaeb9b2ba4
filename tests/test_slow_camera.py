"""Photos from a slow camera: the simulated server throttled like MAVSDK's camera server (one session,
whole-file bursts of 239-byte packets paced by its burst thread), and the client's answers to it:
pipelined reads chosen by measurement, and several sessions where a server gives them. Real UDP on
127.0.0.1 through the harness of test_mavlink_ftp. Speeds are printed as bench figures, never
asserted: the assertions are about behaviour (which requests were used, how many sessions at once)."""

from __future__ import annotations

import threading
import time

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
    files = _files(3, size=200_000)
    server = FtpServer(files, flavour="mavsdk")
    burst = links(server, read_mode="burst").client.download("/DCIM/IMG_0000.JPG", tmp_path / "burst.jpg")
    assert (tmp_path / "burst.jpg").read_bytes() == files["/DCIM/IMG_0000.JPG"] and burst.gap_reads == 0
    link = links(FtpServer(files, flavour="mavsdk"), read_mode="auto")
    results = []
    for path, data in files.items():
        dest = tmp_path / path.rsplit("/", 1)[1]
        results.append(link.client.download(path, dest))
        assert dest.read_bytes() == data
    probe, *rest = results
    print(f"\nMAVSDK-paced server, 200 KB photos: burst {burst.mb_per_s:.3f} MB/s; auto: first (probing) "
          f"{probe.mb_per_s:.3f} MB/s, then " + ", ".join(f"{r.mb_per_s:.3f}" for r in rest) + " MB/s")
    # The first file: reads, a burst long enough to measure, the session closed to stop it, reads.
    assert probe.bursts == 1 and probe.reopens == 1 and probe.gap_reads >= 128
    rates = link.client.server.rates
    assert rates["read"] > rates["burst"]  # the paced burst loses to reads answered at once
    assert all(r.bursts == 0 and r.reopens == 0 for r in rest)


def test_auto_keeps_bursting_where_bursts_are_fastest(links, tmp_path):
    files = _files(2, size=400_000)
    link = links(FtpServer(files), read_mode="auto")  # ArduPilot-like: bursts as fast as the pump goes
    for path, data in files.items():
        dest = tmp_path / path.rsplit("/", 1)[1]
        link.client.download(path, dest)
        assert dest.read_bytes() == data
    rates = link.client.server.rates
    print(f"\nunpaced server: reads {rates['read'] / 1e6:.2f} MB/s, burst {rates['burst'] / 1e6:.2f} MB/s")
    assert set(rates) == {"burst", "read"}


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



# -- the retriever: several photos at once, and the card when the link is too slow ------------------


def _capture(i: int, url: str | None = None):
    from slopemap.drivers.mavlink.telemetry import CameraImageCaptured
    return CameraImageCaptured(1, 100, 1000 * i, int(time.time() * 1e6), 0, 35.0, 139.0, 40.0, 20.0,
                               (1.0, 0.0, 0.0, 0.0), i, 1, url or f"/DCIM/IMG_{i:04d}.JPG")


class _PoolSource:
    """A photo source on a real FTP session pool (the daemon's FtpPhotoSource needs a MAVLink link)."""

    def __init__(self, pool: FtpSessionPool, slow_s: float = 0.0) -> None:
        self.pool, self.slow_s, self.calls = pool, slow_s, 0

    available = True

    def fetch(self, cap, dest, cancel, progress=None) -> None:
        self.calls += 1
        self.pool.download(cap.file_url, dest)


def _retriever_run(tmp_path, source, n: int, **kw):
    from slopemap.daemon.lifecycle import EventBus, FlightState, ImagesComplete
    from slopemap.daemon.photos import PhotoRetriever
    from slopemap.daemon.store import Store

    store = Store(tmp_path / "slopemap.db")
    store.upsert_flight(id="F1", system_id=1, start_ns=time.time_ns(), state=FlightState.LANDED,
                        end_ns=time.time_ns())
    for i in range(n):
        store.add_capture("F1", _capture(i))
    events, complete = [], threading.Event()
    bus = EventBus([lambda e: (events.append(e), isinstance(e, ImagesComplete) and complete.set())])
    retriever = PhotoRetriever(store, tmp_path / "flights", source, bus=bus, on_images_complete=lambda f: None,
                               max_attempts=2, retry_backoff_s=0.05, **kw)
    retriever.start()
    try:
        assert complete.wait(60), events[-5:]
    finally:
        retriever.stop()
        store.close()
    return events, retriever


def test_retriever_downloads_photos_in_parallel_on_several_sessions(tmp_path):
    from slopemap.daemon.lifecycle import ImagesComplete, PhotoDownloaded
    files = _files(6)
    server = FtpServer(files, max_sessions=3, burst_interval_s=0.0005)
    with _PoolLink(server, sessions=3) as pool:
        events, _ = _retriever_run(tmp_path, _PoolSource(pool), 6, downloads=3)
    assert server.stats.max_open_sessions == 3 and pool.peak_in_use == 3
    got = [e for e in events if isinstance(e, PhotoDownloaded)]
    assert sorted(e.image_index for e in got) == list(range(6))
    assert [e.done for e in got] == list(range(1, 7))  # one photo.downloaded each, counts in order
    assert [(e.photos, e.failed) for e in events if isinstance(e, ImagesComplete)] == [(6, 0)]
    photos = tmp_path / "flights" / "F1" / "photos"
    for i, (path, data) in enumerate(files.items()):
        assert (photos / f"{i:04d}_{path.rsplit('/', 1)[1]}").read_bytes() == data


def test_slow_link_after_landing_takes_the_photos_from_the_card(tmp_path, caplog):
    import logging

    from slopemap.daemon.photos import DirectoryPhotoSource
    files = _files(8, size=60_000)
    card = tmp_path / "card"
    card.mkdir()
    for path, data in files.items():
        (card / path.rsplit("/", 1)[1]).write_bytes(data)
    server = FtpServer(files, flavour="mavsdk")  # ~0.11 MB/s by burst
    with _PoolLink(server, sessions=1, read_mode="burst") as pool, caplog.at_level(logging.WARNING):
        source = _PoolSource(pool)
        events, retriever = _retriever_run(tmp_path, source, 8, fallback=DirectoryPhotoSource(card),
                                           slow_link_fallback_s=1.0)
    assert source.calls == 1  # the first photo measured the link; ~4 s for the rest is over 1 s
    assert "F1" in retriever._fallback_flights
    assert any("images.slow_link_fallback_s" in r.getMessage() for r in caplog.records)
    photos = tmp_path / "flights" / "F1" / "photos"
    for i, (path, data) in enumerate(files.items()):
        assert (photos / f"{i:04d}_{path.rsplit('/', 1)[1]}").read_bytes() == data


# -- through the daemon -----------------------------------------------------------------------------


def test_daemon_gets_every_photo_from_a_mavsdk_camera_reading_not_bursting(tmp_path):
    """The simulated UAV's camera serves FTP like MAVSDK's; the daemon (images.ftp_read_mode = auto,
    4 downloads and sessions by default) learns one session and that reads beat the paced burst."""
    from slopemap.drivers.sim.faults import CameraQuirks

    from test_camera_quirks import flight_rows, fly_quirky_camera, trouble
    mission, uav, daemon = fly_quirky_camera(tmp_path, CameraQuirks(ftp_server="mavsdk"), n=6)
    _, caps = flight_rows(tmp_path)
    assert [s for _, s, _, _ in caps] == ["done"] * 6, caps
    for c in mission.captures:
        [local] = [p for _, _, p, _ in caps if p.endswith(c.name)]
        assert open(local, "rb").read() == c.data
    stats = uav._ftp.stats
    assert stats.max_open_sessions == 1
    assert stats.by_opcode.get(Opcode.READ_FILE, 0) > stats.by_opcode.get(Opcode.BURST_READ_FILE, 0)
    assert trouble(daemon.log()) == []


# -- one seq space shared by the pool's members -------------------------------------------------------


def _hammer_seqs(server, takers: int = 4, takes: int = 2000) -> list[int]:
    """Threads taking seqs while another keeps bumping the space just ahead of it, as the packet loop
    does on every data packet; every seq handed out."""
    import sys

    from slopemap.drivers.mavlink.ftp_client import ServerProfile
    assert isinstance(server, ServerProfile)
    taken: list[list[int]] = [[] for _ in range(takers)]
    done = threading.Event()

    def take(out: list[int]) -> None:
        for _ in range(takes):
            out.append(server.take_seq())

    def bump() -> None:
        for _ in range(10_000):
            if done.is_set():
                return
            server.bump_to((server.seq - 15) & 0xFFFF)  # one ahead of the next seq: a bump is due

    old = sys.getswitchinterval()
    sys.setswitchinterval(1e-6)  # switch threads as often as the interpreter can
    try:
        threads = [threading.Thread(target=take, args=(out,)) for out in taken]
        bumper = threading.Thread(target=bump)
        for t in (*threads, bumper):
            t.start()
        for t in threads:
            t.join(60)
        done.set()
        bumper.join(60)
    finally:
        sys.setswitchinterval(old)
    return [s for out in taken for s in out]


def _yielding_profile():
    """A `ServerProfile` whose every read and write of ``seq`` lets another thread run: what a free-threaded
    interpreter may do at any point, and the GIL only where a call comes between the check and the write."""
    from slopemap.drivers.mavlink.ftp_client import ServerProfile

    class Yielding(ServerProfile):
        @property
        def seq(self) -> int:
            time.sleep(0)
            return self._seq

        @seq.setter
        def seq(self, value: int) -> None:
            time.sleep(0)
            self._seq = value

    return Yielding()


def test_no_two_requests_get_the_same_seq_while_replies_bump_the_space():
    seqs = _hammer_seqs(_yielding_profile())
    assert len(seqs) == 8_000
    dupes = len(seqs) - len(set(seqs))
    assert dupes == 0, f"{dupes} seq(s) handed out twice"


# -- the session probe: another client's session on the camera is left alone ---------------------------


def test_probe_leaves_a_ground_station_session_open_and_counts_around_it(tmp_path):
    from slopemap.drivers.mavlink.ftp_protocol import FtpPayload, encode_path, request
    files = _files(6)
    server = FtpServer({**files, "/gcs/params.txt": b"x" * 5000}, max_sessions=3, burst_interval_s=0.0005)
    [ack] = [FtpPayload.unpack(p) for p in server.handle(request(7, Opcode.OPEN_FILE_RO,
                                                                  data=encode_path("/gcs/params.txt")))]
    assert ack.opcode == Opcode.ACK  # a ground station reading a file: one of the camera's 3 sessions
    with _PoolLink(server, sessions=4) as pool:
        _download_all(pool, files, tmp_path)
        assert pool.limit == 2 and pool.peak_in_use == 2  # the two sessions left
    assert server.stats.by_opcode.get(Opcode.RESET_SESSIONS, 0) == 0
    assert ack.session in server._sessions and server._sessions[ack.session].open
    assert len(server._sessions) == 1  # the probe's and the downloads' sessions were all closed


def test_probe_does_its_network_io_outside_the_pool_lock(tmp_path):
    files = _files(2)
    server = FtpServer(files, max_sessions=2, burst_interval_s=0.0005)
    lock_free_during_io: list[bool] = []
    box: dict[str, FtpSessionPool] = {}

    def make(send):
        def checked_send(payload: bytes) -> None:
            if payload[3] == Opcode.OPEN_FILE_RO and "pool" in box:
                probe_thread = threading.Thread(target=lambda: lock_free_during_io.append(
                    box["pool"]._cond.acquire(timeout=1.0) and (box["pool"]._cond.release() or True)))
                probe_thread.start()
                probe_thread.join(5)
            send(payload)
        box["pool"] = FtpSessionPool(checked_send, stall_timeout_s=8.0, sessions=2)
        return box["pool"]

    link = Link(server, make_client=make)
    try:
        assert link.client.probe("/DCIM/IMG_0000.JPG") == 2
    finally:
        link.close()
    assert lock_free_during_io and all(lock_free_during_io), lock_free_during_io


# -- stopping the retriever mid-download -------------------------------------------------------------


class _StoreWrites:
    """Every photo write the retriever makes to `store`, with whether `stop()` had returned by then."""

    def __init__(self, store) -> None:
        self.stopped = False
        self.after_stop: list[str] = []
        for name in ("photo_done", "photo_attempt_failed"):
            setattr(store, name, self._wrap(name, getattr(store, name)))

    def _wrap(self, name: str, real):
        def write(*a, **kw):
            if self.stopped:
                self.after_stop.append(name)
            return real(*a, **kw)
        return write


def _stoppable_retriever(tmp_path, source, n: int):
    from slopemap.daemon.lifecycle import EventBus, FlightState
    from slopemap.daemon.photos import PhotoRetriever
    from slopemap.daemon.store import Store

    store = Store(tmp_path / "slopemap.db")
    store.upsert_flight(id="F1", system_id=1, start_ns=time.time_ns(), state=FlightState.LANDED,
                        end_ns=time.time_ns())
    for i in range(n):
        store.add_capture("F1", _capture(i))
    retriever = PhotoRetriever(store, tmp_path / "flights", source, bus=EventBus([]),
                               on_images_complete=lambda f: None, max_attempts=3, retry_backoff_s=0.05,
                               downloads=3)
    return store, retriever, _StoreWrites(store)


def _fetch_threads_done(seconds: float) -> None:
    from harness.timing import wait_for
    wait_for(lambda: not [t for t in threading.enumerate() if t.name.startswith("photo-fetch") and _busy(t)],
             seconds, "the fetch threads to leave their fetches")


def _busy(thread: threading.Thread) -> bool:
    """The pool thread is inside `PhotoRetriever._fetch` (an idle executor thread waits for work)."""
    import sys
    import traceback
    frame = sys._current_frames().get(thread.ident)
    return frame is not None and any(f.name == "_fetch" for f in traceback.extract_stack(frame))


def test_stop_during_parallel_downloads_waits_and_counts_no_failed_attempt(tmp_path):
    from harness.timing import wait_for
    files = _files(6, size=200_000)
    server = FtpServer(files, max_sessions=3, burst_interval_s=0.004)  # ~60 KB/s a session: seconds a photo
    with _PoolLink(server, sessions=3) as pool:
        source = _CancellablePoolSource(pool)
        store, retriever, writes = _stoppable_retriever(tmp_path, source, 6)
        retriever.start()
        try:
            wait_for(lambda: source.receiving >= 2, 20, "two photos downloading at once")
            retriever.stop()
            writes.stopped = True
            rows = store.captures("F1")
            _fetch_threads_done(10)
            assert writes.after_stop == []
            assert [r.attempts for r in store.captures("F1")] == [r.attempts for r in rows] == [0] * 6
            assert all(r.status == "pending" for r in rows)
        finally:
            store.close()


def test_a_fetch_that_outlives_stop_writes_nothing_to_the_store(tmp_path):
    release = threading.Event()

    class Deaf:
        """A source that does not look at the cancel event (as a long HTTP read does not)."""
        available = True
        started = threading.Event()

        def fetch(self, cap, dest, cancel, progress=None) -> None:
            self.started.set()
            release.wait(30)
            dest.write_bytes(b"jpeg" * 100)

    source = Deaf()
    store, retriever, writes = _stoppable_retriever(tmp_path, source, 3)
    retriever.start()
    try:
        assert source.started.wait(20)
        retriever.stop(timeout=0.2)
        writes.stopped = True
        release.set()
        _fetch_threads_done(10)
        assert writes.after_stop == []
        assert [(r.status, r.attempts) for r in store.captures("F1")] == [("pending", 0)] * 3
    finally:
        release.set()
        store.close()


class _CancellablePoolSource:
    """`_PoolSource` that hands the retriever's cancel event on, and counts photos whose bytes flow."""

    available = True

    def __init__(self, pool: FtpSessionPool) -> None:
        self.pool, self.receiving = pool, 0
        self._lock = threading.Lock()

    def fetch(self, cap, dest, cancel, progress=None) -> None:
        flowing = []

        def on_progress(done: int, size: int) -> None:
            if done and not flowing:
                flowing.append(True)
                with self._lock:
                    self.receiving += 1

        self.pool.download(cap.file_url, dest, cancel=cancel, progress=on_progress)
