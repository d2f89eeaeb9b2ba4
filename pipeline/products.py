"""Products in {W}: point cloud (binary PLY with frame comments, and LAZ), rasters (GeoTIFF + JSON), pictures, report.

Rasters are north-up (`terrain` stores them so): {W} is east-north-up, row 0 the north edge, column 0
the west edge. `gis` writes them: reprojected into the site's UTM zone when the map is georeferenced
({W}'s y axis points north, `map_frame`, and the photos carry GPS, which places {W}'s origin on the
Earth), otherwise on {W}'s own metric grid in a local engineering CRS. Heights are metres above {W}'s
origin (the machine's reference point on a marker-corrected map; on a GPS-only map the take-off point or
the GPS altitude datum, `map_frame`), or in the georeference's vertical reference where it gives {W}'s
origin a height: above mean sea level where the photos carry GPS altitude (`_vertical`), and the
GeoTIFFs then carry EGM96 height as the vertical part of their CRS.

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
from . import gis
from . import scene
from . import terrain as T
from .errors import InputError
from . import correct
from .correct import North
from .source import FlightInput, geodetic_from_enu
from .pictures import pictures, png_bytes
from .stages import StageRunner

__all__ = ["ProductsResult", "cell_sigma", "georeference", "load_dem", "map_frame", "read_ply", "run", "write_ply", "write_raster"]


# -- point clouds -----------------------------------------------------------------------------------

def write_ply(path: Path, xyz: np.ndarray, rgb: np.ndarray | None = None, comments: list[str] = ()) -> None:
    """Binary little-endian PLY; `comments` become header ``comment`` lines (frame, units, origin: what a
    reader of the bare file needs, since PLY itself has no CRS)."""
    xyz = np.asarray(xyz, dtype=np.float64)
    n = len(xyz)
    fields = [("x", "<f8"), ("y", "<f8"), ("z", "<f8")]
    header = ["ply", "format binary_little_endian 1.0"]
    header += ["comment " + " ".join(c.encode("ascii", "replace").decode().split()) for c in comments]
    header += [f"element vertex {n}", "property double x", "property double y", "property double z"]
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

def _enu_grid(dem: T.Dem) -> tuple[float, float, float]:
    """(x_min, y_max, cell_m) of the DEM grid in east-north-up {W}: the west edge's easting, the north
    edge's northing."""
    return dem.x_min, dem.y_max, dem.cell_m


def write_raster(path: Path, grid: np.ndarray, dem: T.Dem, *, geo: dict | None, description: str,
                 bands: list[str] | None = None, units: list[str] | None = None,
                 resampling: list[str] | None = None) -> dict:
    """Write a float32 raster on the DEM's grid (several bands: `grid` (bands, rows, cols), named in
    `bands`) as a GeoTIFF (`gis.write_geotiff`: the UTM zone when georeferenced, else {W}'s local grid),
    with a JSON sidecar of the same facts; returns them (for the report)."""
    data = np.asarray(grid, dtype=np.float32)
    n = 1 if data.ndim == 2 else len(data)
    names = bands or [description]
    x_min, y_max, cell = _enu_grid(dem)
    info = gis.write_geotiff(path, data, x_min=x_min, y_max=y_max, cell_m=cell, geo=geo, band_names=names,
                             units=units or ["m"] * n, description=description, resampling=resampling)
    info.update(frame="local east-north-up map grid", grid_w={"x_min": x_min, "y_max": y_max, "cell_m": cell,
                                                   "rows": int(data.shape[-2]), "cols": int(data.shape[-1])})
    atomic.write_text(path.with_suffix(".json"), json.dumps(info, indent=1))
    return info


