"""Accuracy of a processed map against the simulated site's truth (`drivers/sim/site/truth.py`).

The truth is in the site's world frame (x true north, y west, z up, origin at the site centre); the
map in the pipeline's {W} (east-north-up, origin at the machine's reference point, y north as the
report's `attitude.north_source` says). Truth goes into {W} by translating to the machine's origin,
turning by the difference between the yaw the map was built with (`attitude.yaw_map_deg`) and the
true one (so the comparison is yaw-aligned; slope and distances do not depend on it), and then from
north-west-up to east-north-up (E = −y, N = x). How far the map's north is off true north is reported
on its own (`north`). A report of the older x-north {W} (no `yaw_map_deg`) is compared in that frame.

Gauges (the study's Table I) are measured the way an operator would: each true endpoint is projected
into the photos with the *true* cameras (that is where it appears in the pixels) and triangulated with
the map's *estimated* cameras, so every error of the map — scale, shape, tilt — shows in the distance.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import cv2
import numpy as np
import pycolmap

from ..core.rotations import euler_to_matrix
from . import terrain as T
from .correct import umeyama_sim3
from .multiview import triangulate_robust
from .products import load_dem, read_ply
from .report import read_report, write_report

__all__ = ["attitude_used", "evaluate", "evaluate_change", "format_change_table", "format_table", "north_error",
           "truth_to_w"]


def _rz(deg: float) -> np.ndarray:
    g = math.radians(deg)
    return np.array([[math.cos(g), -math.sin(g), 0.0], [math.sin(g), math.cos(g), 0.0], [0.0, 0.0, 1.0]])


def truth_to_w(truth: dict, yaw_used_deg: float, enu: bool = True):
    """(function world → {W}, function {W} → world) for the pipeline's {W} (east-north-up with `enu`)."""
    m = truth["machine"]
    pos = np.asarray(m["position"], float)
    r = _rz((90.0 if enu else 0.0) + yaw_used_deg - float(m["yaw_deg"]))

    def to_w(p):
        return (np.asarray(p, float) - pos) @ r.T

    def to_world(p):
        return np.asarray(p, float) @ r + pos

    return to_w, to_world


def _true_pixels(cam: dict, intr: dict, X_world: np.ndarray) -> np.ndarray | None:
    R = np.asarray(cam["R_cam_world"], float)
    t = np.asarray(cam["t_cam_world"], float)
    xc = R @ X_world + t
    if xc[2] <= 0.1:
        return None
    o = intr["opencv"]
    K = np.array([[o["fx"], 0, o["cx"]], [0, o["fy"], o["cy"]], [0, 0, 1.0]])
    dist = np.array([o["k1"], o["k2"], o["p1"], o["p2"]])
    px, _ = cv2.projectPoints(xc.reshape(1, 1, 3), np.zeros(3), np.zeros(3), K, dist)
    px = px.reshape(2)
    w, h = intr["width"], intr["height"]
    if not (2 <= px[0] <= w - 3 and 2 <= px[1] <= h - 3):
        return None
    return px + 0.5  # COLMAP's pixel convention


def images_by_name(rec) -> dict:
    """Registered images by name, also under the camera's own file name.

    The daemon stores photos as "<image_index>_<camera file name>" (daemon/photos.py); truth knows the
    camera's own names. Match on either."""
    by_name = {}
    for i in rec.reg_image_ids():
        name = rec.image(i).name
        by_name[name] = rec.image(i)
        head, _, tail = name.partition("_")
        if head.isdigit() and tail:
            by_name.setdefault(tail, rec.image(i))
    return by_name


