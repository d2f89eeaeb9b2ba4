"""bench/pipeline.py keeps working: the simulated-site case and the folder-of-photos (GPS EXIF) case."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
pytestmark = [pytest.mark.slow, pytest.mark.timeout(600)]


def _bench(*args: str, tmp_path: Path) -> tuple[str, dict]:
    out = tmp_path / "figures.json"
    r = subprocess.run([sys.executable, str(ROOT / "bench" / "pipeline.py"), *args, "--json", str(out)],
                       capture_output=True, text=True, timeout=540)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    return r.stdout, json.loads(out.read_text())


def test_bench_on_the_tiny_site_reports_cold_and_after_disarm(tmp_path):
    text, fig = _bench("--scenario", "tiny", "--calibrated", "--skip-baseline", tmp_path=tmp_path)
    assert "ours, cold" in text and "ours, after disarm" in text and "evaluation against tiny truth" in text
    cold, warm = fig["cold"], fig["after_disarm"]
    assert cold["status"] == warm["status"] == "ok"
    assert cold["sfm"]["features"]["extracted"] == 16 and warm["sfm"]["features"]["from_cache"] == 16
    assert warm["timings_s"]["sfm.features"] < cold["timings_s"]["sfm.features"]
    assert max(abs(g["error_pct"]) for g in warm["evaluation"]["gauges"]) < 1.0


def test_bench_on_a_folder_of_photos_with_gps_exif(tmp_path):
    """The real-photo case, on the simulated camera's photos (which carry GPS EXIF like a drone's)."""
    from slopemap.drivers.sim.site.site import Site

    files = Site.load("tiny").write(tmp_path / "site")
    text, fig = _bench("--images", str(files.photos_dir), "--camera", str(files.camera), tmp_path=tmp_path)
    assert fig["ours"]["gps_photos"] == 16
    assert fig["ours"]["sfm"]["pairing"] == "gps_footprints" and fig["ours"]["sfm"]["registered"] == 16
    assert fig["ours"]["status"] == "degraded" and fig["ours"]["gps_fit"]["method"] == "gps"
    assert fig["baseline"]["registered"] >= 12
    assert fig["baseline"]["centres_vs_gps"]["rms_horizontal_m"] < 1.0
    assert "centres vs GPS RMS" in text
    assert "SfM speed-up, ours (cold) vs defaults" in text
