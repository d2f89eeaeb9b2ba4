"""The MAVLink link on a real UDP socket: discovery, clock offset, and surviving malformed bytes."""

import os
import socket
import threading
import time

from slopemap.drivers.mavlink.connection import MavlinkLink, parse_url
from slopemap.drivers.mavlink.mav import mavlink
from slopemap.drivers.sim.uav import SimulatedUav, survey_mission

from harness.net import free_udp_port
from harness.shared_data import shared_data


class Sink:
    def __init__(self):
        self.types: dict[str, int] = {}
        self.raw = bytearray()
        self.events: list[str] = []
        self.lock = threading.Lock()

    def on_message(self, msg, t):
        with self.lock:
            self.types[msg.get_type()] = self.types.get(msg.get_type(), 0) + 1

    def on_raw(self, data, t):
        with self.lock:
            self.raw += data

    def on_event(self, level, name, fields):
        self.events.append(name)


def make_link(port, sink):
    return MavlinkLink(f"udpin:127.0.0.1:{port}", on_message=sink.on_message, on_raw=sink.on_raw,
                       on_event=sink.on_event, timesync_interval_s=0.5)


def wait(cond, timeout=10.0):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if cond():
            return True
        time.sleep(0.05)
    return False


def test_url_forms():
    assert parse_url("udpin:0.0.0.0:14550") == ("udpin:0.0.0.0:14550", {})
    assert parse_url("/dev/ttyUSB0,57600") == ("/dev/ttyUSB0", {"baud": 57600})
    for bad in ("http://x", "/dev/ttyUSB0,fast"):
        try:
            parse_url(bad)
        except ValueError as e:
            assert bad.split(",")[0] in str(e)
        else:
            raise AssertionError(bad)


def test_link_discovers_the_uav_and_estimates_its_clock_offset():
    port = free_udp_port()
    sink = Sink()
    link = make_link(port, sink)
    link.start()
    uav = SimulatedUav(f"udpout:127.0.0.1:{port}", survey_mission(3), clock_offset_s=12.5)
    uav.start()
    try:
        assert wait(lambda: link.link_up and link.clock.timesync_offset_ns is not None), sink.events
        assert wait(lambda: link.clock.utc_offset_ns is not None)
        assert link.target_system == 1 and link.autopilot_component == 1
        assert "uav.discovered" in sink.events and "uav.link_up" in sink.events
        assert abs(link.clock.timesync_offset_ns / 1e9 - 12.5) < 0.01
        assert abs(link.clock.utc_offset_ns / 1e9 - 12.5) < 0.05
        # The UAV answers our GCS heartbeat and stream requests: its stats saw them arrive.
        assert wait(lambda: uav.stats.received > 3)
    finally:
        uav.stop()
        link.stop()
    assert sink.types.get("HEARTBEAT", 0) > 0 and sink.types.get("GLOBAL_POSITION_INT", 0) > 0


def test_heartbeat_silence_is_reported_as_link_lost():
    port = free_udp_port()
    sink = Sink()
    link = MavlinkLink(f"udpin:127.0.0.1:{port}", on_message=sink.on_message, on_raw=sink.on_raw,
                       on_event=sink.on_event, link_timeout_s=1.5)
    link.start()
    uav = SimulatedUav(f"udpout:127.0.0.1:{port}", survey_mission(3))
    uav.start()
    try:
        assert wait(lambda: link.link_up)
        uav.stop()
        assert wait(lambda: "uav.link_lost" in sink.events, timeout=5)
        assert not link.link_up
    finally:
        uav.stop()
        link.stop()


def test_malformed_and_truncated_bytes_never_stop_the_link_and_are_counted():
    port = free_udp_port()
    sink = Sink()
    link = make_link(port, sink)
    link.start()
    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    hb = mavlink.MAVLink_heartbeat_message(2, 3, 0, 0, 4, 3).pack(mav)
    try:
        rng = __import__("random").Random(7)
        for i in range(300):
            kind = i % 4
            if kind == 0:
                data = os.urandom(rng.randint(1, 300))
            elif kind == 1:
                data = hb[: rng.randint(1, len(hb) - 1)]  # truncated frame
            elif kind == 2:
                b = bytearray(hb)
                b[rng.randrange(len(b))] ^= 0xFF  # corrupted: CRC fails
                data = bytes(b)
            else:
                data = hb
            tx.sendto(data, ("127.0.0.1", port))
            if i % 50 == 0:
                time.sleep(0.01)
        assert wait(lambda: link.stats.bad_data > 50)
        assert link.alive
        # Valid frames still come through after all that.
        n = sink.types.get("HEARTBEAT", 0)
        for _ in range(5):
            tx.sendto(hb, ("127.0.0.1", port))
            time.sleep(0.02)
        assert wait(lambda: sink.types.get("HEARTBEAT", 0) >= n + 4)
    finally:
        tx.close()
        link.stop()
    assert link.stats.messages > 0
    assert len(sink.raw) >= link.stats.bytes * 0.99  # every byte handed out raw, bad ones included


DATA = shared_data() or __import__("pathlib").Path("/nonexistent")


def test_serial_link_reads_a_real_autopilot_stream_with_damaged_bytes(tmp_path):
    """The stream path (a serial radio): a real ArduSub log with damaged bytes, timestamps and all,
    written to a pty. The tlog's 8-byte timestamps between frames are more garbage to skip."""
    import pytest

    src = DATA / "ardusub-corrupt-bytes.tlog"
    if not src.exists():
        pytest.skip("shared/data is not beside the clone")
    master, slave = os.openpty()
    import tty

    tty.setraw(slave)
    sink = Sink()
    link = MavlinkLink(f"{os.ttyname(slave)},115200", on_message=sink.on_message, on_raw=sink.on_raw,
                       on_event=sink.on_event)
    link.start()
    data = src.read_bytes()
    try:
        view = memoryview(data)
        while view:
            n = os.write(master, view[:4096])
            view = view[n:]
        assert wait(lambda: link.stats.bytes >= len(data) * 0.999, timeout=60), (link.stats.bytes, len(data))
        assert link.alive
    finally:
        link.stop()
        os.close(master)
        os.close(slave)
    assert link.stats.messages > 40_000 and link.stats.bad_data > 100
    assert sink.types["HEARTBEAT"] > 100
    assert len(sink.raw) == link.stats.bytes
