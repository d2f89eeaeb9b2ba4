"""Photo retrieval: every capture of a flight, fetched, verified and kept, across restarts.

One worker thread. It asks the camera again for capture messages that never arrived
(MAV_CMD_REQUEST_MESSAGE with the image index), downloads each photo over MAVLink FTP (or copies it
from a mounted SD card folder), and marks a photo done only after its size and CRC32 checked out.
State lives in the store, so a restarted daemon picks up exactly where it stopped; the FTP client
keeps partial files so an interrupted download resumes rather than restarts.

A full disk is not the photo's fault: a download that hits ENOSPC is not counted as an attempt. The
photo stays pending, a `PhotoWaitingForSpace` event has the service run retention at once, and the
download is tried again with a growing backoff for as long as the disk stays full. A photo fails
only for reasons space cannot fix. Its ``.part`` files (kept for a resume) go once it is done or
given up, never before.
"""

from __future__ import annotations

import errno
import logging
import os
import re
import shutil
import threading
import time
import urllib.error
import urllib.parse
import urllib.request
import zlib
from concurrent.futures import ThreadPoolExecutor, wait
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

from slopemap.core.atomic import fsync_dir
from slopemap.core.errors import SlopemapError
from slopemap.drivers.mavlink.ftp_client import FtpFileNotFoundError
from slopemap.drivers.mavlink.telemetry import CameraImageCaptured

from .lifecycle import (COLLECTING_STATES, EventBus, FlightState, ImagesComplete, PhotoCaptureRequested,
                        PhotoDownloaded, PhotoFailed, PhotoNotTaken, PhotoRetry, PhotoWaitingForSpace)
from .store import CaptureRow, Store

log = logging.getLogger(__name__)

_MFTP = re.compile(r"^mftp://(?:\[?;comp=(\d+)\]?)?(.*)$", re.IGNORECASE)
_NUMBERED = re.compile(r"^(.*?)(\d+)(\.[A-Za-z0-9]+)$")
PHOTO_FOLDER_HINTS = ("dcim", "photo", "image", "media", "camera", "sd")
"""Folder names (any case, as a prefix or whole) searched below the storage root for a bare name."""
HTTP_TRIES = 3
HTTP_PARALLEL = 4
"""Photos fetched at once from a camera's web server (with images.downloads above it)."""
HTTP_TIMEOUT_S = 10.0
HTTP_MAX_BYTES = 512 * 2**20
"""No photo is larger: a server that sends more is not sending a photo."""


class PhotoSourceError(SlopemapError):
    """A capture whose photo cannot be fetched from this source; says why."""


@dataclass(frozen=True)
class FileUrl:
    """Where a capture says its photo is, by kind: ``ftp`` (an absolute path on component
    `component`), ``relative`` (a name under the camera's storage root, found by listing it),
    ``http`` (a web server's URL) or ``none`` (no usable URL: found by the camera's numbering)."""

    kind: str
    path: str = ""
    component: int = 0


def parse_file_url(url: str, default_component: int) -> FileUrl:
    """The kind and location of a CAMERA_IMAGE_CAPTURED.file_url. Accepted: ``mftp://[;comp=N]/path``
    (with or without ``;comp``, with or without the brackets), ``/path``, ``http(s)://…``, a bare name
    or relative path (``DJI_0003.JPG``, ``100MEDIA/DJI_0003.JPG``); an empty URL or another scheme
    gives ``none`` or the URL's last path part as a bare name. Never raises: what cannot be found is
    the fetch's failure, with its reason."""
    url = url.strip().strip("\0")
    m = _MFTP.match(url)
    if m:
        comp = int(m.group(1)) if m.group(1) else default_component
        path = m.group(2)
        return FileUrl("ftp", path, comp) if path.startswith("/") else FileUrl("relative", path, comp)
    if url.startswith("/"):
        return FileUrl("ftp", url, default_component)
    low = url.lower()
    if low.startswith(("http://", "https://")):
        return FileUrl("http", url, default_component)
    if "://" in url:
        name = _url_path(url).rsplit("/", 1)[-1]
        return FileUrl("relative", name, default_component) if name else FileUrl("none", "", default_component)
    if url:
        return FileUrl("relative", url, default_component)
    return FileUrl("none", "", default_component)


