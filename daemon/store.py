"""The daemon's durable state: flights, their captures and each photo's retrieval status (sqlite).

Everything that must survive a restart or a power cut lives here: a restarted daemon resumes
downloads and pending work from this file alone. A flight's state changes only through this class,
and each change is checked against the lifecycle's transitions (`lifecycle.check_transition`) under
the same lock as the write, so two threads cannot race a flight into a state it cannot reach. One connection, serialised by a lock, because the
writers (MAVLink reader, photo worker, supervisor) are few and write little; WAL with
synchronous=FULL so a committed row is on disk when the call returns.
"""

from __future__ import annotations

import json
import sqlite3
import threading
import time
from dataclasses import dataclass
from pathlib import Path

from slopemap.drivers.mavlink.telemetry import CameraImageCaptured

from .flights import unique_flight_id
from .lifecycle import FlightState, check_transition

PHOTO_STATES = ("pending", "done", "failed", "not_taken")

_ADDED_COLUMNS = (("flights", "attempts", "INTEGER NOT NULL DEFAULT 0"),
                  ("flights", "ground_only", "INTEGER NOT NULL DEFAULT 0"))
"""Columns newer than the first schema: added to an existing database when it is opened."""

_SCHEMA = """
CREATE TABLE IF NOT EXISTS flights (
    id TEXT PRIMARY KEY,
    system_id INTEGER NOT NULL,
    start_ns INTEGER NOT NULL,
    end_ns INTEGER,
    state TEXT NOT NULL,
    reason TEXT NOT NULL DEFAULT '',
    image_count_at_start INTEGER,
    image_count_at_end INTEGER,
    camera_component INTEGER,
    camera_json TEXT NOT NULL DEFAULT '',
    link_losses INTEGER NOT NULL DEFAULT 0,
    updated_ns INTEGER NOT NULL,
    attempts INTEGER NOT NULL DEFAULT 0
);
CREATE TABLE IF NOT EXISTS captures (
    flight_id TEXT NOT NULL REFERENCES flights(id),
    image_index INTEGER NOT NULL,
    capture_json TEXT,
    status TEXT NOT NULL DEFAULT 'pending',
    local_path TEXT NOT NULL DEFAULT '',
    size INTEGER,
    crc32 INTEGER,
    attempts INTEGER NOT NULL DEFAULT 0,
    error TEXT NOT NULL DEFAULT '',
    PRIMARY KEY (flight_id, image_index)
);
"""


@dataclass(frozen=True)
class FlightRow:
    id: str
    system_id: int
    start_ns: int
    end_ns: int | None
    state: FlightState
    reason: str
    image_count_at_start: int | None
    image_count_at_end: int | None
    camera_component: int | None
    camera_json: str
    link_losses: int
    attempts: int = 0
    """Processing attempts started and not ended cleanly (a crash, a kill, a timeout)."""
    ground_only: bool = False
    """The tracker saw the arming end without a take-off (`flights.Flight.ground_only`)."""

    @classmethod
    def of(cls, row: tuple) -> FlightRow:
        fields = list(row[:11]) + list(row[12:14])  # row[11] is updated_ns
        fields[4] = FlightState(fields[4])
        if len(fields) > 12:
            fields[12] = bool(fields[12])
        return cls(*fields)


@dataclass(frozen=True)
class CaptureRow:
    flight_id: str
    image_index: int
    capture: CameraImageCaptured | None
    """None while the capture message is still missing (the index is known from the counts)."""
    status: str
    local_path: str
    size: int | None
    crc32: int | None
    attempts: int
    error: str


class CorruptDatabase(sqlite3.DatabaseError):
    """The file's own integrity check failed."""


CORRUPTION_CODES = frozenset({"SQLITE_NOTADB", "SQLITE_CORRUPT"})


def is_corrupt(e: sqlite3.Error) -> bool:
    """The file itself is damaged or foreign, as opposed to a full disk, an I/O error or a permission:
    only then may it be moved aside (the others pass, and the file holds the flights retention needs)."""
    return isinstance(e, CorruptDatabase) or getattr(e, "sqlite_errorname", None) in CORRUPTION_CODES


