"""The operator's view over zenoh: ``slopemap monitor`` and ``slopemap fetch``.

It runs on the operator's machine, not the site computer: a zenoh session (peer by default, so it
waits and reconnects by itself while the daemon is away; ``--mode client`` for a router) connects to
the daemon's endpoint, or to an office router that many site daemons connect out to
(``slopemap router``). `Fleet` follows one or many sites (``--site a --site b``, or ``--site '*'``
for every site under ``slopemap/``) into one `MonitorState` per site: it watches each ``alive``
token, subscribes to the key space (publisher.py's module docstring has the keys and payloads), asks
a site for its flight list and latest results whenever its token (re)appears (a restarted daemon or
router), and redraws a plain-text view, one section per site, about once a second: in place (ANSI)
on a terminal, as appended blocks otherwise so a log or a test can read it.

`fetch_file` downloads a product in pieces and checks its size and sha256 before it renames the
``.part`` file into place.
"""

from __future__ import annotations

import argparse
import collections
import hashlib
import json
import os
import sys
import threading
import time
import unicodedata
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import TextIO

from slopemap.core.errors import SlopemapError
from slopemap.core.progress import CountProgress

from . import zenoh_auth
from .stopping import stop_on
from .publisher import (DEFAULT_PIECE_BYTES, KIND_STATE, SCHEMA_COMMAND, KeySpace, PublisherError,
                        change_headline, split_product_name, zenoh_config)

DEFAULT_CONNECT = ("tcp/127.0.0.1:7447",)
SITES_ROOT = "slopemap"
"""Where ``--site '*'`` looks for sites: every ``slopemap/<site>`` prefix."""
EVENTS_KEPT_PER_FLIGHT = 500
SETTLE_S = 1.0



class FetchError(SlopemapError):
    """A product could not be downloaded or did not verify; the message says which and why."""


class CommandRefused(SlopemapError):
    """The daemon refused a command (or did not answer); the message is the daemon's reason."""


@dataclass(frozen=True)
class ClientSettings:
    """How the operator's session reaches the daemon."""

    connect: tuple[str, ...] = DEFAULT_CONNECT
    mode: str = "peer"
    tls_root_ca_certificate: Path | None = None
    tls_certificate: Path | None = None
    tls_private_key: Path | None = None
    usrpwd_file: Path | None = None
    """Our ``user:password`` (one line, mode 600) when the daemon or router asks for zenoh's usrpwd."""

    @classmethod
    def of(cls, connect: str | Iterable[str] | None, **kw) -> ClientSettings:
        eps = (connect,) if isinstance(connect, str) else tuple(connect or DEFAULT_CONNECT)
        return cls(connect=eps, **kw)

    def command_problem(self) -> str | None:
        """Why a command token must not be sent over these endpoints (it would travel in clear)."""
        return zenoh_auth.command_link_problem(self.connect, "reprocess")

    def open(self):
        import zenoh

        for key, path in (("--tls-key", self.tls_private_key), ("--usrpwd-file", self.usrpwd_file)):
            if path is not None and (why := zenoh_auth.secret_file_problem(key.lstrip("-"), Path(path))):
                raise PublisherError(why.replace("zenoh.", "", 1))
        try:
            usrpwd = zenoh_auth.usrpwd_auth(self.usrpwd_file, None)
        except (OSError, ValueError) as e:
            raise PublisherError(f"usrpwd-file: {e}") from e
        conf = zenoh_config(mode=self.mode, listen=(), connect=self.connect, multicast_scouting=False,
                            tls_root_ca_certificate=self.tls_root_ca_certificate,
                            tls_certificate=self.tls_certificate, tls_private_key=self.tls_private_key,
                            # zenoh's connecting side sends its certificate only with mTLS switched on
                            tls_mtls=bool(self.tls_certificate and self.tls_private_key), usrpwd=usrpwd)
        try:
            return zenoh.open(conf)
        except zenoh.ZError as e:
            raise PublisherError(f"cannot open a zenoh {self.mode} session to {', '.join(self.connect)}: {e}") from e


def _decode(payload) -> dict | None:
    try:
        obj = json.loads(payload.to_bytes())
    except (ValueError, UnicodeDecodeError):
        return None
    return obj if isinstance(obj, dict) else None


# -- what the operator sees -------------------------------------------------------------------------
@dataclass
class FlightView:
    id: str
    state: str = "unknown"
    reason: str = ""
    start_ns: int | None = None
    events: collections.deque = field(default_factory=lambda: collections.deque(maxlen=EVENTS_KEPT_PER_FLIGHT))
    last_event: dict | None = None
    last_event_at: float = 0.0
    photos_captured: int | None = None
    photos_downloaded: int | None = None
    photos_total: int | None = None
    stage: str = ""
    percent: float | None = None
    preview: dict | None = None
    """The latest ``slopemap.preview/1`` (its cloud left out: the view shows only its size)."""
    preview_at: float = 0.0
    change: dict | None = None
    """The latest ``slopemap.change/1`` (done, refused or failed), or ``{"status": "running", ...}``
    while the change step runs."""

    def set_change(self, obj: dict) -> None:
        """Keep the newer of the change held and `obj` (a query's reply may come after a live put)."""
        old = self.change
        if old is not None and isinstance(old.get("t_ns"), int) and isinstance(obj.get("t_ns"), int) \
                and obj["t_ns"] < old["t_ns"]:
            return
        self.change = obj

    def set_preview(self, obj: dict, at: float) -> None:
        """Keep the newer of the preview held and `obj` (a query's reply may come after a live put)."""
        old = self.preview
        if old is not None and isinstance(old.get("t_ns"), int) and isinstance(obj.get("t_ns"), int) \
                and obj["t_ns"] < old["t_ns"]:
            return
        cloud = obj.get("cloud") if isinstance(obj.get("cloud"), dict) else {}
        pts = cloud.get("points")
        self.preview = {**{k: v for k, v in obj.items() if k != "cloud"},
                        "cloud_points": len(pts) if isinstance(pts, list) else 0}
        self.preview_at = at

    def apply(self, ev: dict, at: float) -> None:
        kind = ev.get("kind", "")
        self.last_event, self.last_event_at = ev, at
        self.state = KIND_STATE.get(kind, self.state)  # follows the flight between flight-list queries
        if kind == "photos":
            if ev.get("captured") is not None:
                self.photos_captured = ev["captured"]
            if ev.get("downloaded") is not None:
                self.photos_downloaded, self.photos_total = ev["downloaded"], ev.get("total")
        elif kind == "ended":
            self.photos_captured = ev.get("photos", self.photos_captured)
            self.photos_total = ev.get("expected", self.photos_total)
        elif kind == "stage":
            self.stage, self.percent = str(ev.get("stage", "")), ev.get("percent")
        elif kind in ("failed", "no_photos", "ground_only"):
            self.reason = str(ev.get("reason", ""))
        elif kind == "degraded":
            self.reason = "; ".join(f"{d.get('code', '?')}: {d.get('reason', '')}" for d in ev.get("degraded") or ()
                                    if isinstance(d, dict))
            self.percent = 100.0
        elif kind == "done":
            self.percent = 100.0
        elif kind == "change_started":
            self.set_change({"status": "running", "previous_flight": ev.get("previous_flight"), "t_ns": ev.get("t_ns")})


