"""Products in {W}: point cloud (binary PLY), rasters (GeoTIFF or local TIFF + JSON), pictures, report.

Rasters are north-up (`terrain` stores them so): row 0 is the largest x, column 0 the largest y. A
GeoTIFF (EPSG:4326, written with `tifffile` and its GeoKeys) is written when the map is georeferenced
— {W} x points north (a compass yaw, or a map levelled from the GPS) and the photos carry GPS, which
places {W}'s origin on the Earth — otherwise a plain float32 TIFF with a JSON sidecar giving the grid in
{W}. Heights are metres above {W}'s origin: the machine's reference point on a marker-corrected map;
on a GPS-only map the take-off point (relative altitudes) or the GPS altitude datum (`map_frame`).

The pictures are drawn by `pictures`, the page by `report_html`.
"""

from __future__ import annotations

import json
import math
import zipfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..core import atomic
from . import terrain as T
from .errors import InputError
from .pictures import pictures, png_bytes
from .source import EARTH_RADIUS_M, FlightInput
from .stages import StageRunner

__all__ = ["ProductsResult", "georeference", "load_dem", "map_frame", "read_ply", "run", "write_ply", "write_raster"]


# -- point clouds -----------------------------------------------------------------------------------

def write_ply(path: Path, xyz: np.ndarray, rgb: np.ndarray | None = None) -> None:
    xyz = np.asarray(xyz, dtype=np.float64)
    n = len(xyz)
    fields = [("x", "<f8"), ("y", "<f8"), ("z", "<f8")]
    header = ["ply", "format binary_little_endian 1.0", f"element vertex {n}",
              "property double x", "property double y", "property double z"]
    if rgb is not None:
        fields += [("red", "u1"), ("green", "u1"), ("blue", "u1")]
        header += ["property uchar red", "property uchar green", "property uchar blue"]
    header.append("end_header")
    arr = np.empty(n, dtype=fields)
    arr["x"], arr["y"], arr["z"] = xyz[:, 0], xyz[:, 1], xyz[:, 2]
    if rgb is not None:
        rgb = np.asarray(rgb).astype(np.uint8)
        arr["red"], arr["green"], arr["blue"] = rgb[:, 0], rgb[:, 1], rgb[:, 2]
    with atomic.atomic_path(path) as tmp, open(tmp, "wb") as f:
        f.write(("\n".join(header) + "\n").encode("ascii"))
        f.write(arr.tobytes())


def read_ply(path: Path) -> tuple[np.ndarray, np.ndarray | None]:
    """Reads what `write_ply` writes (binary little-endian vertices)."""
    data = Path(path).read_bytes()
    end = data.index(b"end_header\n") + len(b"end_header\n")
    lines = data[:end].decode("ascii").splitlines()
    n = next(int(l.split()[2]) for l in lines if l.startswith("element vertex"))
    types = {"double": "<f8", "float": "<f4", "uchar": "u1"}
    fields = [(l.split()[2], types[l.split()[1]]) for l in lines if l.startswith("property")]
    arr = np.frombuffer(data[end:], dtype=fields, count=n)
    xyz = np.column_stack([arr["x"], arr["y"], arr["z"]]).astype(float)
    rgb = np.column_stack([arr["red"], arr["green"], arr["blue"]]) if "red" in arr.dtype.names else None
    return xyz, rgb


# -- rasters ----------------------------------------------------------------------------------------

def write_raster(path: Path, grid: np.ndarray, dem: T.Dem, *, geo: dict | None, description: str,
                 bands: list[str] | None = None) -> dict:
    """Write a float32 raster (several bands: `grid` (bands, rows, cols), named in `bands`); returns
    what was written (for the report)."""
    data = np.asarray(grid, dtype=np.float32)
    info = {"file": path.name, "description": description, "cell_m": dem.cell_m, "rows": int(data.shape[-2]),
            "cols": int(data.shape[-1]), "frame": "W", "x_max": dem.x_max, "y_max": dem.y_max,
            "layout": "north-up: row i at x = x_max - (i + 0.5) cell, column j at y = y_max - (j + 0.5) cell",
            "nodata": "NaN"}
    if bands:
        info["bands"] = bands
    try:
        import tifffile
    except ImportError:
        tifffile = None
    if tifffile is not None and geo is not None:
        lat0, lon0 = geo["lat_deg"], geo["lon_deg"]
        # Grid corner (x_max, y_max) in {W} → geodetic; {W} x north, y west (so −y is east).
        cx, cy = dem.x_max + geo["dx_m"], dem.y_max + geo["dy_m"]
        lat = lat0 + math.degrees(cx / geo["earth_radius_m"])
        lon = lon0 - math.degrees(cy / (geo["earth_radius_m"] * math.cos(math.radians(lat0))))
        dlat = math.degrees(dem.cell_m / geo["earth_radius_m"])
        dlon = math.degrees(dem.cell_m / (geo["earth_radius_m"] * math.cos(math.radians(lat0))))
        geokeys = [1, 1, 0, 4,
                   1024, 0, 1, 2,      # GTModelTypeGeoKey = geographic
                   1025, 0, 1, 1,      # GTRasterTypeGeoKey = PixelIsArea
                   2048, 0, 1, 4326,   # GeographicTypeGeoKey = WGS 84
                   2054, 0, 1, 9102]   # GeogAngularUnitsGeoKey = degree
        extratags = [(33550, 12, 3, (dlon, dlat, 0.0), False),
                     (33922, 12, 6, (0.0, 0.0, 0.0, lon, lat, 0.0), False),
                     (34735, 3, len(geokeys), tuple(geokeys), False),
                     (42113, 2, 4, "nan", False)]
        with atomic.atomic_path(path) as tmp:
            tifffile.imwrite(tmp, data, extratags=extratags, description=description, compression=None,
                             **_band_layout(data))
        info.update(geotiff=True, crs="EPSG:4326", corner_lat_deg=lat, corner_lon_deg=lon)
    elif tifffile is not None:
        with atomic.atomic_path(path) as tmp:
            tifffile.imwrite(tmp, data, description=description, **_band_layout(data))
        info["geotiff"] = False
    else:
        import cv2

        with atomic.atomic_path(path) as tmp:
            if not cv2.imwrite(str(tmp), data if data.ndim == 2 else np.ascontiguousarray(np.moveaxis(data, 0, -1))):
                raise OSError(f"{path}: OpenCV could not write the raster")
        info["geotiff"] = False
    side = path.with_suffix(".json")
    atomic.write_text(side, json.dumps(info, indent=1))
    return info


