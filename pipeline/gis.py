"""Products a GIS opens as they are: GeoTIFF rasters in the site's UTM zone and a LAZ point cloud with its CRS.

The map CRS (`map_crs`) is the site's WGS 84 UTM zone, or beyond the zones (north of 84° N, south of
80° S) the Universal Polar Stereographic CRS (EPSG:5041/5042); should PROJ give none, the products are
still written, on the local grid, with a warning (``warning`` in what is returned). Heights above mean
sea level (`AMSL_REFERENCE`, from the photos' GPS) make the CRS a compound one, the map CRS + EGM96
height (EPSG:5773): GDAL writes it as GeoTIFF vertical keys without a warning and QGIS shows the
datum; heights relative to the take-off point or the map origin name no datum and are stated in the
``VERTICAL_REFERENCE`` tag alone.

{W} is east-north-up in metres. Where the map is tied to the Earth (a `geo` dict with `origin_lat_deg`,
`origin_lon_deg`: the WGS 84 position of {W}'s origin), {W}'s horizontal plane is described to PROJ as an
azimuthal-equidistant projection centred on that origin (`local_crs`). Over a site that is the tangent
plane, save for the height factor every projection has: distances on the ellipsoid are shorter than
at height h above it by h/R (1.6e-4 per km of height). For a site within 20 m of the ellipsoid a point
of the tangent plane 100 m from the origin lands within 0.31 mm of its {W} easting/northing
(tests/test_gis_products.py measures it against PROJ's topocentric conversion). Heights are not bent to
the ellipsoid: a {W} height differs from the height above the ellipsoid's curved surface by d²/2R
(0.8 mm at 100 m from the origin). What the map CRS does to distances (UTM's point scale times the
height factor) is reported as `grid_scale_factor` (grid metres per ground metre at {W}'s origin).

Rasters are reprojected (GDAL's warper through rasterio, bilinear for continuous bands, nearest for
classes) onto a north-up grid of the site's UTM zone with the same cell size, snapped to whole cells of
the zone so that two rasters of one map share their grid, and written as a cloud-optimised GeoTIFF
(deflate, tiled). Without a georeference they stay on {W}'s own grid, in a local engineering CRS
("slopemap local map grid", metres, east/north axes), so GIS tools still measure metres and slopes.
Tags and band names use plain words ("the map origin": {W}'s origin), not the pipeline's {W}.
"""

from __future__ import annotations

import logging
import math
from pathlib import Path

import numpy as np

from ..core import atomic, geodesy

__all__ = ["AMSL_REFERENCE", "local_crs", "map_crs", "utm_crs", "enu_to_map", "write_geotiff", "write_laz"]

LOCAL_WKT = ('ENGCRS["slopemap local map grid (east-north-up)",EDATUM["map origin"],CS[Cartesian,2],'
             'AXIS["easting (E)",east,ORDER[1],LENGTHUNIT["metre",1]],'
             'AXIS["northing (N)",north,ORDER[2],LENGTHUNIT["metre",1]]]')
"""The CRS of a map not tied to the Earth: metres east and north of the map's origin."""

AMSL_REFERENCE = "above mean sea level (GPS, EGM96 assumed)"
"""The vertical reference of GPS altitudes: receivers (DJI EXIF, MAVLink's ``alt``) give height above
mean sea level on their own geoid, EGM96 for most; heights in it get EGM96 height (EPSG:5773) as the
vertical part of a compound CRS."""

EGM96_HEIGHT = 5773
_log = logging.getLogger(__name__)


def _tied(geo: dict | None) -> bool:
    return bool(geo) and geo.get("origin_lat_deg") is not None and geo.get("origin_lon_deg") is not None


def local_crs(geo: dict):
    """{W}'s horizontal plane as a PROJ CRS: azimuthal equidistant on WGS 84 centred on {W}'s origin."""
    from pyproj import CRS

    return CRS.from_proj4(geodesy.plane_proj(geo["origin_lat_deg"], geo["origin_lon_deg"]))


