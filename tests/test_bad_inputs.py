"""Bad input to `slopemap process / measure / evaluate`: one line naming the problem, a non-zero exit,
never a traceback; and what a machine on a slope gives (negative angles) is accepted."""

from __future__ import annotations

import json
import subprocess
import sys
import zlib
from pathlib import Path

import cv2
import numpy as np
import pytest

from harness.timing import deadline
from slopemap.core import flight_record as fr
from slopemap.core import schemas
from slopemap.pipeline.cli import join_negative_values
from slopemap.pipeline.source import read_flight_record

LAYOUT = """dictionary = "DICT_4X4_50"
[[markers]]
id = 0
corners = [[0.1, 0.1, 1.0], [0.1, -0.1, 1.0], [-0.1, -0.1, 1.0], [-0.1, 0.1, 1.0]]
"""


def slopemap(*args: str, cwd: Path | None = None) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "slopemap.daemon.cli", *map(str, args)], capture_output=True,
                          text=True, timeout=deadline(120), cwd=cwd)


def assert_one_line_error(r: subprocess.CompletedProcess, *words: str) -> str:
    """Exit ≠ 0, no traceback, exactly one line on stderr, and it names the problem."""
    assert r.returncode != 0, (r.stdout, r.stderr)
    assert "Traceback" not in r.stderr and "Traceback" not in r.stdout, r.stderr
    lines = [line for line in r.stderr.splitlines() if line.strip()]
    assert len(lines) == 1, r.stderr
    for w in words:
        assert w in lines[0], lines[0]
    return lines[0]


def _jpeg(seed: int) -> bytes:
    rng = np.random.default_rng(seed)
    return cv2.imencode(".jpg", (rng.random((120, 160, 3)) * 255).astype(np.uint8))[1].tobytes()


@pytest.fixture
def dem_dir(tmp_path) -> Path:
    """A processed map's dem.npz: a 20 × 20 m plane rising 0.1 m per metre northwards (y, {W} east-north-up)."""
    d = tmp_path / "map"
    d.mkdir()
    cell, n = 0.5, 40
    y = 10.0 - (np.arange(n) + 0.5) * cell
    heights = np.repeat((0.1 * y)[:, None], n, axis=1)
    np.savez(d / "dem.npz", heights=heights, counts=np.ones((n, n), np.int32), x_min=-10.0, y_max=10.0,
             cell_m=cell, slope_deg=np.full((n, n), 5.71), aspect_deg=np.zeros((n, n)), frame=np.array("ENU"))
    return d


def test_a_dem_of_the_older_x_north_frame_still_loads_in_east_north_up(tmp_path):
    """dem.npz of the x-north/y-west {W} (x_max, y_max): the same pixels, the corner converted (E = −y, N = x)."""
    from slopemap.pipeline.products import load_dem

    heights = np.arange(12.0).reshape(3, 4)
    np.savez(tmp_path / "dem.npz", heights=heights, counts=np.ones((3, 4), np.int32), x_max=7.0, y_max=2.0,
             cell_m=0.5, slope_deg=np.zeros((3, 4)), aspect_deg=np.zeros((3, 4)))
    dem, _ = load_dem(tmp_path)
    assert (dem.x_min, dem.y_max, dem.cell_m) == (-2.0, 7.0, 0.5)
    np.testing.assert_array_equal(dem.heights, heights)
    # The old north-west cell centre (x 6.75 north, y 1.75 west) is east −1.75, north 6.75 now.
    assert dem.sample([-1.75], [6.75])[0] == 0.0 and dem.sample([-0.25], [6.25])[0] == 7.0


@pytest.fixture
def folder(tmp_path) -> tuple[Path, Path]:
    d = tmp_path / "photos"
    d.mkdir()
    (tmp_path / "markers.toml").write_text(LAYOUT)
    return d, tmp_path / "markers.toml"


# -- the machine's attitude -------------------------------------------------------------------------

@pytest.mark.parametrize("value", ["nan,inf,0", "0,nan,0", "1,2,-inf", "1,2", "a,b,c", "0,95,0"])
def test_a_non_finite_or_malformed_attitude_is_refused(folder, tmp_path, value):
    d, markers = folder
    r = slopemap("process", "--images", d, "--markers", markers, "--attitude", value, "--out", tmp_path / "o")
    assert_one_line_error(r, "--attitude")


