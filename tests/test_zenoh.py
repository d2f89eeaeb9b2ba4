"""Remote monitoring over zenoh (docs/architecture.md, section 5.4), with real sessions in separate processes on 127.0.0.1.

The daemon's side is tests/harness/zenoh_stub.py (the real `Publisher` in its own process); the
operator's side is a `Monitor` session in this process. Scouting is off; every stub listens on its
own free TCP port. Every wait is bounded and every stub is killed and reaped, pass or fail.
"""

from __future__ import annotations

import io
import json
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from slopemap.daemon import publisher as publisher_mod
from slopemap.daemon.config import parse_config
from slopemap.daemon.monitor import (ClientSettings, CommandRefused, FetchError, Monitor, MonitorState, fetch_file,
                                     list_files, main_fetch, main_monitor, request_reprocess, run_monitor)
from slopemap.daemon.lifecycle import (DeviceEvent, FlightFailed, FlightLanded, FlightLinkLost, FlightProgress,
                                       PhotoDownloaded, PhotoRetry)
from slopemap.daemon.publisher import (KeySpace, Publisher, PublisherSettings, encode_payload, flight_event_for,
                                       product_name_problem)

from harness.net import free_tcp_port
from harness.zenoh_stub import FLIGHT_F1

STUB = Path(__file__).parent / "harness" / "zenoh_stub.py"
TOKEN = "test-token-0123456789abcdef"
PREFIX = "slopemap/ztest"


class Stub:
    """One stub daemon process; `stop()` always leaves no process behind."""

    def __init__(self, root: Path, *, token: str = "", scheme: str = "tcp", tls: tuple[Path, Path] | None = None,
                 mtls_ca: Path | None = None, port: int | None = None):
        self.port = port or free_tcp_port()
        self.endpoint = f"{scheme}/127.0.0.1:{self.port}"
        self.data = root / "data"
        self.control = root / "control"
        self.log_path = root / "stub.log"
        root.mkdir(parents=True, exist_ok=True)
        cmd = [sys.executable, str(STUB), "--listen", self.endpoint, "--prefix", PREFIX, "--data-dir", str(self.data),
               "--control", str(self.control), "--max-seconds", "90"]
        if token:
            cmd += ["--token", token]
        if tls:
            cmd += ["--tls-cert", str(tls[0]), "--tls-key", str(tls[1])]
        if mtls_ca:
            cmd += ["--mtls-ca", str(mtls_ca)]
        self._log = open(self.log_path, "wb")
        self.proc = subprocess.Popen(cmd, stdout=self._log, stderr=subprocess.STDOUT)
        if not self.wait_file("ready", 15):
            self.stop()
            raise AssertionError(f"stub did not start:\n{self.log()}")

    def wait_file(self, name: str, timeout: float) -> bool:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if (self.control / name).exists():
                return True
            if self.proc.poll() is not None:
                return False
            time.sleep(0.02)
        return False

    def trigger(self, name: str) -> None:
        (self.control / name).write_text("go")

    def log(self) -> str:
        return self.log_path.read_text(errors="replace")[-4000:]

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
        self.proc.wait(10)
        self._log.close()


def make_products(data: Path) -> dict[str, bytes]:
    flight = data / "flights" / "F1"
    (flight / "photos").mkdir(parents=True)
    products = {"cloud.ply": os.urandom(3 * 2**20 + 12345), "report.json": b'{"rmse_m": 0.024}\n'}
    for name, blob in products.items():
        (flight / name).write_bytes(blob)
    (flight / "photos" / "IMG_0001.jpg").write_bytes(b"\xff\xd8 not really a jpeg")
    (flight / ".cloud.ply.part").write_bytes(b"partial")
    (data / "secret.txt").write_text("not a product")
    (flight / "link.txt").symlink_to(data / "secret.txt")
    return products


@pytest.fixture(scope="module")
def daemon(tmp_path_factory):
    root = tmp_path_factory.mktemp("zenoh-daemon")
    make_products(root / "data")
    stub = Stub(root, token=TOKEN)
    yield stub
    stub.stop()


@pytest.fixture(scope="module")
def monitor(daemon):
    mon = Monitor(KeySpace(PREFIX), ClientSettings((daemon.endpoint,))).open()
    try:
        assert mon.state.wait_for(lambda s: s.alive and s.health is not None, 10), daemon.log()
        yield mon
    finally:
        mon.close()