def dem_bands(dem: T.Dem, height: str = "height above the machine origin",
              geo: dict | None = None) -> tuple[np.ndarray, list[str], list[str], list[str]]:
    """dem.tif's bands, names, units and resampling: the heights (`height` says above what; shifted into
    the georeference's vertical reference where `origin_height_m` is known, the name saying the map
    origin's height in it) and, where computed, the confidence band (`terrain.CONFIDENCE_LEGEND`,
    resampled nearest: it is a class).

    The confidence stays a float32 band of dem.tif rather than a uint8 ``confidence.tif``: it is read cell
    by cell beside the height it qualifies (one file, one grid, GDAL allows one data type per file), and
    every value 0–3 is a class ("0 empty" included), so a uint8 file would need a nodata value outside
    the classes (255) for the cells the UTM grid adds around the map, where this band has NaN like the
    heights; 4 bytes a cell of a deflated, mostly constant band cost little."""
    h0 = (geo or {}).get("origin_height_m")
    heights = dem.heights if h0 is None else dem.heights + h0
    if h0 is not None:
        ref = (geo.get("vertical_reference") or "").strip()
        height = f"height {ref}; the map origin at {h0:.3f} m" if ref else f"height; the map origin at {h0:.3f} m"
    names, units, how = [f"{height} [m] (NaN: no data)"], ["m"], ["bilinear"]
    if dem.confidence is None:
        return heights[None], names, units, how
    return (np.stack([heights, dem.confidence.astype(np.float32)]), names + ["confidence: " + T.CONFIDENCE_LEGEND], units + [""], how + ["nearest"])


def ply_comments(frame: dict, geo: dict | None) -> list[str]:
    """The PLY header's comments: {W}'s axes and origin, the units, and where {W}'s origin is on the Earth."""
    lines = [f"frame: {frame['W']}", "units: metres (x, y, z); colour 8-bit sRGB",
             f"z: {frame['height']}"]
    if geo is not None:
        lines.append(f"map origin: lat {geo['origin_lat_deg']:.9f} lon {geo['origin_lon_deg']:.9f} (WGS 84)")
    return lines


# -- the products stage -----------------------------------------------------------------------------

@dataclass(frozen=True)
class ProductsResult:
    georeference: dict | None
    files: dict
    """``report.json`` → ``products``: the rasters written, the cloud and the model."""
    pictures: dict[str, bytes] = field(default_factory=dict)
    """map, slope, traversability as PNG bytes (also written as DIR/<name>.png)."""


def map_frame(method: str, flight: FlightInput, north: North | None = None) -> dict:
    """What {W} is for this map, for the labels: {"north_up", "north", "height" (what a DEM height is above), "W"}.

    {W} is east-north-up; `north` (`correction`'s `North`) says what its y axis is: true north from
    the photos' GPS, true north from the magnetometer and the declination, magnetic north, or the
    machine's heading. A yaw given by hand (``--attitude``) is taken from the map's y axis, which is not
    known to be north (nothing says the user measured it against north): such a map is not north-up
    (no north arrow, no georeference) unless the photos' GPS gave it its north. Marker-corrected
    heights are above the machine origin; GPS-only (`correction.run_gps`) ones above
    `FlightInput.height_datum` (the take-off point, or the GPS altitude datum), the horizontal origin
    at the photos' mean fix (`georeference` puts it there exactly).
    """
    if method == "gps":
        label = north.label if north is not None else "true north (GPS)"
        return {"north_up": True, "north": label, "height": "height above " + flight.height_datum,
                "W": "x east, y north (" + label + "), z up, from the photos' GPS (not marker-corrected); horizontal "
                     f"origin at the photos' mean GPS position; z = 0 at {flight.height_datum}"}
    if north is None:
        label = "magnetic north" if flight.attitude.yaw_reference == "north" else "machine heading"
    else:
        label = north.label
    up = label not in ("machine heading", "given (by hand)")
    # The words say "heading" exactly when the map is not north-up: the report's pictures read them so.
    axes = f"y north ({label})" if up else ("y along the machine's heading" if label == "machine heading" else
                                            "y along the heading the yaw given by hand is counted from (not known "
                                            "to be north)")
    return {"north_up": up, "north": label, "height": "height above the machine origin",
            "W": f"x east, {axes}, z up against gravity; origin at the machine frame's origin"}


