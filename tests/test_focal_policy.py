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
SIDE_FACES, TOP_ONLY = 0.4, 0.01
"""Stretch leverage of a layout with side-face markers, and of top markers in one plane (metres)."""


@pytest.mark.parametrize("source", ["camera_file", "calibration", "xmp"])
def test_a_calibration_is_held_fixed_by_default(source):
    conf = get_conf("fast")
    assert conf["camera"]["refine_known"] is False
    p = focal_policy(source, True, None, TWO_LEVELS, conf)
    assert p.fixed and source in p.reason
    conf["camera"]["refine_known"] = True
    assert not focal_policy(source, True, None, TWO_LEVELS, conf).fixed


def test_camera_information_is_a_nominal_lens_value_not_a_calibration():
    """MAVLink CAMERA_INFORMATION gives the marked focal length and sensor size: refined where side-face
    markers check the vertical scale (the simulated paper camera reports its focal 2 % off), kept where
    only top markers in one plane are on the machine."""
    conf = get_conf("fast")
    assert not focal_policy("camera_information", True, SIDE_FACES, FLAT, conf).fixed
    kept = focal_policy("camera_information", True, TOP_ONLY, FLAT, conf)
    assert kept.fixed and "one plane" in kept.reason
    assert focal_policy("camera_information", True, None, FLAT, conf).fixed
    fe = focal_slope_error({"focal_fixed": True, "prior": {"source": "camera_information", "known": True}}, 20.0)
    assert fe["stretch_pct"] == pytest.approx(100 * NOMINAL_FOCAL_SIGMA["camera_information"])


def test_two_flying_heights_check_the_focal_only_when_the_heights_are_finer_than_the_nominal_value():
    """Consumer GNSS heights (2 m) over 15 m of span know the stretch to ±19 %: far coarser than a nominal
    focal's ±2.5 %, so refining would let bundle adjustment trade the focal for a stretch unchecked (the
    demo site: +2.1 % from an exact nominal, its mounds 3.6 % too big). Better heights do check it."""
    conf = get_conf("fast")
    kept = focal_policy("exif_sensor_table", False, None, TWO_LEVELS, conf)
    assert kept.fixed and "±19 %" in kept.reason and "±2.5 %" in kept.reason
    conf["gravity_stretch"]["prior_vertical_sigma_m"] = 0.1   # a barometer, say: ±0.9 % over 15 m
    refined = focal_policy("exif_sensor_table", False, None, TWO_LEVELS, conf)
    assert not refined.fixed and "±0.9 %" in refined.reason


def test_a_nominal_exif_focal_is_fixed_only_when_the_stretch_is_not_observable():
    conf = get_conf("fast")
    fixed = focal_policy("exif_sensor_table", False, None, FLAT, conf)
    assert fixed.fixed and "0.4 m" in fixed.reason and "min_height_span_m" in fixed.reason
    assert focal_policy("exif_35mm", False, None, None, conf).fixed          # no GPS heights at all
    assert not focal_policy("exif_sensor_table", False, SIDE_FACES, FLAT, conf).fixed   # markers measure it
    assert not focal_policy("default", False, None, FLAT, conf).fixed          # a guess is only a start
    conf["mapper"]["ba_refine_focal_length"] = False
    assert focal_policy("default", False, None, TWO_LEVELS, conf).fixed
    assert focal_policy("exif_35mm", False, None, FLAT, conf).to_json_dict()["focal_fixed"] is True


def test_the_layouts_leverage_tells_side_faces_from_top_markers():
    from slopemap.pipeline.focal import layout_stretch_leverage_m
    from slopemap.pipeline.markers_layout import parse_marker_layout

    top = 'dictionary = "DICT_4X4_50"\n' + "\n".join(f"[[markers]]\nid = {i}\ncorners = {c}" for i, c in enumerate([
        [[1.25, 1.0, 1.6], [1.25, 0.5, 1.6], [0.75, 0.5, 1.6], [0.75, 1.0, 1.6]],
        [[-0.75, -1.0, 1.6], [-1.25, -1.0, 1.6], [-1.25, -0.5, 1.6], [-0.75, -0.5, 1.6]]]))
    side = "\n[[markers]]\nid = 7\ncorners = [[1.7, -0.25, 1.13], [1.7, 0.25, 1.13], [1.7, 0.25, 0.63], [1.7, -0.25, 0.63]]"
    assert layout_stretch_leverage_m(parse_marker_layout(top)) < 0.01
    assert layout_stretch_leverage_m(parse_marker_layout(top + side)) > 0.2
    assert layout_stretch_leverage_m(None) is None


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