def map_point(rec, truth: dict, X_world: np.ndarray, to_w) -> tuple[np.ndarray | None, int]:
    """The map's {W} estimate of a true world point: its true pixels triangulated with the model's cameras."""
    by_name = images_by_name(rec)
    intr = truth["intrinsics"]["true"]
    box = truth["machine"]["body"]["box_machine_frame"]
    Rm = np.asarray(truth["machine"]["R_world_machine"], float)
    pos = np.asarray(truth["machine"]["position"], float)
    Rs, ts, xy, fs = [], [], [], []
    for cam in truth["cameras"]:
        im = by_name.get(cam["name"])
        if im is None:
            continue
        if _occluded_by_machine(np.asarray(cam["centre"], float), X_world, Rm, pos, box):
            continue
        px = _true_pixels(cam, intr, X_world)
        if px is None:
            continue
        c = rec.camera(im.camera_id)
        pose = im.cam_from_world()
        Rs.append(np.asarray(pose.rotation.matrix()))
        ts.append(np.asarray(pose.translation).reshape(3))
        xy.append(np.asarray(c.cam_from_img(px.reshape(1, 2).astype(np.float64))).reshape(2))
        fs.append(float(c.mean_focal_length()))
    if len(Rs) < 2:
        return None, len(Rs)
    tp = triangulate_robust(np.array(Rs), np.array(ts), np.array(xy), np.array(fs), max_reproj_px=3.0)
    return (tp.X if tp.ok else None), len(tp.inlier_views)


def _occluded_by_machine(c, X, Rm, pos, box) -> bool:
    """Whether the segment camera → point passes through the machine's box (slab test in {R})."""
    o = (c - pos) @ Rm
    d = (X - pos) @ Rm - o
    lo, hi = np.asarray(box["min"], float), np.asarray(box["max"], float)
    t0, t1 = 0.0, 1.0
    for k in range(3):
        if abs(d[k]) < 1e-12:
            if o[k] < lo[k] or o[k] > hi[k]:
                return False
            continue
        a, b = (lo[k] - o[k]) / d[k], (hi[k] - o[k]) / d[k]
        t0, t1 = max(t0, min(a, b)), min(t1, max(a, b))
        if t0 > t1:
            return False
    return t1 < 1.0 - 1e-6 or t0 > 0.0


def _true_height_grid(truth_path: Path, truth: dict):
    g = truth["terrain"]["grid"]
    grid = np.load(truth_path.parent / g["file"])
    x0, y0, cell = float(g["x0_m"]), float(g["y0_m"]), float(g["cell_m"])

    def height(x, y):
        fi = (np.asarray(x, float) - x0) / cell
        fj = (np.asarray(y, float) - y0) / cell
        i0 = np.floor(fi).astype(int)
        j0 = np.floor(fj).astype(int)
        ok = (i0 >= 0) & (j0 >= 0) & (i0 < grid.shape[0] - 1) & (j0 < grid.shape[1] - 1)
        out = np.full(np.shape(fi), np.nan)
        i0, j0, di, dj = i0[ok], j0[ok], fi[ok] - i0[ok], fj[ok] - j0[ok]
        out[ok] = ((1 - di) * (1 - dj) * grid[i0, j0] + di * (1 - dj) * grid[i0 + 1, j0]
                   + (1 - di) * dj * grid[i0, j0 + 1] + di * dj * grid[i0 + 1, j0 + 1])
        return out

    return height


