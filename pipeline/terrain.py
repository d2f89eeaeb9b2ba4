"""Terrain products from a point cloud in {W}: DEM, slope and aspect, traversability, measurements.

Slope comes from least-squares planes fitted over a neighbourhood of DEM cells (window
`slope_window_m`), not from differences between neighbouring cells: on a noisy DEM those differences
add the noise's gradient to the terrain's, and since slope is a magnitude the noise never cancels —
raw per-cell slopes read steeper than the ground. A plane fitted over many cells is unbiased in z-noise.
The DEM height of a cell is the median of its points (robust to stray points); after a first plane
pass, cells far off their local plane are dropped and the planes refitted.

{W} is east-north-up (x east, y north, z up). Rasters are stored north-up like every GIS raster: row 0
is the north edge (largest y, `Dem.y_max`), column 0 the west edge (smallest x, `Dem.x_min`), so a
raster drawn as an image is a map with north at the top and east on the right.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

__all__ = ["CONFIDENCE_LEGEND", "Dem", "RegionSlope", "SlopeMap", "build_dem", "confidence_band", "coverage",
           "distance", "fill_holes", "fit_plane", "points_in_polygon", "region_slope", "slope_map",
           "slope_statistics", "traversability"]

TRAVERSABLE, CAUTION, TOO_STEEP, UNKNOWN = 1, 2, 3, 0

# The DEM's per-cell confidence band: how each cell's height was obtained.
EMPTY, INTERPOLATED, SPARSE, DENSE = 0, 1, 2, 3
CONFIDENCE_LEGEND = "0 empty, 1 interpolated from neighbours, 2 measured by SfM points only, 3 measured dense"


@dataclass(frozen=True)
class Dem:
    heights: np.ndarray
    """(rows, cols) median height [m] per cell, NaN where no point fell."""
    counts: np.ndarray
    x_min: float
    """Easting of the grid's west edge (column 0's left side) in {W}, m."""
    y_max: float
    """Northing of the grid's north edge (row 0's top side) in {W}, m."""
    cell_m: float
    confidence: np.ndarray | None = None
    """(rows, cols) uint8 band: `EMPTY`, `INTERPOLATED`, `SPARSE` or `DENSE` (None: not computed)."""

    @property
    def shape(self) -> tuple[int, int]:
        return self.heights.shape

    def centres(self) -> tuple[np.ndarray, np.ndarray]:
        """(X, Y) of every cell centre, each (rows, cols)."""
        rows, cols = self.shape
        x = self.x_min + (np.arange(cols) + 0.5) * self.cell_m
        y = self.y_max - (np.arange(rows) + 0.5) * self.cell_m
        X, Y = np.meshgrid(x, y, indexing="xy")
        return X, Y

    def index(self, x, y) -> tuple[np.ndarray, np.ndarray]:
        """(row, col) of the cells holding points (x, y) (may fall outside the grid)."""
        r = np.floor((self.y_max - np.asarray(y, float)) / self.cell_m).astype(int)
        c = np.floor((np.asarray(x, float) - self.x_min) / self.cell_m).astype(int)
        return r, c

    @property
    def bounds(self) -> tuple[float, float, float, float]:
        """(x_min, x_max, y_min, y_max) of the grid in {W}."""
        rows, cols = self.shape
        return self.x_min, self.x_min + cols * self.cell_m, self.y_max - rows * self.cell_m, self.y_max

    def sample(self, x, y) -> np.ndarray:
        r, c = self.index(x, y)
        ok = (r >= 0) & (r < self.shape[0]) & (c >= 0) & (c < self.shape[1])
        out = np.full(np.shape(r), np.nan)
        out[ok] = self.heights[r[ok], c[ok]]
        return out

    def valid_points(self) -> np.ndarray:
        X, Y = self.centres()
        ok = np.isfinite(self.heights)
        return np.column_stack([X[ok], Y[ok], self.heights[ok]])


def build_dem(points: np.ndarray, cell_m: float, min_points: int = 1, bounds=None) -> Dem:
    """Median height per cell. `bounds` = (x_min, x_max, y_min, y_max), default the points' extent."""
    p = np.asarray(points, dtype=float).reshape(-1, 3)
    p = p[np.isfinite(p).all(axis=1)]
    if len(p) == 0:
        raise ValueError("build_dem: no points")
    if bounds is None:
        x_min, x_max = float(p[:, 0].min()), float(p[:, 0].max())
        y_min, y_max = float(p[:, 1].min()), float(p[:, 1].max())
        # Snap the grid to multiples of the cell so rasters of the same site line up.
        x_max = math.ceil(x_max / cell_m + 1e-9) * cell_m
        y_max = math.ceil(y_max / cell_m + 1e-9) * cell_m
        x_min = math.floor(x_min / cell_m) * cell_m
        y_min = math.floor(y_min / cell_m) * cell_m
    else:
        x_min, x_max, y_min, y_max = (float(v) for v in bounds)
    rows = max(1, int(round((y_max - y_min) / cell_m)))
    cols = max(1, int(round((x_max - x_min) / cell_m)))
    r = np.floor((y_max - p[:, 1]) / cell_m).astype(np.int64)
    c = np.floor((p[:, 0] - x_min) / cell_m).astype(np.int64)
    ok = (r >= 0) & (r < rows) & (c >= 0) & (c < cols)
    r, c, z = r[ok], c[ok], p[ok, 2]
    flat = r * cols + c
    order = np.lexsort((z, flat))
    flat, z = flat[order], z[order]
    uniq, start, counts = np.unique(flat, return_index=True, return_counts=True)
    # Median of each run of the sorted heights (mean of the two middle ones for even counts).
    lo = start + (counts - 1) // 2
    hi = start + counts // 2
    med = 0.5 * (z[lo] + z[hi])
    heights = np.full(rows * cols, np.nan)
    cnt = np.zeros(rows * cols, dtype=np.int32)
    keep = counts >= min_points
    heights[uniq[keep]] = med[keep]
    cnt[uniq] = counts
    return Dem(heights.reshape(rows, cols), cnt.reshape(rows, cols), x_min, y_max, cell_m)


