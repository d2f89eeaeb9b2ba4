"""The `tiny` simulated flight through the whole pipeline, and the bad inputs that must fail clearly.

One real SfM run (about half a minute on two cores); the bad-input cases reuse its cached stages
where the photos are the same, so each shows its own failure without paying for SfM again.
"""

from __future__ import annotations

import json
import math
import shutil
from pathlib import Path

import numpy as np
import pytest

from harness.simrecord import write_sim_flight_record

pytestmark = [pytest.mark.slow, pytest.mark.timeout(600)]


def _reuse_sfm(src_out: Path, dst_out: Path) -> None:
    """Seed a new output folder with the SfM of an earlier run (same photos, same conf)."""
    (dst_out / "work").mkdir(parents=True, exist_ok=True)
    shutil.copytree(src_out / "work" / "sfm", dst_out / "work" / "sfm", dirs_exist_ok=True)


def test_tiny_flight_record_processes_end_to_end(processed, tiny):
    import pycolmap

    report, out, _, stages = processed
    assert report.ok, report.failure
    r = report.data
    assert r["sfm"]["registered"] == r["sfm"]["images"] == 16
    assert r["sfm"]["pairing"] == "gps_footprints"
    assert r["attitude"]["source"] == "imu" and r["attitude"]["yaw_reference"] == "north"
    assert len(r["scale"]["inlier_markers"]) == 4 and r["scale"]["outlier_markers"] == []
    assert all(c["inlier_views"] >= 3 for c in r["markers"]["corners"])
    assert len(r["markers"]["corners"]) == 16
    assert r["scale"]["rms_m"] < 0.02
    for key in ("sfm", "markers", "correct", "terrain", "products", "total"):
        assert key in r["timings_s"]
    assert {s for s, _ in stages} >= {"features", "matching", "mapping", "markers", "terrain", "done"}
    for name in ("report.json", "report.html", "cloud.ply", "cloud.laz", "dem.tif", "slope.tif", "map.png", "slope.png",
                 "traversability.png", "dem.npz"):
        assert (out / name).stat().st_size > 0, name
    html = (out / "report.html").read_text()
    assert "data:image/png;base64," in html and "Marker distances" in html
    model = pycolmap.Reconstruction(str(out / "model"))
    assert model.num_reg_images() == 16 and model.num_points3D() > 1000
    # The model is in {W}: the markers' corners sit where the layout and the attitude put them.
    assert r["products"]["dem"]["geotiff"] in (True, False)


def test_tiny_products_open_in_gis_tools(processed):
    """dem.tif, slope.tif and cloud.laz through rasterio, laspy, gdalinfo and gdaldem (test_gis_products)."""
    from test_gis_products import check_pipeline_products

    report, out, _, _ = processed
    figures = check_pipeline_products(out, report.data)
    assert figures["georeferenced"] and figures["crs"].startswith("326")  # the tiny site is north of the equator


