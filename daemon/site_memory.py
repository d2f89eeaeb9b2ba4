"""Site memory: which flight's map is the site's latest, so each new flight is related to it.

``<data_dir>/sites/<site>/current.json`` (schema ``slopemap.site/1``, written atomically) names the
site's last accepted flight (``current``: its id, folder, time and status) and keeps a bounded
``history`` of accepted flights, newest last, each with the state of its change against the one
before (``change``: ``"none"`` for the first map, ``"pending"``, ``"done"``, ``"refused"`` or
``"failed"``). A flight is accepted when its map is ``done`` or ``degraded``: a degraded map has
every product (a map scaled from GPS only, photos missing), and whether two maps can be compared is
the alignment's to say (it refuses, with a reason, when it cannot trust itself), so the site memory
does not second-guess it. A failed flight is never accepted; a flight reprocessed into a failure
leaves the history. "Latest" is by the flight's own time (its start), never by when it was
processed: reprocessing an old flight does not make it newer than a later one.

The file is rebuilt from ``flights/*/report.json`` at start-up when it is missing (a new data dir, a
lost file), as the store is (`store_recovery`). Only the daemon's jobs thread and its change thread
write it, under one lock.
"""

from __future__ import annotations

import calendar
import json
import logging
import re
import threading
import time
from dataclasses import asdict, dataclass
from pathlib import Path

from ..core.atomic import write_text

log = logging.getLogger(__name__)

SCHEMA_SITE = "slopemap.site/1"
HISTORY_MAX = 50
"""Accepted flights kept in ``history`` (the oldest go first; their folders stay where they are)."""
ACCEPTED_STATUSES = ("ok", "degraded")
"""Report statuses of a map the site memory accepts (the store's "done" and "degraded")."""
CHANGE_STATES = ("none", "pending", "done", "refused", "failed")

_ID_TIME = re.compile(r"^(\d{8}T\d{6}Z)")


@dataclass(frozen=True)
class SiteFlight:
    """One accepted flight of the site."""

    id: str
    dir: str
    time_ns: int
    """The flight's own time (its start), which orders the site's maps."""
    status: str
    """The map's report status: "ok" or "degraded"."""
    change: str = "none"
    """Its change against the accepted flight before it (`CHANGE_STATES`)."""

    @classmethod
    def from_dict(cls, d: dict) -> SiteFlight:
        return cls(id=str(d["id"]), dir=str(d["dir"]), time_ns=int(d["time_ns"]), status=str(d.get("status", "ok")),
                   change=str(d.get("change", "none")))


def flight_time_ns(flight_id: str, fallback_ns: int | None = None) -> int:
    """The time a flight id starts with (``YYYYMMDDTHHMMSSZ-s<sysid>``), else `fallback_ns`, else 0."""
    m = _ID_TIME.match(flight_id)
    if m is not None:
        return calendar.timegm(time.strptime(m.group(1), "%Y%m%dT%H%M%SZ")) * 1_000_000_000
    return int(fallback_ns or 0)


def is_accepted(status: str | None) -> bool:
    return status in ACCEPTED_STATUSES