# -- in-process rules (no session) -------------------------------------------------------------------
def unstarted_publisher(tmp_path, clock=None, **kw) -> Publisher:
    return Publisher(PublisherSettings(PREFIX, **kw), data_dir=tmp_path, **({"clock": clock} if clock else {}))


def test_publish_queue_drops_the_oldest_when_full_and_counts(tmp_path):
    pub = unstarted_publisher(tmp_path, queue_size=4)
    assert all(pub.publish_flight_event("F1", "stage", {"percent": i}) for i in range(10))
    st = pub.stats()
    assert (st.offered, st.dropped, st.queue_depth) == (10, 6, 4)
    assert [item.payload["percent"] for item in pub._queue] == [6, 7, 8, 9]


def test_attitude_and_uav_state_are_rate_limited(tmp_path, monkeypatch):
    clock = {"t": 100.0}
    pub = unstarted_publisher(tmp_path, clock=lambda: clock["t"], queue_size=1000)
    att = uav = 0
    for _ in range(200):  # 2 s offered at 100 Hz
        att += pub.publish_attitude({"roll_deg": 1.0})
        uav += pub.publish_uav_state(1, {"link_up": True})
        clock["t"] += 0.01
    assert 10 <= att <= 11 and 4 <= uav <= 5, (att, uav)
    assert pub.stats().rate_limited == 400 - att - uav


@pytest.mark.parametrize("name", ["../secret.txt", "photos/IMG_0001.jpg", "..", ".", "", ".cloud.ply.part",
                                  "a\\b", "*", "cloud.*"])
def test_product_names_with_paths_or_wildcards_are_refused(name):
    assert product_name_problem(name) is not None


def test_product_names_plain_are_accepted():
    for name in ("cloud.ply", "dem.tif", "report.json", "flight.mcap"):
        assert product_name_problem(name) is None


def test_daemon_events_map_onto_flight_events():
    landed = FlightLanded(flight="F", system_id=1, duration_s=9.5, photos=3, expected=3, link_losses=0)
    assert flight_event_for(landed)[1:] == ("ended", {"system_id": 1, "duration_s": 9.5, "photos": 3,
                                                      "expected": 3, "link_losses": 0})
    downloaded = PhotoDownloaded(flight="F", image_index=1, size=10, seconds=0.1, done=2, total=5)
    assert flight_event_for(downloaded) == ("F", "photos", {"downloaded": 2, "total": 5, "image_index": 1})
    assert flight_event_for(FlightFailed(flight="F", reason="x")) == ("F", "failed", {"reason": "x"})
    assert flight_event_for(FlightProgress(flight="F", stage="map", percent=40.0, message="")) == \
        ("F", "stage", {"stage": "map", "percent": 40.0, "message": ""})
    assert flight_event_for(PhotoRetry(flight="F", image_index=1, attempt=1, reason="r")) is None
    assert flight_event_for(DeviceEvent.of("info", "uav.link_up", {"system_id": 1})) is None
    assert flight_event_for(FlightLinkLost(flight="", silent_s=3.1)) is None  # no open flight: not flight progress


def test_payloads_are_json_without_nan():
    assert json.loads(encode_payload({"a": float("nan"), "b": [1.0, float("inf")], "p": Path("/x")})) == \
        {"a": None, "b": [1.0, None], "p": "/x"}


def test_settings_from_config_and_their_problems(tmp_path):
    cfg = parse_config({"site": {"name": "north"}, "imu": {"enabled": False},
                        "zenoh": {"enabled": True, "mode": "client", "connect": ["tls/router.example:7447"]}})
    s = PublisherSettings.from_config(cfg)
    assert (s.key_prefix, s.mode, s.connect, s.multicast_scouting, s.command_token) == \
        ("slopemap/north", "client", ("tls/router.example:7447",), False, "")
    assert any(p.startswith("zenoh.tls_root_ca_certificate") for p in s.problems())
    assert any(p.startswith("zenoh.tls_certificate") for p in
               PublisherSettings(PREFIX, listen=("tls/127.0.0.1:7447",)).problems())
    assert PublisherSettings(PREFIX).problems() == []
    assert PublisherSettings("slopemap/*").problems()
    # The command token comes from a file the config names (fields the issue adds to ZenohConfig).
    short, good = tmp_path / "short", tmp_path / "good"
    short.write_text("abc\n")
    good.write_text(TOKEN + "\n")
    zen = type("Zen", (), {"mode": "peer", "listen": ("tcp/127.0.0.1:7447",), "connect": (),
                           "multicast_scouting": False, "command_token_file": good, "tls_mtls": False})
    fake = type("Cfg", (), {"zenoh": zen, "key_prefix": PREFIX})
    assert PublisherSettings.from_config(fake).command_token == TOKEN
    zen.command_token_file = short
    assert "at least 16" in PublisherSettings.config_problems(fake)[0]