def evaluate(out_dir, truth_path, *, write: bool = True) -> dict:
    """The map in `out_dir` against the simulated site's truth; with `write`, also into
    ``evaluation.json`` and the report's ``evaluation``."""
    out = Path(out_dir)
    truth_path = Path(truth_path)
    truth = json.loads(truth_path.read_text())
    if truth.get("schema") != "slopemap.sim.truth":
        raise ValueError(f"{truth_path}: not a slopemap simulated-site truth file")
    report = read_report(out)
    if report.status != "ok":
        raise ValueError(f"{out}: the map was not built ({(report.failure or {}).get('reason')})")
    att = report.attitude
    enu = att.get("yaw_map_deg") is not None
    to_w, to_world = truth_to_w(truth, float(att["yaw_map_deg"] if enu else att["yaw_deg"]), enu)
    rec = pycolmap.Reconstruction(str(out / "model"))
    ev: dict = {"truth": str(truth_path), "scenario": truth["scenario"]["name"],
                "gauges": [_gauge(rec, truth, g, to_w) for g in truth["gauges"]]}
    dem, _slope = load_dem(out)
    m = truth["machine"]
    if truth.get("slope_region"):
        ev["region_slope"] = _region_slope(dem, truth, to_w)
    ev["attitude"] = {"true": {"roll_deg": m["roll_deg"], "pitch_deg": m["pitch_deg"], "yaw_deg": m["yaw_deg"]},
                      "used": attitude_used(att),
                      "tilt_error_deg": _tilt_between(att["roll_deg"], att["pitch_deg"], m["roll_deg"], m["pitch_deg"])}
    ev["north"] = north_error(att, truth)
    ev.update(_point_errors(out, truth_path, truth, to_world))
    ev["cameras"] = _camera_alignment(rec, truth, to_w)
    ev["scale"] = (report.scale or {}).get("scale")
    if write:
        (out / "evaluation.json").write_text(json.dumps(ev, indent=1))
        report.evaluation = ev
        write_report(out, report)
    return ev


def attitude_used(att: dict) -> dict:
    """The attitude the map was built with: roll, pitch, and the yaw from the map's north (``yaw_map_deg``,
    what M holds; the IMU's own yaw from magnetic north beside it), and which north that is."""
    yaw_map = att.get("yaw_map_deg")
    return {"roll_deg": att["roll_deg"], "pitch_deg": att["pitch_deg"],
            "yaw_deg": yaw_map if yaw_map is not None else att.get("yaw_deg"),
            "yaw_imu_deg": att.get("yaw_deg"), "north": att.get("north_source")}


def north_error(att: dict, truth: dict) -> dict:
    """The map's north against true north: the yaw the map holds the machine at (from its own y axis,
    ``yaw_map_deg``) less its true yaw from true north (both counter-clockwise), whatever north the map
    claims (a magnetic-north map is off by the declination and the disturbance); with the north used,
    its claimed 1σ, the GPS heading fit's figures where it gave the north, and the compass error it measured."""
    m, n = truth["machine"], truth.get("north") or {}
    true_dist = float(n.get("declination_deg", 0.0)) + float(n.get("mag_disturbance_deg", 0.0))
    out = {"used": att.get("north_source"), "source": att.get("north_source"),
           "claimed_sigma_deg": att.get("north_sigma_deg"), "gps_heading_fit": att.get("gps_heading_fit"),
           "true_declination_deg": n.get("declination_deg"), "true_mag_disturbance_deg": n.get("mag_disturbance_deg"),
           "map_north_error_deg": None, "measured_disturbance_deg": att.get("magnetic_disturbance_deg"),
           "true_compass_error_deg": true_dist}
    yaw = att.get("yaw_map_deg")
    if yaw is None:
        yaw = att.get("yaw_true_deg")
    if yaw is not None and math.isfinite(float(yaw)):
        out["map_north_error_deg"] = (float(yaw) - float(m["yaw_deg"]) + 180.0) % 360.0 - 180.0
    return out


def _gauge(rec, truth: dict, g: dict, to_w) -> dict:
    a_w, na = map_point(rec, truth, np.asarray(g["from"], float), to_w)
    b_w, nb = map_point(rec, truth, np.asarray(g["to"], float), to_w)
    entry = {"name": g["name"], "kind": g["kind"], "true_m": float(g["distance_m"]), "views": [na, nb]}
    if a_w is None or b_w is None:
        entry.update(estimated_m=None, error_m=None, error_pct=None, note="endpoint not seen in two photos")
    else:
        d = float(np.linalg.norm(b_w - a_w))
        entry.update(estimated_m=d, error_m=d - g["distance_m"], error_pct=100.0 * (d / g["distance_m"] - 1.0),
                     from_w=a_w.tolist(), to_w=b_w.tolist())
    return entry