def utm_crs(lat_deg: float, lon_deg: float):
    """The WGS 84 UTM zone holding this point, from PROJ's database (its areas of use are the plain 6° zones:
    no Norway or Svalbard exceptions); ValueError beyond 84° N and 80° S, where no zone is defined."""
    from pyproj import CRS
    from pyproj.aoi import AreaOfInterest
    from pyproj.database import query_utm_crs_info

    infos = query_utm_crs_info(datum_name="WGS 84", area_of_interest=AreaOfInterest(lon_deg, lat_deg, lon_deg, lat_deg))
    if not infos:
        raise ValueError(f"no WGS 84 UTM zone holds lat {lat_deg}, lon {lon_deg} (polar site?)")
    # Several zones touch a point on a zone edge: take the one whose central meridian is nearest.
    def off_centre(i):
        zone = int(i.code) % 100
        return abs(((lon_deg - (zone * 6 - 183)) + 180) % 360 - 180)
    return CRS.from_epsg(int(min(infos, key=off_centre).code))


def map_crs(lat_deg: float, lon_deg: float):
    """The projected CRS of a site: its UTM zone, or beyond the zones (north of 84° N, south of 80° S) the
    Universal Polar Stereographic CRS, EPSG:5041 (north) / 5042 (south), with east/north axes."""
    from pyproj import CRS

    try:
        return utm_crs(lat_deg, lon_deg)
    except ValueError:
        if abs(lat_deg) < 79.5:
            raise
        return CRS.from_epsg(5041 if lat_deg > 0 else 5042)


def _vertical(geo: dict | None) -> dict:
    """What the heights are above, for tags and report.json."""
    if not _tied(geo):
        return {"vertical_reference": (geo or {}).get("vertical_reference") or "relative to the map origin",
                "origin_height_m": None}
    h, t = geo.get("origin_height_m"), geo.get("takeoff_height_m")
    out = {"vertical_reference": geo.get("vertical_reference") or "relative to the map origin",
           "origin_height_m": None if h is None else float(h)}
    if t is not None:
        out["takeoff_height_m"] = float(t)
    return out


def _with_vertical(crs, vert: dict):
    """`crs` with EGM96 height as its vertical part where the heights are above mean sea level
    (`AMSL_REFERENCE`) and the map's zero has a height in it; else `crs` alone (heights relative to the
    take-off point or the map origin have no datum a CRS could name: the tags say what they are)."""
    from pyproj import CRS
    from pyproj.crs import CompoundCRS

    if vert["vertical_reference"] != AMSL_REFERENCE or vert["origin_height_m"] is None:
        return crs
    v = CRS.from_epsg(EGM96_HEIGHT)
    return CompoundCRS(name=f"{crs.name} + {v.name}", components=[crs, v])


def _site_crs(geo: dict):
    """(map CRS, None), or (None, warning) when PROJ cannot give one for the site: the products then stay
    on the local grid rather than being lost."""
    try:
        return map_crs(float(geo["origin_lat_deg"]), float(geo["origin_lon_deg"])), None
    except Exception as e:  # noqa: BLE001 - any PROJ failure: keep the map on its local grid
        msg = (f"no projected CRS for the site at lat {geo['origin_lat_deg']}, lon {geo['origin_lon_deg']} ({e}); "
               "the rasters and the cloud are written on the local map grid (metres east/north of the map origin)")
        _log.warning(msg)
        return None, msg


def enu_to_map(xyz_w: np.ndarray, geo: dict | None) -> tuple[np.ndarray, object, dict]:
    """{W} points (x east, y north, z up) → (points in the map CRS, that CRS (pyproj), origin info).

    Tied to the Earth: easting/northing in the site's UTM zone (UPS near the poles, `map_crs`), and
    z + `origin_height_m` where that is known (heights in `vertical_reference`; the CRS compound with
    EGM96 height where that is mean sea level); otherwise, or when PROJ has no CRS for the site (with
    a ``warning``), {W} itself in `LOCAL_WKT`."""
    from pyproj import CRS, Proj, Transformer

    xyz = np.asarray(xyz_w, dtype=np.float64).reshape(-1, 3)
    vert = _vertical(geo)
    crs, warning = _site_crs(geo) if _tied(geo) else (None, None)
    if crs is None:
        local = {"crs": "local", **vert, **({"warning": warning} if warning else {})}
        return xyz.copy(), CRS.from_wkt(LOCAL_WKT), local
    tr = Transformer.from_crs(local_crs(geo), crs, always_xy=True)
    e, n = tr.transform(xyz[:, 0], xyz[:, 1])
    e0, n0 = tr.transform(0.0, 0.0)
    dz = vert["origin_height_m"] or 0.0
    k = Proj(crs).get_factors(geo["origin_lon_deg"], geo["origin_lat_deg"]).meridional_scale
    full = _with_vertical(crs, vert)
    origin = {"crs": crs.to_string(), "crs_name": crs.name, "utm_zone": crs.utm_zone, "epsg": crs.to_epsg(),
              "vertical_crs": f"EPSG:{EGM96_HEIGHT}" if full is not crs else None,
              "grid_scale_factor": round(k * 6_371_000.0 / (6_371_000.0 + dz), 7),
              "origin_lat_deg": float(geo["origin_lat_deg"]), "origin_lon_deg": float(geo["origin_lon_deg"]),
              "origin_easting_m": float(e0), "origin_northing_m": float(n0), **vert}
    if geo.get("north"):
        origin["north"] = geo["north"]
    return np.column_stack([e, n, xyz[:, 2] + dz]), full, origin


