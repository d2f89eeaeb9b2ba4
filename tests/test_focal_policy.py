"""Whether bundle adjustment may move the focal length (`focal.focal_policy`), decided before SfM, and
the focal length's share of a GPS-only map's stated slope error (`focal.focal_slope_error`)."""

from __future__ import annotations

import math

import pytest

from slopemap.pipeline.confs import get_conf
from slopemap.pipeline.focal import NOMINAL_FOCAL_SIGMA, focal_policy, focal_slope_error

FLAT = [50.0, 50.2, 49.9, 50.3]
"""Brighton-like prior heights: one flying height, within 0.4 m."""
TWO_LEVELS = [30.0, 30.1, 45.0, 45.2]


@pytest.mark.parametrize("source", ["camera_file", "calibration", "xmp"])
def test_a_calibration_is_held_fixed_by_default(source):
    conf = get_conf("fast")
    assert conf["camera"]["refine_known"] is False
    p = focal_policy(source, True, False, TWO_LEVELS, conf)
    assert p.fixed and source in p.reason
    conf["camera"]["refine_known"] = True
    assert not focal_policy(source, True, False, TWO_LEVELS, conf).fixed


def test_camera_information_is_a_nominal_lens_value_not_a_calibration():
    """MAVLink CAMERA_INFORMATION gives the marked focal length and sensor size: refined where the
    markers or two flying heights check the vertical scale (the simulated cameras report theirs 2 % off)."""
    conf = get_conf("fast")
    assert not focal_policy("camera_information", True, True, FLAT, conf).fixed
    assert not focal_policy("camera_information", True, False, TWO_LEVELS, conf).fixed
    assert focal_policy("camera_information", True, False, FLAT, conf).fixed
    fe = focal_slope_error({"focal_fixed": True, "prior": {"source": "camera_information", "known": True}}, 20.0)
    assert fe["stretch_pct"] == pytest.approx(100 * NOMINAL_FOCAL_SIGMA["camera_information"])


def test_a_nominal_exif_focal_is_fixed_only_when_the_stretch_is_not_observable():
    conf = get_conf("fast")
    fixed = focal_policy("exif_sensor_table", False, False, FLAT, conf)
    assert fixed.fixed and "0.4 m" in fixed.reason and "min_height_span_m" in fixed.reason
    assert focal_policy("exif_35mm", False, False, None, conf).fixed          # no GPS heights at all
    assert not focal_policy("exif_sensor_table", False, False, TWO_LEVELS, conf).fixed
    assert not focal_policy("exif_sensor_table", False, True, FLAT, conf).fixed   # markers measure it
    assert not focal_policy("default", False, False, FLAT, conf).fixed          # a guess is only a start
    conf["mapper"]["ba_refine_focal_length"] = False
    assert focal_policy("default", False, False, TWO_LEVELS, conf).fixed
    assert focal_policy("exif_35mm", False, False, FLAT, conf).to_json_dict()["focal_fixed"] is True


def test_focal_term_of_the_slope_error_at_the_climb_limit():
    nominal = {"focal_fixed": True, "prior": {"source": "exif_sensor_table", "known": False}}
    fe = focal_slope_error(nominal, 20.0)
    k = NOMINAL_FOCAL_SIGMA["exif_sensor_table"]
    assert fe["stretch_pct"] == pytest.approx(100 * k)
    assert fe["slope_error_deg"] == pytest.approx(math.degrees(math.atan((1 + k) * math.tan(math.radians(20)))) - 20)
    assert 0.3 < fe["slope_error_deg"] < 0.6
    calib = {"focal_fixed": True, "prior": {"source": "camera_file", "known": True}}
    assert focal_slope_error(calib, 20.0)["slope_error_deg"] == 0.0
    moved = {"focal_fixed": False, "focal_change_pct": 28.5, "prior": {"source": "default", "known": False}}
    fe = focal_slope_error(moved, 20.0)
    assert fe["slope_error_deg"] is None and "unknown" in fe["note"] and "+28.5 %" in fe["note"]
    measured = focal_slope_error(moved, 20.0, {"k_std_correlated": 0.01})
    assert measured["stretch_pct"] == pytest.approx(1.0)
