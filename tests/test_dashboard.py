"""`slopemap dashboard` end to end: a real daemon (simulated IMU and UAV) and a second, hostile site (the
real `Publisher` in this process, serving real PNG pictures), the dashboard as its own process following
both through zenoh (one by name, one found through a wildcard prefix), and the page rendered in headless
Chromium while the simulated flight is in the air: the DOM shows each site's liveness, attitude, UAV and
flight state and the last result's pictures, shows the hostile site's markup as text, and the page loads
nothing from outside."""

from __future__ import annotations

import io
import json
import os
import re
import subprocess
import sys
import urllib.error
import urllib.request
from pathlib import Path

import pytest

from slopemap.daemon.dashboard import PictureCache, exposure_problems
from slopemap.daemon.publisher import Publisher, PublisherSettings
from slopemap.drivers.sim.imu import SimImuSettings, SimulatedImu
from slopemap.drivers.sim.uav import SimulatedUav, survey_mission

from harness.chromium import render, visible_text
from harness.config import zenoh_site_config
from harness.daemon import Daemon
from harness.net import free_tcp_port, free_udp_port
from harness.timing import deadline, wait_for

pytestmark = pytest.mark.xdist_group("dashboard")

HOSTILE = "slopemap/<script>alert(1)</script>"
SCRIPT_REASON = "<script>document.title='pwned'</script>"
IMG_SUMMARY = "<img src=x onerror=\"document.title='pwned'\">"
SHOTS = Path(os.environ.get("SLOPEMAP_DASHBOARD_SHOTS", "")) if os.environ.get("SLOPEMAP_DASHBOARD_SHOTS") else None


# -- without a browser ----------------------------------------------------------------------------------------
def test_loopback_is_served_and_beyond_it_needs_https_and_client_certificates_or_allow_insecure():
    assert exposure_problems("127.0.0.1", https=False, client_ca=False, allow_insecure=False) == ([], [])
    assert exposure_problems("::1", https=False, client_ca=False, allow_insecure=False) == ([], [])
    errors, _ = exposure_problems("0.0.0.0", https=False, client_ca=False, allow_insecure=False)
    assert errors and "HTTPS" in errors[0] and "client certificates" in errors[0]
    errors, _ = exposure_problems("192.0.2.7", https=True, client_ca=False, allow_insecure=False)
    assert errors and "HTTPS" not in errors[0].split("without", 1)[1].split(":")[0]
    assert exposure_problems("192.0.2.7", https=True, client_ca=True, allow_insecure=False) == ([], [])
    errors, warnings = exposure_problems("0.0.0.0", https=False, client_ca=False, allow_insecure=True)
    assert not errors and "INSECURE" in warnings[0]


def test_the_command_refuses_to_listen_beyond_loopback_in_clear_and_says_why():
    proc = subprocess.run([sys.executable, "-m", "slopemap.daemon.cli", "dashboard", "--listen", "0.0.0.0",
                           "--port", "0", "--duration", "1"], capture_output=True, text=True, timeout=deadline(30))
    assert proc.returncode == 2
    assert "beyond loopback" in proc.stderr and "--allow-insecure" in proc.stderr
    assert "Traceback" not in proc.stderr
    bad = subprocess.run([sys.executable, "-m", "slopemap.daemon.cli", "dashboard", "--port", "99999"],
                         capture_output=True, text=True, timeout=deadline(30))
    assert bad.returncode == 2 and "port 99999 is outside 0-65535" in bad.stderr and "Traceback" not in bad.stderr