def confidence_band(sparse_counts: np.ndarray, dense_counts: np.ndarray, filled: np.ndarray) -> np.ndarray:
    """Each cell's confidence: dense points win over SfM points, measured over interpolated."""
    band = np.full(sparse_counts.shape, EMPTY, dtype=np.uint8)
    band[filled] = INTERPOLATED
    band[sparse_counts > 0] = SPARSE
    band[dense_counts > 0] = DENSE
    return band


def fill_holes(heights: np.ndarray, allowed: np.ndarray, radius_cells: int, min_neighbours: int = 3
               ) -> tuple[np.ndarray, np.ndarray]:
    """(heights, filled): empty cells inside `allowed` with at least `min_neighbours` measured cells
    within `radius_cells` get their mean. Only small holes close: a wide gap stays empty, never invented."""
    measured = np.isfinite(heights)
    if radius_cells < 1:
        return heights, np.zeros(heights.shape, dtype=bool)
    n = _box_sum(measured.astype(float), radius_cells)
    total = _box_sum(np.where(measured, heights, 0.0), radius_cells)
    filled = ~measured & allowed & (n >= min_neighbours)
    out = heights.copy()
    out[filled] = total[filled] / n[filled]
    return out, filled


def coverage(band: np.ndarray, footprint: np.ndarray) -> dict:
    """Fractions of the footprint's cells measured (dense or SfM), dense, interpolated and empty."""
    n = int(footprint.sum())
    if n == 0:
        return {"footprint_cells": 0}
    inside = band[footprint]

    def frac(mask) -> float:
        return round(float(mask.sum()) / n, 4)

    return {"footprint_cells": n, "measured_fraction": frac(inside >= SPARSE), "dense_fraction": frac(inside == DENSE),
            "sparse_only_fraction": frac(inside == SPARSE), "interpolated_fraction": frac(inside == INTERPOLATED),
            "empty_fraction": frac(inside == EMPTY)}


def _box_sum(a: np.ndarray, k: int) -> np.ndarray:
    """Sum over a (2k+1)² window centred on each cell (zero outside)."""
    p = np.pad(a, ((k + 1, k), (k + 1, k)))
    s = p.cumsum(axis=0).cumsum(axis=1)
    n = 2 * k + 1
    return s[n:, n:] - s[:-n, n:] - s[n:, :-n] + s[:-n, :-n]


@dataclass(frozen=True)
class SlopeMap:
    slope_deg: np.ndarray
    aspect_deg: np.ndarray
    """Compass bearing of the downhill direction, clockwise from +y (north), degrees in [0, 360)."""
    gradient: np.ndarray
    """(rows, cols, 2): dz/dx, dz/dy."""
    window_m: float
    support: np.ndarray
    """Cells used in each plane fit."""


