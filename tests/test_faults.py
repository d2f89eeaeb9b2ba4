"""Faults a site computer meets, and proof that each loses nothing beyond the last second.

SIGKILL during recording and during a download are in test_daemon_e2e and test_uav_e2e; here: the IMU
unplugged, the radio link down for 30 s mid-flight, the disk filling up, damaged files in the data
dir, a stalled worker that must stop the watchdog, and fuzzing of the MAVLink datagram decoder.
"""

import os
import subprocess
import sys
import time
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from mcap.reader import make_reader

from slopemap.drivers.mavlink.connection import decode_datagram
from slopemap.drivers.mavlink.mav import mavlink
from slopemap.drivers.sim.imu import SimImuSettings, SimulatedImu
from slopemap.drivers.sim.uav import survey_mission

from harness.config import write_config
from harness.daemon import Daemon
from harness.flight import check_flight, fly
from harness.mcap import read_topic

S = 1_000_000_000


@pytest.mark.slow
def test_imu_unplugged_and_replugged_the_gap_is_recorded(tmp_path):
    link = tmp_path / "imu"
    sim = SimulatedImu(link, SimImuSettings()).start()
    daemon = Daemon(write_config(tmp_path, link))
    try:
        assert daemon.wait_for("event=imu.connected"), daemon.log()
        time.sleep(1.5)
        unplug_ns = time.time_ns()
        sim.disconnect(2.0)
        assert daemon.wait_for("event=imu.disconnected"), daemon.log()
        assert daemon.wait_for("connects=2", timeout=10), daemon.log()
        time.sleep(1.5)
        assert daemon.terminate() == 0
    finally:
        if daemon.proc.poll() is None:
            daemon.kill()
        sim.stop()
    files = sorted((tmp_path / "data" / "recordings").glob("*.mcap"))
    events = [m["event"] for _, m in read_topic(files, "/events")]
    assert "imu.disconnected" in events and events.count("imu.connected") == 2
    times = [t for t, _ in read_topic(files, "/imu")]
    gaps = [(b - a) / S for a, b in zip(times, times[1:]) if b - a > 0.5 * S]
    assert len(gaps) == 1 and 1.8 < gaps[0] < 4.0, gaps
    # Nothing lost around the gap: data right up to the unplug and again after.
    assert any(abs(t - unplug_ns) < 0.3 * S for t in times)


@pytest.mark.slow
def test_mavlink_link_down_for_30_s_mid_flight_is_one_flight(tmp_path):
    mission = survey_mission(10, seed=8, photo_interval_s=1.0)
    daemon = fly(tmp_path, mission, timeout=150, time_scale=1.0,
                 link_drop=(mission.captures[3].t_s, 30.0))
    check_flight(tmp_path, mission)
    log = daemon.log()
    assert log.count("event=flight.started") == 1 and log.count("event=flight.landed") == 1
    assert "event=flight.link_lost" in log and "event=flight.link_regained" in log


def _mount_tmpfs(path: Path, size: str) -> bool:
    path.mkdir(parents=True, exist_ok=True)
    return subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(path)],
                          capture_output=True).returncode == 0


@pytest.mark.slow
def test_disk_full_while_recording_reports_keeps_earlier_data_and_resumes(tmp_path):
    data = tmp_path / "data"
    if not _mount_tmpfs(data, "6m"):
        pytest.skip("cannot mount a tmpfs here (needs root, as in CI)")
    link = tmp_path / "imu"
    sim = SimulatedImu(link, SimImuSettings()).start()
    try:
        # Retention off (100 %): here the finished files must survive the failure itself (a full disk
        # also has retention run at once; that is test_disk_full.py).
        cfg = write_config(tmp_path, link, split_seconds=2, min_free_mib=0.5, max_disk_use_percent=100)
        daemon = Daemon(cfg)
        assert daemon.wait_for("event=imu.connected"), daemon.log()
        assert daemon.wait_for("msg=\"finished", timeout=10), daemon.log()  # one file finished
        finished_before = sorted((data / "recordings").glob("*.mcap"))
        free = os.statvfs(data).f_bavail * os.statvfs(data).f_frsize
        filler = data / "filler"
        with open(filler, "wb") as f:  # leave ~20 KB: the next chunk will not fit
            f.write(b"\0" * max(0, free - 20_000))
        assert daemon.wait_for("RECORDING FAILED", timeout=20), daemon.log()
        time.sleep(1.0)
        filler.unlink()  # space comes back
        n_lines = len(daemon.lines)
        end = time.monotonic() + 20
        while time.monotonic() < end and not any("recording to" in l for l in daemon.lines[n_lines:]):
            time.sleep(0.1)
        assert any("recording to" in l for l in daemon.lines[n_lines:]), daemon.log()[-3000:]
        time.sleep(2.5)
        assert daemon.terminate() == 0, daemon.log()[-3000:]
        # Whatever the failure left as .active is recovered at the next start.
        second = Daemon(cfg)
        assert second.wait_for("event=daemon.ready"), second.log()
        assert second.terminate() == 0
        files = sorted((data / "recordings").glob("*.mcap"))
        assert not list((data / "recordings").glob("*.active"))
        for p in finished_before:  # earlier data intact
            assert p in files
            with open(p, "rb") as f:
                assert make_reader(f).get_summary().statistics.message_count > 0
        after = [p for p in files if p not in finished_before]
        resumed = [t for t, _ in read_topic(after, "/imu")]
        assert resumed and resumed[-1] > time.time_ns() - 20 * S, "recording did not resume"
    finally:
        sim.stop()
        subprocess.run(["umount", "-l", str(data)], capture_output=True)


