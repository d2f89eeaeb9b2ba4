"""The whole pipeline: `process(flight_input, out_dir, conf)` and the CLI entry points.

Stages (each timed in ``report.json`` → ``timings_s``; expensive ones cached under ``DIR/work/`` and
skipped when their outputs exist for the same inputs and conf):

    sfm → markers → correct → terrain → products

Every failure ends up in ``report.json`` as ``status: "failed"`` with ``failure.code`` and
``failure.reason`` (and ``report.html`` says the same): never a crash and never a map that looks
fine but is wrong. Warnings (a photo skipped, a marker left out, the machine moved) are listed in both.

Output folder::

    DIR/report.json, DIR/report.html      what was done, how well, and why not
    DIR/model/                            corrected COLMAP model in {W} (pycolmap.Reconstruction(DIR/model))
    DIR/cloud.ply                         coloured points in {W}, binary PLY
    DIR/dem.tif, DIR/slope.tif (+ .json)  rasters, GeoTIFF when georeferenced
    DIR/dem.npz                           the DEM for `slopemap measure`
    DIR/map.png, DIR/slope.png, DIR/traversability.png
    DIR/work/                             cached stage outputs (SfM database and model, marker detections)
"""

from __future__ import annotations

import argparse
import hashlib
import json
import logging
import math
import platform
import shutil
import sys
import time
import traceback
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from . import correct, products, terrain
from .confs import get_conf
from .errors import MarkerError, PipelineError
from .markers import MarkerDetections, MarkerTriangulation, detect_markers, save_json, triangulate_markers
from .reconstruct import reconstruct
from .source import EARTH_RADIUS_M, FlightInput, from_image_folder, read_flight_record

log = logging.getLogger(__name__)

__all__ = ["Report", "load_dem", "main_evaluate", "main_measure", "main_process", "process"]

Progress = Callable[[str, float, str], None]


@dataclass
class Report:
    data: dict
    path: Path | None = None

    @property
    def ok(self) -> bool:
        return self.data.get("status") == "ok"

    @property
    def failure(self) -> dict | None:
        return self.data.get("failure")

    @property
    def warnings(self) -> list[str]:
        return self.data.get("warnings", [])

    def __getitem__(self, k):
        return self.data[k]


def versions() -> dict:
    import cv2
    import pycolmap

    from importlib import metadata

    try:
        ours = metadata.version("slopemap")
    except metadata.PackageNotFoundError:
        ours = "unknown"
    return {"slopemap": ours, "pycolmap": pycolmap.__version__, "colmap": getattr(pycolmap, "COLMAP_version", ""),
            "opencv": cv2.__version__, "numpy": np.__version__, "python": platform.python_version()}


def _digest(obj) -> str:
    return hashlib.sha256(json.dumps(obj, sort_keys=True, default=str).encode()).hexdigest()[:16]


def _stage_key(path: Path, key: str) -> bool:
    """True when the cached stage in `path` was made from the same inputs; else clears it."""
    stamp = path / "key.txt"
    if stamp.exists() and stamp.read_text().strip() == key:
        return True
    if path.exists():
        shutil.rmtree(path)
    path.mkdir(parents=True)
    stamp.write_text(key + "\n")
    return False


def _machine_mask(points_r: np.ndarray, layout, margin_m: float, min_height_m: float = 0.15) -> np.ndarray:
    """Points on the machine itself: above its footprint (the markers' extent plus a margin) in {R}."""
    c = np.concatenate([m.corners for m in layout.markers])
    lo, hi = c[:, :2].min(axis=0) - margin_m, c[:, :2].max(axis=0) + margin_m
    inside = (points_r[:, 0] >= lo[0]) & (points_r[:, 0] <= hi[0]) & (points_r[:, 1] >= lo[1]) & \
             (points_r[:, 1] <= hi[1])
    return inside & (points_r[:, 2] > min_height_m)