def _window_planes(X, Y, Z, valid, k):
    w = valid.astype(float)
    Xv, Yv, Zv = np.where(valid, X, 0.0), np.where(valid, Y, 0.0), np.where(valid, Z, 0.0)
    # Centre coordinates on each window's own cell to keep the normal equations well conditioned.
    n = _box_sum(w, k)
    sx, sy, sz = _box_sum(Xv, k), _box_sum(Yv, k), _box_sum(Zv, k)
    sxx, syy, sxy = _box_sum(Xv * Xv, k), _box_sum(Yv * Yv, k), _box_sum(Xv * Yv, k)
    sxz, syz = _box_sum(Xv * Zv, k), _box_sum(Yv * Zv, k)
    with np.errstate(invalid="ignore", divide="ignore"):
        mx, my, mz = sx / n, sy / n, sz / n
        cxx = sxx / n - mx * mx
        cyy = syy / n - my * my
        cxy = sxy / n - mx * my
        cxz = sxz / n - mx * mz
        cyz = syz / n - my * mz
        det = cxx * cyy - cxy * cxy
        a = (cxz * cyy - cyz * cxy) / det
        b = (cyz * cxx - cxz * cxy) / det
    good = (n >= 6) & (det > 1e-12 * np.maximum(cxx * cyy, 1e-30))
    a = np.where(good, a, np.nan)
    b = np.where(good, b, np.nan)
    c = mz - a * mx - b * my
    return a, b, c, n


def slope_map(dem: Dem, window_m: float = 1.5, outlier_sigma: float = 3.5) -> SlopeMap:
    k = max(1, int(round(0.5 * window_m / dem.cell_m)))
    X, Y = dem.centres()
    # Coordinates relative to the grid centre: small numbers, exact cancellations in the moments.
    X = X - X.mean()
    Y = Y - Y.mean()
    Z = dem.heights
    valid = np.isfinite(Z)
    a, b, c, n = _window_planes(X, Y, Z, valid, k)
    resid = Z - (a * X + b * Y + c)
    r = resid[valid & np.isfinite(resid)]
    if r.size > 10:
        sigma = 1.4826 * float(np.median(np.abs(r - np.median(r)))) + 1e-9
        valid2 = valid & np.isfinite(resid) & (np.abs(resid) <= outlier_sigma * sigma)
        if valid2.sum() < valid.sum():
            a, b, c, n = _window_planes(X, Y, Z, valid2, k)
    a = np.where(valid, a, np.nan)
    b = np.where(valid, b, np.nan)
    slope = np.degrees(np.arctan(np.hypot(a, b)))
    # Downhill direction (−a, −b) in (x east, y north); bearing clockwise from north = atan2(east, north).
    aspect = np.degrees(np.arctan2(-a, -b)) % 360.0
    return SlopeMap(slope, aspect, np.stack([a, b], axis=-1), 2 * k * dem.cell_m + dem.cell_m, n)


def traversability(slope_deg: np.ndarray, climb_limit_deg: float, caution_fraction: float = 0.75) -> np.ndarray:
    out = np.full(slope_deg.shape, UNKNOWN, dtype=np.uint8)
    ok = np.isfinite(slope_deg)
    out[ok & (slope_deg < caution_fraction * climb_limit_deg)] = TRAVERSABLE
    out[ok & (slope_deg >= caution_fraction * climb_limit_deg) & (slope_deg < climb_limit_deg)] = CAUTION
    out[ok & (slope_deg >= climb_limit_deg)] = TOO_STEEP
    return out


def slope_statistics(slope_deg: np.ndarray, climb_limit_deg: float) -> dict:
    v = slope_deg[np.isfinite(slope_deg)]
    if v.size == 0:
        return {"cells": 0}
    return {"cells": int(v.size), "mean_deg": float(v.mean()), "median_deg": float(np.median(v)),
            "p95_deg": float(np.percentile(v, 95)), "max_deg": float(v.max()),
            "climb_limit_deg": climb_limit_deg,
            "fraction_over_limit": float((v >= climb_limit_deg).mean())}


# -- regions and measurements -------------------------------------------------------------------------