def test_monitor_view_follows_a_flight_from_messages():
    keys = KeySpace(PREFIX)
    st = MonitorState(keys)
    st.on_alive(True)
    st.on_message(keys.health, {"schema": "slopemap.health/1", "seq": 1, "uptime_s": 75, "disk_free_mib": 900.0})
    for seq, (kind, extra) in enumerate([("started", {}), ("photos", {"downloaded": 3, "total": 5}),
                                         ("stage", {"stage": "map", "percent": 40})], start=1):
        st.on_message(keys.flight_events("F9"), {"kind": kind, "seq": seq, **extra})
    st.on_message(keys.flight_events("F9"), {"kind": "stage", "seq": 6, "stage": "map", "percent": 60})
    view = st.render()
    assert "ALIVE" in view and "up 1 min 15 s" in view
    assert "F9  processing" in view and "photos 3/5" in view and "stage map 60%" in view
    assert st.missed == 2


# -- across processes ---------------------------------------------------------------------------------
def test_monitor_sees_alive_token_appear_and_vanish_when_daemon_is_killed_and_come_back(tmp_path):
    stub = Stub(tmp_path / "first")
    again = None
    try:
        with Monitor(KeySpace(PREFIX), ClientSettings((stub.endpoint,))) as mon:
            assert mon.state.wait_for(lambda s: s.alive is True, 10), stub.log()
            stub.proc.send_signal(signal.SIGKILL)
            assert mon.state.wait_for(lambda s: s.alive is False, 15), "token still there 15 s after SIGKILL"
            assert "GONE" in mon.state.render()
            # The monitor (a peer) keeps trying: a restarted daemon on the same endpoint is seen again.
            again = Stub(tmp_path / "second", port=stub.port)
            assert mon.state.wait_for(lambda s: s.alive is True and s.health is not None and
                                      s.health["uptime_s"] < 15, 15), again.log()
            assert [up for _, up in mon.state.alive_history] == [True, False, True]
    finally:
        stub.stop()
        if again is not None:
            again.stop()


def test_clean_close_withdraws_the_token_at_once(tmp_path):
    stub = Stub(tmp_path)
    try:
        with Monitor(KeySpace(PREFIX), ClientSettings((stub.endpoint,))) as mon:
            assert mon.state.wait_for(lambda s: s.alive is True, 10), stub.log()
            stub.proc.send_signal(signal.SIGTERM)
            assert mon.state.wait_for(lambda s: s.alive is False, 3)
            assert stub.proc.wait(5) == 0, stub.log()
    finally:
        stub.stop()


def test_monitor_receives_health_attitude_uav_and_a_whole_flight_in_order(daemon, monitor):
    st = monitor.state
    assert st.wait_for(lambda s: s.counts["attitude"] >= 3 and s.counts["uav"] >= 2, 5)
    assert st.health["schema"] == "slopemap.health/1" and st.health["disk_free_mib"] == 4321.0
    assert st.health["publisher"]["dropped"] == 0
    assert st.attitude["schema"] == "slopemap.attitude/1" and st.attitude["roll_deg"] == 3.0
    uav, _ = st.uavs["1"]
    assert uav["schema"] == "slopemap.uav_state/1" and uav["system_id"] == 1 and uav["link_up"] is True
    with st.lock:
        base, t0 = dict(st.counts), time.monotonic()
    time.sleep(2.0)
    with st.lock:
        dt = time.monotonic() - t0
        att_hz = (st.counts["attitude"] - base["attitude"]) / dt
        uav_hz = (st.counts["uav"] - base["uav"]) / dt
    assert 3.5 <= att_hz <= 6.0, att_hz  # offered at 20 Hz, limited to 5 Hz
    assert 1.0 <= uav_hz <= 3.0, uav_hz  # offered at 20 Hz, limited to 2 Hz

    daemon.trigger("fly")
    assert daemon.wait_file("flown", 10), daemon.log()
    assert st.wait_for(lambda s: "F1" in s.results and s.flights.get("F1") and
                       s.flights["F1"].last_event and s.flights["F1"].last_event["kind"] == "done", 10)
    events = list(st.flights["F1"].events)
    assert [(e["kind"], {k: e[k] for k in f}) for e, (_, f) in zip(events, FLIGHT_F1)] == FLIGHT_F1
    assert len(events) == len(FLIGHT_F1)
    seqs = [e["seq"] for e in events]
    assert seqs == list(range(seqs[0], seqs[0] + len(seqs)))  # in order, none missing
    assert all(e["schema"] == "slopemap.flight_event/1" and e["flight"] == "F1" for e in events)
    res = st.results["F1"]
    assert res["schema"] == "slopemap.result/1" and res["summary"]["rmse_m"] == 0.024
    assert {f["name"] for f in res["files"]} == {"cloud.ply", "report.json"}  # no hidden, no link, no folder
    assert st.flights["F1"].state == "done"