def _url_path(url: str) -> str:
    """The path of ``scheme://host/path?query`` by hand: `urllib.parse.urlsplit` raises on
    ``mftp://[;comp=100]/…`` (it reads the brackets as an IPv6 host)."""
    rest = url.split("://", 1)[1] if "://" in url else url
    path = rest[rest.index("/"):] if "/" in rest else ""
    return urllib.parse.unquote(path.split("?", 1)[0].split("#", 1)[0])


def local_photo_name(cap: CameraImageCaptured) -> str:
    path = _url_path(cap.file_url) if "://" in cap.file_url else cap.file_url
    base = re.sub(r"[^A-Za-z0-9._-]", "_", os.path.basename(path.rstrip("/")) or "photo.jpg")
    return f"{cap.image_index:04d}_{base}"


def is_disk_full(exc: BaseException | None) -> bool:
    """Whether `exc` (or what caused it) is the disk being full, which waiting for space fixes."""
    seen: set[int] = set()
    while exc is not None and id(exc) not in seen:
        seen.add(id(exc))
        if isinstance(exc, OSError) and exc.errno in (errno.ENOSPC, errno.EDQUOT):
            return True
        exc = exc.__cause__ or exc.__context__
    return False


def discard_partial(dest: Path) -> None:
    """A photo's download leftovers (``.part``, its resume state and that state's own temporary,
    which a full disk can leave), once it is done or given up."""
    for suffix in (".part", ".part.json", ".part.json.tmp"):
        dest.with_name(dest.name + suffix).unlink(missing_ok=True)


def file_crc32(path: Path) -> tuple[int, int]:
    """(size, CRC32) of a file, streamed."""
    crc, size = 0, 0
    with open(path, "rb") as f:
        while chunk := f.read(1 << 20):
            crc = zlib.crc32(chunk, crc)
            size += len(chunk)
    return size, crc


def http_download(url: str, dest: Path, cancel: threading.Event, *, tries: int = HTTP_TRIES,
                  timeout_s: float = HTTP_TIMEOUT_S, max_bytes: int = HTTP_MAX_BYTES) -> None:
    """`url` to `dest` (through ``dest.part``, fsynced), checked against the server's
    Content-Length; `tries` attempts with a short backoff, then one `PhotoSourceError` naming the
    last reason. Stdlib `urllib`: a camera's web server needs nothing more."""
    part = dest.with_name(dest.name + ".part")
    last = ""
    for attempt in range(1, tries + 1):
        if cancel.is_set():
            raise PhotoSourceError(f"download of {url} cancelled")
        try:
            _http_get(url, part, timeout_s, max_bytes)
            os.replace(part, dest)
            fsync_dir(dest.parent)
            return
        except (OSError, PhotoSourceError) as e:  # urllib's errors are OSErrors
            part.unlink(missing_ok=True)
            if is_disk_full(e):
                raise
            last = str(getattr(e, "reason", None) or e)
            if isinstance(e, urllib.error.HTTPError) and e.code == 404:
                break  # no such photo: asking again will not make one
            cancel.wait(min(2.0, 0.25 * 2 ** (attempt - 1)))
    raise PhotoSourceError(f"{url}: not downloaded after {attempt} tries: {last}")


def _http_get(url: str, part: Path, timeout_s: float, max_bytes: int) -> None:
    with urllib.request.urlopen(url, timeout=timeout_s) as resp:  # noqa: S310 - http(s) only, checked by the parser
        length = resp.headers.get("Content-Length")
        expected = int(length) if length and length.isdigit() else None
        if expected is not None and expected > max_bytes:
            raise PhotoSourceError(f"{url} is {expected} bytes, more than any photo ({max_bytes})")
        got = 0
        with open(part, "wb") as f:
            while chunk := resp.read(1 << 16):
                got += len(chunk)
                if got > max_bytes:
                    raise PhotoSourceError(f"{url} sent more than {max_bytes} bytes")
                f.write(chunk)
            f.flush()
            os.fsync(f.fileno())
    if expected is not None and got != expected:
        raise PhotoSourceError(f"{url}: got {got} bytes of {expected} (connection cut?)")
    if got == 0:
        raise PhotoSourceError(f"{url}: the server sent an empty file")


