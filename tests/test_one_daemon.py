"""One daemon per data folder and one listener per UDP port.

Two `slopemap run` on one config used to both run, each recording about half the IMU's frames; with
a ``udpin:`` URL the second socket (pymavlink sets SO_REUSEADDR) took every datagram from the first.
Now the second daemon is refused at once, naming the PID that holds the data folder, while the
first keeps recording every frame; and a second bind of a listening port fails with EADDRINUSE.
"""

import base64
import errno
import socket
import threading
import time

import pytest

from slopemap.daemon.datalock import DataDirLock, DataDirLocked
from slopemap.drivers.imu.rt_binary import RtBinaryParser
from slopemap.drivers.mavlink.connection import MavlinkLink
from slopemap.drivers.mavlink.mav import mavlink, mavutil
from slopemap.drivers.sim.imu import SimImuSettings, SimulatedImu

from harness.config import uav_config, write_config
from harness.daemon import Daemon
from harness.mcap import read_topic
from harness.net import free_udp_port


def test_a_second_daemon_on_one_config_is_refused_and_the_first_records_every_frame(tmp_path):
    link = tmp_path / "imu"
    sim = SimulatedImu(link, SimImuSettings(), keep_bytes=True).start()
    cfg = write_config(tmp_path, link)
    first = Daemon(cfg)
    second = None
    try:
        assert first.wait_for("event=daemon.ready") and first.wait_for("event=imu.connected"), first.log()
        second = Daemon(cfg)
        assert second.proc.wait(30) != 0, second.log()
        second._t.join(5)
        refusal = [l for l in second.lines if "daemon.start_failed" in l]
        assert len(refusal) == 1 and f"pid {first.proc.pid}" in refusal[0], second.log()
        assert "Traceback" not in second.log() and "imu.connected" not in second.log()
        # The first goes on recording after the refusal: wait for 250 more frames from the device
        # (a condition, not a fixed sleep: a busy machine starts the daemons slower).
        target = sim.frames_written + 250
        deadline = time.monotonic() + 60
        while sim.frames_written < target and time.monotonic() < deadline:
            time.sleep(0.05)
        assert sim.frames_written >= target, (sim.frames_written, target)
        sim.pause()
        time.sleep(0.5)
        assert first.terminate() == 0, first.log()
    finally:
        for d in (first, second):
            if d is not None and d.proc.poll() is None:
                d.kill()
        sim.stop()
    files = sorted((tmp_path / "data" / "recordings").glob("*.mcap"))
    raw = b"".join(base64.b64decode(m["data"]) for _, m in read_topic(files, "/imu/raw"))
    assert bytes(sim.written).endswith(raw), "the first daemon did not get every byte the IMU sent"
    decoded = read_topic(files, "/imu")
    in_stream = RtBinaryParser().feed(raw)
    assert len(decoded) == len(in_stream) >= 200
    # In stream order every frame follows the one before, bar those the simulator could not write
    # (its pty full while the machine was busy): they never left the "device".
    counters = [s.counter for s in in_stream]
    lost = sum((b - a - 1) % 256 for a, b in zip(counters, counters[1:]))
    assert lost <= sim.frames_unread, (lost, sim.frames_unread)


def test_the_lock_is_released_on_close_and_names_its_holder(tmp_path):
    a, b = DataDirLock(tmp_path / "d"), DataDirLock(tmp_path / "d")
    a.acquire()
    with pytest.raises(DataDirLocked, match=r"pid \d+"):
        b.acquire()
    a.release()
    b.acquire()  # a crashed holder's lock goes with its descriptor
    b.release()
    assert (tmp_path / "d" / "slopemap.lock").exists()


def _link(port: int, on_message=None) -> MavlinkLink:
    return MavlinkLink(f"udpin:127.0.0.1:{port}", on_message=on_message or (lambda m, t: None),
                       on_raw=lambda d, t: None, on_event=lambda *a: None)


def test_a_second_udpin_socket_on_one_port_is_refused_and_the_first_keeps_every_datagram():
    port = free_udp_port()
    heard = threading.Event()
    first = _link(port, lambda m, t: m.get_type() == "HEARTBEAT" and heard.set())
    first.start()
    try:
        with pytest.raises(OSError) as e:
            _link(port).open()
        assert e.value.errno == errno.EADDRINUSE and "already in use" in str(e.value)
        with pytest.raises(OSError) as e:  # nor pymavlink's own udpin, SO_REUSEADDR and all
            mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}")
        assert e.value.errno == errno.EADDRINUSE
        hb = mavlink.MAVLink_heartbeat_message(2, 3, 0, 0, 4, 3).pack(mavlink.MAVLink(None, 1, 1))
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as out:
            out.sendto(hb, ("127.0.0.1", port))
            assert heard.wait(5), "the first socket no longer receives"
    finally:
        first.stop()
    again = _link(port)  # once closed, the port is free at once
    again.open()
    again._conn.close()


def test_a_second_daemon_on_the_same_udp_port_says_so_and_exits(tmp_path):
    port = free_udp_port()
    (tmp_path / "a").mkdir()
    (tmp_path / "b").mkdir()
    first = Daemon(uav_config(tmp_path / "a", port))
    try:
        assert first.wait_for("event=daemon.ready"), first.log()
        second = Daemon(uav_config(tmp_path / "b", port))
        assert second.proc.wait(30) != 0
        second._t.join(5)
        assert "already in use" in second.log() and "Traceback" not in second.log(), second.log()
        assert first.terminate() == 0
    finally:
        if first.proc.poll() is None:
            first.kill()
