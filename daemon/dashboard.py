"""``slopemap dashboard``: the fleet view in a browser, fed live from zenoh.

One process on the operator's machine follows one or several sites (``--site a --site b``, or a key
prefix with ``*`` chunks such as ``--prefix 'slopemap/*'``, whose sites are found by their ``alive``
tokens) with `monitor.Monitor`, the same parsing and state as ``slopemap monitor``, and serves one
self-contained page (daemon/dashboard_page.py) with the standard library's ``ThreadingHTTPServer``:
no dependency for a page of one HTML document, one JSON endpoint and a few pictures.

Routes: ``/`` the page; ``state.json`` every site's state, which the page fetches about once a second
(plain requests rather than Server-Sent Events: each one ends, so no thread is held per open tab and a
headless browser's virtual clock runs on); ``picture/<id>.png`` the slope, traversability and map
pictures of each site's last result, fetched from the daemon's file queryable with
`monitor.fetch_file` (size and sha256 checked) by one background thread, capped in size and kept in
memory (`PictureCache`), so a browser never makes the dashboard query a daemon.

Exposure follows the daemon's rules: loopback by default; listening beyond it needs HTTPS with client
certificates (``--https-cert``/``--https-key``/``--https-client-ca``) unless ``--allow-insecure``,
which is logged as a warning at start. On loopback the Host header must name the loopback address,
so a web page elsewhere cannot read the view through DNS rebinding.
"""

from __future__ import annotations

import argparse
import collections
import hashlib
import ipaddress
import json
import logging
import secrets
import ssl
import sys
import tempfile
import threading
import time
from dataclasses import dataclass, field
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path

from slopemap.core.errors import SlopemapError

from .dashboard_page import page
from .monitor import (DEFAULT_CONNECT, ClientSettings, FetchError, Monitor, MonitorState, change_text, fetch_file,
                      format_duration)
from .publisher import KeySpace, PublisherError
from .stopping import stop_on

log = logging.getLogger("slopemap.dashboard")

DEFAULT_HOST = "127.0.0.1"
DEFAULT_PORT = 8470
PICTURE_NAMES = ("slope.png", "traversability.png", "map.png")
PICTURE_MAX_BYTES = 8 * 2**20
"""A bigger product is not fetched: the page shows pictures a few hundred pixels wide."""
CACHE_MAX_BYTES = 64 * 2**20
MAX_SITES = 64
"""Sites found through a wildcard beyond this are ignored (and logged): one session each."""
WANTED_MAX = 4 * MAX_SITES * 3
"""Pictures remembered (fetched or refused) at most: a few results' worth per site."""
MAX_CONNECTIONS = 64
FLIGHTS_SHOWN = 8
TEXT_MAX = 300
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


class DashboardError(SlopemapError):
    """The dashboard cannot start as asked; the message says which setting and why."""


# -- exposure -----------------------------------------------------------------------------------------
def is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:
        return False


def exposure_problems(host: str, *, https: bool, client_ca: bool, allow_insecure: bool) -> tuple[list[str], list[str]]:
    """(errors, warnings) for serving on `host`: beyond loopback, HTTPS and client certificates are
    required, unless `allow_insecure` turns what is missing into warnings."""
    if is_loopback(host):
        return [], []
    missing = []
    if not https:
        missing.append("HTTPS (--https-cert and --https-key)")
    if not client_ca:
        missing.append("client certificates (--https-client-ca)")
    if not missing:
        return [], []
    text = f"listening on {host} (beyond loopback) without {' and '.join(missing)}"
    if allow_insecure:
        return [], [f"INSECURE: {text}: anyone who reaches this address sees the fleet (--allow-insecure)"]
    return [f"{text}: refused; add them, listen on 127.0.0.1, or pass --allow-insecure"], []


# -- what the page shows --------------------------------------------------------------------------------
def clip(obj, depth: int = 0):
    """A copy of a decoded zenoh payload that is small whatever it held: strings cut, lists and dicts
    shortened, nesting limited (the page gets only what it can show)."""
    if isinstance(obj, str):
        return obj[:TEXT_MAX]
    if isinstance(obj, (bool, int, float)) or obj is None:
        return obj
    if depth >= 3:
        return None
    if isinstance(obj, dict):
        return {str(k)[:64]: clip(v, depth + 1) for k, v in list(obj.items())[:32]}
    if isinstance(obj, (list, tuple)):
        return [clip(v, depth + 1) for v in obj[:32]]
    return str(obj)[:TEXT_MAX]


