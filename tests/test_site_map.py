"""A processed flight as a `MapBundle` (`site_map.load_map`), folders that are no map, and the incremental site map.

`load_map` reads the session's processed `tiny` flight (real SfM on rendered photos); the not-a-map
cases are folders a user could point `slopemap change` at by mistake; the site map is checked on a
DEM whose new half is known: the seam's length is the boundary's, its step the offset put in.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from slopemap.pipeline import terrain as T
from slopemap.pipeline.errors import ChangeError
from slopemap.pipeline.site_map import MapBundle, load_map, merge_site_map, resample_dem


def test_load_map_of_a_processed_flight(processed):
    report, out, _rec, _ = processed
    m = load_map(out)
    r = report.data
    assert m.flight_id == r["flight_id"]
    assert m.dem.shape == m.slope.shape and m.dem.confidence is not None
    assert np.isfinite(m.dem.heights).sum() > 1000
    assert m.dem_sigma is not None and m.dem_sigma.shape == m.dem.shape
    s = m.dem_sigma[np.isfinite(m.dem_sigma)]
    assert s.size > 100 and 0 < np.median(s) < 0.05            # a simulated flight's cell heights: mm to cm
    assert m.cloud.shape[1] == 3 and len(m.cloud) > 1000 and m.cloud_source == "cloud.ply"
    assert m.machine_m is not None and m.machine_m.shape == (4, 4)
    assert m.markers_w is not None and len(m.markers_w) == 4
    for quad in m.markers_w.values():
        # The layout's markers lie on the machine (~1.5 m above its origin, within 2.5 m of it).
        assert np.isfinite(quad).all() and np.all(np.linalg.norm(quad[:, :2], axis=1) < 2.5)
        assert abs(np.linalg.norm(quad[0] - quad[2]) - np.linalg.norm(quad[1] - quad[3])) < 0.05
    assert m.georef is not None and m.georef["origin_lat_deg"] == r["georeference"]["origin_lat_deg"]
    assert m.climb_limit_deg == r["terrain"]["climb_limit_deg"]
    assert m.time_ns == r["input"]["time"]["start_ns"]


def test_an_old_dem_npz_loads_without_sigma(processed, tmp_path):
    _, out, _, _ = processed
    d = tmp_path / "old"
    shutil.copytree(out, d, ignore=shutil.ignore_patterns("model", "work", "features", "products.mcap"))
    with np.load(d / "dem.npz") as z:
        keep = {k: z[k] for k in z.files if k not in ("sigma_m", "spread_m")}
    np.savez_compressed(d / "dem.npz", **keep)
    m = load_map(d)
    assert m.dem_sigma is None and m.dem.confidence is not None


def _folder(tmp_path: Path, name: str, report: dict | str | None) -> Path:
    d = tmp_path / name
    d.mkdir()
    if report is not None:
        (d / "report.json").write_text(report if isinstance(report, str) else json.dumps(report))
    return d


@pytest.mark.parametrize("name, report, words", [
    ("empty", None, "no report.json"),
    ("garbage", "{not json", "unreadable"),
    ("failed", {"status": "failed", "failure": {"code": "no_markers", "reason": "no marker seen"}},
     "the run failed (no_markers: no marker seen)"),
    ("running", {"status": "running"}, "has not finished"),
    ("nodem", {"status": "ok"}, "no DEM here"),
])
def test_a_folder_that_is_no_map_is_refused_with_its_reason(tmp_path, name, report, words):
    d = _folder(tmp_path, name, report)
    with pytest.raises(ChangeError) as e:
        load_map(d)
    assert e.value.code == "not_a_map"
    assert words in e.value.reason and str(d) in e.value.reason and "\n" not in e.value.reason


def test_a_missing_folder_is_no_map(tmp_path):
    with pytest.raises(ChangeError, match="no such folder") as e:
        load_map(tmp_path / "nowhere")
    assert e.value.code == "not_a_map"


# -- the incremental site map -------------------------------------------------------------------------

def _bundle(dem: T.Dem) -> MapBundle:
    return MapBundle(Path("."), "old", dem, np.zeros(dem.shape), None, dem.valid_points(), None, None, {}, None,
                     20.0, None)


def _terrain(rows=40, cols=60, cell=0.25) -> T.Dem:
    X, Y = np.meshgrid(np.arange(cols) * cell, -np.arange(rows) * cell)
    h = 0.1 * X + 0.3 * np.sin(Y)  # a tilted, rolling surface: the seam's step must not count its relief
    band = np.full((rows, cols), T.DENSE, np.uint8)
    return T.Dem(h, np.ones((rows, cols), np.int32), -5.0, 5.0, cell, band)


def test_a_half_covering_flight_replaces_its_half_and_reports_the_seam():
    old = _terrain()
    rows, cols = old.shape
    new_h = old.heights + 0.06           # the new flight reads 6 cm higher: a bad alignment's signature
    new_h[:, cols // 2:] = np.nan          # it covers the west half only
    new_band = old.confidence.copy()
    new_band[:, cols // 2:] = T.EMPTY
    new_band[:5, :5] = T.INTERPOLATED      # interpolated new cells do not replace measured old ones
    new = T.Dem(new_h, old.counts, old.x_min, old.y_max, old.cell_m, new_band)
    site, seam = merge_site_map(_bundle(old), new, SimpleNamespace(new_to_old=np.eye(4)))
    assert site.shape == old.shape
    west = np.zeros(old.shape, bool)
    west[:, :cols // 2] = True
    west[:5, :5] = False
    np.testing.assert_allclose(site.heights[west], old.heights[west] + 0.06)
    np.testing.assert_allclose(site.heights[~west], old.heights[~west])
    assert seam.replaced_cells == west.sum() and seam.added_cells == 0
    # The boundary: one cell edge per row along the half line, plus the interpolated corner's two sides.
    assert seam.edges == rows + 5 + 5
    assert seam.length_m == pytest.approx(seam.edges * old.cell_m)
    assert seam.median_step_m == pytest.approx(0.06, abs=1e-9)


def test_the_new_flight_is_put_on_the_old_grid_through_the_alignment():
    """A new map shifted by (1, -0.5, 0.2) m in its own frame lands on the old cells it covers."""
    old = _terrain()
    shift = np.array([1.0, -0.5, 0.2])
    new = T.Dem(old.heights - shift[2], old.counts, old.x_min - shift[0], old.y_max - shift[1], old.cell_m,
                old.confidence)
    A = np.eye(4)
    A[:3, 3] = shift
    h = resample_dem(new, A, old)
    inside = np.isfinite(h)
    assert inside.mean() > 0.7
    np.testing.assert_allclose(h[inside], old.heights[inside], atol=1e-9)


def test_cell_sigma_is_the_points_noise_not_the_slope():
    """On a 30° plane with 2 cm of noise, each cell's spread reads the noise (the plane's own relief across
    a cell, 14 cm, is taken out), and its sigma the median's uncertainty, spread / √n."""
    from slopemap.pipeline.products import cell_sigma

    rng = np.random.default_rng(4)
    n = 200_000
    xy = rng.uniform(0, 10, (n, 2))
    z = np.tan(np.radians(30)) * xy[:, 0] + rng.normal(0, 0.02, n)
    xyz = np.column_stack([xy, z])
    dem = T.build_dem(xyz, 0.25)
    spread, sigma = cell_sigma(dem, T.slope_map(dem, 1.5), xyz)
    inner = (slice(3, -3), slice(3, -3))
    assert np.nanmedian(spread[inner]) == pytest.approx(0.02, rel=0.15)
    expected = 1.2533 * 0.02 / np.sqrt(np.median(dem.counts[inner]))
    assert np.nanmedian(sigma[inner]) == pytest.approx(expected, rel=0.2)