def _georef(flight: FlightInput, rec, yaw_reference: str) -> dict | None:
    """Where {W}'s origin is on the Earth, from the photos' GPS against their positions in {W}."""
    if yaw_reference != "north" or not flight.has_gps:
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
    return {"lat_deg": lat0, "lon_deg": lon0, "dx_m": float(off[0]), "dy_m": float(off[1]),
            "earth_radius_m": EARTH_RADIUS_M, "heading_vs_gps_deg": ang,
            "gps_residual_rms_m": float(np.sqrt(np.mean(np.sum((d - off) ** 2, axis=1))))}


def process(flight: FlightInput, out_dir, conf: dict | str | None = None, progress: Progress | None = None) -> Report:
    """Run every stage; always writes ``report.json`` and ``report.html`` and returns the report."""
    import pycolmap

    if conf is None or isinstance(conf, str):
        conf = get_conf(conf or "fast")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    work = out / "work"
    work.mkdir(exist_ok=True)
    t_start = time.perf_counter()
    rep: dict = {"status": "running", "flight_id": flight.flight_id, "conf": conf.get("name", "custom"),
                 "versions": versions(), "input": flight.summary(), "warnings": list(flight.warnings),
                 "timings_s": {}, "skipped_stages": [], "attitude": flight.attitude.to_json_dict(),
                 "frames": {"W": "z up against gravity; x " + ("north" if flight.attitude.yaw_reference == "north"
                                                                 else "the machine's heading (yaw given/unknown)")
                            + "; origin at the machine frame's origin", "R": "machine: x forward, y left, z up"}}
    pictures: dict[str, bytes] = {}
    climb = flight.climb_limit_deg if flight.climb_limit_deg is not None else conf["terrain"]["climb_limit_deg"]

    def note(stage: str, t0: float) -> None:
        rep["timings_s"][stage] = round(time.perf_counter() - t0, 3)

    def say(stage: str, frac: float, msg: str = "") -> None:
        if progress:
            try:
                progress(stage, frac, msg)
            except Exception:  # noqa: BLE001 - a broken progress sink must not fail the job
                log.exception("progress callback failed")

    prev_log = pycolmap.logging.minloglevel
    if not log.isEnabledFor(logging.DEBUG):
        pycolmap.logging.minloglevel = 1  # COLMAP's INFO lines would drown the job log
    try:
        if flight.attitude.moved:
            rep["warnings"].append("the machine moved during the flight: the map is corrected with the attitude "
                                   "of the stretch covering most photos; check the marker residuals")
        # -- SfM ---------------------------------------------------------------------------------
        t0 = time.perf_counter()
        sfm_key = _digest({"features": conf["features"], "pairs": conf["pairs"], "matching": conf["matching"],
                           "mapper": conf["mapper"], "camera": conf["camera"], "cam": flight.camera.to_json_dict(),
                           "images": [im.name for im in flight.images]})
        _stage_key(work / "sfm", sfm_key)
        # The daemon fills out/features while the UAV is still flying (pipeline/features.py).
        sfm = reconstruct(flight, work, conf, progress=say, feature_cache=out / "features")
        rep["sfm"] = sfm.to_json_dict()
        rep["timings_s"].update({f"sfm.{k}": v for k, v in sfm.timings_s.items()})
        rep["skipped_stages"] += [f"sfm.{s}" for s in sfm.skipped_stages]
        note("sfm", t0)
        if sfm.unregistered:
            rep["warnings"].append(f"{len(sfm.unregistered)} photo(s) not registered: "
                                   + ", ".join(sfm.unregistered[:10]) + ("…" if len(sfm.unregistered) > 10 else ""))
        rec = pycolmap.Reconstruction(str(sfm.model_dir))
        fc = sfm.camera.get("focal_change_pct", 0.0)
        if abs(fc) > 1.0:
            rep["warnings"].append(f"bundle adjustment moved the focal length {fc:+.2f} % from the camera's "
                                   "nominal value")
        # -- markers -------------------------------------------------------------------------------
        t0 = time.perf_counter()
        say("markers", 0.0, "detecting")
        mk = conf["markers"]
        mdir = work / "markers"
        cached = _stage_key(mdir, _digest({"sfm": sfm_key, "layout": flight.layout.to_json_dict(), "markers": mk}))
        det_path, tri_path = mdir / "detections.json", mdir / "triangulation.json"
        names = [rec.image(i).name for i in rec.reg_image_ids()]
        if cached and det_path.exists():
            det = MarkerDetections.from_json_dict(json.loads(det_path.read_text()))
            rep["skipped_stages"].append("markers.detect")
        else:
            det = detect_markers(flight.images_dir, names, flight.layout)
            save_json(det_path, det.to_json_dict())
        if cached and tri_path.exists():
            tri = MarkerTriangulation.from_json_dict(json.loads(tri_path.read_text()))
            rep["skipped_stages"].append("markers.triangulate")
        else:
            tri = triangulate_markers(rec, det, flight.layout, max_reproj_px=mk["max_reproj_px"],
                                      min_views=mk["min_views"], preferred_views=mk["preferred_views"])
            save_json(tri_path, tri.to_json_dict())
        views = {m.id: det.views(m.id) for m in flight.layout.markers}
        rep["markers"] = {"views": {str(k): v for k, v in views.items()}, "photos_searched": det.images_searched,
                          "unknown_ids": {str(k): v for k, v in det.unknown_ids.items()},
                          "corners": [c.to_json_dict() for c in tri.corners], "warnings": tri.warnings}
        rep["warnings"].extend(tri.warnings)
        if det.unknown_ids:
            rep["warnings"].append(f"marker id(s) {sorted(det.unknown_ids)} seen but not in the layout")
        note("markers", t0)
        if not any(views.values()):
            raise MarkerError(f"no marker of the layout ({flight.layout.dictionary}, ids {flight.layout.ids}) was "
                              f"detected in any of the {len(names)} registered photos: no scale, no machine frame",
                              code="no_markers", details={"unknown_ids": sorted(det.unknown_ids)})
        # -- correction ----------------------------------------------------------------------------
        t0 = time.perf_counter()
        say("correct", 0.0)
        layout = {m.id: m.corners for m in flight.layout.markers}
        thr = max(mk["inlier_threshold_m"], mk["inlier_threshold_rel"] * flight.layout.span_m)
        fit = correct.estimate_marker_sim3(tri.corners_o, layout, threshold_m=thr, min_markers=mk["min_markers"])
        rep["scale"] = fit.to_json_dict()
        rep["warnings"].extend(fit.warnings)
        att = flight.attitude
        M = correct.world_from_machine(att.roll_deg, att.pitch_deg, att.yaw_deg)
        rep["correction"] = {"M": M.tolist(), "formula": "x_W = M (s R x_O + t)"}
        # The focal-length trap: compare the model's camera heights with the GPS/baro ones.
        rep["focal_check"] = _focal_check(flight, rec, conf, rep["warnings"])
        sim_w = correct.apply_to_reconstruction(rec, fit.sim3.s, fit.sim3.R, fit.sim3.t, M)
        rep["correction"]["sim3_W_from_O"] = sim_w.to_json_dict()
        _ground_stretch(flight, rec, fit, M, conf, rep)
        _marker_vertical_check(flight, tri, fit, M, conf, rep, rec)
        model_out = out / "model"
        if model_out.exists():
            shutil.rmtree(model_out)
        model_out.mkdir()
        rec.write(model_out)
        note("correct", t0)
        # -- terrain -------------------------------------------------------------------------------
        t0 = time.perf_counter()
        say("terrain", 0.0)
        tc = conf["terrain"]
        pts = rec.points3D
        xyz = np.array([p.xyz for p in pts.values()], dtype=float).reshape(-1, 3)
        rgb = np.array([p.color for p in pts.values()], dtype=np.uint8).reshape(-1, 3)
        if len(xyz) < 10:
            raise PipelineError(f"the model has only {len(xyz)} 3D points: no terrain", code="no_terrain")
        R_wm = M[:3, :3]
        on_machine = _machine_mask((xyz - M[:3, 3]) @ R_wm, flight.layout, tc.get("machine_margin_m", 0.6))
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
        trav = terrain.traversability(sm.slope_deg, climb, tc["caution_fraction"])
        stats = terrain.slope_statistics(sm.slope_deg, climb)
        rep["terrain"] = {"points": int(len(xyz)), "points_on_machine": int(on_machine.sum()),
                          "stray_points_removed": int(stray.sum()),
                          "cell_m": dem.cell_m, "rows": dem.shape[0], "cols": dem.shape[1],
                          "dem_cells": int(np.isfinite(dem.heights).sum()), "slope_window_m": sm.window_m,
                          "slope_statistics": stats, "climb_limit_deg": climb,
                          "extent_m": {"x": [float(dem.x_max - dem.shape[0] * dem.cell_m), dem.x_max],
                                       "y": [float(dem.y_max - dem.shape[1] * dem.cell_m), dem.y_max]}}
        rep["traversability_legend"] = (f"green: below {tc['caution_fraction'] * climb:.1f}°, orange: up to the "
                                        f"climb limit {climb:.1f}°, red: steeper, grey: no data")
        note("terrain", t0)
        # -- products ------------------------------------------------------------------------------
        t0 = time.perf_counter()
        say("products", 0.0)
        products.write_ply(out / "cloud.ply", xyz, rgb)
        geo = _georef(flight, rec, att.yaw_reference)
        rep["georeference"] = geo
        rep["products"] = {
            "dem": products.write_raster(out / "dem.tif", dem.heights, dem, geo=geo,
                                         description="DEM: height above the machine origin [m], frame W"),
            "slope": products.write_raster(out / "slope.tif", sm.slope_deg, dem, geo=geo,
                                           description=f"slope [deg], plane fits over {sm.window_m:.2f} m"),
            "cloud": "cloud.ply", "model": "model/"}
        np.savez_compressed(out / "dem.npz", heights=dem.heights, counts=dem.counts, x_max=dem.x_max,
                            y_max=dem.y_max, cell_m=dem.cell_m, slope_deg=sm.slope_deg, aspect_deg=sm.aspect_deg)
        maxpx = conf["products"]["picture_max_px"]
        marker_quads = np.array([correct.apply_to_points(tri.corners_o[m.id], fit.sim3.s, fit.sim3.R, fit.sim3.t, M)
                                 for m in flight.layout.markers if np.isfinite(tri.corners_o[m.id]).all()])
        bounds = (dem.x_max - dem.shape[0] * dem.cell_m, dem.x_max, dem.y_max - dem.shape[1] * dem.cell_m, dem.y_max)
        mp, minfo = products.render_map_picture(xyz, rgb, maxpx, bounds)
        if len(marker_quads):
            mp = products.draw_machine(mp, marker_quads[:, :, :2], minfo["x_max"], minfo["y_max"],
                                       minfo["metres_per_pixel"])
        slope_img = products.upscale(products.colourise(sm.slope_deg, climb), maxpx)
        trav_img = np.zeros(trav.shape + (3,), np.uint8)
        for k, c in products.TRAV_COLOURS.items():
            trav_img[trav == k] = c
        trav_img = products.upscale(trav_img, maxpx)
        for name, img in (("map", mp), ("slope", slope_img), ("traversability", trav_img)):
            pictures[name] = products.png_bytes(img)
            (out / f"{name}.png").write_bytes(pictures[name])
        note("products", t0)
        rep["status"] = "ok"
    except PipelineError as e:
        rep["status"] = "failed"
        rep["failure"] = e.to_json_dict()
        log.warning("pipeline failed: %s: %s", e.code, e.reason)
    except Exception as e:  # noqa: BLE001 - a job fails with a reason, it never takes the caller down
        rep["status"] = "failed"
        rep["failure"] = {"code": "internal_error", "reason": f"{type(e).__name__}: {e}",
                          "details": {"traceback": traceback.format_exc(limit=8)}}
        log.exception("pipeline crashed")
    finally:
        pycolmap.logging.minloglevel = prev_log
    rep["timings_s"]["total"] = round(time.perf_counter() - t_start, 3)
    rep["warnings"] = list(dict.fromkeys(rep["warnings"]))
    write_report(out, rep, pictures)
    say("done", 1.0, rep["status"])
    return Report(rep, out / "report.json")