MAX_FLIGHTS = 200
"""Flights (and their results) one site's state keeps, the most recently seen: a hostile or broken
site publishing endless flight ids must not grow an operator's memory (a site flies a few a day)."""
MAX_UAVS = 16
MAX_KEYS = 2 * MAX_FLIGHTS + MAX_UAVS + 16
"""Sequence counters kept (one per key the site publishes on)."""


def _trim(d: dict, n: int) -> None:
    """Drop the oldest entries of an insertion-ordered dict down to `n`."""
    while len(d) > n:
        d.pop(next(iter(d)))


class MonitorState:
    """Everything known about one site, fed from zenoh callbacks (any thread) and read by a view.

    The reusable site-state model (the monitor's text view and the dashboard both read it): `keys`
    (the site's `KeySpace`), `alive` (None before its token was seen, then True/False) with
    `alive_changed_at` and `alive_history`, `health`/`attitude` (the latest payloads) with their
    monotonic arrival times `health_at`/`attitude_at`, `uavs` (system id → (payload, arrival)),
    `flights` (id → `FlightView`: state, photos, stage and percent, reason, recent events), `results`
    (flight id → the latest ``slopemap.result/1``), and `missed`/`bad_payloads`. Writers are the
    ``on_*`` methods; readers take `lock` (or use `render`, `wait_for`, `snapshot`)."""

    def __init__(self, keys: KeySpace):
        self.keys = keys
        self.lock = threading.Lock()
        self.changed = threading.Condition(self.lock)
        self.alive: bool | None = None
        self.alive_changed_at = 0.0
        self.alive_history: list[tuple[float, bool]] = []
        self.health: dict | None = None
        self.health_at = 0.0
        self.attitude: dict | None = None
        self.attitude_at = 0.0
        self.uavs: dict[str, tuple[dict, float]] = {}
        self.flights: collections.OrderedDict[str, FlightView] = collections.OrderedDict()
        self.results: dict[str, dict] = {}
        self.counts: collections.Counter = collections.Counter()
        self.missed = 0
        self.bad_payloads = 0
        self._last_seq: dict[str, int] = {}

    def _notify(self) -> None:
        self.changed.notify_all()

    def on_alive(self, alive: bool) -> None:
        with self.lock:
            if alive != self.alive:
                self.alive, self.alive_changed_at = alive, time.monotonic()
                self.alive_history.append((self.alive_changed_at, alive))
                del self.alive_history[:-100]
            self._notify()

    def flight(self, flight_id: str) -> FlightView:
        """The flight's view, made on first sight; at most `MAX_FLIGHTS` are kept (the latest seen), and a
        flight dropped takes its result with it."""
        fv = self.flights.get(flight_id)
        if fv is None:
            fv = self.flights[flight_id] = FlightView(flight_id)
            while len(self.flights) > MAX_FLIGHTS:
                old, _ = self.flights.popitem(last=False)
                self.results.pop(old, None)
        else:
            self.flights.move_to_end(flight_id)
        return fv

    def on_message(self, key: str, obj: dict | None) -> None:
        rel = self.keys.relative(key)
        now = time.monotonic()
        with self.lock:
            if obj is None or rel is None:
                self.bad_payloads += 1
                return
            self._count_seq(key, obj)
            if rel == ["health"]:
                self.health, self.health_at = obj, now
                self.counts["health"] += 1
            elif rel == ["machine", "attitude"]:
                self.attitude, self.attitude_at = obj, now
                self.counts["attitude"] += 1
            elif len(rel) == 3 and rel[0] == "uav" and rel[2] == "state":
                self.uavs.pop(rel[1], None)
                self.uavs[rel[1]] = (obj, now)
                _trim(self.uavs, MAX_UAVS)
                self.counts["uav"] += 1
            elif len(rel) == 3 and rel[0] == "flights" and rel[2] == "events":
                fv = self.flight(rel[1])
                fv.events.append(obj)
                fv.apply(obj, now)
                self.counts["events"] += 1
            elif len(rel) == 3 and rel[0] == "flights" and rel[2] == "result":
                self._set_result(rel[1], obj)
            elif len(rel) == 3 and rel[0] == "flights" and rel[2] == "change":
                self.flight(rel[1]).set_change(obj)
                self.counts["changes"] += 1
            elif len(rel) == 3 and rel[0] == "flights" and rel[2] == "preview":
                self.flight(rel[1]).set_preview(obj, now)
                self.counts["previews"] += 1
            self._notify()

    def _count_seq(self, key: str, obj: dict) -> None:
        seq = obj.get("seq")
        if not isinstance(seq, int):
            return
        last = self._last_seq.get(key)
        if last is not None and seq > last + 1:
            self.missed += seq - last - 1
        if last is None or seq > last or seq == 1:  # a restarted daemon counts from 1 again
            self._last_seq.pop(key, None)
            self._last_seq[key] = seq
            _trim(self._last_seq, MAX_KEYS)

    def _set_result(self, flight_id: str, obj: dict) -> None:
        self.flight(flight_id)  # first: it may drop the oldest flight and its result
        self.results.pop(flight_id, None)
        self.results[flight_id] = obj  # the same result may come by query, history and live: idempotent
        self.counts["results"] += 1

    def on_flight_list(self, rows: list[dict]) -> None:
        now = time.monotonic()
        with self.lock:
            for r in rows:
                if not isinstance(r, dict) or "id" not in r:
                    continue
                fv = self.flight(str(r["id"]))
                ev = r.get("last_event")
                if isinstance(ev, dict) and fv.last_event is None:
                    fv.apply(ev, now)  # progress (photos, stage) for a monitor that joined late
                if r.get("state") and r["state"] != "unknown":
                    fv.state = r["state"]  # the daemon's store is the authority on the state
                fv.reason = r.get("reason") or fv.reason
                if isinstance(r.get("start_ns"), int):
                    fv.start_ns = r["start_ns"]
            self._notify()

    def snapshot(self, now: float | None = None) -> dict:
        """A plain, JSON-ready copy of what is known (ages in seconds instead of arrival times)."""
        now = time.monotonic() if now is None else now
        with self.lock:
            flights = [{"id": f.id, "state": f.state, "reason": f.reason, "start_ns": f.start_ns,
                        "photos_captured": f.photos_captured, "photos_downloaded": f.photos_downloaded,
                        "photos_total": f.photos_total, "stage": f.stage, "percent": f.percent,
                        "last_event": f.last_event, "preview": f.preview,
                        "preview_text": self.preview_line(f), "change": f.change,
                        "change_text": change_text(f.change) if f.change else None} for f in self.flights.values()]
            return {"prefix": self.keys.prefix, "alive": self.alive,
                    "alive_for_s": now - self.alive_changed_at if self.alive is not None else None,
                    "health": self.health, "health_age_s": now - self.health_at if self.health else None,
                    "attitude": self.attitude,
                    "attitude_age_s": now - self.attitude_at if self.attitude else None,
                    "uavs": {sid: {**u, "age_s": now - at} for sid, (u, at) in self.uavs.items()},
                    "flights": flights, "results": dict(self.results),
                    "missed": self.missed, "bad_payloads": self.bad_payloads}

    def wait_for(self, predicate, timeout: float) -> bool:
        """Wait until `predicate(self)` holds (checked under the lock after every change)."""
        deadline = time.monotonic() + timeout
        with self.lock:
            while not predicate(self):
                left = deadline - time.monotonic()
                if left <= 0:
                    return False
                self.changed.wait(min(left, 0.2))
            return True

    # -- the view -------------------------------------------------------------------------------
    def render(self, now: float | None = None) -> str:
        now = time.monotonic() if now is None else now
        with self.lock:
            return "\n".join(self._lines(now))

    def _lines(self, now: float) -> list[str]:
        stamp = time.strftime("%Y-%m-%d %H:%M:%SZ", time.gmtime())
        if self.alive is None:
            alive = "waiting for the daemon (no alive token seen yet)"
        elif self.alive:
            alive = f"ALIVE for {format_duration(now - self.alive_changed_at)}"
        else:
            alive = f"GONE for {format_duration(now - self.alive_changed_at)}"
        lines = [f"== {self.keys.prefix}  {alive}  ({stamp}) =="]
        lines.append("health   " + (self._health_text(now) if self.health else "-"))
        lines.append("machine  " + (self._attitude_text(now) if self.attitude else "-"))
        if not self.uavs:
            lines.append("uav      -")
        for sid, (u, at) in sorted(self.uavs.items()):
            lines.append(f"uav s{sid:<4}" + self._uav_text(u, now - at))
        lines.append("flights" + ("" if self.flights else "  -"))
        # Oldest first where the daemon told us when they started; flights only seen live go last.
        order = sorted(self.flights.values(), key=lambda f: (f.start_ns is None, f.start_ns or 0))
        for fv in order[-10:]:
            lines.append("  " + self._flight_text(fv, now))
            if (line := self.preview_line(fv)) is not None:
                lines.append(f"    {line}   ({_ago(now - fv.preview_at)})")
            if fv.change is not None:
                lines.append(f"    {change_text(fv.change)}")
        if self.results:
            lines.append("results")
            for fid, res in list(self.results.items())[-5:]:
                lines.append(f"  {fid}  {_summary_text(res)}")
        if self.missed or self.bad_payloads:
            lines.append(f"(missed {self.missed} messages, {self.bad_payloads} unreadable)")
        return lines

    def _health_text(self, now: float) -> str:
        h = self.health
        parts = []
        if "uptime_s" in h:
            parts.append(f"up {format_duration(h['uptime_s'])}")
        if "disk_free_mib" in h:
            parts.append(f"disk {h['disk_free_mib']:.0f} MiB free")
        rec = h.get("recorder") or {}
        if rec:
            parts.append(f"rec {rec.get('messages', 0)} msgs, {rec.get('dropped', 0)} dropped, "
                         f"queue {rec.get('queue_depth', 0)}" + (f", ERROR {rec['error']}" if rec.get("error") else ""))
        imu = h.get("imu") or {}
        if imu:
            state = "connected" if imu.get("imu_connected") else "NOT CONNECTED"
            parts.append(f"imu {state} {h.get('imu_rate_hz', 0):.1f} Hz, {imu.get('dropped', imu.get('imu_dropped', 0))} "
                         f"drops" + (f", {imu['recorder_dropped']} unrecorded" if imu.get("recorder_dropped") else ""))
        uav = h.get("uav") or {}
        if uav:
            parts.append(f"mavlink {'up' if uav.get('link_up') else 'DOWN'} ({uav.get('flight_state', '-')})")
        jobs = h.get("jobs")
        if isinstance(jobs, dict):
            parts.append("jobs " + ", ".join(f"{k} {v}" for k, v in jobs.items()))
        pub = h.get("publisher") or {}
        if pub.get("dropped"):
            parts.append(f"zenoh dropped {pub['dropped']}")
        return " · ".join(parts) + f"   ({_ago(now - self.health_at)})"

    def _attitude_text(self, now: float) -> str:
        a = self.attitude
        text = (f"roll {_num(a.get('roll_deg'), '+7.2f')}°  pitch {_num(a.get('pitch_deg'), '+7.2f')}°  "
                f"yaw {_num(a.get('yaw_deg'), '+7.1f')}°  {'still' if a.get('stationary') else 'moving'}")
        g = a.get("gravity")
        if isinstance(g, dict):
            text += f"  gravity roll {_num(g.get('roll_deg'), '+.3f')}° pitch {_num(g.get('pitch_deg'), '+.3f')}°"
        return text + f"   ({_ago(now - self.attitude_at)})"

    @staticmethod
    def _uav_text(u: dict, age: float) -> str:
        parts = []
        if "link_up" in u:
            parts.append("link up" if u["link_up"] else "LINK LOST")
        if "armed" in u:
            parts.append("ARMED" if u["armed"] else "disarmed")
        if "landed_state" in u:
            parts.append(str(u["landed_state"]))
        if u.get("rel_alt_m") is not None:
            parts.append(f"alt {u['rel_alt_m']:.1f} m")
        if u.get("lat_deg") is not None and u.get("lon_deg") is not None:
            parts.append(f"{u['lat_deg']:.6f},{u['lon_deg']:.6f}")
        f = u.get("flight")
        if isinstance(f, dict):
            parts.append(f"flight {f.get('id')} {f.get('state')} photos {f.get('photos')}")
        return " · ".join(parts) + f"   ({_ago(age)})"

    def preview_line(self, fv: FlightView) -> str | None:
        """The flight's preview line while its map is not published yet (then the result replaces it)."""
        if fv.preview is None or fv.id in self.results:
            return None
        return preview_text(fv.preview)

    @staticmethod
    def _flight_text(fv: FlightView, now: float) -> str:
        parts = [f"{fv.id}  {fv.state:<15}"]
        if fv.photos_downloaded is not None:
            parts.append(f"photos {fv.photos_downloaded}/{fv.photos_total if fv.photos_total is not None else '?'}")
        elif fv.photos_captured is not None:
            parts.append(f"photos {fv.photos_captured}" + (f"/{fv.photos_total}" if fv.photos_total else ""))
        if fv.stage and fv.state == "processing":
            parts.append(f"stage {fv.stage}" + (f" {fv.percent:.0f}%" if isinstance(fv.percent, (int, float)) else ""))
        if fv.state in ("failed", "degraded", "no_photos", "ground_only") and fv.reason:
            parts.append(f"reason: {wire_text(fv.reason)}")
        if fv.last_event is not None:
            parts.append(f"(last {fv.last_event.get('kind')}, {_ago(now - fv.last_event_at)})")
        return "  ".join(parts)