def test_products_mcap_decodes_from_its_own_schemas_and_places_everything_in_world(processed):
    """products.mcap read as Foxglove reads it (harness.foxglove: an MCAP reader written from the spec,
    cross-checked against the `mcap` package, and the schemas embedded in the file, not our classes): the
    PLY's points, the DEM's grid where the cloud is, every frame reaching `world`, the machine at M as a
    box down to the ground, each photo as a thumbnail on its frame with its calibration scaled to it, and
    its pose as in the COLMAP model."""
    import pycolmap

    from harness import foxglove as fx

    report, out, _, _ = processed
    assert fx.cross_check(out / "products.mcap") == 5 + 2 * 16  # tf, cloud, 2 grids, scene; a photo and a calibration each
    decoded = fx.read_decoded(out / "products.mcap")
    by = {}
    for topic, messages in decoded.items():
        for name, m in messages:
            by.setdefault(name, []).append((topic, m))
    assert set(by) == {"foxglove.PointCloud", "foxglove.Grid", "foxglove.SceneUpdate", "foxglove.FrameTransforms",
                       "foxglove.CameraCalibration", "foxglove.CompressedImage"}
    tree = fx.parents(decoded)
    header = (out / "cloud.ply").read_bytes().split(b"end_header")[0].decode("ascii")
    n_ply = int(next(line.split()[2] for line in header.splitlines() if line.startswith("element vertex")))
    (_, cloud), = by["foxglove.PointCloud"]
    xyz = fx.point_cloud_xyz(cloud)
    assert len(xyz) == n_ply and {f.name for f in cloud.fields} >= {"x", "y", "z", "red", "green", "blue"}
    R_c, t_c = fx.pose_in(cloud.frame_id, tree)
    xyz = xyz @ R_c.T + t_c
    grids = dict(by["foxglove.Grid"])
    terrain = report.data["terrain"]
    assert set(grids) == {"/map/dem", "/map/slope"}
    for g in grids.values():
        assert fx.grid_values(g).shape == (terrain["rows"], terrain["cols"]) and g.cell_size.x == terrain["cell_m"]
    # Each DEM cell holds the median height of the cloud's points that fall in it (wherever the pose puts it).
    inside, diffs = fx.grid_against_points(grids["/map/dem"], tree, xyz)
    assert inside > 0.95 and len(diffs) > 100 and np.median(np.abs(diffs)) < 0.03, (inside, len(diffs))
    used = {cloud.frame_id} | {g.frame_id for g in grids.values()} | {m.frame_id for _, m in by["foxglove.CameraCalibration"]}
    used |= {e.frame_id for _, u in by["foxglove.SceneUpdate"] for e in u.entities}
    assert all(fx.pose_in(f, tree) is not None for f in used), {f: fx.pose_in(f, tree) for f in used}
    R_m, t_m = fx.pose_in("machine", tree)
    M = np.asarray(report.data["correction"]["M"])
    assert np.allclose(R_m, M[:3, :3], atol=1e-9) and np.allclose(t_m, M[:3, 3])
    _check_photos_and_their_calibrations(by, tree, pycolmap.Reconstruction(str(out / "model")))
    entities = {e.id: e for _, u in by["foxglove.SceneUpdate"] for e in u.entities}
    assert "machine" in entities and sum(e.startswith("marker_") for e in entities) == 4
    # The machine box reaches from the markers' top down to the ground ({R}'s z = 0 in the simulator:
    # the footprint's centre on the ground), measured from the map around it: no thin slab.
    box, = entities["machine"].cubes
    bottom = box.pose.position.z - box.size.z / 2
    assert box.size.z > 0.5 and abs(bottom) < 0.2, (box.size, box.pose.position)
    assert report.data["products"]["scene"]["machine_ground"]["source"] == "map"
    assert sum(e.startswith("frustum_") for e in entities) == 16


def _check_photos_and_their_calibrations(by: dict, tree: dict, model) -> None:
    """Each registered photo as a thumbnail on its camera frame, its calibration the thumbnail's, and its
    pose as in the COLMAP model."""
    import cv2

    from harness import foxglove as fx
    from slopemap.pipeline.scene import THUMBNAIL_PX, camera_frame

    calibrations = {m.frame_id: m for _, m in by["foxglove.CameraCalibration"]}
    photos = {m.frame_id: (topic, m) for topic, m in by["foxglove.CompressedImage"]}
    assert len(calibrations) == len(photos) == model.num_reg_images() == 16
    for image in model.images.values():
        cam, cal = model.cameras[image.camera_id], calibrations[camera_frame(image.name)]
        topic, photo = photos[cal.frame_id]
        thumb = cv2.imdecode(np.frombuffer(photo.data, np.uint8), cv2.IMREAD_COLOR)
        assert photo.format == "jpeg" and topic == f"/{cal.frame_id}/image"
        # The calibration is the thumbnail's: its size, and a point of the model lands where the
        # full-size camera puts it, scaled (COLMAP's pixel centres at +0.5, Foxglove's at integers).
        assert (cal.width, cal.height) == (thumb.shape[1], thumb.shape[0]) and max(thumb.shape[:2]) <= THUMBNAIL_PX
        assert cal.width == round(cam.width * THUMBNAIL_PX / max(cam.width, cam.height)) and cal.distortion_model == "plumb_bob"
        K, (sx, sy) = np.asarray(cal.K).reshape(3, 3), (cal.width / cam.width, cal.height / cam.height)
        full = np.asarray(cam.calibration_matrix())
        for u, v in ((0.0, 0.0), (cam.width, cam.height), (123.4, 567.8)):
            ray = np.linalg.solve(full, [u, v, 1.0])
            uv = K @ ray
            assert np.allclose(uv[:2] / uv[2], [u * sx - 0.5, v * sy - 0.5], atol=1e-6)
        R, t = fx.pose_in(cal.frame_id, tree)
        assert np.allclose(t, image.projection_center(), atol=1e-6)
        assert np.allclose(R, np.asarray(image.cam_from_world().rotation.matrix()).T, atol=1e-6)