def _region_slope(dem, truth: dict, to_w) -> dict:
    sr = truth["slope_region"]
    m = truth["machine"]
    imu = truth.get("imu", {})
    poly_w = to_w(np.column_stack([np.asarray(sr["polygon_m"], float), np.zeros(len(sr["polygon_m"]))]))[:, :2]
    try:
        rs = T.region_slope(dem, poly_w)
    except ValueError as e:
        return {"true_deg": sr["slope_deg"], "estimated_deg": None, "error_deg": None, "note": str(e)}
    # The IMU's own error: the attitude a perfect stationary-gravity estimate reads vs the true one.
    imu_err = _tilt_between(imu.get("expected_gravity_roll_deg", m["roll_deg"]),
                            imu.get("expected_gravity_pitch_deg", m["pitch_deg"]), m["roll_deg"], m["pitch_deg"])
    return {"true_deg": sr["slope_deg"], "estimated_deg": rs.slope_deg, "error_deg": rs.slope_deg - sr["slope_deg"],
            "true_aspect_deg": sr["aspect_deg"], "estimated_aspect_deg": rs.aspect_deg, "cells": rs.points,
            "imu_own_tilt_error_deg": imu_err}


def _point_errors(out: Path, truth_path: Path, truth: dict, to_world) -> dict:
    """Point RMS: map points (off the machine) against the true terrain under them."""
    m = truth["machine"]
    xyz, _ = read_ply(out / "cloud.ply")
    pw = to_world(xyz)
    height = _true_height_grid(truth_path, truth)
    box = m["body"]["box_machine_frame"]
    pr = (pw - np.asarray(m["position"], float)) @ np.asarray(m["R_world_machine"], float)
    lo, hi = np.asarray(box["min"], float), np.asarray(box["max"], float)
    on_machine = np.all((pr[:, :2] >= lo[:2] - 0.3) & (pr[:, :2] <= hi[:2] + 0.3), axis=1) & (pr[:, 2] > 0.1)
    dz = pw[:, 2] - height(pw[:, 0], pw[:, 1])
    ok = np.isfinite(dz) & ~on_machine
    if not ok.any():
        return {"point_rms_m": None, "points_compared": 0}
    r = dz[ok]
    return {"point_rms_m": float(np.sqrt(np.mean(r ** 2))), "point_median_abs_m": float(np.median(np.abs(r))),
            "point_bias_m": float(np.median(r)), "point_p95_abs_m": float(np.percentile(np.abs(r), 95)),
            "points_compared": int(ok.sum()), "point_gross_errors": int((np.abs(r) > 1.0).sum())}


def _camera_alignment(rec, truth: dict, to_w) -> dict | None:
    """How the map's camera centres sit against the true ones (in {W}): the map's own scale and tilt error."""
    by_name = images_by_name(rec)
    est, tru = [], []
    for cam in truth["cameras"]:
        im = by_name.get(cam["name"])
        if im is not None:
            est.append(im.projection_center())
            tru.append(to_w(np.asarray(cam["centre"], float)))
    if len(est) < 3:
        return None
    est, tru = np.array(est), np.array(tru)
    sim = umeyama_sim3(est, tru)
    tilt = math.degrees(math.acos(max(-1.0, min(1.0, float(sim.R[2, 2])))))
    return {"images": len(est), "rmse_m": float(np.sqrt(np.mean(np.sum((est - tru) ** 2, axis=1)))),
            "rmse_after_sim3_m": float(np.sqrt(np.mean(np.sum((sim.apply(est) - tru) ** 2, axis=1)))),
            "scale_error_pct": 100.0 * (1.0 / sim.s - 1.0), "tilt_error_deg": tilt,
            "height_ratio": float(np.polyfit(tru[:, 2], est[:, 2], 1)[0]) if np.ptp(tru[:, 2]) > 1.0 else None}


def _tilt_between(r1, p1, r2, p2) -> float:
    """Angle between the z axes of two attitudes given by roll/pitch (degrees)."""
    a = euler_to_matrix(float(r1), float(p1), 0.0)[:, 2]
    b = euler_to_matrix(float(r2), float(p2), 0.0)[:, 2]
    return math.degrees(math.acos(max(-1.0, min(1.0, float(a @ b)))))