def _int(v) -> str:
    return f"{v:,d}" if isinstance(v, int) and not isinstance(v, bool) else "?"


def preview_text(p: dict) -> str:
    """One line for a ``slopemap.preview/1``, e.g. "preview: 34/52 photos in the model, 12,345 points,
    markers seen 3, scale 1.02 m/unit ±0.004 m, ground slope 7.1°" (the monitor and the dashboard)."""
    parts = [f"preview: {_int(p.get('registered'))}/{_int(p.get('photos_received'))} photos in the model",
             f"{_int(p.get('points'))} points", f"markers seen {_int(p.get('markers_seen'))}"]
    sc = p.get("scale")
    if isinstance(sc, dict) and isinstance(sc.get("metres_per_unit"), (int, float)):
        rms = sc.get("marker_rms_m")
        parts.append(f"scale {sc['metres_per_unit']:.3g} m/unit" + (f" ±{rms:.3f} m" if isinstance(rms, (int, float))
                                                                    else ""))
    sl = p.get("slope")
    if isinstance(sl, dict) and isinstance(sl.get("mean_deg"), (int, float)):
        parts.append(f"ground slope {sl['mean_deg']:.1f}°")
    if isinstance(p.get("behind"), int) and p["behind"] > 0:
        parts.append(f"{p['behind']} behind")
    return ", ".join(parts)


