"""The report's pictures as inline SVG: the PNG with coordinates, a scale bar, a north arrow and a colour key.

Drawn around the PNG in SVG rather than into it, so the text stays sharp at any zoom and the PNGs the
products stage writes stay plain data. Everything is inline (the PNG as a data URI): the page loads
nothing from elsewhere.

The pictures cover the DEM grid, north-up when the map is: row 0 the north edge (largest northing),
column 0 the west edge. `grid_extent` reads the grid from report.json in either layout of {W}: x east,
y north (``x_min``, ``y_max``) or the older x north, y west (``x_max``, ``y_max``).
"""

from __future__ import annotations

import base64
import html
import math
import struct
from dataclasses import dataclass

from ..core import geodesy
from . import terrain as T
from .pictures import DOD_BELOW_THRESHOLD_FADE, DOD_NO_DATA_RGB, DOD_STOPS, MACHINE_RGB, SLOPE_STOPS, TRAV_COLOURS

__all__ = ["Extent", "dod_key", "figure_svg", "grid_extent", "nice_step", "slope_key", "traversability_key"]

EARTH_RADIUS_M = 6371000.0


@dataclass(frozen=True)
class Extent:
    """The picture's edges in metres on the site grid: east of the map origin (west/east edges) and north
    of it (south/north edges). When the map is not north-up, "north" is the machine's heading."""

    west: float
    east: float
    south: float
    north: float
    north_up: bool


def grid_extent(r: dict) -> Extent | None:
    """The DEM grid's edges from report.json (None when the report has no grid)."""
    dem = (r.get("products") or {}).get("dem") or {}
    dem = dem.get("grid_w") or dem  # the grid in {W} the pictures are drawn on (dem.tif itself may be reprojected)
    ter = r.get("terrain") or {}
    rows, cols = dem.get("rows", ter.get("rows")), dem.get("cols", ter.get("cols"))
    cell = dem.get("cell_m", ter.get("cell_m"))
    if not all(isinstance(v, (int, float)) for v in (rows, cols, cell)):
        return None
    if isinstance(dem.get("x_min"), (int, float)) and isinstance(dem.get("y_max"), (int, float)):
        west, north = float(dem["x_min"]), float(dem["y_max"])          # x east, y north
    elif isinstance(dem.get("x_max"), (int, float)) and isinstance(dem.get("y_max"), (int, float)):
        west, north = -float(dem["y_max"]), float(dem["x_max"])         # x north, y west
    else:
        return None
    return Extent(west, west + cols * cell, north - rows * cell, north, north_up(r))


def north_up(r: dict) -> bool:
    """Whether the top of the pictures is north: what the report says of the map (``map.north_up``),
    else the frame's description, else whether it was tied to the Earth (only a north-up map is)."""
    m = r.get("map") or {}
    if isinstance(m.get("north_up"), bool):
        return m["north_up"]
    w = str((r.get("frames") or {}).get("W", ""))
    if "north" in w and "heading" not in w:
        return True
    if "heading" in w:
        return False
    return bool(r.get("georeference"))


def nice_step(span: float, parts: int = 5) -> float:
    """A round step (1, 2 or 5 × 10^k) that cuts `span` into about `parts` pieces."""
    raw = max(span, 1e-9) / parts
    k = 10 ** math.floor(math.log10(raw))
    return next(m * k for m in (1, 2, 5, 10) if m * k >= raw)


def png_size(png: bytes) -> tuple[int, int]:
    """(width, height) from a PNG's IHDR chunk (no decoder needed: the daemon reads reports without OpenCV)."""
    if png[:8] != b"\x89PNG\r\n\x1a\n" or len(png) < 24:
        raise ValueError("not a PNG")
    return struct.unpack(">II", png[16:24])


def _fmt_m(v: float) -> str:
    return f"{v:.0f}" if abs(v - round(v)) < 1e-6 else f"{v:g}"


def _axis_label(v: float, names: tuple[str, str]) -> str:
    """"5 m E", "5 m W" (west of the origin), "0 m": a tick's distance from the map origin, signed by name."""
    if abs(v) < 1e-9:
        return "0 m"
    return f"{_fmt_m(abs(v))} m {names[0] if v > 0 else names[1]}"