def write_report(out: Path, rep: dict, pictures: dict[str, bytes] | None = None) -> None:
    if pictures is None:
        pictures = {k: (out / f"{k}.png").read_bytes() for k in ("map", "slope", "traversability")
                    if (out / f"{k}.png").exists()}
    tmp = out / "report.json.tmp"
    tmp.write_text(json.dumps(rep, indent=1, default=_json_default, allow_nan=True))
    tmp.replace(out / "report.json")
    products.write_report_html(out / "report.html", rep, pictures)


def _json_default(o):
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, (np.floating, np.integer)):
        return o.item()
    if isinstance(o, Path):
        return str(o)
    return str(o)


def _focal_check(flight: FlightInput, rec, conf: dict, warnings: list[str]) -> dict | None:
    """Vertical stretch of the model against the camera heights of the priors (report; see DESIGN §7)."""
    gc = conf["gravity_stretch"]
    if not gc["enabled"] or not flight.has_gps:
        return None
    # Consumer GNSS altitude errors wander slowly (tens of seconds): photos of one height level share
    # one error, so the stretch is known only to about sigma·√2 / (height span), whatever the count.
    sigma_v = gc["prior_vertical_sigma_m"]
    ok, pos = flight.local_positions()
    by_name = {rec.image(i).name: rec.image(i) for i in rec.reg_image_ids()}
    c, p = [], []
    it = iter(pos)
    for im, g in zip(flight.images, ok):
        if not g:
            continue
        q = next(it)
        if im.name in by_name:
            c.append(by_name[im.name].projection_center())
            p.append(q)
    if len(c) < gc["min_images"]:
        return None
    c, p = np.array(c), np.array(p)
    if np.ptp(p[:, 2]) < gc["min_height_span_m"]:
        return {"note": f"photos within {np.ptp(p[:, 2]):.1f} m of height: the vertical stretch is not observable"}
    try:
        vs = correct.estimate_vertical_stretch(c, p)
    except ValueError as e:
        return {"note": str(e)}
    d = vs.to_json_dict()
    k_std = max(vs.k_std, math.sqrt(2.0) * sigma_v / max(vs.height_span_m, 1e-6))
    d["k_std_correlated"] = k_std
    if abs(vs.k - 1) > gc["apply_min_sigma"] * k_std and abs(vs.k - 1) > 0.01:
        warnings.append(f"the model's heights differ from the GPS camera heights by {100 * (vs.k - 1):+.1f} % "
                        f"(± {100 * k_std:.1f} %): if real, a focal-length "
                        "error tilts slopes; give calibrated intrinsics or fly oblique photos")
    return d


