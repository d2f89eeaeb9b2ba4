"""Many sites through one zenoh router: two real daemons (one flying a simulated UAV with the pipeline
on, one recording only a simulated IMU) connect out, as clients, to `slopemap router`; an operator's
`Fleet` follows both through the router. The router is killed mid-flight and stays down while the
flight's result is published; once it is back, the operator has that result (nothing lost), and a
product is fetched through the router, byte-identical."""

import io
import shutil
import signal
import subprocess
import sys
import threading

import pytest

from slopemap.daemon.monitor import ClientSettings, Fleet, fetch_file, main_fetch, run_monitor
from slopemap.drivers.sim.imu import SimImuSettings, SimulatedImu
from slopemap.drivers.sim.uav import SimulatedUav, survey_mission

from harness.config import uav_config, write_config
from harness.daemon import Daemon
from harness.net import free_tcp_port, free_udp_port
from harness.timing import deadline, wait_for

pytestmark = pytest.mark.slow

UAV_SITE, IMU_SITE = "slopemap/uavtest", "slopemap/test"   # the site names the harness configs give


class Router:
    """`slopemap router` as a child process (the real command), its output collected."""

    def __init__(self, endpoint: str):
        self.lines: list[str] = []
        self.proc = subprocess.Popen([sys.executable, "-m", "slopemap.daemon.cli", "router", "--listen", endpoint],
                                     stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        self._t = threading.Thread(target=lambda: self.lines.extend(l.rstrip() for l in self.proc.stdout),
                                   daemon=True)
        self._t.start()
        wait_for(lambda: any("listening on" in l for l in self.lines) or self.proc.poll() is not None, 20,
                 "the router's ready line")
        assert self.proc.poll() is None, self.lines

    def stop(self, sig=signal.SIGTERM) -> int:
        self.proc.send_signal(sig)
        rc = self.proc.wait(deadline(10))
        self._t.join(deadline(2))
        return rc


def _zenoh_client(router_ep: str) -> str:
    return f'\n[zenoh]\nenabled = true\nmode = "client"\nlisten = []\nconnect = ["{router_ep}"]\n'


def _sites(tmp_path, router_ep: str):
    """The UAV site's and the IMU site's configs (their own data folders), the UDP port and the IMU link."""
    (tmp_path / "a").mkdir()
    (tmp_path / "b").mkdir()
    udp = free_udp_port()
    cfg_a = uav_config(tmp_path / "a", udp, _zenoh_client(router_ep), pipeline=True)
    link = tmp_path / "b" / "imu"
    cfg_b = write_config(tmp_path / "b", link)
    cfg_b.write_text(cfg_b.read_text() + _zenoh_client(router_ep))
    return cfg_a, cfg_b, udp, link


def _both_up(fleet: Fleet) -> bool:
    st = {s.keys.prefix: s for s in fleet.site_states()}
    return (set(st) == {UAV_SITE, IMU_SITE} and all(s.alive and s.health for s in st.values())
            and st[IMU_SITE].attitude is not None)


def test_two_sites_through_a_router_that_restarts_mid_flight(tmp_path):
    ep = f"tcp/127.0.0.1:{free_tcp_port()}"
    router = Router(ep)
    cfg_a, cfg_b, udp, link = _sites(tmp_path, ep)
    sim = SimulatedImu(link, SimImuSettings(pitch_deg=-7)).start()
    site_a, site_b = Daemon(cfg_a), Daemon(cfg_b)
    uav = SimulatedUav(f"udpout:127.0.0.1:{udp}", survey_mission(4, seed=3), time_scale=2.0)
    fleet = Fleet(["*"], ClientSettings((ep,), mode="client"))
    try:
        assert site_a.wait_for("event=zenoh.started") and site_b.wait_for("event=zenoh.started"), \
            site_a.log()[-2000:] + site_b.log()[-2000:]
        fleet.open()
        assert fleet.wait_for(_both_up, deadline(20)), fleet.render()
        a = fleet.states[UAV_SITE]
        uav.start()
        assert a.wait_for(lambda s: any(e.get("kind") == "started" for f in s.flights.values() for e in f.events),
                          deadline(30)), fleet.render()
        # Mid-flight: the office router dies; both sites are seen to go, neither daemon notices anything.
        router.stop(signal.SIGKILL)
        assert fleet.wait_for(lambda f: all(s.alive is False for s in f.site_states()), deadline(20)), fleet.render()
        # The flight lands, is recorded and processed (the random photos fail the pipeline: a result all
        # the same) while no router is there to carry it.
        assert site_a.wait_for("event=flight.failed", timeout=120), site_a.log()[-4000:]
        assert not a.results, "a result arrived with no router"
        router = Router(ep)
        assert fleet.wait_for(_both_up, deadline(30)), fleet.render()
        fleet.refresh_if_needed()
        assert a.wait_for(lambda s: len(s.results) == 1, deadline(15)), fleet.render()
        [(fid, result)] = a.results.items()
        assert result["flight"] == fid and result["summary"], result
        assert "flight.mcap" in {f["name"] for f in result["files"]}, result
        # A remote operator fetches a product through the router: the library and the command.
        got = fetch_file(None, UAV_SITE, fid, "flight.mcap", tmp_path / "got.mcap", session=fleet.session)
        assert got.read_bytes() == (tmp_path / "a" / "data" / "flights" / fid / "flight.mcap").read_bytes()
        out = io.StringIO()
        assert main_fetch([fid, "flight.mcap", "--out", str(tmp_path / "cli"), "--connect", ep, "--mode", "client",
                           "--site", "uavtest"], out=out) == 0, out.getvalue()
        assert (tmp_path / "cli" / "flight.mcap").read_bytes() == got.read_bytes()
        _check_views(fleet, ep, fid)
        _check_dashboard(tmp_path, ep, fid)
    finally:
        fleet.close()
        uav.stop()
        for d in (site_a, site_b):
            if d.proc.poll() is None:
                d.terminate()
        sim.stop()
        if router.proc.poll() is None:
            router.stop()


def _check_views(fleet: Fleet, ep: str, fid: str) -> None:
    """The fleet view has one section per site; `slopemap monitor --site '*' --once` through the router too."""
    view = fleet.render()
    assert "2 site(s), 2 alive" in view and f"== {UAV_SITE}" in view and f"== {IMU_SITE}" in view, view
    assert fid in view and "pitch" in view, view
    out = io.StringIO()
    assert run_monitor(None, ["uavtest", "test"], once=True, out=out, wait_s=deadline(15),
                       client=ClientSettings((ep,), mode="client")) == 0, out.getvalue()
    text = out.getvalue()
    assert text.count("ALIVE") == 2 and fid in text, text


def _check_dashboard(tmp_path, ep: str, fid: str) -> None:
    """`slopemap dashboard` through the same router: both sites live, the UAV site's result, in the
    state the page polls and in the page as headless Chromium renders it (nothing loaded from outside)."""
    from harness.chromium import render
    from test_dashboard import Dashboard, get_state, site

    dash = Dashboard(["--connect", ep, "--mode", "client", "--prefix", "slopemap/*"], tmp_path / "dashboard.log")
    try:
        def both(st=None):
            try:
                st = get_state(dash.url)
            except OSError:
                return None
            a, b = site(st, UAV_SITE.split("/", 1)[1]), site(st, IMU_SITE.split("/", 1)[1])
            return st if a and b and a["alive"] and b["alive"] and (a.get("result") or {}).get("flight") == fid else None
        wait_for(both, 30, "both sites alive and the UAV site's result in the dashboard's state.json")
        if shutil.which("chromium"):  # CI installs it; without it the state above is what is checked
            shown = render(dash.url, tmp_path, width=1400, height=1100, name="fleet-dashboard")
            names = [n.split("/", 1)[1] for n in (UAV_SITE, IMU_SITE)]
            assert all(f">{n}<" in shown.dom for n in names) and fid in shown.dom, shown.dom[-3000:]
            assert not shown.hosts, shown.hosts
    finally:
        assert dash.stop() == 0, dash.log()


def test_router_command_refuses_a_taken_port_in_one_line(tmp_path):
    ep = f"tcp/127.0.0.1:{free_tcp_port()}"
    first = Router(ep)
    try:
        proc = subprocess.run([sys.executable, "-m", "slopemap.daemon.cli", "router", "--listen", ep],
                              capture_output=True, text=True, timeout=deadline(30))
        assert proc.returncode == 2, proc
        assert "cannot open a zenoh router on " + ep in proc.stderr and "Traceback" not in proc.stderr, proc.stderr
        missing = subprocess.run([sys.executable, "-m", "slopemap.daemon.cli", "router", "--listen",
                                  f"tcp/127.0.0.1:{free_tcp_port()}", "--config", str(tmp_path / "nope.json5")],
                                 capture_output=True, text=True, timeout=deadline(30))
        assert missing.returncode == 2 and "nope.json5 is not a readable file" in missing.stderr, missing
    finally:
        assert first.stop() == 0
    assert any("router stopped" in l for l in first.lines), first.lines