@pytest.mark.parametrize("form", ["separate", "joined"])
def test_a_negative_attitude_is_accepted(folder, tmp_path, form):
    """Both spellings get past the argument parser; the (empty) folder is what stops it."""
    d, markers = folder
    att = ["--attitude", "-5.9,-6.8,160.7"] if form == "separate" else ["--attitude=-5.9,-6.8,160.7"]
    r = slopemap("process", "--images", d, "--markers", markers, *att, "--out", tmp_path / "o")
    line = assert_one_line_error(r, "no usable photos")
    assert "--attitude" not in line and "expected one argument" not in r.stderr


def test_negative_values_are_joined_to_their_option_only():
    argv = ["x.mcap", "--attitude", "-5.9,-6.8,160.7", "--from", "-1,-2", "--to", "-inf,0", "--out", "-o",
            "--", "--attitude", "-1,0,0"]
    assert join_negative_values(argv) == ["x.mcap", "--attitude=-5.9,-6.8,160.7", "--from=-1,-2", "--to=-inf,0",
                                          "--out", "-o", "--", "--attitude", "-1,0,0"]
    assert join_negative_values(["--attitude", "--out"]) == ["--attitude", "--out"]


# -- measurements ----------------------------------------------------------------------------------

def test_measure_with_negative_points_works(dem_dir):
    r = slopemap("measure", dem_dir, "--from", "-5,-5", "--to", "-5,5")
    assert r.returncode == 0, r.stderr
    assert r.stdout.startswith("distance 10.0") and "vertical +1.000 m" in r.stdout, r.stdout
    r = slopemap("measure", dem_dir, "--slope-region", "-6,-6;-2,-6;-2,-2;-6,-2")
    assert r.returncode == 0, r.stderr
    assert "region slope 5.7" in r.stdout, r.stdout


@pytest.mark.parametrize("args, words", [
    (["--from", "nan,nan,nan", "--to", "1,1,1"], ["--from", "finite"]),
    (["--from", "0,0,0", "--to", "1,inf"], ["--to", "finite"]),
    (["--from", "0,0,0"], ["--from and --to"]),
    (["--from", "1,2,3,4", "--to", "0,0"], ["--from", "X,Y"]),
    (["--from", "99,99", "--to", "0,0"], ["no DEM height"]),
    (["--slope-region", "-6,-6;-2,nan;-2,-2;-6,-2"], ["vertex 2", "finite"]),
    (["--slope-region", "-6,-6;-2;-2,-2"], ["vertex 2", "x,y"]),
    (["--slope-region", "0,0;1,1"], ["three"]),
    (["--slope-region", "50,50;51,50;51,51"], ["inside the polygon"]),
    ([], ["nothing to measure"]),
])
def test_bad_measurements_are_refused(dem_dir, args, words):
    assert_one_line_error(slopemap("measure", dem_dir, *args), "measure:", *words)


@pytest.mark.parametrize("content", [b"garbage, not numpy", b"PK\x03\x04 a broken zip", b""])
def test_a_garbage_dem_is_one_line(tmp_path, content):
    (tmp_path / "dem.npz").write_bytes(content)
    assert_one_line_error(slopemap("measure", tmp_path, "--from", "0,0,0", "--to", "1,1,1"), "dem.npz")


def test_a_dem_of_someone_else_is_one_line(tmp_path):
    np.savez(tmp_path / "dem.npz", heights=np.zeros(3))
    assert_one_line_error(slopemap("measure", tmp_path, "--from", "0,0,0", "--to", "1,1,1"), "not a slopemap DEM")
    np.savez(tmp_path / "dem.npz", heights=np.zeros((2, 2)), counts=np.zeros((2, 2)), x_max=1.0, y_max=1.0,
             cell_m=0.0, slope_deg=np.zeros((2, 2)))
    assert_one_line_error(slopemap("measure", tmp_path, "--from", "0,0", "--to", "1,1"), "cell_m")


def test_no_dem_at_all_is_one_line(tmp_path):
    assert_one_line_error(slopemap("measure", tmp_path / "nowhere", "--from", "0,0,0", "--to", "1,1,1"),
                          "no DEM")


@pytest.mark.parametrize("truth", ["[1, 2]", "{not json", '{"schema": "other"}'])
def test_evaluate_with_a_bad_truth_file_is_one_line(dem_dir, tmp_path, truth):
    (tmp_path / "truth.json").write_text(truth)
    assert_one_line_error(slopemap("evaluate", dem_dir, "--truth", tmp_path / "truth.json"), "evaluate:", "truth.json")


