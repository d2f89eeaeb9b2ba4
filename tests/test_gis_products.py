"""GeoTIFF, LAZ and PLY products checked with third-party readers: rasterio, GDAL's gdalinfo and gdaldem, laspy.

Synthetic grids of known slope go through `gis.write_geotiff`; a pipeline run's products are checked by
`check_pipeline_products`, which test_pipeline_e2e.py calls on its processed tiny site (one SfM run).
"""

from __future__ import annotations

import math
import shutil
import struct
import subprocess
from pathlib import Path

import numpy as np
import pytest

from slopemap.pipeline import gis, products

GDAL = shutil.which("gdalinfo") is not None and shutil.which("gdaldem") is not None
needs_gdal = pytest.mark.skipif(not GDAL, reason="gdalinfo/gdaldem not installed (apt-get install gdal-bin; .ci/run does)")
GEO = {"origin_lat_deg": 50.8167, "origin_lon_deg": -0.1361, "origin_height_m": 12.5,
       "vertical_reference": "above mean sea level (GPS, EGM96 assumed)", "north": "true north (GPS)", "north_sigma_deg": 0.2}
SLOPE_DEG = 20.0


def topocentric(geo: dict):
    """PROJ's own tangent plane (ENU) at {W}'s origin: geodetic (lon, lat deg, h) → (e, n, u)."""
    from pyproj import Transformer

    return Transformer.from_pipeline(
        "+proj=pipeline +step +proj=unitconvert +xy_in=deg +xy_out=rad +step +proj=cart +ellps=WGS84 "
        f"+step +proj=topocentric +ellps=WGS84 +lat_0={geo['origin_lat_deg']} +lon_0={geo['origin_lon_deg']} "
        f"+h_0={geo.get('origin_height_m') or 0.0}")