def _aged(obj: dict | None, at: float, now: float) -> dict | None:
    return None if obj is None else {**clip(obj), "age_s": round(now - at, 1)}


def _photos(fv) -> str:
    if fv.photos_downloaded is not None:
        return f"{fv.photos_downloaded}/{fv.photos_total if fv.photos_total is not None else '?'}"
    if fv.photos_captured is not None:
        return f"{fv.photos_captured}" + (f"/{fv.photos_total}" if fv.photos_total else "")
    return ""


def _flight_rows(st: MonitorState) -> list[dict]:
    order = sorted(st.flights.values(), key=lambda f: (f.start_ns is None, f.start_ns or 0))
    rows = []
    for fv in order[-FLIGHTS_SHOWN:]:
        pct = fv.percent if isinstance(fv.percent, (int, float)) and fv.state in ("processing", "done",
                                                                                   "degraded") else None
        rows.append({"id": clip(fv.id), "state": clip(fv.state), "photos": _photos(fv), "percent": pct,
                     "stage": clip(fv.stage), "reason": clip(fv.reason),
                     "last_event": clip((fv.last_event or {}).get("kind")),
                     "preview": clip(st.preview_line(fv) or ""),
                     "change": clip(change_text(fv.change) if fv.change else "")})
    return list(reversed(rows))  # newest first


def last_result(st: MonitorState) -> tuple[str, dict] | None:
    """The result of the latest flight that has one (by start time where known, else as received)."""
    if not st.results:
        return None
    order = {fid: i for i, fid in enumerate(st.results)}

    def rank(fid):
        fv = st.flights.get(fid)
        return (fv.start_ns if fv is not None and isinstance(fv.start_ns, int) else -1, order[fid])

    fid = max(st.results, key=rank)
    return fid, st.results[fid]


def _summary_pairs(res: dict) -> list[list]:
    summary = res.get("summary") if isinstance(res.get("summary"), dict) else {}
    pairs = [[k, v] for k, v in summary.items() if isinstance(v, (str, int, float, bool))][:8]
    return clip(pairs)


def site_name(prefix: str) -> str:
    return prefix.split("/", 1)[1] if prefix.startswith("slopemap/") else prefix


def site_snapshot(prefix: str, st: MonitorState, pictures: PictureCache, now: float) -> dict:
    """One site's card for the page, read under the monitor state's lock."""
    with st.lock:
        alive_for = format_duration(now - st.alive_changed_at) if st.alive is not None else ""
        out = {"name": clip(site_name(prefix)), "prefix": clip(prefix), "alive": st.alive, "alive_for": alive_for,
               "health": _aged(st.health, st.health_at, now), "attitude": _aged(st.attitude, st.attitude_at, now),
               "uavs": [{**_aged(u, at, now), "system_id": clip(sid)} for sid, (u, at) in sorted(st.uavs.items())],
               "flights": _flight_rows(st), "missed": st.missed, "bad_payloads": st.bad_payloads, "result": None}
        got = last_result(st)
    if got is not None:
        fid, res = got
        files = [f for f in res.get("files") or () if isinstance(f, dict)]
        out["result"] = {"flight": clip(fid), "summary": _summary_pairs(res),
                         "files": [clip(f.get("name")) for f in files][:32],
                         "pictures": pictures.offer(prefix, fid, files)}
    return out


# -- pictures -------------------------------------------------------------------------------------------
@dataclass
class _Picture:
    status: str = "pending"          # pending, ready, refused
    problem: str = ""
    pid: str = ""