def test_late_joiner_gets_the_last_result_by_query_and_by_history(daemon):
    import zenoh.ext as zext

    # F0's result was published once, at the stub's start, before this session existed.
    session = ClientSettings((daemon.endpoint,)).open()
    try:
        replies = [r for r in session.get(f"{PREFIX}/flights/F0/result", timeout=5) if r.ok is not None]
        assert len(replies) == 1
        res = json.loads(replies[0].ok.payload.to_bytes())
        assert res["schema"] == "slopemap.result/1" and res["flight"] == "F0" and res["summary"]["photos"] == 81

        got = []
        sub = zext.declare_advanced_subscriber(session, f"{PREFIX}/flights/*/result",
                                               lambda s: got.append(json.loads(s.payload.to_bytes())),
                                               history=zext.HistoryConfig(detect_late_publishers=True))
        deadline = time.monotonic() + 5
        while not any(r["flight"] == "F0" for r in got) and time.monotonic() < deadline:
            time.sleep(0.05)
        sub.undeclare()
        assert any(r["flight"] == "F0" and r["summary"]["rmse_m"] == 0.031 for r in got), got

        flights = [json.loads(r.ok.payload.to_bytes()) for r in session.get(f"{PREFIX}/flights", timeout=5) if r.ok]
        rows = {f["id"]: f for f in flights[0]["flights"]}
        assert flights[0]["schema"] == "slopemap.flights/1"
        assert rows["F0"]["state"] == "done" and rows["F0"]["has_result"] is True
    finally:
        session.close()