def _marker_vertical_check(flight: FlightInput, tri, fit, M: np.ndarray, conf: dict, rep: dict, rec) -> None:
    """Vertical against horizontal marker distances. With markers at different heights (side faces), a map
    stretched along gravity — the focal-length trap of nadir photos — shows as heights that do not fit the
    layout; when the stretch is clear it is removed from the whole model (points, cameras, focal length)."""
    import pycolmap

    lay, obs = [], []
    for i in fit.inlier_ids:
        o = tri.corners_o[i]
        ok = np.isfinite(o).all(axis=1)
        lay.append(flight.layout.by_id()[i].corners[ok])
        obs.append(o[ok])
    lay_w = correct.apply_to_points(np.concatenate(lay), 1.0, np.eye(3), np.zeros(3), M)
    map_w = correct.apply_to_points(np.concatenate(obs), fit.sim3.s, fit.sim3.R, fit.sim3.t, M)
    check = rep.get("focal_check") or {}
    rep["focal_check"] = check
    span = float(np.ptp(lay_w[:, 2]))
    gc = conf["gravity_stretch"]
    if span < gc["min_marker_height_span_m"]:
        check["markers"] = {"note": f"marker corners span {span:.2f} m in height: the vertical scale cannot be "
                                    "checked on the markers (side-face markers make it checkable)"}
        return
    k, k_std = correct.estimate_marker_vertical_stretch(map_w, lay_w)
    d = {"k": k, "k_std": k_std, "height_span_m": span, "corners": int(len(lay_w)), "applied": False}
    check["markers"] = d
    if abs(k - 1.0) <= max(gc["min_marker_stretch"], gc["apply_min_sigma"] * k_std):
        return
    if not gc["enabled"] or abs(k - 1.0) > gc["max_abs_stretch"]:
        rep["warnings"].append(f"marker heights in the map are stretched {100 * (k - 1):+.2f} % (± {100 * k_std:.2f} %) "
                               "against their horizontal distances (not corrected): check the camera calibration")
        return
    z0 = float(map_w[:, 2].mean())
    correct.stretch_reconstruction_vertical(rec, 1.0 / k, z0)
    fixed = map_w.copy()
    fixed[:, 2] = z0 + (fixed[:, 2] - z0) / k
    tweak = correct.umeyama_sim3(fixed, lay_w)
    rec.transform(pycolmap.Sim3d(tweak.s, pycolmap.Rotation3d(tweak.R), tweak.t.reshape(3, 1)))
    d.update(applied=True, refit=tweak.to_json_dict(),
             rms_after_m=float(np.sqrt(np.mean(np.sum((tweak.apply(fixed) - lay_w) ** 2, axis=1)))))
    rep["warnings"].append(f"the map was {100 * (k - 1):+.2f} % (± {100 * k_std:.2f} %) too tall against the markers' "
                           "heights (a focal-length error, the nadir-photo trap): heights corrected; a camera "
                           "calibration avoids it")


