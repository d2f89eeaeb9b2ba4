"""Render a page in headless Chromium (Debian's ``chromium``) with every connection it tries counted.

Chromium resolves every host name to one TCP listener on 127.0.0.1 (``--host-resolver-rules``), which
reads the host each connection is for (the HTTP Host header, or the TLS ClientHello's server name) and
answers nothing: a page that loads anything from elsewhere (an image, a font, a script, over http or
https) shows up as its host, and nothing leaves the machine. Chromium also calls its own services on
start (www.google.com, clients2.google.com, …) whatever the page, and which of them it calls varies
from run to run (android.clients.google.com appeared once under load): `render` takes out the hosts
of Chromium's own services (`CHROMIUM_SERVICE_DOMAINS`, and whatever a blank page reaches), which no
report page references.
"""

from __future__ import annotations

import html.parser
import re
import shutil
import socket
import subprocess
import threading
from dataclasses import dataclass
from pathlib import Path

import pytest

from .timing import scale


def chromium_or_skip() -> str:
    exe = shutil.which("chromium")
    if exe is None:
        pytest.skip("chromium is not installed (apt-get install chromium; CI installs it through .ci/run)")
    return exe


@dataclass
class Rendered:
    dom: str
    """The page's DOM after loading (``--dump-dom``)."""
    screenshot: Path
    hosts: set[str]
    """Hosts Chromium connected to for the page (its own services, seen on a blank page, taken out)."""


class _Listener:
    """A TCP listener on 127.0.0.1 that notes the host each connection asks for and closes it."""

    def __init__(self):
        self.sock = socket.socket()
        self.sock.bind(("127.0.0.1", 0))
        self.sock.listen(64)
        self.port = self.sock.getsockname()[1]
        self.hosts: list[str] = []
        self._thread = threading.Thread(target=self._serve, daemon=True)
        self._thread.start()

    def _serve(self) -> None:
        while True:
            try:
                conn, _ = self.sock.accept()
            except OSError:
                return
            with conn:
                conn.settimeout(2.0)
                self.hosts.append(_host_of(_first_bytes(conn)))

    def close(self) -> None:
        self.sock.close()
        self._thread.join(timeout=5)


def _first_bytes(conn: socket.socket) -> bytes:
    """The request's first record: an HTTP head, or a whole TLS record (the ClientHello)."""
    data = b""
    try:
        while len(data) < 65536:
            chunk = conn.recv(65536)
            if not chunk:
                break
            data += chunk
            if data[:1] == b"\x16" and len(data) >= 5 and len(data) >= 5 + int.from_bytes(data[3:5], "big"):
                break
            if data[:1] != b"\x16" and b"\r\n\r\n" in data:
                break
    except OSError:
        pass
    return data


def _host_of(data: bytes) -> str:
    """The HTTP Host header, or the TLS server name (SNI) of a ClientHello; "?" when neither is there."""
    m = re.search(rb"\r\nHost: ([^\r:]+)", data)
    if m:
        return m.group(1).decode("ascii", "replace")
    try:
        i = 5 + 4 + 2 + 32                      # record header, handshake header, version, random
        i += 1 + data[i]                        # session id
        i += 2 + int.from_bytes(data[i:i + 2], "big")   # cipher suites
        i += 1 + data[i]                        # compression methods
        end = i + 2 + int.from_bytes(data[i:i + 2], "big")
        i += 2
        while i + 4 <= end:
            kind, n = int.from_bytes(data[i:i + 2], "big"), int.from_bytes(data[i + 2:i + 4], "big")
            if kind == 0:                       # server_name: list length, type, name length, name
                size = int.from_bytes(data[i + 7:i + 9], "big")
                return data[i + 9:i + 9 + size].decode("ascii", "replace")
            i += 4 + n
    except IndexError:
        pass
    return "?"


def _chromium(exe: str, port: int, profile: Path, args: list[str], exclude: str = "") -> subprocess.CompletedProcess:
    rules = f"MAP * 127.0.0.1:{port}" + (f", EXCLUDE {exclude}" if exclude else "")
    base = [exe, "--headless", "--no-sandbox", "--disable-gpu", "--no-first-run", "--disable-extensions",
            "--disable-background-networking", "--disable-component-update", "--disable-sync", "--no-pings",
            f"--host-resolver-rules={rules}", f"--user-data-dir={profile}",
            "--virtual-time-budget=5000"]
    return subprocess.run(base + args, capture_output=True, text=True, timeout=60 * scale(), check=True)


