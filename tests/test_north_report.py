"""What the products and the evaluation say about the map's north: the fit's own figures when north comes
from the GPS (not a turn that is zero by construction), the north actually used, and a yaw given by hand
that is no north until the GPS says so."""

from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np
import pytest

from slopemap.core.geodesy import geodetic_from_enu
from slopemap.pipeline import correct, products
from slopemap.pipeline.source import AttitudeInput, FlightInput, ImageRecord

LAT0, LON0 = 46.8426, -91.994


def _flight(enu: np.ndarray, yaw_reference: str = "north", rel: bool = True) -> FlightInput:
    images = []
    for i, (e, n, u) in enumerate(enu):
        lat, lon = geodetic_from_enu(e, n, LAT0, LON0)
        images.append(ImageRecord(f"p{i:02d}.jpg", i, lat_deg=lat, lon_deg=lon, alt_amsl_m=200.0 + u,
                                  rel_alt_m=u if rel else None))
    att = AttitudeInput(0.0, 0.0, 30.0, 0.01, 0.01, 5.0, yaw_reference, "imu")
    return FlightInput("f", None, images, None, att, None)


def _rec(centres: np.ndarray):
    ims = {i: SimpleNamespace(name=f"p{i:02d}.jpg", projection_center=(lambda c=c: c)) for i, c in enumerate(centres)}
    return SimpleNamespace(reg_image_ids=lambda: list(ims), image=lambda i: ims[i])