def test_pictures_over_the_cap_or_not_png_are_refused_and_the_rest_are_served_once():
    calls = []

    def fetch(prefix, flight, name):
        calls.append(name)
        return png(8, 8) if name == "slope.png" else b"<html>not a picture</html>"

    cache = PictureCache(fetch, max_bytes=10_000)
    try:
        files = [{"name": "slope.png", "size": 100, "mtime_ns": 1}, {"name": "map.png", "size": 10**9, "mtime_ns": 1},
                 {"name": "traversability.png", "size": 50, "mtime_ns": 1}, {"name": "cloud.ply", "size": 5}]
        shown = wait_for(lambda: (lambda s: s if s[0]["url"] and s[2]["problem"] else None)(
            cache.offer("slopemap/a", "F1", files)), 10, "the pictures to be fetched")
        assert [p["name"] for p in shown] == ["slope.png", "map.png", "traversability.png"]
        assert "too big" in shown[1]["problem"] and shown[1]["url"] is None
        assert "not a PNG" in shown[2]["problem"] and shown[2]["url"] is None
        assert cache.get(shown[0]["url"].split("/")[1][:-4]).startswith(b"\x89PNG")
        cache.offer("slopemap/a", "F1", files)
        assert sorted(calls) == ["slope.png", "traversability.png"], "fetched again, or the big one fetched"
    finally:
        cache.close()


# -- the fleet ----------------------------------------------------------------------------------------------
def png(w: int, h: int, rgb=(200, 80, 40)) -> bytes:
    from PIL import Image

    buf = io.BytesIO()
    Image.new("RGB", (w, h), rgb).save(buf, "PNG")
    return buf.getvalue()


def hostile_site(tmp: Path, tcp: int) -> Publisher:
    """A second site whose names and messages are markup, with a finished flight and its pictures."""
    flight = tmp / "data" / "flights" / "F9"
    flight.mkdir(parents=True)
    (flight / "slope.png").write_bytes(png(160, 100, (220, 60, 30)))
    (flight / "traversability.png").write_bytes(png(160, 100, (40, 160, 60)))
    (flight / "report.json").write_text("{}")
    rows = [{"id": "F8", "state": "failed", "reason": SCRIPT_REASON, "system_id": 1, "start_ns": 1, "end_ns": 2},
            {"id": "F9", "state": "done", "reason": "", "system_id": 1, "start_ns": 3, "end_ns": 4}]
    pub = Publisher(PublisherSettings(HOSTILE, listen=(f"tcp/127.0.0.1:{tcp}",)), data_dir=tmp / "data",
                    list_flights=lambda: rows).start()
    pub.publish_flight_event("F8", "failed", {"reason": SCRIPT_REASON})
    pub.publish_result("F9", {"slope_deg": 6.9, "note": IMG_SUMMARY})
    pub.publish_health({"uptime_s": 5.0, "disk_free_mib": 999.0})
    return pub


def get_state(url: str) -> dict:
    with urllib.request.urlopen(url + "state.json", timeout=deadline(5)) as r:
        return json.load(r)


def site(state: dict, name: str) -> dict | None:
    return next((s for s in state["sites"] if s["name"] == name), None)


class Dashboard:
    """`slopemap dashboard` as a child process; its URL from its first line."""

    def __init__(self, args: list[str], log: Path):
        self.port = free_tcp_port()
        self.url = f"http://127.0.0.1:{self.port}/"
        self._log = open(log, "w")
        self.log_path = log
        self.proc = subprocess.Popen([sys.executable, "-m", "slopemap.daemon.cli", "dashboard", "--port",
                                      str(self.port), "--duration", "600", *args],
                                     stdout=self._log, stderr=subprocess.STDOUT)

    def log(self) -> str:
        return self.log_path.read_text(errors="replace")[-4000:]

    def stop(self) -> int:
        if self.proc.poll() is None:
            self.proc.terminate()
        rc = self.proc.wait(deadline(20))
        self._log.close()
        return rc