def test_file_fetched_over_zenoh_in_pieces_is_byte_identical(daemon, monitor, tmp_path, capsys):
    expected = (daemon.data / "flights" / "F1" / "cloud.ply").read_bytes()
    names = {f["name"]: f["size"] for f in list_files(None, PREFIX, "F1", session=monitor.session)}
    assert names == {"cloud.ply": len(expected), "report.json": 18}
    seen = []
    path = fetch_file(None, PREFIX, "F1", "cloud.ply", tmp_path, session=monitor.session, piece_bytes=512 * 1024,
                      progress=lambda done, total: seen.append((done, total)))
    assert path == tmp_path / "cloud.ply" and path.read_bytes() == expected
    # Progress after each piece, up to the whole file.
    assert len(seen) == -(-len(expected) // (512 * 1024)) and seen[-1] == (len(expected), len(expected))
    assert not list(tmp_path.glob("*.part"))
    # One piece by hand: the protocol of the module docstring.
    import zenoh

    [reply] = list(monitor.session.get(zenoh.Selector(f"{PREFIX}/flights/F1/files/cloud.ply",
                                                      {"offset": "1000", "length": "100"}), timeout=5))
    meta = json.loads(reply.ok.attachment.to_bytes())
    assert reply.ok.payload.to_bytes() == expected[1000:1100]
    assert (meta["schema"], meta["size"], meta["offset"], meta["length"]) == \
        ("slopemap.file_piece/1", len(expected), 1000, 100)
    out = io.StringIO()
    assert main_fetch(["F1", "report.json", "--out", str(tmp_path / "cli"), "--connect", daemon.endpoint,
                       "--prefix", PREFIX], out=out) == 0, out.getvalue()
    assert (tmp_path / "cli" / "report.json").read_bytes() == b'{"rmse_m": 0.024}\n'
    err = capsys.readouterr().err                 # stderr is no terminal here: plain lines, no bar
    assert "fetch report.json 0.0 MiB/0.0 MiB" in err and "\r" not in err, err


@pytest.mark.parametrize("name", ["../secret.txt", "photos/IMG_0001.jpg", "..", ".cloud.ply.part", "link.txt",
                                  "missing.bin"])
def test_file_names_with_paths_or_not_products_are_refused(daemon, monitor, name):
    replies = list(monitor.session.get(f"{PREFIX}/flights/F1/files/{name}", timeout=5))
    assert len(replies) == 1 and replies[0].err is not None, name
    err = json.loads(replies[0].err.payload.to_bytes())
    assert err["schema"] == "slopemap.error/1" and ("refused" in err["error"] or "no product" in err["error"])
    with pytest.raises(FetchError):
        fetch_file(None, PREFIX, "F1", name, daemon.data.parent / "dl", session=monitor.session)


def test_reprocess_is_refused_without_credentials_and_accepted_with_them(daemon, monitor):
    with pytest.raises(CommandRefused, match="no credentials"):
        request_reprocess(None, PREFIX, "F0", "", session=monitor.session)
    with pytest.raises(CommandRefused, match="wrong credentials"):
        request_reprocess(None, PREFIX, "F0", "guess-guess-guess", session=monitor.session)
    with pytest.raises(CommandRefused, match="no flight"):
        request_reprocess(None, PREFIX, "F404", TOKEN, session=monitor.session)
    with pytest.raises(CommandRefused, match="cannot be reprocessed now"):
        request_reprocess(None, PREFIX, "F2", TOKEN, session=monitor.session)  # still processing
    assert not (daemon.control / "reprocess-F0").exists()
    reply = request_reprocess(None, PREFIX, "F0", TOKEN, session=monitor.session)
    assert reply == {"schema": "slopemap.command_reply/1", "ok": True, "command": "reprocess", "flight": "F0"}
    assert (daemon.control / "reprocess-F0").exists()
    # A browse of the whole key space never reaches the command (nor the files).
    keys = {str(r.ok.key_expr) for r in monitor.session.get(f"{PREFIX}/**", timeout=5) if r.ok is not None}
    assert keys == {f"{PREFIX}/flights", f"{PREFIX}/flights/F0/result"} | (
        {f"{PREFIX}/flights/F1/result"} if (daemon.control / "flown").exists() else set())


def test_live_monitor_redraws_as_appended_blocks_when_not_a_terminal(daemon):
    out = io.StringIO()
    assert run_monitor([daemon.endpoint], PREFIX, out=out, interval_s=0.5, duration_s=1.6) == 0
    blocks = [b for b in out.getvalue().split("\n\n") if b.strip()]
    assert len(blocks) >= 3 and "\x1b[" not in out.getvalue()
    assert all(b.startswith(f"== {PREFIX}") for b in blocks)
    assert "ALIVE" in blocks[-1] and "F0  done" in blocks[-1]


def test_monitor_once_prints_the_operators_view(daemon):
    out = io.StringIO()
    rc = main_monitor(["--connect", daemon.endpoint, "--prefix", PREFIX, "--once", "--wait", "10"], out=out)
    view = out.getvalue()
    assert rc == 0, view
    assert f"== {PREFIX}  ALIVE" in view
    assert "disk 4321 MiB free" in view and "roll   +3.00°" in view and "uav s1" in view and "link up" in view
    assert "F0  done" in view and "rmse_m 0.031" in view


def test_commands_are_refused_when_no_access_control_is_configured_and_a_slow_subscriber_does_not_slow_the_caller(
        tmp_path):
    import zenoh

    stub = Stub(tmp_path)  # no token: commands off
    slow_session = watcher = None
    try:
        with pytest.raises(CommandRefused, match="commands are disabled"):
            request_reprocess(stub.endpoint, PREFIX, "F0", TOKEN)
        slow = threading.Event()
        slow.set()
        received = {"burst": 0, "health": 0}

        def slow_callback(sample):
            if str(sample.key_expr).endswith("/flights/B/events"):
                received["burst"] += 1
                if slow.is_set():
                    time.sleep(0.005)
            else:
                received["health"] += 1

        slow_session = ClientSettings((stub.endpoint,)).open()
        sub = slow_session.declare_subscriber(f"{PREFIX}/**", slow_callback)
        watcher = Monitor(KeySpace(PREFIX), ClientSettings((stub.endpoint,))).open()
        deadline = time.monotonic() + 10
        while received["health"] == 0 and time.monotonic() < deadline:
            time.sleep(0.02)
        assert received["health"] > 0, stub.log()
        stub.trigger("burst")
        assert stub.wait_file("burst.json", 20), stub.log()
        b = json.loads((stub.control / "burst.json").read_text())
        slow.clear()
        # The caller (the recorder's thread in the daemon) never waits on zenoh or the slow peer.
        assert b["median_us"] < 50 and b["p99_us"] < 500 and b["max_us"] < 50_000, b
        assert b["total_s"] < 2.0, b
        # The publisher dropped (oldest first) instead of queueing without bound; nothing failed.
        assert b["dropped"] > 0 and b["published"] + b["dropped"] <= b["n"] + 10 and b["errors"] == 0, b
        assert received["burst"] < b["n"]
        # The publisher thread is not stuck behind the slow peer: a normal monitor still gets health.
        n0 = watcher.state.counts["health"]
        assert watcher.state.wait_for(lambda s: s.counts["health"] >= n0 + 2, 5)
        sub.undeclare()
    finally:
        if watcher is not None:
            watcher.close()
        if slow_session is not None:
            slow_session.close()
        stub.stop()


def make_certificates(d: Path) -> None:
    """A CA, a server certificate for 127.0.0.1 and a client certificate (X.509 v3: rustls wants it)."""
    def run(*cmd):
        subprocess.run(cmd, check=True, capture_output=True, cwd=d, timeout=30)

    run("openssl", "req", "-x509", "-newkey", "rsa:2048", "-nodes", "-keyout", "ca.key", "-out", "ca.pem", "-days", "2",
        "-subj", "/CN=slopemap-test-ca")
    for name, ext in (("server", "subjectAltName=DNS:localhost,IP:127.0.0.1\n"),
                      ("client", "extendedKeyUsage=clientAuth\nsubjectAltName=DNS:operator\n")):
        (d / f"{name}.cnf").write_text(ext)
        run("openssl", "req", "-newkey", "rsa:2048", "-nodes", "-keyout", f"{name}.key", "-out", f"{name}.csr",
            "-subj", f"/CN={name}")
        run("openssl", "x509", "-req", "-in", f"{name}.csr", "-CA", "ca.pem", "-CAkey", "ca.key", "-CAcreateserial",
            "-out", f"{name}.pem", "-days", "2", "-extfile", f"{name}.cnf")


@pytest.mark.skipif(shutil.which("openssl") is None, reason="needs openssl to make test certificates")
def test_tls_endpoint_serves_monitors_that_trust_its_ca_and_mtls_wants_their_certificate(tmp_path):
    make_certificates(tmp_path)
    ca, cert, key = tmp_path / "ca.pem", tmp_path / "client.pem", tmp_path / "client.key"
    stub = Stub(tmp_path / "tls", scheme="tls", tls=(tmp_path / "server.pem", tmp_path / "server.key"))
    mutual = None
    try:
        with Monitor(KeySpace(PREFIX), ClientSettings((stub.endpoint,))) as untrusting:
            assert not untrusting.state.wait_for(lambda s: s.alive is True, 1.5)
        with Monitor(KeySpace(PREFIX), ClientSettings((stub.endpoint,), tls_root_ca_certificate=ca)) as mon:
            assert mon.state.wait_for(lambda s: s.alive is True and s.health is not None, 10), stub.log()
        mutual = Stub(tmp_path / "mtls", scheme="tls", tls=(tmp_path / "server.pem", tmp_path / "server.key"),
                      mtls_ca=ca)
        with Monitor(KeySpace(PREFIX), ClientSettings((mutual.endpoint,), tls_root_ca_certificate=ca)) as anonymous:
            assert not anonymous.state.wait_for(lambda s: s.alive is True, 1.5)
        with Monitor(KeySpace(PREFIX), ClientSettings((mutual.endpoint,), tls_root_ca_certificate=ca,
                                                      tls_certificate=cert, tls_private_key=key)) as operator:
            assert operator.state.wait_for(lambda s: s.alive is True and s.health is not None, 10), mutual.log()
    finally:
        stub.stop()
        if mutual is not None:
            mutual.stop()