def georeference(flight: FlightInput, rec, north_up: bool, height_datum: str | None = None,
                 north: North | None = None) -> dict | None:
    """Where {W}'s origin is on the Earth, from the photos' GPS against the camera centres in {W}.

    Only for a north-referenced {W} with GPS photos (`map_frame`'s north_up). The keys every product
    reads: ``origin_lat_deg``/``origin_lon_deg`` (WGS 84 position of {W}'s (0, 0)), ``origin_height_m``
    (height of {W}'s z = 0 in ``vertical_reference``), ``north`` and ``north_sigma_deg``; kept for older
    readers: ``lat_deg``/``lon_deg`` (the photos' mean fix), ``dx_m``/``dy_m`` (a {W} point (x, y) lies at
    local east/north (x + dx, y + dy) around that mean fix, `core.geodesy`'s plane).
    The origin: the median GPS − centre offset on a marker-corrected map; the mean fix itself on a GPS-only
    one, whose {W} is by construction the photos' local frame around it (`North.map_from_gps`).
    North's accuracy: where north comes from the GPS fit, that fit's own figures (``north_fit``: its 1σ,
    residual RMS, photos, spread) and ``heading_vs_gps_deg`` None (the map was turned onto the GPS, so the
    turn left is zero by construction); otherwise ``heading_vs_gps_deg`` is the turn still left between
    the map and the GPS, the compass's error as the photos' GPS sees it."""
    if not north_up or not flight.has_gps:
        return None
    pairs = _centres_with_gps(flight, rec)
    if len(pairs) < 3:
        return None
    cw = np.array([a for a, _ in pairs])
    pg = np.array([b for _, b in pairs])
    d = pg[:, :2] - cw[:, :2]
    off = np.zeros(2) if north is not None and north.map_from_gps else np.median(d, axis=0)
    lat0, lon0, _alt0 = flight.geo_origin()
    olat, olon = geodetic_from_enu(float(off[0]), float(off[1]), lat0, lon0)
    geo = {"origin_lat_deg": olat, "origin_lon_deg": olon, **_vertical(flight, cw, pg, height_datum),
           "north": north.label if north is not None else "true north (GPS)",
           "north_sigma_deg": north.sigma_deg if north is not None else None,
           "lat_deg": lat0, "lon_deg": lon0, "dx_m": float(off[0]), "dy_m": float(off[1]),
           **_north_check(north, cw, pg), "frame": "W east-north-up",
           "gps_residual_rms_m": float(np.sqrt(np.mean(np.sum((d - off) ** 2, axis=1))))}
    if height_datum:
        geo["height_datum"] = height_datum
    return geo


def _north_check(north: North | None, cw: np.ndarray, pg: np.ndarray) -> dict:
    """``north_fit`` (the GPS heading fit's figures) where north came from it, else ``heading_vs_gps_deg``:
    the turn (`correct.rigid_2d`) still left between the map's camera centres and their GPS positions."""
    if north is not None and north.source == "gps":
        fit = north.heading.to_json_dict() if north.heading is not None else {}
        return {"heading_vs_gps_deg": None,
                "north_fit": {k: fit.get(k) for k in ("sigma_deg", "residual_rms_m", "photos", "inliers", "spread_m")}}
    ang, _ = correct.rigid_2d(cw[:, :2], pg[:, :2])
    return {"heading_vs_gps_deg": math.degrees(ang)}


def _centres_with_gps(flight: FlightInput, rec) -> list[tuple[np.ndarray, np.ndarray]]:
    """(camera centre in {W}, local ENU position with the heights' own zero) of each registered GPS photo."""
    ok, pos = flight.local_positions(vertical="datum")
    names = [im.name for im, g in zip(flight.images, ok) if g]
    by_name = {rec.image(i).name: rec.image(i) for i in rec.reg_image_ids()}
    return [(np.asarray(by_name[n].projection_center(), float), p) for n, p in zip(names, pos) if n in by_name]


AMSL_REFERENCE = gis.AMSL_REFERENCE


def _vertical(flight: FlightInput, cw: np.ndarray, pg: np.ndarray, height_datum: str | None) -> dict:
    """``origin_height_m`` and ``vertical_reference``: {W}'s z = 0 in the photos' own heights (the
    median of GPS/baro height − map height), and what those heights are above.

    Relative altitudes (DJI XMP RelativeAltitude, MAVLink relative_alt) are above the take-off point;
    where the photos carry GPS altitude too (DJI EXIF GPSAltitude, MAVLink alt: above mean sea level on
    the receiver's geoid, EGM96 for most), the take-off point's height above mean sea level is the median
    of (GPS altitude − relative altitude) over the photos (``takeoff_height_m``: the GPS's metres of wander
    average out, its bias does not), and {W}'s z = 0 is given above mean sea level. Without relative
    altitudes the heights are the GPS altitudes themselves, above mean sea level."""
    h = float(np.median(pg[:, 2] - cw[:, 2]))
    if flight.heights_source != "relative_altitude":
        return {"origin_height_m": h, "vertical_reference": AMSL_REFERENCE}
    takeoff = _takeoff_height(flight)
    if takeoff is None:
        return {"origin_height_m": h, "vertical_reference": "relative to the take-off point"}
    return {"origin_height_m": h + takeoff, "vertical_reference": AMSL_REFERENCE, "takeoff_height_m": takeoff,
            "origin_height_above_takeoff_m": h}