WIRE_TEXT_MAX = 300


def wire_text(value, max_len: int = WIRE_TEXT_MAX) -> str:
    """A string off the wire made safe to print on a terminal: line breaks and tabs become spaces, other
    control characters (an escape sequence's ESC, a bell) "?", and the whole clipped to `max_len`."""
    text = "".join(" " if ch in "\n\r\t" else ("?" if unicodedata.category(ch)[0] == "C" else ch)
                   for ch in str(value))
    return text if len(text) <= max_len else text[:max_len - 1] + "…"


def change_text(c: dict) -> str:
    """One line for a ``slopemap.change/1`` (the monitor and the dashboard), e.g. "since
    20261216T101500Z-s1: cut 12.3 m³, fill 4.1 m³, 3 regions, machine moved 3.02 m / turned 19.8°,
    aligned on terrain ±2.1 cm", or the refusal ("since …: not compared: <reason>")."""
    since = f"since {wire_text(c.get('previous_flight') or '?', 64)}: "
    status = c.get("status")
    if status == "running":
        return since + "comparing the maps…"
    if status in ("refused", "failed"):
        why = wire_text(c.get("reason") or "?")
        return since + ("not compared: " if status == "refused" else "change failed: ") + why
    h = change_headline(c)
    al = c.get("alignment") if isinstance(c.get("alignment"), dict) else {}
    machine = (f"machine moved {_num(h['machine_shift_m'], '.2f')} m / turned {_num(h['machine_turn_deg'], '.1f')}°"
               if al.get("machine_moved") else "machine still")
    rms = h["alignment_rms_m"]
    aligned = f"aligned on {wire_text(h['alignment'], 32)}" + (f" ±{rms * 100:.1f} cm" if isinstance(rms, (int, float))
                                                               else "")
    return since + ", ".join([f"cut {_num(h['cut_m3'], '.1f')} m³", f"fill {_num(h['fill_m3'], '.1f')} m³",
                              f"{h['regions']} region{'s' if h['regions'] != 1 else ''}", machine, aligned])


