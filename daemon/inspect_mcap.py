"""``slopemap inspect FILE.mcap``: what a recording holds and where its data has holes.

Reads the file sequentially with :class:`mcap.stream_reader.StreamReader`, which also works on a
file without footer — a ``.mcap.active`` being written, or one truncated by a crash — where
``make_reader()`` fails. For those, it reports what was readable up to the truncation.

A gap on a channel is an interval between consecutive messages longer than
``max(3 × median interval, 0.2 s)``: relative to the channel's own rate, so a 1 Hz health topic
is not flagged while a 100 Hz IMU that stalls for half a second is.
"""

from __future__ import annotations

import statistics
import sys
from collections.abc import Sequence
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path

from mcap.exceptions import InvalidMagic
from mcap.records import Channel, Footer, Header, Message, Metadata, Schema
from mcap.stream_reader import StreamReader

from ..core.errors import SlopemapError

__all__ = [
    "GAP_FACTOR",
    "GAP_MIN_S",
    "ChannelReport",
    "InspectError",
    "InspectReport",
    "format_report",
    "inspect_file",
    "main",
]

GAP_FACTOR = 3.0
GAP_MIN_S = 0.2


class InspectError(SlopemapError, ValueError):
    """The file cannot be inspected at all (missing, or not an MCAP file).

    Also a ValueError, so callers that treat bad input files as ValueError keep working.
    """


@dataclass(frozen=True)
class ChannelReport:
    """Per-channel summary; times are log_time in ns since the Unix epoch."""

    channel_id: int
    topic: str
    schema_name: str
    message_encoding: str
    messages: int
    first_log_time_ns: int | None
    last_log_time_ns: int | None
    rate_hz: float | None
    largest_gap_s: float | None
    gaps: int


@dataclass(frozen=True)
class InspectReport:
    """What :func:`inspect_file` found. ``finished`` is False for unfinished or truncated files."""

    path: Path
    finished: bool
    truncation: str | None
    profile: str
    library: str
    messages: int
    start_ns: int | None
    end_ns: int | None
    channels: list[ChannelReport] = field(default_factory=list)
    metadata_names: list[str] = field(default_factory=list)

    @property
    def duration_s(self) -> float:
        if self.start_ns is None or self.end_ns is None:
            return 0.0
        return (self.end_ns - self.start_ns) / 1e9

    @property
    def status(self) -> str:
        if self.finished:
            return "finished"
        return f"unfinished, read {self.messages} messages up to the truncation ({self.truncation})"


@dataclass
class _Scan:
    """What one pass over a file's records found (read as far as the file is readable)."""

    header: Header | None = None
    schemas: dict[int, Schema] = field(default_factory=dict)
    channels: dict[int, Channel] = field(default_factory=dict)
    log_times: dict[int, list[int]] = field(default_factory=dict)
    metadata_names: list[str] = field(default_factory=list)
    finished: bool = False
    truncation: str | None = None

    def add(self, record: object) -> None:
        if isinstance(record, Message):
            self.log_times.setdefault(record.channel_id, []).append(record.log_time)
        elif isinstance(record, Channel):
            self.channels.setdefault(record.id, record)
        elif isinstance(record, Schema):
            self.schemas.setdefault(record.id, record)
        elif isinstance(record, Metadata):
            if record.name not in self.metadata_names:
                self.metadata_names.append(record.name)
        elif isinstance(record, Header):
            self.header = record
        elif isinstance(record, Footer):
            self.finished = True

    def channel_reports(self) -> list[ChannelReport]:
        reports = []
        for channel_id in sorted(set(self.channels) | set(self.log_times)):
            channel = self.channels.get(channel_id)
            schema = self.schemas.get(channel.schema_id) if channel is not None else None
            reports.append(
                _channel_report(
                    channel_id,
                    channel.topic if channel is not None else f"<unknown channel {channel_id}>",
                    schema.name if schema is not None else "",
                    channel.message_encoding if channel is not None else "",
                    sorted(self.log_times.get(channel_id, [])),
                )
            )
        return reports


def _scan(path: Path) -> _Scan:
    scan = _Scan()
    with open(path, "rb") as stream:
        records = StreamReader(stream, validate_crcs=True).records
        try:
            for record in records:
                scan.add(record)
        except InvalidMagic as exc:
            if scan.header is None:
                raise InspectError(f"{path}: not an MCAP file ({exc})") from exc
            scan.finished = False
            scan.truncation = f"bad closing magic: {exc}"
        except Exception as exc:  # noqa: BLE001 - the truncated tail fails in many ways
            if scan.header is None:
                raise InspectError(f"{path}: not a readable MCAP file ({type(exc).__name__}: {exc})") from exc
            scan.finished = False
            scan.truncation = f"{type(exc).__name__}: {exc}".rstrip(": ")
    if not scan.finished and scan.truncation is None:
        scan.truncation = "no footer"
    return scan