# -- rasters ----------------------------------------------------------------------------------------

def _utm_grid(src_crs, dst_crs, shape: tuple[int, int], x_min: float, y_max: float, cell_m: float):
    """The north-up UTM grid covering the {W} grid: same cell, edges on whole cells of the zone."""
    from rasterio.transform import from_origin
    from rasterio.warp import transform_bounds

    rows, cols = shape
    left, bottom, right, top = transform_bounds(src_crs, dst_crs, x_min, y_max - rows * cell_m,
                                                x_min + cols * cell_m, y_max, densify_pts=21)
    left, bottom = math.floor(left / cell_m) * cell_m, math.floor(bottom / cell_m) * cell_m
    right, top = math.ceil(right / cell_m) * cell_m, math.ceil(top / cell_m) * cell_m
    return from_origin(left, top, cell_m, cell_m), (round((top - bottom) / cell_m), round((right - left) / cell_m))


def _reproject(bands: np.ndarray, src_transform, src_crs, dst_transform, dst_crs, dst_shape, resampling,
               nodata: float) -> np.ndarray:
    from rasterio.warp import Resampling, reproject

    out = np.full((len(bands),) + tuple(dst_shape), nodata, np.float32)
    for i, band in enumerate(bands):
        reproject(band, out[i], src_transform=src_transform, src_crs=src_crs, src_nodata=nodata,
                  dst_transform=dst_transform, dst_crs=dst_crs, dst_nodata=nodata,
                  resampling=Resampling[resampling[i]])
    return out


def write_geotiff(path: Path, bands: np.ndarray, *, x_min: float, y_max: float, cell_m: float, geo: dict | None,
                  band_names: list[str], units: list[str], nodata: float = math.nan, description: str,
                  resampling: list[str] | None = None) -> dict:
    """Write `bands` ((bands, rows, cols) or (rows, cols), float32, row 0 the north edge at `y_max`,
    column 0 the west edge at `x_min`, {W} metres) as a GeoTIFF; returns what was written (for
    report.json): CRS, UTM zone and EPSG code, bounds, grid, bands and units, vertical reference and
    the map position of {W}'s origin.

    `resampling`: per band, "bilinear" (heights, slopes: the default) or "nearest" (classes, confidence)."""
    import rasterio
    from rasterio.crs import CRS as RioCRS
    from rasterio.transform import from_origin

    data = np.asarray(bands, dtype=np.float32)
    data = data[None] if data.ndim == 2 else data
    if len(band_names) != len(data) or len(units) != len(data):
        raise ValueError(f"{path.name}: {len(data)} bands but {len(band_names)} names and {len(units)} units")
    resampling = resampling or ["bilinear"] * len(data)
    src_t = from_origin(x_min, y_max, cell_m, cell_m)
    _, crs, origin = enu_to_map(np.zeros((1, 3)), geo)
    if origin["crs"] != "local":
        # Warped horizontally (2D to 2D: GDAL must not touch the heights), written with the full CRS.
        src_crs = RioCRS.from_wkt(local_crs(geo).to_wkt())
        flat = RioCRS.from_wkt(crs.sub_crs_list[0].to_wkt()) if crs.is_compound else RioCRS.from_wkt(crs.to_wkt())
        dst_t, shape = _utm_grid(src_crs, flat, data.shape[1:], x_min, y_max, cell_m)
        data = _reproject(data, src_t, src_crs, dst_t, flat, shape, resampling, nodata)
        dst_crs = RioCRS.from_wkt(crs.to_wkt())
    else:
        dst_crs, dst_t = RioCRS.from_wkt(LOCAL_WKT), src_t
    tags = _dataset_tags(description, origin)
    profile = dict(driver="COG", width=data.shape[2], height=data.shape[1], count=len(data), dtype="float32",
                   crs=dst_crs, transform=dst_t, nodata=nodata, compress="deflate", predictor="YES", blocksize=256)
    with atomic.atomic_path(path) as tmp, rasterio.open(tmp, "w", **profile) as dst:
        dst.write(data)
        dst.update_tags(**tags)
        for i, (name, unit) in enumerate(zip(band_names, units), start=1):
            dst.set_band_description(i, name)
            dst.set_band_unit(i, unit)
    info = _raster_info(path, data, dst_t, cell_m, origin, description)
    return {**info, "bands": list(band_names), "units": list(units), "resampling": resampling}