def _num(v, fmt: str) -> str:
    return format(v, fmt) if isinstance(v, (int, float)) else "?"


def format_duration(s: float) -> str:
    """Seconds as "12 s", "3 min 04 s" or "2 h 05 min" (the monitor's and the dashboard's ages)."""
    s = max(0, int(s))
    if s < 60:
        return f"{s} s"
    if s < 3600:
        return f"{s // 60} min {s % 60:02d} s"
    return f"{s // 3600} h {s % 3600 // 60:02d} min"


def _ago(s: float) -> str:
    return f"{s:.1f} s ago"


def _summary_text(res: dict) -> str:
    summary = res.get("summary") if isinstance(res.get("summary"), dict) else {}
    scalars = [f"{k} {v}" for k, v in summary.items() if isinstance(v, (str, int, float, bool))][:6]
    files = res.get("files") or []
    listing = (f"{len(files)} file(s): " + ", ".join(f["name"] for f in files[:6])) if files else "no files"
    return " · ".join(scalars + [listing])


# -- the session --------------------------------------------------------------------------------------
class Fleet:
    """One zenoh session following one or many sites, each into its own `MonitorState`.

    `sites` are site names (``north`` = ``slopemap/north``), key prefixes, or ``*`` for every site under
    ``slopemap/`` (found by its ``alive`` token or its first message). The same session serves every
    site, so through a router one connection follows the whole fleet. Per site it watches the ``alive``
    token, subscribes to the key space, holds an advanced subscriber on the results (history from the
    daemons' cached publishers) and, each time a site's token (re)appears (a daemon restarted, or a
    router between us came back), asks that site for its flight list and its latest results again, so
    nothing published while the path was down is lost.

    Reading it (the monitor's view, the dashboard): `states` (prefix → `MonitorState`, the dict grows
    under `lock` as sites appear), `site_states()` (a sorted snapshot), `wait_for(predicate, timeout)`
    over the whole fleet, and `refresh_if_needed()` from the reader's own thread (never zenoh's).
    """

    def __init__(self, sites: Iterable[str], client: ClientSettings | None = None):
        sites = tuple(sites) or ("site",)
        self.wildcard = "*" in sites
        self.client = client or ClientSettings()
        self.lock = threading.Lock()
        self.changed = threading.Condition(self.lock)
        self.states: dict[str, MonitorState] = {}
        for s in sites:
            if s != "*":
                keys = KeySpace.for_site_or_prefix(s)
                self.states[keys.prefix] = MonitorState(keys)
        self.session = None
        self._entities: list = []
        self._stale: set[str] = set(self.states)

    def _patterns(self) -> list[str]:
        return [f"{SITES_ROOT}/*"] if self.wildcard else list(self.states)

    def open(self) -> Fleet:
        import zenoh.ext as zext

        self.session = self.client.open()
        try:
            for pat in self._patterns():
                self._entities.append(self.session.liveliness().declare_subscriber(
                    f"{pat}/alive", self._on_alive, history=True))
                self._entities.append(self.session.declare_subscriber(f"{pat}/**", self._on_sample))
                self._entities.append(zext.declare_advanced_subscriber(
                    self.session, f"{pat}/flights/*/result", self._on_sample,
                    history=zext.HistoryConfig(detect_late_publishers=True, max_samples=1)))
        except BaseException:
            self.close()
            raise
        return self

    def site_for(self, key: str) -> MonitorState | None:
        """The state of the site `key` belongs to; with ``*``, a new one for a site not seen before."""
        with self.lock:
            for prefix, st in self.states.items():
                if key.startswith(prefix + "/"):
                    return st
            parts = key.split("/")
            if not self.wildcard or len(parts) < 3 or parts[0] != SITES_ROOT:
                return None
            prefix = f"{SITES_ROOT}/{parts[1]}"
            st = self.states[prefix] = MonitorState(KeySpace(prefix))
            self._stale.add(prefix)
            self.changed.notify_all()
            return st

    def _on_sample(self, sample) -> None:
        st = self.site_for(str(sample.key_expr))
        if st is not None:
            st.on_message(str(sample.key_expr), _decode(sample.payload))
            self._notify()

    def _on_alive(self, sample) -> None:
        import zenoh

        st = self.site_for(str(sample.key_expr))
        if st is None:
            return
        up = sample.kind == zenoh.SampleKind.PUT
        st.on_alive(up)
        with self.lock:
            if up:
                self._stale.add(st.keys.prefix)  # a (re)started daemon or router: ask again
            self.changed.notify_all()

    def _notify(self) -> None:
        with self.lock:
            self.changed.notify_all()

    def site_states(self) -> list[MonitorState]:
        """The sites known so far, sorted by prefix (a snapshot: safe to iterate while samples come)."""
        with self.lock:
            return [self.states[p] for p in sorted(self.states)]

    def wait_for(self, predicate: Callable[[Fleet], bool], timeout: float) -> bool:
        """Wait until `predicate(self)` holds, checked after every change (or every 0.2 s)."""
        deadline = time.monotonic() + timeout
        while not predicate(self):
            left = deadline - time.monotonic()
            if left <= 0:
                return False
            with self.lock:
                self.changed.wait(min(left, 0.2))
        return True

    def refresh_if_needed(self, timeout: float = 3.0) -> bool:
        """Ask each site that (re)appeared for its flight list and latest results (the caller's thread)."""
        with self.lock:
            stale, self._stale = self._stale, set()
        for prefix in sorted(stale):
            self.refresh(prefix, timeout)
        return bool(stale)

    def refresh(self, prefix: str, timeout: float = 3.0) -> None:
        st = self.states[prefix]
        for reply in self.session.get(st.keys.flights, timeout=timeout):
            if reply.ok is not None:
                obj = _decode(reply.ok.payload)
                if obj and isinstance(obj.get("flights"), list):
                    st.on_flight_list(obj["flights"])
        for sel in (f"{prefix}/flights/*/result", f"{prefix}/flights/*/preview", f"{prefix}/flights/*/change"):
            for reply in self.session.get(sel, timeout=timeout):
                if reply.ok is not None:
                    st.on_message(str(reply.ok.key_expr), _decode(reply.ok.payload))
        self._notify()

    def render(self) -> str:
        """One section per site, each as `MonitorState.render` draws it, under a one-line fleet summary."""
        states = self.site_states()
        if len(states) == 1 and not self.wildcard:
            return states[0].render()
        alive = sum(1 for s in states if s.alive)
        head = f"== fleet: {len(states)} site(s), {alive} alive =="
        if not states:
            return head + "\nwaiting for sites (no alive token seen yet)"
        return "\n\n".join([head] + [s.render() for s in states])

    def close(self) -> None:
        for e in self._entities:
            try:
                e.undeclare()
            except Exception:
                pass
        self._entities = []
        if self.session is not None:
            self.session.close()
            self.session = None

    def __enter__(self) -> Fleet:
        return self.open()

    def __exit__(self, *exc) -> None:
        self.close()


