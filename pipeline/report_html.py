"""``report.html``: the page a site engineer reads, built from ``report.json`` and the pictures.

What the site needs first, in plain words: where and when, the slope and traversability pictures with
their colour keys, scale bar, north arrow and coordinates (`report_figures`), how accurate the map is
as far as a real flight can tell, and the files. The precise terms (the fitted transforms, the stage
timings, the codes) stay in ``report.json`` and in a closed "technical details" section that explains
them. Self-contained: pictures as data URIs, no scripts, fonts or styles from elsewhere, so it opens
from a USB stick on a site office laptop.
"""

from __future__ import annotations

import html
import math
import re
from datetime import datetime, timezone
from pathlib import Path

from ..core import atomic
from . import report_figures as F

__all__ = ["PLAIN_WORDS", "change_section", "plain", "words", "write_change_html", "write_report_html"]

_CSS = ("body{font-family:sans-serif;max-width:1250px;margin:1em auto;padding:0 1em;color:#222}"
        "table{border-collapse:collapse;margin:.5em 0}td,th{border:1px solid #ccc;padding:2px 8px;text-align:left;"
        "vertical-align:top}th{background:#f4f4f4}svg.figure{width:100%;max-width:1100px;height:auto;display:block}"
        ".fail{background:#fdecea;padding:.5em}.note{background:#fff8e1;padding:.5em}"
        "ul.key{list-style:none;padding:0;display:flex;flex-wrap:wrap;gap:1.5em}"
        ".swatch{display:inline-block;width:1.2em;height:1em;border:1px solid #888;margin-right:.4em;"
        "vertical-align:middle}details{margin-top:2em}summary{cursor:pointer;font-weight:bold}")

PLAIN_WORDS = (("{W} x axis", "the map's up direction"), ("{W} x is", "the map's north is"),
               ("{W} x", "the map's up direction"), ("{W}", "the map grid"), ("Sim(3)", "marker fit"),
               ("Sim3", "marker fit"), ("CAMERA_INFORMATION", "the drone's camera description"),
               ("(AHRS)", "(compass)"), ("AHRS", "compass"), ("gps_footprints", "overlapping photos by GPS"),
               ("the study's one-pair scale", "scale from two markers only"),
               (" (sfm.camera.focal_fixed says whether bundle adjustment refined it)",
                " (the technical details below say whether the fit of the photos kept it or adjusted it)"),
               ("camera from the photos (exif_sensor_table)", "camera from the photos (their EXIF focal length "
                "and the camera model's sensor size)"), ("exif_sensor_table, ", ""), (" (exif_sensor_table)", ""),
               ("exif_sensor_table", "the photos' EXIF and the camera model's sensor size"),
               ("focal held at its nominal EXIF value", "focal length kept at the value the photos' EXIF gives"),
               ("bundle adjustment", "the fit of the photos"), ("no marker layout (--markers)", "no marker layout "
                "given"), ("(--markers)", ""), ("--markers", "a marker layout"),
               ("not marker-corrected", "not checked against markers"), ("marker-corrected", "checked against markers"),
               ("(1σ;", "(one standard deviation;"), ("(1σ)", "(one standard deviation)"), ("1σ", "one standard deviation"))
"""Words of the pipeline's messages that mean nothing on site, and what the page says instead."""


def words(text) -> str:
    """`text` with the pipeline's terms replaced by plain words (`PLAIN_WORDS`)."""
    s = str(text)
    for word, instead in PLAIN_WORDS:
        s = s.replace(word, instead)
    return s


def plain(text) -> str:
    """`words`, HTML-escaped."""
    return html.escape(words(text))


def _table(rows: list[list], head: list[str] | None = None, cls: str = "") -> str:
    def cell(v):
        if isinstance(v, float):
            return f"{v:.4g}" if abs(v) < 1e4 else f"{v:.1f}"
        return html.escape(str(v))
    out = [f"<table class='{cls}'>" if cls else "<table>"]
    if head:
        out.append("<tr>" + "".join(f"<th>{html.escape(h)}</th>" for h in head) + "</tr>")
    for r in rows:
        out.append("<tr>" + "".join(f"<td>{cell(v)}</td>" for v in r) + "</tr>")
    out.append("</table>")
    return "\n".join(out)


def write_report_html(path: Path, report: dict, pictures: dict[str, bytes]) -> None:
    """The page, beside report.json; the product files listed are those in `path`'s folder now."""
    r = report
    path = Path(path)
    parts = _html_head(r) + _html_status(r) + _html_pictures(r, pictures) + _html_accuracy(r)
    parts += _html_warnings(r) + _html_evaluation(r.get("evaluation"))
    parts += change_section(r["change"], None) if isinstance(r.get("change"), dict) else []
    parts += _html_files(path.parent, path.name)
    parts += _html_technical(r)
    site = (r.get("input") or {}).get("site") or {}
    title = f"Slope map — {site.get('name') or r.get('flight_id') or 'no flight'}"
    page = (f"<!doctype html><html lang='en'><head><meta charset='utf-8'><title>{html.escape(title)}</title>"
            f"<style>{_CSS}</style></head><body>" + "\n".join(parts) + "</body></html>")
    atomic.write_text(path, page)