def _takeoff_height(flight: FlightInput) -> float | None:
    """Median of (GPS altitude − relative altitude) over the GPS photos, or None where the GPS altitudes
    are missing or all zero (receivers that report none)."""
    d = [im.alt_amsl_m - im.rel_alt_m for im in flight.images if im.has_gps and im.rel_alt_m is not None
         and math.isfinite(im.rel_alt_m) and im.alt_amsl_m != 0.0]
    return float(np.median(d)) if len(d) >= 3 else None


def write_dem(path: Path, dem: T.Dem, sm: T.SlopeMap, sigma: tuple[np.ndarray, np.ndarray] | None = None) -> None:
    """DIR/dem.npz: the DEM and its slope, what `slopemap measure` reads back (`load_dem`); with the
    per-cell ``confidence`` band (uint8, `terrain.CONFIDENCE_LEGEND`) where it was computed, and
    `sigma` = (``spread_m``, ``sigma_m``) from `cell_sigma` where given (a change between two flights
    weighs each cell by them; a file without them still loads). ``frame`` "ENU" marks the east-north-up
    grid (``x_min`` west edge, ``y_max`` north edge)."""
    extra = {} if dem.confidence is None else {"confidence": dem.confidence}
    if sigma is not None:
        extra.update(spread_m=sigma[0].astype(np.float32), sigma_m=sigma[1].astype(np.float32))
    with atomic.atomic_path(path) as tmp:
        np.savez_compressed(tmp, heights=dem.heights, counts=dem.counts, x_min=dem.x_min,
                            y_max=dem.y_max, cell_m=dem.cell_m, slope_deg=sm.slope_deg, aspect_deg=sm.aspect_deg,
                            frame=np.array("ENU"), **extra)


SIGMA_MIN_POINTS = 3
"""Fewer points in a cell than this give it no spread (NaN): a floor by the confidence band stands in."""