class Monitor(Fleet):
    """A `Fleet` of one site, with that site's `MonitorState` as `state`."""

    def __init__(self, keys: KeySpace, client: ClientSettings | None = None):
        super().__init__([keys.prefix], client)
        self.keys = keys

    @property
    def state(self) -> MonitorState:
        return self.states[self.keys.prefix]

    def refresh(self, prefix: str | None = None, timeout: float = 3.0) -> None:
        super().refresh(prefix or self.keys.prefix, timeout)


def run_monitor(connect: list[str] | str | None, key_prefix_or_site: str | Iterable[str], *, once: bool = False,
                out: TextIO | None = None, interval_s: float = 1.0, wait_s: float = 5.0,
                duration_s: float | None = None, client: ClientSettings | None = None,
                stop: threading.Event | None = None) -> int:
    """The live view until interrupted (or `duration_s`); with `once`, wait up to `wait_s` for every
    site (with ``*``: at least one) to be alive with its health, print one view and return 0 when every
    site is alive, 1 otherwise."""
    out = out or sys.stdout
    sites = [key_prefix_or_site] if isinstance(key_prefix_or_site, str) else list(key_prefix_or_site)
    client = client or ClientSettings.of(connect)
    stop = stop or threading.Event()
    with Fleet(sites, client) as fleet:
        if once:
            return _once(fleet, out, wait_s)
        tty = hasattr(out, "isatty") and out.isatty()
        deadline = time.monotonic() + duration_s if duration_s else None
        while not stop.is_set() and (deadline is None or time.monotonic() < deadline):
            fleet.refresh_if_needed()
            view = fleet.render()
            out.write(("\x1b[H\x1b[2J" + view + "\n") if tty else (view + "\n\n"))
            out.flush()
            stop.wait(interval_s)
    return 0


def _all_up(fleet: Fleet) -> bool:
    states = fleet.site_states()
    return bool(states) and all(s.alive is True and s.health is not None for s in states)


def _once(fleet: Fleet, out: TextIO, wait_s: float) -> int:
    t0 = time.monotonic()
    if fleet.wait_for(_all_up, wait_s):
        # Attitude comes at 5 Hz and UAV state at 2 Hz: give them a moment to show up too.
        fleet.wait_for(lambda f: False, min(SETTLE_S, max(0.0, wait_s - (time.monotonic() - t0))))
    fleet.refresh_if_needed()
    print(fleet.render(), file=out, flush=True)
    states = fleet.site_states()
    return 0 if states and all(s.alive for s in states) else 1



# -- files and commands ------------------------------------------------------------------------------
def _error_text(err) -> str:
    obj = _decode(err.payload)
    if obj and "error" in obj:
        return str(obj["error"])
    try:
        return err.payload.to_string()
    except Exception:
        return "(unreadable error reply)"


def _get_one(session, selector, *, timeout: float, payload=None, attachment=None):
    """The first reply to a query: ('ok', sample) or ('err', text), or None when nobody answered."""
    for reply in session.get(selector, timeout=timeout, payload=payload, attachment=attachment):
        if reply.ok is not None:
            return "ok", reply.ok
        return "err", _error_text(reply.err)
    return None


def list_files(connect, key_prefix: str, flight_id: str, *, session=None, timeout: float = 10.0) -> list[dict]:
    """The products of a flight that `fetch_file` can download: [{name, size, mtime_ns}]."""
    keys = KeySpace.for_site_or_prefix(key_prefix)
    own = session is None
    session = session or ClientSettings.of(connect).open()
    try:
        got = _get_one(session, keys.flight_files(flight_id), timeout=timeout)
    finally:
        if own:
            session.close()
    if got is None:
        raise FetchError(f"no answer for {keys.flight_files(flight_id)} within {timeout:g} s: is the daemon alive?")
    if got[0] == "err":
        raise FetchError(got[1])
    return (_decode(got[1].payload) or {}).get("files", [])