def _ground_stretch(flight: FlightInput, rec, fit, M: np.ndarray, conf: dict, rep: dict) -> None:
    """The focal-length trap, measured on the markers' known height over the ground; corrected when clear."""
    gc = conf["gravity_stretch"]
    gz = flight.layout.ground_z_m if flight.layout.ground_z_m is not None else conf["markers"]["ground_z_m"]
    check = rep.setdefault("focal_check", None) or {}
    rep["focal_check"] = check
    if not gc["enabled"]:
        return
    if gz is None:
        check["ground"] = {"note": "the layout gives no ground_z_m: the markers' height over the ground is not "
                                   "used to check the map's vertical scale"}
        return
    corners = np.concatenate([flight.layout.by_id()[i].corners for i in fit.inlier_ids])
    half = np.abs(np.concatenate([m.corners for m in flight.layout.markers])[:, :2]).max(axis=0) \
        + conf["terrain"]["machine_margin_m"]
    xyz = np.array([p.xyz for p in rec.points3D.values()], dtype=float).reshape(-1, 3)
    try:
        gs = correct.estimate_ground_stretch(xyz, corners.mean(axis=0), M, float(gz), (float(half[0]), float(half[1])),
                                             tuple(gc["ground_ring_m"]))
    except ValueError as e:
        check["ground"] = {"note": str(e)}
        return
    d = gs.to_json_dict()
    d["applied"] = False
    check["ground"] = d
    if abs(gs.k - 1.0) > gc["max_abs_stretch"]:
        rep["warnings"].append(f"the ground around the machine is {100 * (gs.k - 1):+.1f} % off the height the layout "
                               "implies: implausible as a focal-length error; check ground_z_m in the layout "
                               "(not corrected)")
    elif gs.significant(gc["apply_min_sigma"]):
        z0 = float((M[:3, :3] @ corners.mean(axis=0) + M[:3, 3])[2])
        correct.stretch_reconstruction_vertical(rec, 1.0 / gs.k, z0)
        d["applied"] = True
        rep["warnings"].append(f"the map was {100 * (gs.k - 1):+.2f} % too tall against the markers' height over the "
                               f"ground (a focal-length error); heights corrected (± {100 * gs.k_std:.2f} %)")