def test_evaluate_without_a_map_is_one_line(tmp_path):
    (tmp_path / "truth.json").write_text('{"schema": "slopemap.sim.truth"}')
    assert_one_line_error(slopemap("evaluate", tmp_path / "nomap", "--truth", tmp_path / "truth.json"), "evaluate:")


# -- flight records with damaged messages -----------------------------------------------------------

def _damaged_record(path: Path, good: int = 3) -> Path:
    """`good` photos, then a photo message that is no protobuf, then a capture that is a JSON list,
    an IMU sample that is a number and an attitude that is not JSON."""
    with open(path, "wb") as f:
        w = fr.FlightRecordWriter(f)
        for i in range(good):
            data = _jpeg(i)
            w.add_photo(10**9 * (i + 1), data, {"image_index": i, "file": f"IMG_{i:04d}.JPG", "crc32": zlib.crc32(data)})
        img = w.spec_channel(schemas.compressed_image_channel(fr.IMAGE_TOPIC))
        cap = w.spec_channel(schemas.capture_channel(fr.CAPTURE_TOPIC))
        t = 10**9 * (good + 1)
        w.add_message(img, t, b"\xff\xff\xff\xff not a protobuf")
        w.add_message(cap, t, json.dumps({"image_index": good, "file": "IMG_BADPB.JPG"}).encode())
        data = _jpeg(99)
        w.add_message(img, t + 1, schemas.compressed_image_message(t + 1, data))
        w.add_message(cap, t + 1, json.dumps([{"image_index": good + 1, "file": "IMG_LIST.JPG"}]).encode())
        w.add_message(w.spec_channel(schemas.imu_sample_channel(fr.IMU_TOPIC)), t + 2, b"42")
        w.add_message(w.spec_channel(schemas.attitude_channel(fr.ATTITUDE_TOPIC)), t + 3, b"{oops")
        w.finish()
    return path


def test_damaged_messages_are_skipped_with_a_reason_and_the_rest_used(tmp_path):
    path = _damaged_record(tmp_path / "flight.mcap")
    rec = fr.read_flight_record(path)
    assert len(rec.photos) == 5 and len(rec.bad_messages) == 2
    (tmp_path / "markers.toml").write_text(LAYOUT)
    flight = read_flight_record(path, tmp_path / "work", markers_file=tmp_path / "markers.toml",
                                attitude_rpy_deg=(0.0, 0.0, 0.0))
    assert [im.name for im in flight.images] == ["IMG_0000.JPG", "IMG_0001.JPG", "IMG_0002.JPG"]
    reasons = {s["name"]: s["reason"] for s in flight.skipped_images}
    assert "does not decode" in reasons["IMG_BADPB.JPG"]
    assert [r for n, r in reasons.items() if n.startswith("image_")] == [
        "capture message is not a JSON object (got a list)"]
    assert any("/imu" in w for w in flight.warnings) and any("/imu/attitude" in w for w in flight.warnings)


def test_a_record_of_only_damaged_photos_is_one_line(tmp_path):
    path = _damaged_record(tmp_path / "flight.mcap", good=0)
    (tmp_path / "markers.toml").write_text(LAYOUT)
    out = tmp_path / "out"
    r = slopemap("process", path, "--markers", tmp_path / "markers.toml", "--attitude", "-1,-2,3", "--out", out)
    assert r.returncode != 0 and "Traceback" not in r.stderr + r.stdout, r.stderr
    assert "no usable photos" in r.stdout, r.stdout
    report = json.loads((out / "report.json").read_text())
    assert len(report["failure"]["details"]["skipped"]) == 2


def test_a_capture_with_garbled_fields_is_no_prior_not_a_crash(tmp_path):
    path = tmp_path / "flight.mcap"
    with open(path, "wb") as f:
        w = fr.FlightRecordWriter(f)
        for i in range(2):
            data = _jpeg(i)
            w.add_photo(10**9 * (i + 1), data, {"image_index": "seven" if i else i, "file": ["not", "a name"],
                                                 "crc32": "x" if i else zlib.crc32(data), "lat_deg": "north",
                                                 "lon_deg": None, "alt_amsl_m": [1.0],
                                                 "time_utc_us": "soon", "q": {"w": "a"}})
        w.finish()
    (tmp_path / "markers.toml").write_text(LAYOUT)
    flight = read_flight_record(path, tmp_path / "work", markers_file=tmp_path / "markers.toml",
                                attitude_rpy_deg=(0.0, 0.0, 0.0))
    assert [im.name for im in flight.images] == ["image_0000.jpg"]
    assert not flight.images[0].has_gps and flight.images[0].q_wxyz is None
    assert "crc32" in flight.skipped_images[0]["reason"]