class PictureCache:
    """The last results' pictures, fetched once per (site, flight, name, size, mtime) by one thread,
    size-capped per picture and in all (the oldest go first), served by an opaque id."""

    def __init__(self, fetch, *, max_bytes: int = PICTURE_MAX_BYTES, total_bytes: int = CACHE_MAX_BYTES):
        self._fetch = fetch  # (prefix, flight, name) -> bytes; raises FetchError
        self.max_bytes, self.total_bytes = max_bytes, total_bytes
        self._lock = threading.Lock()
        self._wanted: collections.OrderedDict[tuple, _Picture] = collections.OrderedDict()
        self._data: collections.OrderedDict[str, bytes] = collections.OrderedDict()
        self._queue: collections.deque = collections.deque(maxlen=MAX_SITES * len(PICTURE_NAMES))
        self._work = threading.Condition(self._lock)
        self._stop = False
        self._thread = threading.Thread(target=self._run, name="dashboard-pictures", daemon=True)
        self._thread.start()

    def offer(self, prefix: str, flight: str, files: list[dict]) -> list[dict]:
        """What the page shows for the pictures among a result's `files`; queues those not yet fetched."""
        shown = []
        with self._lock:
            for f in files:
                name = f.get("name")
                if name not in PICTURE_NAMES:
                    continue
                key = (prefix, flight, name, f.get("size"), f.get("mtime_ns"))
                pic = self._wanted.get(key)
                if pic is None:
                    pic = self._wanted[key] = self._new(key, f.get("size"))
                if pic.status == "ready" and pic.pid not in self._data:
                    pic.status, pic.problem = "refused", "dropped from the cache"
                shown.append({"name": name, "url": f"picture/{pic.pid}.png" if pic.status == "ready" else None,
                              "problem": pic.problem})
        return shown

    def _new(self, key: tuple, size) -> _Picture:
        while len(self._wanted) >= WANTED_MAX:  # a site that rewrites its pictures forever costs nothing
            _, old = self._wanted.popitem(last=False)
            self._data.pop(old.pid, None)
        if not isinstance(size, int) or size > self.max_bytes:
            return _Picture("refused", f"too big for the dashboard ({size} bytes > {self.max_bytes})")
        self._queue.append(key)
        self._work.notify()
        return _Picture()

    def get(self, pid: str) -> bytes | None:
        with self._lock:
            return self._data.get(pid)

    def _run(self) -> None:
        while True:
            with self._lock:
                while not self._queue and not self._stop:
                    self._work.wait()
                if self._stop:
                    return
                key = self._queue.popleft()
            self._store(key, self._fetch_one(key))

    def _fetch_one(self, key: tuple) -> bytes | str:
        prefix, flight, name, _size, _mtime = key
        try:
            data = self._fetch(prefix, flight, name)
        except (FetchError, PublisherError, OSError) as e:
            return f"not fetched: {e}"
        if len(data) > self.max_bytes or not data.startswith(PNG_MAGIC):
            return "not a PNG picture of an acceptable size"
        return data

    def _store(self, key: tuple, got: bytes | str) -> None:
        with self._lock:
            pic = self._wanted.get(key)
            if pic is None:
                return
            if isinstance(got, str):
                pic.status, pic.problem = "refused", got[:TEXT_MAX]
                log.warning("picture %s of %s/%s: %s", key[2], key[0], key[1], got)
                return
            pic.pid = hashlib.sha256(repr(key).encode() + got).hexdigest()[:32]
            self._data[pic.pid] = got
            while sum(len(b) for b in self._data.values()) > self.total_bytes:
                self._data.popitem(last=False)
            pic.status = "ready"

    def close(self) -> None:
        with self._lock:
            self._stop = True
            self._work.notify_all()
        self._thread.join(timeout=5)


def zenoh_fetcher(monitors: dict[str, Monitor], tmp: Path, max_bytes: int = PICTURE_MAX_BYTES):
    """A `PictureCache` fetch function through each site's own session (`monitor.fetch_file`); it
    stops as soon as the daemon announces a size over `max_bytes`, so a site cannot fill the disk."""
    def cap(_done: int, size: int) -> None:
        if size > max_bytes:
            raise FetchError(f"the daemon serves {size} bytes, over the dashboard's {max_bytes}")

    def fetch(prefix: str, flight: str, name: str) -> bytes:
        mon = monitors.get(prefix)
        if mon is None or mon.session is None:
            raise FetchError(f"{prefix}: no session")
        dest = tmp / hashlib.sha256(f"{prefix}\0{flight}\0{name}".encode()).hexdigest()
        try:
            fetch_file(None, prefix, flight, name, dest, session=mon.session, timeout=5.0, retries=2,
                       progress=cap)
            return dest.read_bytes()
        finally:
            dest.unlink(missing_ok=True)
    return fetch


