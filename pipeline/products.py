"""Products in {W}: point cloud (binary PLY with frame comments, and LAZ), rasters (GeoTIFF + JSON), pictures, report.

Rasters are north-up (`terrain` stores them so): {W} is east-north-up, row 0 the north edge, column 0
the west edge. `gis` writes them: reprojected into the site's UTM zone when the map is georeferenced
({W}'s y axis points north, `map_frame`, and the photos carry GPS, which places {W}'s origin on the
Earth), otherwise on {W}'s own metric grid in a local engineering CRS. Heights are metres above {W}'s
origin (the machine's reference point on a marker-corrected map; on a GPS-only map the take-off point or
the GPS altitude datum, `map_frame`), or in the georeference's vertical reference where it gives {W}'s
origin a height.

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
from . import gis
from . import scene
from . import terrain as T
from .errors import InputError
from .correct import North
from .source import EARTH_RADIUS_M, FlightInput, geodetic_from_enu
from .stages import StageRunner

__all__ = ["ProductsResult", "colourise", "georeference", "load_dem", "map_frame", "read_ply", "render_map_picture", "run",
           "write_ply", "write_raster", "write_report_html"]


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
    info.update(frame="W (east-north-up)", grid_w={"x_min": x_min, "y_max": y_max, "cell_m": cell,
                                                   "rows": int(data.shape[-2]), "cols": int(data.shape[-1])})
    atomic.write_text(path.with_suffix(".json"), json.dumps(info, indent=1))
    return info


def dem_bands(dem: T.Dem, height: str = "height above the machine origin",
              geo: dict | None = None) -> tuple[np.ndarray, list[str], list[str], list[str]]:
    """dem.tif's bands, names, units and resampling: the heights (`height` says above what; shifted into
    the georeference's vertical reference where `origin_height_m` is known) and, where computed, the
    confidence band (`terrain.CONFIDENCE_LEGEND`, resampled nearest: it is a class)."""
    h0 = (geo or {}).get("origin_height_m")
    heights = dem.heights if h0 is None else dem.heights + h0
    if h0 is not None:
        height = f"height {geo.get('vertical_reference') or ''} (z = 0 of W at {h0:.3f} m)".replace("  ", " ")
    names, units, how = [f"{height} [m] (NaN: no data)"], ["m"], ["bilinear"]
    if dem.confidence is None:
        return heights[None], names, units, how
    return (np.stack([heights, dem.confidence.astype(np.float32)]), names + ["confidence: " + T.CONFIDENCE_LEGEND],
            units + [""], how + ["nearest"])


def ply_comments(frame: dict, geo: dict | None) -> list[str]:
    """The PLY header's comments: {W}'s axes and origin, the units, and where {W}'s origin is on the Earth."""
    lines = [f"frame W: {frame['W']}", "units: metres (x, y, z); colour 8-bit sRGB",
             f"z: {frame['height']}"]
    if geo is not None:
        lines.append(f"W origin: lat {geo['origin_lat_deg']:.9f} lon {geo['origin_lon_deg']:.9f} (WGS 84)")
    return lines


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
    rows = max(1, int(math.ceil((y_max - y_min) / px)))
    cols = max(1, int(math.ceil((x_max - x_min) / px)))
    r = np.clip(((y_max - xyz[:, 1]) / px).astype(int), 0, rows - 1)
    c = np.clip(((xyz[:, 0] - x_min) / px).astype(int), 0, cols - 1)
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
    return img, {"metres_per_pixel": px, "x_min": x_min, "y_max": y_max}


