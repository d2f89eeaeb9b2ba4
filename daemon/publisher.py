"""Tells the world over Eclipse Zenoh: liveliness, health, live state, flight progress, results, files.

One zenoh session per daemon. Publishing never blocks the caller: every ``publish_*``
call only appends to a bounded queue (a few microseconds) and one publisher thread does the zenoh
work; when the queue is full the *oldest* item is dropped and counted, and the zenoh publishers use
``CongestionControl.DROP`` so a slow peer costs samples, never the recorder's time. Queries are
answered by worker threads (zenoh's own threads only check their size and hand them over), in three
lanes with their own bounded queues, workers and per-peer limits (`QUERY_LANES`): ``meta`` (flights,
results, file listings), ``pieces`` (file pieces) and ``commands``; a full lane answers "busy" at
once, so a flood of file pieces never delays a flight list, and file data held at any time is at most
the pieces workers × 4 MiB. A query's payload over 1 KiB (a command's over 64 KiB) or an attachment
over 1 KiB is refused by its raw length, before anything of it is read. zenoh tells a queryable
nothing about who asked (``query.source_info`` is the querier's own, optional claim), so per-peer
limits count a claimed zenoh id as one peer and everyone else as one "anonymous" peer.

Key space, under ``<prefix>`` = ``slopemap/<site>`` (``zenoh.key_prefix`` overrides it)::

    key under <prefix>          kind        payload schema                 rate / when
    alive                       liveliness  (a token, no payload)          while the daemon runs
    health                      put         slopemap.health/1              as the daemon sends it (1 Hz)
    machine/attitude            put         slopemap.attitude/1            at most 5 Hz (limited here)
    uav/<sysid>/state           put         slopemap.uav_state/1           at most 2 Hz per system id
    flights/<id>/events         put         slopemap.flight_event/1        each lifecycle/progress step
    flights/<id>/result         put, cached slopemap.result/1              once per (re)processing
    flights/<id>/preview        put         slopemap.preview/1             while flying, at most 1 per 2 s
    flights/<id>/change         put         slopemap.change/1              once per change, after the result
    flights                     queryable   slopemap.flights/1             on request
    flights/<id>/result         queryable   slopemap.result/1              on request (<id> may be *)
    flights/<id>/preview        queryable   slopemap.preview/1             on request (<id> may be *)
    flights/<id>/change         queryable   slopemap.change/1              on request (<id> may be *)
    flights/<id>/files          queryable   slopemap.files/1               on request
    flights/<id>/files/<name>   queryable   bytes + slopemap.file_piece/1  ?offset=O;length=L (see Files)
    commands/reprocess          queryable   slopemap.command/1 -> slopemap.command_reply/1

Payloads are compact UTF-8 JSON (encoding ``application/json``); non-finite numbers become ``null``.
Every put payload carries the same envelope (query replies carry at least ``schema``):

- ``schema``: ``"slopemap.<name>/<version>"``; the version goes up only when a field changes meaning
  or disappears (new fields may appear at any time: readers ignore what they do not know).
- ``t_ns``: the daemon's wall clock (ns since the epoch) when the caller handed the message over.
- ``seq``: per key, +1 for every message the caller handed over; a gap means messages were dropped
  (by the daemon's queue or by the network), so a monitor can count what it missed.

Per schema, beyond the envelope:

- ``slopemap.health/1``: whatever the daemon measures (``uptime_s``, ``disk_free_mib``, ``disk_low``, ``recorder``
  {messages, bytes, dropped, queue_depth, file, error}, ``imu`` {...}, ``uav`` {...}, ``imu_rate_hz``,
  later ``jobs``), plus ``publisher`` {published, dropped, rate_limited, queue_depth, errors, queries}
  added here.
- ``slopemap.attitude/1``: the attitude estimate (``roll_deg``, ``pitch_deg``, ``yaw_deg``,
  ``quaternion`` {w,x,y,z}, ``stationary``, optional ``gravity`` {roll_deg, pitch_deg, ...}).
- ``slopemap.uav_state/1``: ``system_id``, ``link_up``, ``armed``, ``landed_state``, ``lat_deg``,
  ``lon_deg``, ``alt_amsl_m``, ``rel_alt_m``, ``heading_deg``, ``flight`` {id, state, photos}
  (see :func:`uav_state_fields`; absent fields are unknown).
- ``slopemap.flight_event/1``: ``flight`` (id), ``kind`` and the kind's fields. The publisher is a
  listener of the daemon's event bus; `FLIGHT_EVENT_WIRE` maps each typed lifecycle event onto its
  kind (:func:`flight_event_for`), and ``monitor`` reads the same table back::

    lifecycle event          kind                 fields (besides flight, kind)            monitor: state
    FlightStarted            started              system_id                                armed
    FlightAirborne           airborne             system_id                                in_air
    FlightLanded             ended                system_id, duration_s, photos,           landed
                                                  expected, link_losses
    FlightLinkLost           link_lost            silent_s (only with an open flight)      -
    FlightLinkRegained       link_regained        armed (only with an open flight)         -
    FlightResumed            resumed              photos                                   -
    PhotoCaptured            photos               captured, image_index                    -
    PhotoDownloaded          photos               downloaded, total, image_index           -
    PhotoFailed              photo_failed         image_index, [attempt], reason           -
    PhotoWaitingForSpace     waiting_for_space    image_index, free_mib, retry_in_s, reason -
    ImagesComplete           images_complete      photos, failed                           images_complete
    FlightRecorded           recorded             path, photos, messages                   recorded
    FlightRecordRetry        record_retry         attempt, retry_in_s, reason              -
    FlightProcessing         processing           conf                                     processing
    FlightProgress           stage                stage, percent, message                  processing
    FlightDone               done                 the summary                              done
    FlightDegraded           degraded             the summary, degraded [{code, reason,    degraded
                                                  ...}], missing [photo names]
    FlightFailed             failed               reason                                   failed
    FlightNoPhotos           no_photos            path, reason                             no_photos
    FlightGroundOnly         ground_only          path, photos, reason                     ground_only
    PhotoNotTaken            photo_not_taken      image_index, requests, reason            -
    FlightChangeStarted      change_started       previous_flight                          -
    FlightChangeDone         change_done          previous_flight, cut_m3, fill_m3, net_m3, -
                                                  regions, machine_shift_m, machine_turn_deg,
                                                  alignment, alignment_rms_m, change_after_map_s
    FlightChangeFailed       change_failed        previous_flight, code, reason            -
    FeaturesUnavailable      unavailable          reason                                   -
    FeaturesWorkerDied       worker_died          returncode, described, note              -
    FeaturesPrepared         prepared             photos_sent, described, failed,          -
                                                  cpu_seconds
    (reprocess command)      reprocess_requested  -                                        queued
    (reserved)               queued               -                                        queued

  Other events (photo retries and re-requests, device and daemon events) are not published.
  A `FlightDone`, a `FlightDegraded` (its result also carries ``degraded`` and ``missing``), or a
  `FlightFailed` of a pipeline job, also publishes the flight's result.
- ``slopemap.result/1``: ``flight``, ``summary`` (the pipeline's summary dict, as given) and
  ``files`` [{name, size, mtime_ns}] (the products that can be fetched).
- ``slopemap.preview/1``: the in-flight map so far, as the in-flight worker made it (a
  `FlightPreview` event): ``flight``, ``photos_received``, ``photos_described``, ``photos_matched``,
  ``registered``, ``points``, ``markers_seen``, ``scale`` (null or {metres_per_unit, marker_rms_m,
  corners}), ``slope`` (null or {mean_deg, median_deg, frame, cells}), ``cloud`` {frame, points
  [[x, y, z], ...]} (at most `PREVIEW_CLOUD_MAX` points; more are thinned here), ``cpu_s``,
  ``behind``; the worker's own ``t_ns`` becomes ``made_t_ns`` (the envelope's ``t_ns`` is the
  daemon's, as everywhere). Puts are limited to one per `PREVIEW_MIN_PERIOD_S` per flight; the latest
  preview of each flight (limited or not) is kept and answered by the ``flights/<id>/preview``
  queryable, so a monitor that joins mid-flight sees it at once.
- ``slopemap.change/1``: a flight's change against the site's accepted map before it
  (daemon/change_jobs.py): ``flight``, ``previous_flight``, ``status`` ("done", "refused": the maps
  cannot be compared, "failed"), when done the change's ``change.json`` (cut_m3, fill_m3, net_m3,
  regions, alignment {...}, ...) and ``change_after_map_s``, else ``code`` and ``reason``; ``files``
  [{name, size, mtime_ns}] of the flight's ``change/`` folder. The latest change of each flight is
  kept and answered by the ``flights/<id>/change`` queryable (after a restart, read back through the
  ``load_change`` callback).
- ``slopemap.flights/1`` (reply): ``flights`` [{id, state, reason, system_id, start_ns, end_ns,
  link_losses, has_result, last_event}], oldest first; ``last_event`` is the flight's latest event
  payload, so a monitor that joins late sees the progress at once.
- ``slopemap.files/1`` (reply): ``flight``, ``files`` [{name, size, mtime_ns}].
- ``slopemap.error/1`` (every error reply, via ``reply_err``): ``error`` (what is wrong, for a
  person), ``key``.

Results for late joiners: the latest result of each flight is kept (in memory, and through the
``load_result`` callback after a restart) and answered by the ``flights/<id>/result`` queryable; it is
also published through a zenoh-ext ``AdvancedPublisher`` with a one-sample cache and publisher
detection, so an ``AdvancedSubscriber`` with ``HistoryConfig(detect_late_publishers=True)`` gets it
on declaration (this needs ``timestamping`` on, which this module sets).

Files (products of a flight in ``<data_dir>/flights/<id>/``): names only, no paths, and only of a
flight this daemon knows (``list_flights``, or one it published). A name is refused (error reply) when
it contains ``/``, is ``.``/``..``, starts with ``.``, names a write in progress (``*.tmp``,
``*.part``, ``*.part.json``, ``*.active``: `core.atomic.is_temporary`), holds a wildcard, or is not
a regular file with one name (no hard link) directly in that flight's folder or in one of its
`PRODUCT_SUBDIRS` (``change/dod.tif``: the one ``/`` allowed); ``flights``, the flight's folder, the
subfolder and the file are each opened without following a link (`open_product`), so a link
anywhere below the data dir (the data dir itself is resolved once) is refused. Such names are left
out of the listing too. Large files come in
pieces: ``get <prefix>/flights/<id>/files/<name>?offset=O;length=L`` replies with bytes
``[O, O+L)`` as the payload (``L`` defaults to 1 MiB and is capped at 4 MiB; a piece at or past the
end is empty) and a ``slopemap.file_piece/1`` JSON attachment: ``flight``, ``name``, ``size``,
``mtime_ns``, ``sha256`` (of the whole file), ``offset``, ``length`` (of this piece). A reader asks
for pieces until ``offset + length == size`` and checks the size and the sha256 (``monitor.fetch_file``);
a change of ``size``/``mtime_ns``/``sha256`` between pieces means the file changed under it.

Commands: ``get <prefix>/commands/reprocess`` with a JSON payload ``{"schema": "slopemap.command/1",
"flight": "<id>"}`` (at most 64 KiB) and the token (UTF-8) as the query's attachment, so the
credentials are checked before the payload is parsed. Refused (error reply, never a timeout) unless
the daemon has a command token configured (``zenoh.command_token_file``) *and* the attachment is the same token;
also refused for an unknown flight, when no reprocess handler is installed, or when the handler
returns False (the flight cannot be reprocessed now, e.g. it is still processing). Accepted: a reply
``{"schema": "slopemap.command_reply/1", "ok": true, "command": "reprocess", "flight": id}`` after
``on_reprocess(flight_id)`` returned. The token would travel in clear over plain TCP, so a token
with any endpoint beyond loopback that is not ``tls/`` is refused at config time (and the monitor
refuses to send one so); zenoh's ``access_control`` (``zenoh.access_control``, daemon/zenoh_auth.py)
lets only the daemon's identity declare these queryables and only commanders query ``commands/**``.
Queries with wildcards never reach a command.
"""