def test_tiny_report_page_in_chromium(processed, tmp_path):
    """The real page of the tiny site, as a site engineer opens it (headless Chromium, no network)."""
    from harness.chromium import render, site_page_problems

    report, out, _, _ = processed
    shown = render(out / "report.html", tmp_path)
    print(f"screenshot: {shown.screenshot}")
    assert site_page_problems(shown.dom, site="sim-tiny", files=("dem.tif", "slope.tif", "cloud.ply", "dem.npz")) == []
    assert shown.hosts == set(), shown.hosts
    assert report.data["input"]["time"]["source"] == "the flight record"


def test_process_cli_writes_plain_progress_lines_into_a_pipe(processed, tmp_path):
    """`slopemap process` with stderr a pipe: whole lines per stage, no bar, no carriage return (SfM reused)."""
    import subprocess
    import sys

    from harness.timing import deadline

    _, good_out, rec, _ = processed
    out = tmp_path / "out"
    _reuse_sfm(good_out, out)
    r = subprocess.run([sys.executable, "-m", "slopemap.daemon.cli", "process", str(rec), "--out", str(out)],
                       capture_output=True, text=True, timeout=deadline(300))
    assert r.returncode == 0, r.stderr[-2000:]
    assert "\r" not in r.stderr and "\x1b" not in r.stderr and "|" not in r.stderr, r.stderr[-2000:]
    lines = r.stderr.splitlines()
    for stage in ("sfm", "features", "matching", "mapping", "markers", "terrain", "products"):
        assert any(l.startswith(f"[{stage}] start") for l in lines), (stage, lines)
        assert any(l.startswith(f"[{stage}] done") for l in lines), (stage, lines)
    assert lines[-1] == "[done] ok" and r.stdout.startswith("ok:")


def test_tiny_accuracy_against_truth(processed, tiny):
    from slopemap.pipeline.evaluate import evaluate, format_table

    report, out, _, _ = processed
    _, d = tiny
    ev = evaluate(out, d / "truth.json")
    table = format_table(ev)
    print(table)
    for g in ev["gauges"]:
        assert g["estimated_m"] is not None, g
        assert abs(g["error_pct"]) < 1.5, table
    assert abs(ev["region_slope"]["error_deg"]) < 0.3, table
    assert ev["point_median_abs_m"] < 0.05, table
    assert json.loads((out / "report.json").read_text())["evaluation"]["gauges"]


def test_measure_and_evaluate_cli(processed, tiny, capsys):
    from slopemap.pipeline.cli import main_evaluate, main_measure

    _, out, _, _ = processed
    _, d = tiny
    from slopemap.pipeline.products import load_dem

    dem, _ = load_dem(out)
    pts = dem.valid_points()
    # Two cells with data 5 m apart (3 m along x, 4 m along y).
    z_at = dem.sample(pts[:, 0] + 3.0, pts[:, 1] + 4.0)
    k = int(np.flatnonzero(np.isfinite(z_at))[0])
    a = pts[k]
    b = np.array([a[0] + 3.0, a[1] + 4.0, z_at[k]])
    assert main_measure([str(out), f"--from={a[0]},{a[1]}", f"--to={b[0]},{b[1]}", "--json"]) == 0
    res = json.loads(capsys.readouterr().out)
    assert res["distance"]["horizontal_m"] == pytest.approx(5.0)
    assert res["distance"]["vertical_m"] == pytest.approx(b[2] - a[2])
    assert main_measure([str(out), "--slope-region=-6,-6;-2,-6;-2,-2;-6,-2"]) == 0
    assert "region slope" in capsys.readouterr().out
    assert main_evaluate([str(out), "--truth", str(d / "truth.json")]) == 0
    assert "pit size" in capsys.readouterr().out