def points_in_polygon(xy: np.ndarray, polygon) -> np.ndarray:
    """Even-odd rule; `polygon` a sequence of (x, y) vertices (closed implicitly)."""
    xy = np.asarray(xy, dtype=float).reshape(-1, 2)
    poly = np.asarray(polygon, dtype=float).reshape(-1, 2)
    if len(poly) < 3:
        raise ValueError("points_in_polygon: a polygon needs at least three vertices")
    x, y = xy[:, 0], xy[:, 1]
    inside = np.zeros(len(xy), dtype=bool)
    x0, y0 = poly[:, 0], poly[:, 1]
    x1, y1 = np.roll(x0, -1), np.roll(y0, -1)
    for ax, ay, bx, by in zip(x0, y0, x1, y1):
        crosses = (ay > y) != (by > y)
        with np.errstate(divide="ignore", invalid="ignore"):
            xc = ax + (y - ay) * (bx - ax) / (by - ay)
        inside ^= crosses & (x < xc)
    return inside


@dataclass(frozen=True)
class RegionSlope:
    slope_deg: float
    aspect_deg: float
    normal: np.ndarray
    """Unit upward normal of the fitted plane."""
    points: int
    rms_m: float

    def to_json_dict(self) -> dict:
        return {"slope_deg": self.slope_deg, "aspect_deg": self.aspect_deg, "normal": self.normal.tolist(),
                "points": self.points, "rms_m": self.rms_m}


def fit_plane(points: np.ndarray, robust: bool = True, iterations: int = 10) -> tuple[np.ndarray, float, np.ndarray]:
    """z = a x + b y + c by (Huber-)reweighted least squares; returns ((a, b, c), rms, weights)."""
    p = np.asarray(points, dtype=float).reshape(-1, 3)
    if len(p) < 3:
        raise ValueError("fit_plane: need at least three points")
    m = p.mean(axis=0)
    q = p - m
    A = np.column_stack([q[:, 0], q[:, 1], np.ones(len(q))])
    w = np.ones(len(q))
    coef = np.zeros(3)
    for _ in range(iterations if robust else 1):
        sw = np.sqrt(w)
        coef_new = np.linalg.lstsq(A * sw[:, None], q[:, 2] * sw, rcond=None)[0]
        r = q[:, 2] - A @ coef_new
        sigma = 1.4826 * float(np.median(np.abs(r))) + 1e-12
        w = np.where(np.abs(r) <= 1.5 * sigma, 1.0, 1.5 * sigma / np.abs(r))
        done = np.allclose(coef_new, coef, atol=1e-12)
        coef = coef_new
        if done:
            break
    a, b, c0 = coef
    c = m[2] + c0 - a * m[0] - b * m[1]
    r = q[:, 2] - A @ coef
    return np.array([a, b, c]), float(np.sqrt(np.mean(r ** 2))), w


def region_slope(points_or_dem, polygon) -> RegionSlope:
    """Mean slope of a region: one robust plane over the points (or DEM cells) inside `polygon` (x, y)."""
    pts = points_or_dem.valid_points() if isinstance(points_or_dem, Dem) else np.asarray(points_or_dem, float)
    pts = pts[np.isfinite(pts).all(axis=1)]
    inside = points_in_polygon(pts[:, :2], polygon)
    sel = pts[inside]
    if len(sel) < 3:
        raise ValueError(_too_few_inside(points_or_dem, len(sel)))
    (a, b, _), rms, _ = fit_plane(sel)
    normal = np.array([-a, -b, 1.0])
    normal /= np.linalg.norm(normal)
    return RegionSlope(math.degrees(math.atan(math.hypot(a, b))), math.degrees(math.atan2(-a, -b)) % 360.0,
                       normal, int(len(sel)), rms)


def _too_few_inside(points_or_dem, n: int) -> str:
    """What to say of a region with fewer than three measured cells (or points): where the map is."""
    if not isinstance(points_or_dem, Dem):
        return f"region_slope: only {n} point(s) inside the polygon (three are needed)"
    d = points_or_dem
    x0, x1, y0, y1 = d.bounds
    return (f"region slope: only {n} measured DEM cells inside the polygon (three are needed); the map spans "
            f"x (east) {x0:.2f}..{x1:.2f} m, y (north) {y0:.2f}..{y1:.2f} m")


def distance(a, b) -> float:
    return float(np.linalg.norm(np.asarray(b, dtype=float) - np.asarray(a, dtype=float)))