def _dataset_tags(description: str, origin: dict) -> dict:
    """GDAL metadata: the description (written once: TIFFTAG_IMAGEDESCRIPTION), the vertical reference and
    where the map's origin (the (0, 0, 0) of its local east-north-up coordinates) is: plain names for a
    GIS user, e.g. ``MAP_ORIGIN_HEIGHT_M`` (its height in ``VERTICAL_REFERENCE``), ``TAKEOFF_HEIGHT_M``."""
    tags = {"TIFFTAG_IMAGEDESCRIPTION": description, "TIFFTAG_SOFTWARE": "slopemap",
            "VERTICAL_REFERENCE": origin["vertical_reference"],
            "LOCAL_AXES": "x east, y north, z up, metres from the map origin"}
    if origin.get("origin_height_m") is not None:
        tags["MAP_ORIGIN_HEIGHT_M"] = f"{origin['origin_height_m']:.4f}"
    if origin.get("takeoff_height_m") is not None:
        tags["TAKEOFF_HEIGHT_M"] = f"{origin['takeoff_height_m']:.4f}"
    if origin["crs"] != "local":
        tags.update(MAP_ORIGIN_LAT_DEG=f"{origin['origin_lat_deg']:.9f}",
                    MAP_ORIGIN_LON_DEG=f"{origin['origin_lon_deg']:.9f}",
                    MAP_ORIGIN_EASTING_M=f"{origin['origin_easting_m']:.4f}",
                    MAP_ORIGIN_NORTHING_M=f"{origin['origin_northing_m']:.4f}")
    if origin.get("north"):
        tags["MAP_NORTH"] = origin["north"]
    return tags


def _raster_info(path: Path, data: np.ndarray, t, cell_m: float, origin: dict, description: str) -> dict:
    rows, cols = data.shape[1:]
    left, top = t.c, t.f
    return {"file": path.name, "description": description, "format": "GeoTIFF (cloud-optimised, deflate)",
            "geotiff": True, **origin, "cell_m": cell_m, "rows": int(rows), "cols": int(cols),
            "bounds": {"left": left, "bottom": top - rows * cell_m, "right": left + cols * cell_m, "top": top},
            "nodata": "NaN"}


# -- point clouds -----------------------------------------------------------------------------------

def write_laz(path: Path, xyz_w: np.ndarray, rgb: np.ndarray | None, geo: dict | None) -> dict:
    """Write {W} points as LAZ 1.4 (point format 7: xyz + RGB), 1 mm scale, offsets at the data's whole
    metres, the CRS as a WKT VLR: UTM where the map is tied to the Earth (`enu_to_map`), else the local
    engineering CRS. Returns what was written (for report.json)."""
    import laspy

    pts, crs, origin = enu_to_map(xyz_w, geo)
    header = laspy.LasHeader(point_format=7, version="1.4")
    header.scales = np.array([0.001, 0.001, 0.001])
    header.offsets = np.floor(pts.min(axis=0)) if len(pts) else np.zeros(3)
    header.add_crs(crs)
    header.generating_software = "slopemap"
    las = laspy.LasData(header)
    las.x, las.y, las.z = pts[:, 0], pts[:, 1], pts[:, 2]
    if rgb is not None and len(pts):
        c = np.asarray(rgb).astype(np.uint16) * 257  # 8-bit → LAS's 16-bit colour
        las.red, las.green, las.blue = c[:, 0], c[:, 1], c[:, 2]
    with atomic.atomic_path(path) as tmp:
        las.write(str(tmp), laz_backend=laspy.LazBackend.Lazrs)
    return {"file": path.name, "format": "LAZ 1.4, point format 7", "points": int(len(pts)), "scale_m": 0.001,
            **origin}
