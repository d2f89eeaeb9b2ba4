"""A map without markers: the GPS similarity (correct.estimate_gps_sim3), its stated error, and the
degraded-report contract (``status``, ``degraded``) the daemon relies on."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from types import SimpleNamespace

import numpy as np
import pytest

from slopemap.core.rotations import euler_to_matrix
from slopemap.pipeline.correct import Sim3, estimate_gps_sim3
from slopemap.pipeline.report import PipelineReport, read_report, write_report
from slopemap.pipeline.source import AttitudeInput, FlightInput, ImageRecord


def _survey(n_lines: int = 3, per_line: int = 8, spacing: float = 10.0, height: float = 40.0) -> np.ndarray:
    """Camera positions of a lawnmower survey at one height ({W} east-north-up) [m]."""
    return np.array([[i * spacing * 1.5, j * spacing, height] for i in range(n_lines) for j in range(per_line)])


def _model_of(g: np.ndarray) -> tuple[np.ndarray, Sim3]:
    """The positions as an SfM model sees them: an arbitrary similarity away (the truth {O} → {W} returned)."""
    R = euler_to_matrix(170.0, -8.0, 33.0)
    true = Sim3(7.5, np.asarray(R, float), np.array([3.0, -2.0, 11.0]))
    c = true.inverse().apply(g)
    return c, true


def test_exact_positions_recover_the_similarity():
    g = _survey()
    c, true = _model_of(g)
    fit = estimate_gps_sim3([f"p{i}" for i in range(len(g))], c, g)
    assert fit.sim3.s == pytest.approx(true.s, rel=1e-9)
    assert np.allclose(fit.sim3.R, true.R, atol=1e-9) and np.allclose(fit.sim3.t, true.t, atol=1e-6)
    assert fit.outliers == () and fit.rms_m < 1e-6
    assert fit.expected_scale_error_pct == pytest.approx(0.0, abs=1e-6)


def test_a_gps_jump_leaves_the_fit_and_noise_sets_the_stated_error():
    rng = np.random.default_rng(3)
    g = _survey(4, 10)
    c, true = _model_of(g)
    sigma = np.array([0.4, 0.4, 0.1])
    noisy = g + rng.normal(size=g.shape) * sigma
    noisy[7] += [15.0, -9.0, 4.0]  # one photo's GPS jumped
    names = [f"p{i}" for i in range(len(g))]
    fit = estimate_gps_sim3(names, c, noisy)
    assert fit.outliers == ("p7",)
    assert fit.rms_horizontal_m == pytest.approx(0.4 * math.sqrt(2), rel=0.3)
    # σ_s/s = σ_h / sqrt(Σ|y - ȳ|²) over the horizontal lever arms; the realised error is of that size.
    gi = np.delete(g, 7, axis=0)
    lever = math.sqrt(((gi[:, :2] - gi[:, :2].mean(axis=0)) ** 2).sum())
    assert fit.expected_scale_error_pct == pytest.approx(100 * 0.4 / lever, rel=0.35)
    assert abs(fit.sim3.s / true.s - 1) * 100 < 4 * fit.expected_scale_error_pct
    # Level: the tilt of the fitted vertical stays within a few of the stated 1σ slope errors.
    tilt = math.degrees(math.acos(min(1.0, float((fit.sim3.R @ true.R.T)[2, 2]))))
    assert tilt < 4 * fit.expected_slope_error_deg
    assert fit.expected_slope_error_deg == pytest.approx(
        math.degrees(0.1 / math.sqrt(np.linalg.eigvalsh(np.cov((gi[:, :2] - gi[:, :2].mean(0)).T, bias=True)
                                                        * len(gi))[0])), rel=0.4)


def test_floors_raise_the_stated_error_and_degenerate_layouts_refuse():
    g = _survey()
    c, _ = _model_of(g)
    names = [f"p{i}" for i in range(len(g))]
    fit = estimate_gps_sim3(names, c, g, sigma_floor_m=(0.5, 0.1))
    assert fit.expected_scale_error_pct > 0.1 and fit.expected_slope_error_deg > 0.05
    line = _survey(1, 10)
    with pytest.raises(ValueError, match="one line"):
        estimate_gps_sim3(names[:10], _model_of(line)[0], line)
    with pytest.raises(ValueError, match="only 2"):
        estimate_gps_sim3(names[:2], c[:2], g[:2])


def _flight(images: list[ImageRecord]) -> FlightInput:
    return FlightInput("f", None, images, None, AttitudeInput(0, 0, 0, None, None, None, "north", "none"), None)


def test_local_positions_take_barometric_heights_when_every_photo_has_one():
    a = ImageRecord("a", 0, None, 46.0, 8.0, 500.0, 30.0)
    b = ImageRecord("b", 1, None, 46.0001, 8.0, 503.5, 30.4)
    f = _flight([a, b])
    _, pos = f.local_positions()
    assert f.heights_source == "relative_altitude" and pos[1, 2] - pos[0, 2] == pytest.approx(0.4)
    f = _flight([a, ImageRecord("b", 1, None, 46.0001, 8.0, 503.5, None)])
    _, pos = f.local_positions()
    assert f.heights_source == "gps_altitude" and pos[1, 2] - pos[0, 2] == pytest.approx(3.5)


def _sfm(registered: int, images: int, unregistered: list[str]):
    return SimpleNamespace(registered=registered, images=images, unregistered=tuple(unregistered), warnings=[],
                           to_json_dict=lambda: {"registered": registered, "images": images})


def test_few_registered_is_degraded_with_the_missing_photos(tmp_path):
    rep = PipelineReport(status="running", degraded=[])
    rep.add_sfm(_sfm(16, 18, ["DJI_0003.JPG", "DJI_0011.JPG"]))
    (d,) = rep.degraded
    assert d["code"] == "few_registered" and d["missing"] == ["DJI_0003.JPG", "DJI_0011.JPG"]
    assert "16 of 18" in d["reason"]
    rep.add_degraded("no_markers", "not marker-corrected", expected_scale_error_pct=0.4)
    rep.status = "degraded"
    write_report(tmp_path, rep, {})
    back = read_report(tmp_path)
    assert back.status == "degraded" and not back.ok
    assert [x["code"] for x in back.degraded] == ["few_registered", "no_markers"]
    from slopemap.pipeline.report import operator_summary

    assert [x["code"] for x in operator_summary(back.data)["degraded"]] == ["few_registered", "no_markers"]
    html = (tmp_path / "report.html").read_text()
    assert "few_registered" in html and "DJI_0011.JPG" in html and "no_markers" in html
    # 17 of 18 (94 %) is not degraded; an ok report has an empty list.
    ok = PipelineReport(status="running", degraded=[])
    ok.add_sfm(_sfm(17, 18, ["DJI_0003.JPG"]))
    assert ok.degraded == []


def test_images_with_markers_but_no_attitude_is_a_clear_bad_input(tmp_path):
    (tmp_path / "m.toml").write_text("dictionary = \"DICT_4X4_50\"\n")
    r = subprocess.run([sys.executable, "-m", "slopemap.daemon.cli", "process", "--images", str(tmp_path),
                        "--markers", str(tmp_path / "m.toml"), "--out", str(tmp_path / "out")],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 1 and "Traceback" not in r.stderr
    assert "--attitude" in r.stderr
    assert json.loads((tmp_path / "out" / "report.json").read_text())["status"] == "failed"


def test_local_positions_keep_the_take_off_or_gps_datum_when_asked():
    """DJI RelativeAltitude is above the take-off point: a camera at rel_alt h has z = h in the GPS map."""
    a = ImageRecord("a", 0, None, 46.0, 8.0, 500.0, 30.0)
    b = ImageRecord("b", 1, None, 46.0001, 8.0, 503.5, 30.4)
    f = _flight([a, b])
    _, pos = f.local_positions(vertical="datum")
    assert pos[:, 2].tolist() == pytest.approx([30.0, 30.4]) and "take-off" in f.height_datum
    _, mean = f.local_positions()
    assert mean[:, :2] == pytest.approx(pos[:, :2]) and mean[:, 2].mean() == pytest.approx(0.0)
    g = _flight([a, ImageRecord("b", 1, None, 46.0001, 8.0, 503.5, None)])
    _, pos = g.local_positions(vertical="datum")
    assert pos[:, 2].tolist() == pytest.approx([500.0, 503.5]) and "GPS altitude" in g.height_datum


def test_skipped_photos_count_towards_few_registered(tmp_path):
    """10 JPEGs (one truncated) and a bad PNG: 9 of 11 offered photos in the map is under 90 %."""
    rep = PipelineReport(status="running", degraded=[])
    skipped = [{"name": "DJI_0010.JPG", "reason": "truncated JPEG"}, {"name": "x.png", "reason": "not an image"}]
    rep.add_sfm(_sfm(9, 9, []), skipped)
    (d,) = rep.degraded
    assert d["code"] == "few_registered" and "9 of 11" in d["reason"] and "truncated JPEG" in d["reason"]
    assert d["missing"] == ["DJI_0010.JPG", "x.png"] and d["skipped"] == skipped
    ok = PipelineReport(status="running", degraded=[])
    ok.add_sfm(_sfm(18, 18, []), skipped[:1])          # 18 of 19: 95 %
    assert ok.degraded == []


def test_html_of_a_gps_map_has_no_machine_attitude_and_says_what_the_counts_are(tmp_path):
    rep = PipelineReport(status="degraded", degraded=[],
                         input={"camera": {"params": [2340.0], "source": "exif_sensor_table"}},
                         attitude={"roll_deg": 0.0, "pitch_deg": 0.0, "yaw_deg": 0.0, "yaw_reference": "north",
                                   "source": "none"},
                         sfm={"registered": 9, "images": 9, "camera": {"focal_px": 2340.0, "focal_change_pct": 0.0,
                                                                       "focal_fixed": True,
                                                                       "focal_fixed_reason": "nominal focal kept"}},
                         correction={"method": "gps"},
                         scale={"method": "gps", "scale": 1.0, "inlier_images": ["a"] * 8, "outlier_images": ["b.JPG"],
                                "expected_scale_error_pct": 0.4, "expected_slope_error_deg": 0.3})
    write_report(tmp_path, rep, {})
    html = (tmp_path / "report.html").read_text()
    assert "machine roll" not in html and "attitude source" not in html and "{W} x axis" not in html
    assert "north-up and level from the photos&#x27; GPS" in html
    assert "GPS outliers left out of it</td><td>8 / 1: b.JPG" in html and "[]" not in html
    assert "focal length used after bundle adjustment" in html and "held fixed" in html