def test_damaged_files_in_the_data_dir_never_stop_start_up(tmp_path):
    rec = tmp_path / "data" / "recordings"
    rec.mkdir(parents=True)
    (rec / "site_20260101T000000Z.mcap.active").write_bytes(os.urandom(5000))
    (rec / "site_20260101T001000Z.mcap.active").write_bytes(b"")
    good = rec / "site_20260101T002000Z.mcap"
    good.write_bytes(b"\x89MCAP0\r\n" + os.urandom(300))  # a "finished" file cut short
    cfg = tmp_path / "c.toml"
    cfg.write_text(f'[site]\nname = "site"\n[storage]\ndata_dir = "{tmp_path / "data"}"\nmin_free_mib = 1\n'
                   '[imu]\nenabled = false\n')
    daemon = Daemon(cfg)
    try:
        assert daemon.wait_for("event=daemon.ready"), daemon.log()
        assert daemon.terminate() == 0
    finally:
        if daemon.proc.poll() is None:
            daemon.kill()
    assert sorted(p.name for p in rec.glob("*.corrupt")) == ["site_20260101T000000Z.mcap.corrupt",
                                                              "site_20260101T001000Z.mcap.corrupt"]
    assert good.exists()  # left alone: never deleted
    r = subprocess.run([sys.executable, "-m", "slopemap.daemon.cli", "inspect", str(good)],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode in (0, 1) and "Traceback" not in r.stderr


def test_a_stalled_reader_stops_the_watchdog(tmp_path):
    from slopemap.daemon.config import parse_config
    from slopemap.daemon.service import Service

    link = tmp_path / "imu"
    sim = SimulatedImu(link, SimImuSettings()).start()
    cfg = parse_config({"storage": {"data_dir": str(tmp_path / "d"), "min_free_mib": 1},
                        "imu": {"port": str(link)}})
    svc = Service(cfg)
    try:
        svc._start()
        end = time.monotonic() + 5
        while time.monotonic() < end and not svc.reader.stats.connected:
            time.sleep(0.05)
        assert svc.healthy() == (True, "ok")
        svc.reader.stats.last_loop_monotonic -= 30  # as if the read loop had hung for 30 s
        ok, why = svc.healthy()
        assert not ok and "stalled" in why
        svc.reader.stop()
        ok, why = svc.healthy()
        assert not ok and "died" in why
    finally:
        svc._shutdown()
        sim.stop()


_hb = mavlink.MAVLink_heartbeat_message(2, 3, 0, 0, 4, 3).pack(mavlink.MAVLink(None, 1, 1))


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.one_of(st.binary(max_size=600),
                 st.builds(lambda cut, extra: _hb[:cut] + extra, st.integers(0, len(_hb)), st.binary(max_size=64)),
                 st.builds(lambda i, b: _hb[:i] + bytes([b]) + _hb[i + 1:], st.integers(0, len(_hb) - 1),
                           st.integers(0, 255))))
def test_fuzzed_datagrams_never_raise(data):
    contents = decode_datagram(data)
    assert contents.cut_bytes >= 0
    if data == _hb:
        assert [m.get_type() for m in contents.messages] == ["HEARTBEAT"]