# -- where and when ---------------------------------------------------------------------------------

def _html_head(r: dict) -> list[str]:
    inp = r.get("input") or {}
    site = inp.get("site") or {}
    name = site.get("name") or "not given"
    rows = [["Site", name + (f" — {site['description']}" if site.get("description") else "")],
            ["Flight", r.get("flight_id") or "unknown"], ["Flight date and time", flight_time(r)],
            ["Location", location_text(r)], ["Coordinate system", crs_text(r)], ["Heights", heights_text(r)],
            ["North", north_text(r)]]
    title = site.get("name") or r.get("flight_id") or ""
    return [f"<h1>Slope map — {html.escape(str(title))}</h1>",
            "<table class='facts'>" + "".join(f"<tr><th>{html.escape(k)}</th><td class='{_slug(k)}'>"
                                               f"{html.escape(str(v))}</td></tr>" for k, v in rows) + "</table>"]


def _slug(s: str) -> str:
    return re.sub(r"[^a-z]+", "-", s.lower()).strip("-")


def flight_time(r: dict) -> str:
    """"2026-12-16 10:03–10:12 UTC (19:03–19:12 local time, Asia/Tokyo)", from ``input.time``.

    A camera clock with no time zone (``zone_known`` false) is shown as the clock's reading and said to
    be one; the site's zone, where known, is named as what the clock was probably set to."""
    t = (r.get("input") or {}).get("time") or {}
    start, end = t.get("start_ns"), t.get("end_ns")
    if not isinstance(start, int):
        return "unknown (the flight record and the photos carry no time)"
    end = end if isinstance(end, int) and end >= start else start
    a, b = (datetime.fromtimestamp(x / 1e9, timezone.utc) for x in (start, end))
    zone = local_zone(r)
    src = f"; from {t['source']}" if t.get("source") else ""
    if t.get("zone_known") is False:
        guess = (f" (if it was set to the site's local time, {zone.key}: "
                 f"{_as_utc(a, zone):%H:%M}–{_as_utc(b, zone):%H:%M} UTC)" if zone is not None else "")
        return f"{a:%Y-%m-%d %H:%M}–{b:%H:%M} by the camera's clock, time zone not recorded{guess}{src}"
    text = f"{a:%Y-%m-%d %H:%M}–{b:%H:%M} UTC"
    if zone is not None:
        la, lb = a.astimezone(zone), b.astimezone(zone)
        day = "" if la.date() == a.date() else f"{la:%Y-%m-%d} "
        text += f" ({day}{la:%H:%M}–{lb:%H:%M} local time, {zone.key})"
    return text + src


def _as_utc(clock: datetime, zone) -> datetime:
    """A clock reading (held as if UTC) read as local time in `zone`, in UTC."""
    return clock.replace(tzinfo=zone).astimezone(timezone.utc)


def local_zone(r: dict):
    """The time zone at the site (timezonefinder on the map's position); None where the map is not on the Earth."""
    centre = _centre(r)
    if centre is None:
        return None
    try:
        from zoneinfo import ZoneInfo

        from timezonefinder import TimezoneFinder

        key = TimezoneFinder().timezone_at(lat=centre[0], lng=centre[1])
        return ZoneInfo(key) if key else None
    except Exception:  # noqa: BLE001 - no zone data: the page gives UTC only
        return None


def _centre(r: dict) -> tuple[float, float] | None:
    e = F.grid_extent(r)
    corners = F.corner_coordinates(e, r.get("georeference")) if e is not None else None
    if corners:
        return corners["centre"]
    origin = F.geo_origin(r.get("georeference"))
    return (origin[0], origin[1]) if origin else None


def location_text(r: dict) -> str:
    c = _centre(r)
    if c is None:
        return "not known: the map is not tied to the Earth (no GPS on the photos, or the map is not north-up)"
    lat, lon = c
    return f"{abs(lat):.6f}° {'N' if lat >= 0 else 'S'}, {abs(lon):.6f}° {'E' if lon >= 0 else 'W'} (map centre, WGS 84)"


_CRS_NAMES = {"EPSG:4326": "WGS 84 latitude/longitude, degrees"}


def crs_text(r: dict) -> str:
    """The rasters' coordinate system, named (UTM zones from their EPSG code)."""
    dem = (r.get("products") or {}).get("dem") or {}
    crs = dem.get("crs") or (r.get("georeference") or {}).get("crs")
    if not crs:
        return ("none: a local grid in metres around the map's origin, not tied to the Earth"
                if r.get("products") else "no map")
    m = re.fullmatch(r"EPSG:32([67])(\d\d)", str(crs))
    name = (f"WGS 84 / UTM zone {int(m.group(2))}{'N' if m.group(1) == '6' else 'S'}, metres" if m
            else _CRS_NAMES.get(str(crs), ""))
    return f"{crs} ({name})" if name else str(crs)


def heights_text(r: dict) -> str:
    geo = r.get("georeference") or {}
    ref = geo.get("vertical_reference")
    if ref:
        h0 = geo.get("origin_height_m")
        return str(ref) + (f"; the map's zero is at {h0:.2f} m" if isinstance(h0, (int, float)) else "")
    band = ((r.get("products") or {}).get("dem") or {}).get("bands") or []
    text = str(band[0]).split(" [m]")[0] if band else geo.get("height_datum") or ""
    return f"metres, {words(text)}" if text else "metres"