def cell_sigma(dem: T.Dem, sm: T.SlopeMap, xyz: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(spread, sigma) per cell [m]: the robust spread (1.4826 × median absolute residual) of the cloud's
    points about the cell's own plane (its height and the slope map's gradient, so a steep cell's relief
    is not counted as noise), and the standard uncertainty of its median height, 1.2533 × spread / √n.

    The sigma is optimistic where the points are not independent (one stereo pair's points share its
    error): a reader should floor it (the change's per-band sigmas do). Points on the machine or strays
    that fall on a measured cell count, which only makes that cell's spread larger, never smaller; cells
    with fewer than `SIGMA_MIN_POINTS` points, interpolated or empty, get NaN."""
    p = np.asarray(xyz, float).reshape(-1, 3)
    r, c = dem.index(p[:, 0], p[:, 1])
    rows, cols = dem.shape
    ok = (r >= 0) & (r < rows) & (c >= 0) & (c < cols)
    p, r, c = p[ok], r[ok], c[ok]
    X, Y = dem.centres()
    grad = np.nan_to_num(sm.gradient, nan=0.0)
    res = p[:, 2] - dem.heights[r, c] - grad[r, c, 0] * (p[:, 0] - X[r, c]) - grad[r, c, 1] * (p[:, 1] - Y[r, c])
    fin = np.isfinite(res)
    nan = np.full(dem.shape, np.nan)
    if not fin.any():
        return nan, nan.copy()
    med = T.build_dem(np.column_stack([p[fin, :2], np.abs(res[fin])]), dem.cell_m, 1, bounds=dem.bounds)
    enough = med.counts >= SIGMA_MIN_POINTS
    measured = dem.confidence >= T.SPARSE if dem.confidence is not None else np.isfinite(dem.heights)
    spread = np.where(enough & measured, 1.4826 * med.heights, np.nan)
    return spread, 1.2533 * spread / np.sqrt(np.maximum(med.counts, 1))


DEM_KEYS = ("heights", "counts", "cell_m", "slope_deg")
GRID_KEYS = {"ENU": ("x_min", "y_max"), "NWU": ("x_max", "y_max")}


def load_dem(out_dir) -> tuple[T.Dem, np.ndarray]:
    """The DEM and slope grid of a processed map; `InputError` (one line) for a missing or foreign file.

    A dem.npz of the older x-north/y-west {W} (``x_max``/``y_max``, no ``frame``) is read too and its grid
    converted to east-north-up: the pixels are the same (north-up, west on the left), only the
    corner's numbers change (west edge easting = −old y_max, north edge northing = old x_max)."""
    path = Path(out_dir) / "dem.npz"
    try:
        with np.load(path, allow_pickle=False) as d:
            frame = "ENU" if "x_min" in d.files else "NWU"
            keys = DEM_KEYS + GRID_KEYS[frame]
            missing = [k for k in keys if k not in d.files]
            if missing:
                raise InputError(f"{path}: not a slopemap DEM (no {', '.join(missing)})", code="bad_dem")
            arrays = {k: np.asarray(d[k]) for k in keys}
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
    names = GRID_KEYS["ENU" if "x_min" in a else "NWU"] + ("cell_m",)
    scalars = [a[k] for k in names]
    if h.ndim != 2 or counts.shape != h.shape or slope.shape != h.shape or not all(
            np.issubdtype(x.dtype, np.number) for x in (h, counts, slope, *scalars)):
        raise InputError(f"{path}: not a slopemap DEM (heights, counts and slope_deg must be numeric grids of "
                         "one shape)", code="bad_dem")
    if any(x.size != 1 for x in scalars):
        raise InputError(f"{path}: not a slopemap DEM ({', '.join(names)} must be numbers)", code="bad_dem")
    u, v, cell = (float(x.reshape(())) for x in scalars)
    if not (math.isfinite(u) and math.isfinite(v) and math.isfinite(cell) and cell > 0):
        raise InputError(f"{path}: not a slopemap DEM ({names[0]} {u}, {names[1]} {v}, cell_m {cell})",
                         code="bad_dem")
    # Old frame (x north, y west): the north edge is x_max, the west edge y_max; E = −y, N = x.
    x_min, y_max = (u, v) if "x_min" in a else (-v, u)
    return T.Dem(h.astype(float), counts, x_min, y_max, cell), slope.astype(float)


def run(conf: dict, flight: FlightInput, rec, terrain, marker_quads_w: np.ndarray, out_dir: Path,
        stages: StageRunner, method: str = "markers", north: North | None = None,
        M: np.ndarray | None = None) -> ProductsResult:
    """Write the cloud, the rasters (GeoTIFF when georeferenced), dem.npz and the pictures into `out_dir`.

    `method`: the correction's ("markers" or "gps"), which decides what {W} is (`map_frame`); `M` the
    correction's {R} → {W}, which places the machine in products.mcap."""
    out = Path(out_dir)
    with stages.timed("products"):
        frame = map_frame(method, flight, north)
        geo = georeference(flight, rec, frame["north_up"], frame["height"], north)
        origin = geo
        write_ply(out / "cloud.ply", terrain.xyz, terrain.rgb, ply_comments(frame, origin))
        dem, sm = terrain.dem, terrain.slope
        grid, bands, units, how = dem_bands(dem, frame["height"], origin)
        files = {"dem": write_raster(out / "dem.tif", grid, dem, geo=geo, bands=bands, units=units, resampling=how,
                                     description=f"DEM: {bands[0]}"
                                     + ("; band 2: confidence " + T.CONFIDENCE_LEGEND if len(bands) > 1 else "")),
                 "slope": write_raster(out / "slope.tif", sm.slope_deg, dem, geo=geo, units=["degree"],
                                       bands=[f"slope [deg], plane fits over {sm.window_m:.2f} m (NaN: no data)"],
                                       description=f"slope [deg], plane fits over {sm.window_m:.2f} m"),
                 "cloud": "cloud.ply", "model": "model/",
                 "laz": gis.write_laz(out / "cloud.laz", terrain.xyz, terrain.rgb, origin)}
        write_dem(out / "dem.npz", dem, sm, cell_sigma(dem, sm, terrain.xyz))
        pngs = {}
        for name, img in pictures(terrain, marker_quads_w, conf["products"]["picture_max_px"]).items():
            pngs[name] = png_bytes(img)
            atomic.write_bytes(out / f"{name}.png", pngs[name])
        files["scene"] = scene.write_scene(out / "products.mcap", flight, rec, terrain, marker_quads_w, method, M)
    return ProductsResult(geo, files, pngs)
