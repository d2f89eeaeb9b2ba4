"""Products in {W}: point cloud (binary PLY), rasters (GeoTIFF or local TIFF + JSON), pictures, report.

Rasters are north-up (`terrain` stores them so): row 0 is the largest x, column 0 the largest y. A
GeoTIFF (EPSG:4326, written with `tifffile` and its GeoKeys) is written when the map is georeferenced
— {W} x points north (a compass yaw, or a map levelled from the GPS) and the photos carry GPS, which
places {W}'s origin on the Earth — otherwise a plain float32 TIFF with a JSON sidecar giving the grid in
{W}. Heights are metres above {W}'s origin: the machine's reference point on a marker-corrected map;
on a GPS-only map the take-off point (relative altitudes) or the GPS altitude datum (`map_frame`).

OpenCV is imported by the functions that draw: the daemon reads reports through `report`, which writes
the HTML page with this module, and has no use for it.
"""

from __future__ import annotations

import base64
import html
import json
import math
import zipfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..core import atomic
from . import scene
from . import terrain as T
from .errors import InputError
from .source import EARTH_RADIUS_M, FlightInput
from .stages import StageRunner

__all__ = ["ProductsResult", "colourise", "georeference", "load_dem", "map_frame", "read_ply", "render_map_picture", "run",
           "write_ply", "write_raster", "write_report_html"]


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


# -- pictures ---------------------------------------------------------------------------------------

_SLOPE_STOPS = [(0.0, (46, 125, 50)), (0.5, (139, 195, 74)), (0.75, (255, 235, 59)), (1.0, (244, 67, 54)),
                (1.5, (120, 20, 20))]
TRAV_COLOURS = {T.UNKNOWN: (200, 200, 200), T.TRAVERSABLE: (76, 175, 80), T.CAUTION: (255, 167, 38),
                T.TOO_STEEP: (229, 57, 53)}


def colourise(values: np.ndarray, vmax: float, stops=_SLOPE_STOPS, nan_rgb=(220, 220, 220)) -> np.ndarray:
    v = np.asarray(values, dtype=float) / max(vmax, 1e-9)
    xs = np.array([s[0] for s in stops])
    cs = np.array([s[1] for s in stops], dtype=float)
    out = np.empty(v.shape + (3,), dtype=np.uint8)
    for k in range(3):
        out[..., k] = np.clip(np.interp(np.nan_to_num(v, nan=0.0), xs, cs[:, k]), 0, 255)
    out[~np.isfinite(v)] = nan_rgb
    return out