def north_text(r: dict) -> str:
    """What the map's north is and how sure: the georeference's or attitude's own words when given."""
    geo, att = r.get("georeference") or {}, r.get("attitude") or {}
    src = geo.get("north") or att.get("north_source")
    sigma = geo.get("north_sigma_deg")
    if src:
        return str(src) + (f", uncertain by ±{sigma:.1f}°" if isinstance(sigma, (int, float)) else "")
    if (r.get("correction") or {}).get("method") == "gps":
        return "from the photos' GPS positions"
    if not F.north_up(r):
        return "not known: the map is turned to the machine's heading, not to north"
    if att.get("yaw_reference") == "north":
        sd = att.get("yaw_std_deg")
        return ("magnetic north, from the machine's compass (not corrected for declination or the machine's steel)"
                + (f", uncertain by ±{sd:.1f}° or more" if isinstance(sd, (int, float)) else ""))
    return "not known"


# -- status and pictures ----------------------------------------------------------------------------

_STATUS = {"ok": ("#2e7d32", "Map made; every check passed."),
           "degraded": ("#e65100", "Map made, but less accurate or less complete than it should be:"),
           "failed": ("#c62828", "No map was made:")}


def _html_status(r: dict) -> list[str]:
    status = str(r.get("status"))
    colour, sentence = _STATUS.get(status, ("#c62828", f"The run did not finish (status {status})."))
    parts = [f"<p class=status style='color:{colour}'><b>{html.escape(sentence)}</b></p>"]
    for d in r.get("degraded") or []:
        missing = d.get("missing")
        extra = f" Not in the map: {html.escape(', '.join(map(str, missing)))}." if missing else ""
        parts.append(f"<p class=fail>{plain(d.get('reason', ''))}{extra}</p>")
    if r.get("failure"):
        parts.append(f"<p class=fail>{plain(r['failure'].get('reason', ''))}</p>")
    return parts


_FIGURES = (("slope", "Slope", "How steep the ground is, from plane fits over {window}."),
            ("traversability", "Where the machine can drive", "Against its climb limit of {climb}."),
            ("map", "Top view", "The ground seen from above, from the photos' colours."))


def _html_pictures(r: dict, pictures: dict[str, bytes]) -> list[str]:
    e = F.grid_extent(r)
    ter = r.get("terrain") or {}
    climb = ter.get("climb_limit_deg") or (ter.get("slope_statistics") or {}).get("climb_limit_deg")
    window = ter.get("slope_window_m")
    fill = {"window": f"{window:.2f} m" if isinstance(window, (int, float)) else "a few cells",
            "climb": f"{climb:.1f}°" if isinstance(climb, (int, float)) else "unknown"}
    parts = []
    if e is not None and not e.north_up:
        parts.append("<p class=note>This map is not turned to north: the top of each picture is the machine's "
                     "heading, and the coordinates are metres ahead of and to the right of the machine.</p>")
    for key, title, caption in _FIGURES:
        if key not in pictures:
            continue
        parts.append(f"<h2>{html.escape(title)}</h2><p>{html.escape(caption.format(**fill))}</p>")
        parts.append(F.figure_svg(pictures[key], e, title))
        parts.append(_key_for(key, climb, r))
    corners = F.corner_coordinates(e, r.get("georeference")) if e is not None and pictures else None
    if corners:
        rows = [[k, f"{lat:.6f}", f"{lon:.6f}"] for k, (lat, lon) in corners.items()]
        parts.append("<h3>Corners of the pictures (WGS 84)</h3>"
                     + _table(rows, ["corner", "latitude [°]", "longitude [°]"], cls="corners"))
    return parts


def _key_for(key: str, climb, r: dict) -> str:
    if key == "map":
        return F.map_key(machine=_has_machine(r))
    if not isinstance(climb, (int, float)):
        return ""
    if key == "slope":
        return F.slope_key(float(climb))
    m = re.search(r"below ([\d.]+)°", str(r.get("traversability_legend") or ""))
    caution = float(m.group(1)) / climb if m and climb else None
    return F.traversability_key(float(climb), caution)


def _has_machine(r: dict) -> bool:
    """Whether the map was made with the machine's markers (a GPS-only survey has no machine drawn)."""
    if (r.get("correction") or {}).get("method") == "gps":
        return False
    inp = r.get("input") or {}
    return not ("markers" in inp and inp["markers"] is None)


# -- accuracy ---------------------------------------------------------------------------------------

def _num(d: dict, k: str):
    v = (d or {}).get(k)
    return v if isinstance(v, (int, float)) and not isinstance(v, bool) else None


def _html_accuracy(r: dict) -> list[str]:
    """How accurate the map is as far as a real flight can tell (no simulated truth): one row per check."""
    rows = _photo_rows(r) + _marker_rows(r) + _gps_rows(r) + _imu_rows(r) + _coverage_rows(r)
    rows.append(["North", north_text(r), "Where the pictures' north comes from; a wrong north turns the map, "
                 "not its slopes."])
    return ["<h2 id='accuracy'>Accuracy</h2>", _table(rows, ["check", "result", "what it means"], cls="accuracy")]