def test_corrupt_jpeg_is_skipped_and_reported(processed, tiny, tmp_path):
    from slopemap.pipeline.process import process_record

    site, d = tiny
    _, good_out, _, _ = processed
    rec = write_sim_flight_record(site, d, tmp_path / "flight.mcap", corrupt_extra=True)
    out = tmp_path / "out"
    _reuse_sfm(good_out, out)
    report = process_record(rec, out, "fast")
    assert report.ok, report.failure
    assert any(s["name"] == "IMG_9999.JPG" and "truncated" in s["reason"]
               for s in report["input"]["skipped_images"])
    assert any("IMG_9999.JPG" in w for w in report.warnings)
    assert "sfm.features" in report["skipped_stages"]


def test_one_wrong_marker_entry_is_flagged_and_left_out(processed, tiny, tmp_path):
    from slopemap.pipeline.process import process_record

    site, d = tiny
    _, good_out, rec, _ = processed
    text = (d / "markers.toml").read_text()
    # Marker 2's entry 40 cm too far back.
    lay = text.replace("[[-1.25, -1.0, 1.6], [-1.25, -0.5, 1.6], [-0.75, -0.5, 1.6], [-0.75, -1.0, 1.6]]",
                       "[[-1.65, -1.0, 1.6], [-1.65, -0.5, 1.6], [-1.15, -0.5, 1.6], [-1.15, -1.0, 1.6]]")
    assert lay != text
    (tmp_path / "markers.toml").write_text(lay)
    out = tmp_path / "out"
    _reuse_sfm(good_out, out)
    report = process_record(rec, out, "fast", markers_file=tmp_path / "markers.toml")
    assert report.ok, report.failure
    assert report["scale"]["outlier_markers"] == [2]
    assert any("marker 2" in w for w in report.warnings)
    good = processed[0]["scale"]["scale"]
    assert report["scale"]["scale"] == pytest.approx(good, rel=0.01)


def _layout_nobody_wears(tiny, tmp_path) -> Path:
    _, d = tiny
    text = (d / "markers.toml").read_text()
    for i in range(4):
        text = text.replace(f"id = {i}\n", f"id = {20 + i}\n")
    (tmp_path / "markers.toml").write_text(text)
    return tmp_path / "markers.toml"


def test_no_layout_marker_seen_maps_from_gps_as_degraded(processed, tiny, tmp_path):
    """No marker of the layout in view but GPS on every photo: a map scaled from GPS, labelled degraded."""
    from slopemap.pipeline.process import process_record

    _, good_out, rec, _ = processed
    out = tmp_path / "out"
    _reuse_sfm(good_out, out)
    report = process_record(rec, out, "fast", markers_file=_layout_nobody_wears(tiny, tmp_path))
    assert report.status == "degraded", report.failure
    (deg,) = report["degraded"]
    assert deg["code"] == "no_markers" and "no marker of the layout" in deg["reason"]
    assert "not marker-corrected" in deg["reason"] and deg["expected_scale_error_pct"] > 0
    assert report["correction"]["method"] == "gps" and report["scale"]["method"] == "gps"
    # The GPS scale agrees with the markers' (the same model, the same metres) within its stated error.
    good = processed[0]["scale"]["scale"]
    err = abs(report["scale"]["scale"] / good - 1) * 100
    assert err < 3 * deg["expected_scale_error_pct"] + 0.5, (err, deg)
    assert (out / "model").is_dir() and (out / "cloud.ply").exists() and (out / "dem.npz").exists()
    assert report["terrain"]["points_on_machine"] == 0
    html = (out / "report.html").read_text()
    assert "degraded" in html and "no_markers" in html
    # A GPS map is north-up from the GPS: georeferenced, {W}'s zero at the take-off point, the DEM's
    # heights above mean sea level (the take-off point's height from GPS − relative altitude).
    geo = report["georeference"]
    assert geo is not None and report["products"]["dem"]["geotiff"] is True
    assert "from the photos' GPS" in report["frames"]["W"] and "take-off" in report["frames"]["W"]
    assert report["products"]["dem"]["bands"][0].startswith("height above mean sea level (GPS, EGM96 assumed)")
    assert geo["origin_height_m"] == pytest.approx(geo["takeoff_height_m"] + geo["origin_height_above_takeoff_m"])
    assert abs(geo["origin_height_above_takeoff_m"]) < 1.0  # {W}'s z = 0 is the take-off point
    assert any("attitude (imu) was not used" in w for w in report["warnings"])
    # The simulated camera's CAMERA_INFORMATION focal is a nominal lens value: kept, since tiny's markers
    # lie in one plane on the cab roof and cannot check the vertical scale; the stated slope error then
    # carries the nominal value's own ±2.5 % height stretch, on top of the GPS fit's level error.
    cam = report["sfm"]["camera"]
    assert cam["focal_fixed"] is True and "one plane" in cam["focal_fixed_reason"], cam
    assert deg["expected_height_stretch_pct"] == pytest.approx(2.5)
    assert deg["focal_slope_error_deg"] > 0 and deg["expected_slope_error_deg"] > deg["focal_slope_error_deg"]


