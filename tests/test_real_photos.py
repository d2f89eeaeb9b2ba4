"""Real drone photos: the brighton-beach folder (18 DJI FC300S photos) mapped through the real CLI.

No camera file and no markers: the focal length comes from the photos' EXIF (3.61 mm lens, 6.17 mm
sensor → 2,340 px), the map is scaled and levelled from their GPS and barometric heights, and the
report says it is degraded. One SfM of 18 photos (about 15 s on a quiet machine, 40 s on two busy
cores). The folder lives beside the clone (``shared/data``) and is never copied into the project;
the tests skip where it is absent.
"""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from harness.shared_data import shared_file

pytestmark = [pytest.mark.slow, pytest.mark.timeout(400)]


BRIGHTON = shared_file("brighton-beach")
needs_brighton = pytest.mark.skipif(BRIGHTON is None or not BRIGHTON.is_dir(),
                                    reason="shared/data/brighton-beach is not beside the clone")

FC300S_FOCAL_PX = 3.61 / 6.17 * 4000
GPS_HORIZONTAL_M = 1.5
"""DJI's stated hover accuracy of the Phantom 3 with GPS: ±1.5 m horizontally, ±0.5 m vertically."""
GPS_VERTICAL_M = 0.5


@pytest.fixture(scope="module")
def brighton(tmp_path_factory):
    out = tmp_path_factory.mktemp("brighton") / "out"
    r = subprocess.run([sys.executable, "-m", "slopemap.daemon.cli", "process", "--images", str(BRIGHTON),
                        "--site", "Brighton beach", "--out", str(out)], capture_output=True, text=True, timeout=380)
    return r, out


@needs_brighton
def test_brighton_maps_without_camera_file_or_markers(brighton):
    r, out = brighton
    assert r.returncode == 0, r.stderr[-2000:] + r.stdout[-2000:]
    assert "Traceback" not in r.stderr
    rep = json.loads((out / "report.json").read_text())
    assert rep["status"] == "degraded"
    assert [d["code"] for d in rep["degraded"]] == ["no_markers"]
    assert "not marker-corrected" in rep["degraded"][0]["reason"]
    assert rep["sfm"]["registered"] >= 17 and rep["sfm"]["images"] == 18
    cam = rep["input"]["camera"]
    assert cam["source"] == "exif_sensor_table"
    assert cam["params"][0] == pytest.approx(FC300S_FOCAL_PX, abs=1.0) == pytest.approx(2340, abs=1)
    assert rep["correction"]["method"] == "gps"
    for f in ("dem.npz", "dem.tif", "cloud.ply", "map.png", "slope.png", "report.html"):
        assert (out / f).exists(), f
    assert rep["georeference"] is not None
    html = (out / "report.html").read_text()
    assert "exif_sensor_table" in html and "no_markers" in html
    assert r.stdout.startswith("degraded:")
    # One flying height and no markers: the nominal EXIF focal is held (BA moved it +28 % when free), and
    # the stated slope error includes the nominal focal's stretch at the climb limit.
    assert rep["sfm"]["camera"]["focal_fixed"] is True and rep["sfm"]["camera"]["focal_change_pct"] == 0.0
    deg = rep["degraded"][0]
    assert deg["focal_slope_error_deg"] > 0.3 and deg["expected_slope_error_deg"] > deg["expected_level_error_deg"]
    # {W}'s zero at the take-off point (DJI RelativeAltitude), not the photos' mean height: the beach near 0
    # in dem.npz; the GeoTIFF's heights above mean sea level through the take-off point's GPS altitude
    # (median of EXIF GPSAltitude − RelativeAltitude: 158.5 m, while Lake Superior lies at 183 m: the
    # Phantom 3's GPS altitude is tens of metres off, which "(GPS, EGM96 assumed)" leaves to the reader).
    assert "take-off" in rep["frames"]["W"]
    assert rep["products"]["dem"]["bands"][0].startswith("height above mean sea level (GPS, EGM96 assumed)")
    assert 100 < rep["georeference"]["takeoff_height_m"] < 300
    with np.load(out / "dem.npz") as z:
        assert abs(float(np.nanmedian(z["heights"]))) < 10.0


