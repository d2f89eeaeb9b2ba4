"""report.html as a site engineer opens it: rendered in headless Chromium with the network unusable.

Built from a report.json-like dict and small pictures (no SfM): the e2e test renders the tiny site's
real page the same way (tests/test_pipeline_e2e.py). Every host Chromium would reach is mapped to a
listener on 127.0.0.1 that notes the host asked for (harness/chromium.py), so a page that loads anything from elsewhere
fails here.
"""

from __future__ import annotations

import io

import numpy as np
import pytest
from PIL import Image

from harness.chromium import JARGON, render, site_page_problems, visible_text
from slopemap.pipeline.report import PipelineReport, write_report

pytestmark = pytest.mark.slow


def _png(rgb) -> bytes:
    img = np.zeros((69, 76, 3), np.uint8)
    img[:] = rgb
    img[10:30, 20:50] = (229, 57, 53)
    buf = io.BytesIO()
    Image.fromarray(img).resize((760, 690), Image.NEAREST).save(buf, format="PNG")
    return buf.getvalue()


def _report(north: bool = True) -> dict:
    dem = {"file": "dem.tif", "cell_m": 0.25, "rows": 69, "cols": 76, "x_max": 8.25, "y_max": 10.0, "frame": "W",
           "geotiff": north, "bands": ["height above the machine origin [m] (NaN: no data)"]}
    if north:
        dem["crs"] = "EPSG:4326"
    return {
        "schema_version": 1, "status": "ok", "degraded": [], "flight_id": "f-20261216",
        "input": {"site": {"name": "North quarry", "description": "bench 3"}, "skipped_images": [],
                  "time": {"start_ns": 1_797_000_000_000_000_000, "end_ns": 1_797_000_600_000_000_000,
                           "source": "the flight record"}, "camera": {"params": [426.9], "source": "camera_information"}},
        "warnings": ["yaw from the magnetometer (AHRS): {W} x is magnetic north; steel nearby bias it"],
        "attitude": {"roll_deg": -5.2, "pitch_deg": -4.7, "yaw_deg": 30.0, "roll_std_deg": 0.0074,
                     "pitch_std_deg": 0.0073, "yaw_std_deg": 2.0, "yaw_reference": "north" if north else "heading",
                     "source": "imu", "stationary_s": 54.75, "samples": 5475, "moved": False},
        "frames": {"W": "z up against gravity; x " + ("north" if north else "the machine's heading (yaw given/unknown)")},
        "sfm": {"registered": 16, "images": 16, "points": 6712, "mean_reproj_px": 0.16, "pairs": 109,
                "pairing": "gps_footprints"},
        "scale": {"scale": 1.598, "rms_m": 0.0037, "rms_horizontal_m": 0.0023, "rms_vertical_m": 0.0028,
                  "inlier_markers": [0, 1, 2, 3], "outlier_markers": [], "marker_residual_m": {"0": 0.0087},
                  "one_pair_scale": {"markers": [0, 2], "scale": 1.5976, "vs_sim3_pct": -0.037}},
        "correction": {"method": "markers"},
        "terrain": {"cell_m": 0.25, "rows": 69, "cols": 76, "climb_limit_deg": 20.0, "slope_window_m": 1.75,
                    "coverage": {"footprint_cells": 4719, "measured_fraction": 0.84, "interpolated_fraction": 0.08},
                    "slope_statistics": {"cells": 3972, "mean_deg": 7.4, "p95_deg": 15.0, "max_deg": 24.2,
                                         "climb_limit_deg": 20.0, "fraction_over_limit": 0.005}},
        "traversability_legend": "green: below 15.0°, orange: up to the climb limit 20.0°, red: steeper, grey: no data",
        "georeference": ({"lat_deg": 51.5, "lon_deg": -0.12, "dx_m": 0.0, "dy_m": 0.0, "earth_radius_m": 6371000.0,
                          "heading_vs_gps_deg": 0.66, "gps_residual_rms_m": 0.27} if north else None),
        "products": {"dem": dem, "cloud": "cloud.ply", "model": "model/"},
    }


def _write(tmp_path, north: bool = True):
    out = tmp_path / "out"
    (out / "model").mkdir(parents=True)
    (out / "model" / "points3D.bin").write_bytes(b"\0" * 5000)
    (out / "dem.tif").write_bytes(b"\0" * 42_576)
    (out / "cloud.ply").write_bytes(b"\0" * 293_510)
    pics = {"slope": _png((139, 195, 74)), "traversability": _png((76, 175, 80)), "map": _png((120, 100, 80))}
    write_report(out, PipelineReport.from_json_dict(_report(north)), pics)
    return out / "report.html"


