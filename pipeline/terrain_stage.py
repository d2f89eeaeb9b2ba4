"""The terrain stage: the corrected model's points → ground points → DEM, slope and traversability.

Pure functions on arrays (`terrain` holds the grid maths); the stage only takes the points out of the
model. Points on the machine itself (above its footprint) and stray points far off the ground leave
the DEM; the stray ones leave the cloud too.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from . import terrain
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

    @property
    def bounds(self) -> tuple[float, float, float, float]:
        """(x_min, x_max, y_min, y_max) of the DEM grid in {W}."""
        d = self.dem
        return (d.x_max - d.shape[0] * d.cell_m, d.x_max, d.y_max - d.shape[1] * d.cell_m, d.y_max)

    def to_json_dict(self) -> dict:
        dem, climb = self.dem, self.climb_limit_deg
        x0, x1, y0, y1 = self.bounds
        return {"points": int(len(self.xyz)), "points_on_machine": self.points_on_machine,
                "stray_points_removed": self.stray_points_removed,
                "cell_m": dem.cell_m, "rows": dem.shape[0], "cols": dem.shape[1],
                "dem_cells": int(np.isfinite(dem.heights).sum()), "slope_window_m": self.slope.window_m,
                "slope_statistics": terrain.slope_statistics(self.slope.slope_deg, climb), "climb_limit_deg": climb,
                "extent_m": {"x": [float(x0), x1], "y": [float(y0), y1]}}

    @property
    def legend(self) -> str:
        climb = self.climb_limit_deg
        return (f"green: below {self.caution_fraction * climb:.1f}°, orange: up to the "
                f"climb limit {climb:.1f}°, red: steeper, grey: no data")


def machine_mask(points_r: np.ndarray, layout, margin_m: float, min_height_m: float = 0.15) -> np.ndarray:
    """Points on the machine itself: above its footprint (the markers' extent plus a margin) in {R}."""
    c = np.concatenate([m.corners for m in layout.markers])
    lo, hi = c[:, :2].min(axis=0) - margin_m, c[:, :2].max(axis=0) + margin_m
    inside = (points_r[:, 0] >= lo[0]) & (points_r[:, 0] <= hi[0]) & (points_r[:, 1] >= lo[1]) & \
             (points_r[:, 1] <= hi[1])
    return inside & (points_r[:, 2] > min_height_m)


def ground_surface(xyz: np.ndarray, rgb: np.ndarray, M: np.ndarray, layout, tc: dict, climb_limit_deg: float
                   ) -> TerrainResult:
    """DEM, slope and traversability from the cloud in {W}; `M` places the machine ({R} → {W})."""
    if len(xyz) < 10:
        raise PipelineError(f"the model has only {len(xyz)} 3D points: no terrain", code="no_terrain")
    on_machine = machine_mask((xyz - M[:3, 3]) @ M[:3, :3], layout, tc.get("machine_margin_m", 0.6))
    ground = xyz[~on_machine]
    # Stray points far off the ground (a badly triangulated track) leave the cloud and the DEM: judged
    # against the median of a coarse grid, where one stray point cannot make its own cell.
    coarse = terrain.build_dem(ground, max(1.0, 4 * tc["cell_m"]), 5)
    off = np.abs(xyz[:, 2] - coarse.sample(xyz[:, 0], xyz[:, 1]))
    stray = np.isfinite(off) & (off > tc["stray_point_m"]) & ~on_machine
    if stray.any():
        xyz, rgb, on_machine = xyz[~stray], rgb[~stray], on_machine[~stray]
        ground = xyz[~on_machine]
    dem = terrain.build_dem(ground, tc["cell_m"], tc["min_points_per_cell"])
    sm = terrain.slope_map(dem, tc["slope_window_m"])
    trav = terrain.traversability(sm.slope_deg, climb_limit_deg, tc["caution_fraction"])
    return TerrainResult(xyz, rgb, int(on_machine.sum()), int(stray.sum()), dem, sm, trav, climb_limit_deg,
                         tc["caution_fraction"])


def run(conf: dict, rec, M: np.ndarray, layout, climb_limit_deg: float, stages: StageRunner) -> TerrainResult:
    """The terrain of the corrected model `rec` (a pycolmap.Reconstruction in {W})."""
    with stages.timed("terrain"):
        pts = rec.points3D
        xyz = np.array([p.xyz for p in pts.values()], dtype=float).reshape(-1, 3)
        rgb = np.array([p.color for p in pts.values()], dtype=np.uint8).reshape(-1, 3)
        return ground_surface(xyz, rgb, M, layout, conf["terrain"], climb_limit_deg)