def _ticks(lo: float, hi: float, step: float) -> list[float]:
    first = math.ceil(lo / step - 1e-9) * step
    n = int(math.floor((hi - first) / step + 1e-9)) + 1
    return [first + i * step for i in range(max(0, n))]


def _axes_svg(e: Extent, w: int, h: int, font: float) -> list[str]:
    """Grid ticks and labels in metres along the bottom (east) and left (north) edges."""
    step = nice_step(max(e.east - e.west, e.north - e.south))
    east, north = (("E", "W"), ("N", "S")) if e.north_up else (("right", "left"), ("ahead", "behind"))
    out = ["<g class='coords' stroke='#555' fill='#222'>"]
    for v in _ticks(e.west, e.east, step):
        x = (v - e.west) / (e.east - e.west) * w
        out.append(f"<line x1='{x:.1f}' y1='0' x2='{x:.1f}' y2='{h}' stroke-opacity='.25' stroke-width='{font / 12:.2f}'/>"
                   f"<line x1='{x:.1f}' y1='{h}' x2='{x:.1f}' y2='{h + font * .5:.1f}' stroke-width='{font / 8:.2f}'/>"
                   f"<text x='{x:.1f}' y='{h + font * 1.5:.1f}' text-anchor='middle' stroke='none' "
                   f"font-size='{font:.1f}'>{_axis_label(v, east)}</text>")
    for v in _ticks(e.south, e.north, step):
        y = (e.north - v) / (e.north - e.south) * h
        out.append(f"<line x1='0' y1='{y:.1f}' x2='{w}' y2='{y:.1f}' stroke-opacity='.25' stroke-width='{font / 12:.2f}'/>"
                   f"<line x1='{-font * .5:.1f}' y1='{y:.1f}' x2='0' y2='{y:.1f}' stroke-width='{font / 8:.2f}'/>"
                   f"<text x='{-font * .7:.1f}' y='{y + font * .35:.1f}' text-anchor='end' stroke='none' "
                   f"font-size='{font:.1f}'>{_axis_label(v, north)}</text>")
    out.append("</g>")
    return out


def _scale_bar_svg(e: Extent, w: int, h: int, font: float) -> str:
    metres = nice_step(e.east - e.west, 4)
    length = metres / (e.east - e.west) * w
    x0, y0 = font, h - font * 1.2
    return (f"<g class='scale-bar'><rect x='{x0 - font * .4:.1f}' y='{y0 - font * 1.6:.1f}' "
            f"width='{length + font * .8:.1f}' height='{font * 2.2:.1f}' fill='white' fill-opacity='.8'/>"
            f"<rect x='{x0:.1f}' y='{y0:.1f}' width='{length / 2:.1f}' height='{font * .35:.1f}' fill='#000'/>"
            f"<rect x='{x0 + length / 2:.1f}' y='{y0:.1f}' width='{length / 2:.1f}' height='{font * .35:.1f}' "
            f"fill='#fff' stroke='#000' stroke-width='{font / 12:.2f}'/>"
            f"<text x='{x0 + length / 2:.1f}' y='{y0 - font * .3:.1f}' text-anchor='middle' font-size='{font:.1f}'>"
            f"{_fmt_m(metres)} m</text></g>")


def _arrow_svg(e: Extent, w: int, font: float) -> str:
    """A north arrow pointing up on a north-up map; on any other, an arrow labelled with what up is."""
    cx, top, s = w - font * 2, font * .6, font
    label, cls = ("N", "north-arrow") if e.north_up else ("heading", "heading-arrow")
    return (f"<g class='{cls}'><rect x='{cx - s * 1.6:.1f}' y='{top - s * .2:.1f}' width='{s * 3.2:.1f}' "
            f"height='{s * 4.2:.1f}' fill='white' fill-opacity='.8'/>"
            f"<polygon points='{cx:.1f},{top:.1f} {cx + s * .7:.1f},{top + s * 2.2:.1f} {cx:.1f},{top + s * 1.7:.1f} "
            f"{cx - s * .7:.1f},{top + s * 2.2:.1f}' fill='#000'/>"
            f"<text x='{cx:.1f}' y='{top + s * 3.6:.1f}' text-anchor='middle' "
            f"font-size='{font * (1.2 if e.north_up else .8):.1f}' "
            f"font-weight='bold'>{label}</text></g>")