def format_table(ev: dict) -> str:
    lines = [f"evaluation against {ev.get('scenario')} truth", "",
             f"{'gauge':<32} {'true [m]':>10} {'estimated [m]':>14} {'error [%]':>10}"]
    for g in ev["gauges"]:
        est = "—" if g["estimated_m"] is None else f"{g['estimated_m']:.4f}"
        err = "—" if g["error_pct"] is None else f"{g['error_pct']:+.3f}"
        lines.append(f"{g['name']:<32} {g['true_m']:>10.4f} {est:>14} {err:>10}")
    rs = ev.get("region_slope")
    if rs:
        lines.append("")
        if rs.get("estimated_deg") is None:
            lines.append(f"region slope: true {rs['true_deg']:.3f}°, not estimated ({rs.get('note')})")
        else:
            lines.append(f"region slope: true {rs['true_deg']:.3f}°, estimated {rs['estimated_deg']:.3f}°, "
                         f"error {rs['error_deg']:+.3f}° (IMU's own tilt error {rs['imu_own_tilt_error_deg']:.3f}°)")
    c = ev.get("cameras")
    if c:
        hr = "" if c.get("height_ratio") is None else f", height ratio {c['height_ratio']:.4f}"
        lines.append(f"camera centres vs truth: RMSE {c['rmse_m']:.3f} m; the map's own scale error "
                     f"{c['scale_error_pct']:+.3f} %, tilt {c['tilt_error_deg']:.3f}°{hr}")
    lines += _north_lines(ev.get("north") or {})
    a = ev.get("attitude")
    if a:
        lines.append(f"machine tilt error (IMU estimate vs truth): {a['tilt_error_deg']:.3f}°")
    if ev.get("point_rms_m") is not None:
        lines.append(f"point RMS vs true terrain: {ev['point_rms_m']:.4f} m over {ev['points_compared']} points "
                     f"(median |dz| {ev['point_median_abs_m']:.4f} m, bias {ev['point_bias_m']:+.4f} m)")
    return "\n".join(lines)


def _north_lines(n: dict) -> list[str]:
    """The summary's north: what was used (with its claimed 1σ) and how far the map's north is off true north."""
    if not n:
        return []
    sig = n.get("claimed_sigma_deg")
    lines = [f"north used: {n.get('used') or n.get('source') or 'unknown'}"
             + (f" (claimed ±{sig:.2f}°)" if isinstance(sig, (int, float)) else "")]
    if n.get("map_north_error_deg") is not None:
        measured = n.get("measured_disturbance_deg")
        lines.append(f"map north vs true north: {n['map_north_error_deg']:+.3f}°; true compass error "
                     f"{n.get('true_compass_error_deg') or 0:+.2f}° (declination {n.get('true_declination_deg') or 0:+.2f}°, "
                     f"disturbance {n.get('true_mag_disturbance_deg') or 0:+.2f}°)"
                     + ("" if measured is None else f", disturbance measured {measured:+.2f}°"))
    return lines


# -- change between two flights against the simulated pair's truth ---------------------------------

VOLUME_TARGET_PCT = 3.0
VOLUME_TARGET_MIN_M3 = 5.0
FALSE_ALARM_TARGET_PCT = 1.0
ALIGN_TARGET_M = 0.05