from __future__ import annotations

import collections
import dataclasses
import errno
import hashlib
import hmac
import json
import logging
import math
import os
import queue
import re
import stat
import threading
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from slopemap.core.atomic import is_temporary
from slopemap.core.errors import SlopemapError

from . import zenoh_auth
from .lifecycle import (Event, FeaturesPrepared, FlightChangeDone, FlightChangeFailed, FlightChangeStarted, FeaturesUnavailable, FeaturesWorkerDied, FlightAirborne,
                        FlightDegraded, FlightDone, FlightEvent, FlightFailed, FlightGroundOnly, FlightLanded,
                        FlightPreview,
                        FlightNoPhotos, PhotoNotTaken, FlightLinkLost, FlightLinkRegained, FlightProcessing,
                        FlightProgress, FlightRecorded, FlightRecordRetry, FlightResumed, FlightStarted, FlightState,
                        ImagesComplete, PhotoCaptured, PhotoDownloaded, PhotoFailed, PhotoWaitingForSpace, job_result)
from .logs import log_event

log = logging.getLogger("slopemap.daemon.publisher")

SCHEMA_HEALTH = "slopemap.health/1"
SCHEMA_ATTITUDE = "slopemap.attitude/1"
SCHEMA_UAV_STATE = "slopemap.uav_state/1"
SCHEMA_FLIGHT_EVENT = "slopemap.flight_event/1"
SCHEMA_RESULT = "slopemap.result/1"
SCHEMA_FLIGHTS = "slopemap.flights/1"
SCHEMA_FILES = "slopemap.files/1"
SCHEMA_FILE_PIECE = "slopemap.file_piece/1"
SCHEMA_COMMAND = "slopemap.command/1"
SCHEMA_COMMAND_REPLY = "slopemap.command_reply/1"
SCHEMA_ERROR = "slopemap.error/1"
SCHEMA_PREVIEW = "slopemap.preview/1"
SCHEMA_CHANGE = "slopemap.change/1"

ATTITUDE_MIN_PERIOD_S = 0.2
UAV_STATE_MIN_PERIOD_S = 0.5
PREVIEW_MIN_PERIOD_S = 2.0
"""Previews of one flight go out at most this often (the worker makes one every few photos; this only
guards the link against a worker gone wild). A limited preview is still kept for the queryable."""
PREVIEW_CLOUD_MAX = 2000
PREVIEWS_KEPT = 64
CHANGES_KEPT = 64
PRODUCT_SUBDIRS = ("change",)
"""Folders of a flight whose files are products too (``change/dod.tif``): one level, these names only."""

DEFAULT_PIECE_BYTES = 1 << 20
MAX_PIECE_BYTES = 4 << 20
DEFAULT_QUEUE_SIZE = 1024
COMMAND_PAYLOAD_MAX = 64 << 10
"""A command's payload (a small JSON object) at most; checked on the raw length before anything is read."""
QUERY_PAYLOAD_MAX = 1 << 10
"""Metadata and file-piece queries carry no payload; a bigger one is refused unread."""
ATTACHMENT_MAX = 1 << 10
"""The attachment (a command's credentials) at most."""
RESULT_PUBLISHERS_KEPT = 16
"""Advanced publishers (each holds a cache and a liveliness token) kept for the most recent flights;
older results are still answered by the queryable."""
WILDCARD_RESULTS_MAX = 50
CLOSE_DRAIN_S = 1.0

FLIGHT_ID_RE = re.compile(r"[A-Za-z0-9_-]{1,128}")


@dataclass(frozen=True)
class LaneSpec:
    """One query lane: its own bounded queue and worker threads, so one kind of query can never take
    the others' places (a flood of file pieces fills only the pieces lane)."""

    name: str
    size: int
    """Queries waiting at most; one more is answered "busy" at once."""
    workers: int
    per_peer: int
    """Queries (waiting or being answered) per peer at most (see `Publisher._peer_of`)."""


QUERY_LANES = (LaneSpec("meta", 64, 1, 64), LaneSpec("pieces", 16, 2, 8), LaneSpec("commands", 4, 1, 2))
"""meta: flights, results, file listings (small, quick); pieces: file pieces (each worker holds at most
one piece of ≤ MAX_PIECE_BYTES, so pieces hold ≤ workers × 4 MiB of file data at any time); commands."""



def _rest(ev: FlightEvent) -> dict:
    """The event's fields without its flight id (which the payload carries on its own)."""
    return {k: v for k, v in ev.fields().items() if k != "flight"}


@dataclass(frozen=True)
class WireKind:
    """One row of the flight-event table: the ``kind`` on the wire, its fields, the state it implies."""

    kind: str
    state: FlightState | None = None
    """The flight state a monitor infers from this kind (None: the state does not change)."""
    payload: Callable[[FlightEvent], dict] = _rest


FLIGHT_EVENT_WIRE: dict[type[FlightEvent], WireKind] = {
    FlightStarted: WireKind("started", FlightState.ARMED),
    FlightAirborne: WireKind("airborne", FlightState.IN_AIR),
    FlightLanded: WireKind("ended", FlightState.LANDED),
    FlightLinkLost: WireKind("link_lost"),
    FlightLinkRegained: WireKind("link_regained"),
    FlightResumed: WireKind("resumed"),
    PhotoCaptured: WireKind("photos", payload=lambda e: {"captured": e.photos, "image_index": e.image_index}),
    PhotoDownloaded: WireKind("photos", payload=lambda e: {"downloaded": e.done, "total": e.total,
                                                           "image_index": e.image_index}),
    PhotoFailed: WireKind("photo_failed"),
    PhotoWaitingForSpace: WireKind("waiting_for_space"),
    ImagesComplete: WireKind("images_complete", FlightState.IMAGES_COMPLETE),
    FlightRecorded: WireKind("recorded", FlightState.RECORDED),
    FlightRecordRetry: WireKind("record_retry"),
    FlightProcessing: WireKind("processing", FlightState.PROCESSING),
    FlightProgress: WireKind("stage", FlightState.PROCESSING),
    FlightDone: WireKind("done", FlightState.DONE),
    FlightDegraded: WireKind("degraded", FlightState.DEGRADED,
                             payload=lambda e: {**e.summary, "degraded": e.degraded, "missing": e.missing}),
    FlightFailed: WireKind("failed", FlightState.FAILED),
    FlightNoPhotos: WireKind("no_photos", FlightState.NO_PHOTOS),
    FlightGroundOnly: WireKind("ground_only", FlightState.GROUND_ONLY),
    PhotoNotTaken: WireKind("photo_not_taken"),
    FeaturesUnavailable: WireKind("unavailable"),
    FeaturesWorkerDied: WireKind("worker_died"),
    FeaturesPrepared: WireKind("prepared"),
    FlightChangeStarted: WireKind("change_started"),
    FlightChangeDone: WireKind("change_done"),
    FlightChangeFailed: WireKind("change_failed"),
}
"""Every lifecycle event that goes out on ``flights/<id>/events``, and how (the module docstring's table)."""

REPROCESS_REQUESTED = WireKind("reprocess_requested", FlightState.QUEUED)
"""Sent by the publisher itself when it accepted a reprocess command (not a bus event)."""
QUEUED = WireKind("queued", FlightState.QUEUED)
"""Reserved: a monitor reads it as the queued state."""

FLIGHT_EVENT_KINDS = tuple(dict.fromkeys(
    [w.kind for w in FLIGHT_EVENT_WIRE.values()] + [REPROCESS_REQUESTED.kind, QUEUED.kind]))
KIND_STATE: dict[str, FlightState] = {w.kind: w.state for w in (*FLIGHT_EVENT_WIRE.values(), REPROCESS_REQUESTED, QUEUED)
                                      if w.state is not None}
"""The flight state each wire kind implies (for the monitor)."""


class PublisherError(SlopemapError):
    """The zenoh session cannot be opened or configured; the message says which setting and why."""