def _band_layout(data: np.ndarray) -> dict:
    """Several bands as one page of separate planes: what GDAL and QGIS read as bands 1, 2, …"""
    return {"photometric": "minisblack", "planarconfig": "separate"} if data.ndim == 3 else {}


def dem_bands(dem: T.Dem, height: str = "height above the machine origin") -> tuple[np.ndarray, list[str] | None]:
    """dem.tif's bands: the heights (`height` says above what) and, where computed, the confidence band
    (`terrain.CONFIDENCE_LEGEND`)."""
    if dem.confidence is None:
        return dem.heights, None
    return (np.stack([dem.heights, dem.confidence.astype(np.float32)]),
            [f"{height} [m] (NaN: no data)", "confidence: " + T.CONFIDENCE_LEGEND])


# -- the products stage -----------------------------------------------------------------------------

@dataclass(frozen=True)
class ProductsResult:
    georeference: dict | None
    files: dict
    """``report.json`` → ``products``: the rasters written, the cloud and the model."""
    pictures: dict[str, bytes] = field(default_factory=dict)
    """map, slope, traversability as PNG bytes (also written as DIR/<name>.png)."""


def map_frame(method: str, flight: FlightInput) -> dict:
    """What {W} is for this map, for the labels: {"north_up", "height" (what a DEM height is above), "W"}.

    Marker-corrected: the machine's frame levelled by its attitude, x north only when the yaw is a compass
    heading, heights above the machine origin. GPS-only (`correction.run_gps`): x north, y west from the
    GPS whatever attitude was given, the horizontal origin at the photos' mean fix (the georeference's
    lat/lon), heights above `FlightInput.height_datum` (the take-off point, or the GPS altitude datum).
    """
    if method == "gps":
        height = "height above " + flight.height_datum
        return {"north_up": True, "height": height,
                "W": "x north, y west, z up, from the photos' GPS (not marker-corrected); horizontal origin at "
                     f"the photos' mean GPS position (georeference lat/lon); z = 0 at {flight.height_datum}"}
    north = flight.attitude.yaw_reference == "north"
    x = "north" if north else "the machine's heading (yaw given/unknown)"
    return {"north_up": north, "height": "height above the machine origin",
            "W": "z up against gravity; x " + x + "; origin at the machine frame's origin"}


def georeference(flight: FlightInput, rec, north_up: bool, height_datum: str | None = None) -> dict | None:
    """Where {W}'s origin is on the Earth, from the photos' GPS against their positions in {W}.

    Only for a north-up {W} (a compass yaw, or a map levelled from the GPS itself)."""
    if not north_up or not flight.has_gps:
        return None
    ok, pos = flight.local_positions()
    names = [im.name for im, g in zip(flight.images, ok) if g]
    by_name = {rec.image(i).name: rec.image(i) for i in rec.reg_image_ids()}
    pairs = [(by_name[n].projection_center(), p) for n, p in zip(names, pos) if n in by_name]
    if len(pairs) < 3:
        return None
    cw = np.array([a for a, _ in pairs])
    pg = np.array([b for _, b in pairs])
    d = pg[:, :2] - cw[:, :2]
    off = np.median(d, axis=0)
    lat0, lon0, _alt0 = flight.geo_origin()
    # 2D rotation between {W} and GPS, as a check of the compass heading.
    a = cw[:, :2] - cw[:, :2].mean(axis=0)
    b = pg[:, :2] - pg[:, :2].mean(axis=0)
    ang = math.degrees(math.atan2(float(np.sum(a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0])), float(np.sum(a * b))))
    geo = {"lat_deg": lat0, "lon_deg": lon0, "dx_m": float(off[0]), "dy_m": float(off[1]),
           "earth_radius_m": EARTH_RADIUS_M, "heading_vs_gps_deg": ang,
           "gps_residual_rms_m": float(np.sqrt(np.mean(np.sum((d - off) ** 2, axis=1))))}
    if height_datum:
        geo["height_datum"] = height_datum
    return geo