def inspect_file(path: Path) -> InspectReport:
    """Summarise one MCAP file, finished, unfinished (``.active``) or truncated."""
    path = Path(path)
    if not path.is_file():
        raise InspectError(f"{path}: no such file")
    scan = _scan(path)
    reports = scan.channel_reports()
    firsts = [r.first_log_time_ns for r in reports if r.first_log_time_ns is not None]
    lasts = [r.last_log_time_ns for r in reports if r.last_log_time_ns is not None]
    header = scan.header
    return InspectReport(
        path=path,
        finished=scan.finished,
        truncation=None if scan.finished else scan.truncation,
        profile=header.profile if header is not None else "",
        library=header.library if header is not None else "",
        messages=sum(r.messages for r in reports),
        start_ns=min(firsts) if firsts else None,
        end_ns=max(lasts) if lasts else None,
        channels=reports,
        metadata_names=scan.metadata_names,
    )


def _channel_report(
    channel_id: int, topic: str, schema_name: str, encoding: str, times: list[int]
) -> ChannelReport:
    rate = largest = None
    gaps = 0
    if len(times) >= 2:
        intervals = [(b - a) / 1e9 for a, b in zip(times, times[1:])]
        span = (times[-1] - times[0]) / 1e9
        rate = (len(times) - 1) / span if span > 0 else None
        largest = max(intervals)
        threshold = max(GAP_FACTOR * statistics.median(intervals), GAP_MIN_S)
        gaps = sum(1 for interval in intervals if interval > threshold)
    return ChannelReport(
        channel_id=channel_id,
        topic=topic,
        schema_name=schema_name,
        message_encoding=encoding,
        messages=len(times),
        first_log_time_ns=times[0] if times else None,
        last_log_time_ns=times[-1] if times else None,
        rate_hz=rate,
        largest_gap_s=largest,
        gaps=gaps,
    )


def _utc(ns: int | None) -> str:
    if ns is None:
        return "-"
    return datetime.fromtimestamp(ns / 1e9, tz=timezone.utc).strftime("%Y-%m-%dT%H:%M:%S.%fZ")[:-4] + "Z"


def format_report(report: InspectReport) -> str:
    """Human-readable table for the terminal."""
    lines = [
        f"file:     {report.path}",
        f"status:   {report.status}",
        f"span:     {_utc(report.start_ns)} .. {_utc(report.end_ns)} ({report.duration_s:.3f} s)",
        f"messages: {report.messages} on {len(report.channels)} channels",
        f"metadata: {', '.join(report.metadata_names) or '-'}",
    ]
    if report.library or report.profile:
        lines.append(f"writer:   {report.library} (profile {report.profile or '-'})")
    headings = ("topic", "schema", "messages", "first", "last", "rate_hz", "max_gap_s", "gaps")
    rows = [
        (
            c.topic,
            c.schema_name or "-",
            str(c.messages),
            _utc(c.first_log_time_ns),
            _utc(c.last_log_time_ns),
            f"{c.rate_hz:.2f}" if c.rate_hz is not None else "-",
            f"{c.largest_gap_s:.3f}" if c.largest_gap_s is not None else "-",
            str(c.gaps),
        )
        for c in report.channels
    ]
    widths = [max(len(h), *(len(r[i]) for r in rows)) if rows else len(h) for i, h in enumerate(headings)]
    numeric = {2, 5, 6, 7}

    def fmt(cells: Sequence[str]) -> str:
        return "  ".join(
            cell.rjust(width) if i in numeric else cell.ljust(width)
            for i, (cell, width) in enumerate(zip(cells, widths))
        ).rstrip()

    lines += ["", fmt(headings), fmt(["-" * w for w in widths])]
    lines += [fmt(row) for row in rows]
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point for ``slopemap inspect FILE...`` (and ``python -m``); returns the exit status."""
    paths = list(sys.argv[1:] if argv is None else argv)
    if not paths:
        sys.stderr.write("usage: slopemap inspect FILE.mcap [FILE.mcap ...]\n")
        return 2
    status = 0
    for index, name in enumerate(paths):
        try:
            text = format_report(inspect_file(Path(name)))
        except InspectError as exc:
            sys.stderr.write(f"error: {exc}\n")
            status = 1
            continue
        sys.stdout.write(("\n" if index else "") + text + "\n")
    return status


if __name__ == "__main__":
    raise SystemExit(main())