def _photo_rows(r: dict) -> list[list]:
    sfm = r.get("sfm") or {}
    if _num(sfm, "registered") is None:
        return []
    skipped = len((r.get("input") or {}).get("skipped_images") or [])
    left = f"; {skipped} unreadable, left out" if skipped else ""
    return [["Photos used", f"{sfm['registered']} of {sfm.get('images')} photos placed in the map{left}",
             "Photos that could not be placed leave gaps where only they looked."]]


def _marker_rows(r: dict) -> list[list]:
    sc = r.get("scale") or {}
    if sc.get("method") == "gps" or _num(sc, "rms_m") is None:
        return []
    n = len(sc.get("inlier_markers") or [])
    worst = max(((float(v), k) for k, v in (sc.get("marker_residual_m") or {}).items()), default=None)
    out = sc.get("outlier_markers") or []
    text = (f"{1000 * sc['rms_m']:.1f} mm root mean square over {n} markers (horizontal "
            f"{1000 * (_num(sc, 'rms_horizontal_m') or 0):.1f} mm, vertical {1000 * (_num(sc, 'rms_vertical_m') or 0):.1f} mm)")
    if worst:
        text += f"; worst marker {worst[1]}: {1000 * worst[0]:.1f} mm"
    if out:
        text += f"; left out as not fitting: markers {', '.join(map(str, out))}"
    return [["Markers on the machine", text, "How far the markers' corners in the map are from where the machine's "
             "marker layout puts them. It shows how well the map fits the markers it was "
             "scaled and levelled with; away from the machine the error is larger."]]


def _gps_rows(r: dict) -> list[list]:
    sc, geo = r.get("scale") or {}, r.get("georeference") or {}
    rows = []
    if sc.get("method") == "gps":
        rows.append(["Drone GPS against the map", f"{_num(sc, 'rms_horizontal_m') or 0:.2f} m horizontal, "
                     f"{_num(sc, 'rms_vertical_m') or 0:.2f} m vertical (root mean square)",
                     "The map was scaled and levelled from the drone's GPS alone (no machine markers seen): this is "
                     "how far the photo positions are from the fitted map."])
        # The degraded entry's slope error adds the focal length's share to the GPS fit's level error.
        nm = next((d for d in r.get("degraded") or [] if d.get("code") == "no_markers"), {})
        err = _num(sc, "expected_scale_error_pct")
        lvl = next((v for v in (_num(nm, "expected_slope_error_deg"), _num(sc, "expected_slope_error_deg"))
                    if v is not None), None)
        rows.append(["Expected error from GPS", (f"lengths ±{err:.2g} %" if err is not None else "lengths: unknown")
                     + (f", slopes ±{lvl:.2g}°" if lvl is not None else ", slopes: unknown"),
                     "One standard deviation, from the spread of the GPS fixes."])
    elif _num(geo, "gps_residual_rms_m") is not None:
        rows.append(["Drone GPS against the map", f"{geo['gps_residual_rms_m']:.2f} m (root mean square)",
                     "How far the drone's GPS positions are from the camera positions in the map. Drone GPS is good "
                     "to a few metres, so this mostly measures the GPS; metres more would mean the map is misplaced."])
    if _north_from_gps(r):
        rows += _gps_north_rows(r)
    elif _num(geo, "heading_vs_gps_deg") is not None:
        rows.append(["Map north against the GPS track", f"{geo['heading_vs_gps_deg']:+.2f}°",
                     "The turn between the map and the drone's GPS positions."])
    return rows


def _north_from_gps(r: dict) -> bool:
    """Whether the map was turned onto the photos' GPS positions (its turn against them is then 0 by construction)."""
    geo, att = r.get("georeference") or {}, r.get("attitude") or {}
    src = str(geo.get("north") or att.get("north_source") or "")
    return "GPS" in src or (not src and (r.get("correction") or {}).get("method") == "gps")


def _gps_north_rows(r: dict) -> list[list]:
    """How well the drone's GPS fixes the map's north: the heading fit's σ, its residual and what it rests on."""
    geo, att = r.get("georeference") or {}, r.get("attitude") or {}
    fit = att.get("gps_heading_fit") or geo.get("gps_heading_fit") or {}
    sigma = next((v for v in (_num(fit, "sigma_deg"), _num(att, "north_sigma_deg"), _num(geo, "north_sigma_deg"))
                  if v is not None), None)
    parts = [f"north good to ±{sigma:.2f}° (one standard deviation)" if sigma is not None else "north: uncertainty unknown"]
    n, used, spread = _num(fit, "photos"), _num(fit, "inliers"), _num(fit, "spread_m")
    if n is not None:
        parts.append(f"fitted to {int(used if used is not None else n)} of {int(n)} photos' GPS positions"
                     + (f" spread over {spread:.0f} m" if spread is not None else ""))
    if _num(fit, "residual_rms_m") is not None:
        parts.append(f"the photos lie {fit['residual_rms_m']:.2f} m from the fitted positions (root mean square)")
    return [["North from the drone's GPS", "; ".join(parts),
             "The map is turned so that its camera positions line up with the drone's GPS positions; the "
             "figure is how far that turn can be wrong. Over a longer flight path it is better known."]]