@needs_brighton
def test_brighton_camera_centres_agree_with_gps_within_its_noise(brighton):
    """The corrected model's camera centres against the photos' GPS/baro positions, in metres."""
    import pycolmap

    from slopemap.pipeline.source import from_image_folder

    _, out = brighton
    rep = json.loads((out / "report.json").read_text())
    sc = rep["scale"]
    assert sc["outlier_images"] == []
    assert sc["rms_horizontal_m"] < GPS_HORIZONTAL_M and sc["rms_vertical_m"] < 1.5 * GPS_VERTICAL_M, sc
    # The same figures from the written model (in {W}) and the photos themselves, not the report.
    flight = from_image_folder(BRIGHTON)
    ok, pos = flight.local_positions(vertical="datum")
    prior = {im.name: p for im, p in zip([im for im, g in zip(flight.images, ok) if g], pos)}
    rec = pycolmap.Reconstruction(str(out / "model"))
    d = np.array([rec.image(i).projection_center() - prior[rec.image(i).name] for i in rec.reg_image_ids()])
    assert len(d) >= 17
    assert np.sqrt((d[:, :2] ** 2).sum(axis=1).mean()) == pytest.approx(sc["rms_horizontal_m"], abs=0.01)
    assert np.abs(d[:, :2]).max() < 2 * GPS_HORIZONTAL_M and np.abs(d[:, 2]).max() < 3 * GPS_VERTICAL_M
    assert sc["expected_scale_error_pct"] < 2.0 and sc["expected_slope_error_deg"] < 1.0


@needs_brighton
def test_a_camera_file_is_held_fixed_in_bundle_adjustment(tmp_path):
    """A calibration given with --camera stays as given (it moved +28.5 % when BA refined it)."""
    cam = tmp_path / "cam.json"
    cam.write_text(json.dumps({"model": "OPENCV", "width": 4000, "height": 2250, "focal_px": 2340}))
    out = tmp_path / "out"
    r = subprocess.run([sys.executable, "-m", "slopemap.daemon.cli", "process", "--images", str(BRIGHTON),
                        "--camera", str(cam), "--out", str(out)], capture_output=True, text=True, timeout=380)
    assert r.returncode == 0, r.stderr[-2000:]
    rep = json.loads((out / "report.json").read_text())
    assert rep["input"]["camera"]["known"] is True
    assert rep["sfm"]["camera"]["focal_fixed"] is True
    assert rep["sfm"]["camera"]["focal_px"] == pytest.approx(2340.0, abs=0.01)
    deg = rep["degraded"][0]
    assert "give --camera" not in deg["reason"] and deg["focal_slope_error_deg"] == 0.0


@needs_brighton
def test_brighton_dem_is_measured_over_90_percent_of_the_common_footprint(brighton):
    """The 12-megapixel survey's DEM: measured (not interpolated) over ≥ 90 % of the footprint cells.

    The figures come from the report; the per-cell confidence band in dem.npz must say the same, so
    the check does not rest on the report's own arithmetic.
    """
    _, out = brighton
    rep = json.loads((out / "report.json").read_text())
    cov = rep["terrain"]["coverage"]
    assert cov["footprint_cells"] > 50_000
    assert cov["measured_fraction"] >= 0.90, cov
    assert cov["interpolated_fraction"] < 0.10, cov
    assert rep["terrain"]["dense"]["pairs"] > 0
    with np.load(out / "dem.npz") as z:
        conf = z["confidence"]
    assert ((conf >= 2).sum()) >= 0.90 * cov["footprint_cells"]
    assert (conf == 3).sum() > 10 * (conf == 2).sum()      # the dense step, not SfM points, fills the map


@needs_brighton
def test_brighton_page_names_site_and_camera_clock_time_in_plain_words(brighton):
    """The real folder run's page: the site given, the photos' EXIF time (a camera clock of unknown zone,
    said so), and none of the pipeline's terms in its visible part."""
    from harness.chromium import JARGON, visible_text

    r, out = brighton
    assert r.returncode == 0, r.stderr[-2000:]
    rep = json.loads((out / "report.json").read_text())
    t = rep["input"]["time"]
    assert rep["input"]["site"]["name"] == "Brighton beach"
    assert t["zone_known"] is False and "DateTimeOriginal" in t["source"]
    assert (t["end_ns"] - t["start_ns"]) / 1e9 < 3600          # 18 photos of one flight
    text = visible_text((out / "report.html").read_text())
    assert "2016-06-23" in text and "by the camera's clock, time zone not recorded" in text
    assert [w for w in JARGON if w in text] == [] and "machine's markers" not in text
    assert "Map north against the GPS track" not in text and "North from the drone's GPS" in text