def _survey(noise_m: float = 0.0, seed: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """(GPS positions around the mean fix, camera centres in {W}) of a small grid survey."""
    g = np.array([[x, y, 30.0] for x in (-20.0, 0.0, 20.0) for y in (-15.0, 0.0, 15.0)])
    g -= [g[:, 0].mean(), g[:, 1].mean(), 0.0]
    rng = np.random.default_rng(seed)
    return g + np.r_[rng.normal(0, noise_m, (len(g), 2)).T, np.zeros((1, len(g)))].T, g


def _gps_north(centres, gps, map_from_gps: bool) -> correct.North:
    h = correct.fit_heading(centres[:, :2], gps[:, :2], sigma_floor_m=0.5)
    return correct.North("true north (GPS)", "gps", h.sigma_deg, float("nan") if map_from_gps else 31.0,
                         None, None, h, "", map_from_gps=map_from_gps)


def test_a_gps_north_reports_the_fit_not_a_turn_that_is_zero_by_construction():
    gps, centres = _survey(0.3)
    flight = _flight(gps)
    north = _gps_north(centres, flight.local_positions(vertical="datum")[1], map_from_gps=False)
    geo = products.georeference(flight, _rec(centres), True, "x", north)
    assert geo["heading_vs_gps_deg"] is None
    fit = geo["north_fit"]
    assert fit["sigma_deg"] == pytest.approx(north.sigma_deg) and fit["photos"] == 9
    assert fit["residual_rms_m"] > 0.05 and fit["spread_m"] > 10.0


def test_a_compass_north_keeps_the_turn_against_the_gps_as_its_check():
    gps, centres = _survey(0.0)
    turn = correct.attitude_matrix(0.0, 0.0, 3.0)
    flight = _flight(gps)
    north = correct.decide_north(30.0, "north", -7.9, None)
    geo = products.georeference(flight, _rec(centres @ turn.T), True, "x", north)
    assert geo["heading_vs_gps_deg"] == pytest.approx(-3.0, abs=1e-6)
    assert "north_fit" not in geo


def test_a_gps_only_map_has_its_origin_at_the_mean_fix_its_frame_names():
    gps, centres = _survey(0.8, seed=4)
    flight = _flight(gps)
    pos = flight.local_positions(vertical="datum")[1]
    north = _gps_north(centres, pos, map_from_gps=True)
    geo = products.georeference(flight, _rec(centres), True, "x", north)
    lat0, lon0, _ = flight.geo_origin()
    assert (geo["origin_lat_deg"], geo["origin_lon_deg"]) == pytest.approx((lat0, lon0), abs=1e-12)
    assert "mean GPS position" in products.map_frame("gps", flight, north)["W"]


def test_a_yaw_given_by_hand_without_gps_is_not_drawn_as_north():
    flight = _flight(np.zeros((0, 3)), yaw_reference="given")
    north = correct.decide_north(40.0, "given", None, None)
    frame = products.map_frame("markers", flight, north)
    assert frame["north_up"] is False and frame["north"] == "given (by hand)"
    assert "not known to be north" in frame["W"]
    from slopemap.pipeline.report_figures import north_up

    assert north_up({"frames": {"W": frame["W"]}}) is False  # the report's pictures: no north arrow
    for n in (correct.decide_north(40.0, "north", None, None), correct.decide_north(40.0, "north", -7.9, None)):
        assert north_up({"frames": {"W": products.map_frame("markers", flight, n)["W"]}}) is True
    assert north_up({"frames": {"W": products.map_frame("markers", flight, correct.decide_north(
        0.0, "machine", None, None))["W"]}}) is False
    assert products.georeference(flight, None, frame["north_up"], "x", north) is None


def test_the_compass_north_sigma_is_the_machine_disturbance_everywhere():
    assert correct.decide_north(30.0, "north", None, None).sigma_deg == correct.MACHINE_DISTURBANCE_SIGMA_DEG


def test_the_magnetometer_warning_comes_only_when_the_map_north_is_the_compass():
    from slopemap.pipeline.correction import north_warnings

    gps, centres = _survey(0.3)
    assert north_warnings(_gps_north(centres, gps, map_from_gps=False)) == []
    (w,) = north_warnings(correct.decide_north(30.0, "north", None, None))
    assert "magnetic north" in w and "compass" in w
    (w,) = north_warnings(correct.decide_north(30.0, "north", -7.9, None))
    assert "declination" in w and "±5" in w
    assert north_warnings(correct.decide_north(0.0, "machine", None, None)) == []


def test_the_imu_attitude_itself_carries_no_north_warning():
    from test_pipeline_maths import _imu_stream

    from slopemap.pipeline.source import attitude_from_imu

    t, a, g, m = _imu_stream(np.random.default_rng(20), [(60.0, 3.0, -5.0, False)])
    att = attitude_from_imu(t, a, g, m, [int(10e9), int(50e9)])
    assert att.yaw_reference == "north" and att.yaw_std_deg == correct.MACHINE_DISTURBANCE_SIGMA_DEG
    assert not [w for w in att.warnings if "magnet" in w]


def _truth(yaw_deg: float = 31.0) -> dict:
    return {"machine": {"yaw_deg": yaw_deg}, "north": {"declination_deg": -7.93, "mag_disturbance_deg": 3.0}}


def test_the_evaluation_reports_the_north_used_and_its_error_against_true_north():
    from slopemap.pipeline import evaluate as E

    att = {"roll_deg": 1.0, "pitch_deg": 2.0, "yaw_deg": 25.13, "yaw_map_deg": 32.06, "yaw_true_deg": 32.06,
           "yaw_magnetic_deg": 25.13, "north_source": "true north (GPS)", "north_sigma_deg": 0.74,
           "gps_heading_fit": {"sigma_deg": 0.74, "residual_rms_m": 0.6, "photos": 31, "spread_m": 20.0}}
    used = E.attitude_used(att)
    assert used["yaw_deg"] == pytest.approx(32.06) and used["north"] == "true north (GPS)"
    n = E.north_error(att, _truth())
    assert n["map_north_error_deg"] == pytest.approx(1.06) and n["used"] == "true north (GPS)"
    text = E.format_table({"gauges": [], "north": n, "attitude": {"used": used, "tilt_error_deg": 0.0}})
    assert "north used: true north (GPS)" in text and "+1.060°" in text


def test_a_magnetic_map_north_is_still_compared_with_true_north():
    from slopemap.pipeline import evaluate as E

    att = {"roll_deg": 0.0, "pitch_deg": 0.0, "yaw_deg": 25.0, "yaw_map_deg": 25.0, "yaw_true_deg": None,
           "north_source": "magnetic north", "north_sigma_deg": 5.0}
    n = E.north_error(att, _truth(31.0))
    assert n["map_north_error_deg"] == pytest.approx(-6.0)
    assert "map north vs true north: -6.000°" in E.format_table({"gauges": [], "north": n})
