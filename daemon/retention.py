"""Disk retention: keep the data disk under its configured use, oldest recordings first.

The rule that matters: nothing a flight still needs is ever deleted. A continuous recording that
overlaps the window of a flight whose flight record is not yet written is protected (the record is
assembled from it), and a flight's own folder goes only once the flight is finished and published
(`RETIRABLE_STATES`: done, degraded, no_photos, ground_only; a failed flight stays for someone to look
at). What is left to delete is, oldest first: finished continuous recordings, then finished flights. The choice is a pure function, tested with made-up disks; `apply_retention` does the I/O.
"""

from __future__ import annotations

import calendar
import logging
import re
import shutil
import time
from dataclasses import dataclass
from pathlib import Path

from .flight_record import POST_FLIGHT_S, PRE_FLIGHT_S
from .lifecycle import RETIRABLE_STATES, UNRECORDED_STATES
from .store import Store

log = logging.getLogger(__name__)

_STAMP = re.compile(r"_(\d{8}T\d{6}Z)(?:_\d+)?\.mcap$")


@dataclass(frozen=True)
class Candidate:
    path: Path
    size: int
    start_ns: int
    end_ns: int
    kind: str
    """"recording" or "flight"."""


def recording_span(path: Path) -> tuple[int, int] | None:
    """(start, end) of a finished recording: the start from its name, the end from its mtime."""
    m = _STAMP.search(path.name)
    if m is None:
        return None
    start = calendar.timegm(time.strptime(m.group(1), "%Y%m%dT%H%M%SZ")) * 1_000_000_000
    return start, path.stat().st_mtime_ns


def plan_retention(candidates: list[Candidate], protected: list[tuple[int, int]], *, used_bytes: int,
                   total_bytes: int, max_use_percent: float, free_bytes: int | None = None,
                   min_free_bytes: int = 0) -> list[Candidate]:
    """What to delete, oldest first, so that use falls to `max_use_percent` and free space rises to
    `min_free_bytes`; protected windows kept.

    The free-space floor counts on its own: on a small card, with reserved blocks, or with a high
    percentage, a disk can be under the percentage and still too full to record. A `max_use_percent`
    of 100 turns retention off: the operator keeps every file and frees space by hand."""
    if max_use_percent >= 100:
        return []
    limit = total_bytes * max_use_percent / 100.0
    free = total_bytes - used_bytes if free_bytes is None else free_bytes
    excess = max(used_bytes - limit, min_free_bytes - free)
    if excess <= 0:
        return []

    def is_protected(c: Candidate) -> bool:
        return c.kind == "recording" and any(c.start_ns <= hi and lo <= c.end_ns for lo, hi in protected)

    order = sorted((c for c in candidates if not is_protected(c)),
                   key=lambda c: (c.kind != "recording", c.start_ns))
    plan = []
    for c in order:
        if excess <= 0:
            break
        plan.append(c)
        excess -= c.size
    return plan


def _folder_size(path: Path) -> int:
    return sum(p.stat().st_size for p in path.rglob("*") if p.is_file())


def apply_retention(recordings: Path, flights_dir: Path, store: Store | None, *, max_use_percent: float,
                    min_free_bytes: int = 0, now_ns: int | None = None) -> list[Candidate]:
    """Delete what `plan_retention` chooses; returns what was deleted (each also logged)."""
    now_ns = time.time_ns() if now_ns is None else now_ns
    usage = shutil.disk_usage(recordings)
    candidates: list[Candidate] = []
    for p in sorted(recordings.glob("*.mcap")):
        span = recording_span(p)
        if span is not None:
            candidates.append(Candidate(p, p.stat().st_size, span[0], span[1], "recording"))
    protected: list[tuple[int, int]] = []
    if store is not None:
        for f in store.flights():
            end = f.end_ns if f.end_ns is not None else now_ns
            if f.state in UNRECORDED_STATES:
                protected.append((f.start_ns - int(PRE_FLIGHT_S * 1e9), end + int(POST_FLIGHT_S * 1e9)))
            elif f.state in RETIRABLE_STATES and (flights_dir / f.id).is_dir():
                candidates.append(Candidate(flights_dir / f.id, _folder_size(flights_dir / f.id), f.start_ns, end,
                                            "flight"))
    plan = plan_retention(candidates, protected, used_bytes=usage.used, total_bytes=usage.total,
                          max_use_percent=max_use_percent, free_bytes=usage.free, min_free_bytes=min_free_bytes)
    for c in plan:
        try:
            if c.kind == "flight":
                shutil.rmtree(c.path)
            else:
                c.path.unlink()
            log.warning("retention: deleted %s %s (%.1f MiB) to keep the disk under %g %% and %.0f MiB free",
                        c.kind, c.path, c.size / 2**20, max_use_percent, min_free_bytes / 2**20)
        except OSError as e:
            log.error("retention: cannot delete %s: %s", c.path, e)
    return plan
