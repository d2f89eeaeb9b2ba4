"""The real daemon (`slopemap run` in its own process) recording the simulated IMU on a real pty."""

import base64
import math
import socket
import subprocess
import sys
import time

import pytest
from mcap.reader import make_reader

from slopemap.drivers.imu.rt_binary import RtBinaryParser
from slopemap.drivers.sim.imu import SimImuSettings, SimulatedImu

from harness.config import write_config
from harness.daemon import Daemon
from harness.imu_line import pause_and_wait_until_read
from harness.mcap import read_topic
from harness.timing import deadline, wait_for

pytestmark = pytest.mark.slow


def test_run_records_every_frame_and_finishes_on_sigterm(tmp_path):
    link = tmp_path / "imu"
    sim = SimulatedImu(link, SimImuSettings(roll_deg=3, pitch_deg=-7), keep_bytes=True).start()
    daemon = Daemon(write_config(tmp_path, link))
    try:
        assert daemon.wait_for("event=daemon.ready"), daemon.log()
        assert daemon.wait_for("event=imu.connected"), daemon.log()
        start = sim.frames_written
        wait_for(lambda: sim.frames_written >= start + 300, 3.0, "three seconds of frames from the IMU")
        pause_and_wait_until_read(sim)
        assert daemon.terminate() == 0, daemon.log()
    finally:
        if daemon.proc.poll() is None:
            daemon.kill()
        sim.stop()
    rec = tmp_path / "data" / "recordings"
    files = sorted(rec.glob("*.mcap"))
    assert files and not list(rec.glob("*.active")), list(rec.iterdir())
    raw = b"".join(base64.b64decode(m["data"]) for _, m in read_topic(files, "/imu/raw"))
    assert len(raw) >= 28 * 250
    assert bytes(sim.written).endswith(raw), "recorded raw stream is not exactly what the device sent"
    decoded = read_topic(files, "/imu")
    expected = RtBinaryParser().feed(raw)
    assert len(decoded) == len(expected) >= 250
    counters = [m["counter"] for _, m in decoded]
    gaps = [(i, a, b) for i, (a, b) in enumerate(zip(counters, counters[1:])) if (b - a) % 256 != 1]
    assert not gaps, (f"a frame is missing: {len(gaps)} gap(s) of {len(counters)} frames, first at "
                      f"{gaps[:3]}; the simulator could not write {sim.frames_unread} frame(s)")
    att = read_topic(files, "/imu/attitude")
    assert att and "gravity" in att[-1][1]
    g = att[-1][1]["gravity"]
    assert abs(g["roll_deg"] - 3) < 0.05 and abs(g["pitch_deg"] + 7) < 0.05, g
    _assert_machine_tf_is_east_north_up(files, att[-1][1])
    with open(files[0], "rb") as f:
        reader = make_reader(f)
        meta = {m.name: m.metadata for m in reader.iter_metadata()}
        schemas = {s.name: s.encoding for s in reader.get_summary().schemas.values()}
    assert meta["slopemap"]["site"] == "test" and len(meta["slopemap"]["config_digest"]) == 64
    assert "mcap" in meta["versions"]
    assert schemas["foxglove.FrameTransform"] == "protobuf"
    assert all(enc in ("jsonschema", "protobuf") for enc in schemas.values())


def _assert_machine_tf_is_east_north_up(files, attitude: dict) -> None:
    """/tf world → machine is the AHRS attitude in the east-north-up `world` the UAV frames use: the machine's
    forward axis 90° + the AHRS yaw (counter-clockwise from magnetic north) from world x, its up axis up."""
    from harness import foxglove as fx

    tree = {}
    for f in files:
        tree.update(fx.parents(fx.read_decoded(f, topics=["/tf"])))
    R, _ = fx.pose_in("machine", tree)
    heading = math.degrees(math.atan2(R[1, 0], R[0, 0]))
    want = 90.0 + float(attitude["yaw_deg"])
    assert abs((heading - want + 180.0) % 360.0 - 180.0) < 2.0, (heading, want)
    assert R[2, 2] > 0.98