def upscale(img: np.ndarray, max_px: int) -> np.ndarray:
    import cv2

    h, w = img.shape[:2]
    f = max(1, int(max_px // max(h, w)))
    if f > 1:
        img = cv2.resize(img, (w * f, h * f), interpolation=cv2.INTER_NEAREST)
    return img


def render_map_picture(xyz: np.ndarray, rgb: np.ndarray, max_px: int = 1200, bounds=None) -> tuple[np.ndarray, dict]:
    """Orthographic top view of the coloured cloud, north up: the highest point wins each pixel."""
    import cv2

    if bounds is None:
        x_min, x_max = float(xyz[:, 0].min()), float(xyz[:, 0].max())
        y_min, y_max = float(xyz[:, 1].min()), float(xyz[:, 1].max())
    else:
        x_min, x_max, y_min, y_max = bounds
    span = max(x_max - x_min, y_max - y_min, 1e-6)
    px = span / max_px
    rows = max(1, int(math.ceil((x_max - x_min) / px)))
    cols = max(1, int(math.ceil((y_max - y_min) / px)))
    r = np.clip(((x_max - xyz[:, 0]) / px).astype(int), 0, rows - 1)
    c = np.clip(((y_max - xyz[:, 1]) / px).astype(int), 0, cols - 1)
    order = np.argsort(xyz[:, 2])
    img = np.zeros((rows, cols, 3), dtype=np.uint8)
    have = np.zeros((rows, cols), dtype=np.uint8)
    img[r[order], c[order]] = rgb[order]
    have[r[order], c[order]] = 255
    # Sparse clouds leave holes between points: fill them from the neighbours, a few pixels at most.
    for _ in range(4):
        if have.all():
            break
        grown = cv2.dilate(img, np.ones((3, 3), np.uint8))
        grown_have = cv2.dilate(have, np.ones((3, 3), np.uint8))
        hole = (have == 0) & (grown_have > 0)
        img[hole] = grown[hole]
        have[hole] = 255
    img[have == 0] = (235, 235, 235)
    return img, {"metres_per_pixel": px, "x_max": x_max, "y_max": y_max}


def draw_machine(img: np.ndarray, corners_w_xy: np.ndarray, x_max: float, y_max: float, px: float) -> np.ndarray:
    import cv2

    out = img.copy()
    for quad in corners_w_xy:
        pts = np.column_stack([(y_max - quad[:, 1]) / px, (x_max - quad[:, 0]) / px]).astype(np.int32)
        cv2.polylines(out, [pts.reshape(-1, 1, 2)], True, (30, 30, 220), max(1, img.shape[0] // 300))
    return out


def png_bytes(rgb: np.ndarray) -> bytes:
    import cv2

    ok, buf = cv2.imencode(".png", np.ascontiguousarray(rgb[..., ::-1]))
    if not ok:
        raise RuntimeError("PNG encoding failed")
    return buf.tobytes()


# -- the human-readable report ----------------------------------------------------------------------

def _table(rows: list[list], head: list[str]) -> str:
    def cell(v):
        if isinstance(v, float):
            return f"{v:.4g}" if abs(v) < 1e4 else f"{v:.1f}"
        return html.escape(str(v))
    out = ["<table><tr>" + "".join(f"<th>{html.escape(h)}</th>" for h in head) + "</tr>"]
    for r in rows:
        out.append("<tr>" + "".join(f"<td>{cell(v)}</td>" for v in r) + "</tr>")
    out.append("</table>")
    return "\n".join(out)


def write_report_html(path: Path, report: dict, pictures: dict[str, bytes]) -> None:
    """A self-contained page: the pictures embedded as data URIs, the key tables, every warning."""
    r = report
    parts = _html_status(r)
    summary = _summary_rows(r)
    if summary:
        parts.append("<h2>Summary</h2>" + _table(summary, ["", ""]))
    for key, title in (("map", "Map (top view of the coloured point cloud, north up)"),
                       ("slope", "Slope"), ("traversability", "Traversability against the climb limit")):
        if key in pictures:
            b64 = base64.b64encode(pictures[key]).decode("ascii")
            parts.append(f"<h2>{html.escape(title)}</h2><img alt='{key}' src='data:image/png;base64,{b64}'>")
    if key := r.get("traversability_legend"):
        parts.append(f"<p>{html.escape(key)}</p>")
    parts += _html_evaluation(r.get("evaluation"))
    parts += _html_details(r)
    page = ("<!doctype html><html><head><meta charset='utf-8'><title>slopemap report</title><style>"
            "body{font-family:sans-serif;max-width:1250px;margin:1em auto;color:#222}"
            "table{border-collapse:collapse;margin:.5em 0}td,th{border:1px solid #ccc;padding:2px 8px;text-align:left}"
            "img{max-width:100%;border:1px solid #ccc}.fail{background:#fdecea;padding:.5em}</style></head><body>"
            + "\n".join(parts) + "</body></html>")
    atomic.write_text(path, page)


def _html_status(r: dict) -> list[str]:
    parts = [f"<h1>slopemap — flight {html.escape(str(r.get('flight_id', '')))}</h1>"]
    status = r.get("status")
    colour = {"ok": "#2e7d32", "degraded": "#e65100"}.get(str(status), "#c62828")
    parts.append(f"<p class=status style='color:{colour}'>Status: <b>{html.escape(str(status))}</b></p>")
    for d in r.get("degraded") or []:
        missing = d.get("missing")
        extra = f" Not in the map: {html.escape(', '.join(missing))}." if missing else ""
        parts.append(f"<p class=fail><b>degraded: {html.escape(str(d.get('code', '')))}</b>: "
                     f"{html.escape(str(d.get('reason', '')))}{extra}</p>")
    if r.get("failure"):
        f = r["failure"]
        parts.append(f"<p class=fail><b>{html.escape(f.get('code', ''))}</b>: {html.escape(f.get('reason', ''))}</p>")
    if r.get("warnings"):
        parts.append("<h2>Warnings</h2><ul>" + "".join(f"<li>{html.escape(w)}</li>" for w in r["warnings"]) + "</ul>")
    return parts


def _summary_rows(r: dict) -> list[list]:
    summary = []
    sfm = r.get("sfm") or {}
    if sfm:
        summary += [["photos registered", f"{sfm.get('registered')} / {sfm.get('images')}"],
                    ["3D points", sfm.get("points")], ["mean reprojection error [px]", sfm.get("mean_reproj_px")],
                    ["pairs", f"{sfm.get('pairs')} ({sfm.get('pairing')})"]]
    summary += _camera_rows(r)
    sc = r.get("scale") or {}
    if sc.get("method") == "gps":
        out = sc.get("outlier_images") or []
        summary += [["scale s (Sim3 to the GPS positions, not marker-corrected)", f"{sc.get('scale'):.7g}"],
                    ["GPS residual RMS [m] (horizontal / vertical)",
                     f"{sc.get('rms_horizontal_m', 0):.3f} / {sc.get('rms_vertical_m', 0):.3f}"],
                    ["expected scale error / level error from the GPS fit (1σ)",
                     f"{sc.get('expected_scale_error_pct', 0):.2g} % / {sc.get('expected_slope_error_deg', 0):.2g}°"],
                    ["photos in the GPS fit / GPS outliers left out of it",
                     f"{len(sc.get('inlier_images', []))} / " + (f"{len(out)}: {', '.join(out)}" if out else "none")]]
    elif sc:
        summary += [["scale s (Sim3 over all corners)", f"{sc.get('scale'):.7g}"],
                    ["marker corner RMS [m] (horizontal / vertical)",
                     f"{sc.get('rms_m', 0):.4f} ({sc.get('rms_horizontal_m', 0):.4f} / {sc.get('rms_vertical_m', 0):.4f})"],
                    ["markers used / left out", f"{sc.get('inlier_markers')} / {sc.get('outlier_markers')}"]]
        ops = sc.get("one_pair_scale")
        if ops:
            summary.append(["the study's one-pair scale", f"{ops['scale']:.6g} (markers {ops['markers']}, "
                            f"{ops['vs_sim3_pct']:+.3f} % vs Sim3)"])
    summary += _attitude_rows(r)
    cov = (r.get("terrain") or {}).get("coverage") or {}
    if cov.get("footprint_cells"):
        summary.append(["DEM cells measured / interpolated (photos' common footprint)",
                        f"{100 * cov['measured_fraction']:.1f} % / {100 * cov['interpolated_fraction']:.1f} %"
                        f" of {cov['footprint_cells']}"])
    st = (r.get("terrain") or {}).get("slope_statistics") or {}
    if st.get("cells"):
        summary += [["slope mean / p95 / max [°]", f"{st['mean_deg']:.2f} / {st['p95_deg']:.2f} / {st['max_deg']:.2f}"],
                    ["area over the climb limit", f"{100 * st['fraction_over_limit']:.1f} % (limit {st['climb_limit_deg']}°)"]]
    return summary


def _camera_rows(r: dict) -> list[list]:
    """The focal length the photos or camera file gave, and the one bundle adjustment used."""
    cam = (r.get("input") or {}).get("camera") or {}
    if not cam:
        return []
    rows = [["focal length prior [px] (source)", f"{cam.get('params', [0])[0]:.1f} ({cam.get('source')})"]]
    used = (r.get("sfm") or {}).get("camera") or {}
    if isinstance(used.get("focal_px"), (int, float)):
        how = "held fixed" if used.get("focal_fixed") else "refined"
        rows.append(["focal length used after bundle adjustment [px]",
                     f"{used['focal_px']:.1f} ({used.get('focal_change_pct', 0):+.1f} %, {how}: "
                     f"{used.get('focal_fixed_reason', '')})"])
    return rows


def _attitude_rows(r: dict) -> list[list]:
    """The machine's attitude, when the map was put in the machine's frame; else what frame the map is in."""
    att = r.get("attitude") or {}
    if (r.get("correction") or {}).get("method") == "gps":
        used = "" if att.get("source") in (None, "none") else f" (the attitude given, {att.get('source')}, not used)"
        return [["map frame", "north-up and level from the photos' GPS, no machine attitude" + used]]
    if not att or att.get("source") == "none":
        return []

    def sd(v):
        return "" if v is None else f" ± {v:.3f}"
    x_axis = "north (compass)" if att.get("yaw_reference") == "north" else "the machine's heading"
    return [["machine roll [°]", f"{att.get('roll_deg', 0):.3f}{sd(att.get('roll_std_deg'))}"],
            ["machine pitch [°]", f"{att.get('pitch_deg', 0):.3f}{sd(att.get('pitch_std_deg'))}"],
            ["machine yaw [°] / map x axis", f"{att.get('yaw_deg', 0):.2f} / {x_axis}"],
            ["attitude source", att.get("source")]]


def _html_evaluation(ev: dict | None) -> list[str]:
    if not ev:
        return []
    rows = [[g["name"], g["true_m"], g["estimated_m"], g["error_pct"]] for g in ev.get("gauges", [])]
    parts = ["<h2>Accuracy against the simulated truth</h2>"
             + _table(rows, ["gauge", "true [m]", "estimated [m]", "error [%]"])]
    rs = ev.get("region_slope")
    if rs:
        parts.append(_table([[rs["true_deg"], rs["estimated_deg"], rs["error_deg"]]],
                            ["region slope true [°]", "estimated [°]", "error [°]"]))
    if ev.get("point_rms_m") is not None:
        parts.append(f"<p>Point RMS against the true terrain: {ev['point_rms_m']:.4f} m "
                     f"({ev.get('points_compared')} points)</p>")
    return parts


def _html_details(r: dict) -> list[str]:
    parts = []
    sc = r.get("scale") or {}
    if sc.get("pairs"):
        rows = [[f"{p['a']}–{p['b']}", p["true_m"], p["map_m"], p["error_pct"], p["horizontal_error_m"],
                 p["vertical_error_m"], p["one_pair_scale"]] for p in sc["pairs"]]
        parts.append("<h2>Marker distances</h2>" + _table(
            rows, ["pair", "layout [m]", "map [m]", "error [%]", "horizontal error [m]", "vertical error [m]",
                   "one-pair scale"]))
    if r.get("markers", {}).get("corners"):
        rows = [[c["marker"], c["corner"], c["views"], c["inlier_views"], c["rms_px"], c["max_angle_deg"]]
                for c in r["markers"]["corners"]]
        parts.append("<h2>Marker corners</h2>" + _table(
            rows, ["marker", "corner", "views", "used", "reprojection RMS [px]", "ray angle [°]"]))
    if r.get("timings_s"):
        parts.append("<h2>Timings</h2>" + _table([[k, v] for k, v in r["timings_s"].items()], ["stage", "seconds"]))
    return parts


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


def pictures(terrain, marker_quads_w: np.ndarray, max_px: int) -> dict[str, np.ndarray]:
    """The map (machine drawn on it), slope and traversability pictures, north up."""
    mp, minfo = render_map_picture(terrain.xyz, terrain.rgb, max_px, terrain.bounds)
    if len(marker_quads_w):
        mp = draw_machine(mp, marker_quads_w[:, :, :2], minfo["x_max"], minfo["y_max"], minfo["metres_per_pixel"])
    slope_img = upscale(colourise(terrain.slope.slope_deg, terrain.climb_limit_deg), max_px)
    trav_img = np.zeros(terrain.traversability.shape + (3,), np.uint8)
    for k, c in TRAV_COLOURS.items():
        trav_img[terrain.traversability == k] = c
    return {"map": mp, "slope": slope_img, "traversability": upscale(trav_img, max_px)}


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
        files["scene"] = scene.write_scene(out / "products.mcap", flight, rec, terrain, marker_quads_w, method)
    return ProductsResult(geo, files, pngs)