@dataclass(frozen=True)
class CameraNaming:
    """How a camera names its files, learnt from a capture that gave a name: the folder, the name's
    prefix and suffix, the number's width and number − image index (cameras count from 0 or 1)."""

    folder: str
    prefix: str
    width: int
    offset: int
    suffix: str

    @classmethod
    def learn(cls, remote: str, image_index: int) -> CameraNaming | None:
        folder, _, name = remote.rpartition("/")
        m = _NUMBERED.match(name)
        if m is None:
            return None
        return cls(folder or "/", m.group(1), len(m.group(2)), int(m.group(2)) - image_index, m.group(3))

    def name_of(self, image_index: int) -> str:
        return f"{self.prefix}{image_index + self.offset:0{self.width}d}{self.suffix}"


class FtpPhotoSource:
    """Downloads a capture's photo from the UAV over MAVLink FTP (one client per camera component),
    or from the camera's web server for an ``http(s)://`` file_url.

    A bare name is looked for under the storage root: ``/`` and its photo folders (DCIM-like names,
    and one level below them, e.g. ``/DCIM/100MEDIA``), listed with ListDirectory; the folder found
    is tried first for the camera's next photos. A capture without a usable URL is matched by the
    camera's numbering, learnt from its captures that had a name (`CameraNaming`)."""

    def __init__(self, link, make_client: Callable[[Callable[[bytes], None]], object], default_component: int):
        self.link = link
        self.default_component = default_component
        self._make_client = make_client
        self._clients: dict[tuple[int, int], object] = {}
        self._lock = threading.Lock()
        self._roots: dict[tuple[int, int], str] = {}
        self._naming: dict[tuple[int, int], CameraNaming] = {}
        self._last_kind = ""

    def client_for(self, system_id: int, component: int):
        with self._lock:
            key = (system_id, component)
            if key not in self._clients:
                self._clients[key] = self._make_client(
                    lambda payload, s=system_id, c=component: self.link.send_ftp(s, c, payload))
            return self._clients[key]

    def on_ftp_payload(self, system_id: int, component: int, payload: bytes) -> None:
        with self._lock:
            client = self._clients.get((system_id, component))
        if client is not None:
            client.on_payload(payload)

    @property
    def available(self) -> bool:
        return bool(self.link.link_up)

    @property
    def concurrency(self) -> int:
        """Photos worth fetching at once: 1 until an FTP pool has learnt its server's session limit
        (then that limit, so that a one-session camera still gets its photos in order), a few for a
        camera that gave http URLs."""
        if self._last_kind == "http":
            return HTTP_PARALLEL
        with self._lock:
            limits = [c.limit for c in self._clients.values() if getattr(c, "probed", False)]
        return min(limits) if limits else 1

    def fetch(self, cap: CameraImageCaptured, dest: Path, cancel: threading.Event,
              progress: Callable[[int, int], None] | None = None) -> None:
        where = parse_file_url(cap.file_url, self.default_component)
        self._last_kind = where.kind
        if where.kind == "http":
            http_download(where.path, dest, cancel)
            return
        key = (cap.system_id, where.component)
        client = self.client_for(*key)
        if where.kind == "relative" and key in self._roots:
            # The folder that held the last bare name, tried without a listing (a DCIM folder of a
            # thousand photos is some sixty ListDirectory packets); not there: search again.
            try:
                remote = _join(self._roots[key], where.path)
                client.download(remote, dest, progress=progress, cancel=cancel)
                self._learn(key, remote, cap.image_index)
                return
            except FtpFileNotFoundError:
                self._roots.pop(key, None)
        if where.kind == "ftp":
            remote = where.path
        elif where.kind == "relative":
            remote = self._find_relative(client, key, where.path)
        else:
            remote = self._find_by_numbering(client, key, cap)
        client.download(remote, dest, progress=progress, cancel=cancel)
        if where.kind != "none":
            self._learn(key, remote, cap.image_index)

    def _learn(self, key: tuple[int, int], remote: str, image_index: int) -> None:
        """Remember the camera's numbering from a photo that had a name (for captures without one)."""
        naming = CameraNaming.learn(remote, image_index)
        if naming is not None:
            self._naming[key] = naming

    def _find_relative(self, client, key: tuple[int, int], name: str) -> str:
        """The absolute path of a bare name, found by listing the storage root's photo folders."""
        for root in self._photo_folders(client):
            if self._listed(client, _join(root, _parent(name)), _leaf(name)):
                self._roots[key] = root
                return _join(root, name)
        raise PhotoSourceError(f"file_url {name!r} is a bare name and no such file is under the camera's "
                               f"storage root (/ and its photo folders)")

    def _find_by_numbering(self, client, key: tuple[int, int], cap: CameraImageCaptured) -> str:
        naming = self._naming.get(key)
        if naming is None:
            raise PhotoSourceError(f"capture {cap.image_index}: file_url {cap.file_url!r} names no file, and no "
                                   f"photo of this camera named one yet to learn its numbering from")
        name = naming.name_of(cap.image_index)
        if not self._listed(client, naming.folder, name):
            raise PhotoSourceError(f"capture {cap.image_index}: file_url {cap.file_url!r} names no file, and "
                                   f"{_join(naming.folder, name)} (the camera's numbering) is not on the camera")
        return _join(naming.folder, name)

    @staticmethod
    def _listed(client, folder: str, name: str) -> bool:
        try:
            entries = client.list_directory(folder)
        except SlopemapError:
            return False
        return any(not e.is_dir and e.name == name for e in entries)

    @staticmethod
    def _photo_folders(client) -> list[str]:
        """``/``, the DCIM-like folders in it and the folders one level below those."""
        folders = ["/"]
        try:
            top = [e.name for e in client.list_directory("/") if e.is_dir and e.name not in (".", "..")]
        except SlopemapError:
            return folders
        for name in top:
            if name.lower().startswith(PHOTO_FOLDER_HINTS):
                folders.append("/" + name)
                try:
                    folders += [f"/{name}/{e.name}" for e in client.list_directory("/" + name)
                                if e.is_dir and e.name not in (".", "..")]
                except SlopemapError:
                    continue
        return folders