# -- the sites --------------------------------------------------------------------------------------------
class Fleet:
    """The sites followed: one `Monitor` (one zenoh session) per site, named or found through a
    wildcard prefix's ``alive`` tokens; one thread asks new or restarted daemons for their flights."""

    def __init__(self, prefixes: list[str], client: ClientSettings, picture_dir: Path):
        self.client = client
        self.fixed = [KeySpace.for_site_or_prefix(p).prefix for p in prefixes if "*" not in p]
        self.patterns = [p.strip("/") for p in prefixes if "*" in p]
        self.monitors: dict[str, Monitor] = {}
        self._found: set[str] = set()
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._discovery = None
        self._entities: list = []
        self.pictures = PictureCache(zenoh_fetcher(self.monitors, picture_dir))
        self._thread = threading.Thread(target=self._run, name="dashboard-fleet", daemon=True)

    def open(self) -> Fleet:
        for prefix in self.fixed:
            self._add(prefix)
        if self.patterns:
            self._discovery = self.client.open()
            for pat in self.patterns:
                self._entities.append(self._discovery.liveliness().declare_subscriber(
                    f"{pat}/alive", self._on_token, history=True))
        self._thread.start()
        return self

    def _on_token(self, sample) -> None:
        key = str(sample.key_expr)
        if key.endswith("/alive"):
            with self._lock:
                self._found.add(key[: -len("/alive")])

    def _add(self, prefix: str) -> None:
        if prefix in self.monitors:
            return
        if len(self.monitors) >= MAX_SITES:
            log.warning("site %s ignored: already following %d sites", prefix, MAX_SITES)
            return
        self.monitors[prefix] = Monitor(KeySpace(prefix), self.client).open()
        log.info("following %s", prefix, extra={"event": "dashboard.site", "fields": {"prefix": prefix}})

    def _run(self) -> None:
        while not self._stop.wait(0.25):
            with self._lock:
                found, self._found = self._found, set()
            for prefix in sorted(found):
                self._guard(self._add, prefix)
            for mon in list(self.monitors.values()):
                self._guard(mon.refresh_if_needed)

    @staticmethod
    def _guard(fn, *args) -> None:
        try:
            fn(*args)
        except Exception as e:  # noqa: BLE001 - one site's trouble must not stop the others
            log.warning("zenoh: %s: %s", type(e).__name__, e)

    def snapshot(self) -> dict:
        now = time.monotonic()
        sites = [site_snapshot(p, m.state, self.pictures, now) for p, m in sorted(self.monitors.items())]
        return {"schema": "slopemap.dashboard/1", "time": time.strftime("%Y-%m-%d %H:%M:%SZ", time.gmtime()),
                "sites": sites}

    def close(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout=5)
        self.pictures.close()
        for e in self._entities:
            self._guard(e.undeclare)
        for mon in self.monitors.values():
            mon.close()
        if self._discovery is not None:
            self._discovery.close()


# -- the web side -------------------------------------------------------------------------------------------
class _Handler(BaseHTTPRequestHandler):
    server: DashboardServer
    timeout = 10.0  # a client that sends nothing gives its thread back
    server_version = "slopemap-dashboard"
    sys_version = ""

    def log_message(self, fmt, *args) -> None:
        log.debug("http %s " + fmt, self.address_string(), *args)

    def do_HEAD(self) -> None:
        self.do_GET()

    def do_GET(self) -> None:
        if not self.server.host_allowed(self.headers.get("Host", "")):
            return self._send(421, b"unexpected Host header\n", "text/plain; charset=utf-8")
        path = self.path.split("?", 1)[0]
        if path == "/":
            nonce = secrets.token_urlsafe(16)
            return self._send(200, page(nonce), "text/html; charset=utf-8", csp=nonce)
        if path == "/state.json":
            body = json.dumps(self.server.fleet.snapshot(), allow_nan=False, default=str).encode()
            return self._send(200, body, "application/json")
        if path.startswith("/picture/") and path.endswith(".png"):
            data = self.server.fleet.pictures.get(path[len("/picture/"):-len(".png")])
            if data is not None:
                return self._send(200, data, "image/png", cache="private, max-age=3600")
        self._send(404, b"not found\n", "text/plain; charset=utf-8")

    def _send(self, code: int, body: bytes, ctype: str, *, csp: str | None = None, cache: str = "no-store") -> None:
        self.send_response(code)
        self.send_header("Content-Type", ctype)
        self.send_header("Content-Length", str(len(body)))
        self.send_header("Cache-Control", cache)
        self.send_header("X-Content-Type-Options", "nosniff")
        self.send_header("Referrer-Policy", "no-referrer")
        self.send_header("X-Frame-Options", "DENY")
        policy = "default-src 'none'; frame-ancestors 'none'"
        if csp is not None:
            policy = (f"default-src 'none'; script-src 'nonce-{csp}'; style-src 'unsafe-inline'; "
                      "img-src 'self'; connect-src 'self'; base-uri 'none'; form-action 'none'; frame-ancestors 'none'")
        self.send_header("Content-Security-Policy", policy)
        self.end_headers()
        if self.command != "HEAD":
            self.wfile.write(body)