def test_the_page_has_what_a_site_engineer_needs_and_loads_nothing_from_outside(tmp_path):
    page = _write(tmp_path)
    shown = render(page, tmp_path)
    print(f"screenshot: {shown.screenshot}")
    assert site_page_problems(shown.dom, site="North quarry") == []
    assert shown.hosts == set(), f"the page tried to load from {shown.hosts}"
    text = visible_text(shown.dom)
    # London in December: local time is UTC; the time zone is named.
    assert "Europe/London" in text and "51.5" in text and "0.12" in text and "W (map centre" in text
    assert "3.7 mm" in text and "0.27 m" in text and "±0.007°" in text and "magnetic north" in text
    assert "the map's north is magnetic north" in text            # the warning, in plain words
    assert "41.6 kB" in text and "286.6 kB" in text and "4.9 kB in 1 files" in text
    # The screenshot shows the pictures (the inline PNGs rendered with no network): their red patch is there.
    img = np.asarray(Image.open(shown.screenshot).convert("RGB"))
    assert (np.abs(img.astype(int) - (229, 57, 53)).sum(axis=2) < 10).sum() > 1000
    # The precise terms are kept, closed, for whoever needs them.
    assert "Sim3" in shown.dom.split("<details", 1)[1] and "gps_footprints" in shown.dom.split("<details", 1)[1]


def test_a_map_not_turned_to_north_has_no_north_arrow_and_says_so(tmp_path):
    page = _write(tmp_path, north=False)
    shown = render(page, tmp_path)
    print(f"screenshot: {shown.screenshot}")
    problems = site_page_problems(shown.dom, site="North quarry")
    assert "no north arrow" in problems and "no CRS" in problems and "no location" in problems
    assert 'class="heading-arrow"' in shown.dom
    text = visible_text(shown.dom)
    assert "not turned to north" in text and "m ahead" in text and "m right" in text
    assert "not tied to the Earth" in text and not any(w in text for w in JARGON)


def test_the_connection_counter_sees_a_page_that_loads_from_outside(tmp_path):
    """The check above could pass by not seeing anything: a page with an outside image is caught."""
    page = tmp_path / "outside.html"
    page.write_text("<!doctype html><html><body><img src='http://tiles.example.com/a.png'>"
                    "<img src='https://fonts.example.org/b.png'></body></html>")
    shown = render(page, tmp_path)
    assert {"tiles.example.com", "fonts.example.org"} <= shown.hosts
    assert any("loads from outside: http://tiles.example.com/a.png" in p
               for p in site_page_problems(shown.dom, site="x"))


def _page_text(tmp_path, r: dict, name: str = "out") -> str:
    """The visible text of the page written for `r` (no browser: what `visible_text` keeps)."""
    out = tmp_path / name
    out.mkdir(parents=True, exist_ok=True)
    write_report(out, PipelineReport.from_json_dict(r), {"map": _png((120, 100, 80))})
    return visible_text((out / "report.html").read_text())


def test_the_tilt_row_shows_the_readings_spread_and_the_mean_uncertainty_apart(tmp_path):
    r = _report()
    r["attitude"]["segments"] = [{"samples": 5475, "photos": 16, "duration_s": 54.75, "roll_std_deg": 0.1717,
                                  "pitch_std_deg": 0.1627, "roll_deg": -5.2, "pitch_deg": -4.7}]
    text = _page_text(tmp_path, r)
    row = text.split("Machine tilt sensor", 1)[1].split("Ground measured", 1)[0]
    assert "readings scatter by roll ±0.17°, pitch ±0.16° (standard deviation)" in row
    assert "average is good to roll ±0.007°, pitch ±0.007° (standard error)" in row
    assert "spread roll ±0.007" not in row