BUSY_BACKOFF_S = (0.2, 0.5, 1.0, 2.0, 4.0, 8.0)
"""Waits before asking again for a piece the daemon answered "busy" (its pieces lane full: another
operator's download, or a flood); about 16 s in all before giving up."""


def _get_piece(session, key: str, offset: int, piece_bytes: int, *, timeout: float, retries: int):
    """One piece of a product: (its metadata, its bytes); raises `FetchError`. A piece answered "busy"
    is asked for again after `BUSY_BACKOFF_S`; a piece not answered at all, `retries` times."""
    import zenoh

    selector = zenoh.Selector(key, {"offset": str(offset), "length": str(piece_bytes)})
    got, silent, busy = None, 0, iter(BUSY_BACKOFF_S)
    while silent < retries:
        got = _get_one(session, selector, timeout=timeout)
        if got is None:
            silent += 1
            continue
        if got[0] == "err" and str(got[1]).startswith("busy"):
            wait = next(busy, None)
            if wait is not None:
                time.sleep(wait)  # the daemon asked us to come back later: a backoff, not a test wait
                continue
        break
    if got is None:
        raise FetchError(f"{key}: no answer for the piece at {offset} after {retries} tries: is the daemon alive?")
    if got[0] == "err":
        raise FetchError(f"{key}: {got[1]}")
    sample = got[1]
    meta = _decode(sample.attachment) if sample.attachment is not None else None
    if not meta or "size" not in meta:
        raise FetchError(f"{key}: the reply carries no piece metadata")
    data = sample.payload.to_bytes()
    if meta.get("offset") != offset or meta.get("length") != len(data):
        raise FetchError(f"{key}: piece at {offset} came back as {meta.get('offset')}+{len(data)}")
    return meta, data


def _download(session, key: str, part: Path, *, piece_bytes: int, timeout: float, retries: int,
              progress: Callable[[int, int], None] | None = None) -> None:
    """Every piece of `key` into `part`, checked against the first piece's size and sha256; `progress`
    (bytes so far, size) after each piece."""
    first: dict | None = None
    h = hashlib.sha256()
    offset = 0
    with open(part, "wb") as f:
        while True:
            meta, data = _get_piece(session, key, offset, piece_bytes, timeout=timeout, retries=retries)
            if first is None:
                first = meta
            elif any(meta.get(k) != first.get(k) for k in ("size", "mtime_ns", "sha256")):
                raise FetchError(f"{key}: the file changed on the daemon while downloading; try again")
            f.write(data)
            h.update(data)
            offset += len(data)
            if progress is not None:
                progress(offset, int(meta["size"]))
            if offset >= meta["size"]:
                break
            if not data:
                raise FetchError(f"{key}: empty piece at {offset} of {meta['size']}")
        f.flush()
        os.fsync(f.fileno())
    if offset != first["size"]:
        raise FetchError(f"{key}: got {offset} bytes, expected {first['size']}")
    if first.get("sha256") and h.hexdigest() != first["sha256"]:
        raise FetchError(f"{key}: sha256 mismatch ({h.hexdigest()} != {first['sha256']})")


def fetch_file(connect, key_prefix: str, flight_id: str, name: str, dest: Path, *,
               piece_bytes: int = DEFAULT_PIECE_BYTES, timeout: float = 10.0, session=None,
               retries: int = 3, progress: Callable[[int, int], None] | None = None) -> Path:
    """Download the product `name` of `flight_id` into `dest` (a folder, or the file's path) in
    pieces of `piece_bytes`; verify size and sha256, then rename ``.part`` into place. Returns the
    path written; raises `FetchError` (also for names the daemon refuses)."""
    parts = split_product_name(name)  # "dod.tif" or "change/dod.tif"
    if isinstance(parts, str):
        raise FetchError(f"refused: {parts}")
    keys = KeySpace.for_site_or_prefix(key_prefix)
    dest = Path(dest)
    target = dest / parts[1] if dest.is_dir() else dest
    part = target.with_name(target.name + ".part")
    own = session is None
    session = session or ClientSettings.of(connect).open()
    try:
        _download(session, keys.flight_file(flight_id, name), part, piece_bytes=piece_bytes, timeout=timeout,
                  retries=retries, progress=progress)
        os.replace(part, target)
        return target
    except BaseException:
        part.unlink(missing_ok=True)
        raise
    finally:
        if own:
            session.close()


def request_reprocess(connect, key_prefix: str, flight_id: str, token: str, *, session=None,
                      timeout: float = 10.0) -> dict:
    """Ask the daemon to reprocess a flight; return its reply or raise `CommandRefused`."""
    keys = KeySpace.for_site_or_prefix(key_prefix)
    own = session is None
    client = connect if isinstance(connect, ClientSettings) else ClientSettings.of(connect)
    if own and (why := client.command_problem()):
        raise CommandRefused(why)
    session = session or client.open()
    try:
        req = json.dumps({"schema": SCHEMA_COMMAND, "flight": flight_id})  # the token goes as the attachment
        got = _get_one(session, keys.reprocess, timeout=timeout, payload=req, attachment=token.encode() or None)
    finally:
        if own:
            session.close()
    if got is None:
        raise CommandRefused(f"no answer for {keys.reprocess} within {timeout:g} s: is the daemon alive?")
    if got[0] == "err":
        raise CommandRefused(got[1])
    return _decode(got[1].payload) or {}


