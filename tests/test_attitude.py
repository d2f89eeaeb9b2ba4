"""Attitude maths with known answers, and roll/pitch recovered from the simulated IMU's signal."""

import math

import numpy as np
import pytest

from slopemap.core.rotations import euler_to_matrix, matrix_to_euler, quaternion_to_matrix, roll_pitch_from_gravity
from slopemap.drivers.imu.attitude import AttitudeEstimator, StationaryGravity
from slopemap.drivers.imu.sample import ImuSample


def test_euler_matrix_is_rz_ry_rx():
    r = euler_to_matrix(0, 0, 90)
    assert np.allclose(r @ [1, 0, 0], [0, 1, 0])
    r = euler_to_matrix(0, 90, 0)
    assert np.allclose(r @ [1, 0, 0], [0, 0, -1])  # about +y (left): positive pitch puts the nose down
    r = euler_to_matrix(90, 0, 0)
    assert np.allclose(r @ [0, 1, 0], [0, 0, 1])
    r = euler_to_matrix(10, 20, 30)
    expected = euler_to_matrix(0, 0, 30) @ euler_to_matrix(0, 20, 0) @ euler_to_matrix(10, 0, 0)
    assert np.allclose(r, expected)
    assert np.allclose(matrix_to_euler(r), (10, 20, 30))


@pytest.mark.parametrize("roll,pitch", [(0, 0), (3, -7), (-20, 15), (45, 30)])
def test_gravity_gives_roll_and_pitch(roll, pitch):
    r = euler_to_matrix(roll, pitch, 123.0)
    f = r.T @ [0, 0, 1]  # what a still accelerometer measures
    assert np.allclose(roll_pitch_from_gravity(f), (roll, pitch), atol=1e-9)


def test_quaternion_to_matrix_matches_euler():
    half = math.radians(30) / 2
    assert np.allclose(quaternion_to_matrix(math.cos(half), 0, 0, math.sin(half)), euler_to_matrix(0, 0, 30))


def _samples(roll, pitch, n, noise_g=0.003, seed=0, mount=np.eye(3)):
    rng = np.random.default_rng(seed)
    f = mount.T @ euler_to_matrix(roll, pitch, 0).T @ [0, 0, 1]
    for _ in range(n):
        yield ImuSample("test", tuple(rng.normal(0, 0.05, 3)), tuple(f + rng.normal(0, noise_g, 3)))


def test_stationary_window_averages_gravity_and_reports_spread():
    g = StationaryGravity(rate_hz=100, window_s=1.0)
    for i, s in enumerate(_samples(3, -7, 1000)):
        g.add(s.accel_g, s.gyro_dps)
        if i % 10 == 9:
            est = g.evaluate()
    assert g.stationary
    assert est.samples >= 990
    assert abs(est.roll_deg - 3) < 0.02 and abs(est.pitch_deg + 7) < 0.02
    # The per-sample spread is the sensor noise (3 mg ≈ 0.17°), its mean is far better.
    assert 0.1 < est.roll_std_deg < 0.3
    assert est.roll_sem_deg < 0.01


def test_motion_resets_the_stationary_estimate():
    g = StationaryGravity(rate_hz=100, window_s=1.0, gyro_std_dps=0.5)
    for s in _samples(0, 0, 300):
        g.add(s.accel_g, s.gyro_dps)
    assert g.evaluate() is not None
    rng = np.random.default_rng(1)
    for _ in range(100):  # the machine drives off: rates of several deg/s
        g.add((0.1, 0.0, 1.0), tuple(rng.normal(0, 5, 3)))
    assert g.evaluate() is None and not g.stationary


def test_mounting_rotation_is_applied():
    mount = euler_to_matrix(0, 0, 90)  # IMU turned 90° about z on the machine
    est = AttitudeEstimator(100, mounting=mount, window_s=1.0)
    for i, s in enumerate(_samples(0, 5, 600, mount=mount)):
        est.update(s)
        if i % 10 == 0:
            est.estimate()
    att = est.estimate()
    assert abs(att.gravity.pitch_deg - 5) < 0.05 and abs(att.gravity.roll_deg) < 0.05
    assert abs(att.pitch_deg - 5) < 0.5  # the AHRS converges too, less precisely


def test_simulated_imu_signal_decodes_to_true_roll_pitch():
    """Roll/pitch within 0.05° from the simulated RT IMU's quantised, noisy frames (no pty here)."""
    from slopemap.drivers.imu.rt_binary import RtBinaryParser
    from slopemap.drivers.sim.imu import SimImuSettings, SimulatedImu

    sim = SimulatedImu("/nonexistent/link", SimImuSettings(roll_deg=3.0, pitch_deg=-7.0, yaw_deg=30.0, seed=4))
    parser = RtBinaryParser()
    est = AttitudeEstimator(100, window_s=2.0)
    for i in range(1500):
        for s in parser.feed(sim.encoder.encode(sim.truth())):
            est.update(s)
        if i % 10 == 0:
            est.estimate()
    g = est.estimate().gravity
    assert g is not None and g.samples > 1000
    assert abs(g.roll_deg - 3.0) < 0.05, g
    assert abs(g.pitch_deg + 7.0) < 0.05, g


def test_a_poisoned_sample_is_ignored_not_propagated():
    est = AttitudeEstimator(100, window_s=1.0)
    bad = ImuSample("test", (float("inf"), 0.0, 0.0), (0.0, 0.0, float("nan")))
    est.update(bad)
    for i, s in enumerate(_samples(1, 2, 300)):
        est.update(s)
        if i % 10 == 0:
            est.estimate()
    att = est.estimate()
    assert est.rejected == 1
    assert all(math.isfinite(v) for v in att.quaternion)
    assert abs(att.gravity.roll_deg - 1) < 0.05


def test_roll_spread_is_sane_for_a_sensor_upside_down():
    g = StationaryGravity(rate_hz=100, window_s=1.0)
    for i, s in enumerate(_samples(180.0, 0.0, 500)):  # roll flips between +179.9 and -179.9
        g.add(s.accel_g, s.gyro_dps)
        if i % 10 == 9:
            est = g.evaluate()
    assert est.roll_std_deg < 0.5, est
    assert abs(abs(est.roll_deg) - 180.0) < 0.05