def figure_svg(png: bytes, e: Extent | None, alt: str) -> str:
    """The picture with ticks in metres, a scale bar and a north arrow, as one inline SVG."""
    w, h = png_size(png)
    b64 = base64.b64encode(png).decode("ascii")
    image = f"<image width='{w}' height='{h}' href='data:image/png;base64,{b64}'/>"
    if e is None or e.east <= e.west or e.north <= e.south:
        return (f"<svg class='figure' role='img' aria-label='{html.escape(alt)}' viewBox='0 0 {w} {h}'>"
                f"{image}</svg>")
    font = max(w, h) / 45
    left, bottom = font * 6.5, font * 2.4
    view = f"{-left:.1f} {-font:.1f} {w + left + font * 2:.1f} {h + bottom + font:.1f}"
    parts = [f"<svg class='figure' role='img' aria-label='{html.escape(alt)}' viewBox='{view}' "
             "font-family='sans-serif'>", image,
             f"<rect width='{w}' height='{h}' fill='none' stroke='#888'/>"]
    parts += _axes_svg(e, w, h, font)
    parts += [_scale_bar_svg(e, w, h, font), _arrow_svg(e, w, font), "</svg>"]
    return "".join(parts)


def _rgb(c) -> str:
    return "#%02x%02x%02x" % tuple(c)


def slope_key(climb_limit_deg: float) -> str:
    """The slope picture's colour key: the colours against degrees (`pictures.SLOPE_STOPS`)."""
    top = SLOPE_STOPS[-1][0]
    stops = "".join(f"<stop offset='{f / top:.3f}' stop-color='{_rgb(c)}'/>" for f, c in SLOPE_STOPS)
    ticks = []
    for f, _ in SLOPE_STOPS:
        x = 20 + 460 * f / top
        label = f"{f * climb_limit_deg:.0f}°" + (" or more" if f == top else " (climb limit)" if f == 1.0 else "")
        ticks.append(f"<line x1='{x:.1f}' y1='26' x2='{x:.1f}' y2='32' stroke='#000'/>"
                     f"<text x='{x:.1f}' y='45' text-anchor='middle' font-size='11'>{label}</text>")
    return ("<figure class='colour-key' data-key='slope'><svg viewBox='0 0 600 52' width='840' height='73' "
            "font-family='sans-serif'>"
            f"<defs><linearGradient id='slopegrad'>{stops}</linearGradient></defs>"
            "<text x='20' y='10' font-size='11'>slope, degrees from level</text>"
            "<rect x='20' y='14' width='460' height='12' fill='url(#slopegrad)' stroke='#888'/>"
            + "".join(ticks)
            + f"<rect x='515' y='14' width='14' height='12' fill='{_rgb((220, 220, 220))}' stroke='#888'/>"
            "<text x='534' y='24' font-size='11'>no data</text></svg></figure>")


def traversability_key(climb_limit_deg: float, caution_fraction: float | None) -> str:
    """The traversability picture's colour key: one swatch per class with its slope range."""
    caution = f"{caution_fraction * climb_limit_deg:.1f}°" if caution_fraction else "the caution slope"
    rows = [(T.TRAVERSABLE, f"passable: slope below {caution}"),
            (T.CAUTION, f"caution: {caution} up to the climb limit {climb_limit_deg:.1f}°"),
            (T.TOO_STEEP, f"too steep: over the climb limit {climb_limit_deg:.1f}°"), (T.UNKNOWN, "no data")]
    items = "".join(f"<li><span class='swatch' style='background:{_rgb(TRAV_COLOURS[k])}'></span>{html.escape(t)}</li>"
                    for k, t in rows)
    return f"<figure class='colour-key' data-key='traversability'><ul class='key'>{items}</ul></figure>"