# -- entry points ------------------------------------------------------------------------------------
def _add_session_args(p: argparse.ArgumentParser, *, many: bool = False) -> None:
    p.add_argument("--connect", action="append", metavar="ENDPOINT",
                   help=f"the daemon's (or a router's) zenoh endpoint; repeatable (default {DEFAULT_CONNECT[0]})")
    g = p.add_mutually_exclusive_group()
    if many:
        g.add_argument("--site", action="append", help="site name (key prefix slopemap/SITE); repeatable, "
                                                       "or '*' for every site the router knows (default: site)")
        g.add_argument("--prefix", action="append", help="a daemon's zenoh.key_prefix, when it is not "
                                                         "slopemap/SITE; repeatable")
    else:
        g.add_argument("--site", help="site name: the key prefix is slopemap/SITE (default: site)")
        g.add_argument("--prefix", help="the daemon's zenoh.key_prefix, when it is not slopemap/SITE")
    p.add_argument("--mode", choices=["peer", "client"], default="peer",
                   help="peer (default: waits and reconnects by itself) or client (through a router)")
    p.add_argument("--tls-ca", type=Path, help="CA certificate that signed the daemon's (for tls/ endpoints)")
    p.add_argument("--tls-cert", type=Path, help="our certificate, when the daemon requires mutual TLS")
    p.add_argument("--tls-key", type=Path, help="our private key, when the daemon requires mutual TLS")
    p.add_argument("--usrpwd-file", type=Path, help="our user:password (one line, mode 600) for zenoh's "
                   "user-password authentication")


def _client(args) -> tuple[ClientSettings, str]:
    client = ClientSettings(connect=tuple(args.connect or DEFAULT_CONNECT), mode=args.mode,
                            tls_root_ca_certificate=args.tls_ca, tls_certificate=args.tls_cert,
                            tls_private_key=args.tls_key, usrpwd_file=args.usrpwd_file)
    return client, args.prefix or args.site or "site"


def _sites(args) -> list[str]:
    """Monitor's sites: every --site and --prefix given (one of the two), else the default site."""
    return list(args.prefix or args.site or ["site"])


def monitor_parser(p: argparse.ArgumentParser | None = None) -> argparse.ArgumentParser:
    p = p or argparse.ArgumentParser(prog="slopemap monitor")
    p.description = ("The operator's live view of one or many daemons over zenoh (directly, or through a "
                     "router): per site alive, health, machine attitude, UAV, flights and their progress, "
                     "results. Redraws about once a second. While a UAV flies, each flight shows its in-flight "
                     "preview (photos in the model, points, markers seen, scale, ground slope) until its result "
                     "replaces it.")
    _add_session_args(p, many=True)
    p.add_argument("--once", action="store_true", help="print one view and exit (0 when every site is alive)")
    p.add_argument("--wait", type=float, default=5.0, metavar="S", help="with --once: wait up to S s for the sites")
    p.add_argument("--interval", type=float, default=1.0, metavar="S", help="redraw every S s")
    p.add_argument("--duration", type=float, default=None, metavar="S", help="stop by itself after S s")
    return p


def fetch_parser(p: argparse.ArgumentParser | None = None) -> argparse.ArgumentParser:
    p = p or argparse.ArgumentParser(prog="slopemap fetch")
    p.description = ("Download a product of a flight over zenoh (in pieces, checked by size and sha256). "
                     "Without FILE, list the flight's products.")
    p.add_argument("flight", metavar="FLIGHT", help="flight id, e.g. 20261214T101500Z-s1")
    p.add_argument("file", metavar="FILE", nargs="?", help="product file name, e.g. report.json")
    p.add_argument("--out", type=Path, default=Path("."), metavar="DIR", help="folder to write into (default .)")
    _add_session_args(p)
    return p


def main_monitor(argv: list[str] | None = None, *, out: TextIO | None = None) -> int:
    return monitor_command(monitor_parser().parse_args(argv), out=out)


def main_fetch(argv: list[str] | None = None, *, out: TextIO | None = None) -> int:
    return fetch_command(fetch_parser().parse_args(argv), out=out)


def monitor_command(args: argparse.Namespace, *, out: TextIO | None = None) -> int:
    """`slopemap monitor` from arguments parsed by a parser that `monitor_parser` filled."""
    client, _ = _client(args)
    prefix = _sites(args)
    stop = threading.Event()
    try:
        with stop_on(stop):
            return run_monitor(None, prefix, once=args.once, out=out, interval_s=args.interval, wait_s=args.wait,
                               duration_s=args.duration, client=client, stop=stop)
    except PublisherError as e:
        print(e, file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 0


def fetch_command(args: argparse.Namespace, *, out: TextIO | None = None) -> int:
    """`slopemap fetch` from arguments parsed by a parser that `fetch_parser` filled."""
    out = out or sys.stdout
    client, prefix = _client(args)
    try:
        session = client.open()
    except PublisherError as e:
        print(e, file=sys.stderr)
        return 2
    try:
        if not args.file:
            for f in list_files(None, prefix, args.flight, session=session):
                print(f"{f['name']:<32} {f['size']:>14,d} bytes", file=out)
            return 0
        args.out.mkdir(parents=True, exist_ok=True)
        t0 = time.monotonic()
        bar = CountProgress(f"fetch {args.file}", scale_bytes=True)
        try:
            path = fetch_file(None, prefix, args.flight, args.file, args.out, session=session, progress=bar.update)
        finally:
            bar.close()
        dt = time.monotonic() - t0
        size = path.stat().st_size
        print(f"{path}: {size:,d} bytes in {dt:.1f} s ({size / 2**20 / max(dt, 1e-6):.1f} MiB/s), size and sha256 "
              "verified", file=out)
        return 0
    except FetchError as e:
        print(f"fetch failed: {e}", file=sys.stderr)
        return 1
    finally:
        session.close()


if __name__ == "__main__":
    sys.exit(main_fetch(sys.argv[2:]) if sys.argv[1:2] == ["fetch"] else main_monitor(sys.argv[1:]))