def _join(folder: str, name: str) -> str:
    return (folder.rstrip("/") + "/" + name.lstrip("/")) if name else folder


def _parent(name: str) -> str:
    return name.rpartition("/")[0]


def _leaf(name: str) -> str:
    return name.rpartition("/")[2]


class DirectoryPhotoSource:
    """Photos copied from a folder (a mounted SD card or share), matched to captures by file name,
    else by modification time within `time_tolerance_s` of the capture time."""

    def __init__(self, directory: Path, time_tolerance_s: float = 2.0):
        self.directory = directory
        self.time_tolerance_s = time_tolerance_s

    @property
    def available(self) -> bool:
        return self.directory.is_dir()

    def find(self, cap: CameraImageCaptured) -> Path:
        wanted = local_photo_name(cap).split("_", 1)[1].lower() if cap.file_url.strip() else ""
        candidates = [p for p in self.directory.rglob("*") if p.is_file()]
        for p in candidates:
            if wanted and p.name.lower() == wanted:
                return p
        t = cap.time_utc_us / 1e6
        best = min(candidates, key=lambda p: abs(p.stat().st_mtime - t), default=None)
        if best is not None and abs(best.stat().st_mtime - t) <= self.time_tolerance_s:
            return best
        raise PhotoSourceError(f"no file named {wanted!r} or taken within {self.time_tolerance_s:g} s of the "
                               f"capture in {self.directory}")

    def fetch(self, cap: CameraImageCaptured, dest: Path, cancel: threading.Event, progress=None) -> None:
        src = self.find(cap)
        if src.stat().st_size == 0:
            raise PhotoSourceError(f"{src} is empty")
        tmp = dest.with_name(dest.name + ".part")
        shutil.copyfile(src, tmp)
        with open(tmp, "rb+") as f:
            os.fsync(f.fileno())
        if file_crc32(tmp) != file_crc32(src):
            tmp.unlink(missing_ok=True)
            raise PhotoSourceError(f"copy of {src} does not match the original (card removed?)")
        os.replace(tmp, dest)
        fsync_dir(dest.parent)