# -- key space ------------------------------------------------------------------------------------
@dataclass(frozen=True)
class KeySpace:
    """The key space (the table in the module docstring) under one prefix; shared by the publisher and
    the monitor."""

    prefix: str

    @classmethod
    def for_site_or_prefix(cls, site_or_prefix: str) -> KeySpace:
        """``"north"`` means ``slopemap/north``; anything with a ``/`` is a prefix as it is."""
        p = site_or_prefix.strip("/")
        return cls(p if "/" in p else f"slopemap/{p}")

    @property
    def alive(self) -> str:
        return f"{self.prefix}/alive"

    @property
    def health(self) -> str:
        return f"{self.prefix}/health"

    @property
    def attitude(self) -> str:
        return f"{self.prefix}/machine/attitude"

    def uav_state(self, system_id: int | str) -> str:
        return f"{self.prefix}/uav/{system_id}/state"

    @property
    def flights(self) -> str:
        return f"{self.prefix}/flights"

    def flight_events(self, flight_id: str) -> str:
        return f"{self.prefix}/flights/{flight_id}/events"

    def flight_result(self, flight_id: str) -> str:
        return f"{self.prefix}/flights/{flight_id}/result"

    def flight_preview(self, flight_id: str) -> str:
        return f"{self.prefix}/flights/{flight_id}/preview"

    def flight_change(self, flight_id: str) -> str:
        return f"{self.prefix}/flights/{flight_id}/change"

    def flight_files(self, flight_id: str) -> str:
        return f"{self.prefix}/flights/{flight_id}/files"

    def flight_file(self, flight_id: str, name: str) -> str:
        return f"{self.prefix}/flights/{flight_id}/files/{name}"

    @property
    def reprocess(self) -> str:
        return f"{self.prefix}/commands/reprocess"

    def relative(self, key: str) -> list[str] | None:
        """The chunks of `key` after the prefix, or None when `key` is not under it literally."""
        head = self.prefix + "/"
        return key[len(head):].split("/") if key.startswith(head) else None


def is_wildcard(key: str) -> bool:
    return "*" in key or "$" in key


# -- settings -------------------------------------------------------------------------------------
@dataclass(frozen=True)
class PublisherSettings:
    """Everything the publisher needs from the config, validated once (:meth:`problems`)."""

    key_prefix: str
    mode: str = "peer"
    listen: tuple[str, ...] = ("tcp/127.0.0.1:7447",)
    connect: tuple[str, ...] = ()
    multicast_scouting: bool = False
    tls_root_ca_certificate: Path | None = None
    """CA that signs the other side's certificate: the router's when we connect over ``tls/``; the
    monitors' when ``tls_mtls`` is on."""
    tls_certificate: Path | None = None
    """Our own certificate (PEM): served on ``tls/`` listen endpoints, shown on ``tls/`` connects."""
    tls_private_key: Path | None = None
    tls_mtls: bool = False
    """Mutual TLS: require a certificate signed by ``tls_root_ca_certificate`` from everyone who
    connects, and show ours when we connect (zenoh sends a client certificate only with this on)."""
    command_token: str = ""
    """Shared secret a command must carry; empty: commands are refused."""
    config_file: Path | None = None
    """Optional zenoh JSON5 config applied first (e.g. ``access_control``, ``transport/auth``); the
    settings above are written over it."""
    queue_size: int = DEFAULT_QUEUE_SIZE
    access_control: bool = False
    """Apply our generated zenoh ``access_control`` (daemon/zenoh_auth.py) for the roles below."""
    identity: str = ""
    operators: tuple[str, ...] = ()
    commanders: tuple[str, ...] = ()
    usrpwd_file: Path | None = None
    usrpwd_dictionary_file: Path | None = None
    allow_insecure: bool = False

    @classmethod
    def from_config(cls, cfg, *, command_token: str | None = None, **overrides) -> PublisherSettings:
        """From a daemon `Config`: reads ``cfg.zenoh`` fields that exist (the TLS/command fields may
        not exist yet in an older config class) and ``cfg.key_prefix``; `overrides` win.

        The command token is read from ``zenoh.command_token_file`` unless given; a configured file
        that cannot be read is an error (commands would otherwise be silently off)."""
        z = cfg.zenoh
        kw: dict[str, Any] = {
            "key_prefix": cfg.key_prefix,
            "mode": z.mode,
            "listen": tuple(z.listen),
            "connect": tuple(z.connect),
            "multicast_scouting": z.multicast_scouting,
        }
        for name in ("tls_root_ca_certificate", "tls_certificate", "tls_private_key", "tls_mtls", "config_file",
                     "access_control", "identity", "operators", "commanders", "usrpwd_file",
                     "usrpwd_dictionary_file", "allow_insecure"):
            if hasattr(z, name):
                kw[name] = getattr(z, name)
        if command_token is None:
            token_file = getattr(z, "command_token_file", None)
            command_token = read_command_token(token_file) if token_file else ""
        kw["command_token"] = command_token
        kw.update(overrides)
        return cls(**kw)

    @classmethod
    def config_problems(cls, cfg) -> list[str]:
        """The zenoh problems of a daemon `Config` (for ``check-config``); call it after relative paths
        were resolved, since it checks that the TLS, token and config files exist."""
        try:
            return cls.from_config(cfg).problems()
        except PublisherError as e:
            return [str(e)]

    def problems(self) -> list[str]:
        """Each problem as ``zenoh.<key>: what is wrong`` (empty when the settings can work)."""
        out = []
        if self.mode not in ("peer", "client", "router"):
            out.append(f"zenoh.mode: expected peer, client or router, got {self.mode!r}")
        if not self.key_prefix or is_wildcard(self.key_prefix) or self.key_prefix.startswith("/") \
                or self.key_prefix.endswith("/") or "//" in self.key_prefix:
            out.append(f"zenoh.key_prefix: expected a plain key such as slopemap/site, got {self.key_prefix!r}")
        if self.mode == "client" and not self.connect:
            out.append("zenoh.connect: a client needs at least one endpoint to connect to (a router)")
        for key, eps in (("listen", self.listen), ("connect", self.connect)):
            for ep in eps:
                if "/" not in ep:
                    out.append(f"zenoh.{key}: {ep!r} is not an endpoint (PROTO/ADDRESS, e.g. tcp/127.0.0.1:7447)")
        tls_listen = any(ep.startswith("tls/") for ep in self.listen)
        tls_connect = any(ep.startswith("tls/") for ep in self.connect)
        if tls_listen and not (self.tls_certificate and self.tls_private_key):
            out.append("zenoh.tls_certificate: a tls/ listen endpoint needs tls_certificate and tls_private_key")
        if tls_connect and not self.tls_root_ca_certificate:
            out.append("zenoh.tls_root_ca_certificate: a tls/ connect endpoint needs the CA that signed the "
                       "router's certificate")
        if self.tls_mtls and not self.tls_root_ca_certificate:
            out.append("zenoh.tls_mtls: needs tls_root_ca_certificate (the CA of the clients' certificates)")
        for name in ("tls_root_ca_certificate", "tls_certificate", "tls_private_key", "config_file"):
            p = getattr(self, name)
            if p is not None and not Path(p).is_file():
                out.append(f"zenoh.{name}: {p} is not a readable file")
        if self.queue_size < 1:
            out.append(f"zenoh.queue_size: must be at least 1, got {self.queue_size}")
        if self.command_token and (why := zenoh_auth.command_link_problem((*self.listen, *self.connect),
                                                                          "zenoh.command_token_file")):
            out.append(why)
        if self.access_control:
            out += self.roles().problems()
            if self.connect:
                out.append("zenoh.access_control: the rules deny everyone else, the router connected to "
                           "included; with connect endpoints put them on the router (python -m "
                           "slopemap.daemon.zenoh_auth)")
        return out

    def roles(self) -> zenoh_auth.SiteRoles:
        return zenoh_auth.SiteRoles(self.key_prefix, daemon=(self.identity,) if self.identity else (),
                                    operators=tuple(self.operators) + tuple(self.commanders),
                                    commanders=tuple(self.commanders))

    def session_config(self):
        """The daemon's ``zenoh.Config``; says loudly (a warning event) when `allow_insecure` lets it
        listen beyond loopback without TLS, authentication or access control."""
        if exposed := zenoh_auth.insecure_exposure(self):
            log_event(log, "warning", "zenoh.insecure", "allow_insecure: anyone who reaches "
                      f"{', '.join(exposed)} may read, publish and answer under {self.key_prefix}",
                      listen=",".join(exposed))
        try:
            usrpwd = zenoh_auth.usrpwd_auth(self.usrpwd_file, self.usrpwd_dictionary_file)
        except (OSError, ValueError) as e:
            raise PublisherError(f"zenoh.usrpwd_file: {e}") from e
        return zenoh_config(mode=self.mode, listen=self.listen, connect=self.connect,
                            multicast_scouting=self.multicast_scouting,
                            tls_root_ca_certificate=self.tls_root_ca_certificate,
                            tls_certificate=self.tls_certificate, tls_private_key=self.tls_private_key,
                            tls_mtls=self.tls_mtls, config_file=self.config_file, timestamping=True,
                            access_control=zenoh_auth.access_control([self.roles()]) if self.access_control
                            else None, usrpwd=usrpwd)


def read_command_token(path: Path | str) -> str:
    try:
        token = Path(path).read_text(encoding="utf-8").strip()
    except OSError as e:
        raise PublisherError(f"zenoh.command_token_file: cannot read {path}: {e.strerror or e}") from e
    if len(token) < 16:
        raise PublisherError(f"zenoh.command_token_file: {path} holds a token of {len(token)} characters; "
                             "use at least 16 (e.g. `openssl rand -hex 32`)")
    return token