# -- side files and settings of `slopemap process` --------------------------------------------------

@pytest.fixture
def photos(folder) -> tuple[Path, Path]:
    d, markers = folder
    for i in range(3):
        (d / f"p{i}.jpg").write_bytes(_jpeg(i))
    return d, markers


@pytest.mark.parametrize("extra, words", [
    (["--climb-limit", "nan"], ["climb limit"]),
    (["--climb-limit", "95"], ["climb limit"]),
    (["--set", "terrain.cell_m=abc"], ["terrain.cell_m", "finite number"]),
    (["--set", "features.max_num_features=1.5"], ["max_num_features", "whole number"]),
    (["--set", "nosuch.key=1"], ["unknown key"]),
    (["--camera", "{list}"], ["camera file", "got a list"]),
    (["--camera", "{binary}"], ["camera file", "cannot read"]),
])
def test_bad_side_files_and_settings_are_one_line(photos, tmp_path, extra, words):
    d, markers = photos
    (tmp_path / "list.json").write_text("[1, 2]")
    (tmp_path / "binary.json").write_bytes(b"\xff\xfe\x00\x81")
    extra = [e.format(list=tmp_path / "list.json", binary=tmp_path / "binary.json") for e in extra]
    r = slopemap("process", "--images", d, "--markers", markers, "--attitude", "0,0,0", *extra, "--out", tmp_path / "o")
    assert_one_line_error(r, *words)


def test_a_binary_marker_layout_is_one_line_naming_it(photos, tmp_path):
    d, _ = photos
    (tmp_path / "bin.toml").write_bytes(b"\x85\x00\xff garbage")
    r = slopemap("process", "--images", d, "--markers", tmp_path / "bin.toml", "--attitude", "0,0,0",
                 "--out", tmp_path / "o")
    assert_one_line_error(r, "marker layout", "bin.toml")


def test_an_unexpected_error_is_one_line_with_the_traceback_on_request(monkeypatch, capsys):
    """The last line of defence (daemon/cli.py `main`), fed a command that fails as no command expects."""
    from slopemap.daemon import cli

    monkeypatch.setitem(cli.PASSTHROUGH, "process", ("json", "loads", "a command that raises TypeError"))
    assert cli.main(["process", "x"]) == cli.EX_SOFTWARE
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("slopemap process: unexpected error: TypeError")
    assert "Traceback" not in err and "SLOPEMAP_DEBUG=1" in err
    monkeypatch.setenv("SLOPEMAP_DEBUG", "1")
    assert cli.main(["process", "x"]) == cli.EX_SOFTWARE
    assert "Traceback" in capsys.readouterr().err


# -- a fresh user's mistakes (each one line, exit 1, before any work) -------------------------------

def _folder_of(tmp_path: Path, n: int = 3, size=(120, 160)) -> Path:
    d = tmp_path / "synth"
    d.mkdir(exist_ok=True)
    for i in range(n):
        rng = np.random.default_rng(i)
        cv2.imwrite(str(d / f"p{i}.jpg"), (rng.random((*size, 3)) * 255).astype(np.uint8))
    return d