class DashboardServer(ThreadingHTTPServer):
    """``ThreadingHTTPServer`` with at most `MAX_CONNECTIONS` requests at once (more are closed at
    once) and, on loopback, only loopback Host headers."""

    daemon_threads = True
    block_on_close = False

    def __init__(self, address: tuple[str, int], fleet: Fleet, tls: ssl.SSLContext | None = None):
        super().__init__(address, _Handler)
        self.fleet = fleet
        self.loopback = is_loopback(address[0])
        self._slots = threading.BoundedSemaphore(MAX_CONNECTIONS)
        if tls is not None:
            # the handshake happens in the request's thread, so a slow client cannot stall accept()
            self.socket = tls.wrap_socket(self.socket, server_side=True, do_handshake_on_connect=False)

    @property
    def port(self) -> int:
        return self.server_address[1]

    def host_allowed(self, host: str) -> bool:
        if not self.loopback:
            return True
        name = host.rsplit(":", 1)[0] if not host.endswith("]") else host
        return is_loopback(name)

    def handle_error(self, request, client_address) -> None:
        """One line, not socketserver's traceback: a browser without a client certificate, a dropped
        connection."""
        err = sys.exc_info()[1]
        log.info("http %s: %s: %s", client_address[0], type(err).__name__, err)

    def process_request(self, request, client_address) -> None:
        if not self._slots.acquire(blocking=False):
            self.shutdown_request(request)
            return
        super().process_request(request, client_address)

    def process_request_thread(self, request, client_address) -> None:
        try:
            super().process_request_thread(request, client_address)
        finally:
            self._slots.release()


def https_context(cert: Path, key: Path, client_ca: Path | None) -> ssl.SSLContext:
    """The server's TLS context; with `client_ca`, browsers must present a certificate it signed."""
    ctx = ssl.SSLContext(ssl.PROTOCOL_TLS_SERVER)
    ctx.minimum_version = ssl.TLSVersion.TLSv1_2
    try:
        ctx.load_cert_chain(cert, key)
        if client_ca is not None:
            ctx.verify_mode = ssl.CERT_REQUIRED
            ctx.load_verify_locations(client_ca)
    except (OSError, ssl.SSLError) as e:
        raise DashboardError(f"cannot load the HTTPS certificate, key or client CA: {e}") from e
    return ctx


# -- the command ---------------------------------------------------------------------------------------------
@dataclass
class DashboardSettings:
    prefixes: list[str] = field(default_factory=lambda: ["site"])
    client: ClientSettings = field(default_factory=ClientSettings)
    host: str = DEFAULT_HOST
    port: int = DEFAULT_PORT
    https_cert: Path | None = None
    https_key: Path | None = None
    https_client_ca: Path | None = None
    allow_insecure: bool = False


def serve(settings: DashboardSettings, stop: threading.Event, duration_s: float | None = None,
          ready=None) -> int:
    """Follow the sites and serve the page until `stop` (or `duration_s`); `ready(url)` once listening."""
    https = settings.https_cert is not None and settings.https_key is not None
    errors, warnings = exposure_problems(settings.host, https=https, client_ca=settings.https_client_ca is not None,
                                         allow_insecure=settings.allow_insecure)
    if errors:
        raise DashboardError("; ".join(errors))
    for w in warnings:
        log.warning(w, extra={"event": "dashboard.insecure"})
    tls = https_context(settings.https_cert, settings.https_key, settings.https_client_ca) if https else None
    with tempfile.TemporaryDirectory(prefix="slopemap-dashboard-") as tmp:
        fleet = Fleet(settings.prefixes, settings.client, Path(tmp)).open()
        try:
            server = DashboardServer((settings.host, settings.port), fleet, tls)
        except OSError as e:
            fleet.close()
            raise DashboardError(f"cannot listen on {settings.host}:{settings.port}: {e.strerror or e}") from e
        thread = threading.Thread(target=server.serve_forever, kwargs={"poll_interval": 0.2}, daemon=True)
        thread.start()
        host = f"[{settings.host}]" if ":" in settings.host else settings.host
        url = f"{'https' if tls else 'http'}://{host}:{server.port}/"
        log.info("dashboard at %s", url, extra={"event": "dashboard.ready", "fields": {"url": url}})
        if ready is not None:
            ready(url)
        try:
            stop.wait(duration_s)
        finally:
            server.shutdown()
            server.server_close()
            fleet.close()
    return 0