class SiteMemory:
    """The one site's ``current.json``: read, updated and rebuilt here."""

    def __init__(self, data_dir: Path, site: str):
        self.flights_dir = Path(data_dir) / "flights"
        self.path = Path(data_dir) / "sites" / site / "current.json"
        self.site = site
        self._lock = threading.Lock()

    # -- reading --------------------------------------------------------------------------------------
    def history(self) -> list[SiteFlight]:
        """The accepted flights, oldest first ([] when there is no file or it cannot be read)."""
        try:
            data = json.loads(self.path.read_text())
            return sorted((SiteFlight.from_dict(d) for d in data.get("history", [])), key=lambda f: (f.time_ns, f.id))
        except FileNotFoundError:
            return []
        except (OSError, ValueError, KeyError, TypeError, AttributeError) as e:
            log.warning("%s: unreadable (%s); the site memory starts again from the flights", self.path, e)
            return []

    def current(self) -> SiteFlight | None:
        """The site's latest accepted flight, or None."""
        hist = self.history()
        return hist[-1] if hist else None

    def previous(self, flight_id: str) -> SiteFlight | None:
        """The accepted flight just before `flight_id` (by flight time), the map its change is against."""
        hist = self.history()
        mine = next((f for f in hist if f.id == flight_id), None)
        if mine is None:
            return None
        older = [f for f in hist if (f.time_ns, f.id) < (mine.time_ns, mine.id)]
        return older[-1] if older else None

    # -- writing --------------------------------------------------------------------------------------
    def record(self, flight_id: str, status: str | None, time_ns: int | None = None) -> SiteFlight | None:
        """A flight's processing ended with `status` (a report's): accepted, it enters the history (a
        change "pending" when an older accepted flight exists); not accepted, it leaves it. Returns its
        entry, or None when it was not accepted."""
        with self._lock:
            hist = [f for f in self.history() if f.id != flight_id]
            entry = None
            if is_accepted(status):
                t = flight_time_ns(flight_id, time_ns)
                older = any((f.time_ns, f.id) < (t, flight_id) for f in hist)
                entry = SiteFlight(id=flight_id, dir=str(self.flights_dir / flight_id), time_ns=t, status=str(status),
                                   change="pending" if older else "none")
                hist.append(entry)
            self._write(hist)
            return entry

    def follow_up(self, flight_id: str, time_ns: int | None = None) -> SiteFlight | None:
        """The accepted flight right after `flight_id` (by flight time), its change made stale because
        `flight_id`'s map was just (re)made or dropped: set "pending" and returned (its change is
        against a map that is no longer the one before it). None when no later flight is accepted;
        a later flight with no accepted map before it any more gets "none"."""
        with self._lock:
            hist = self.history()
            mine = next((f for f in hist if f.id == flight_id), None)
            t = mine.time_ns if mine is not None else flight_time_ns(flight_id, time_ns)
            later = [f for f in hist if f.id != flight_id and (f.time_ns, f.id) > (t, flight_id)]
            if not later:
                return None
            nxt = later[0]
            older = any((f.time_ns, f.id) < (nxt.time_ns, nxt.id) for f in hist)
            state = "pending" if older else "none"
            self._write([SiteFlight(**{**asdict(f), "change": state}) if f.id == nxt.id else f for f in hist])
            return SiteFlight(**{**asdict(nxt), "change": state}) if older else None

    def set_change(self, flight_id: str, state: str) -> None:
        """The state of `flight_id`'s change (`CHANGE_STATES`); nothing when it left the history."""
        with self._lock:
            hist = self.history()
            if any(f.id == flight_id for f in hist):
                self._write([SiteFlight(**{**asdict(f), "change": state}) if f.id == flight_id else f for f in hist])

    def _write(self, hist: list[SiteFlight]) -> None:
        hist = sorted(hist, key=lambda f: (f.time_ns, f.id))[-HISTORY_MAX:]
        cur = hist[-1] if hist else None
        doc = {"schema": SCHEMA_SITE, "site": self.site, "updated_ns": time.time_ns(),
               "current": _current_dict(cur), "history": [asdict(f) for f in hist]}
        self.path.parent.mkdir(parents=True, exist_ok=True)
        write_text(self.path, json.dumps(doc, indent=1) + "\n")

    def ensure(self) -> int:
        """Rebuild ``current.json`` from the flight folders when it is missing; the flights found
        (-1: it was there)."""
        if self.path.exists():
            return -1
        with self._lock:
            hist = rebuild_history(self.flights_dir)
            self._write(hist)
        log.info("site memory %s rebuilt from %d processed flights", self.path, len(hist))
        return len(hist)


def _current_dict(f: SiteFlight | None) -> dict | None:
    if f is None:
        return None
    return {"id": f.id, "dir": f.dir, "time_ns": f.time_ns,
            "time": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime(f.time_ns / 1e9)), "status": f.status}


def rebuild_history(flights_dir: Path) -> list[SiteFlight]:
    """The accepted flights of `flights_dir`, from each ``report.json``; the change state from the
    ``change/`` folder: done or refused as its files say; the latest flight's missing change is
    "pending" (run at this start), an older one's "none" (never run, not run now)."""
    found: list[SiteFlight] = []
    if not flights_dir.is_dir():
        return found
    for folder in sorted(p for p in flights_dir.iterdir() if p.is_dir()):
        try:
            report = json.loads((folder / "report.json").read_text())
        except (OSError, ValueError):
            continue
        if isinstance(report, dict) and is_accepted(report.get("status")):
            found.append(SiteFlight(id=folder.name, dir=str(folder), time_ns=flight_time_ns(
                folder.name, int(folder.stat().st_mtime * 1e9)), status=str(report["status"])))
    found.sort(key=lambda f: (f.time_ns, f.id))
    out = []
    for i, f in enumerate(found):
        state = change_state_on_disk(Path(f.dir) / "change")
        if state is None:
            state = "none" if i == 0 else ("pending" if i == len(found) - 1 else "none")
        out.append(SiteFlight(**{**asdict(f), "change": state}))
    return out


def change_state_on_disk(change_dir: Path) -> str | None:
    """"done" or "refused" as the ``change/`` folder's files say (`read_change_dir`), else None."""
    state, _ = read_change_dir(change_dir)
    return state


def read_change_dir(change_dir: Path) -> tuple[str | None, dict | None]:
    """(state, document) of a written change: ``change.json`` with its own ``status`` ("refused" when
    the change step refused, written with the code and reason), else ``refused.json`` (the daemon's
    record of a refusal): "done" or "refused" and the file's fields; (None, None) when neither reads."""
    for name in ("change.json", "refused.json"):
        try:
            data = json.loads((Path(change_dir) / name).read_text())
        except (OSError, ValueError):
            continue
        if not isinstance(data, dict):
            continue
        refused = name == "refused.json" or str(data.get("status") or "ok") == "refused"
        return ("refused" if refused else "done"), data
    return None, None
