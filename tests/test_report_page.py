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