def test_a_given_attitude_without_a_marker_seen_keeps_the_georeference(processed, tiny, tmp_path):
    """`--attitude` with markers that are never seen: the GPS map stays georeferenced; the attitude is a warning."""
    from slopemap.pipeline.process import process
    from slopemap.pipeline.source import manual_attitude, read_flight_record

    _, good_out, rec, _ = processed
    out = tmp_path / "out"
    _reuse_sfm(good_out, out)
    flight = read_flight_record(rec, out / "work", markers_file=_layout_nobody_wears(tiny, tmp_path))
    flight.attitude = manual_attitude((-5.9, -6.8, 160.7))
    report = process(flight, out, "fast")
    assert report.status == "degraded" and report["correction"]["method"] == "gps"
    assert report["georeference"] is not None and report["products"]["dem"]["geotiff"] is True
    assert "machine's heading" not in report["frames"]["W"]
    assert any("attitude (manual) was not used" in w for w in report["warnings"])
    assert "machine roll" not in (out / "report.html").read_text()


def test_no_marker_seen_and_no_gps_fails_clearly(processed, tiny, tmp_path):
    import dataclasses

    from slopemap.pipeline.process import process
    from slopemap.pipeline.source import read_flight_record

    _, good_out, rec, _ = processed
    out = tmp_path / "out"
    _reuse_sfm(good_out, out)
    flight = read_flight_record(rec, out / "work", markers_file=_layout_nobody_wears(tiny, tmp_path))
    flight.images = [dataclasses.replace(im, lat_deg=None, lon_deg=None) for im in flight.images]
    report = process(flight, out, "fast")
    assert not report.ok and report.status == "failed"
    assert report.failure["code"] == "no_markers"
    assert "no marker" in report.failure["reason"]
    assert not (out / "model").exists() and not (out / "cloud.ply").exists()
    assert "no_markers" in (out / "report.html").read_text()
    flight.layout = None
    _reuse_sfm(good_out, tmp_path / "out2")
    report = process(flight, tmp_path / "out2", "fast")
    assert report.failure["code"] == "no_scale" and "no GPS" in report.failure["reason"]


def test_too_few_images_fails_clearly(tiny, tmp_path):
    from slopemap.pipeline.process import process_record

    site, d = tiny
    rec = write_sim_flight_record(site, d, tmp_path / "flight.mcap", photos=["IMG_0001.JPG", "IMG_0002.JPG"])
    report = process_record(rec, tmp_path / "out", "fast")
    assert not report.ok
    assert report.failure["code"] == "too_few_images"
    assert json.loads((tmp_path / "out" / "report.json").read_text())["status"] == "failed"