@pytest.fixture
def fleet(tmp_path):
    """Both sites and the dashboard (function scope: conftest.py kills daemons a test leaves running)."""
    tmp = tmp_path
    udp, tcp_north, tcp_hostile = free_udp_port(), free_tcp_port(), free_tcp_port()
    sim = SimulatedImu(tmp / "imu", SimImuSettings(roll_deg=3.0, pitch_deg=-7.0)).start()
    daemon = Daemon(zenoh_site_config(tmp / "north", "north", udp, tcp_north, tmp / "imu"))
    pub = dash = None
    try:
        assert daemon.wait_for("event=zenoh.started"), daemon.log()
        pub = hostile_site(tmp / "hostile", tcp_hostile)
        dash = Dashboard(["--connect", f"tcp/127.0.0.1:{tcp_north}", "--connect", f"tcp/127.0.0.1:{tcp_hostile}",
                          "--site", "north", "--prefix", "slopemap/**"], tmp / "dashboard.log")
        yield {"tmp": tmp, "daemon": daemon, "dash": dash, "udp": udp, "north_data": tmp / "north" / "data"}
        assert dash.stop() == 0, dash.log()
    finally:
        if dash is not None and dash.proc.poll() is None:
            dash.proc.kill()
        if pub is not None:
            pub.close()
        if daemon.proc.poll() is None:
            daemon.terminate()
        sim.stop()


def ready_state(dash: Dashboard) -> dict:
    """state.json once both sites are in with the north site's attitude settled and the pictures fetched."""
    def ok():
        try:
            st = get_state(dash.url)
        except (urllib.error.URLError, OSError):
            assert dash.proc.poll() is None, dash.log()
            return None
        north, bad = site(st, "north"), site(st, HOSTILE.split("/", 1)[1])
        if not (north and bad and north["alive"] and north["health"] and north["attitude"]):
            return None
        if abs(north["attitude"]["pitch_deg"] + 7) > 0.5 or not bad["result"]:
            return None
        return st if all(p["url"] for p in bad["result"]["pictures"]) else None
    return wait_for(ok, 30, "both sites, a settled attitude and the hostile site's pictures in state.json")


@pytest.mark.slow
def test_the_fleet_page_shows_both_sites_live_while_a_flight_runs_and_markup_from_zenoh_as_text(fleet):
    dash, tmp = fleet["dash"], fleet["tmp"]
    st = ready_state(dash)
    assert [p["name"] for p in site(st, HOSTILE.split("/", 1)[1])["result"]["pictures"]] == \
        ["slope.png", "traversability.png"]
    http_checks(dash.url, st)
    uav = SimulatedUav(f"udpout:127.0.0.1:{fleet['udp']}", survey_mission(20, seed=4), time_scale=1.0)
    try:
        uav.start()
        wait_for(lambda: any(f["state"] == "in_air" for f in site(get_state(dash.url), "north")["flights"]), 30,
                 "the north site's flight in the air on the dashboard")
        shown = render(dash.url, tmp, width=1400, height=1100, name="dashboard")
        dom = shown.dom
        check_page(dom, shown.hosts)
        assert fleet["daemon"].wait_for("event=flight.recorded", timeout=90), fleet["daemon"].log()[-3000:]
        wait_for(lambda: any(f["state"] == "recorded" for f in site(get_state(dash.url), "north")["flights"]), 15,
                 "the recorded flight on the dashboard")
    finally:
        uav.stop()
    if SHOTS is not None:
        SHOTS.mkdir(parents=True, exist_ok=True)
        (SHOTS / "dashboard-screenshot.png").write_bytes(shown.screenshot.read_bytes())
    assert shown.screenshot.stat().st_size > 10_000


def check_page(dom: str, hosts: set[str]) -> None:
    """The DOM of the rendered page: each site, live values, the flight, the pictures, markup as text."""
    text = visible_text(dom)
    assert "<title>slopemap fleet</title>" in dom, "a script from zenoh ran (the title changed)"
    assert 'data-site="north"' in dom and "alive" in text
    north = dom.split('data-site="north"', 1)[1].split("</section>", 1)[0]
    assert "pitch -7." in north or "pitch -6.9" in north, north[:2000]
    assert "roll 3." in north or "roll 2.9" in north, north[:2000]
    assert "ARMED" in north and ("in_air" in north or "landed" in north), north[:3000]
    assert "&lt;script&gt;alert(1)&lt;/script&gt;" in dom, "the hostile site's name is not shown as text"
    assert "&lt;script&gt;document.title='pwned'&lt;/script&gt;" in dom, "the hostile reason is not shown as text"
    assert "&lt;img src=x onerror=" in dom, "the hostile summary is not shown as text"
    assert not re.search(r"<img[^>]*onerror", dom), "an element from zenoh's markup made it into the DOM"
    assert len([m for m in dom.split('<img src="picture/')[1:]]) == 2, "the two result pictures are not on the page"
    assert not hosts, f"the page reached outside: {hosts}"