def _change_inputs(change) -> tuple[dict, dict | None, np.ndarray | None, np.ndarray | None, Path | None]:
    """(summary, grid {x_min, y_max, cell_m}, dod, changed, dir) from a ChangeResult, a change dir or change.json.

    The rasters must be on the old map's {W} grid: ``change.npz`` (dod, changed) beside change.json, or
    ``dod.tif`` when written in the local {W} frame; a GeoTIFF warped to UTM is not read back (None)."""
    if hasattr(change, "to_json_dict"):
        g = change.grid
        return (change.to_json_dict(), {"x_min": g.x_min, "y_max": g.y_max, "cell_m": g.cell_m},
                np.asarray(change.dod, float), np.asarray(change.changed, bool), None)
    p = Path(change)
    d = p if p.is_dir() else p.parent
    jp = d / "change.json" if p.is_dir() else p
    if not jp.is_file():
        raise ValueError(f"{p}: no change.json (run `slopemap change OLD_DIR NEW_DIR --out DIR` first)")
    summary = json.loads(jp.read_text())
    grid = summary.get("grid")
    dod = changed = None
    if (d / "change.npz").is_file():
        with np.load(d / "change.npz") as z:
            dod, changed = np.asarray(z["dod"], float), np.asarray(z["changed"], bool)
    elif (d / "dod.tif").is_file() and grid:
        dod, changed = _dod_tif(d / "dod.tif", summary)
    return summary, grid, dod, changed, d


def _dod_tif(path: Path, summary: dict) -> tuple[np.ndarray | None, np.ndarray | None]:
    """dod.tif's DoD and changed mask when it is on the {W} grid (local CRS); (None, None) otherwise."""
    import rasterio

    with rasterio.open(path) as src:
        if src.crs is not None and (src.crs.is_projected or src.crs.is_geographic):
            return None, None
        bands = src.read().astype(float)
        names = [n or "" for n in src.descriptions]
    dod = bands[0]
    idx = next((i for i, n in enumerate(names) if "changed" in n.lower()), None)
    if idx is not None:
        return dod, bands[idx] > 0.5
    thr = float(summary.get("threshold_m") or summary.get("min_detectable_m") or 0.10)
    return dod, np.abs(dod) >= thr


def _truth_on_grid(truth_path: Path, tc: dict, grid: dict, shape, north_deg: float) -> np.ndarray:
    """The true DoD at the centres of the change's grid (its {W} turned `north_deg` from true north)."""
    tg = tc["grid"]
    true = np.load(truth_path.parent / tg["file"])
    rows, cols = shape
    c = float(grid["cell_m"])
    x = float(grid["x_min"]) + (np.arange(cols) + 0.5) * c
    y = float(grid["y_max"]) - (np.arange(rows) + 0.5) * c
    X, Y = np.meshgrid(x, y, indexing="xy")
    r = _rz(-north_deg)
    xe, yn = r[0, 0] * X + r[0, 1] * Y, r[1, 0] * X + r[1, 1] * Y
    tc_m = float(tg["cell_m"])
    j = np.floor((xe - float(tg["x_min"])) / tc_m).astype(int)
    i = np.floor((float(tg["y_max"]) - yn) / tc_m).astype(int)
    ok = (i >= 0) & (j >= 0) & (i < true.shape[0]) & (j < true.shape[1])
    out = np.full(shape, np.nan)
    out[ok] = true[i[ok], j[ok]]
    return out


def _north_offset(summary: dict, old_dir, tc: dict) -> float:
    """How far the old map's {W} north is turned from true north (its yaw_map_deg less the true yaw), degrees."""
    d = old_dir or summary.get("old_dir") or (summary.get("old") or {}).get("dir")
    if not d or not (Path(d) / "report.json").is_file():
        return 0.0
    yaw = read_report(Path(d)).attitude.get("yaw_map_deg")
    before_yaw = tc.get("before_machine_yaw_deg")
    if yaw is None or before_yaw is None:
        return 0.0
    return (float(yaw) - float(before_yaw) + 180.0) % 360.0 - 180.0