@pytest.mark.parametrize("camera, words", [
    ('{"width": 160, "height": 120, "focal_px": NaN}', ["focal_px", "finite"]),
    ('{"width": 160, "height": 120, "opencv": {"fx": 1e400, "fy": 100, "cx": 80, "cy": 60}}', ["fx", "finite"]),
    ('{"width": 160, "height": 120, "focal_px": "abc"}', ["focal_px", "number"]),
    ('{"width": 160, "height": 120, "focal_length_mm": 3.6, "sensor_width_mm": 0}', ["sensor_width_mm", "positive"]),
    ('{"width": 160, "height": 120, "focal_px": -100}', ["focal_px", "positive"]),
    ('{"width": 160, "height": 120, "focal_px": 0}', ["focal_px", "positive"]),
    ('{"width": true, "height": 120, "focal_px": 100}', ["width", "positive integers"]),
    ('{"width": 160, "height": 120, "model": "PINHOLE", "params": [100, NaN, 80, 60]}', ["params", "finite"]),
    ('{"width": 120, "height": 160, "focal_px": 100}', ["120 × 160", "160 × 120"]),
])
def test_a_camera_file_with_bad_values_is_one_line_naming_file_and_key(tmp_path, camera, words):
    d = _folder_of(tmp_path)
    (tmp_path / "markers.toml").write_text(LAYOUT)
    (tmp_path / "cam.json").write_text(camera)
    r = slopemap("process", "--images", d, "--markers", tmp_path / "markers.toml", "--attitude", "0,0,0",
                 "--camera", tmp_path / "cam.json", "--out", tmp_path / "o")
    line = assert_one_line_error(r, "camera file", "cam.json", *words)
    assert "unexpected error" not in line


def test_a_calibration_of_the_full_sensor_on_a_cropped_mode_keeps_f_and_shifts_the_centre():
    """A 16:9 mode of a 4:3 sensor is its centre crop: same f, principal point moved, and said so."""
    from slopemap.pipeline.source import camera_from_dict

    doc = {"width": 4000, "height": 3000, "opencv": {"fx": 2340, "fy": 2340, "cx": 1999.5, "cy": 1499.5}}
    notes: list[str] = []
    cam = camera_from_dict(doc, "cam.json", 4000, 2250, warnings=notes)
    fx, fy, cx, cy = cam.params[:4]
    assert (cam.width, cam.height) == (4000, 2250) and fx == fy == 2340
    assert cx == pytest.approx(2000) and cy == pytest.approx(1125)
    assert len(notes) == 1 and "crop" in notes[0] and "4000 × 3000" in notes[0], notes
    half = camera_from_dict(doc, "cam.json", 2000, 1125, warnings=notes)  # scaled and cropped
    assert half.params[0] == half.params[1] == 1170 and half.params[3] == pytest.approx(562.5)


@pytest.mark.parametrize("out", ["{file}", "{file}/sub", "/proc/slopemap-x"])
def test_an_out_that_is_no_writable_folder_is_one_line(tmp_path, out):
    d = _folder_of(tmp_path)
    (tmp_path / "afile").write_text("x")
    out = out.format(file=tmp_path / "afile")
    r = slopemap("process", "--images", d, "--out", out)
    line = assert_one_line_error(r, "--out")
    assert r.returncode == 1 and "unexpected error" not in line
    empty = tmp_path / "empty"
    empty.mkdir()
    assert_one_line_error(slopemap("process", "--images", empty, "--out", out), "--out")


def test_a_record_and_a_folder_together_is_refused(tmp_path):
    d = _folder_of(tmp_path)
    (tmp_path / "g.mcap").write_bytes(b"")
    assert_one_line_error(slopemap("process", tmp_path / "g.mcap", "--images", d, "--out", tmp_path / "o"),
                          "not both")


def test_images_naming_a_file_says_it_is_not_a_folder(tmp_path):
    d = _folder_of(tmp_path)
    assert_one_line_error(slopemap("process", "--images", d / "p0.jpg", "--out", tmp_path / "o"), "is not a folder")


def test_an_empty_mcap_says_it_is_empty(tmp_path):
    (tmp_path / "g.mcap").write_bytes(b"")
    r = slopemap("process", tmp_path / "g.mcap", "--out", tmp_path / "o")
    lines = [x for x in (r.stdout + r.stderr).splitlines() if x.strip()]
    assert r.returncode == 1 and len(lines) == 1 and "Traceback" not in r.stderr, (r.stdout, r.stderr)
    assert "g.mcap" in lines[0] and not lines[0].rstrip().endswith(":") and "empty" in lines[0], lines


def test_every_photo_refused_prints_the_reasons(tmp_path):
    d = tmp_path / "bad"
    d.mkdir()
    for i in range(5):
        (d / f"b{i}.jpg").write_bytes(b"not a photo %d" % i)
    line = assert_one_line_error(slopemap("process", "--images", d, "--out", tmp_path / "o"), "no usable photos")
    assert "5 photo(s) refused" in line and "b0.jpg: not an image" in line and "2 more" in line, line