def http_checks(base: str, st: dict) -> None:
    """A foreign Host header is refused (DNS rebinding), pictures come as PNG, unknown ids are 404."""
    req = urllib.request.Request(base + "state.json", headers={"Host": "attacker.example:80"})
    with pytest.raises(urllib.error.HTTPError) as e:
        urllib.request.urlopen(req, timeout=deadline(5))
    assert e.value.code == 421
    url = site(st, HOSTILE.split("/", 1)[1])["result"]["pictures"][0]["url"]
    with urllib.request.urlopen(base + url, timeout=deadline(5)) as r:
        assert r.headers["Content-Type"] == "image/png" and r.read().startswith(b"\x89PNG")
    with pytest.raises(urllib.error.HTTPError) as e:
        urllib.request.urlopen(base + "picture/0123.png", timeout=deadline(5))
    assert e.value.code == 404
    with urllib.request.urlopen(base, timeout=deadline(5)) as r:
        csp = r.headers["Content-Security-Policy"]
        assert "default-src 'none'" in csp and "script-src 'nonce-" in csp


def make_certificates(d: Path) -> None:
    """A CA, the dashboard's certificate for 127.0.0.1 and an operator's browser certificate."""
    def run(*cmd):
        subprocess.run(cmd, cwd=d, check=True, capture_output=True, timeout=deadline(30))
    run("openssl", "req", "-x509", "-newkey", "rsa:2048", "-nodes", "-keyout", "ca.key", "-out", "ca.pem",
        "-days", "2", "-subj", "/CN=test-ca")
    (d / "san.ext").write_text("subjectAltName=IP:127.0.0.1\n")
    for name, ext in (("server", ["-extfile", "san.ext"]), ("operator", [])):
        run("openssl", "req", "-newkey", "rsa:2048", "-nodes", "-keyout", f"{name}.key", "-out", f"{name}.csr",
            "-subj", f"/CN={name}")
        run("openssl", "x509", "-req", "-in", f"{name}.csr", "-CA", "ca.pem", "-CAkey", "ca.key", "-CAcreateserial",
            "-out", f"{name}.pem", "-days", "2", *ext)


def test_https_with_client_certificates_refuses_a_browser_without_one(tmp_path):
    import ssl

    make_certificates(tmp_path)
    dash = Dashboard(["--https-cert", str(tmp_path / "server.pem"), "--https-key", str(tmp_path / "server.key"),
                      "--https-client-ca", str(tmp_path / "ca.pem"), "--connect", f"tcp/127.0.0.1:{free_tcp_port()}"],
                     tmp_path / "dashboard.log")
    try:
        url = dash.url.replace("http://", "https://") + "state.json"
        anonymous = ssl.create_default_context(cafile=tmp_path / "ca.pem")
        operator = ssl.create_default_context(cafile=tmp_path / "ca.pem")
        operator.load_cert_chain(tmp_path / "operator.pem", tmp_path / "operator.key")

        def up():
            assert dash.proc.poll() is None, dash.log()
            return "dashboard at https://" in dash.log()
        wait_for(up, 20, "the HTTPS dashboard to listen")
        with urllib.request.urlopen(url, context=operator, timeout=deadline(5)) as r:
            assert json.load(r)["sites"][0]["name"] == "site"
        with pytest.raises((ssl.SSLError, urllib.error.URLError, ConnectionError)):
            urllib.request.urlopen(url, context=anonymous, timeout=deadline(5)).read()
        assert "Traceback" not in dash.log()
    finally:
        assert dash.stop() == 0, dash.log()