def zenoh_config(*, mode: str = "peer", listen: Iterable[str] = (), connect: Iterable[str] = (),
                 multicast_scouting: bool = False, tls_root_ca_certificate: Path | None = None,
                 tls_certificate: Path | None = None, tls_private_key: Path | None = None,
                 tls_mtls: bool = False, config_file: Path | None = None, timestamping: bool = False,
                 access_control: dict | None = None, usrpwd: dict | None = None):
    """A ``zenoh.Config`` from plain settings (used by the publisher, the monitor and the bench);
    `access_control` and `usrpwd` are zenoh's own sections (daemon/zenoh_auth.py builds them)."""
    import zenoh

    try:
        conf = zenoh.Config.from_file(str(config_file)) if config_file else zenoh.Config()
        conf.insert_json5("mode", json.dumps(mode))
        conf.insert_json5("listen/endpoints", json.dumps(list(listen)))
        conf.insert_json5("connect/endpoints", json.dumps(list(connect)))
        conf.insert_json5("scouting/multicast/enabled", json.dumps(bool(multicast_scouting)))
        # Gossip off: with zenoh's default, a peer that reaches the daemon and listens on its own
        # endpoint is announced to every peer-mode operator, which links to it directly, past the
        # daemon's access control (tests/test_zenoh_gossip.py). Our sessions talk only to the
        # endpoints they are given; a router does the routing between sites and operators.
        conf.insert_json5("scouting/gossip/enabled", "false")
        if timestamping:
            conf.insert_json5("timestamping/enabled", "true")
        tls = {"root_ca_certificate": tls_root_ca_certificate, "listen_certificate": tls_certificate,
               "listen_private_key": tls_private_key, "connect_certificate": tls_certificate,
               "connect_private_key": tls_private_key}
        for key, value in tls.items():
            if value is not None:
                conf.insert_json5(f"transport/link/tls/{key}", json.dumps(str(value)))
        if tls_mtls:
            conf.insert_json5("transport/link/tls/enable_mtls", "true")
        if usrpwd:
            conf.insert_json5("transport/auth/usrpwd", json.dumps(usrpwd))
        if access_control:
            conf.insert_json5("access_control", json.dumps(access_control))
    except zenoh.ZError as e:
        raise PublisherError(f"zenoh configuration refused: {e}") from e
    return conf


# -- payload helpers ------------------------------------------------------------------------------
def _json_default(o):
    if isinstance(o, Path):
        return str(o)
    if dataclasses.is_dataclass(o) and not isinstance(o, type):
        return dataclasses.asdict(o)
    if isinstance(o, (set, frozenset)):
        return sorted(o)
    if hasattr(o, "tolist"):  # numpy arrays and scalars, without importing numpy
        return o.tolist()
    if isinstance(o, bytes):
        return o.hex()
    return str(o)


