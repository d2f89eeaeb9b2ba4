"""Aligning a new flight's map to the previous one: markers when the machine stayed, terrain when it moved."""

from __future__ import annotations

import math

import numpy as np
import pytest

from harness import mapsynth as ms
from slopemap.pipeline.align import align_maps
from slopemap.pipeline.confs import get_conf

CONF = get_conf()
MOVE = ms.rz(1.5, (2.7, -1.9, 0.35))     # the new {W} in the old: the machine drove 3.3 m, the compass is 1.5° off
BIG = lambda x, y: np.where((x > -14) & (x < -4) & (y > -9) & (y < 9), 0.4, 0.0)  # noqa: E731  (20 % of the site)


def _changed(x, y):
    return ms.ground(x, y) + BIG(x, y) + ms.pit(6, 10, 3, 7, 0.5)(x, y)


@pytest.fixture(scope="module")
def old():
    return ms.make_map(ms.ground, seed=1)


def _errors(a, truth):
    e = np.linalg.inv(truth) @ a.new_to_old
    return float(np.linalg.norm(e[:3, 3])), abs(math.degrees(math.atan2(e[1, 0], e[0, 0])))


def test_machine_still_aligns_by_the_markers(old):
    new = ms.make_map(_changed, seed=2, marker_noise_m=0.003)
    a = align_maps(old, new, CONF)
    assert (a.method, a.seed, a.trustworthy, a.machine_moved) == ("markers", "markers", True, False)
    assert np.allclose(a.new_to_old, np.eye(4), atol=0.01) and a.rms_m < 0.01
    assert math.hypot(*a.machine_shift_m) < 0.01 and abs(a.machine_turn_deg) < 0.2


def test_machine_moved_is_recovered_on_stable_terrain_from_gps(old):
    new = ms.make_map(_changed, MOVE, machine_yaw_deg=20.0, seed=2, gps_error_m=(0.8, -0.6))
    a = align_maps(old, new, CONF)
    assert (a.method, a.seed, a.trustworthy, a.machine_moved) == ("terrain", "gps", True, True), a.reason
    dt, dyaw = _errors(a, MOVE)
    assert dt < 0.01 and dyaw < 0.05
    assert a.rms_m < CONF["change"]["max_rms_m"] and 0.6 < a.stable_fraction < 0.9
    assert a.machine_shift_m == pytest.approx((2.7, -1.9, 0.35), abs=0.01)
    assert a.machine_turn_deg == pytest.approx(21.5, abs=0.05) and a.machine_tilt_change_deg < 0.05


def test_machine_moved_without_gps_is_found_by_the_coarse_search(old):
    new = ms.make_map(_changed, MOVE, machine_yaw_deg=20.0, seed=3, georef=False)
    a = align_maps(old, new, CONF)
    assert (a.method, a.seed, a.trustworthy) == ("terrain", "identity", True), a.reason
    dt, dyaw = _errors(a, MOVE)
    assert dt < 0.01 and dyaw < 0.05


def test_a_gps_seed_thirty_metres_off_is_refused(old):
    new = ms.make_map(_changed, MOVE, machine_yaw_deg=20.0, seed=4, gps_error_m=(30.0, 0.0))
    a = align_maps(old, new, CONF)
    assert not a.trustworthy and "overlap" in a.reason


def test_flat_featureless_ground_is_refused():
    old = ms.make_map(ms.flat, seed=5)
    new = ms.make_map(ms.flat, MOVE, machine_yaw_deg=20.0, seed=6, gps_error_m=(0.8, -0.6))
    a = align_maps(old, new, CONF)
    assert not a.trustworthy and "flat" in a.reason


def _sloped(x, y):
    """A 7° slope with sparse relief: two mounds, a small pit, 3 cm ripples (most of it a plane)."""
    return (0.123 * (0.6 * x + 0.8 * y) + ms.frustum(-6, 5, 0.5, 1.5, 0.3)(x, y) + ms.frustum(7, -6, 0.3, 1.2, 0.25)(x, y)
            + ms.pit(2, 3.5, 8, 9, 0.3)(x, y) + 0.03 * np.sin(x / 1.7 + 0.3 * y))


@pytest.mark.parametrize("gps_error_m", [(0.8, -0.6), (1.5, 1.0)])
def test_a_sloped_site_with_sparse_relief_does_not_slide_along_its_contours(gps_error_m):
    """Heights alone fix only z and the tilt on a plane: point-to-plane ICP slid 4-6 m along the slope here
    and passed on its inliers' 1 cm; the relief (pits, mounds, ripples) holds the horizontal position."""
    old = ms.make_map(_sloped, seed=1)
    new = ms.make_map(_sloped, MOVE, machine_yaw_deg=20.0, seed=2, gps_error_m=gps_error_m)
    a = align_maps(old, new, CONF)
    assert a.trustworthy, a.reason
    dt, dyaw = _errors(a, MOVE)
    assert dt < 0.05 and dyaw < 0.2, (dt, dyaw)


def test_a_distorted_map_is_refused_not_passed_on_its_inliers(old):
    """Patches of the new map 12 cm off (a map bent by a bad correction): the best rigid fit leaves them,
    and the cells within 10 cm alone showed a 4 cm RMS; over the ground it compares it is refused."""
    def bent(x, y):
        tile = (np.floor(x / 5.0) + 2 * np.floor(y / 5.0)) % 3
        return ms.ground(x, y) + np.where(tile == 0, 0.12, np.where(tile == 1, -0.12, 0.0))
    new = ms.make_map(bent, MOVE, machine_yaw_deg=20.0, seed=2, gps_error_m=(0.8, -0.6))
    a = align_maps(old, new, CONF)
    assert not a.trustworthy, a.reason
    assert a.rms_m > CONF["change"]["max_rms_m"]