def write_dem(path: Path, dem: T.Dem, sm: T.SlopeMap) -> None:
    """DIR/dem.npz: the DEM and its slope, what `slopemap measure` reads back (`load_dem`); with the
    per-cell ``confidence`` band (uint8, `terrain.CONFIDENCE_LEGEND`) where it was computed."""
    extra = {} if dem.confidence is None else {"confidence": dem.confidence}
    with atomic.atomic_path(path) as tmp:
        np.savez_compressed(tmp, heights=dem.heights, counts=dem.counts, x_max=dem.x_max,
                            y_max=dem.y_max, cell_m=dem.cell_m, slope_deg=sm.slope_deg, aspect_deg=sm.aspect_deg,
                            **extra)


DEM_KEYS = ("heights", "counts", "x_max", "y_max", "cell_m", "slope_deg")


def load_dem(out_dir) -> tuple[T.Dem, np.ndarray]:
    """The DEM and slope grid of a processed map; `InputError` (one line) for a missing or foreign file."""
    path = Path(out_dir) / "dem.npz"
    try:
        with np.load(path, allow_pickle=False) as d:
            missing = [k for k in DEM_KEYS if k not in d.files]
            if missing:
                raise InputError(f"{path}: not a slopemap DEM (no {', '.join(missing)})", code="bad_dem")
            arrays = {k: np.asarray(d[k]) for k in DEM_KEYS}
    except FileNotFoundError:
        raise InputError(f"{path}: no DEM here (run `slopemap process` first)", code="no_dem") from None
    except OSError as e:
        raise InputError(f"{path}: cannot read: {e.strerror or e}", code="bad_dem") from None
    except (ValueError, EOFError, zipfile.BadZipFile):  # what np.load says of bytes that are no .npz
        # (numpy's own words for random bytes are advice to allow pickles: never for a DEM.)
        raise InputError(f"{path}: not a DEM written by slopemap (not a readable .npz file)",
                         code="bad_dem") from None
    return _dem_from_arrays(arrays, path)


def _dem_from_arrays(a: dict[str, np.ndarray], path: Path) -> tuple[T.Dem, np.ndarray]:
    h, counts, slope = a["heights"], a["counts"], a["slope_deg"]
    scalars = [a[k] for k in ("x_max", "y_max", "cell_m")]
    if h.ndim != 2 or counts.shape != h.shape or slope.shape != h.shape or not all(
            np.issubdtype(x.dtype, np.number) for x in (h, counts, slope, *scalars)):
        raise InputError(f"{path}: not a slopemap DEM (heights, counts and slope_deg must be numeric grids of "
                         "one shape)", code="bad_dem")
    if any(x.size != 1 for x in scalars):
        raise InputError(f"{path}: not a slopemap DEM (x_max, y_max, cell_m must be numbers)", code="bad_dem")
    x_max, y_max, cell = (float(x.reshape(())) for x in scalars)
    if not (math.isfinite(x_max) and math.isfinite(y_max) and math.isfinite(cell) and cell > 0):
        raise InputError(f"{path}: not a slopemap DEM (x_max {x_max}, y_max {y_max}, cell_m {cell})", code="bad_dem")
    return T.Dem(h.astype(float), counts, x_max, y_max, cell), slope.astype(float)


def run(conf: dict, flight: FlightInput, rec, terrain, marker_quads_w: np.ndarray, out_dir: Path,
        stages: StageRunner, method: str = "markers") -> ProductsResult:
    """Write the cloud, the rasters (GeoTIFF when georeferenced), dem.npz and the pictures into `out_dir`.

    `method`: the correction's ("markers" or "gps"), which decides what {W} is (`map_frame`)."""
    out = Path(out_dir)
    with stages.timed("products"):
        write_ply(out / "cloud.ply", terrain.xyz, terrain.rgb)
        frame = map_frame(method, flight)
        geo = georeference(flight, rec, frame["north_up"], frame["height"])
        dem, sm = terrain.dem, terrain.slope
        grid, bands = dem_bands(dem, frame["height"])
        files = {"dem": write_raster(out / "dem.tif", grid, dem, geo=geo, bands=bands,
                                     description=f"DEM: {frame['height']} [m], frame W"
                                     + ("; band 2: confidence " + T.CONFIDENCE_LEGEND if bands else "")),
                 "slope": write_raster(out / "slope.tif", sm.slope_deg, dem, geo=geo,
                                       description=f"slope [deg], plane fits over {sm.window_m:.2f} m"),
                 "cloud": "cloud.ply", "model": "model/"}
        write_dem(out / "dem.npz", dem, sm)
        pngs = {}
        for name, img in pictures(terrain, marker_quads_w, conf["products"]["picture_max_px"]).items():
            pngs[name] = png_bytes(img)
            atomic.write_bytes(out / f"{name}.png", pngs[name])
    return ProductsResult(geo, files, pngs)