def _cells(dod, changed, true, cell_m: float) -> dict:
    """Detection by area: true changes found, unchanged ground flagged, DoD on stable ground."""
    both = np.isfinite(dod) & np.isfinite(true)
    a = cell_m ** 2
    t_ch = both & (np.abs(true) >= 0.10)
    t_un = both & (np.abs(true) < 0.10)
    clear = both & (np.abs(true) < 0.01)
    stable = dod[both & (np.abs(true) < 0.001)]  # ground that did not change at all: the alignment's residual
    out = {"compared_cells": int(both.sum()), "true_changed_m2": float(t_ch.sum() * a),
           "true_unchanged_m2": float(t_un.sum() * a), "detected_m2": float((t_ch & changed).sum() * a),
           "recall_pct": 100.0 * float((t_ch & changed).sum()) / max(1, int(t_ch.sum())),
           "flagged_unchanged_m2": float((t_un & changed).sum() * a),
           "flagged_unchanged_pct": 100.0 * float((t_un & changed).sum()) / max(1, int(t_un.sum())),
           "flagged_clear_pct": 100.0 * float((clear & changed).sum()) / max(1, int(clear.sum())),
           "stable_dod_rms_m": float(np.sqrt(np.mean(stable ** 2))) if stable.size else None,
           "stable_dod_median_m": float(np.median(stable)) if stable.size else None,
           "stable_dod_p95_abs_m": float(np.percentile(np.abs(stable), 95)) if stable.size else None}
    return out


def _volumes(summary: dict, tc: dict) -> dict:
    """Totals and per-region volumes against truth; a region matches the nearest same-kind estimate."""
    out = {}
    for k in ("cut_m3", "fill_m3", "net_m3"):
        est, tru = summary.get(k), tc[k]
        out[k] = {"true": tru, "estimated": est,
                  "error_pct": None if est is None or abs(tru) < 1e-9 else 100.0 * (est - tru) / abs(tru)}
    regions = []
    for r in tc["regions"]:
        cands = [e for e in summary.get("regions") or [] if e.get("kind") == r["kind"] and e.get("centroid_w")]
        best = min(cands, key=lambda e: math.dist(e["centroid_w"][:2], r["centre_m"]), default=None)
        if best is not None and math.dist(best["centroid_w"][:2], r["centre_m"]) > r["radius_m"]:
            best = None
        est = None if best is None else float(best["volume_m3"])
        regions.append({"feature": r["feature"], "kind": r["kind"], "true_m3": r["volume_m3"], "estimated_m3": est,
                        "error_pct": None if est is None else 100.0 * (est - r["volume_m3"]) / r["volume_m3"],
                        "target": r["volume_m3"] >= VOLUME_TARGET_MIN_M3, "centre_m": r["centre_m"],
                        "true_area_m2": r["area_m2"],
                        "estimated_area_m2": None if best is None else best.get("area_m2")})
    out["regions"] = regions
    return out


def _machine(summary: dict, tc: dict, north_deg: float) -> dict:
    al = summary.get("alignment") or {}
    true_shift = _rz(north_deg) @ np.asarray(tc["machine_shift_m"], float)
    est = al.get("machine_shift_m")
    out = {"true_shift_m": true_shift.tolist(), "estimated_shift_m": est,
           "true_turn_deg": tc["machine_turn_deg"], "estimated_turn_deg": al.get("machine_turn_deg"),
           "true_moved": tc["machine_moved"], "estimated_moved": al.get("machine_moved")}
    out["shift_error_m"] = None if est is None else float(np.linalg.norm(np.asarray(est, float) - true_shift))
    t = al.get("machine_turn_deg")
    out["turn_error_deg"] = None if t is None else (float(t) - tc["machine_turn_deg"] + 180.0) % 360.0 - 180.0
    return out