def _port(text: str) -> int:
    """argparse type: a TCP port, 0 (any) to 65535, refused in one line otherwise."""
    try:
        port = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a port number: {text!r}") from None
    if not 0 <= port <= 65535:
        raise argparse.ArgumentTypeError(f"port {port} is outside 0-65535")
    return port


def dashboard_parser(p: argparse.ArgumentParser | None = None) -> argparse.ArgumentParser:
    p = p or argparse.ArgumentParser(prog="slopemap dashboard")
    p.description = ("The fleet view in a browser: each site's liveness, health, machine attitude, UAV, flights "
                     "and last result with its pictures, live from zenoh. Serves on 127.0.0.1 by default.")
    p.add_argument("--connect", action="append", metavar="ENDPOINT",
                   help=f"a daemon's or router's zenoh endpoint; repeatable (default {DEFAULT_CONNECT[0]})")
    p.add_argument("--site", action="append", default=[], help="a site to follow (slopemap/SITE); repeatable")
    p.add_argument("--prefix", action="append", default=[],
                   help="a key prefix to follow; '*' chunks find sites by their alive tokens (slopemap/*)")
    p.add_argument("--mode", choices=["peer", "client"], default="peer", help="zenoh session mode")
    p.add_argument("--tls-ca", type=Path, help="CA certificate that signed the daemons' (tls/ endpoints)")
    p.add_argument("--tls-cert", type=Path, help="our zenoh certificate, for mutual TLS")
    p.add_argument("--tls-key", type=Path, help="our zenoh private key, for mutual TLS")
    p.add_argument("--listen", default=DEFAULT_HOST, metavar="HOST", help=f"address to serve on (default {DEFAULT_HOST})")
    p.add_argument("--port", type=_port, default=DEFAULT_PORT, help=f"port to serve on (default {DEFAULT_PORT}; 0: any)")
    p.add_argument("--https-cert", type=Path, help="serve HTTPS with this certificate (needed beyond loopback)")
    p.add_argument("--https-key", type=Path, help="the HTTPS certificate's private key")
    p.add_argument("--https-client-ca", type=Path, help="require browser certificates signed by this CA")
    p.add_argument("--allow-insecure", action="store_true",
                   help="serve beyond loopback without HTTPS or client certificates (logged as a warning)")
    p.add_argument("--duration", type=float, default=None, metavar="S", help="stop by itself after S s")
    p.add_argument("--log-level", default="info", choices=["debug", "info", "warning", "error"])
    return p


def settings_from_args(args: argparse.Namespace) -> DashboardSettings:
    client = ClientSettings(connect=tuple(args.connect or DEFAULT_CONNECT), mode=args.mode,
                            tls_root_ca_certificate=args.tls_ca, tls_certificate=args.tls_cert,
                            tls_private_key=args.tls_key)
    return DashboardSettings(prefixes=[*args.site, *args.prefix] or ["site"], client=client, host=args.listen,
                             port=args.port, https_cert=args.https_cert, https_key=args.https_key,
                             https_client_ca=args.https_client_ca, allow_insecure=args.allow_insecure)


def dashboard_command(args: argparse.Namespace) -> int:
    """`slopemap dashboard` from arguments parsed by a parser that `dashboard_parser` filled."""
    from .logs import print_problem, setup_logging

    setup_logging(args.log_level, "auto")
    if (args.https_cert is None) != (args.https_key is None):
        print_problem("slopemap dashboard: --https-cert and --https-key go together")
        return 2
    stop = threading.Event()
    try:
        with stop_on(stop):
            return serve(settings_from_args(args), stop, args.duration,
                         ready=lambda url: print(f"dashboard at {url}", flush=True))
    except (DashboardError, PublisherError) as e:
        print_problem(f"slopemap dashboard: {e}")
        return 2
    except KeyboardInterrupt:
        return 0


def main(argv: list[str] | None = None) -> int:
    return dashboard_command(dashboard_parser().parse_args(argv))


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
