"""The real daemon publishing over zenoh while it records a simulated flight: a monitor in another
process (this one) follows it: alive, health, attitude, UAV state, the flight's events in order, and
the flight record fetched byte-identical."""


import pytest

from slopemap.daemon.monitor import ClientSettings, Monitor, fetch_file
from slopemap.daemon.publisher import KeySpace
from slopemap.drivers.sim.imu import SimImuSettings, SimulatedImu
from slopemap.drivers.sim.uav import SimulatedUav, survey_mission

from harness.config import zenoh_site_config
from harness.daemon import Daemon
from harness.net import free_tcp_port, free_udp_port

pytestmark = pytest.mark.slow


def test_monitor_follows_a_whole_flight_from_another_process(tmp_path):
    udp, tcp = free_udp_port(), free_tcp_port()
    link = tmp_path / "imu"
    cfg = zenoh_site_config(tmp_path, "zsite", udp, tcp, link)
    sim = SimulatedImu(link, SimImuSettings(pitch_deg=-7)).start()
    mission = survey_mission(6, seed=9)
    daemon = Daemon(cfg)
    uav = SimulatedUav(f"udpout:127.0.0.1:{udp}", mission, time_scale=2.0)
    mon = Monitor(KeySpace.for_site_or_prefix("zsite"), ClientSettings.of([f"tcp/127.0.0.1:{tcp}"]))
    try:
        assert daemon.wait_for("event=zenoh.started"), daemon.log()
        mon.open()
        st = mon.state
        assert st.wait_for(lambda s: s.alive is True and s.health is not None and s.attitude is not None, 15), \
            mon.state.render()
        # The AHRS converges within a few seconds; the live attitude follows it.
        assert st.wait_for(lambda s: abs(s.attitude["pitch_deg"] + 7) < 0.5, 10), st.attitude
        uav.start()
        assert daemon.wait_for("event=flight.recorded", timeout=90), daemon.log()[-4000:]
        assert st.wait_for(lambda s: any(f.state in ("recorded",) or (f.last_event or {}).get("kind") == "recorded"
                                         for f in s.flights.values()), 10), st.render()
        assert st.uavs, "no UAV state published"
        [fv] = list(st.flights.values())
        kinds = [e.get("kind") for e in fv.events]
        order = [k for k in ("started", "airborne", "ended", "images_complete", "recorded") if k in kinds]
        assert order[0] == "started" and order[-1] in ("recorded", "images_complete"), kinds
        assert kinds.index("started") < kinds.index("ended"), kinds
        dest = fetch_file([f"tcp/127.0.0.1:{tcp}"], "slopemap/zsite", fv.id, "flight.mcap", tmp_path / "got.mcap",
                          session=mon.session)
        assert dest.read_bytes() == (tmp_path / "data" / "flights" / fv.id / "flight.mcap").read_bytes()
        assert daemon.terminate() == 0
        assert st.wait_for(lambda s: s.alive is False, 15), "liveliness token did not vanish"
    finally:
        mon.close()
        uav.stop()
        sim.stop()
        if daemon.proc.poll() is None:
            daemon.kill()