def _imu_rows(r: dict) -> list[list]:
    att = r.get("attitude") or {}
    if (r.get("correction") or {}).get("method") == "gps" or att.get("source") in (None, "none"):
        return []
    if att.get("source") != "imu":
        return [["Machine tilt", f"roll {_num(att, 'roll_deg') or 0:.2f}°, pitch {_num(att, 'pitch_deg') or 0:.2f}°, "
                 "given by hand", "The map is levelled with these angles."]]
    spread, sem = _tilt_spread(att), _pair(att, "_std_deg", 3)
    moved = " The machine moved during the flight: the stretch covering most photos was used." if att.get("moved") else ""
    text = (f"still for {_num(att, 'stationary_s') or 0:.1f} s ({att.get('samples', 0)} readings): roll "
            f"{_num(att, 'roll_deg') or 0:.2f}°, pitch {_num(att, 'pitch_deg') or 0:.2f}°")
    if spread:
        text += f"; readings scatter by {spread} (standard deviation)"
    if sem:
        text += f"; their average is good to {sem} (standard error)"
    return [["Machine tilt sensor", text,
             "How much single tilt readings scatter while the machine stood still (vibration and sensor noise), "
             "and how well their average, which levels the map, is known. The average does not show a sensor "
             "that is mounted crooked." + moved]]


def _pair(d: dict, suffix: str, digits: int) -> str:
    """"roll ±0.17°, pitch ±0.16°" from d["roll" + suffix], d["pitch" + suffix] ("" when neither is a number)."""
    return ", ".join(f"{k} ±{d[k + suffix]:.{digits}f}°" for k in ("roll", "pitch") if _num(d, k + suffix) is not None)


def _tilt_spread(att: dict) -> str:
    """The readings' own spread: the stationary stretch covering most photos (as `source` picks it)."""
    segs = [s for s in att.get("segments") or [] if isinstance(s, dict) and _num(s, "roll_std_deg") is not None]
    if not segs:
        return ""
    best = max(segs, key=lambda s: (_num(s, "photos") or 0, _num(s, "duration_s") or 0))
    return _pair(best, "_std_deg", 2)


def _coverage_rows(r: dict) -> list[list]:
    cov = (r.get("terrain") or {}).get("coverage") or {}
    if _num(cov, "measured_fraction") is None:
        return []
    return [["Ground measured", f"{100 * cov['measured_fraction']:.0f} % of the area the photos cover; "
             f"{100 * (_num(cov, 'interpolated_fraction') or 0):.0f} % filled in from neighbouring cells",
             "Filled-in cells are guesses between measured ones; empty ones show as grey."]]


def _html_warnings(r: dict) -> list[str]:
    if not r.get("warnings"):
        return []
    gps = _north_from_gps(r)
    note = " The map's north came from the drone's GPS, not from the compass."
    return ["<h2>Things to check</h2><ul class='warnings'>"
            + "".join(f"<li>{plain(w)}{note if gps and _about_compass(w) else ''}</li>" for w in r["warnings"])
            + "</ul>"]


def _about_compass(warning: str) -> bool:
    return "magnetometer" in warning or "magnetic north" in warning


def _html_evaluation(ev: dict | None) -> list[str]:
    if not ev:
        return []
    rows = [[g["name"], g["true_m"], g["estimated_m"], g["error_pct"]] for g in ev.get("gauges", [])]
    parts = ["<h2>Accuracy against the simulated truth</h2><p>This site is simulated: its true shape is known.</p>"
             + _table(rows, ["distance", "true [m]", "in the map [m]", "error [%]"])]
    rs = ev.get("region_slope")
    if rs:
        parts.append(_table([[rs["true_deg"], rs["estimated_deg"], rs["error_deg"]]],
                            ["slope of the test area, true [°]", "in the map [°]", "error [°]"]))
    if ev.get("point_rms_m") is not None:
        parts.append(f"<p>Height error against the true ground: {ev['point_rms_m']:.4f} m root mean square "
                     f"({ev.get('points_compared')} points)</p>")
    return parts


# -- files ------------------------------------------------------------------------------------------

FILE_NOTES = {"report.html": "this page", "report.json": "every figure of this run, for programs",
              "dem.tif": "height map (GeoTIFF; opens in QGIS and other GIS tools)",
              "slope.tif": "slope in degrees (GeoTIFF)", "dem.npz": "height and slope grids, for slopemap measure",
              "dem.json": "where the height map's grid lies", "slope.json": "where the slope grid lies",
              "cloud.ply": "coloured point cloud (PLY; opens in CloudCompare, MeshLab)",
              "cloud.laz": "coloured point cloud (LAZ; opens in CloudCompare, QGIS)",
              "products.mcap": "the map for Foxglove", "map.png": "top view picture", "slope.png": "slope picture",
              "traversability.png": "where the machine can drive, picture",
              "model": "the photos' positions and the 3D points (COLMAP model)",
              "work": "working files kept to make the next run faster (can be deleted)",
              "features": "photo features kept to make the next run faster (can be deleted)",
              "change.json": "what changed since the previous flight, for programs",
              "change.html": "what changed since the previous flight, page",
              "dod.tif": "height change since the previous flight (GeoTIFF: change, changed or not, threshold)",
              "dod.png": "height change picture", "site_dem.tif": "the site's height map with this flight put in "
              "(GeoTIFF)", "site_dem.npz": "the site's height map with this flight put in, for slopemap measure",
              "dod.json": "where the height change grid lies", "site_dem.json": "where the site height map's grid lies"}


