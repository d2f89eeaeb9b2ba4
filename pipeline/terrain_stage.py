"""The terrain stage: the corrected model's points (SfM and dense) → ground points → DEM, slope, traversability.

Pure functions on arrays (`terrain` holds the grid maths); the stage only takes the points out of the
model. Points on the machine itself (above its footprint) and stray points far off the ground leave
the DEM; the stray ones leave the cloud too.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from . import dense, terrain
from .errors import PipelineError
from .stages import StageRunner

__all__ = ["TerrainResult", "machine_mask", "run"]


@dataclass(frozen=True)
class TerrainResult:
    xyz: np.ndarray
    """(N, 3) cloud points in {W} (strays removed)."""
    rgb: np.ndarray
    points_on_machine: int
    stray_points_removed: int
    dem: terrain.Dem
    slope: terrain.SlopeMap
    traversability: np.ndarray
    climb_limit_deg: float
    caution_fraction: float
    coverage: dict | None = None
    """Measured / interpolated fractions of the photos' common footprint (`terrain.coverage`)."""
    dense: dict | None = None
    """The dense stage's summary (None: it did not run)."""

    @property
    def bounds(self) -> tuple[float, float, float, float]:
        """(x_min, x_max, y_min, y_max) of the DEM grid in {W}."""
        return self.dem.bounds

    def to_json_dict(self) -> dict:
        dem, climb = self.dem, self.climb_limit_deg
        x0, x1, y0, y1 = self.bounds
        return {"points": int(len(self.xyz)), "points_on_machine": self.points_on_machine,
                "stray_points_removed": self.stray_points_removed,
                "cell_m": dem.cell_m, "rows": dem.shape[0], "cols": dem.shape[1],
                "dem_cells": int(np.isfinite(self.slope.slope_deg).sum() if dem.confidence is None
                                 else (dem.confidence >= terrain.SPARSE).sum()),
                "dem_cells_interpolated": int(0 if dem.confidence is None
                                              else (dem.confidence == terrain.INTERPOLATED).sum()),
                "slope_window_m": self.slope.window_m,
                "slope_statistics": terrain.slope_statistics(self.slope.slope_deg, climb), "climb_limit_deg": climb,
                "extent_m": {"x": [float(x0), x1], "y": [float(y0), y1]},
                "points_dense": int(self.dense.get("points", 0)) if self.dense else 0,
                "coverage": self.coverage, "dense": self.dense}

    @property
    def legend(self) -> str:
        climb = self.climb_limit_deg
        return (f"green: below {self.caution_fraction * climb:.1f}°, orange: up to the "
                f"climb limit {climb:.1f}°, red: steeper, grey: no data")


def machine_mask(points_r: np.ndarray, layout, margin_m: float, min_height_m: float = 0.15) -> np.ndarray:
    """Points on the machine itself: above its footprint (the markers' extent plus a margin) in {R}."""
    if layout is None or not getattr(layout, "markers", None):
        return np.zeros(len(points_r), dtype=bool)
    c = np.concatenate([m.corners for m in layout.markers])
    lo, hi = c[:, :2].min(axis=0) - margin_m, c[:, :2].max(axis=0) + margin_m
    inside = (points_r[:, 0] >= lo[0]) & (points_r[:, 0] <= hi[0]) & (points_r[:, 1] >= lo[1]) & \
             (points_r[:, 1] <= hi[1])
    return inside & (points_r[:, 2] > min_height_m)


def ground_surface(xyz: np.ndarray, rgb: np.ndarray, M: np.ndarray, layout, tc: dict, climb_limit_deg: float,
                   dense_pts: dense.DenseResult | None = None, footprints=()) -> TerrainResult:
    """DEM, slope and traversability from the cloud in {W}; `M` places the machine ({R} → {W}).

    `dense_pts` (the dense stage's points) join the SfM points; `footprints` (each photo's ground
    quad) define the footprint the coverage is counted in and the holes that may be interpolated."""
    n_sparse = len(xyz)
    if dense_pts is not None and len(dense_pts.xyz):
        xyz, rgb = np.concatenate([xyz, dense_pts.xyz]), np.concatenate([rgb, dense_pts.rgb]).astype(np.uint8)
    is_dense = np.arange(len(xyz)) >= n_sparse
    if len(xyz) < 10:
        raise PipelineError(f"the model has only {len(xyz)} 3D points: no terrain", code="no_terrain")
    on_machine = machine_mask((xyz - M[:3, 3]) @ M[:3, :3], layout, tc.get("machine_margin_m", 0.6))
    # Stray points far off the ground (a badly triangulated track) leave the cloud and the DEM: judged
    # against the median of a coarse grid, where one stray point cannot make its own cell.
    stray = _strays(xyz, on_machine, tc)
    keep = ~stray
    xyz, rgb, on_machine, is_dense = xyz[keep], rgb[keep], on_machine[keep], is_dense[keep]
    ground, ground_dense = xyz[~on_machine], is_dense[~on_machine]
    measured = terrain.build_dem(ground, tc["cell_m"], tc["min_points_per_cell"])
    sm = terrain.slope_map(measured, tc["slope_window_m"])
    trav = terrain.traversability(sm.slope_deg, climb_limit_deg, tc["caution_fraction"])
    dem, cover = _with_confidence(measured, ground, ground_dense, footprints, tc)
    return TerrainResult(xyz, rgb, int(on_machine.sum()), int(stray.sum()), dem, sm, trav, climb_limit_deg,
                         tc["caution_fraction"], cover, dense_pts.to_json_dict() if dense_pts is not None else None)