def load_dem(out_dir) -> tuple[terrain.Dem, np.ndarray]:
    d = np.load(Path(out_dir) / "dem.npz")
    dem = terrain.Dem(d["heights"], d["counts"], float(d["x_max"]), float(d["y_max"]), float(d["cell_m"]))
    return dem, d["slope_deg"]


# -- CLI --------------------------------------------------------------------------------------------

def _triple(s: str, what: str) -> tuple[float, ...]:
    try:
        v = tuple(float(x) for x in s.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"{what}: expected numbers separated by commas, got {s!r}") from None
    if len(v) not in (2, 3):
        raise argparse.ArgumentTypeError(f"{what}: expected X,Y or X,Y,Z, got {s!r}")
    return v


def _print_progress(stage: str, frac: float, msg: str) -> None:
    if frac in (0.0, 1.0) or stage == "done":
        print(f"[{stage}] {'start' if frac == 0.0 else 'done'} {msg}".rstrip(), file=sys.stderr, flush=True)


def main_process(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="slopemap process", description="Build the corrected map of a flight.")
    ap.add_argument("flight", nargs="?", help="flight record (flight.mcap)")
    ap.add_argument("--images", help="folder of photos (instead of a flight record)")
    ap.add_argument("--markers", help="marker layout TOML (overrides the record's)")
    ap.add_argument("--attitude", help="machine ROLL,PITCH,YAW in degrees, R = Rz(yaw) Ry(pitch) Rx(roll)")
    ap.add_argument("--camera", help="camera file (TOML/JSON: model, width, height, params)")
    ap.add_argument("--climb-limit", type=float, help="machine climb limit [deg]")
    ap.add_argument("--conf", default="fast", help="preset: fast or accurate")
    ap.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE",
                    help="override one conf value, e.g. terrain.cell_m=0.5")
    ap.add_argument("--out", required=True, help="output folder")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    overrides: dict = {}
    for s in args.set:
        key, _, val = s.partition("=")
        sec, _, k = key.partition(".")
        try:
            v = json.loads(val)
        except json.JSONDecodeError:
            v = val
        overrides.setdefault(sec, {})[k] = v
    out = Path(args.out)
    try:
        conf = get_conf(args.conf, overrides)
        att = None
        if args.attitude:
            v = tuple(float(x) for x in args.attitude.split(","))
            if len(v) != 3:
                raise PipelineError(f"--attitude: expected ROLL,PITCH,YAW, got {args.attitude!r}", code="bad_input")
            att = v
        if args.images:
            if not args.markers or att is None:
                raise PipelineError("--images needs --markers FILE and --attitude ROLL,PITCH,YAW", code="bad_input")
            flight = from_image_folder(args.images, args.markers, att, args.camera, climb_limit_deg=args.climb_limit,
                                       camera_model=conf["camera"]["model"])
        elif args.flight:
            report = process_record(args.flight, out, conf, progress=_print_progress, markers_file=args.markers,
                                    attitude_rpy_deg=att, camera_file=args.camera, climb_limit_deg=args.climb_limit)
            print(summary_text(report.data))
            return 0 if report.ok else 1
        else:
            ap.error("give a flight record or --images DIR")
            return 2
    except (PipelineError, ValueError) as e:
        fail = e.to_json_dict() if isinstance(e, PipelineError) else {"code": "bad_input", "reason": str(e)}
        out.mkdir(parents=True, exist_ok=True)
        write_report(out, {"status": "failed", "failure": fail, "warnings": [], "versions": versions()}, {})
        print(f"failed: {fail['code']}: {fail['reason']}", file=sys.stderr)
        return 1
    report = process(flight, out, conf, progress=_print_progress)
    print(summary_text(report.data))
    return 0 if report.ok else 1