def enu_to_utm_reference(enu: np.ndarray, geo: dict) -> tuple[np.ndarray, int]:
    """ENU → UTM through the topocentric frame and geodetic coordinates, independently of `gis`."""
    from pyproj import Transformer

    lon, lat, h = topocentric(geo).transform(enu[:, 0], enu[:, 1], enu[:, 2], direction="INVERSE")
    zone = int((geo["origin_lon_deg"] + 180) // 6) + 1
    epsg = (32600 if geo["origin_lat_deg"] >= 0 else 32700) + zone
    e, n = Transformer.from_crs(4326, epsg, always_xy=True).transform(lon, lat)
    return np.column_stack([e, n, h]), epsg


def horizontal_epsg(crs) -> int | None:
    """The EPSG code of a (rasterio or pyproj) CRS's horizontal part: a compound CRS's first component."""
    from pyproj import CRS

    c = CRS.from_wkt(crs.to_wkt())
    return (c.sub_crs_list[0] if c.is_compound else c).to_epsg()


def vertical_epsg(crs) -> int | None:
    from pyproj import CRS

    c = CRS.from_wkt(crs.to_wkt())
    return c.sub_crs_list[1].to_epsg() if c.is_compound else None


def tilted_plane(rows=90, cols=120, cell=0.1, x_min=-6.0, y_max=4.5):
    """Heights of a plane rising SLOPE_DEG towards azimuth atan2(0.6, 0.8) (ENU grid), a NaN hole in a corner."""
    e = x_min + (np.arange(cols) + 0.5) * cell
    n = y_max - (np.arange(rows) + 0.5) * cell
    E, N = np.meshgrid(e, n)
    h = math.tan(math.radians(SLOPE_DEG)) * (0.6 * E + 0.8 * N)
    h[:6, :8] = np.nan
    slope = np.where(np.isfinite(h), SLOPE_DEG, np.nan)
    return h, slope, dict(x_min=x_min, y_max=y_max, cell_m=cell)


def ifd_tags(path: Path) -> list[int]:
    """The tag codes of a classic little-endian TIFF's first directory, in file order."""
    b = path.read_bytes()
    assert b[:4] == b"II*\x00", "not a classic little-endian TIFF"
    off = struct.unpack_from("<I", b, 4)[0]
    n = struct.unpack_from("<H", b, off)[0]
    return [struct.unpack_from("<H", b, off + 2 + 12 * i)[0] for i in range(n)]


def gdalinfo_clean(path: Path) -> str:
    r = subprocess.run(["gdalinfo", str(path)], capture_output=True, text=True, timeout=60)
    out = r.stdout + r.stderr
    assert r.returncode == 0 and "Warning" not in out and "ERROR" not in out, out
    return out


def gdaldem_slope(dem: Path, out: Path) -> np.ndarray:
    import rasterio

    r = subprocess.run(["gdaldem", "slope", "-q", "-compute_edges", str(dem), str(out)], capture_output=True, text=True,
                       timeout=60)
    assert r.returncode == 0 and "Warning" not in r.stderr, r.stderr
    with rasterio.open(out) as d:
        s = d.read(1).astype(float)
        s[s == d.nodata] = np.nan
    return s


def write_plane(tmp_path: Path, geo: dict | None):
    h, slope, grid = tilted_plane()
    info = gis.write_geotiff(tmp_path / "dem.tif", h, geo=geo, band_names=["height [m]"], units=["m"],
                             description="test DEM", **grid)
    sinfo = gis.write_geotiff(tmp_path / "slope.tif", slope, geo=geo, band_names=["slope [deg]"], units=["degree"],
                              description="test slope", **grid)
    return h, grid, info, sinfo


def test_the_local_aeqd_crs_is_the_tangent_plane_to_a_fraction_of_a_millimetre():
    from pyproj import Transformer

    a = np.radians(np.arange(0, 360, 5.0))
    d = np.repeat([25.0, 50.0, 100.0], len(a))
    enu0 = np.column_stack([d * np.cos(np.tile(a, 3)), d * np.sin(np.tile(a, 3))])
    to_local = None
    for h0, u in ((0.0, -20.0), (0.0, 0.0), (0.0, 20.0), (1000.0, 0.0)):
        geo = {**GEO, "origin_height_m": h0}
        lon, lat, h = topocentric(geo).transform(enu0[:, 0], enu0[:, 1], np.full(len(d), u), direction="INVERSE")
        to_local = Transformer.from_crs(4326, gis.local_crs(geo), always_xy=True)
        x, y = to_local.transform(lon, lat)
        horiz = np.hypot(x - enu0[:, 0], y - enu0[:, 1])
        # The height factor of every projection: ground at height h is (1 + h/R) longer than the ellipsoid
        # (R by azimuth between the meridian's and the prime vertical's radius: 1 %).
        np.testing.assert_allclose(horiz, d * abs(h0 + u) / 6.371e6, rtol=0.01, atol=0.02e-3)  # R varies by azimuth
        if h0 == 0:
            assert horiz.max() < 0.35e-3, horiz.max()  # measured 0.31 mm at 100 m out and 20 m up
            # Heights: the tangent plane leaves the ellipsoid by d²/2R (0.8 mm at 100 m).
            np.testing.assert_allclose(h - u, d ** 2 / (2 * 6.371e6), atol=0.02e-3)


def test_the_utm_zone_comes_from_the_site():
    assert gis.utm_crs(50.8, -0.14).to_epsg() == 32630
    assert gis.utm_crs(-33.9, 151.2).to_epsg() == 32756
    assert gis.utm_crs(45.0, -0.001).to_epsg() == 32630 and gis.utm_crs(45.0, 0.001).to_epsg() == 32631  # zone edge


def test_a_georeferenced_geotiff_is_in_metres_of_the_site_utm_zone(tmp_path):
    import rasterio

    h, grid, info, _ = write_plane(tmp_path, GEO)
    with rasterio.open(tmp_path / "dem.tif") as d:
        assert horizontal_epsg(d.crs) == 32630 == info["epsg"] and info["utm_zone"] == "30N"
        assert d.crs.linear_units == "metre"
        assert d.transform.a == pytest.approx(0.1) and d.transform.e == pytest.approx(-0.1) and d.transform.b == 0
        assert d.descriptions == ("height [m]",) and d.units == ("m",) and math.isnan(d.nodata)
        tags = d.tags()
        assert tags["VERTICAL_REFERENCE"] == GEO["vertical_reference"] and float(tags["MAP_ORIGIN_HEIGHT_M"]) == 12.5
        assert tags["TIFFTAG_IMAGEDESCRIPTION"] == "test DEM" and tags["MAP_NORTH"] == "true north (GPS)"
        assert not [k for k in tags if k.startswith("W_") or k.endswith("_W")], tags  # no internal notation
        assert d.profile["tiled"] and d.profile["compress"] == "deflate"
        band = d.read(1)
        # A {W} point far from the hole lands where pyproj puts it, with the plane's height (bilinear).
        (e, n, _), = enu_to_utm_reference(np.array([[2.0, -1.0, 0.0]]), GEO)[0]
        r, c = d.index(e, n)
        expect = math.tan(math.radians(SLOPE_DEG)) * (0.6 * 2.0 + 0.8 * -1.0)
        assert band[r, c] == pytest.approx(expect, abs=0.1 * math.tan(math.radians(SLOPE_DEG)))
        assert np.isnan(band).any() and np.isfinite(band).sum() > 0.8 * h.size
    assert info["origin_easting_m"] == pytest.approx(enu_to_utm_reference(np.zeros((1, 3)), GEO)[0][0, 0], abs=1e-3)
    tags = ifd_tags(tmp_path / "dem.tif")
    assert tags == sorted(set(tags)) and tags.count(270) == 1  # one ImageDescription, tags ascending


@needs_gdal
def test_gdal_reads_the_georeferenced_geotiffs_without_a_warning_and_gdaldem_agrees(tmp_path):
    import rasterio

    write_plane(tmp_path, GEO)
    for name in ("dem.tif", "slope.tif"):
        out = gdalinfo_clean(tmp_path / name)
        assert "UTM zone 30N" in out and "LAYOUT=COG" in out
    s = gdaldem_slope(tmp_path / "dem.tif", tmp_path / "gdaldem.tif")
    with rasterio.open(tmp_path / "slope.tif") as d:
        ours = d.read(1)
    assert abs(np.nanmedian(s) - SLOPE_DEG) < 0.05
    assert np.nanmedian(np.abs(s - ours)) < 0.5


@pytest.mark.parametrize("lat, lon, epsg", [(85.0, 10.0, 5041), (-81.0, 20.0, 5042)])
def test_a_polar_site_beyond_the_utm_zones_is_written_in_ups(tmp_path, lat, lon, epsg):
    """Above 84° N and below 80° S no UTM zone exists: the rasters and the cloud go into the Universal
    Polar Stereographic CRS (EPSG:5041/5042, metres), placed where PROJ puts each {W} point."""
    import laspy
    import rasterio
    from pyproj import Transformer

    geo = {**GEO, "origin_lat_deg": lat, "origin_lon_deg": lon}
    h, grid, info, sinfo = write_plane(tmp_path, geo)
    assert info["epsg"] == sinfo["epsg"] == epsg and info["crs_name"].startswith("WGS 84 / UPS")
    lon_p, lat_p, _ = topocentric(geo).transform([2.0], [-1.0], [0.0], direction="INVERSE")
    (e,), (n,) = Transformer.from_crs(4326, epsg, always_xy=True).transform(lon_p, lat_p)
    with rasterio.open(tmp_path / "dem.tif") as d:
        assert horizontal_epsg(d.crs) == epsg and d.crs.linear_units == "metre"
        band = d.read(1)
        r, c = d.index(e, n)
        expect = math.tan(math.radians(SLOPE_DEG)) * (0.6 * 2.0 + 0.8 * -1.0)
        assert band[r, c] == pytest.approx(expect, abs=0.1 * math.tan(math.radians(SLOPE_DEG)))
        assert np.isfinite(band).sum() > 0.8 * h.size
    laz = gis.write_laz(tmp_path / "cloud.laz", np.array([[2.0, -1.0, 0.0], [0.0, 0.0, 1.0]]), None, geo)
    las = laspy.read(tmp_path / "cloud.laz")
    assert horizontal_epsg(las.header.parse_crs()) == epsg == laz["epsg"]
    assert abs(las.x[0] - e) < 1e-3 and abs(las.y[0] - n) < 1e-3
    if GDAL:
        out = gdalinfo_clean(tmp_path / "dem.tif")
        assert "UPS" in out and "EGM96 height" in out
        # gdaldem measures grid metres: UPS's point scale k (0.9959 at 85° N: 2·0.994/(1 + sin φ)) steepens
        # the slope it sees by 1/k, which `grid_scale_factor` reports.
        k = info["grid_scale_factor"]
        seen = math.degrees(math.atan(math.tan(math.radians(SLOPE_DEG)) / k))
        assert abs(np.nanmedian(gdaldem_slope(tmp_path / "dem.tif", tmp_path / "s.tif")) - seen) < 0.05, (k, seen)


def test_the_local_grid_is_the_fallback_when_no_map_crs_can_be_built(tmp_path, monkeypatch, caplog):
    """Whatever PROJ cannot do for a site, the products are written (on {W}'s own grid) with a warning."""
    import rasterio

    def broken(lat, lon):
        raise ValueError("no projected CRS here")
    monkeypatch.setattr(gis, "map_crs", broken)
    h, grid, info, _ = write_plane(tmp_path, GEO)
    assert info["crs"] == "local" and "no projected CRS here" in info["warning"]
    with rasterio.open(tmp_path / "dem.tif") as d:
        assert "slopemap local map grid" in d.crs.to_wkt()
        np.testing.assert_array_equal(d.read(1), h.astype(np.float32))
    assert "local map grid" in caplog.text


@needs_gdal
def test_heights_above_mean_sea_level_carry_a_compound_crs_with_egm96(tmp_path):
    """UTM + EGM96 height (EPSG:5773) as one compound CRS: QGIS and gdalinfo show the vertical datum."""
    import laspy
    import rasterio

    _, _, info, _ = write_plane(tmp_path, GEO)
    assert info["vertical_crs"] == "EPSG:5773"
    with rasterio.open(tmp_path / "dem.tif") as d:
        assert horizontal_epsg(d.crs) == 32630 and vertical_epsg(d.crs) == 5773
    out = gdalinfo_clean(tmp_path / "dem.tif")
    assert "EGM96 height" in out and "UTM zone 30N" in out
    gis.write_laz(tmp_path / "cloud.laz", np.zeros((2, 3)), None, GEO)
    assert vertical_epsg(laspy.read(tmp_path / "cloud.laz").header.parse_crs()) == 5773
    # Heights relative to the take-off point have no datum: no vertical CRS, the tags say what they are.
    rel = {**GEO, "vertical_reference": "relative to the take-off point"}
    _, _, info, _ = write_plane(tmp_path / "x" if (tmp_path / "x").mkdir() is None else tmp_path, rel)
    assert info.get("vertical_crs") is None
    with rasterio.open(tmp_path / "x" / "dem.tif") as d:
        assert vertical_epsg(d.crs) is None and d.tags()["VERTICAL_REFERENCE"] == "relative to the take-off point"
    gdalinfo_clean(tmp_path / "x" / "dem.tif")


def _flight(images):
    from slopemap.pipeline.source import AttitudeInput, FlightInput

    return FlightInput("f", Path("."), images, None, AttitudeInput(0, 0, 0, None, None, None, "north", "none"), None)


def test_heights_are_above_mean_sea_level_where_the_photos_carry_gps_and_relative_altitude():
    """The take-off point's height above mean sea level is the median of (GPS altitude − relative
    altitude) over the photos; {W}'s z = 0 is then given above mean sea level, not only above take-off."""
    from slopemap.pipeline.source import ImageRecord

    rng = np.random.default_rng(1)
    rel = rng.uniform(18, 22, 12)
    gps = 40.0 + rel + rng.normal(0, 1.5, 12)  # the receiver's AMSL wanders by metres
    ims = [ImageRecord(f"{i}.jpg", i, None, 35.0, 139.0, float(a), float(r)) for i, (a, r) in enumerate(zip(gps, rel))]
    cw = np.column_stack([np.zeros((12, 2)), rel - 1.6])  # the machine origin 1.6 m above the take-off point
    pg = np.column_stack([np.zeros((12, 2)), rel])
    v = products._vertical(_flight(ims), cw, pg, None)
    assert v["vertical_reference"] == products.AMSL_REFERENCE == "above mean sea level (GPS, EGM96 assumed)"
    assert v["takeoff_height_m"] == pytest.approx(float(np.median(gps - rel)))
    assert v["origin_height_m"] == pytest.approx(1.6 + v["takeoff_height_m"])
    assert v["origin_height_above_takeoff_m"] == pytest.approx(1.6)
    # Relative altitude only (no usable GPS altitude): still relative to the take-off point.
    ims2 = [ImageRecord(im.name, im.index, None, 35.0, 139.0, 0.0, im.rel_alt_m) for im in ims]
    v2 = products._vertical(_flight(ims2), cw, pg, None)
    assert v2["vertical_reference"] == "relative to the take-off point" and v2["origin_height_m"] == pytest.approx(1.6)
    # GPS altitude only: the heights are the receiver's, above mean sea level.
    ims3 = [ImageRecord(im.name, im.index, None, 35.0, 139.0, im.alt_amsl_m, None) for im in ims]
    v3 = products._vertical(_flight(ims3), np.column_stack([np.zeros((12, 2)), gps - 41.6]),
                            np.column_stack([np.zeros((12, 2)), gps]), None)
    assert v3["vertical_reference"] == products.AMSL_REFERENCE and v3["origin_height_m"] == pytest.approx(41.6)


def test_dem_band_names_state_the_reference_in_plain_words():
    from slopemap.pipeline import terrain as T

    dem = T.Dem(np.zeros((3, 4)), np.ones((3, 4), int), 0.0, 1.0, 0.25)
    _, names, _, _ = products.dem_bands(dem, "height above the machine origin", {**GEO, "origin_height_m": 4.302})
    assert names[0].startswith("height above mean sea level (GPS, EGM96 assumed)") and "4.302 m" in names[0]
    assert " W " not in names[0] and "{W}" not in names[0] and "W at" not in names[0]


def test_a_map_not_tied_to_the_earth_stays_on_its_metric_grid(tmp_path):
    import rasterio
    from pyproj import CRS

    h, grid, info, _ = write_plane(tmp_path, None)
    with rasterio.open(tmp_path / "dem.tif") as d:
        assert d.crs is not None and d.crs.to_epsg() is None and "slopemap local map grid" in d.crs.to_wkt()
        assert "frame W" not in d.crs.to_wkt() and "{W}" not in str(d.tags())
        assert [a.unit_name for a in CRS.from_wkt(d.crs.to_wkt()).axis_info] == ["metre", "metre"]
        assert (d.transform.c, d.transform.f, d.transform.a) == (grid["x_min"], grid["y_max"], grid["cell_m"])
        np.testing.assert_array_equal(d.read(1), h.astype(np.float32))
    assert info["crs"] == "local" and info["vertical_reference"].startswith("relative")
    if GDAL:
        gdalinfo_clean(tmp_path / "dem.tif")
        assert abs(np.nanmedian(gdaldem_slope(tmp_path / "dem.tif", tmp_path / "s.tif")) - SLOPE_DEG) < 0.05


def test_the_laz_carries_its_crs_and_utm_points_to_the_millimetre(tmp_path):
    import laspy

    rng = np.random.default_rng(3)
    enu = np.column_stack([rng.uniform(-60, 60, 5000), rng.uniform(-60, 60, 5000), rng.uniform(-5, 8, 5000)])
    rgb = rng.integers(0, 256, (5000, 3), dtype=np.uint8)
    info = gis.write_laz(tmp_path / "cloud.laz", enu, rgb, GEO)
    las = laspy.read(tmp_path / "cloud.laz")
    assert horizontal_epsg(las.header.parse_crs()) == 32630 == info["epsg"]
    ref, _ = enu_to_utm_reference(enu, GEO)
    got = np.column_stack([las.x, las.y, las.z])
    # Horizontal: the tangent plane; vertical: {W} height + the origin's, not bent (d²/2R ≤ 0.6 mm here).
    assert np.abs(got[:, :2] - ref[:, :2]).max() < 1e-3
    assert np.abs(got[:, 2] - (enu[:, 2] + GEO["origin_height_m"])).max() <= 0.5e-3 + 1e-9
    np.testing.assert_array_equal(np.column_stack([las.red, las.green, las.blue]) // 257, rgb)
    assert list(las.header.scales) == [0.001] * 3 and np.all(np.abs(las.header.offsets - got.min(axis=0)) < 1)


def test_a_local_laz_keeps_w_coordinates_under_an_engineering_crs(tmp_path):
    import laspy

    enu = np.array([[1.0, 2.0, 3.0], [-4.25, 0.5, -0.125]])
    gis.write_laz(tmp_path / "c.laz", enu, None, None)
    las = laspy.read(tmp_path / "c.laz")
    np.testing.assert_allclose(np.column_stack([las.x, las.y, las.z]), enu, atol=1e-9)
    assert "slopemap local map grid" in las.header.parse_crs().to_wkt()


def test_the_ply_says_its_frame_and_units_and_still_reads_back(tmp_path):
    frame = {"W": "x east, y north, z up; origin at the machine frame's origin", "height": "height above the machine origin"}
    xyz, rgb = np.arange(12.0).reshape(4, 3), np.full((4, 3), 7)
    products.write_ply(tmp_path / "c.ply", xyz, rgb, products.ply_comments(frame, GEO))
    head = (tmp_path / "c.ply").read_bytes().split(b"end_header\n")[0].decode("ascii").splitlines()
    comments = [line for line in head if line.startswith("comment ")]
    assert any("x east, y north, z up" in c for c in comments) and any("metres" in c for c in comments)
    assert any("lat 50.816700000 lon -0.136100000" in c for c in comments)
    back, back_rgb = products.read_ply(tmp_path / "c.ply")
    np.testing.assert_array_equal(back, xyz) and np.testing.assert_array_equal(back_rgb, rgb)


# -- on a pipeline run's products ---------------------------------------------------------------------

def check_pipeline_products(out: Path, report: dict) -> dict:
    """dem.tif / slope.tif / cloud.laz of a processed flight, through rasterio, laspy, gdalinfo and gdaldem;
    returns the figures (for the caller's messages)."""
    import laspy
    import rasterio
    from pyproj import CRS

    georef = report.get("georeference") is not None
    with rasterio.open(out / "dem.tif") as d:
        assert {a.unit_name for a in CRS.from_wkt(d.crs.to_wkt()).axis_info} == {"metre"}  # E, N (and the height)
        assert d.nodata is not None and math.isnan(d.nodata)
        assert (horizontal_epsg(d.crs) or 0) // 100 in ((326, 327) if georef else (0,)), d.crs
        if georef and report["georeference"].get("vertical_reference") == GEO["vertical_reference"]:
            assert vertical_epsg(d.crs) == 5773, d.crs  # EGM96 height, a real vertical CRS
        assert "height" in d.descriptions[0] and d.units[0] == "m" and d.tags()["VERTICAL_REFERENCE"]
    with rasterio.open(out / "slope.tif") as s:
        ours = s.read(1)
        assert s.crs == d.crs and s.transform == d.transform and s.units == ("degree",)
    xyz, _ = products.read_ply(out / "cloud.ply")
    las = laspy.read(out / "cloud.laz")
    assert len(las.points) == len(xyz) and las.header.parse_crs() is not None
    if georef:
        assert horizontal_epsg(las.header.parse_crs()) == horizontal_epsg(d.crs)
        geo = report["georeference"]
        ref, _ = enu_to_utm_reference(xyz, geo)
        assert np.abs(np.column_stack([las.x, las.y]) - ref[:, :2]).max() < 1e-3
    figures = {"georeferenced": georef, "crs": str(horizontal_epsg(d.crs) or "local"),
               "vertical_crs": vertical_epsg(d.crs)}
    if not GDAL:
        pytest.skip("gdalinfo/gdaldem not installed (apt-get install gdal-bin; .ci/run does): rasterio and laspy checks passed")
    gdalinfo_clean(out / "dem.tif"), gdalinfo_clean(out / "slope.tif")
    theirs = gdaldem_slope(out / "dem.tif", out / "work" / "gdaldem-slope.tif")
    both = np.isfinite(theirs) & np.isfinite(ours)
    d = (theirs - ours)[both]
    figures.update(cells=int(both.sum()), median_gdaldem_deg=float(np.median(theirs[both])),
                   median_ours_deg=float(np.median(ours[both])), median_diff_deg=float(np.median(d)),
                   median_abs_diff_deg=float(np.median(np.abs(d))))
    # The slope of the map agrees; cell by cell the two differ by the DEM's noise (Horn's 3×3 differences
    # over 0.75 m against plane fits over 1.5 m: ±0.8° on the tiny site, unbiased).
    assert both.sum() > 1000 and abs(figures["median_gdaldem_deg"] - figures["median_ours_deg"]) <= 0.5, figures
    assert abs(figures["median_diff_deg"]) <= 0.5 and figures["median_abs_diff_deg"] < 1.5, figures
    print("gis products:", figures)
    return figures
