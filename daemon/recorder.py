"""Continuous MCAP recording and crash recovery.

Concurrency model: producers (serial readers, the MAVLink link, the daemon) call
:meth:`McapRecorder.write`, which only puts the message on a bounded queue and never waits; one
dedicated writer thread owns the :class:`mcap.writer.Writer` and the open file. A slow or full disk
therefore costs queued messages (counted in ``dropped`` and logged), never a stalled serial reader.

Durability: the file being written is ``NAME.mcap.active``. About once a second the writer thread
finishes the open chunk (``Writer.flush()``) and fsyncs, so a crash or power cut loses at most the
last second. A finished file gets its summary, is fsynced and renamed to ``NAME.mcap``. Leftover
``.active`` files are turned into valid indexed files by :func:`recover_active_files`, which the
daemon runs before it starts recording.
"""

from __future__ import annotations

import errno
import fcntl
import itertools
import logging
import os
import queue
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from datetime import datetime, timezone
from importlib import metadata as importlib_metadata
from pathlib import Path
from typing import IO, Literal

from mcap.records import Attachment, Channel, Header, Message, Metadata, Schema
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, Writer

from ..core.atomic import fsync_dir
from ..core.errors import SlopemapError
from ..core.schemas import ChannelSpec, encode_json

__all__ = [
    "ACTIVE_SUFFIX",
    "CORRUPT_SUFFIX",
    "FINISHED_SUFFIX",
    "Compression",
    "McapRecorder",
    "RecorderError",
    "RecorderStats",
    "RecoveryError",
    "RecoveryResult",
    "EventRecorder",
    "recover_active_files",
]

logger = logging.getLogger(__name__)

FINISHED_SUFFIX = ".mcap"
ACTIVE_SUFFIX = ".mcap.active"
CORRUPT_SUFFIX = ".mcap.corrupt"
_TMP_SUFFIX = ".mcap.tmp"

MAX_CHUNK_SIZE = 1024 * 1024
Compression = Literal["zstd", "lz4", "none"]
_COMPRESSION = {
    "zstd": CompressionType.ZSTD,
    "lz4": CompressionType.LZ4,
    "none": CompressionType.NONE,
}

_DROP_WARNING_INTERVAL_S = 5.0
# Items the writer thread takes per wake-up; bounds how long it goes without checking the clock.
_BATCH = 512
_COALESCE_S = 0.02


class RecorderError(SlopemapError):
    """The recorder was misconfigured or misused, or could not shut down cleanly."""


class RecoveryError(SlopemapError):
    """Leftover recordings could not be examined at all (e.g. the directory is not a directory)."""


@dataclass(frozen=True)
class RecorderStats:
    """A consistent snapshot of the recorder's counters, for health reporting.

    ``messages``/``bytes`` count what reached an MCAP file (payload bytes); ``dropped`` counts
    messages refused because the queue was full, the recorder was stopped, or the disk failed.
    """

    messages: int
    bytes: int
    dropped: int
    files_finished: int
    current_path: Path | None
    last_flush_monotonic: float | None
    last_write_monotonic: float | None
    error: str | None
    queue_depth: int
    write_errors: int
    dropped_by_topic: Mapping[str, int] = field(default_factory=dict)
    """``dropped`` per topic (only topics that lost messages), so the health can say whether IMU
    frames were among them (``/imu``, ``/imu/raw``)."""


@dataclass(frozen=True)
class RecoveryResult:
    """What :func:`recover_active_files` did with one leftover ``.active`` file.

    ``path`` is where the data now lives: the recovered ``.mcap``, the quarantined ``.corrupt``,
    or the untouched ``.active`` when rewriting failed (``quarantined`` False, ``messages`` 0).
    """

    source: Path
    path: Path
    messages: int
    last_log_time_ns: int | None
    quarantined: bool
    reason: str


def _library_identifier() -> str:
    def version(dist: str) -> str:
        try:
            return importlib_metadata.version(dist)
        except importlib_metadata.PackageNotFoundError:
            return "unknown"

    return f"slopemap/{version('slopemap')} mcap-python/{version('mcap')}"