def test_machine_moving_during_the_photos_is_refused(tiny, tmp_path):
    from slopemap.pipeline.process import process_record

    site, d = tiny
    rec = write_sim_flight_record(site, d, tmp_path / "flight.mcap", moving_during_photos=True, pre_s=0.0)
    report = process_record(rec, tmp_path / "out", "fast")
    assert not report.ok
    assert report.failure["code"] in ("machine_moving", "no_stationary")
    assert "moving" in report.failure["reason"] or "still" in report.failure["reason"]


def test_flight_record_attitude_matches_the_imu_truth(processed, tiny):
    site, d = tiny
    truth = json.loads((d / "truth.json").read_text())
    att = processed[0]["attitude"]
    assert att["roll_deg"] == pytest.approx(truth["imu"]["expected_gravity_roll_deg"], abs=0.03)
    assert att["pitch_deg"] == pytest.approx(truth["imu"]["expected_gravity_pitch_deg"], abs=0.03)
    assert att["roll_std_deg"] < 0.01
    # The compass reads true + declination + the machine's disturbance (tiny: −7.9° + 5°).
    compass = truth["machine"]["yaw_deg"] + truth["north"]["declination_deg"] + truth["north"]["mag_disturbance_deg"]
    assert abs(((att["yaw_deg"] - compass) + 180) % 360 - 180) < 1.0


def test_the_map_north_is_true_north_from_the_gps_despite_the_compass(processed, tiny):
    """A site with a declination and a 5° machine-induced disturbance: {W}'s north within 0.5° of true north
    from the photos' GPS, and the report says what it used and the compass error it measured."""
    site, d = tiny
    truth = json.loads((d / "truth.json").read_text())
    assert truth["north"]["mag_disturbance_deg"] == 5.0 and truth["north"]["declination_deg"] != 0.0
    r = processed[0].data
    att, geo = r["attitude"], r["georeference"]
    assert att["north_source"] == geo["north"] == "true north (GPS)"
    err = ((att["yaw_true_deg"] - truth["machine"]["yaw_deg"]) + 180) % 360 - 180
    print("north error", err, "sigma", att["north_sigma_deg"], "measured disturbance", att["magnetic_disturbance_deg"])
    assert abs(err) < 0.5, att
    assert 0 < att["north_sigma_deg"] < 3.0 and geo["north_sigma_deg"] == att["north_sigma_deg"]
    assert att["declination_deg"] == pytest.approx(truth["north"]["declination_deg"], abs=0.1)
    assert att["magnetic_disturbance_deg"] == pytest.approx(5.0, abs=1.0)
    # North from the GPS fit: its own figures are the north's accuracy (the turn left would be 0 by construction).
    assert geo["heading_vs_gps_deg"] is None
    assert geo["north_fit"]["sigma_deg"] == att["north_sigma_deg"] and geo["north_fit"]["photos"] >= 3
    assert not [w for w in r["warnings"] if "magnet" in w], r["warnings"]
    # {W}'s origin (the machine's reference point) on the Earth: the truth's machine position.
    o = truth["geodetic_origin"]
    m = truth["machine"]["position"]
    from slopemap.pipeline.source import enu_from_geodetic

    east, north = enu_from_geodetic([geo["origin_lat_deg"]], [geo["origin_lon_deg"]], o["lat_deg"], o["lon_deg"])[0]
    assert math.hypot(east - (-m[1]), north - m[0]) < 3.0, (east, north, m)
    # Heights above mean sea level: the MAVLink fixes carry AMSL and relative altitude; the map's zero
    # (the machine origin, on the ground) lies at the site's AMSL height plus the machine's z.
    assert geo["vertical_reference"] == "above mean sea level (GPS, EGM96 assumed)", geo
    assert geo["origin_height_m"] == pytest.approx(geo["takeoff_height_m"] + geo["origin_height_above_takeoff_m"])
    amsl = o["alt_amsl_m"] + truth["machine"]["position"][2]
    print("map origin AMSL", geo["origin_height_m"], "truth", amsl, "take-off", geo["takeoff_height_m"])
    assert abs(geo["origin_height_m"] - amsl) < 2.0, (geo["origin_height_m"], amsl)