def _size(n: int) -> str:
    for unit, k in (("GB", 1 << 30), ("MB", 1 << 20), ("kB", 1 << 10)):
        if n >= k:
            return f"{n / k:.1f} {unit}"
    return f"{n} B"


def _tree_size(p: Path) -> tuple[int, int]:
    """(bytes, files) under `p`; what cannot be read counts nothing."""
    total = files = 0
    for f in p.rglob("*"):
        try:
            if f.is_file():
                total += f.stat().st_size
                files += 1
        except OSError:
            continue
    return total, files


def product_files(out: Path, page: str = "report.html") -> list[tuple[str, str, str]]:
    """(name, size, what it is) of every file and folder in `out` now; the page being written is "this page"."""
    rows = []
    try:
        entries = sorted(out.iterdir(), key=lambda p: (p.is_dir(), p.name))
    except OSError:
        return rows
    for p in entries:
        if p.name.startswith(".") or p.name.endswith(".tmp"):
            continue
        if p.name == page:
            rows.append((p.name, "—", FILE_NOTES[page]))
        elif p.is_dir():
            size, n = _tree_size(p)
            rows.append((p.name + "/", f"{_size(size)} in {n} files", FILE_NOTES.get(p.name, "")))
        else:
            try:
                rows.append((p.name, _size(p.stat().st_size), FILE_NOTES.get(p.name, "")))
            except OSError:
                continue
    if not any(name == page for name, _, _ in rows):
        rows.insert(0, (page, "—", FILE_NOTES[page]))
    return rows


def _html_files(out: Path, page: str) -> list[str]:
    rows = product_files(out, page)
    return ["<h2 id='files'>Files</h2><p>In the folder " + html.escape(out.name or str(out)) + ":</p>"
            + _table([list(r) for r in rows], ["file", "size", "what it is"], cls="files")]


# -- technical details ------------------------------------------------------------------------------

_TERMS = ("<p>Terms: the <i>marker fit</i> (a similarity transform, \"Sim3\") scales, turns and shifts the "
          "photo model onto the machine's marker layout; <i>the map grid</i> ({W} in report.json) is the frame "
          "the map is drawn in; the <i>reprojection error</i> is how far, in pixels, a 3D point lands from "
          "where the photos saw it; <i>bundle adjustment</i> refines the cameras and points together. "
          "Codes are those of report.json.</p>")


def _html_technical(r: dict) -> list[str]:
    """The precise figures, closed by default, with the terms explained."""
    parts = ["<details class='technical'><summary>Technical details</summary>", _TERMS,
             f"<p>report.json status: <b>{html.escape(str(r.get('status')))}</b></p>"]
    codes = [[d.get("code", ""), d.get("reason", "")] for d in r.get("degraded") or []]
    if r.get("failure"):
        codes.append([r["failure"].get("code", ""), r["failure"].get("reason", "")])
    if codes:
        parts.append("<h3>Status codes</h3>" + _table(codes, ["code", "reason"]))
    summary = _summary_rows(r)
    if summary:
        parts.append("<h3>Summary</h3>" + _table(summary, ["", ""]))
    if (r.get("frames") or {}).get("W"):
        parts.append("<h3>Map grid</h3>" + _table([[k, v] for k, v in r["frames"].items()], ["frame", "definition"]))
    parts += _html_details(r)
    parts.append("</details>")
    return parts


def _summary_rows(r: dict) -> list[list]:
    summary = []
    sfm = r.get("sfm") or {}
    if sfm:
        summary += [["photos registered", f"{sfm.get('registered')} / {sfm.get('images')}"],
                    ["3D points", sfm.get("points")], ["mean reprojection error [px]", sfm.get("mean_reproj_px")],
                    ["photo pairs matched (how they were chosen)", f"{sfm.get('pairs')} ({sfm.get('pairing')})"]]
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
        summary += [["scale s (Sim3 over all marker corners)", f"{sc.get('scale'):.7g}"],
                    ["marker corner RMS [m] (horizontal / vertical)",
                     f"{sc.get('rms_m', 0):.4f} ({sc.get('rms_horizontal_m', 0):.4f} / {sc.get('rms_vertical_m', 0):.4f})"],
                    ["markers used / left out", f"{sc.get('inlier_markers')} / {sc.get('outlier_markers')}"]]
        ops = sc.get("one_pair_scale")
        if ops:
            summary.append(["scale from two markers only (a check of the Sim3 scale)",
                            f"{ops['scale']:.6g} (markers {ops['markers']}, {ops['vs_sim3_pct']:+.3f} % vs Sim3)"])
    summary += _attitude_rows(r) + _terrain_rows(r)
    return summary