class Store:
    """Raises `sqlite3.Error` when the file is not a usable database (`store_recovery.open_store`
    moves such a file aside and rebuilds); ``path=None`` keeps the state in memory only."""

    @classmethod
    def copy_in_memory(cls, path: Path) -> "Store":
        """A memory-only store holding what the file at `path` holds (read-only), for a file that is
        sound but cannot be written now (disk full, I/O error): the flights stay known to retention
        and the jobs, and the file is left as it is for the next start."""
        store = cls(None)
        try:
            store._copy_from(f"file:{path}?mode=ro")
        except sqlite3.OperationalError:
            # A WAL database needs room for its shared-memory file even to be read; `immutable` reads
            # the main file alone (the last transactions of an unclean stop may be missing).
            store._copy_from(f"file:{path}?mode=ro&immutable=1")
        store._open_schema()
        return store

    def _copy_from(self, uri: str) -> None:
        src = sqlite3.connect(uri, uri=True)
        try:
            with self._lock:
                src.backup(self._db)
        finally:
            src.close()

    def __init__(self, path: Path | None):
        if path is not None:
            path.parent.mkdir(parents=True, exist_ok=True)
        self.path = path
        self._lock = threading.Lock()
        self._db = sqlite3.connect(":memory:" if path is None else str(path), check_same_thread=False,
                                   isolation_level=None)
        try:
            self._open_schema()
        except sqlite3.Error:
            self._db.close()
            raise

    def _open_schema(self) -> None:
        """Check the file (a torn or foreign file fails here, not in the middle of a flight), then
        create or extend the schema."""
        check = self._db.execute("PRAGMA quick_check").fetchone()
        if check is None or check[0] != "ok":
            raise CorruptDatabase(f"integrity check failed: {check[0] if check else 'no answer'}")
        self._db.execute("PRAGMA journal_mode=WAL")
        self._db.execute("PRAGMA synchronous=FULL")
        self._db.executescript(_SCHEMA)
        for table, column, decl in _ADDED_COLUMNS:
            have = {r[1] for r in self._db.execute(f"PRAGMA table_info({table})")}
            if column not in have:
                self._db.execute(f"ALTER TABLE {table} ADD COLUMN {column} {decl}")

    def close(self) -> None:
        with self._lock:
            self._db.close()

    def _exec(self, sql: str, args: tuple = ()) -> list[tuple]:
        with self._lock:
            return self._db.execute(sql, args).fetchall()

    # -- flights --------------------------------------------------------------------------------
    def upsert_flight(self, *, id: str, system_id: int, start_ns: int, state: FlightState,
                      end_ns: int | None = None, image_count_at_start: int | None = None,
                      image_count_at_end: int | None = None, link_losses: int = 0,
                      camera_component: int | None = None, reason: str | None = None) -> None:
        """Create the flight's row (in any state) or update it (a checked transition to `state`);
        `reason` None keeps the stored one."""
        with self._lock:
            self._check(id, state)
            self._db.execute(
                """INSERT INTO flights (id, system_id, start_ns, end_ns, state, image_count_at_start,
                                        image_count_at_end, link_losses, camera_component, updated_ns, reason)
                   VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, COALESCE(?, ''))
                   ON CONFLICT(id) DO UPDATE SET end_ns = COALESCE(excluded.end_ns, end_ns),
                       state = excluded.state, reason = COALESCE(?, reason),
                       image_count_at_start = COALESCE(excluded.image_count_at_start, image_count_at_start),
                       image_count_at_end = COALESCE(excluded.image_count_at_end, image_count_at_end),
                       link_losses = MAX(excluded.link_losses, link_losses),
                       camera_component = COALESCE(excluded.camera_component, camera_component),
                       updated_ns = excluded.updated_ns""",
                (id, system_id, start_ns, end_ns, FlightState(state).value, image_count_at_start,
                 image_count_at_end, link_losses, camera_component, time.time_ns(), reason, reason))

    def set_ground_only(self, flight_id: str) -> None:
        """Mark a landed flight as one that never left the ground (kept for its final state)."""
        self._exec("UPDATE flights SET ground_only = 1 WHERE id = ?", (flight_id,))

    def set_flight_state(self, flight_id: str, state: FlightState, reason: str = "") -> None:
        """Move a flight to `state`; raises `lifecycle.IllegalTransition` (nothing written) when it
        cannot get there from where it is."""
        with self._lock:
            self._check(flight_id, state)
            self._db.execute("UPDATE flights SET state = ?, reason = ?, updated_ns = ? WHERE id = ?",
                             (FlightState(state).value, reason, time.time_ns(), flight_id))

    def start_attempt(self, flight_id: str) -> int:
        """Move to `processing` and count the attempt (kept if the daemon dies during it); the count."""
        with self._lock:
            self._check(flight_id, FlightState.PROCESSING)
            self._db.execute("UPDATE flights SET state = ?, reason = '', attempts = attempts + 1, updated_ns = ? "
                             "WHERE id = ?", (FlightState.PROCESSING.value, time.time_ns(), flight_id))
            return self._db.execute("SELECT attempts FROM flights WHERE id = ?", (flight_id,)).fetchone()[0]

    def uncount_attempt(self, flight_id: str) -> None:
        """The attempt ended cleanly without a result (the daemon was stopped): it does not count."""
        self._exec("UPDATE flights SET attempts = MAX(attempts - 1, 0) WHERE id = ?", (flight_id,))

    def queue_again(self, flight_id: str, reason: str) -> None:
        """Move to `queued` with the attempts counted from zero, in one write: the jobs thread must
        never start an attempt in between and count it from the old number."""
        with self._lock:
            self._check(flight_id, FlightState.QUEUED)
            self._db.execute("UPDATE flights SET state = ?, reason = ?, attempts = 0, updated_ns = ? WHERE id = ?",
                             (FlightState.QUEUED.value, reason, time.time_ns(), flight_id))

    def unused_flight_id(self, base: str, flights_dir: Path | None = None) -> str:
        """`base`, or base with a ``-2``, ``-3``… suffix when a flight already has it (two flights in
        one UTC second, or a wall clock stepped back onto an older flight): never two in one row, nor
        one folder (a folder whose row was lost with a database still holds an older flight's photos)."""
        with self._lock:
            return unique_flight_id(base, lambda fid: self._db.execute(
                "SELECT 1 FROM flights WHERE id = ?", (fid,)).fetchone() is not None
                or (flights_dir is not None and (flights_dir / fid).exists()))

    def _check(self, flight_id: str, state: FlightState) -> None:
        """Under the lock: the transition from the stored state (a new row may start anywhere)."""
        row = self._db.execute("SELECT state FROM flights WHERE id = ?", (flight_id,)).fetchone()
        if row is None:
            FlightState(state)
        else:
            check_transition(flight_id, row[0], state)

    def set_camera_info(self, flight_id: str, camera_json: str) -> None:
        self._exec("UPDATE flights SET camera_json = ? WHERE id = ?", (camera_json, flight_id))

    def flight(self, flight_id: str) -> FlightRow | None:
        rows = self._exec("SELECT * FROM flights WHERE id = ?", (flight_id,))
        return FlightRow.of(rows[0]) if rows else None

    def flights(self, states: tuple[FlightState, ...] | None = None) -> list[FlightRow]:
        if states:
            q = ",".join("?" * len(states))
            rows = self._exec(f"SELECT * FROM flights WHERE state IN ({q}) ORDER BY start_ns",
                              tuple(FlightState(s).value for s in states))
        else:
            rows = self._exec("SELECT * FROM flights ORDER BY start_ns")
        return [FlightRow.of(r) for r in rows]

    # -- captures -------------------------------------------------------------------------------
    def add_capture(self, flight_id: str, cap: CameraImageCaptured) -> bool:
        """Record a capture message; True when it was new (not a duplicate or a re-request echo)."""
        with self._lock:
            cur = self._db.execute(
                """INSERT INTO captures (flight_id, image_index, capture_json) VALUES (?, ?, ?)
                   ON CONFLICT(flight_id, image_index) DO UPDATE SET capture_json = excluded.capture_json
                   WHERE capture_json IS NULL""",
                (flight_id, cap.image_index, json.dumps(cap.to_json_dict())))
            return cur.rowcount > 0

    def expect_capture(self, flight_id: str, image_index: int) -> None:
        """An index the camera's count says exists but whose message has not arrived (yet)."""
        self._exec("INSERT OR IGNORE INTO captures (flight_id, image_index) VALUES (?, ?)", (flight_id, image_index))

    def forget_expected(self, flight_id: str, keep: set[int]) -> list[int]:
        """Drop the still-unanswered expected indexes that are no longer in `keep` (a re-requested
        capture answered at one end of the bracket settles which side the count meant); the dropped."""
        with self._lock:
            rows = self._db.execute("""SELECT image_index FROM captures WHERE flight_id = ? AND capture_json IS NULL
                                       AND status = 'pending'""", (flight_id,)).fetchall()
            gone = [i for (i,) in rows if i not in keep]
            self._db.executemany("DELETE FROM captures WHERE flight_id = ? AND image_index = ? AND capture_json IS NULL",
                                 [(flight_id, i) for i in gone])
            return gone

    def captures(self, flight_id: str) -> list[CaptureRow]:
        rows = self._exec("SELECT * FROM captures WHERE flight_id = ? ORDER BY image_index", (flight_id,))
        return [CaptureRow(r[0], r[1], CameraImageCaptured.from_json_dict(json.loads(r[2])) if r[2] else None,
                           *r[3:]) for r in rows]

    def photo_done(self, flight_id: str, image_index: int, local_path: str, size: int, crc32: int) -> None:
        self._exec("""UPDATE captures SET status = 'done', local_path = ?, size = ?, crc32 = ?, error = ''
                      WHERE flight_id = ? AND image_index = ?""", (local_path, size, crc32, flight_id, image_index))

    def photo_not_taken(self, flight_id: str, image_index: int, reason: str) -> None:
        """An index the camera never took a photo at (never answered, or a failed shot): not a failure."""
        self._exec("UPDATE captures SET status = 'not_taken', error = ? WHERE flight_id = ? AND image_index = ?",
                   (reason, flight_id, image_index))

    def photo_attempt_failed(self, flight_id: str, image_index: int, error: str, give_up: bool) -> None:
        self._exec("""UPDATE captures SET attempts = attempts + 1, error = ?, status = ?
                      WHERE flight_id = ? AND image_index = ?""",
                   (error, "failed" if give_up else "pending", flight_id, image_index))