def test_photos_without_gps_and_no_markers_are_refused_before_any_work(tmp_path):
    d = _folder_of(tmp_path)
    r = slopemap("process", "--images", d, "--out", tmp_path / "o")
    assert_one_line_error(r, "no_scale", "GPS", "--markers")
    assert json.loads((tmp_path / "o" / "report.json").read_text())["failure"]["code"] == "no_scale"


def test_a_failure_after_work_is_printed_once(tmp_path):
    d = _folder_of(tmp_path)
    (tmp_path / "markers.toml").write_text(LAYOUT)
    r = slopemap("process", "--images", d, "--markers", tmp_path / "markers.toml", "--attitude", "0,0,0",
                 "--out", tmp_path / "o")
    assert r.returncode == 1 and "Traceback" not in r.stderr
    failures = [x for x in (r.stdout + r.stderr).splitlines() if "too_few_images" in x]
    assert len(failures) == 1, (r.stdout, r.stderr)


@pytest.mark.parametrize("setting, words", [
    ("terrain.cell_m=-1", ["terrain.cell_m"]),
    ("terrain.cell_m=0", ["terrain.cell_m"]),
    ("features.max_num_features=0", ["features.max_num_features", "at least 1"]),
    ("features.max_image_size=-5", ["features.max_image_size"]),
    ("pairs.min_footprint_overlap=1.5", ["pairs.min_footprint_overlap", "0..1"]),
    ("matching.max_ratio=-0.1", ["matching.max_ratio", "0..1"]),
    ("mapper.num_threads=0", ["mapper.num_threads", "-1"]),
    ("terrain.climb_limit_deg=95", ["terrain.climb_limit_deg"]),
    ("features.first_octave=\"x\"", ["features.first_octave", "auto"]),
    ("dense.max_disparities=0", ["dense.max_disparities"]),
])
def test_conf_values_out_of_range_are_one_line(tmp_path, setting, words):
    d = _folder_of(tmp_path)
    (tmp_path / "markers.toml").write_text(LAYOUT)
    r = slopemap("process", "--images", d, "--markers", tmp_path / "markers.toml", "--attitude", "0,0,0",
                 "--set", setting, "--out", tmp_path / "o")
    assert_one_line_error(r, "bad_conf", *words)


def test_random_bytes_for_a_dem_say_it_is_not_ours(tmp_path):
    (tmp_path / "dem.npz").write_bytes(np.random.default_rng(0).bytes(4096))
    line = assert_one_line_error(slopemap("measure", tmp_path, "--from", "0,0,0", "--to", "1,1,1"), "dem.npz")
    assert "not a DEM written by slopemap" in line and "pickle" not in line, line


def test_a_polygon_outside_the_map_gives_cells_and_the_extent(dem_dir):
    line = assert_one_line_error(slopemap("measure", dem_dir, "--slope-region", "50,50;51,50;51,51"), "measure:")
    assert "cells" in line and "point(s)" not in line and "-10" in line and "10" in line, line


def test_a_self_intersecting_polygon_is_refused(dem_dir):
    assert_one_line_error(slopemap("measure", dem_dir, "--slope-region", "0,0;10,10;10,0;0,10"), "measure:",
                          "crosses itself")


def test_measure_on_a_degraded_map_says_so(dem_dir):
    (dem_dir / "report.json").write_text(json.dumps({"status": "degraded", "degraded": [
        {"code": "no_markers", "reason": "scaled from GPS"}, {"code": "few_registered", "reason": "x"}]}))
    r = slopemap("measure", dem_dir, "--from", "-5,-5", "--to", "-5,5")
    assert r.returncode == 0 and "degraded" in r.stdout and "no_markers, few_registered" in r.stdout, r.stdout
    r = slopemap("measure", dem_dir, "--from", "-5,-5", "--to", "5,-5", "--json")
    assert json.loads(r.stdout)["degraded"] == ["no_markers", "few_registered"]


def test_measure_on_a_failed_run_says_it_failed_and_why(tmp_path):
    (tmp_path / "report.json").write_text(json.dumps({"status": "failed", "failure": {
        "code": "too_few_images", "reason": "SfM could not start a model"}}))
    line = assert_one_line_error(slopemap("measure", tmp_path, "--from", "0,0,0", "--to", "1,1,1"),
                                 "failed", "too_few_images", "SfM could not start")
    assert "run `slopemap process` first" not in line
