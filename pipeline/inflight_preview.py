"""The in-flight preview (schema ``slopemap.preview/1``): what the partial model already shows.

Scale comes from the markers triangulated in the partial model (the same `markers.triangulate_markers`
and `correct.estimate_marker_sim3` the pipeline uses), the slope from the partial sparse cloud put in
{W} with the machine's latest still attitude (`correct.world_from_machine`) and gridded like the final
DEM (`terrain.build_dem`, `terrain.slope_map`). A preview is a glance, not the map: sparse points,
no gravity-stretch check, no dense cloud.
"""

from __future__ import annotations

import time

import numpy as np

from . import correct, terrain
from .errors import PipelineError
from .markers import MarkerDetections, triangulate_markers
from .markers_layout import MarkerLayout

SCHEMA = "slopemap.preview/1"
MAX_CLOUD = 2000


def marker_fit(rec, per_image: dict, layout: MarkerLayout | None, conf: dict):
    """{O}→{R} similarity from the markers seen so far, or None (too few markers or views yet)."""
    if layout is None:
        return None
    mk = conf["markers"]
    det = MarkerDetections({n: d for n, d in per_image.items() if d})
    tri = triangulate_markers(rec, det, layout, max_reproj_px=mk["max_reproj_px"], min_views=mk["min_views"],
                              preferred_views=mk["preferred_views"])
    try:
        return correct.estimate_marker_sim3(tri.corners_o, {m.id: m.corners for m in layout.markers},
                                            threshold_m=mk["inlier_threshold_m"], min_markers=mk["min_markers"])
    except (PipelineError, ValueError, np.linalg.LinAlgError):
        return None


def _points(rec) -> np.ndarray:
    pts = np.array([p.xyz for p in rec.points3D.values()], dtype=float).reshape(-1, 3)
    return pts[np.isfinite(pts).all(axis=1)]


def _slope(points_w: np.ndarray, conf: dict) -> dict | None:
    tc = conf["terrain"]
    if len(points_w) < 50:
        return None
    try:
        dem = terrain.build_dem(points_w, float(tc["cell_m"]) * 2.0)  # sparse points: coarser cells
        s = terrain.slope_map(dem, float(tc["slope_window_m"]) * 2.0).slope_deg
    except ValueError:
        return None
    s = s[np.isfinite(s)]
    if len(s) == 0:
        return None
    return {"mean_deg": round(float(s.mean()), 2), "median_deg": round(float(np.median(s)), 2), "frame": "world",
            "cells": int(len(s))}


def build(rec, *, flight: str, counts: dict, per_image: dict, layout, attitude: dict | None, conf: dict,
          cpu_s: float) -> dict:
    """The preview dict of the partial model `rec` (None: nothing mapped yet)."""
    pts = _points(rec) if rec is not None else np.zeros((0, 3))
    fit = marker_fit(rec, per_image, layout, conf) if rec is not None else None
    scale = slope = None
    frame, cloud = "model", pts
    if fit is not None:
        scale = {"metres_per_unit": round(float(fit.sim3.s), 6), "marker_rms_m": round(float(fit.rms_m), 4),
                 "corners": int(len(fit.corner_residuals))}
        if attitude is not None:
            m = correct.world_from_machine(float(attitude["roll_deg"]), float(attitude["pitch_deg"]),
                                           float(attitude.get("yaw_deg", 0.0)))
            cloud = correct.apply_to_points(pts, fit.sim3.s, fit.sim3.R, fit.sim3.t, m)
            frame = "world"
            slope = _slope(cloud, conf)
    step = max(1, -(-len(cloud) // MAX_CLOUD))
    seen = {m for d in per_image.values() for m in d}
    return {"schema": SCHEMA, "flight": flight, "t_ns": time.time_ns(), **counts,
            "registered": int(rec.num_reg_images()) if rec is not None else 0, "points": int(len(pts)),
            "markers_seen": len(seen), "scale": scale, "slope": slope,
            "cloud": {"frame": frame, "points": np.round(cloud[::step][:MAX_CLOUD], 2).tolist()},
            "cpu_s": round(cpu_s, 2)}
