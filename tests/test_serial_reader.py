"""The serial reader on a real pty, fed by the simulated IMU: reading, unplugging, dropped frames."""

import threading
import time

import pytest

from slopemap.drivers.imu.rt_binary import RtBinaryParser
from slopemap.drivers.imu.serial_reader import SerialImuReader
from slopemap.drivers.sim.imu import SimImuSettings, SimulatedImu

from harness.imu_line import pause_and_wait_until_read
from harness.timing import deadline


class Collector:
    def __init__(self):
        self.bytes = bytearray()
        self.samples = []
        self.events = []
        self.first_sample_t = None
        self.lock = threading.Lock()

    def on_bytes(self, data, t):
        with self.lock:
            self.bytes += data

    def on_samples(self, samples, t):
        with self.lock:
            if self.first_sample_t is None:
                self.first_sample_t = time.monotonic()
            self.samples.extend(samples)

    def on_event(self, level, name, fields):
        with self.lock:
            self.events.append(name)

    def wait_for(self, cond, timeout=5.0):
        end = time.monotonic() + deadline(timeout)
        while time.monotonic() < end:
            with self.lock:
                if cond(self):
                    return True
            time.sleep(0.02)
        return False


def make_reader(port, collector, parser=None):
    return SerialImuReader(str(port), 115200, parser or RtBinaryParser(), on_bytes=collector.on_bytes,
                           on_samples=collector.on_samples, on_event=collector.on_event,
                           reconnect_interval_s=0.1)


def test_reader_gets_every_byte_after_opening(tmp_path):
    link = tmp_path / "imu"
    sim = SimulatedImu(link, SimImuSettings(roll_deg=2.0), keep_bytes=True).start()
    c = Collector()
    reader = make_reader(link, c)
    reader.start()
    try:
        assert c.wait_for(lambda c: len(c.samples) >= 100), "no samples from the pty"
        pause_and_wait_until_read(sim)
    finally:
        reader.stop()
        sim.stop()
    written = bytes(sim.written)
    assert len(c.bytes) >= 28 * 100
    assert written.endswith(bytes(c.bytes)), "the reader lost or altered bytes"
    assert reader.parser.stats.dropped == 0 and reader.parser.stats.bad_frames == 0
    assert len(c.samples) == len(c.bytes) // 28


def test_reader_survives_unplug_and_reports_it(tmp_path):
    link = tmp_path / "imu"
    sim = SimulatedImu(link, SimImuSettings()).start()
    c = Collector()
    reader = make_reader(link, c)
    reader.start()
    try:
        assert c.wait_for(lambda c: len(c.samples) > 20)
        sim.disconnect(1.0)
        assert c.wait_for(lambda c: "imu.disconnected" in c.events), c.events
        n_at_unplug = len(c.samples)
        assert c.wait_for(lambda c: c.events.count("imu.connected") == 2, timeout=6), c.events
        assert c.wait_for(lambda c: len(c.samples) > n_at_unplug + 50), "no data after replugging"
    finally:
        reader.stop()
        sim.stop()
    assert reader.stats.disconnects == 1 and reader.stats.connects == 2
    assert reader.alive is False


def test_reader_waits_for_a_device_that_is_not_there_yet(tmp_path):
    link = tmp_path / "imu"
    c = Collector()
    reader = make_reader(link, c)
    reader.start()
    try:
        assert c.wait_for(lambda c: "imu.waiting" in c.events)
        time.sleep(0.3)
        assert c.events.count("imu.waiting") == 1, "waiting must be reported once, not every retry"
        sim = SimulatedImu(link, SimImuSettings()).start()
        try:
            assert c.wait_for(lambda c: len(c.samples) > 10)
        finally:
            sim.stop()
    finally:
        reader.stop()


@pytest.mark.parametrize("protocol", ["rt-usb", "rt-bt", "rt-ascii", "witmotion", "vectornav"])
def test_autodetect_over_the_pty(tmp_path, protocol):
    from slopemap.drivers.imu.protocols import make_parser

    link = tmp_path / "imu"
    sim = SimulatedImu(link, SimImuSettings(protocol=protocol, garbage_interval_s=0.3)).start()
    c = Collector()
    parser = make_parser("auto")
    reader = make_reader(link, c, parser)
    reader.start()
    try:
        assert c.wait_for(lambda c: len(c.samples) >= 15, timeout=8), f"{protocol}: {parser.stats}"
    finally:
        reader.stop()
        sim.stop()
    assert parser.detected is not None
    assert all(s.protocol == c.samples[0].protocol for s in c.samples)
    assert c.samples[0].protocol == protocol


def test_frames_lost_in_the_device_are_counted(tmp_path):
    link = tmp_path / "imu"
    sim = SimulatedImu(link, SimImuSettings(drop_probability=0.05, seed=7)).start()
    c = Collector()
    reader = make_reader(link, c)
    reader.start()
    try:
        assert c.wait_for(lambda c: len(c.samples) >= 300, timeout=8)
        pause_and_wait_until_read(sim)
    finally:
        reader.stop()
        sim.stop()
    after_first = sum(1 for t in sim.drop_times if t > c.first_sample_t)
    assert after_first > 5
    assert abs(reader.parser.stats.dropped - after_first) <= 2, (reader.parser.stats, after_first)