class _RecordingFile:
    """The byte sink under the mcap Writer: counts bytes and fsyncs.

    Kept as a small class so that the one place that touches the disk is explicit (and can be
    made slow or failing in tests).
    """

    def __init__(self, path: Path) -> None:
        self.path = path
        # "x": never truncate an existing recording, even if two recorders share a prefix.
        self._file: IO[bytes] = open(path, "xb")
        self.bytes_written = 0
        try:
            # A held lock tells recover_active_files that this .active is live, not left over.
            fcntl.flock(self._file.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            self._file.close()
            raise

    def write(self, data: bytes) -> int:
        self._file.write(data)
        self.bytes_written += len(data)
        return len(data)

    def tell(self) -> int:
        return self.bytes_written

    def flush(self) -> None:
        self._file.flush()

    def fsync(self) -> None:
        self._file.flush()
        os.fsync(self._file.fileno())

    def close(self) -> None:
        self._file.close()


class _OpenFile:
    """Per-file writer state: the Writer and this file's channel/schema ids."""

    def __init__(self, sink: _RecordingFile, writer: Writer, opened_monotonic: float) -> None:
        self.sink = sink
        self.writer = writer
        self.opened_monotonic = opened_monotonic
        self.channel_ids: dict[int, int] = {}
        self.schema_ids: dict[tuple[str, str, bytes], int] = {}
        self.messages = 0
        # Uncompressed bytes added since the sink last grew: the Writer holds them in its open
        # chunk, and the size split must count them or small split sizes would overshoot.
        self.pending_bytes = 0
        self.last_sink_bytes = 0
        self.dirty = False

    def estimated_size(self) -> int:
        return self.sink.bytes_written + self.pending_bytes


_Item = tuple[int, int, bytes, int]
_WAKE = object()


class _FlushRequest:
    """Queued behind everything written before it: when the writer takes it, all of that is in the
    file; the writer flushes and sets `done`."""

    __slots__ = ("done",)

    def __init__(self) -> None:
        self.done = threading.Event()


def _check_settings(*, prefix: str, split_seconds: float, split_bytes: int, compression: str, chunk_size: int,
                    flush_interval_s: float, queue_size: int, retry_interval_s: float) -> None:
    """Raise `RecorderError` for the first setting a recorder cannot work with."""
    if not prefix or "/" in prefix or prefix.startswith("."):
        raise RecorderError(f"prefix must be a plain file name part, got {prefix!r}")
    if not split_seconds > 0:
        raise RecorderError(f"split_seconds must be > 0, got {split_seconds!r}")
    if not split_bytes > 0:
        raise RecorderError(f"split_bytes must be > 0, got {split_bytes!r}")
    if compression not in _COMPRESSION:
        raise RecorderError(f"compression must be one of {sorted(_COMPRESSION)}, got {compression!r}")
    if not 0 < chunk_size <= MAX_CHUNK_SIZE:
        raise RecorderError(f"chunk_size must be in (0, {MAX_CHUNK_SIZE}], got {chunk_size!r}")
    if not flush_interval_s > 0:
        raise RecorderError(f"flush_interval_s must be > 0, got {flush_interval_s!r}")
    if queue_size < 1:
        raise RecorderError(f"queue_size must be >= 1, got {queue_size!r}")
    if not retry_interval_s > 0:
        raise RecorderError(f"retry_interval_s must be > 0, got {retry_interval_s!r}")


def _checked_metadata(metadata: Mapping[str, Mapping[str, str]] | None) -> dict[str, dict[str, str]]:
    checked: dict[str, dict[str, str]] = {}
    for name, record in (metadata or {}).items():
        if not isinstance(name, str) or not all(
            isinstance(k, str) and isinstance(v, str) for k, v in record.items()
        ):
            raise RecorderError(f"metadata {name!r}: names, keys and values must all be str")
        checked[name] = dict(record)
    return checked


class McapRecorder:
    """Continuous MCAP recorder with one writer thread, split by duration and size.

    Files are ``<prefix>_<UTC YYYYmmddTHHMMSSZ>[_NNN].mcap.active`` in ``directory`` while
    written and ``... .mcap`` once finished. Every file carries all channels (registered so far)
    and all ``metadata`` records, so each one is self-contained.

    ``on_file_finished(path)`` runs in the writer thread after each rename to ``.mcap``; keep it
    quick (hand the path to another thread) or the queue fills while it runs.

    On a write error (e.g. ENOSPC) the writer logs it, records ``error``, abandons the broken file
    as ``.active`` (recovered on the next start), drops (and counts) messages and retries opening
    a new file every ``retry_interval_s``. Finished files are never touched.
    """

    def __init__(
        self,
        directory: Path,
        *,
        prefix: str,
        split_seconds: float = 600,
        split_bytes: int = 256 * 1024 * 1024,
        compression: Compression = "zstd",
        chunk_size: int = MAX_CHUNK_SIZE,
        flush_interval_s: float = 1.0,
        queue_size: int = 20000,
        metadata: Mapping[str, Mapping[str, str]] | None = None,
        profile: str = "",
        on_file_finished: Callable[[Path], None] | None = None,
        retry_interval_s: float = 5.0,
    ) -> None:
        _check_settings(prefix=prefix, split_seconds=split_seconds, split_bytes=split_bytes,
                        compression=compression, chunk_size=chunk_size, flush_interval_s=flush_interval_s,
                        queue_size=queue_size, retry_interval_s=retry_interval_s)
        checked_metadata = _checked_metadata(metadata)

        self.directory = Path(directory)
        self.prefix = prefix
        self.split_seconds = float(split_seconds)
        self.split_bytes = int(split_bytes)
        self.compression: Compression = compression
        self.chunk_size = int(chunk_size)
        self.flush_interval_s = float(flush_interval_s)
        self.retry_interval_s = float(retry_interval_s)
        self.metadata = checked_metadata
        self.profile = profile
        self.on_file_finished = on_file_finished
        self._library = _library_identifier()

        self._queue: queue.Queue[_Item | object] = queue.Queue(maxsize=queue_size)
        self._lock = threading.Lock()  # guards _channels and the counters below; held briefly
        self._channels: dict[int, ChannelSpec] = {}
        self._thread: threading.Thread | None = None
        self._accepting = True
        self._stopping = threading.Event()

        self._messages = 0
        self._bytes = 0
        self._dropped = 0
        self._dropped_unreported = 0
        self._dropped_by_topic: dict[str, int] = {}
        self._last_drop_warning = -float("inf")
        self._files_finished = 0
        self._current_path: Path | None = None
        self._last_flush: float | None = None
        self._last_write: float | None = None
        self._error: str | None = None
        self._write_errors = 0

        # Writer-thread state.
        self._file: _OpenFile | None = None
        self._retry_at = 0.0

    # ---------------------------------------------------------------- producer-facing API

    def add_channel(self, spec: ChannelSpec) -> int:
        """Register a channel; returns the id to pass to :meth:`write`.

        Thread-safe, before or after :meth:`start`. Adding an identical spec again returns the
        same id; the same topic with a different spec is refused (the files could not tell the
        two apart).
        """
        if not isinstance(spec, ChannelSpec):
            raise RecorderError(f"add_channel needs a ChannelSpec, got {type(spec).__name__}")
        with self._lock:
            for channel_id, existing in self._channels.items():
                if existing.topic == spec.topic:
                    if existing == spec:
                        return channel_id
                    raise RecorderError(f"topic {spec.topic!r} is already registered with another schema")
            channel_id = len(self._channels) + 1
            self._channels[channel_id] = spec
            return channel_id

    def write(
        self, channel_id: int, log_time_ns: int, data: bytes, publish_time_ns: int | None = None
    ) -> bool:
        """Queue one message; never blocks. Returns False when the message was dropped.

        True means accepted into the queue (written by the writer thread unless the disk fails,
        which is then counted as dropped too). Messages queued before :meth:`start` are written
        once it starts.
        """
        if channel_id not in self._channels:
            raise RecorderError(f"unknown channel id {channel_id!r}; call add_channel first")
        if not isinstance(data, bytes):
            if isinstance(data, (bytearray, memoryview)):
                data = bytes(data)
            else:
                raise TypeError(f"message data must be bytes, got {type(data).__name__}")
        publish = log_time_ns if publish_time_ns is None else publish_time_ns
        if self._accepting:
            try:
                self._queue.put_nowait((channel_id, int(log_time_ns), data, int(publish)))
                return True
            except queue.Full:
                pass
        self._count_dropped(1, "queue full" if self._accepting else "recorder stopped", (channel_id,))
        return False

    def flush_now(self, timeout_s: float) -> bool:
        """Flush everything written before this call to the file (readable by `iter_recorded`) now,
        instead of at the next `flush_interval_s`; True once done, False when the queue is full or the
        writer did not get there within `timeout_s` (the caller then waits the interval out)."""
        if not self.alive:
            return False
        req = _FlushRequest()
        try:
            self._queue.put_nowait(req)
        except queue.Full:
            return False
        return req.done.wait(timeout_s)

    def snapshot(self) -> RecorderStats:
        """A copy of the counters; safe to call from any thread."""
        with self._lock:
            return RecorderStats(
                messages=self._messages,
                bytes=self._bytes,
                dropped=self._dropped,
                files_finished=self._files_finished,
                current_path=self._current_path,
                last_flush_monotonic=self._last_flush,
                last_write_monotonic=self._last_write,
                error=self._error,
                queue_depth=self._queue.qsize(),
                write_errors=self._write_errors,
                dropped_by_topic=dict(self._dropped_by_topic),
            )

    @property
    def alive(self) -> bool:
        """Whether the writer thread runs (for the watchdog: a dead writer means nothing is saved)."""
        return self._thread is not None and self._thread.is_alive()

    @property
    def stats(self) -> RecorderStats:
        """Same as :meth:`snapshot`."""
        return self.snapshot()

    # ---------------------------------------------------------------- lifecycle

    def start(self) -> None:
        """Create the directory and start the writer thread (which opens the first file)."""
        if self._thread is not None:
            raise RecorderError("recorder already started (a recorder runs once)")
        try:
            self.directory.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise RecorderError(f"cannot create recording directory {self.directory}: {exc}") from exc
        if not os.access(self.directory, os.W_OK | os.X_OK):
            raise RecorderError(f"recording directory {self.directory} is not writable")
        self._thread = threading.Thread(target=self._run, name="mcap-writer", daemon=True)
        self._thread.start()

    def stop(self, timeout: float = 10.0) -> None:
        """Refuse new messages, write everything queued, finish and rename the current file.

        Raises :class:`RecorderError` if the writer thread does not finish within ``timeout``
        (e.g. a hung disk); the file then stays ``.active`` for recovery.
        """
        self._accepting = False
        if self._thread is None:
            dropped = self._discard_queue()
            if dropped:
                self._count_dropped(dropped, "recorder stopped before it started")
            return
        self._stopping.set()
        try:
            self._queue.put_nowait(_WAKE)
        except queue.Full:
            pass  # the writer is busy with a full queue and will see _stopping when it drains
        self._thread.join(timeout)
        if self._thread.is_alive():
            raise RecorderError(
                f"writer thread did not finish within {timeout} s "
                f"({self._queue.qsize()} messages still queued); "
                f"{self._current_path} stays .active for recovery"
            )
        # A producer that passed the _accepting check just before stop() can still have queued.
        late = self._discard_queue()
        if late:
            self._count_dropped(late, "arrived while the recorder stopped")

    def __enter__(self) -> McapRecorder:
        self.start()
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.stop()

    # ---------------------------------------------------------------- drop accounting

    def _count_dropped(self, count: int, why: str, channel_ids: Sequence[int] = ()) -> None:
        """Count `count` lost messages; `channel_ids` (one per message, where known) per topic."""
        now = time.monotonic()
        with self._lock:
            self._dropped += count
            for cid in channel_ids:
                spec = self._channels.get(cid)
                topic = spec.topic if spec is not None else "?"
                self._dropped_by_topic[topic] = self._dropped_by_topic.get(topic, 0) + 1
            self._dropped_unreported += count
            if now - self._last_drop_warning < _DROP_WARNING_INTERVAL_S:
                return
            self._last_drop_warning = now
            unreported, self._dropped_unreported = self._dropped_unreported, 0
            total = self._dropped
        logger.warning(
            "recorder dropped %d message(s) (%s); %d dropped in total", unreported, why, total
        )

    def _discard_queue(self) -> int:
        count = 0
        while True:
            try:
                item = self._queue.get_nowait()
            except queue.Empty:
                return count
            if isinstance(item, _FlushRequest):
                item.done.set()
            elif item is not _WAKE:
                count += 1

    # ---------------------------------------------------------------- writer thread

    def _run(self) -> None:
        next_flush = time.monotonic() + self.flush_interval_s
        self._guarded(self._open_file)
        while True:
            now = time.monotonic()
            try:
                item = self._queue.get(timeout=max(0.0, min(next_flush - now, self.flush_interval_s)))
            except queue.Empty:
                item = None
            batch: list[_Item] = []
            flushes: list[_FlushRequest] = []
            while item is not None:
                if isinstance(item, _FlushRequest):
                    flushes.append(item)
                    break  # what follows it is not asked for: written at the next round
                if item is not _WAKE:
                    batch.append(item)  # type: ignore[arg-type]
                if len(batch) >= _BATCH:
                    break
                try:
                    item = self._queue.get_nowait()
                except queue.Empty:
                    item = None
            if batch:
                self._guarded(self._write_batch, batch)
            if flushes:
                self._answer_flushes(flushes)
            elif batch:
                if len(batch) < _BATCH and not self._stopping.is_set():
                    # Let messages pile up briefly: waking per message costs far more CPU than the
                    # writing does at sensor rates (100s of small messages per second).
                    self._stopping.wait(_COALESCE_S)
            now = time.monotonic()
            if self._file is None and now >= self._retry_at and not self._stopping.is_set():
                self._guarded(self._open_file)
            if self._file is not None and self._should_split(now):
                self._guarded(self._rotate)
            if now >= next_flush:
                if self._file is not None and self._file.dirty:
                    self._guarded(self._flush)
                next_flush = now + self.flush_interval_s
            if self._stopping.is_set() and self._queue.empty():
                break
        if self._file is not None:
            if self._file.messages:
                self._guarded(self._finish_file)
            else:
                self._guarded(self._discard_empty_file)

    def _answer_flushes(self, flushes: list[_FlushRequest]) -> None:
        if self._file is not None and self._file.dirty:
            self._guarded(self._flush)
        for req in flushes:
            req.done.set()

    def _guarded(self, step: Callable[..., None], *args: object) -> None:
        """Run one writer step; any failure abandons the current file instead of the thread.

        The catch is deliberately broad: if the writer thread died, the queue would fill and every
        later message would be lost. Each failure is logged (with its traceback once per failure
        streak) and kept in stats.
        """
        try:
            step(*args)
        except Exception as exc:  # noqa: BLE001 - see docstring
            self._fail(exc)

    def _fail(self, exc: BaseException) -> None:
        path = self._file.sink.path if self._file is not None else self._current_path
        if isinstance(exc, OSError) and exc.errno == errno.ENOSPC:
            what = "disk full"
        else:
            what = "write error"
        message = f"{what} on {path}: {type(exc).__name__}: {exc}"
        logger.error(
            "RECORDING FAILED: %s; messages are being dropped, retrying in %g s "
            "(the partial file stays .active and is recovered on the next start)",
            message,
            self.retry_interval_s,
            # The traceback once per failure streak; retries on a full disk would repeat it.
            exc_info=exc if self._error is None else None,
        )
        if self._file is not None:
            try:
                self._file.sink.close()
            except OSError:
                pass  # already failing; the original error is what matters
            if self._file.messages == 0:
                _remove_quietly(self._file.sink.path)
            self._file = None
        with self._lock:
            self._error = message
            self._write_errors += 1
            self._current_path = None
        self._retry_at = time.monotonic() + self.retry_interval_s

    def _open_file(self) -> None:
        sink = self._create_sink()
        with self._lock:
            self._current_path = sink.path
        try:
            writer = Writer(sink, chunk_size=self.chunk_size, compression=_COMPRESSION[self.compression])
            writer.start(profile=self.profile, library=self._library)
            for name, record in self.metadata.items():
                writer.add_metadata(name, record)
            opened = _OpenFile(sink, writer, time.monotonic())
            self._file = opened
            self._register_new_channels(opened)
            writer.flush()
            sink.fsync()
            fsync_dir(self.directory)
        except BaseException:
            # Nothing was recorded in it yet: remove it, or retries on a full disk would leave an
            # empty .active behind every retry_interval_s.
            self._file = None
            try:
                sink.close()
            except OSError:
                pass  # the error being raised is the one to report
            _remove_quietly(sink.path)
            raise
        resumed = self._error is not None
        with self._lock:
            self._error = None
        if resumed:
            logger.warning("recording resumed in %s", sink.path)
        else:
            logger.info("recording to %s", sink.path)

    def _create_sink(self) -> _RecordingFile:
        stamp = datetime.now(timezone.utc).strftime("%Y%m%dT%H%M%SZ")
        for index in range(1000):
            stem = f"{self.prefix}_{stamp}" + (f"_{index:03d}" if index else "")
            taken = any(
                (self.directory / (stem + suffix)).exists()
                for suffix in (FINISHED_SUFFIX, CORRUPT_SUFFIX, _TMP_SUFFIX)
            )
            if taken:
                continue
            try:
                return _RecordingFile(self.directory / (stem + ACTIVE_SUFFIX))
            except FileExistsError:
                continue
        raise RecorderError(f"no free file name for {self.prefix}_{stamp} in {self.directory}")

    def _register_new_channels(self, opened: _OpenFile) -> None:
        # Ascending id order in every file keeps the MCAP channel ids equal to ours.
        with self._lock:
            pending = [(cid, spec) for cid, spec in self._channels.items() if cid not in opened.channel_ids]
        for channel_id, spec in sorted(pending, key=lambda pair: pair[0]):
            key = (spec.schema_name, spec.schema_encoding, spec.schema_data)
            schema_id = opened.schema_ids.get(key)
            if schema_id is None:
                schema_id = opened.writer.register_schema(spec.schema_name, spec.schema_encoding, spec.schema_data)
                opened.schema_ids[key] = schema_id
            opened.channel_ids[channel_id] = opened.writer.register_channel(
                topic=spec.topic, message_encoding=spec.message_encoding, schema_id=schema_id
            )

    def _write_batch(self, batch: list[_Item]) -> None:
        """Hand a batch to the Writer, splitting by size between any two messages."""
        position = 0
        while position < len(batch):
            opened = self._file
            if opened is None:
                self._count_dropped(len(batch) - position, "no file open after a write error",
                                    [item[0] for item in batch[position:]])
                return
            position, failure = self._add_messages(opened, batch, position)
            if failure is not None:
                self._fail(failure)
                position += 1  # the message being added when the disk failed
                self._count_dropped(1, "write error", (batch[position - 1][0],))
            elif opened.estimated_size() >= self.split_bytes:
                self._guarded(self._rotate)

    def _add_messages(
        self, opened: _OpenFile, batch: list[_Item], position: int
    ) -> tuple[int, Exception | None]:
        """Add from ``position`` until the batch ends or the file is full; returns the next position.

        A failure is returned, not raised, so the counters still account for what was added.
        """
        start = position
        payload = 0
        failure: Exception | None = None
        try:
            while position < len(batch):
                channel_id, log_time, data, publish_time = batch[position]
                file_channel = opened.channel_ids.get(channel_id)
                if file_channel is None:
                    self._register_new_channels(opened)
                    file_channel = opened.channel_ids[channel_id]
                opened.writer.add_message(
                    channel_id=file_channel, log_time=log_time, data=data, publish_time=publish_time
                )
                position += 1
                payload += len(data)
                if opened.sink.bytes_written != opened.last_sink_bytes:
                    opened.last_sink_bytes = opened.sink.bytes_written
                    opened.pending_bytes = 0
                opened.pending_bytes += len(data) + 31  # + Message record overhead
                if opened.estimated_size() >= self.split_bytes:
                    break
        except Exception as exc:  # noqa: BLE001 - handed to _fail by the caller
            failure = exc
        written = position - start
        opened.messages += written
        opened.dirty = opened.dirty or written > 0
        with self._lock:
            self._messages += written
            self._bytes += payload
            if written:
                self._last_write = time.monotonic()
        return position, failure

    def _should_split(self, now: float) -> bool:
        opened = self._file
        assert opened is not None
        if opened.messages == 0:
            return False  # never leave behind empty files, however long the quiet spell
        return (
            now - opened.opened_monotonic >= self.split_seconds
            or opened.estimated_size() >= self.split_bytes
        )

    def _flush(self) -> None:
        opened = self._file
        assert opened is not None
        opened.writer.flush()
        opened.sink.fsync()
        opened.dirty = False
        with self._lock:
            self._last_flush = time.monotonic()

    def _discard_empty_file(self) -> None:
        # A file opened by the last split (or a recorder that never got a message) holds no
        # data: finishing it would only leave an empty recording behind.
        opened = self._file
        assert opened is not None
        self._file = None
        opened.sink.close()
        opened.sink.path.unlink()
        with self._lock:
            self._current_path = None
        logger.info("removed %s: no messages were recorded in it", opened.sink.path)

    def _rotate(self) -> None:
        self._finish_file()
        self._open_file()

    def _finish_file(self) -> None:
        opened = self._file
        assert opened is not None
        opened.writer.finish()
        opened.sink.fsync()
        active = opened.sink.path
        final = active.with_name(active.name[: -len(ACTIVE_SUFFIX)] + FINISHED_SUFFIX)
        # Rename while still holding the lock so recovery can never pick up a half-renamed file.
        os.replace(active, final)
        fsync_dir(self.directory)
        opened.sink.close()
        self._file = None
        with self._lock:
            self._files_finished += 1
            self._current_path = None
            self._last_flush = time.monotonic()
        logger.info("finished %s (%d messages)", final, opened.messages)
        if self.on_file_finished is not None:
            try:
                self.on_file_finished(final)
            except Exception:  # noqa: BLE001 - a consumer's bug must not stop recording
                logger.exception("on_file_finished callback failed for %s", final)


# ==================================================================================== recovery


def recover_active_files(directory: Path) -> list[RecoveryResult]:
    """Turn every leftover ``*.mcap.active`` in ``directory`` into a valid indexed ``.mcap``.

    Reads each file with :class:`StreamReader` as far as it is readable (a crash leaves the open
    chunk truncated; ``make_reader`` cannot open a file without footer at all), rewrites the
    schemas, channels, metadata, attachments and messages into ``NAME.mcap`` via ``NAME.mcap.tmp``
    and deletes the ``.active``. A file with no valid magic or no complete message is moved to
    ``NAME.mcap.corrupt``: quarantined for a human, never deleted. Files locked by a running
    recorder are skipped. Per-file failures are logged and reported, never raised.
    """
    directory = Path(directory)
    if not directory.exists():
        return []
    if not directory.is_dir():
        raise RecoveryError(f"{directory} is not a directory")
    results = []
    for active in sorted(directory.glob("*" + ACTIVE_SUFFIX)):
        result = _recover_one(active)
        if result is not None:
            results.append(result)
    return results


class _NothingRecoverable(Exception):
    """Internal: the file holds no complete message (quarantine it)."""


def _recover_one(active: Path) -> RecoveryResult | None:
    stem = active.name[: -len(ACTIVE_SUFFIX)]
    final = active.with_name(stem + FINISHED_SUFFIX)
    tmp = active.with_name(stem + _TMP_SUFFIX)
    try:
        with open(active, "rb") as source:
            try:
                fcntl.flock(source.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                logger.info("skipping %s: a running recorder is writing it", active)
                return None
            messages, last_log_time, reason = _rewrite(source, tmp, active)
            os.replace(tmp, final)
            fsync_dir(active.parent)
        active.unlink()
        fsync_dir(active.parent)
    except _NothingRecoverable as exc:
        _remove_quietly(tmp)
        return _quarantine(active, str(exc))
    except OSError as exc:
        _remove_quietly(tmp)
        logger.error("could not recover %s: %s; left in place for a later try", active, exc)
        return RecoveryResult(active, active, 0, None, False, f"recovery failed: {exc}")
    logger.warning(
        "recovered %s: %d messages up to log_time %s (%s)", final, messages, last_log_time, reason
    )
    return RecoveryResult(active, final, messages, last_log_time, False, reason)


class _Copier:
    """Copies records of a damaged file into a new writer, renumbering schemas and channels."""

    def __init__(self, writer: Writer) -> None:
        self.writer = writer
        self.schema_ids: dict[int, int] = {}
        self.channel_ids: dict[int, int] = {}
        self.messages = 0
        self.orphans = 0
        self.last_log_time: int | None = None

    def copy(self, record: object) -> None:
        w = self.writer
        if isinstance(record, Schema):
            if record.id not in self.schema_ids:
                self.schema_ids[record.id] = w.register_schema(record.name, record.encoding, record.data)
        elif isinstance(record, Channel):
            if record.id not in self.channel_ids:
                self.channel_ids[record.id] = w.register_channel(
                    topic=record.topic,
                    message_encoding=record.message_encoding,
                    schema_id=self.schema_ids.get(record.schema_id, 0),
                    metadata=record.metadata,
                )
        elif isinstance(record, Message):
            self._copy_message(record)
        elif isinstance(record, Metadata):
            w.add_metadata(record.name, record.metadata)
        elif isinstance(record, Attachment):
            w.add_attachment(record.create_time, record.log_time, record.name, record.media_type, record.data)

    def _copy_message(self, record: Message) -> None:
        channel = self.channel_ids.get(record.channel_id)
        if channel is None:
            self.orphans += 1
            return
        self.writer.add_message(
            channel_id=channel,
            log_time=record.log_time,
            data=record.data,
            publish_time=record.publish_time,
            sequence=record.sequence,
        )
        self.messages += 1
        if self.last_log_time is None or record.log_time > self.last_log_time:
            self.last_log_time = record.log_time

    def copy_all(self, records) -> str:
        """Copy until the records end or break; returns why the copy ended."""
        try:
            for record in records:
                self.copy(record)
        except OSError:
            raise  # our own output failed (e.g. ENOSPC): not the source's fault
        except Exception as exc:  # noqa: BLE001 - the truncated tail fails in many ways
            return f"truncated: {type(exc).__name__}: {exc}".rstrip(": ")
        return "finished file (footer present)"


def _rewrite(source: IO[bytes], tmp: Path, active: Path) -> tuple[int, int | None, str]:
    """Stream the readable records of ``source`` into a new indexed file at ``tmp``."""
    reader = StreamReader(source, validate_crcs=True)
    records = reader.records
    try:
        first = next(records)
    except Exception as exc:  # noqa: BLE001 - any failure here means "not an MCAP file"
        raise _NothingRecoverable(f"no valid MCAP header: {type(exc).__name__}: {exc}") from exc
    header = first if isinstance(first, Header) else Header(profile="", library="")

    with open(tmp, "wb") as out:
        writer = Writer(out, compression=CompressionType.ZSTD)
        writer.start(profile=header.profile, library=f"{header.library}; recovered by slopemap")
        copier = _Copier(writer)
        pending: list[object] = [] if isinstance(first, Header) else [first]
        reason = copier.copy_all(itertools.chain(pending, records))
        if copier.messages == 0:
            raise _NothingRecoverable(f"no complete message ({reason})")
        if copier.orphans:
            reason += f"; {copier.orphans} messages without a channel skipped"
        writer.add_metadata(
            "slopemap.recovery",
            {
                "source": active.name,
                "reason": reason,
                "messages": str(copier.messages),
                "recovered_at": datetime.now(timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ"),
            },
        )
        writer.finish()
        out.flush()
        os.fsync(out.fileno())
    return copier.messages, copier.last_log_time, reason


def _quarantine(active: Path, reason: str) -> RecoveryResult:
    stem = active.name[: -len(ACTIVE_SUFFIX)]
    target = active.with_name(stem + CORRUPT_SUFFIX)
    index = 1
    while target.exists():
        target = active.with_name(f"{stem}{CORRUPT_SUFFIX}.{index}")
        index += 1
    try:
        os.replace(active, target)
        fsync_dir(active.parent)
    except OSError as exc:
        logger.error("could not quarantine %s: %s", active, exc)
        return RecoveryResult(active, active, 0, None, True, f"{reason}; quarantine failed: {exc}")
    logger.error("quarantined %s as %s: %s", active, target, reason)
    return RecoveryResult(active, target, 0, None, True, reason)


def _remove_quietly(path: Path) -> None:
    try:
        path.unlink(missing_ok=True)
    except OSError as exc:
        logger.warning("could not remove %s: %s", path, exc)


class EventRecorder:
    """The event bus's recording listener: each event as one message on the ``/events`` channel
    (``{"level", "event", "message": "", "fields"}``, the schema of `schemas.event_channel`)."""

    def __init__(self, recorder: McapRecorder, channel: int):
        self.recorder = recorder
        self.channel = channel

    def on_event(self, event) -> None:
        msg = {"level": event.level, "event": event.name, "message": "", "fields": event.fields()}
        self.recorder.write(self.channel, time.time_ns(), encode_json(msg))