def _gps_only_report() -> dict:
    """The shape of a folder run without markers (brighton-beach): scaled, levelled and turned from GPS."""
    r = _report()
    fit = {"rotation_deg": 4e-15, "sigma_deg": 0.2848, "residual_rms_m": 0.594, "inliers": 18, "photos": 18,
           "spread_m": 31.1}
    r.update({
        "status": "degraded", "flight_id": "brighton-beach",
        "degraded": [{"code": "no_markers", "reason": "no marker layout was given: the map is scaled and levelled "
                      "from the photos' GPS (relative altitude), not marker-corrected; expected scale error ~0.38 %, "
                      "slope error ~0.52° at the 20° climb limit (1σ; level ~0.25° from the GPS fit, focal held at "
                      "its nominal EXIF value (exif_sensor_table, assumed within ±2.5 %): heights ±2.5 %, ±0.46° at "
                      "the 20° climb limit)", "expected_slope_error_deg": 0.523}],
        "warnings": ["camera from the photos (exif_sensor_table): EXIF FocalLength 3.61 mm on a 6.17 mm wide sensor "
                     "(DJI FC300S): 2340 px; a nominal value (sfm.camera.focal_fixed says whether bundle adjustment "
                     "refined it)",
                     "no marker layout (--markers): the map is scaled and levelled from the photos' GPS only"],
        "input": {"site": {"name": "Brighton beach", "description": ""}, "skipped_images": [], "markers": None,
                  "time": {"start_ns": 1466699519000000000, "end_ns": 1466700053000000000, "zone_known": False,
                           "source": "the photos' EXIF DateTimeOriginal (no time zone)"}},
        "attitude": {"roll_deg": 0.0, "pitch_deg": 0.0, "yaw_deg": 0.0, "source": "none", "yaw_reference": "north",
                     "north_source": "true north (GPS)", "north_sigma_deg": 0.2848, "gps_heading_fit": fit},
        "scale": {"method": "gps", "scale": 8.62, "rms_m": 0.69, "rms_horizontal_m": 0.594, "rms_vertical_m": 0.359,
                  "expected_scale_error_pct": 0.379, "expected_slope_error_deg": 0.251, "inlier_images": ["a"] * 18},
        "correction": {"method": "gps"},
        "georeference": {"origin_lat_deg": 46.84265, "origin_lon_deg": -91.99401, "origin_height_m": -0.157,
                         "vertical_reference": "relative to the take-off point", "north": "true north (GPS)",
                         "north_sigma_deg": 0.2848, "heading_vs_gps_deg": 1.76e-14, "gps_residual_rms_m": 0.64},
    })
    r["products"]["dem"]["crs"] = "EPSG:32615"
    return r


def test_a_gps_north_shows_the_fit_accuracy_not_a_zero_by_construction(tmp_path):
    text = _page_text(tmp_path, _gps_only_report())
    assert "Map north against the GPS track" not in text and "+0.00°" not in text
    row = text.split("North from the drone's GPS", 1)[1][:400]
    assert "±0.28°" in row and "18 photos" in row and "0.59 m" in row and "31 m" in row
    # The expected slope error is the whole one (GPS level and the nominal focal length), as the status says.
    assert "lengths ±0.38 %, slopes ±0.52°" in text


def test_the_real_flight_page_speaks_plain_words_and_draws_no_machine_key_without_a_machine(tmp_path):
    text = _page_text(tmp_path, _gps_only_report())
    assert [w for w in JARGON if w in text] == []
    assert "machine's markers" not in text
    # The camera clock without a zone is said to be one; the site's zone is named as a guess.
    when = text.split("Flight date and time", 1)[1][:300]
    assert "2016-06-23 16:31–16:40 by the camera's clock, time zone not recorded" in when
    assert "set to the site's local time, America/Chicago: 21:31–21:40 UTC" in when


def test_the_compass_warning_says_the_map_did_not_use_it_when_north_came_from_gps(tmp_path):
    r = _gps_only_report()
    r["warnings"] = ["yaw from the magnetometer (AHRS), against magnetic north; steel and motors nearby bias it by "
                     "degrees (slope and scale do not depend on it)"]
    text = _page_text(tmp_path, r)
    assert "The map's north came from the drone's GPS, not from the compass" in text


def test_the_gps_only_page_in_chromium(tmp_path):
    out = tmp_path / "out"
    (out / "model").mkdir(parents=True)
    (out / "dem.tif").write_bytes(b"\0" * 42_576)
    (out / "cloud.ply").write_bytes(b"\0" * 293_510)
    pics = {"slope": _png((139, 195, 74)), "traversability": _png((76, 175, 80)), "map": _png((120, 100, 80))}
    write_report(out, PipelineReport.from_json_dict(_gps_only_report()), pics)
    shown = render(out / "report.html", tmp_path)
    print(f"screenshot: {shown.screenshot}")
    assert site_page_problems(shown.dom, site="Brighton beach") == []
    assert shown.hosts == set()
