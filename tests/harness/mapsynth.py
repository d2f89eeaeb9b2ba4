"""Synthetic maps of one site for the change tests: analytic ground, known earthworks, a known rigid move.

A "map" is built like a processed flight's: a noisy point cloud in the flight's machine-anchored {W}
(east-north-up, origin at the machine), the per-cell median DEM on it (`terrain.build_dem`), the
slope (`terrain.slope_map`), the marker corners on the machine's roof, M and a georeference. The truth
lives in the old map's {W}: `new_to_old` carries the new flight's {W} into it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from slopemap.core.geodesy import geodetic_from_enu
from slopemap.pipeline import terrain

try:
    from slopemap.pipeline.site_map import MapBundle
except ImportError:  # until the products side's site_map.py lands: the same frozen dataclass, as fixed
    @dataclass(frozen=True)
    class MapBundle:  # type: ignore[no-redef]
        dir: Path
        flight_id: str
        dem: terrain.Dem
        slope: np.ndarray
        dem_sigma: np.ndarray | None
        cloud: np.ndarray
        markers_w: dict | None
        machine_m: np.ndarray | None
        attitude: dict
        georef: dict | None
        climb_limit_deg: float
        time_ns: int | None

CELL = 0.25
LAT0, LON0 = 50.0, 8.0
ROOF_R = np.array([[-1.5, -1.0], [1.5, -1.0], [1.5, 1.0], [-1.5, 1.0]])
"""The machine roof's corners in {R} (x forward, y left), 2.5 m up: two markers sit on it."""


def ground(x, y):
    """Rolling ground with relief in every direction (the terrain ICP needs it)."""
    return (0.8 * np.sin(x / 3.1) * np.cos(y / 4.3) + 0.3 * np.sin(0.9 * x + 0.5 * y)
            + 0.25 * np.cos(0.7 * y - 0.4 * x) + 0.04 * x)


def flat(x, y):
    return np.zeros_like(np.asarray(x, float))


def pit(x0, x1, y0, y1, depth):
    """A vertical-walled pit: volume (x1-x0)(y1-y0)depth exactly."""
    return lambda x, y: np.where((x >= x0) & (x < x1) & (y >= y0) & (y < y1), -depth, 0.0)


def frustum(cx, cy, r_top, r_bottom, h):
    """A mound (a cone's frustum): volume pi h (R² + R r + r²) / 3."""
    def f(x, y):
        r = np.hypot(np.asarray(x) - cx, np.asarray(y) - cy)
        return h * np.clip((r_bottom - r) / (r_bottom - r_top), 0.0, 1.0)
    return f


def frustum_volume(r_top, r_bottom, h):
    return math.pi * h * (r_bottom ** 2 + r_bottom * r_top + r_top ** 2) / 3.0


def rz(deg, t=(0.0, 0.0, 0.0)) -> np.ndarray:
    a = math.radians(deg)
    T = np.eye(4)
    T[:2, :2] = [[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]]
    T[:3, 3] = t
    return T


def make_map(surface, new_to_old=np.eye(4), *, machine_yaw_deg=0.0, half_m=15.0, per_cell=6, noise_m=0.01,
             seed=0, gps_error_m=(0.0, 0.0), georef=True, marker_noise_m=0.0, attitude=None,
             flight_id="f") -> MapBundle:
    """A map flown with the machine at this flight's {W} origin; `surface(x, y)` the ground in OLD {W},
    `new_to_old` this flight's {W} in the old one (identity: the old flight itself)."""
    rng = np.random.default_rng(seed)
    n = int(per_cell * (2 * half_m / CELL) ** 2)
    xy = rng.uniform(-half_m, half_m, size=(n, 2))           # this flight's footprint around its machine
    xo = xy @ new_to_old[:2, :2].T + new_to_old[:2, 3]
    z_old = surface(xo[:, 0], xo[:, 1]) + rng.normal(0.0, noise_m, n)
    pts_old = np.column_stack([xo, z_old])
    inv = np.linalg.inv(new_to_old)
    pts = pts_old @ inv[:3, :3].T + inv[:3, 3]
    M = rz(90.0 + machine_yaw_deg)
    roof_w = np.column_stack([ROOF_R, np.full(4, 2.5)]) @ M[:3, :3].T
    on_machine = terrain.points_in_polygon(pts[:, :2], roof_w[:, :2])
    roof_pts = pts[on_machine].copy()
    roof_pts[:, 2] = 2.5 + rng.normal(0.0, noise_m, len(roof_pts))  # the machine's own roof in the cloud
    pts = np.concatenate([pts[~on_machine], roof_pts])
    dem = terrain.build_dem(pts[np.abs(pts[:, 2]) < 2.4], CELL)
    heights, filled = terrain.fill_holes(dem.heights, np.ones(dem.shape, bool), 2)   # as the terrain stage
    band = np.where(np.isfinite(dem.heights), terrain.DENSE, np.where(filled, terrain.INTERPOLATED, terrain.EMPTY))
    dem = terrain.Dem(heights, dem.counts, dem.x_min, dem.y_max, dem.cell_m, band.astype(np.uint8))
    slope = terrain.slope_map(dem, 1.5).slope_deg
    corners = {7: roof_w[:2] + [0, 0, 0], 9: roof_w[2:]}
    mk = {i: np.vstack([c, c[::-1] + [0, 0, 0.001]]) + rng.normal(0, marker_noise_m, (4, 3)) for i, c in corners.items()}
    geo = None
    if georef:
        o = new_to_old[:2, 3] + np.asarray(gps_error_m)
        lat, lon = geodetic_from_enu(float(o[0]), float(o[1]), LAT0, LON0)
        geo = {"origin_lat_deg": lat, "origin_lon_deg": lon, "origin_height_m": 100.0 + float(new_to_old[2, 3]),
               "north": "true north (GPS)"}
    att = attitude or {"roll_deg": 0.0, "pitch_deg": 0.0, "yaw_deg": machine_yaw_deg, "roll_std_deg": 0.02,
                       "pitch_std_deg": 0.02, "yaw_std_deg": 1.0}
    return MapBundle(Path("."), flight_id, dem, slope, None, pts, mk, M, att, geo, 20.0, None)