def summary_text(r: dict) -> str:
    if r.get("status") != "ok":
        f = r.get("failure") or {}
        return f"failed: {f.get('code')}: {f.get('reason')}"
    s = r["scale"]
    st = r["terrain"]["slope_statistics"]
    lines = [f"ok: {r['sfm']['registered']}/{r['sfm']['images']} photos, {r['sfm']['points']} points, "
             f"scale {s['scale']:.6g}, marker RMS {1000 * s['rms_m']:.1f} mm, "
             f"slope mean {st.get('mean_deg', float('nan')):.2f}°, total {r['timings_s']['total']:.1f} s"]
    lines += [f"warning: {w}" for w in r.get("warnings", [])]
    return "\n".join(lines)


def _polygon(s: str) -> list[tuple[float, float]]:
    pts = []
    for part in s.split(";"):
        x, y = (float(v) for v in part.split(","))
        pts.append((x, y))
    if len(pts) < 3:
        raise ValueError("a polygon needs at least three x,y vertices separated by ';'")
    return pts


def main_measure(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="slopemap measure", description="Distances and slopes on a processed map ({W}).")
    ap.add_argument("dir", help="output folder of `slopemap process`")
    ap.add_argument("--from", dest="a", help="X,Y[,Z] in {W} metres (Z from the DEM when left out)")
    ap.add_argument("--to", dest="b", help="X,Y[,Z]")
    ap.add_argument("--slope-region", help='polygon "x1,y1;x2,y2;x3,y3;..." in {W} metres')
    ap.add_argument("--json", action="store_true", help="print JSON")
    args = ap.parse_args(argv)
    try:
        dem, _ = load_dem(args.dir)
    except (OSError, KeyError) as e:
        print(f"{args.dir}: no DEM (dem.npz): {e}", file=sys.stderr)
        return 1
    result: dict = {}
    try:
        if args.a or args.b:
            if not (args.a and args.b):
                raise ValueError("--from and --to go together")
            pa, pb = [_with_height(_triple(v, "point"), dem) for v in (args.a, args.b)]
            d = np.asarray(pb) - np.asarray(pa)
            result["distance"] = {"from": pa, "to": pb, "distance_m": terrain.distance(pa, pb),
                                  "horizontal_m": float(math.hypot(d[0], d[1])), "vertical_m": float(d[2])}
        if args.slope_region:
            rs = terrain.region_slope(dem, _polygon(args.slope_region))
            result["region_slope"] = rs.to_json_dict()
        if not result:
            raise ValueError("nothing to measure: give --from/--to or --slope-region")
    except (ValueError, argparse.ArgumentTypeError) as e:
        print(f"measure: {e}", file=sys.stderr)
        return 1
    if args.json:
        print(json.dumps(result, indent=1))
    else:
        if "distance" in result:
            d = result["distance"]
            print(f"distance {d['distance_m']:.3f} m (horizontal {d['horizontal_m']:.3f} m, vertical "
                  f"{d['vertical_m']:+.3f} m) from {_fmt(d['from'])} to {_fmt(d['to'])}")
        if "region_slope" in result:
            r = result["region_slope"]
            print(f"region slope {r['slope_deg']:.3f}° towards bearing {r['aspect_deg']:.1f}° "
                  f"({r['points']} cells, plane RMS {r['rms_m']:.3f} m)")
    return 0