def evaluate_change(change, truth_path, *, old_dir=None) -> dict:
    """A change result (a dir with change.json, change.json itself, or a `ChangeResult`) against the
    simulated pair's truth (the after flight's truth.json, whose ``change`` block holds the true change
    in the before flight's {W}); `old_dir`, the old map, turns the truth by that map's north error."""
    truth_path = Path(truth_path)
    truth = json.loads(truth_path.read_text())
    tc = truth.get("change")
    if truth.get("schema") != "slopemap.sim.truth" or not tc:
        raise ValueError(f"{truth_path}: not the truth of an after scenario (no change block)")
    summary, grid, dod, changed, _ = _change_inputs(change)
    north = _north_offset(summary, old_dir, tc)
    al = summary.get("alignment") or {}
    ev: dict = {"truth": str(truth_path), "pair": f"{tc['before']} -> {tc['after']}", "north_offset_deg": north,
                "volumes": _volumes(summary, tc),
                "alignment": {"method": al.get("method"), "rms_m": al.get("rms_m"),
                              "trustworthy": al.get("trustworthy"), "target_m": ALIGN_TARGET_M},
                "machine": _machine(summary, tc, north), "seconds": summary.get("seconds"),
                "true_changed_area_m2": tc["changed_area_m2"], "changed_area_m2": summary.get("changed_area_m2")}
    if dod is not None and grid is not None:
        true = _truth_on_grid(truth_path, tc, grid, dod.shape, north)
        ev["cells"] = _cells(dod, changed, true, float(grid["cell_m"]))
    else:
        ev["cells"] = None
        ev["note"] = "no DoD raster on the {W} grid (change.npz, or dod.tif in the local frame): cells not compared"
    return ev


def _pct(v, fmt: str = "+.2f") -> str:
    return "—" if v is None else f"{v:{fmt}}"


def format_change_table(ev: dict) -> str:
    """The change's figures against the targets: volumes, detection, alignment, machine motion, time."""
    v = ev["volumes"]
    lines = [f"change evaluation {ev['pair']} (truth {ev['truth']})", "",
             f"{'volume':<30} {'true [m³]':>10} {'estimated [m³]':>15} {'error [%]':>10}"]
    for k in ("cut_m3", "fill_m3", "net_m3"):
        e = v[k]
        lines.append(f"{k[:-3]:<30} {e['true']:>10.3f} {_pct(e['estimated'], '.3f'):>15} {_pct(e['error_pct']):>10}")
    for r in v["regions"]:
        tag = f" (target ±{VOLUME_TARGET_PCT:g} %)" if r["target"] else ""
        lines.append(f"{(r['feature'] + tag)[:30]:<30} {r['true_m3']:>10.3f} {_pct(r['estimated_m3'], '.3f'):>15} "
                     f"{_pct(r['error_pct']):>10}")
    c = ev.get("cells")
    lines.append("")
    if c:
        lines.append(f"changes >= 10 cm detected: {c['recall_pct']:.1f} % of {c['true_changed_m2']:.2f} m²; unchanged "
                     f"area flagged: {c['flagged_unchanged_pct']:.2f} % of {c['true_unchanged_m2']:.1f} m² (target < "
                     f"{FALSE_ALARM_TARGET_PCT:g} %; {c['flagged_clear_pct']:.2f} % where |dh| < 1 cm)")
        if c["stable_dod_rms_m"] is not None:
            lines.append(f"DoD on stable ground: RMS {c['stable_dod_rms_m']:.4f} m, "
                         f"median {c['stable_dod_median_m']:+.4f} m, p95 |dh| {c['stable_dod_p95_abs_m']:.4f} m "
                         f"(target {ALIGN_TARGET_M:g} m RMS)")
    else:
        lines.append(f"cells not compared: {ev.get('note')}")
    a = ev["alignment"]
    lines.append(f"alignment: {a['method']}, rms {_pct(a['rms_m'], '.4f')} m (target {a['target_m']:g} m), "
                 f"trustworthy {a['trustworthy']}")
    m = ev["machine"]
    ts = m["true_shift_m"]
    lines.append(f"machine: true shift ({ts[0]:+.3f}, {ts[1]:+.3f}, {ts[2]:+.3f}) m, turn {m['true_turn_deg']:+.2f}°; "
                 f"error {_pct(m['shift_error_m'], '.3f')} m, turn {_pct(m['turn_error_deg'], '+.2f')}°"
                 f" (moved: true {m['true_moved']}, estimated {m['estimated_moved']})")
    if ev.get("seconds") is not None:
        lines.append(f"change computed in {ev['seconds']:.1f} s")
    return "\n".join(lines)
