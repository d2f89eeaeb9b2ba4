"""Opening the store whatever state its file is in: recording never waits on the database.

A power cut on a card without power-loss protection, a full disk at the wrong moment or a file
copied over by hand can leave ``slopemap.db`` unreadable ("file is not a database"). The daemon then
moves the file aside (``slopemap.db.corrupt-<UTC time>``, with its ``-wal``/``-shm``; never deleted:
it may still be read by hand) and starts a new one, rebuilt from the flight folders: each
``flights/<id>/flight.mcap`` names its flight and window, and ``report.json`` says whether it was
processed. If not even a new file can be made, the state is kept in memory until the next start.
"""

from __future__ import annotations

import calendar
import json
import logging
import re
import sqlite3
import time
from pathlib import Path
from typing import Callable

from mcap.reader import make_reader

from ..core import flight_record as fr
from .lifecycle import (GROUND_ONLY_REASON, NO_PHOTOS_REASON, DatabaseRebuilt, DatabaseUnavailable, Event,
                        FlightState, degraded_reasons)
from .store import Store, is_corrupt

log = logging.getLogger(__name__)

_ID = re.compile(r"^(\d{8}T\d{6}Z)-s(\d+)(?:-\d+)?$")
NOT_RECORDED_REASON = ("found again after the database was lost, before its flight record was written: "
                       "its capture list is lost; its photos are kept in flights/{id}/photos")


def open_store(path: Path, flights_dir: Path, publish: Callable[[Event], None]) -> Store:
    """The store at `path`; a corrupt file is moved aside and a new one rebuilt from `flights_dir`.

    A sound file that cannot be opened for writing (a full disk, an I/O error) is never moved: the
    daemon runs on a memory copy of it (`DatabaseUnavailable`) and the next start uses the file again.
    """
    existed = path.exists() and path.stat().st_size > 0
    try:
        return Store(path)
    except sqlite3.Error as e:
        if not is_corrupt(e):
            return _unwritable(path, existed, f"{path}: {e}", publish)
        reason = f"{path}: {e}"
    moved = _move_aside(path)
    try:
        store = Store(path)
    except (sqlite3.Error, OSError) as e:
        publish(DatabaseUnavailable(reason=f"{reason}; a new one cannot be created either: {e}"))
        store = Store(None)
    found = rebuild_from_flights(store, flights_dir)
    publish(DatabaseRebuilt(reason=reason, moved_to=str(moved or ""), flights=found))
    return store


def _unwritable(path: Path, existed: bool, reason: str, publish: Callable[[Event], None]) -> Store:
    """Memory only, from a read-only copy of the file when it had one; a file this attempt created
    (empty) is removed, so that the next start does not take it for a database with no flights."""
    if not existed:
        for suffix in ("", "-wal", "-shm"):
            path.with_name(path.name + suffix).unlink(missing_ok=True)
        publish(DatabaseUnavailable(reason=f"{reason}; flights are kept in memory until the next start"))
        return Store(None)
    try:
        store = Store.copy_in_memory(path)
    except sqlite3.Error as e:
        publish(DatabaseUnavailable(reason=f"{reason}; not even readable ({e}): flights kept in memory only"))
        return Store(None)
    publish(DatabaseUnavailable(reason=f"{reason}; running on a copy in memory, the file is left as it is"))
    return store


def _move_aside(path: Path) -> Path | None:
    """Rename the database and its WAL/SHM files to ``<name>.corrupt-<time>``; the new main name."""
    stamp = time.strftime("%Y%m%dT%H%M%SZ", time.gmtime())
    moved = None
    for suffix in ("", "-wal", "-shm"):
        src = path.with_name(path.name + suffix)
        if src.exists():
            dest = path.with_name(f"{path.name}.corrupt-{stamp}{suffix}")
            try:
                src.rename(dest)
            except OSError as e:
                log.error("cannot move %s aside: %s", src, e)
                continue
            moved = moved or dest
    return moved


def rebuild_from_flights(store: Store, flights_dir: Path) -> int:
    """One row per flight folder, in the state its files show; the number of flights found."""
    if not flights_dir.is_dir():
        return 0
    found = 0
    for folder in sorted(p for p in flights_dir.iterdir() if p.is_dir()):
        row = _flight_from_folder(folder)
        if row is None:
            log.warning("flights/%s: not a flight folder (no flight id, no flight record); left alone", folder.name)
            continue
        store.upsert_flight(**row)
        found += 1
    return found


def _flight_from_folder(folder: Path) -> dict | None:
    """`Store.upsert_flight` arguments for one folder, or None when it is not a flight's."""
    meta = _record_metadata(folder / "flight.mcap")
    m = _ID.match(folder.name)
    if meta is None and m is None:
        return None
    start_ns = _int(meta.start_ns) if meta else None
    if start_ns is None:
        start_ns = _id_time_ns(m) if m else int(folder.stat().st_mtime * 1e9)
    system_id = _int(meta.system_id) if meta else None
    system_id = system_id if system_id is not None else (int(m.group(2)) if m else 0)
    report = _report(folder / "report.json")
    if meta is None:
        state, reason = FlightState.FAILED, NOT_RECORDED_REASON.format(id=folder.name)
    elif (meta.reason or "").startswith(GROUND_ONLY_REASON):
        state, reason = FlightState.GROUND_ONLY, meta.reason
    elif (meta.reason or "").startswith(NO_PHOTOS_REASON):
        state, reason = FlightState.NO_PHOTOS, meta.reason
    elif report.get("status") == "ok":
        state, reason = FlightState.DONE, ""
    elif report.get("status") == "degraded":
        state, reason = FlightState.DEGRADED, "; ".join(degraded_reasons(report.get("degraded") or []))
    elif report.get("status") == "failed":
        failure = report.get("failure") or {}
        state, reason = FlightState.FAILED, str(failure.get("reason") or failure.get("message") or "pipeline failed")
    else:
        state, reason = FlightState.RECORDED, meta.reason or ""
    return {"id": folder.name, "system_id": system_id, "start_ns": start_ns, "state": state, "reason": reason,
            "end_ns": _int(meta.end_ns) if meta else None,
            "link_losses": (_int(meta.link_losses) or 0) if meta else 0}


def _record_metadata(path: Path) -> fr.FlightMetadata | None:
    """The "flight" metadata of a complete flight record (from its summary: no messages read)."""
    try:
        with open(path, "rb") as f:
            for m in make_reader(f).iter_metadata():
                if m.name == fr.META_FLIGHT:
                    return fr.FlightMetadata.from_record(dict(m.metadata))
    except FileNotFoundError:
        return None
    except Exception as e:  # noqa: BLE001 - a torn record is "not recorded", whatever the reader says
        log.warning("%s: not a readable flight record (%s)", path, e)
    return None


def _report(path: Path) -> dict:
    try:
        report = json.loads(path.read_text())
    except (OSError, ValueError):
        return {}
    return report if isinstance(report, dict) else {}


def _int(v) -> int | None:
    try:
        return None if v is None else int(v)
    except (TypeError, ValueError):
        return None


def _id_time_ns(m: re.Match) -> int:
    return calendar.timegm(time.strptime(m.group(1), "%Y%m%dT%H%M%SZ")) * 1_000_000_000