class LinkRate:
    """How fast the primary source has delivered photos: bytes over the wall time it was busy (parallel
    downloads overlap, so their seconds are not added up), for the slow-link estimate."""

    def __init__(self) -> None:
        self.bytes = 0
        self.busy_s = 0.0
        self.photos = 0

    def add(self, size: int, wall_s: float, photos: int) -> None:
        self.bytes += size
        self.busy_s += wall_s
        self.photos += photos

    def seconds_for(self, photos: int) -> float | None:
        """Estimated seconds to fetch ``photos`` more of the mean size so far; None before any."""
        if not self.photos or self.busy_s <= 0:
            return None
        return photos * (self.bytes / self.photos) / (self.bytes / self.busy_s) if self.bytes else None


class PhotoRetriever:
    """The worker. `wake()` after anything that may create work (a capture, a landing, link up).

    ``downloads`` photos are fetched at once (each `_fetch` on a thread of a small pool; a source such
    as `FtpPhotoSource` over a `FtpSessionPool` runs them on separate FTP sessions). The store and
    the events stay per photo: photo.downloaded with the done count at the moment it was stored.
    ``fallback`` (a `DirectoryPhotoSource`) with ``slow_link_fallback_s``: after the landing, when the
    photos left would take longer than that at the rate measured so far, they are taken from the
    fallback (a photo it lacks still comes over the link)."""

    def __init__(self, store: Store, flights_dir: Path, source, *, bus: EventBus,
                 on_images_complete: Callable[[str], None], request_missing: Callable[[int, int], None] | None = None,
                 max_attempts: int = 6, missing_request_interval_s: float = 2.0, max_missing_requests: int = 8,
                 retry_backoff_s: float = 2.0, space_backoff_s: float = 1.0, space_backoff_max_s: float = 30.0,
                 downloads: int = 1, fallback=None, slow_link_fallback_s: float = 0.0):
        self.downloads = max(1, downloads)
        self._pool = ThreadPoolExecutor(self.downloads, thread_name_prefix="photo-fetch") if self.downloads > 1 else None
        self._book = threading.Lock()
        self._closed = False
        """Set by `stop()` (under ``_book``): no more store writes from a fetch."""
        self.fallback = fallback
        self.slow_link_fallback_s = slow_link_fallback_s
        self.link_rate = LinkRate()
        self._fallback_flights: set[str] = set()
        self.store = store
        self.flights_dir = flights_dir
        self.source = source
        self.bus = bus
        self._on_images_complete = on_images_complete
        self._request_missing = request_missing
        self.max_attempts = max_attempts
        self.missing_request_interval_s = missing_request_interval_s
        self.max_missing_requests = max_missing_requests
        self.retry_backoff_s = retry_backoff_s
        self.space_backoff_s = space_backoff_s
        self.space_backoff_max_s = space_backoff_max_s
        self._space_waits: dict[tuple[str, int], int] = {}
        self._requests: dict[tuple[str, int], tuple[int, float]] = {}
        self._retry_at: dict[tuple[str, int], float] = {}
        self._wake = threading.Event()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="photo-retriever", daemon=True)
        self.last_loop_monotonic = 0.0

    def start(self) -> None:
        self._thread.start()

    def stop(self, timeout: float = 5.0) -> None:
        """Cancel the fetches in flight (`_stop` is their cancel event) and wait up to `timeout` for
        them: the worker waits for its batch. A fetch still running after that (a source deaf to the
        cancel) writes nothing to the store (`_closed`); its file, if it completes, is recorded by the
        next start, which finds it in place."""
        self._stop.set()
        self._wake.set()
        self._thread.join(timeout)
        if self._pool is not None:
            self._pool.shutdown(wait=False, cancel_futures=True)
        with self._book:  # after a store write in progress, before any later one
            self._closed = True

    @property
    def alive(self) -> bool:
        return self._thread.is_alive()

    def wake(self) -> None:
        self._wake.set()

    def _run(self) -> None:
        while not self._stop.is_set():
            self.last_loop_monotonic = time.monotonic()
            self._wake.clear()
            try:
                busy = self._work_once()
            except Exception:
                log.exception("photo retrieval step failed; retrying")
                busy = False
            if not busy:
                self._wake.wait(0.5)

    def _work_once(self) -> bool:
        """One pass over the open flights; True when something was done (so go again at once)."""
        did = False
        for flight in self.store.flights(COLLECTING_STATES):
            rows = self._skip_failed_shots(flight.id, self.store.captures(flight.id))
            self._request_missing_captures(flight, rows)
            due = [row for row in rows if row.status == "pending" and row.capture is not None
                   and time.monotonic() >= self._retry_at.get((flight.id, row.image_index), 0.0)]
            if due and self.source.available:
                self._fetch_all(flight, due, len(rows))
                did = True
            if self._stop.is_set():
                return did
            if flight.state == FlightState.LANDED:
                self._maybe_complete(flight.id)
        return did

    def _skip_failed_shots(self, flight_id: str, rows: list[CaptureRow]) -> list[CaptureRow]:
        """Captures the camera announced as failed (capture_result 0) are not taken: nothing to fetch."""
        failed = [r for r in rows if r.status == "pending" and r.capture is not None and not r.capture.ok]
        for r in failed:
            reason = f"the camera reported the shot as failed (capture_result {r.capture.capture_result})"
            self.store.photo_not_taken(flight_id, r.image_index, reason)
            self.bus.publish(PhotoNotTaken(flight=flight_id, image_index=r.image_index, requests=0, reason=reason))
        return self.store.captures(flight_id) if failed else rows

    def _request_missing_captures(self, flight, rows: list[CaptureRow]) -> None:
        now = time.monotonic()
        for row in rows:
            if row.capture is not None or row.status != "pending":
                continue
            key = (flight.id, row.image_index)
            count, last = self._requests.get(key, (0, 0.0))
            if now - last < self.missing_request_interval_s:
                continue
            if count >= self.max_missing_requests:
                reason = f"never answered after {count} requests: the camera took no photo there"
                self.store.photo_not_taken(flight.id, row.image_index, reason)
                self.bus.publish(PhotoNotTaken(flight=flight.id, image_index=row.image_index, requests=count,
                                               reason=reason))
                continue
            if self._request_missing is not None and self.source.available:
                self._request_missing(flight.system_id, row.image_index)
                self._requests[key] = (count + 1, now)
                self.bus.publish(PhotoCaptureRequested(flight=flight.id, image_index=row.image_index,
                                                       request=count + 1))

    def _fetch_all(self, flight, rows: list[CaptureRow], total: int) -> None:
        """Fetch ``rows``, ``downloads`` at a time; stop between photos when asked to."""
        flight_id, i = flight.id, 0
        while i < len(rows):
            if self._stop.is_set():
                return
            self._maybe_fall_back(flight, len(rows) - i)
            step = self.downloads
            if flight_id not in self._fallback_flights:  # learnt by the source as it goes
                step = max(1, min(step, getattr(self.source, "concurrency", step)))
            batch = rows[i:i + step]
            i += len(batch)
            t0 = time.monotonic()
            if self._pool is None or len(batch) == 1:
                sizes = [self._fetch(flight_id, row, total) for row in batch]
            else:
                futures = [self._pool.submit(self._fetch, flight_id, row, total) for row in batch]
                wait(futures)
                sizes = [f.result() for f in futures]
            got = [n for n in sizes if n]
            if got and flight_id not in self._fallback_flights:
                self.link_rate.add(sum(got), time.monotonic() - t0, len(got))

    def _maybe_fall_back(self, flight, left: int) -> None:
        """After the landing, switch this flight to the fallback source when the link is too slow."""
        if (self.fallback is None or not self.slow_link_fallback_s or flight.id in self._fallback_flights
                or flight.state != FlightState.LANDED or not self.fallback.available):
            return
        eta = self.link_rate.seconds_for(left)
        if eta is None or eta <= self.slow_link_fallback_s:
            return
        self._fallback_flights.add(flight.id)
        rate = self.link_rate.bytes / self.link_rate.busy_s / 1e6
        log.warning("flight %s: %d photo(s) left would take ~%.0f s over the link (%.2f MB/s), more than "
                    "images.slow_link_fallback_s = %g s; taking them from %s instead", flight.id, left, eta, rate,
                    self.slow_link_fallback_s, getattr(self.fallback, "directory", self.fallback))

    def _fetch_from_source(self, flight_id: str, cap: CameraImageCaptured, dest: Path) -> None:
        if flight_id in self._fallback_flights:
            try:
                self.fallback.fetch(cap, dest, self._stop)
                return
            except PhotoSourceError as e:
                log.info("flight %s: photo %d not in the fallback (%s); fetching it over the link",
                         flight_id, cap.image_index, e)
        self.source.fetch(cap, dest, self._stop)

    def _fetch(self, flight_id: str, row: CaptureRow, total: int) -> int:
        """Fetch one photo and record it; its size when done now (0: failed, or it was already here)."""
        cap = row.capture
        photos = self.flights_dir / flight_id / "photos"
        dest = photos / local_photo_name(cap)
        key = (flight_id, row.image_index)
        t0 = time.monotonic()
        fetched = False
        try:
            photos.mkdir(parents=True, exist_ok=True)
            if not dest.exists():
                self._fetch_from_source(flight_id, cap, dest)
                fetched = True
            size, crc = file_crc32(dest)
        except Exception as e:  # every failure is retried, then reported; never marked done
            if self._stop.is_set():
                # Cancelled by stop(): not the photo's failure, so no attempt counted; the partial
                # file is kept for the next start to resume.
                log.debug("flight %s: photo %d not fetched: stopping (%s)", flight_id, row.image_index, e)
            elif is_disk_full(e):
                self._wait_for_space(flight_id, row.image_index, photos, e)
            else:
                self._attempt_failed(flight_id, row, dest, e)
            return 0
        self._space_waits.pop(key, None)
        dt = time.monotonic() - t0
        with self._book:  # the done count and its event in the order photos were stored
            if self._closed:
                return 0
            self.store.photo_done(flight_id, row.image_index, str(dest), size, crc)
            discard_partial(dest)
            done = sum(1 for r in self.store.captures(flight_id) if r.status == "done")
            self.bus.publish(PhotoDownloaded(flight=flight_id, image_index=row.image_index, size=size,
                                             seconds=round(dt, 3), done=done, total=total, path=dest))
        return size if fetched else 0

    def _attempt_failed(self, flight_id: str, row: CaptureRow, dest: Path, e: Exception) -> None:
        key = (flight_id, row.image_index)
        give_up = row.attempts + 1 >= self.max_attempts
        with self._book:
            if self._closed:
                return
            self.store.photo_attempt_failed(flight_id, row.image_index, f"{type(e).__name__}: {e}", give_up)
        self._retry_at[key] = time.monotonic() + self.retry_backoff_s * (row.attempts + 1)
        if give_up:
            discard_partial(dest)
        kind = PhotoFailed if give_up else PhotoRetry
        self.bus.publish(kind(flight=flight_id, image_index=row.image_index, attempt=row.attempts + 1,
                              reason=f"{type(e).__name__}: {e}"))

    def _wait_for_space(self, flight_id: str, image_index: int, photos: Path, e: Exception) -> None:
        """The disk is full: no attempt counted, the partial file kept, the photo tried again later."""
        key = (flight_id, image_index)
        waits = self._space_waits[key] = self._space_waits.get(key, 0) + 1
        delay = min(self.space_backoff_max_s, self.space_backoff_s * 2 ** (waits - 1))
        self._retry_at[key] = time.monotonic() + delay
        try:
            free_mib = shutil.disk_usage(photos if photos.is_dir() else self.flights_dir).free / 2**20
        except OSError:
            free_mib = 0.0
        self.bus.publish(PhotoWaitingForSpace(flight=flight_id, image_index=image_index, free_mib=round(free_mib, 1),
                                              retry_in_s=round(delay, 2), reason=f"{type(e).__name__}: {e}"))

    def _maybe_complete(self, flight_id: str) -> None:
        rows = self.store.captures(flight_id)
        if any(r.status == "pending" for r in rows):
            return
        failed = [r.image_index for r in rows if r.status == "failed"]
        not_taken = sum(1 for r in rows if r.status == "not_taken")
        reason = f"{len(failed)} photo(s) could not be retrieved: {failed}" if failed else ""
        self.store.set_flight_state(flight_id, FlightState.IMAGES_COMPLETE, reason)
        self.bus.publish(ImagesComplete(flight=flight_id, photos=sum(1 for r in rows if r.status == "done"),
                                        failed=len(failed), not_taken=not_taken))
        self._on_images_complete(flight_id)