def _finite(o):
    if isinstance(o, float):
        return o if math.isfinite(o) else None
    if isinstance(o, dict):
        return {k: _finite(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [_finite(v) for v in o]
    return o


def encode_payload(obj) -> bytes:
    """Compact JSON; NaN/inf become null (they are not JSON, and many readers drop the whole message)."""
    try:
        text = json.dumps(obj, separators=(",", ":"), ensure_ascii=False, allow_nan=False, default=_json_default)
    except ValueError:
        text = json.dumps(_finite(json.loads(json.dumps(obj, default=_json_default))), separators=(",", ":"),
                          ensure_ascii=False, allow_nan=False)
    return text.encode("utf-8")


def error_payload(error: str, key: str = "") -> bytes:
    return encode_payload({"schema": SCHEMA_ERROR, "error": error, "key": key})


def split_product_name(name: str) -> tuple[str | None, str] | str:
    """``(subfolder or None, file name)`` of a product name (``dod.tif``, ``change/dod.tif``: one of
    `PRODUCT_SUBDIRS` at most), or why it cannot be one."""
    head, sep, leaf = name.partition("/")
    if not sep:
        return product_name_problem(name) or (None, name)
    if head not in PRODUCT_SUBDIRS:
        return f"{name!r}: file names only, no paths (besides {', '.join(d + '/' for d in PRODUCT_SUBDIRS)})"
    return product_name_problem(leaf) or (head, leaf)


def product_name_problem(name: str) -> str | None:
    """Why `name` cannot be a product file name (names only, no paths), or None when it can."""
    if not name:
        return "empty file name"
    if "/" in name or "\\" in name:
        return f"{name!r}: file names only, no paths"
    if name in (".", "..") or ".." in name.split("/"):
        return f"{name!r}: not a file name"
    if name.startswith("."):
        return f"{name!r}: hidden and partial files are not products"
    if is_temporary(name):
        return f"{name!r}: a write in progress (temporary or partial file), not a product"
    if is_wildcard(name) or "\x00" in name:
        return f"{name!r}: wildcards and control characters are not allowed"
    return None


class ProductRefused(Exception):
    """A product cannot be served; the message says why, in one line, for the querier."""


_DIR_FLAGS = os.O_RDONLY | os.O_DIRECTORY | getattr(os, "O_NOFOLLOW", 0) | getattr(os, "O_CLOEXEC", 0)


def _open_dir(path: str, dir_fd: int | None = None) -> int:
    """A folder opened without following a symlink (ELOOP/ENOTDIR for one), as an fd."""
    return os.open(path, _DIR_FLAGS, dir_fd=dir_fd)


def product_files(flight_dir: Path) -> list[dict]:
    """The fetchable products of a flight: what `open_product` would serve (regular files directly in
    a real, non-linked flight folder or in one of its `PRODUCT_SUBDIRS`, named ``change/<name>``, one
    name each, not hidden or temporary)."""
    out = _folder_files(flight_dir)
    for sub in PRODUCT_SUBDIRS:
        if (flight_dir / sub).is_dir() and not (flight_dir / sub).is_symlink():
            out += [{**f, "name": f"{sub}/{f['name']}"} for f in _folder_files(flight_dir / sub)]
    return out


def _folder_files(flight_dir: Path) -> list[dict]:
    out = []
    try:
        dfd = _open_dir(str(flight_dir))
    except OSError:
        return out
    try:
        entries = sorted(os.scandir(dfd), key=lambda e: e.name)
        for e in entries:
            if product_name_problem(e.name) is None and e.is_file(follow_symlinks=False):
                try:
                    st = e.stat(follow_symlinks=False)
                except OSError:
                    continue
                if st.st_nlink == 1:
                    out.append({"name": e.name, "size": st.st_size, "mtime_ns": st.st_mtime_ns})
    except OSError:
        pass
    finally:
        os.close(dfd)
    return out


def _confined(fd: int, flights_real: str) -> bool:
    """Whether the open file's real path is inside `flights_real` (True where /proc cannot say)."""
    try:
        real = os.readlink(f"/proc/self/fd/{fd}")
    except OSError:
        return True
    return real.startswith(flights_real.rstrip("/") + "/")


def open_product(flights_real: str, flight_id: str, name: str, subdir: str | None = None) -> tuple[int, os.stat_result]:
    """Open ``<flights_real>/<flight_id>/<name>`` for reading, refusing (`ProductRefused`) a symlinked
    flight folder or file (each component is opened with O_NOFOLLOW relative to the one before, so no
    link anywhere below the data dir is followed, and nothing can change between check and open), a
    file that is not regular, a file with more than one name (a hard link may be a file of anyone's),
    and a file whose real path is not inside the flights folder. `flight_id`, `subdir` (one of
    `PRODUCT_SUBDIRS`, opened the same way) and `name` are single, already checked path components."""
    try:
        root = _open_dir(flights_real)
    except OSError as e:
        raise ProductRefused(f"no flights folder ({e.strerror or e})") from e
    try:
        try:
            fdir = _open_dir(flight_id, root)
        except OSError as e:
            link = e.errno in (errno.ELOOP, errno.ENOTDIR)
            raise ProductRefused(f"flight {flight_id}: {'its folder is a link' if link else 'no folder'}") from e
        if subdir is not None:
            fdir = _open_subdir(fdir, flight_id, subdir)
        try:
            fd = os.open(name, os.O_RDONLY | os.O_NONBLOCK | getattr(os, "O_NOFOLLOW", 0)
                         | getattr(os, "O_CLOEXEC", 0), dir_fd=fdir)
        except OSError as e:
            why = "a link" if e.errno == errno.ELOOP else (e.strerror or str(e))
            raise ProductRefused(f"flight {flight_id}: no product named {name!r} ({why})") from e
        finally:
            os.close(fdir)
    finally:
        os.close(root)
    st = os.fstat(fd)
    why = None if stat.S_ISREG(st.st_mode) else "is not a regular file"
    why = why or (f"is a hard link ({st.st_nlink} names)" if st.st_nlink > 1 else None)
    why = why or (None if _confined(fd, flights_real) else "lies outside the data dir")
    if why:
        os.close(fd)
        raise ProductRefused(f"refused: flight {flight_id}: {name!r} {why}")
    return fd, st


def _open_subdir(fdir: int, flight_id: str, subdir: str) -> int:
    """`subdir` of the open flight folder `fdir`, opened without following a link; `fdir` is closed."""
    try:
        return _open_dir(subdir, fdir)
    except OSError as e:
        link = e.errno in (errno.ELOOP, errno.ENOTDIR)
        raise ProductRefused(f"flight {flight_id}: {subdir}/ {'is a link' if link else 'is not there'}") from e
    finally:
        os.close(fdir)


def _trim_ordered(d: collections.OrderedDict, n: int) -> None:
    while len(d) > n:
        d.popitem(last=False)


def thin_cloud(points, limit: int = PREVIEW_CLOUD_MAX) -> list:
    """At most `limit` of `points`, evenly spaced (the worker already sends ≤ 2,000; a bigger cloud
    from a future worker must not make one put of megabytes)."""
    pts = list(points) if isinstance(points, (list, tuple)) else []
    if len(pts) <= limit:
        return pts
    step = len(pts) / limit
    return [pts[int(i * step)] for i in range(limit)]


PREVIEW_COUNTS = ("photos_received", "photos_described", "photos_matched", "registered", "points", "markers_seen",
                  "behind")
PREVIEW_PARTS = {"scale": {"metres_per_unit": float, "marker_rms_m": float, "corners": int},
                 "slope": {"mean_deg": float, "median_deg": float, "frame": str, "cells": int}}
PREVIEW_TEXT_MAX = 32
"""A preview's strings (frame names) are clipped to this many characters."""


def _finite_number(v, kind: type = float):
    """`v` as a finite number of `kind` (int: whole numbers only), else None: a NaN or an infinity
    would go out as JSON no standard parser reads, a bool or a string is not a measurement."""
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        return None
    if kind is int:
        return int(v) if float(v).is_integer() else None
    return float(v)


def _preview_part(v, schema: dict) -> dict | None:
    """One of the preview's objects (``scale``, ``slope``) with only its schema's fields, sanitised."""
    if not isinstance(v, dict):
        return None
    out = {}
    for k, kind in schema.items():
        if kind is str:
            out[k] = v[k][:PREVIEW_TEXT_MAX] if isinstance(v.get(k), str) else None
        else:
            out[k] = _finite_number(v.get(k), kind)
    return out


def _preview_cloud(cloud) -> dict:
    """The cloud's frame (clipped) and its finite [x, y, z] points, thinned to `PREVIEW_CLOUD_MAX`."""
    cloud = cloud if isinstance(cloud, dict) else {}
    frame = cloud.get("frame") if isinstance(cloud.get("frame"), str) else "model"
    raw = cloud.get("points")
    pts = []
    for pt in raw if isinstance(raw, (list, tuple)) else ():
        xyz = [_finite_number(c) for c in pt] if isinstance(pt, (list, tuple)) and len(pt) == 3 else [None]
        if None not in xyz:
            pts.append(xyz)
    return {"frame": frame[:PREVIEW_TEXT_MAX], "points": thin_cloud(pts)}


def preview_fields(flight_id: str, preview: dict) -> dict:
    """The ``slopemap.preview/1`` fields from the worker's preview dict, sanitised: only the schema's
    fields, numbers finite (else null), strings clipped, the cloud's points finite and thinned to
    `PREVIEW_CLOUD_MAX`; its own ``t_ns`` kept as ``made_t_ns`` (the envelope's is the daemon's).
    The worker is ours, but what goes on the wire must be standard JSON of a bounded size whatever
    it sent."""
    fields: dict[str, Any] = {k: _finite_number(preview.get(k), int) for k in PREVIEW_COUNTS}
    fields["cpu_s"] = _finite_number(preview.get("cpu_s"))
    for name, schema in PREVIEW_PARTS.items():
        fields[name] = _preview_part(preview.get(name), schema)
    made = _finite_number(preview.get("t_ns"), int)
    if made is not None:
        fields["made_t_ns"] = made
    fields["cloud"] = _preview_cloud(preview.get("cloud"))
    fields["flight"] = flight_id
    return fields


CHANGE_REGIONS_MAX = 100
"""Regions a ``slopemap.change/1`` message carries (the largest by volume; ``regions_total`` counts
them all): a noisy map's thousands of small regions would make a message of megabytes. change.json
on disk keeps every region."""
CHANGE_WIRE_DROPPED = ("georeference", "dod_grid_w", "picture", "grid", "threshold_m")
"""change.json blocks the operator's views never read (the files carry them): not on the wire."""
CHANGE_TEXT_MAX = 2000


def change_payload(fields: dict, max_regions: int = CHANGE_REGIONS_MAX) -> dict:
    """The ``slopemap.change/1`` fields made small whatever the change held: the `max_regions` largest
    regions by volume (``regions_total``, ``regions_left_out`` say how many there were), the bulky
    blocks left out (`CHANGE_WIRE_DROPPED`), the reason clipped."""
    out = {k: v for k, v in fields.items() if k not in CHANGE_WIRE_DROPPED}
    regions = fields.get("regions")
    if isinstance(regions, list):
        total = fields["regions_total"] if isinstance(fields.get("regions_total"), int) else len(regions)
        kept = sorted((r for r in regions if isinstance(r, dict)), key=lambda r: -(_num(r.get("volume_m3")) or 0.0))
        out["regions"] = kept[:max_regions]
        out["regions_total"] = total
        out["regions_left_out"] = max(0, total - len(out["regions"]))
    if isinstance(out.get("reason"), str):
        out["reason"] = out["reason"][:CHANGE_TEXT_MAX]
    return out


def change_headline(change: dict) -> dict:
    """The figures a crew reads first from a ``change.json`` or a ``slopemap.change/1``: volumes,
    regions, the machine's move (the length of its shift, m), the alignment (what is missing is None)."""
    al = change.get("alignment") if isinstance(change.get("alignment"), dict) else {}
    shift = al.get("machine_shift_m")
    try:
        moved = round(math.sqrt(sum(float(v) ** 2 for v in shift)), 3) if shift is not None else None
    except (TypeError, ValueError):
        moved = None
    regions = change.get("regions")
    count = change.get("regions_total") if isinstance(change.get("regions_total"), int) else \
        (len(regions) if isinstance(regions, list) else 0)
    return {"cut_m3": _num(change.get("cut_m3")), "fill_m3": _num(change.get("fill_m3")),
            "net_m3": _num(change.get("net_m3")), "regions": count,
            "machine_shift_m": moved, "machine_turn_deg": _num(al.get("machine_turn_deg")),
            "alignment": str(al.get("method") or "?"), "alignment_rms_m": _num(al.get("rms_m"))}


def _num(v) -> float | None:
    try:
        f = float(v)
    except (TypeError, ValueError):
        return None
    return round(f, 4) if math.isfinite(f) else None


def change_fields(event: Event) -> dict | None:
    """The ``slopemap.change/1`` fields a change event publishes on ``flights/<id>/change`` (the
    whole change when done, the refusal or failure otherwise), or None for any other event."""
    if isinstance(event, FlightChangeDone):
        return {**(event.change or {}), "previous_flight": event.previous_flight, "status": "done",
                "change_after_map_s": event.change_after_map_s}
    if isinstance(event, FlightChangeFailed):
        return {"previous_flight": event.previous_flight, "status": "refused" if event.code == "not_comparable"
                else "failed", "code": event.code, "reason": event.reason}
    return None


def flight_event_for(event: Event) -> tuple[str, str, dict] | None:
    """``(flight_id, kind, fields)`` for ``flights/<id>/events`` from a lifecycle event (by
    `FLIGHT_EVENT_WIRE`), or None when the event is not published (not flight progress, or no flight)."""
    wire = FLIGHT_EVENT_WIRE.get(type(event))
    if wire is None or not event.flight:
        return None
    return event.flight, wire.kind, wire.payload(event)


def uav_state_fields(*, system_id: int, link_up: bool | None = None, heartbeat=None, position=None,
                     landed_state=None, flight=None) -> dict:
    """The ``slopemap.uav_state/1`` fields from the UAV service's latest typed messages (duck-typed:
    ``Heartbeat.armed``, ``GlobalPosition.lat_deg``..., ``ExtendedSysState.landed_state_name``,
    ``Flight.id/state/captures``); unknown parts are left out."""
    d: dict[str, Any] = {"system_id": system_id}
    if link_up is not None:
        d["link_up"] = bool(link_up)
    if heartbeat is not None:
        d["armed"] = bool(heartbeat.armed)
        d["system_status"] = heartbeat.system_status
    if landed_state is not None:
        d["landed_state"] = landed_state.landed_state_name
    if position is not None:
        d.update(lat_deg=position.lat_deg, lon_deg=position.lon_deg, alt_amsl_m=position.alt_amsl_m,
                 rel_alt_m=position.rel_alt_m)
        if position.heading_deg is not None:
            d["heading_deg"] = position.heading_deg
    if flight is not None:
        d["flight"] = {"id": flight.id, "state": flight.state, "photos": len(flight.captures)}
    return d


def _flight_row_dict(row) -> dict:
    if isinstance(row, dict):
        return dict(row)
    return {"id": row.id, "state": row.state, "reason": row.reason, "system_id": row.system_id,
            "start_ns": row.start_ns, "end_ns": row.end_ns, "link_losses": row.link_losses}


# -- the publisher --------------------------------------------------------------------------------
@dataclass(frozen=True)
class PublisherStats:
    offered: int
    """Messages handed over by callers (after rate limiting)."""
    published: int
    dropped: int
    """Dropped from the queue (oldest first) because it was full."""
    rate_limited: int
    """Refused by the attitude/UAV rate limits (not an error: the caller publishes more often)."""
    errors: int
    queue_depth: int
    queries: int
    queries_refused: int
    """Queries answered with an error (bad names, refused commands, busy)."""


@dataclass
class _Item:
    key: str
    payload: dict
    result_of: str | None = None
    """A result: published through the flight's advanced publisher (with cache)."""
    with_stats: bool = False


class _Lane:
    """A bounded queue with its workers and per-peer counts (thread-safe; see `LaneSpec`)."""

    def __init__(self, spec: LaneSpec):
        self.spec = spec
        self.queue: queue.Queue = queue.Queue(maxsize=spec.size)
        self.lock = threading.Lock()
        self.per_peer: dict[str, int] = {}
        self.threads: list[threading.Thread] = []
        self.answered = self.busy = 0
        self.in_flight_bytes = self.max_in_flight_bytes = 0

    def offer(self, item: tuple) -> str | None:
        """Queue `item` (query, kind, peer); the reason it was refused, or None."""
        peer = item[2]
        with self.lock:
            if self.per_peer.get(peer, 0) >= self.spec.per_peer:
                self.busy += 1
                return f"busy: {self.spec.per_peer} {self.spec.name} queries of this peer are waiting, try again"
            try:
                self.queue.put_nowait(item)
            except queue.Full:
                self.busy += 1
                return f"busy: {self.spec.size} {self.spec.name} queries are waiting, try again"
            self.per_peer[peer] = self.per_peer.get(peer, 0) + 1
        return None

    def done(self, peer: str) -> None:
        with self.lock:
            self.answered += 1
            n = self.per_peer.get(peer, 1) - 1
            if n > 0:
                self.per_peer[peer] = n
            else:
                self.per_peer.pop(peer, None)

    def hold_bytes(self, n: int) -> None:
        """Count `n` bytes of file data held by a worker (negative: released)."""
        with self.lock:
            self.in_flight_bytes += n
            self.max_in_flight_bytes = max(self.max_in_flight_bytes, self.in_flight_bytes)

    def figures(self) -> dict:
        with self.lock:
            return {"size": self.spec.size, "workers": self.spec.workers, "per_peer": self.spec.per_peer,
                    "queued": self.queue.qsize(), "answered": self.answered, "busy": self.busy,
                    "in_flight_bytes": self.in_flight_bytes, "max_in_flight_bytes": self.max_in_flight_bytes}


class Publisher:
    """One zenoh session publishing one daemon's key space; see the module docstring for keys.

    Thread-safety: every ``publish_*`` may be called from any thread and returns at once (True when
    the message was queued, False when rate-limited or closed). `list_flights` (e.g.
    ``Store.flights``), `load_result` and `on_reprocess` are called on the query thread and must be
    thread-safe and quick (`on_reprocess` should only enqueue the job, e.g. ``PipelineJobs.requeue``;
    returning False refuses the command as "cannot be reprocessed now")."""

    def __init__(self, settings: PublisherSettings, *, data_dir: Path,
                 list_flights: Callable[[], Iterable[Any]] | None = None,
                 load_result: Callable[[str], dict | None] | None = None,
                 load_change: Callable[[str], dict | None] | None = None,
                 on_reprocess: Callable[[str], bool | None] | None = None,
                 clock: Callable[[], float] = time.monotonic):
        """``clock``: the monotonic clock the rate limits read (a test steps its own past a limit)."""
        self._clock = clock
        problems = settings.problems()
        if problems:
            raise PublisherError("zenoh settings: " + "; ".join(problems))
        self.settings = settings
        self.keys = KeySpace(settings.key_prefix)
        self.flights_dir = Path(data_dir) / "flights"
        self._flights_real = os.path.join(os.path.realpath(data_dir), "flights")
        """The data dir is the operator's choice (it may be a link); nothing below it may be."""
        self.list_flights = list_flights
        self.load_result = load_result
        self.load_change = load_change
        self.on_reprocess = on_reprocess
        self._cond = threading.Condition(threading.Lock())
        self._queue: collections.deque[_Item] = collections.deque()
        self._maxlen = settings.queue_size
        self._consumer_waiting = False
        self._closed = False
        self._stopping = False
        self._next_due: dict[str, float] = {}
        self._seq: dict[str, int] = {}
        self._offered = self._published = self._dropped = self._rate_limited = self._errors = 0
        self._queries = self._queries_refused = 0
        self._results: dict[str, dict] = {}
        self._previews: collections.OrderedDict[str, dict] = collections.OrderedDict()
        self._changes: collections.OrderedDict[str, dict] = collections.OrderedDict()
        self._last_events: collections.OrderedDict[str, dict] = collections.OrderedDict()
        self._sha_cache: collections.OrderedDict[tuple, str] = collections.OrderedDict()
        self._session = None
        self._token = None
        self._queryables: list = []
        self._publishers: collections.OrderedDict[str, Any] = collections.OrderedDict()
        self._result_publishers: collections.OrderedDict[str, Any] = collections.OrderedDict()
        self._lanes = {spec.name: _Lane(spec) for spec in QUERY_LANES}
        self._thread: threading.Thread | None = None
        self._last_error_log = 0.0

    # -- lifecycle --------------------------------------------------------------------------------
    def start(self) -> Publisher:
        """Open the session and declare the token and the queryables; raise `PublisherError`."""
        import zenoh

        s = self.settings
        conf = s.session_config()
        try:
            self._session = zenoh.open(conf)
        except zenoh.ZError as e:
            raise PublisherError(f"cannot open the zenoh session (mode {s.mode}, listen {list(s.listen)}, "
                                 f"connect {list(s.connect)}): {e}") from e
        k = self.keys
        try:
            # One queryable per kind: a query matching several (``<prefix>/**``) reaches each once,
            # and the callback is the only place that knows which one it reached.
            self._queryables = [
                self._session.declare_queryable(ke, lambda q, kind=kind: self._enqueue_query(q, kind))
                for kind, ke in (("flights", k.flights), ("result", f"{k.prefix}/flights/*/result"),
                                 ("preview", f"{k.prefix}/flights/*/preview"),
                                 ("change", f"{k.prefix}/flights/*/change"),
                                 ("files", f"{k.prefix}/flights/*/files/**"), ("reprocess", k.reprocess))]
            self._token = self._session.liveliness().declare_token(k.alive)
        except zenoh.ZError as e:
            self._session.close()
            raise PublisherError(f"cannot declare the key space under {k.prefix}: {e}") from e
        self._thread = threading.Thread(target=self._run_publisher, name="zenoh-publisher", daemon=True)
        self._thread.start()
        self._start_query_workers()
        log_event(log, "info", "zenoh.started", prefix=k.prefix, mode=s.mode, listen=",".join(s.listen),
                  connect=",".join(s.connect), zid=str(self._session.zid()),
                  commands="on" if s.command_token else "off")
        return self

    def close(self) -> None:
        """Send what is queued (≤ 1 s), undeclare everything and close the session; the ``alive``
        token vanishes for every peer. Idempotent."""
        with self._cond:
            if self._closed:
                return
            self._closed = True
            self._stopping = True
            self._cond.notify_all()
        if self._thread is not None:
            self._thread.join(CLOSE_DRAIN_S + 2.0)
        for q in self._queryables:
            self._undeclare(q)
        self._queryables = []
        self._stop_query_workers()
        if self._token is not None:
            self._undeclare(self._token)
            self._token = None
        for p in list(self._publishers.values()) + list(self._result_publishers.values()):
            self._undeclare(p)
        self._publishers.clear()
        self._result_publishers.clear()
        if self._session is not None:
            try:
                self._session.close()
            except Exception as e:  # closing must not fail the daemon's shutdown
                log.warning("zenoh session close failed: %s", e)
            st = self.stats()
            log_event(log, "info", "zenoh.stopped", published=st.published, dropped=st.dropped, errors=st.errors)

    @staticmethod
    def _undeclare(entity) -> None:
        try:
            entity.undeclare()
        except Exception as e:
            log.debug("undeclare failed: %s", e)

    @property
    def session(self):
        """The zenoh session (for tests and tools that share it); None before `start`."""
        return self._session

    @property
    def alive(self) -> bool:
        return self._thread is not None and self._thread.is_alive() and not self._closed

    def stats(self) -> PublisherStats:
        with self._cond:
            return PublisherStats(self._offered, self._published, self._dropped, self._rate_limited, self._errors,
                                  len(self._queue), self._queries, self._queries_refused)

    # -- callers' side: never blocks --------------------------------------------------------------
    def _offer(self, key: str, schema: str, fields: dict, *, min_period_s: float = 0.0,
               result_of: str | None = None, with_stats: bool = False) -> dict | None:
        """Queue one message; return its payload (envelope included), or None when refused."""
        now = self._clock()
        t_ns = time.time_ns()
        with self._cond:
            if self._closed:
                return None
            if min_period_s:
                due = self._next_due.get(key)
                if due is not None and now < due:
                    self._rate_limited += 1
                    return None
                # On a fixed grid, so a caller at twice the rate with jitter still gets the full rate;
                # after a pause the grid restarts instead of letting a burst through.
                self._next_due[key] = due + min_period_s if due is not None and now - due < min_period_s \
                    else now + min_period_s
            seq = self._seq.get(key, 0) + 1
            self._seq[key] = seq
            if len(self._queue) >= self._maxlen:
                self._queue.popleft()
                self._dropped += 1
            # The envelope goes last so a caller's field of the same name cannot hide it.
            payload = {**fields, "schema": schema, "t_ns": t_ns, "seq": seq}
            self._queue.append(_Item(key, payload, result_of, with_stats))
            self._offered += 1
            if self._consumer_waiting:
                self._cond.notify()
        return payload

    def publish_health(self, fields: dict) -> bool:
        """The daemon's health (call at 1 Hz); the dict is encoded later: hand over a fresh one."""
        return self._offer(self.keys.health, SCHEMA_HEALTH, fields, with_stats=True) is not None

    def publish_attitude(self, fields: dict) -> bool:
        """The machine's attitude (e.g. ``AttitudeEstimate.to_json_dict()``); at most 5 Hz goes out."""
        return self._offer(self.keys.attitude, SCHEMA_ATTITUDE, fields, min_period_s=ATTITUDE_MIN_PERIOD_S) is not None

    def publish_uav_state(self, system_id: int, fields: dict) -> bool:
        """A UAV's state (see :func:`uav_state_fields`); at most 2 Hz per system id goes out."""
        return self._offer(self.keys.uav_state(int(system_id)), SCHEMA_UAV_STATE,
                           {"system_id": int(system_id), **fields}, min_period_s=UAV_STATE_MIN_PERIOD_S) is not None

    def publish_flight_event(self, flight_id: str, kind: str, fields: dict | None = None) -> bool:
        """One lifecycle or progress step of a flight (kinds: see the module docstring)."""
        if not FLIGHT_ID_RE.fullmatch(flight_id or ""):
            log.warning("flight event for an unusable flight id %r not published", flight_id)
            return False
        payload = self._offer(self.keys.flight_events(flight_id), SCHEMA_FLIGHT_EVENT,
                              {**(fields or {}), "flight": flight_id, "kind": kind})
        if payload is None:
            return False
        with self._cond:
            self._last_events[flight_id] = payload
            self._last_events.move_to_end(flight_id)
            while len(self._last_events) > 256:
                self._last_events.popitem(last=False)
        return True

    def on_event(self, event: Event) -> None:
        """The event-bus listener: flight progress onto ``flights/<id>/events`` (:func:`flight_event_for`),
        and a finished job's result onto ``flights/<id>/result``."""
        if isinstance(event, FlightPreview):
            self.publish_preview(event.flight, event.preview)
            return
        mapped = flight_event_for(event)
        if mapped is not None:
            self.publish_flight_event(*mapped)
        change = change_fields(event)
        if change is not None:
            self.publish_change(event.flight, change)
        result = job_result(event)
        if result is not None:
            self.publish_result(event.flight, result)

    def publish_result(self, flight_id: str, summary: dict) -> bool:
        """A flight's result summary; kept so late joiners get it (queryable and advanced publisher)."""
        if not FLIGHT_ID_RE.fullmatch(flight_id or ""):
            log.warning("result for an unusable flight id %r not published", flight_id)
            return False
        payload = {"flight": flight_id, "summary": summary}
        return self._offer(self.keys.flight_result(flight_id), SCHEMA_RESULT, payload, result_of=flight_id) is not None

    def publish_preview(self, flight_id: str, preview: dict) -> bool:
        """The in-flight map so far (``slopemap.preview/1``); at most one put per `PREVIEW_MIN_PERIOD_S`
        per flight goes out, and the latest is always kept for the ``flights/<id>/preview`` queryable."""
        if not FLIGHT_ID_RE.fullmatch(flight_id or "") or not isinstance(preview, dict):
            log.warning("preview for an unusable flight id %r not published", flight_id)
            return False
        fields = preview_fields(flight_id, preview)
        payload = self._offer(self.keys.flight_preview(flight_id), SCHEMA_PREVIEW, fields,
                              min_period_s=PREVIEW_MIN_PERIOD_S)
        with self._cond:
            self._previews[flight_id] = payload or {**fields, "schema": SCHEMA_PREVIEW, "t_ns": time.time_ns()}
            self._previews.move_to_end(flight_id)
            _trim_ordered(self._previews, PREVIEWS_KEPT)
        return payload is not None

    def publish_change(self, flight_id: str, fields: dict) -> bool:
        """A flight's change against the site's map before it (``slopemap.change/1``), or its refusal;
        the latest of each flight is kept for the ``flights/<id>/change`` queryable."""
        if not FLIGHT_ID_RE.fullmatch(flight_id or ""):
            log.warning("change for an unusable flight id %r not published", flight_id)
            return False
        fields = {**change_payload(fields), "flight": flight_id,
                  "files": [f for f in product_files(Path(self._flights_real) / flight_id)
                            if f["name"].startswith("change/")]}
        payload = self._offer(self.keys.flight_change(flight_id), SCHEMA_CHANGE, fields)
        with self._cond:
            self._changes[flight_id] = payload or {**fields, "schema": SCHEMA_CHANGE, "t_ns": time.time_ns()}
            self._changes.move_to_end(flight_id)
            _trim_ordered(self._changes, CHANGES_KEPT)
        return payload is not None

    # -- publisher thread -------------------------------------------------------------------------
    def _run_publisher(self) -> None:
        deadline = None
        while True:
            with self._cond:
                while not self._queue and not self._stopping:
                    self._consumer_waiting = True
                    self._cond.wait(0.5)
                    self._consumer_waiting = False
                if self._stopping:
                    deadline = deadline or time.monotonic() + CLOSE_DRAIN_S
                    if not self._queue or time.monotonic() > deadline:
                        return
                item = self._queue.popleft()
            try:
                self._send(item)
            except Exception as e:  # a bad payload or a closing session costs one message, not the thread
                with self._cond:
                    self._errors += 1
                now = time.monotonic()
                if now - self._last_error_log > 10:
                    self._last_error_log = now
                    log_event(log, "warning", "zenoh.publish_failed", key=item.key, reason=f"{type(e).__name__}: {e}")

    def _send(self, item: _Item) -> None:
        payload = item.payload
        if item.with_stats:
            st = self.stats()
            payload["publisher"] = {"published": st.published, "dropped": st.dropped, "rate_limited": st.rate_limited,
                                    "queue_depth": st.queue_depth, "errors": st.errors, "queries": st.queries}
        if item.result_of is not None:
            payload["files"] = product_files(Path(self._flights_real) / item.result_of)
            with self._cond:
                self._results[item.result_of] = payload
            data = encode_payload(payload)
            self._result_publisher(item.result_of, item.key).put(data)
        else:
            data = encode_payload(payload)
            self._publisher(item.key).put(data)
        with self._cond:
            self._published += 1

    def _publisher(self, key: str):
        import zenoh

        pub = self._publishers.get(key)
        if pub is None:
            high = "/flights/" in key
            pub = self._session.declare_publisher(
                key, encoding=zenoh.Encoding.APPLICATION_JSON, congestion_control=zenoh.CongestionControl.DROP,
                priority=zenoh.Priority.DATA_HIGH if high else zenoh.Priority.DATA)
            self._publishers[key] = pub
            while len(self._publishers) > 64:
                self._undeclare(self._publishers.popitem(last=False)[1])
        else:
            self._publishers.move_to_end(key)
        return pub

    def _result_publisher(self, flight_id: str, key: str):
        import zenoh
        import zenoh.ext as zext

        pub = self._result_publishers.get(flight_id)
        if pub is None:
            pub = zext.declare_advanced_publisher(
                self._session, key, encoding=zenoh.Encoding.APPLICATION_JSON,
                congestion_control=zenoh.CongestionControl.DROP, priority=zenoh.Priority.DATA_HIGH,
                cache=zext.CacheConfig(1), publisher_detection=True)
            self._result_publishers[flight_id] = pub
            while len(self._result_publishers) > RESULT_PUBLISHERS_KEPT:
                self._undeclare(self._result_publishers.popitem(last=False)[1])
        else:
            self._result_publishers.move_to_end(flight_id)
        return pub

    # -- queries (zenoh threads sort them into lanes, each lane's workers answer) -------------------
    def _start_query_workers(self) -> None:
        for lane in self._lanes.values():
            for i in range(lane.spec.workers):
                t = threading.Thread(target=self._run_lane, args=(lane,), name=f"zenoh-{lane.spec.name}-{i}",
                                     daemon=True)
                lane.threads.append(t)
                t.start()

    def _stop_query_workers(self) -> None:
        """Stop every lane's workers (≤ 5 s) and refuse what they did not take."""
        for lane in self._lanes.values():
            for _ in lane.threads:
                try:
                    lane.queue.put(None, timeout=1.0)
                except queue.Full:
                    pass
        for lane in self._lanes.values():
            for t in lane.threads:
                t.join(5.0)
            while True:
                try:
                    item = lane.queue.get_nowait()
                except queue.Empty:
                    break
                if item is not None:
                    self._reply_err(item[0], "the daemon is shutting down")

    def query_lanes(self) -> dict[str, dict]:
        """Each lane's figures (size, workers, per_peer, queued, answered, busy, in-flight bytes)."""
        return {name: lane.figures() for name, lane in self._lanes.items()}

    @staticmethod
    def _peer_of(query) -> str:
        """Who asked, for the per-peer limits. zenoh 1.x (the pip build) tells a queryable nothing about
        the querier's transport: ``query.source_info`` is None unless the querier chose to send one,
        and then it is the querier's own claim. So a claimed zenoh id counts as a peer of its own and
        everyone else is "anonymous" (sharing one allowance); a verified identity (a certificate
        name, a user name) would replace this once zenoh passes one to queryables."""
        si = getattr(query, "source_info", None)
        sid = getattr(si, "source_id", None) if si is not None else None
        return f"zid:{sid.zid}" if sid is not None else "anonymous"

    @staticmethod
    def _lane_for(kind: str, key: str) -> str:
        if kind == "reprocess":
            return "commands"
        if kind == "files" and not key.rstrip("/").endswith("/files"):
            return "pieces"
        return "meta"

    @staticmethod
    def _size_problem(query, lane: str) -> str | None:
        """Why the query's raw payload or attachment is too big (lengths only: nothing read yet)."""
        limit = COMMAND_PAYLOAD_MAX if lane == "commands" else QUERY_PAYLOAD_MAX
        n = len(query.payload) if query.payload is not None else 0
        if n > limit:
            return f"refused: the payload is too large ({n} bytes; at most {limit} here)"
        n = len(query.attachment) if query.attachment is not None else 0
        if n > ATTACHMENT_MAX:
            return f"refused: the attachment is too large ({n} bytes; at most {ATTACHMENT_MAX})"
        return None

    def _enqueue_query(self, query, kind: str) -> None:
        """On zenoh's thread: refuse at once what is too big or finds its lane full, queue the rest."""
        if self._closed:
            self._reply_err(query, "the daemon is shutting down")
            return
        lane = self._lane_for(kind, str(query.key_expr))
        why = self._size_problem(query, lane) or self._lanes[lane].offer((query, kind, self._peer_of(query)))
        if why is not None:
            self._reply_err(query, why)

    def _reply_err(self, query, error: str) -> None:
        with self._cond:
            self._queries_refused += 1
        try:
            query.reply_err(error_payload(error, str(query.key_expr)), encoding="application/json")
        except Exception as e:
            log.debug("error reply failed: %s", e)
        finally:
            self._drop(query)

    @staticmethod
    def _drop(query) -> None:
        try:
            query.drop()
        except Exception:
            pass

    def _run_lane(self, lane: _Lane) -> None:
        while True:
            item = lane.queue.get()
            if item is None:
                return
            query, kind, peer = item
            with self._cond:
                self._queries += 1
            try:
                self._answer(query, kind, lane)
            except Exception as e:
                log.exception("query %s failed", query.key_expr)
                self._reply_err(query, f"internal error: {type(e).__name__}: {e}")
            finally:
                self._drop(query)
                lane.done(peer)

    def _answer(self, query, kind: str, lane: _Lane | None = None) -> None:
        key = str(query.key_expr)
        wild = is_wildcard(key)
        if kind == "flights":
            self._answer_flights(query)
            return
        if kind == "preview":
            self._answer_previews(query, key)
            return
        if kind == "change":
            self._answer_changes(query, key)
            return
        if wild:
            if kind == "result":
                self._answer_results_wild(query, key)
            return  # files and commands answer concrete keys only: a browse must not fetch or command
        rel = self.keys.relative(key) or []
        if kind == "reprocess":
            self._answer_reprocess(query)
            return
        flight_id = rel[1] if len(rel) > 1 else ""
        if not FLIGHT_ID_RE.fullmatch(flight_id):
            self._reply_err(query, f"{flight_id!r}: not a flight id")
        elif kind == "result":
            self._answer_result(query, flight_id, key)
        elif kind == "files" and flight_id not in {r["id"] for r in self._flight_rows()}:
            self._reply_err(query, f"refused: no flight {flight_id} (unknown to this daemon)")
        elif kind == "files":
            name = "/".join(rel[3:])
            if not name:
                self._reply(query, key, {"schema": SCHEMA_FILES, "flight": flight_id,
                                         "files": product_files(Path(self._flights_real) / flight_id)})
            else:
                self._answer_file(query, flight_id, name, key, lane or self._lanes["pieces"])

    @staticmethod
    def _intersects(a: str, b: str) -> bool:
        import zenoh

        return zenoh.KeyExpr(a).intersects(zenoh.KeyExpr(b))

    def _reply(self, query, key: str, obj: dict) -> None:
        query.reply(key, encode_payload(obj), encoding="application/json")

    def _flight_rows(self) -> list[dict]:
        rows = [_flight_row_dict(r) for r in self.list_flights()] if self.list_flights else []
        known = {r["id"] for r in rows}
        with self._cond:
            extra = [fid for fid in self._last_events if fid not in known]
            extra += [fid for fid in self._results if fid not in known and fid not in extra]
        rows += [{"id": fid, "state": "unknown"} for fid in extra]
        return rows

    def _answer_flights(self, query) -> None:
        rows = self._flight_rows()
        with self._cond:
            for r in rows:
                r["has_result"] = r["id"] in self._results
                ev = self._last_events.get(r["id"])
                if ev is not None:
                    r["last_event"] = ev
        self._reply(query, self.keys.flights, {"schema": SCHEMA_FLIGHTS, "t_ns": time.time_ns(), "flights": rows})

    def _answer_previews(self, query, key: str) -> None:
        """The latest preview of each flight `key` names (``*``: all kept); none known: no reply."""
        with self._cond:
            kept = list(self._previews.items())
        for fid, payload in kept:
            pkey = self.keys.flight_preview(fid)
            if self._intersects(key, pkey):
                self._reply(query, pkey, payload)

    def _answer_changes(self, query, key: str) -> None:
        """The change of each flight `key` names: kept ones (``*``: all), else, for one flight, the
        one on disk (`load_change`, after a restart); none known: an error reply for one flight."""
        with self._cond:
            kept = list(self._changes.items())
        hit = False
        for fid, payload in kept:
            ckey = self.keys.flight_change(fid)
            if self._intersects(key, ckey):
                self._reply(query, ckey, payload)
                hit = True
        if is_wildcard(key):  # after a restart: the recent flights' changes from disk
            done = {fid for fid, _ in kept}
            for fid in [r["id"] for r in self._flight_rows()][-WILDCARD_RESULTS_MAX:]:
                ckey = self.keys.flight_change(fid)
                if fid not in done and self._intersects(key, ckey) and (loaded := self._change_on_disk(fid)):
                    self._reply(query, ckey, loaded)
            return
        rel = self.keys.relative(key) or []
        fid = rel[1] if len(rel) == 3 else ""
        if hit or not FLIGHT_ID_RE.fullmatch(fid):
            return
        loaded = self._change_on_disk(fid)
        if loaded is None:
            self._reply_err(query, f"flight {fid}: no change (yet)")
        else:
            self._reply(query, key, loaded)

    def _change_on_disk(self, flight_id: str) -> dict | None:
        """A flight's change as `load_change` reads it back, with its envelope and files; or None."""
        loaded = self.load_change(flight_id) if self.load_change is not None else None
        if loaded is None:
            return None
        return {**change_payload(loaded), "flight": flight_id, "schema": SCHEMA_CHANGE, "files": [
            f for f in product_files(Path(self._flights_real) / flight_id) if f["name"].startswith("change/")]}

    def _result_for(self, flight_id: str) -> dict | None:
        with self._cond:
            res = self._results.get(flight_id)
        if res is None and self.load_result is not None:
            summary = self.load_result(flight_id)
            if summary is not None:
                res = {"flight": flight_id, "summary": summary, "schema": SCHEMA_RESULT,
                       "files": product_files(Path(self._flights_real) / flight_id)}
                with self._cond:
                    self._results.setdefault(flight_id, res)
        return res

    def _answer_result(self, query, flight_id: str, key: str) -> None:
        res = self._result_for(flight_id)
        if res is None:
            self._reply_err(query, f"flight {flight_id}: no result (yet)")
        else:
            self._reply(query, key, res)

    def _answer_results_wild(self, query, key: str) -> None:
        ids = [r["id"] for r in self._flight_rows()][-WILDCARD_RESULTS_MAX:]
        with self._cond:
            ids += [fid for fid in self._results if fid not in ids]
        for fid in ids:
            rkey = self.keys.flight_result(fid)
            if not self._intersects(key, rkey):
                continue
            res = self._result_for(fid)
            if res is not None:
                self._reply(query, rkey, res)

    def _sha256(self, f, st: os.stat_result) -> str:
        """The whole file's sha256, read from the already opened (and checked) file `f`; cached by
        device, inode, size and mtime, so each version of a product is read once."""
        ck = (st.st_dev, st.st_ino, st.st_size, st.st_mtime_ns)
        digest = self._sha_cache.get(ck)
        if digest is None:
            h = hashlib.sha256()
            f.seek(0)
            while chunk := f.read(1 << 20):
                h.update(chunk)
            digest = h.hexdigest()
            self._sha_cache[ck] = digest
            while len(self._sha_cache) > 64:
                self._sha_cache.popitem(last=False)
        return digest

    @staticmethod
    def _piece_range(query) -> tuple[int, int] | str:
        """(offset, length ≤ MAX_PIECE_BYTES) from the selector's parameters, or what is wrong."""
        params = query.parameters
        try:
            offset = int(params.get("offset") or 0)
            length = int(params.get("length") or DEFAULT_PIECE_BYTES)
        except ValueError:
            return "offset and length must be integers (bytes)"
        if offset < 0 or length < 0:
            return "offset and length must not be negative"
        return offset, min(length, MAX_PIECE_BYTES)

    def _answer_file(self, query, flight_id: str, name: str, key: str, lane: _Lane) -> None:
        parts = split_product_name(name)
        rng = self._piece_range(query)
        if isinstance(parts, str) or isinstance(rng, str):
            self._reply_err(query, f"refused: {parts}" if isinstance(parts, str) else rng)
            return
        subdir, leaf = parts
        offset, length = rng
        try:
            fd, st = open_product(self._flights_real, flight_id, leaf, subdir)
        except ProductRefused as e:
            self._reply_err(query, str(e))
            return
        lane.hold_bytes(length)
        try:
            with os.fdopen(fd, "rb") as f:
                f.seek(offset)
                data = f.read(length) if offset < st.st_size else b""
                digest = self._sha256(f, st)
            meta = {"schema": SCHEMA_FILE_PIECE, "flight": flight_id, "name": name, "size": st.st_size,
                    "mtime_ns": st.st_mtime_ns, "sha256": digest, "offset": offset, "length": len(data)}
            query.reply(key, data, encoding="application/octet-stream", attachment=encode_payload(meta))
        finally:
            lane.hold_bytes(-length)

    def _command_authority(self, query) -> str | None:
        """Why the caller may not command (None: it may), from the raw attachment alone: nothing of
        the request is parsed before this holds. The credentials are the command token, sent as the
        query's attachment (UTF-8); a caller identity checked by zenoh's access control (only
        identities allowed to command reach ``commands/**`` at all) would be checked here too."""
        token = self.settings.command_token
        if not token:
            return ("refused: commands are disabled on this daemon (no access control configured: set "
                    "zenoh.command_token_file)")
        given = query.attachment.to_bytes() if query.attachment is not None else b""
        if not given:
            return "refused: the request carries no credentials (token in the query's attachment)"
        if not hmac.compare_digest(given, token.encode("utf-8")):
            log_event(log, "warning", "zenoh.command_refused", command="reprocess", reason="wrong token")
            return "refused: wrong credentials"
        return None

    @staticmethod
    def _command_request(query) -> dict | str:
        """The command's JSON object (already size-checked and authorised), or what is wrong with it."""
        try:
            raw = query.payload.to_bytes() if query.payload is not None else b""
            req = json.loads(raw.decode("utf-8")) if raw else {}
        except (ValueError, UnicodeDecodeError) as e:
            return f"refused: the request must be a JSON object ({SCHEMA_COMMAND}): {e}"
        if not isinstance(req, dict):
            return f"refused: the request must be a JSON object ({SCHEMA_COMMAND})"
        return req

    def _answer_reprocess(self, query) -> None:
        why = self._command_authority(query)
        req = self._command_request(query) if why is None else why
        if isinstance(req, str):
            self._reply_err(query, req)
            return
        flight_id = req.get("flight")
        if not isinstance(flight_id, str) or not FLIGHT_ID_RE.fullmatch(flight_id):
            self._reply_err(query, f"refused: {flight_id!r} is not a flight id")
            return
        if self.list_flights is not None and flight_id not in {r["id"] for r in self._flight_rows()}:
            self._reply_err(query, f"refused: no flight {flight_id}")
            return
        if self.on_reprocess is None:
            self._reply_err(query, "refused: this daemon cannot reprocess flights")
            return
        try:
            accepted = self.on_reprocess(flight_id)
        except Exception as e:
            self._reply_err(query, f"reprocess {flight_id} failed: {e}")
            return
        if accepted is False:
            state = next((r.get("state") for r in self._flight_rows() if r["id"] == flight_id), "unknown")
            self._reply_err(query, f"refused: flight {flight_id} cannot be reprocessed now (state {state}; only "
                                   "a done or failed flight with its flight record can)")
            return
        log_event(log, "info", "zenoh.command_accepted", command="reprocess", flight=flight_id)
        self.publish_flight_event(flight_id, REPROCESS_REQUESTED.kind, {})
        self._reply(query, self.keys.reprocess, {"schema": SCHEMA_COMMAND_REPLY, "ok": True, "command": "reprocess",
                                                 "flight": flight_id})