def render(page: Path | str, tmp: Path, width: int = 1300, height: int = 5000, name: str | None = None) -> Rendered:
    """The DOM and a screenshot of `page` (a file, or an ``http://127.0.0.1:PORT/`` URL of a server the
    test runs: 127.0.0.1 is then left out of the rules, so the page is reached while every host name
    still goes to the counting listener), with the hosts it tried to reach. `name`: the screenshot's stem."""
    exe = chromium_or_skip()
    url = page if isinstance(page, str) else page.resolve().as_uri()
    loopback = "127.0.0.1" if url.startswith("http://127.0.0.1:") else ""
    shot = tmp / f"{name or Path(str(page)).stem}-screenshot.png"
    seen = _Listener()
    try:
        own = _own_hosts(exe, tmp)
        dom = _chromium(exe, seen.port, tmp / "chromium-page", ["--dump-dom", url], loopback).stdout
        _chromium(exe, seen.port, tmp / "chromium-page",
                  [f"--screenshot={shot}", f"--window-size={width},{height}", url], loopback)
    finally:
        seen.close()
    return Rendered(dom, shot, {h for h in set(seen.hosts) - own - {"?"} if not _chromiums_own(h)})


_OWN: set[str] | None = None

CHROMIUM_SERVICE_DOMAINS = ("google.com", "googleapis.com", "gstatic.com", "gvt1.com", "gvt2.com",
                            "googleusercontent.com", "chromium.org", "googlezip.net")
"""Domains of Chromium's own background services (updates, variations, safe browsing, sync)."""


def _chromiums_own(host: str) -> bool:
    return any(host == d or host.endswith("." + d) for d in CHROMIUM_SERVICE_DOMAINS)


def _own_hosts(exe: str, tmp: Path) -> set[str]:
    """The hosts Chromium calls on a blank page (its own services), once per test session."""
    global _OWN
    if _OWN is None:
        blank = tmp / "blank.html"
        blank.write_text("<!doctype html><html><body>blank</body></html>")
        own = _Listener()
        try:
            _chromium(exe, own.port, tmp / "chromium-blank", ["--dump-dom", blank.resolve().as_uri()])
        finally:
            own.close()
        _OWN = set(own.hosts)
    return _OWN


class _Visible(html.parser.HTMLParser):
    """The text a reader sees: outside <details> (closed), <style>, <script>, <title> and <head>."""

    HIDDEN = {"details", "style", "script", "title", "head"}

    def __init__(self):
        super().__init__()
        self.depth = 0
        self.text: list[str] = []

    def handle_starttag(self, tag, attrs):
        if tag in self.HIDDEN:
            self.depth += 1

    def handle_endtag(self, tag):
        if tag in self.HIDDEN:
            self.depth -= 1

    def handle_data(self, data):
        if self.depth == 0:
            self.text.append(data)


def visible_text(dom: str) -> str:
    p = _Visible()
    p.feed(dom)
    return " ".join(" ".join(p.text).split())


JARGON = ("Sim3", "Sim(3)", "{W}", "x axis", "one-pair", "gps_footprints", "no_markers", "few_registered",
          "exif_sensor_table", "camera_information", "CAMERA_INFORMATION", "AHRS", "yaw_reference", "heading_vs_gps",
          "sfm.camera", "focal_fixed", "bundle adjustment", "1σ", "--markers", "marker-corrected", "nominal EXIF")
"""Terms of report.json that must not reach the visible page (the closed technical details may keep them)."""


def _cell(dom: str, cls: str) -> str:
    import re

    m = re.search(rf'<td class="{cls}">(.*?)</td>', dom, re.S)
    return m.group(1) if m else ""


def site_page_problems(dom: str, *, site: str, files: tuple[str, ...] = ("dem.tif", "cloud.ply")) -> list[str]:
    """What a site engineer's page (``report.html``) lacks, as a list of problems ([] when complete)."""
    import re

    checks = {
        "site name": site in _cell(dom, "site"),
        "flight date and time": re.search(r"\d{4}-\d\d-\d\d \d\d:\d\d.*UTC", _cell(dom, "flight-date-and-time")),
        "location": re.search(r"\d+\.\d+° [NS], \d+\.\d+° [EW]", _cell(dom, "location")),
        "CRS": "EPSG:" in _cell(dom, "coordinate-system"),
        "slope colour key": 'data-key="slope"' in dom and "°" in dom.split('data-key="slope"', 1)[-1][:4000],
        "traversability colour key": 'data-key="traversability"' in dom,
        "scale bar": len(re.findall(r'class="scale-bar"', dom)) >= 2,
        "north arrow": len(re.findall(r'class="north-arrow"', dom)) >= 2,
        "coordinates": re.search(r'class="coords".*?\d m [EW]</text>', dom, re.S) and "m N</text>" in dom,
        "corner coordinates": 'class="corners"' in dom,
        "accuracy section": 'id="accuracy"' in dom and 'class="accuracy"' in dom,
        "product files": all(re.search(rf"<td>{re.escape(f)}</td><td>[\d.]+ (B|kB|MB|GB)</td>", dom) for f in files),
    }
    problems = [f"no {k}" for k, ok in checks.items() if not ok]
    text = visible_text(dom)
    problems += [f"jargon on the page: {w!r}" for w in JARGON if w in text]
    problems += [f"loads from outside: {m}" for m in re.findall(r'(?:src|href)\s*=\s*"(https?://[^"]*)"', dom)]
    return problems