def test_sigkill_loses_at_most_about_a_second(tmp_path):
    link = tmp_path / "imu"
    sim = SimulatedImu(link, SimImuSettings()).start()
    cfg = write_config(tmp_path, link)
    daemons = []
    try:
        daemon = Daemon(cfg)
        daemons.append(daemon)
        assert daemon.wait_for("event=imu.connected"), daemon.log()
        time.sleep(3.5)
        kill_ns = time.time_ns()
        daemon.kill()
        rec = tmp_path / "data" / "recordings"
        assert list(rec.glob("*.mcap.active")), "the killed daemon should leave an .active file"
        second = Daemon(cfg)
        daemons.append(second)
        assert second.wait_for("event=recorder.recovered"), second.log()
        assert second.wait_for("event=imu.connected"), second.log()
        assert second.terminate() == 0, second.log()
    finally:
        for d in daemons:
            if d.proc.poll() is None:
                d.kill()
        sim.stop()
    assert not list(rec.glob("*.active")) and not list(rec.glob("*.corrupt"))
    files = sorted(rec.glob("*.mcap"))
    assert len(files) == 2
    first = read_topic(files[:1], "/imu")
    assert len(first) > 200
    lost_s = (kill_ns - first[-1][0]) / 1e9
    # flush_interval_s = 1: up to 1 s of samples may be in the open chunk, plus scheduling slack.
    assert lost_s < 1.6, f"recovered file ends {lost_s:.2f} s before the kill"


def test_inspect_reads_a_file_still_being_written(tmp_path):
    link = tmp_path / "imu"
    sim = SimulatedImu(link, SimImuSettings()).start()
    daemon = Daemon(write_config(tmp_path, link))
    try:
        assert daemon.wait_for("event=imu.connected"), daemon.log()
        time.sleep(2.5)  # a few flushes' worth of recording
        active = wait_for(lambda: list((tmp_path / "data" / "recordings").glob("*.mcap.active")), 2.0,
                          "the recording being written (*.mcap.active)")
        r = subprocess.run([sys.executable, "-m", "slopemap.daemon.cli", "inspect", str(active[0])],
                           capture_output=True, text=True, timeout=deadline(60))
        assert r.returncode == 0, r.stderr
        assert "/imu/raw" in r.stdout and "/imu" in r.stdout and "unfinished" in r.stdout.lower()
        assert daemon.terminate() == 0
    finally:
        if daemon.proc.poll() is None:
            daemon.kill()
        sim.stop()


def test_tells_systemd_ready_and_pets_the_watchdog(tmp_path):
    link = tmp_path / "imu"
    sock_path = str(tmp_path / "notify.sock")
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind(sock_path)
    sock.settimeout(0.2)
    sim = SimulatedImu(link, SimImuSettings()).start()
    daemon = Daemon(write_config(tmp_path, link), env={"NOTIFY_SOCKET": sock_path, "WATCHDOG_USEC": "1000000"})
    got: list[str] = []
    try:
        end = time.monotonic() + deadline(15)
        while time.monotonic() < end and got.count("WATCHDOG=1") < 3:
            try:
                got.extend(sock.recv(4096).decode().split("\n"))
            except socket.timeout:
                pass
        assert "READY=1" in got, (got, daemon.log())
        assert got.count("WATCHDOG=1") >= 3
        assert daemon.terminate() == 0
        end = time.monotonic() + deadline(3)
        while time.monotonic() < end and "STOPPING=1" not in got:
            try:
                got.extend(sock.recv(4096).decode().split("\n"))
            except socket.timeout:
                pass
        assert "STOPPING=1" in got
    finally:
        if daemon.proc.poll() is None:
            daemon.kill()
        sim.stop()
        sock.close()


def test_bad_config_does_not_start(tmp_path):
    cfg = tmp_path / "bad.toml"
    cfg.write_text("[imu]\nprotocol = \"nmea\"\n")
    r = subprocess.run([sys.executable, "-m", "slopemap.daemon.cli", "run", "--config", str(cfg)],
                       capture_output=True, text=True, timeout=deadline(60))
    assert r.returncode == 2
    assert "imu.protocol" in r.stderr and "imu.port" in r.stderr


def test_mounting_rotation_from_config_turns_the_imu_into_the_machine_frame(tmp_path):
    """The IMU sits yawed 90° and rolled 180° (upside down) on the machine; with the matching config
    the daemon still reports the machine's own roll and pitch."""
    link = tmp_path / "imu"
    sim = SimulatedImu(link, SimImuSettings(roll_deg=2.0, pitch_deg=-6.0, mounting_deg=(180.0, 0.0, 90.0),
                                            seed=3)).start()
    daemon = Daemon(write_config(tmp_path, link, imu_extra="mounting_rotation_deg = [180.0, 0.0, 90.0]"))
    try:
        assert daemon.wait_for("event=imu.connected"), daemon.log()
        time.sleep(4.5)
        assert daemon.terminate() == 0, daemon.log()
    finally:
        if daemon.proc.poll() is None:
            daemon.kill()
        sim.stop()
    files = sorted((tmp_path / "data" / "recordings").glob("*.mcap"))
    g = read_topic(files, "/imu/attitude")[-1][1]["gravity"]
    assert abs(g["roll_deg"] - 2.0) < 0.05 and abs(g["pitch_deg"] + 6.0) < 0.05, g
    assert g["roll_std_deg"] < 1.0, g