def _fmt(p) -> str:
    return "(" + ", ".join(f"{v:.3f}" for v in p) + ")"


def _with_height(p, dem: terrain.Dem) -> tuple[float, float, float]:
    if len(p) == 3:
        return tuple(float(v) for v in p)
    z = float(dem.sample([p[0]], [p[1]])[0])
    if not math.isfinite(z):
        raise ValueError(f"no DEM height at x={p[0]}, y={p[1]}: give Z")
    return (float(p[0]), float(p[1]), z)


def main_evaluate(argv: list[str] | None = None) -> int:
    from .evaluate import evaluate, format_table

    ap = argparse.ArgumentParser(prog="slopemap evaluate", description="Compare a processed map with the simulated truth.")
    ap.add_argument("dir")
    ap.add_argument("--truth", required=True, help="truth.json of the simulated site")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    try:
        ev = evaluate(args.dir, args.truth)
    except (OSError, ValueError, KeyError, PipelineError) as e:
        print(f"evaluate: {e}", file=sys.stderr)
        return 1
    print(json.dumps(ev, indent=1) if args.json else format_table(ev))
    return 0


def process_record(record, out_dir, conf: dict | str | None = None, progress: Progress | None = None,
                   **read_kwargs) -> Report:
    """`read_flight_record` + `process`, with input failures (no IMU, machine moving...) in the report too."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    try:
        if conf is None or isinstance(conf, str):
            conf = get_conf(conf or "fast")
        read_kwargs.setdefault("camera_model", conf["camera"]["model"])
        flight = read_flight_record(record, out / "work", **read_kwargs)
    except PipelineError as e:
        rep = {"status": "failed", "failure": e.to_json_dict(), "warnings": [], "versions": versions(),
               "input": {"record": str(record)}, "timings_s": {}}
        write_report(out, rep, {})
        return Report(rep, out / "report.json")
    return process(flight, out, conf, progress)