def map_key(machine: bool = True) -> str:
    """The top view's key: what the outline drawn on it is (no machine entry on a map made without one)."""
    mark = (f"<li><span class='swatch' style='background:{_rgb(MACHINE_RGB)}'></span>the machine's markers</li>"
            if machine else "")
    return (f"<figure class='colour-key' data-key='map'><ul class='key'>{mark}"
            "<li>colours: the ground as the photos saw it</li></ul></figure>")


def corner_coordinates(e: Extent, geo: dict | None) -> dict[str, tuple[float, float]] | None:
    """Latitude and longitude of the pictures' corners and centre (None when the map is not tied to the Earth)."""
    origin = geo_origin(geo)
    if origin is None or not e.north_up:
        return None
    lat0, lon0, de, dn, radius = origin

    def at(east: float, north: float) -> tuple[float, float]:
        return geodesy.geodetic_from_enu(east + de, north + dn, lat0, lon0)  # the GeoTIFF's own plane
    return {"north-west": at(e.west, e.north), "north-east": at(e.east, e.north),
            "south-west": at(e.west, e.south), "south-east": at(e.east, e.south),
            "centre": at((e.west + e.east) / 2, (e.south + e.north) / 2)}


def geo_origin(geo: dict | None) -> tuple[float, float, float, float, float] | None:
    """(lat0, lon0, east offset, north offset, Earth radius): where the grid's (0, 0) is on the Earth, in
    either georeference layout (``origin_lat_deg``/``origin_lon_deg``, or ``lat_deg``/``lon_deg`` with the
    older frame's ``dx_m`` (north) and ``dy_m`` (west) offsets)."""
    if not geo:
        return None
    radius = float(geo.get("earth_radius_m") or EARTH_RADIUS_M)
    if isinstance(geo.get("origin_lat_deg"), (int, float)) and isinstance(geo.get("origin_lon_deg"), (int, float)):
        return float(geo["origin_lat_deg"]), float(geo["origin_lon_deg"]), 0.0, 0.0, radius
    if isinstance(geo.get("lat_deg"), (int, float)) and isinstance(geo.get("lon_deg"), (int, float)):
        return (float(geo["lat_deg"]), float(geo["lon_deg"]), -float(geo.get("dy_m", 0.0)),
                float(geo.get("dx_m", 0.0)), radius)
    return None


def dod_key(scale_m: float) -> str:
    """The change picture's colour key: height change in metres (`pictures.DOD_STOPS` over ±`scale_m`)."""
    stops = "".join(f"<stop offset='{(f + 1) / 2:.3f}' stop-color='{_rgb(c)}'/>" for f, c in DOD_STOPS)
    ticks = []
    for f, _ in DOD_STOPS:
        x = 50 + 430 * (f + 1) / 2
        v = f * scale_m
        label = ("0 m" if f == 0 else f"{v:+.2f} m") + (" or more" if f == 1 else " or less" if f == -1 else "")
        ticks.append(f"<line x1='{x:.1f}' y1='26' x2='{x:.1f}' y2='32' stroke='#000'/>"
                     f"<text x='{x:.1f}' y='45' text-anchor='middle' font-size='11'>{label}</text>")
    faded = tuple(int(c + DOD_BELOW_THRESHOLD_FADE * (255 - c)) for c in DOD_STOPS[0][1])
    return ("<figure class='colour-key' data-key='dod'><svg viewBox='0 0 640 66' width='896' height='92' "
            "font-family='sans-serif'>"
            f"<defs><linearGradient id='dodgrad'>{stops}</linearGradient></defs>"
            "<text x='20' y='10' font-size='11'>height change since the previous flight: red lower (cut), "
            "blue higher (fill)</text>"
            "<rect x='50' y='14' width='430' height='12' fill='url(#dodgrad)' stroke='#888'/>" + "".join(ticks)
            + f"<rect x='500' y='14' width='14' height='12' fill='{_rgb(DOD_NO_DATA_RGB)}' stroke='#888'/>"
            "<text x='519' y='24' font-size='11'>not compared</text>"
            f"<rect x='20' y='50' width='14' height='12' fill='{_rgb(faded)}' stroke='#888'/>"
            "<text x='39' y='60' font-size='11'>pale: under the detection threshold (not counted)</text>"
            "</svg></figure>")
