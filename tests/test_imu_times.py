"""Host times of recorded IMU samples: in the device's order, whatever the scheduler does to the reader.

A starved reader gets the kernel's backlog in pieces: a read of one frame, then a read of ten a few
milliseconds later. Stamping the ten back from their read time at the nominal rate put most of them
before the single frame already recorded, so the recording, read in time order (as every MCAP
reader does), had frames out of order.
"""

from slopemap.daemon.config import load_config
from slopemap.daemon.service import Service
from slopemap.drivers.imu.rt_binary import RtBinaryParser
from slopemap.drivers.imu.serial_reader import sample_times
from slopemap.drivers.sim.imu_frames import ImuTruth, make_encoder

from harness.config import write_config

PERIOD_NS = 10_000_000  # 100 Hz


def _samples(n: int) -> list:
    """`n` consecutive samples of a device standing still."""
    encoder = make_encoder("rt-usb")
    truth = ImuTruth((0.0, 0.0, 0.0), (0.0, 0.0, 1.0), (20.0, 0.0, -45.0), 25.0)
    samples = RtBinaryParser().feed(b"".join(encoder.encode(truth) for _ in range(n + 2)))
    assert len(samples) >= n
    return samples[:n]


class _Recorder:
    def __init__(self):
        self.messages: list[tuple[int, int]] = []

    def write(self, channel, log_time_ns, data, publish_time_ns=None):
        self.messages.append((channel, log_time_ns))
        return True


def test_a_backlog_read_in_pieces_is_recorded_in_the_devices_order(tmp_path):
    service = Service(load_config(write_config(tmp_path, tmp_path / "imu")))
    service.recorder = _Recorder()
    service.ch_imu, service.ch_attitude, service.ch_tf = 1, 2, 3
    samples = _samples(12)
    t0 = 1_700_000_000_000_000_000
    service._on_imu_samples(samples[:1], t0)
    service._on_imu_samples(samples[1:11], t0 + 5_000_000)  # ten frames 5 ms later
    service._on_imu_samples(samples[11:], t0 + 200_000_000)
    times = [t for ch, t in service.recorder.messages if ch == 1]
    assert len(times) == 12
    assert all(b > a for a, b in zip(times, times[1:])), f"IMU times go backwards: {times}"
    assert times[0] == t0 and times[10] == t0 + 5_000_000 and times[-1] == t0 + 200_000_000


def test_sample_times_step_back_at_the_nominal_rate_when_there_is_room():
    assert sample_times(1_000_000_000, 3, PERIOD_NS) == [980_000_000, 990_000_000, 1_000_000_000]
    assert sample_times(1_000_000_000, 3, PERIOD_NS, after_ns=900_000_000) == [
        980_000_000, 990_000_000, 1_000_000_000]
    assert sample_times(5, 0, PERIOD_NS) == []


def test_sample_times_spread_a_backlog_over_the_time_since_the_last_sample():
    times = sample_times(1_005_000_000, 10, PERIOD_NS, after_ns=1_000_000_000)
    assert times[0] > 1_000_000_000 and times[-1] == 1_005_000_000
    assert all(b > a for a, b in zip(times, times[1:]))


def test_sample_times_keep_the_order_when_the_wall_clock_steps_back_a_little():
    times = sample_times(500, 4, PERIOD_NS, after_ns=1_000)
    assert times == [1_001, 1_002, 1_003, 1_004]


def test_sample_times_follow_the_wall_clock_when_it_steps_back_an_hour():
    """Not a backlog: every other channel follows the new clock, and so must the IMU, or a flight in
    the hour after the step finds no IMU in its window (no slope)."""
    hour = 3600 * 1_000_000_000
    last = 10 * hour
    times = sample_times(last - hour, 3, PERIOD_NS, after_ns=last)
    assert times == [last - hour - 2 * PERIOD_NS, last - hour - PERIOD_NS, last - hour]