def _strays(xyz: np.ndarray, on_machine: np.ndarray, tc: dict) -> np.ndarray:
    """Points far off the median of a coarse grid: farther than `stray_point_m`, or than 6 robust
    sigmas of their coarse cell where the ground itself is rough (trees, rocks, a bank), so a rough
    cell keeps its real relief while a single wild point on flat ground still goes. A point whose
    coarse cell has too few points is judged on a grid 4× coarser (the thin edges of the map)."""
    ground = ~on_machine
    stray = _far_off(xyz[ground], xyz, max(1.0, 4 * tc["cell_m"]), tc["stray_point_m"], 5)
    return stray & ground


def _far_off(ref: np.ndarray, pts: np.ndarray, cell: float, floor_m: float, min_points: int) -> np.ndarray:
    """Which `pts` lie farther off the median of the `ref` points in their cell than the limit; a
    cell with fewer than `min_points` is judged on a grid 4× coarser, and one still thinner not at all."""
    off, limit = _off_ground(ref, pts, cell, floor_m, min_points)
    far_off, far_limit = _off_ground(ref, pts, 4 * cell, floor_m, min_points)
    thin = ~np.isfinite(off)
    off, limit = np.where(thin, far_off, off), np.where(thin, far_limit, limit)
    return np.isfinite(off) & (off > limit)


def _off_ground(ref: np.ndarray, pts: np.ndarray, cell: float, floor_m: float, min_points: int
                ) -> tuple[np.ndarray, np.ndarray]:
    """(|z − the median of `ref` in the cell|, the stray limit) of every point (NaN: cell too thin)."""
    coarse = terrain.build_dem(ref, cell, min_points)
    off = np.abs(pts[:, 2] - coarse.sample(pts[:, 0], pts[:, 1]))
    dev = np.abs(ref[:, 2] - coarse.sample(ref[:, 0], ref[:, 1]))
    fin = np.isfinite(dev)
    limit = np.full(len(pts), float(floor_m))
    if fin.sum() >= min_points:
        mad = terrain.build_dem(np.column_stack([ref[fin, :2], dev[fin]]), cell, min_points,
                                bounds=_grid_bounds(coarse))
        rough = 6 * 1.4826 * mad.sample(pts[:, 0], pts[:, 1])
        limit = np.fmax(limit, np.nan_to_num(rough, nan=0.0))
    return off, limit


def _with_confidence(measured: terrain.Dem, ground: np.ndarray, ground_dense: np.ndarray, footprints, tc: dict
                     ) -> tuple[terrain.Dem, dict]:
    """The DEM with its small holes inside the footprint interpolated and the confidence band; coverage."""
    x0, x1, y0, y1 = _grid_bounds(measured)
    rows, cols = measured.shape

    def counts(pts):
        if len(pts) == 0:
            return np.zeros((rows, cols), np.int32)
        return terrain.build_dem(pts, measured.cell_m, 1, bounds=(x0, x1, y0, y1)).counts

    sparse_n, dense_n = counts(ground[~ground_dense]), counts(ground[ground_dense])
    big, r0, c0, foot = _footprint_grid(measured, [q for q in footprints if q is not None],
                                        int(tc["footprint_min_views"]))
    inside = foot[r0:r0 + rows, c0:c0 + cols]
    radius = int(round(tc["fill_holes_m"] / measured.cell_m))
    heights, filled = terrain.fill_holes(measured.heights, inside, radius)
    band = terrain.confidence_band(sparse_n, dense_n, filled)
    big[r0:r0 + rows, c0:c0 + cols] = band
    cover = dict(terrain.coverage(big, foot), footprint=f"cells seen by >= {tc['footprint_min_views']} registered "
                 "photos (image corners projected onto the plane of the SfM points each photo sees)",
                 band=terrain.CONFIDENCE_LEGEND)
    dem = terrain.Dem(heights, measured.counts, measured.x_min, measured.y_max, measured.cell_m, band)
    return dem, cover


def _grid_bounds(d: terrain.Dem) -> tuple[float, float, float, float]:
    return d.bounds


def _footprint_grid(d: terrain.Dem, quads: list, min_views: int):
    """A grid holding the DEM's and the footprint's extent (both snapped to the cell): (zeros, row and
    column of the DEM in it, footprint mask). The footprint is counted where the DEM has no cells too."""
    x0, x1, y0, y1 = _grid_bounds(d)
    c = d.cell_m
    if quads:
        q = np.concatenate(quads)
        x0, y0 = min(x0, math.floor(q[:, 0].min() / c) * c), min(y0, math.floor(q[:, 1].min() / c) * c)
        x1, y1 = max(x1, math.ceil(q[:, 0].max() / c) * c), max(y1, math.ceil(q[:, 1].max() / c) * c)
    shape = (int(round((y1 - y0) / c)), int(round((x1 - x0) / c)))
    r0, c0 = int(round((y1 - d.y_max) / c)), int(round((d.x_min - x0) / c))
    foot = dense.footprint_mask(quads, x0, y1, c, shape, min_views)[0] if quads else np.zeros(shape, bool)
    return np.zeros(shape, np.uint8), r0, c0, foot


def run(conf: dict, rec, M: np.ndarray, layout, climb_limit_deg: float, stages: StageRunner,
        dense_pts: dense.DenseResult | None = None) -> TerrainResult:
    """The terrain of the corrected model `rec` (a pycolmap.Reconstruction in {W}), with the dense points."""
    with stages.timed("terrain"):
        pts = rec.points3D
        xyz = np.array([p.xyz for p in pts.values()], dtype=float).reshape(-1, 3)
        rgb = np.array([p.color for p in pts.values()], dtype=np.uint8).reshape(-1, 3)
        quads = dense_pts.footprints if dense_pts is not None else dense.ground_footprints(rec)[1]
        return ground_surface(xyz, rgb, M, layout, conf["terrain"], climb_limit_deg, dense_pts, quads)