def _terrain_rows(r: dict) -> list[list]:
    rows = []
    cov = (r.get("terrain") or {}).get("coverage") or {}
    if cov.get("footprint_cells"):
        rows.append(["DEM cells measured / interpolated (of the photos' common footprint)",
                     f"{100 * cov['measured_fraction']:.1f} % / {100 * cov['interpolated_fraction']:.1f} %"
                     f" of {cov['footprint_cells']}"])
    st = (r.get("terrain") or {}).get("slope_statistics") or {}
    if st.get("cells"):
        rows += [["slope mean / p95 / max [°]", f"{st['mean_deg']:.2f} / {st['p95_deg']:.2f} / {st['max_deg']:.2f}"],
                 ["area over the climb limit", f"{100 * st['fraction_over_limit']:.1f} % (limit {st['climb_limit_deg']}°)"]]
    return rows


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
    up = att.get("north_source") or ("magnetic north" if att.get("yaw_reference") == "north" else "the machine's heading")
    yaw = att["yaw_map_deg"] if att.get("yaw_map_deg") is not None else att.get("yaw_deg", 0)
    rows = [["machine roll [°]", f"{att.get('roll_deg', 0):.3f}{sd(att.get('roll_std_deg'))}"],
            ["machine pitch [°]", f"{att.get('pitch_deg', 0):.3f}{sd(att.get('pitch_std_deg'))}"],
            ["machine yaw [°] / the map's north", f"{yaw:.2f} / {up}"]]
    if att.get("heading_true_deg") is not None:
        rows.append(["machine heading from true north, clockwise [°]", f"{att['heading_true_deg']:.2f}"])
    return rows + [["attitude source", att.get("source")]]


def _html_details(r: dict) -> list[str]:
    parts = []
    sc = r.get("scale") or {}
    if sc.get("pairs"):
        rows = [[f"{p['a']}–{p['b']}", p["true_m"], p["map_m"], p["error_pct"], p["horizontal_error_m"],
                 p["vertical_error_m"], p["one_pair_scale"]] for p in sc["pairs"]]
        parts.append("<h3>Marker distances</h3>" + _table(
            rows, ["pair", "layout [m]", "map [m]", "error [%]", "horizontal error [m]", "vertical error [m]",
                   "scale from this pair alone"]))
    if r.get("markers", {}).get("corners"):
        rows = [[c["marker"], c["corner"], c["views"], c["inlier_views"], c["rms_px"], c["max_angle_deg"]]
                for c in r["markers"]["corners"]]
        parts.append("<h3>Marker corners</h3>" + _table(
            rows, ["marker", "corner", "views", "used", "reprojection RMS [px]", "ray angle [°]"]))
    if r.get("timings_s"):
        parts.append("<h3>Timings</h3>" + _table([[k, v] for k, v in r["timings_s"].items()], ["stage", "seconds"]))
    return parts


# -- what changed since the previous flight -------------------------------------------------------------

def write_change_html(path: Path, change: dict, dod_png: bytes | None) -> None:
    """change.html: the change between two flights (`change_section`), self-contained like report.html."""
    new = (change.get("new_flight") or {}).get("id") or "the new flight"
    title = f"What changed — {new}"
    page = (f"<!doctype html><html lang='en'><head><meta charset='utf-8'><title>{html.escape(title)}</title>"
            f"<style>{_CSS}</style></head><body><h1>{html.escape(title)}</h1>"
            + "\n".join(change_section(change, dod_png)) + "</body></html>")
    atomic.write_text(Path(path), page)


def _when(f: dict) -> str:
    t = f.get("time_ns")
    if not isinstance(t, (int, float)):
        return "time unknown"
    return datetime.fromtimestamp(t / 1e9, tz=timezone.utc).strftime("%Y-%m-%d %H:%M UTC")


def change_section(ch: dict, dod_png: bytes | None) -> list[str]:
    """"What changed since <previous flight>": volumes with their ±, the changed regions, the machine's
    move, the slopes now over the climb limit, the alignment in plain words; or why it was refused."""
    old = ch.get("old_flight") or {}
    parts = [f"<section class='change'><h2>What changed since {html.escape(str(old.get('id') or 'the previous flight'))}"
             f" ({html.escape(_when(old))})</h2>"]
    if ch.get("status") != "ok":
        parts.append(f"<p class='fail refused'>Not compared: {plain(ch.get('reason') or 'unknown reason')}</p>")
        parts += _alignment_words(ch.get("alignment"))
        return parts + ["</section>"]
    sig = ch.get("volume_sigma_m3")
    pm = f" ± {sig:.2f}" if isinstance(sig, (int, float)) else ""
    parts.append(_table([["dug out (cut)", f"{ch.get('cut_m3', 0):.2f}{pm} m³"],
                         ["added (fill)", f"{ch.get('fill_m3', 0):.2f}{pm} m³"],
                         ["net (fill − cut)", f"{ch.get('net_m3', 0):+.2f}{pm} m³"],
                         ["area compared", f"{ch.get('compared_area_m2', 0):.1f} m²"],
                         ["area changed", f"{ch.get('changed_area_m2', 0):.1f} m²"]], ["since the previous flight",
                                                                                        "how much"], cls="volumes"))
    parts += _region_rows(ch.get("regions") or [])
    parts += _machine_words(ch.get("machine")) + _over_limit_words(ch.get("slope_now_over_limit"))
    if dod_png is not None:
        parts.append("<h3>Height change</h3>" + F.figure_svg(dod_png, _change_extent(ch), "height change"))
        parts.append(F.dod_key(float((ch.get("picture") or {}).get("scale_m") or 0.5)))
        parts.append("<p class='dod-grey'>Grey: not compared, where either map has no ground and under both "
                     "machines' footprints (where the machine stood in either flight: it is not terrain).</p>")
    parts += _seam_words(ch.get("site_map")) + _alignment_words(ch.get("alignment"))
    return parts + ["</section>"]