def draw_machine(img: np.ndarray, corners_w_xy: np.ndarray, x_min: float, y_max: float, px: float) -> np.ndarray:
    import cv2

    out = img.copy()
    for quad in corners_w_xy:
        pts = np.column_stack([(quad[:, 0] - x_min) / px, (y_max - quad[:, 1]) / px]).astype(np.int32)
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
    x_axis = att.get("north_source") or ("magnetic north" if att.get("yaw_reference") == "north" else "machine heading")
    return [["machine roll [°]", f"{att.get('roll_deg', 0):.3f}{sd(att.get('roll_std_deg'))}"],
            ["machine pitch [°]", f"{att.get('pitch_deg', 0):.3f}{sd(att.get('pitch_std_deg'))}"],
            ["machine yaw [°] / map north", f"{att['yaw_map_deg'] if att.get('yaw_map_deg') is not None else att.get('yaw_deg', 0):.2f} / {x_axis}"],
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


def map_frame(method: str, flight: FlightInput, north: North | None = None) -> dict:
    """What {W} is for this map, for the labels: {"north_up", "north", "height" (what a DEM height is above), "W"}.

    {W} is east-north-up; `north` (`correction`'s `North`) says what its y axis is: true north from
    the photos' GPS, true north from the magnetometer and the declination, magnetic north, or the
    machine's heading. Marker-corrected heights are above the machine origin; GPS-only
    (`correction.run_gps`) ones above `FlightInput.height_datum` (the take-off point, or the GPS
    altitude datum), the horizontal origin at the photos' mean fix.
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
    return {"north_up": label != "machine heading", "north": label, "height": "height above the machine origin",
            "W": f"x east, y north ({label}), z up against gravity; origin at the machine frame's origin"}


def georeference(flight: FlightInput, rec, north_up: bool, height_datum: str | None = None,
                 north: North | None = None) -> dict | None:
    """Where {W}'s origin is on the Earth, from the photos' GPS against the camera centres in {W}.

    Only for a north-referenced {W} with GPS photos (`map_frame`'s north_up). The keys every product
    reads: ``origin_lat_deg``/``origin_lon_deg`` (WGS 84 position of {W}'s (0, 0)), ``origin_height_m``
    (height of {W}'s z = 0 in ``vertical_reference``), ``north`` and ``north_sigma_deg``; kept for older
    readers: ``lat_deg``/``lon_deg`` (the photos' mean fix), ``dx_m``/``dy_m`` (a {W} point (x, y) lies at
    local east/north (x + dx, y + dy) around that mean fix).
    ``heading_vs_gps_deg`` is the turn still left between the map and the GPS (≈ 0 once the map's
    north comes from the GPS; the compass's error when it does not)."""
    if not north_up or not flight.has_gps:
        return None
    pairs = _centres_with_gps(flight, rec)
    if len(pairs) < 3:
        return None
    cw = np.array([a for a, _ in pairs])
    pg = np.array([b for _, b in pairs])
    d = pg[:, :2] - cw[:, :2]
    off = np.median(d, axis=0)
    lat0, lon0, _alt0 = flight.geo_origin()
    olat, olon = geodetic_from_enu(float(off[0]), float(off[1]), lat0, lon0)
    a = cw[:, :2] - cw[:, :2].mean(axis=0)
    b = pg[:, :2] - pg[:, :2].mean(axis=0)
    ang = math.degrees(math.atan2(float(np.sum(a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0])), float(np.sum(a * b))))
    geo = {"origin_lat_deg": olat, "origin_lon_deg": olon, **_vertical(flight, cw, pg, height_datum),
           "north": north.label if north is not None else "true north (GPS)",
           "north_sigma_deg": north.sigma_deg if north is not None else None,
           "lat_deg": lat0, "lon_deg": lon0, "dx_m": float(off[0]), "dy_m": float(off[1]),
           "earth_radius_m": EARTH_RADIUS_M, "heading_vs_gps_deg": ang, "frame": "W east-north-up",
           "gps_residual_rms_m": float(np.sqrt(np.mean(np.sum((d - off) ** 2, axis=1))))}
    if height_datum:
        geo["height_datum"] = height_datum
    return geo


def _centres_with_gps(flight: FlightInput, rec) -> list[tuple[np.ndarray, np.ndarray]]:
    """(camera centre in {W}, local ENU position with the heights' own zero) of each registered GPS photo."""
    ok, pos = flight.local_positions(vertical="datum")
    names = [im.name for im, g in zip(flight.images, ok) if g]
    by_name = {rec.image(i).name: rec.image(i) for i in rec.reg_image_ids()}
    return [(np.asarray(by_name[n].projection_center(), float), p) for n, p in zip(names, pos) if n in by_name]


def _vertical(flight: FlightInput, cw: np.ndarray, pg: np.ndarray, height_datum: str | None) -> dict:
    """``origin_height_m`` and ``vertical_reference``: {W}'s z = 0 in the photos' own heights (the
    median of GPS/baro height − map height), the reference those heights have."""
    h = float(np.median(pg[:, 2] - cw[:, 2]))
    if flight.heights_source == "relative_altitude":
        ref = "relative to the take-off point"
    else:
        ref = "above mean sea level (GPS)"
    return {"origin_height_m": h, "vertical_reference": ref}


def write_dem(path: Path, dem: T.Dem, sm: T.SlopeMap) -> None:
    """DIR/dem.npz: the DEM and its slope, what `slopemap measure` reads back (`load_dem`); with the
    per-cell ``confidence`` band (uint8, `terrain.CONFIDENCE_LEGEND`) where it was computed. ``frame``
    "ENU" marks the east-north-up grid (``x_min`` west edge, ``y_max`` north edge)."""
    extra = {} if dem.confidence is None else {"confidence": dem.confidence}
    with atomic.atomic_path(path) as tmp:
        np.savez_compressed(tmp, heights=dem.heights, counts=dem.counts, x_min=dem.x_min,
                            y_max=dem.y_max, cell_m=dem.cell_m, slope_deg=sm.slope_deg, aspect_deg=sm.aspect_deg,
                            frame=np.array("ENU"), **extra)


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


def pictures(terrain, marker_quads_w: np.ndarray, max_px: int) -> dict[str, np.ndarray]:
    """The map (machine drawn on it), slope and traversability pictures, north up."""
    mp, minfo = render_map_picture(terrain.xyz, terrain.rgb, max_px, terrain.bounds)
    if len(marker_quads_w):
        mp = draw_machine(mp, marker_quads_w[:, :, :2], minfo["x_min"], minfo["y_max"], minfo["metres_per_pixel"])
    slope_img = upscale(colourise(terrain.slope.slope_deg, terrain.climb_limit_deg), max_px)
    trav_img = np.zeros(terrain.traversability.shape + (3,), np.uint8)
    for k, c in TRAV_COLOURS.items():
        trav_img[terrain.traversability == k] = c
    return {"map": mp, "slope": slope_img, "traversability": upscale(trav_img, max_px)}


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
                                     description=f"DEM: {bands[0]}, frame W"
                                     + ("; band 2: confidence " + T.CONFIDENCE_LEGEND if len(bands) > 1 else "")),
                 "slope": write_raster(out / "slope.tif", sm.slope_deg, dem, geo=geo, units=["degree"],
                                       bands=[f"slope [deg], plane fits over {sm.window_m:.2f} m (NaN: no data)"],
                                       description=f"slope [deg], plane fits over {sm.window_m:.2f} m"),
                 "cloud": "cloud.ply", "model": "model/",
                 "laz": gis.write_laz(out / "cloud.laz", terrain.xyz, terrain.rgb, origin)}
        write_dem(out / "dem.npz", dem, sm)
        pngs = {}
        for name, img in pictures(terrain, marker_quads_w, conf["products"]["picture_max_px"]).items():
            pngs[name] = png_bytes(img)
            atomic.write_bytes(out / f"{name}.png", pngs[name])
        files["scene"] = scene.write_scene(out / "products.mcap", flight, rec, terrain, marker_quads_w, method, M)
    return ProductsResult(geo, files, pngs)