def _change_extent(ch: dict):
    g = ch.get("dod_grid_w") or {}
    if not all(isinstance(g.get(k), (int, float)) for k in ("x_min", "y_max", "cell_m", "rows", "cols")):
        return None
    return F.Extent(g["x_min"], g["x_min"] + g["cols"] * g["cell_m"], g["y_max"] - g["rows"] * g["cell_m"],
                    g["y_max"], bool(ch.get("georeference")))


def _region_rows(regions: list[dict]) -> list[str]:
    if not regions:
        return ["<p class='regions'>No region changed by more than its detection threshold.</p>"]
    rows = [[r.get("id"), "cut (lower)" if r.get("kind") == "cut" else "fill (higher)",
             f"{r.get('volume_m3', 0):.2f} ± {r.get('volume_sigma_m3', 0):.2f}", f"{r.get('area_m2', 0):.1f}",
             f"{r.get('max_abs_m', 0):.2f}", _place(r.get("centroid_w"))]
            for r in regions]
    return ["<h3>Changed regions</h3>" + _table(rows, ["region", "kind", "volume [m³]", "area [m²]",
                                                     "deepest or highest [m]", "centre, from the map origin"],
                                              cls="regions")]


def _machine_words(m: dict | None) -> list[str]:
    if not m:
        return []
    if not m.get("moved"):
        return ["<p class='machine'>The machine has not moved between the flights.</p>"]
    turn = float(m.get("turn_deg") or 0.0)
    way = "anticlockwise" if turn > 0 else "clockwise"  # about the vertical, seen from above
    return [f"<p class='machine'>The machine moved {m.get('horizontal_shift_m', 0):.2f} m{_heading(m.get('shift_m'))}"
            f" and turned {abs(turn):.1f}° {way} (tilt changed by {m.get('tilt_change_deg', 0):.1f}°).</p>"]


_COMPASS = ("east", "north-east", "north", "north-west", "west", "south-west", "south", "south-east")


def _heading(shift) -> str:
    """" towards the north-west (1.5 m west, 2.6 m north)": a shift (east, north[, up]) in the previous
    map's {W} in words ("" when it is not two numbers)."""
    try:
        e, n = (float(v) for v in list(shift)[:2])
    except (TypeError, ValueError):
        return ""
    if not (math.isfinite(e) and math.isfinite(n)) or math.hypot(e, n) == 0:
        return ""
    name = _COMPASS[round(math.degrees(math.atan2(n, e)) / 45.0) % 8]
    return (f" towards the {name} ({abs(e):.1f} m {'east' if e >= 0 else 'west'}, "
            f"{abs(n):.1f} m {'north' if n >= 0 else 'south'})")


def _over_limit_words(s: dict | None) -> list[str]:
    if not s or not s.get("cells"):
        return ["<p class='slope-limit'>No ground became steeper than the climb limit.</p>"]
    return [f"<p class='slope-limit note'>{s['area_m2']:.1f} m² of ground is now steeper than the climb limit "
            f"{s.get('climb_limit_deg', 0):.0f}° (around {_place(s.get('centre_w'))} of the map origin).</p>"]


def _place(xy) -> str:
    """"4.1 m west, 3.5 m north": a point of the map grid from the map origin, in words."""
    x, y = (list(xy or [0.0, 0.0]) + [0.0, 0.0])[:2]
    return f"{abs(x):.1f} m {'east' if x >= 0 else 'west'}, {abs(y):.1f} m {'north' if y >= 0 else 'south'}"


def _seam_words(site: dict | None) -> list[str]:
    seam = (site or {}).get("seam") or {}
    if not seam.get("edges"):
        return []
    step = seam.get("median_step_m")
    return [f"<p class='seam'>Site map: the new flight covers {100 * site.get('new_covers_fraction', 0):.0f} % of "
            f"the previous map; the seam between them is {seam['length_m']:.1f} m long, with a median height step "
            f"of {1000 * step:.0f} mm across it.</p>"]


def _alignment_words(a: dict | None) -> list[str]:
    if not a:
        return []
    how = ("through the machine's markers (it had not moved)" if a.get("method") == "markers"
           else "on the ground that did not change (the machine had moved)")
    rms = a.get("rms_m")
    fit = f"; they agree to {1000 * rms:.0f} mm (root mean square)" if isinstance(rms, (int, float)) else ""
    trust = "" if a.get("trustworthy") else f" Not trusted: {plain(a.get('reason') or '')}."
    return [f"<p class='alignment'>The two flights were lined up {how}{fit}.{trust}</p>"]
