"""Ground truth of a simulated site: `truth.json` (and the terrain height grid beside it).

Everything `evaluate` compares against, in the world frame and the conventions stated in the file
itself: the terrain function and a height grid, the machine pose, marker corners in the machine and
world frames, every camera's true pose and the true and nominal intrinsics, which markers each photo
shows and where, the gauges (the study's Table I) and a reference slope region.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from .camera import CameraIntrinsics
from .flight import Shot
from .frames import camera_ned_euler
from .raycast import intersect_box, intersect_terrain
from .terrain import polygon_samples

if TYPE_CHECKING:
    from .site import Site

TRUTH_SCHEMA = "slopemap.sim.truth"
TRUTH_SCHEMA_VERSION = 1
TERRAIN_GRID_FILE = "terrain_height.npy"
TERRAIN_GRID_CELL_M = 0.1

DETECTABLE_MIN_SIDE_PX = 24.0
"""A visible marker whose every side spans at least this many pixels ..."""
DETECTABLE_MAX_VIEW_ANGLE_DEG = 60.0
"""... seen at most this far off its normal, counts as detectable (a detector must find it)."""

FRAMES = {
    "world": "the simulator's world frame: x true north, y west, z up (NWU; not the pipeline's east-north-up "
             "map frame: E = -y, N = x); metres; "
             "origin at the site centre at nominal ground level",
    "machine": "x forward, y left, z up; metres; origin at the centre of the machine's footprint on the ground",
    "attitude": "R_world_machine = Rz(yaw) Ry(pitch) Rx(roll); angles in degrees; yaw about world z from north "
                "towards west",
    "camera": "OpenCV: x right, y down, z forward; R_world_cam maps camera vectors to world; centre in world",
    "pixels": "OpenCV: pixel centres at integer coordinates, (0, 0) = centre of the top-left pixel; the COLMAP "
              "params of each camera are given in COLMAP's convention (cx, cy + 0.5)",
    "azimuth": "compass bearing in degrees, clockwise from north (east = 90)",
    "ned_attitude": "MAVLink camera attitude: roll, pitch, yaw of the camera body (x = optical axis) in local NED; "
                    "pitch -90 looks straight down, yaw is the compass heading of the image top",
    "geodetic": "flat earth around the origin: lat = lat0 + deg(x / R), lon = lon0 - deg(y / (R cos lat0)), "
                "alt = alt0 + z, R = 6371000 m",
}


def _l(a) -> list:
    return np.asarray(a, float).tolist()


def marker_views(site: "Site", shot: Shot) -> list[dict]:
    """Markers whose four corners this photo shows: projections, apparent size, view angle, detectability.

    Listed: every corner in front of the camera and inside the image, the face turned towards the
    camera, nothing (the machine itself, the ground) in between. `plate_in_image`: the white plate
    around the tag is in the image too (without it a detector has no quiet zone). `detectable`: that,
    and big enough and seen square-on enough that any decent detector finds it.
    """
    intr: CameraIntrinsics = site.intrinsics
    pose = site.machine_pose
    faces = {f.name: f for f in site.faces}
    corners_m = site.marker_corners_machine()
    out = []
    c = np.asarray(shot.centre, float)
    o_m = pose.to_machine(c)
    ms = site.scenario.machine
    lo = np.array([-ms.length_m / 2, -ms.width_m / 2, 0.0])
    hi = np.array([ms.length_m / 2, ms.width_m / 2, ms.height_m])
    for m in site.markers:
        face = faces[m.face]
        cw = pose.to_world(corners_m[m.id])
        px, depth = intr.project(shot.rotation, c, cw)
        if (depth <= 0.05).any() or not intr.in_image(px).all():
            continue
        n_w = pose.rotation @ face.normal
        to_cam = c - cw.mean(axis=0)
        cos_view = float(n_w @ to_cam / np.linalg.norm(to_cam))
        if cos_view <= 0.02:
            continue
        # Occlusion: rays from the camera to each corner (t = 1 at the corner).
        d = cw - c
        t_g, hit_g, _, _ = intersect_terrain(site.terrain, c, d, tol_m=1e-7)
        if (hit_g & (t_g < 1 - 1e-4)).any():
            continue
        t_b, _, hit_b = intersect_box(o_m, (d @ pose.rotation), lo, hi)
        if (hit_b & (t_b < 1 - 1e-6)).any():
            continue
        grow = m.plate_m / m.size_m
        centre_m = corners_m[m.id].mean(axis=0)
        ppx, pdepth = intr.project(shot.rotation, c, pose.to_world(centre_m + (corners_m[m.id] - centre_m) * grow))
        plate_in = bool((pdepth > 0.05).all() and intr.in_image(ppx, margin=1.0).all())
        sides = np.linalg.norm(np.roll(px, -1, axis=0) - px, axis=1)
        view = math.degrees(math.acos(min(1.0, cos_view)))
        out.append({"id": m.id, "face": m.face, "corners_px": px.tolist(), "min_side_px": float(sides.min()),
                    "view_angle_deg": view, "plate_in_image": plate_in,
                    "detectable": bool(plate_in and sides.min() >= DETECTABLE_MIN_SIDE_PX
                                       and view <= DETECTABLE_MAX_VIEW_ANGLE_DEG)})
    return out


def camera_entry(site: "Site", shot: Shot) -> dict:
    r = np.asarray(shot.rotation, float)
    c = np.asarray(shot.centre, float)
    lat, lon, alt = shot.gps_geodetic
    roll, pitch, yaw = shot.reported_ned_deg
    return {
        "name": shot.name, "index": shot.index, "layer": shot.layer, "t_s": shot.t_s,
        "centre": _l(c), "R_world_cam": _l(r),
        "R_cam_world": _l(r.T), "t_cam_world": _l(-r.T @ c),
        "true_ned_deg": list(camera_ned_euler(r)),
        "reported": {"lat_deg": lat, "lon_deg": lon, "alt_amsl_m": alt, "rel_alt_m": shot.gps_rel_alt_m,
                     "world": _l(shot.gps_world), "gps_error_m": _l(np.asarray(shot.gps_world) - c),
                     "ned_deg": {"roll": roll, "pitch": pitch, "yaw": yaw}},
        "markers": marker_views(site, shot),
    }


def slope_region_truth(site: "Site") -> dict | None:
    region = site.scenario.slope_region
    if region is None:
        return None
    xs, ys = polygon_samples(region.polygon_m, 0.05)
    normal, slope, aspect = site.terrain.fit_plane(xs, ys)
    local = site.terrain.local_slope_deg(xs, ys)
    return {"polygon_m": [list(p) for p in region.polygon_m],
            "slope_deg": slope, "aspect_deg": aspect, "normal": _l(normal),
            "mean_local_slope_deg": float(local.mean()), "samples": int(xs.size),
            "method": "least-squares plane z = a x + b y + c through the terrain at 5 cm grid points inside the "
                      "polygon; slope = atan(|(a, b)|), aspect = compass bearing of -(a, b)"}


def build_truth(site: "Site") -> dict:
    sc = site.scenario
    pose = site.machine_pose
    cm = site.marker_corners_machine()
    cw = site.marker_corners_world()
    exp_roll, exp_pitch = site.imu_expected_gravity_attitude()
    imu = site.imu_settings()
    ex, ey = sc.terrain.extent_m
    nx = int(round(ex / TERRAIN_GRID_CELL_M)) + 1
    ny = int(round(ey / TERRAIN_GRID_CELL_M)) + 1
    return {
        "schema": TRUTH_SCHEMA,
        "schema_version": TRUTH_SCHEMA_VERSION,
        "scenario": {"name": sc.name, "description": sc.description, "seed": sc.seed, "source": sc.source,
                     "digest": sc.digest(), "parameters": sc.to_dict()},
        "frames": FRAMES,
        "north": {"true_north": "world +x", "east": "world -y",
                  "declination_deg": imu.declination_deg, "mag_disturbance_deg": imu.mag_disturbance_deg,
                  "note": "magnetic north is declination_deg east of true north (compass bearing); the machine's "
                          "compass reads a further mag_disturbance_deg; a yaw from the magnetometer is the true "
                          "yaw plus both"},
        "geodetic_origin": {"lat_deg": sc.origin.lat_deg, "lon_deg": sc.origin.lon_deg,
                            "alt_amsl_m": sc.origin.alt_amsl_m,
                            "plane": "WGS 84 azimuthal equidistant centred here (slopemap.core.geodesy)"},
        "terrain": {
            "function": site.terrain.describe(),
            "grid": {"file": TERRAIN_GRID_FILE, "x0_m": -ex / 2, "y0_m": -ey / 2, "cell_m": TERRAIN_GRID_CELL_M,
                     "shape": [nx, ny], "dtype": "float64",
                     "indexing": "height[i, j] is z at x = x0_m + i * cell_m, y = y0_m + j * cell_m"},
        },
        "machine": {
            "position": list(pose.position), "roll_deg": pose.roll_deg, "pitch_deg": pose.pitch_deg,
            "yaw_deg": pose.yaw_deg, "R_world_machine": _l(pose.rotation),
            "body": {"length_m": sc.machine.length_m, "width_m": sc.machine.width_m, "height_m": sc.machine.height_m,
                     "box_machine_frame": {"min": [-sc.machine.length_m / 2, -sc.machine.width_m / 2, 0.0],
                                           "max": [sc.machine.length_m / 2, sc.machine.width_m / 2,
                                                   sc.machine.height_m]}},
        },
        "imu": {
            "protocol": imu.protocol, "mounting_deg": list(imu.mounting_deg),
            "accel_noise_g": imu.accel_noise_g, "gyro_noise_dps": imu.gyro_noise_dps,
            "accel_bias_g": list(imu.accel_bias_g), "gyro_bias_dps": list(imu.gyro_bias_dps), "seed": imu.seed,
            "true_roll_deg": pose.roll_deg, "true_pitch_deg": pose.pitch_deg, "true_yaw_deg": pose.yaw_deg,
            "expected_gravity_roll_deg": exp_roll, "expected_gravity_pitch_deg": exp_pitch,
            "declination_deg": imu.declination_deg, "mag_disturbance_deg": imu.mag_disturbance_deg,
            "magnetic_yaw_deg": pose.yaw_deg + imu.declination_deg + imu.mag_disturbance_deg,
            "note": "expected_gravity_*: what a perfect stationary-gravity estimate reads with this bias (after the "
                    "mounting rotation); the difference to the truth is the IMU's own attitude error",
        },
        "markers": {
            "dictionary": "DICT_4X4_50", "size_m": sc.machine.marker_size_m,
            "corner_order": "printed tag's top-left, top-right, bottom-right, bottom-left (OpenCV)",
            "items": [{"id": m.id, "face": m.face, "rotation_deg": m.rotation_deg,
                       "corners_machine": _l(cm[m.id]), "corners_world": _l(cw[m.id])} for m in site.markers],
        },
        "intrinsics": {"true": site.intrinsics.to_json_dict(), "nominal": site.nominal_intrinsics.to_json_dict(),
                       "nominal_focal_error": sc.camera.nominal_focal_error},
        "flight": {"home": _l(site.flight.home), "duration_s": site.flight.path[-1].t_s,
                   "layers": list(site.flight.layer_summary),
                   "gps_sigma_m": list(sc.flight.gps_sigma_m), "attitude_jitter_deg": sc.flight.attitude_jitter_deg},
        "cameras": [camera_entry(site, s) for s in site.shots],
        "gauges": [{"name": g.name, "kind": g.kind, "from": _l(g.start), "to": _l(g.end), "distance_m": g.distance_m}
                   for g in site.gauges],
        "slope_region": slope_region_truth(site),
    }


def write_truth(site: "Site", out_dir: Path) -> tuple[Path, Path]:
    """``truth.json`` and the height grid; returns both paths."""
    out_dir = Path(out_dir)
    truth = build_truth(site)
    change = write_change_truth(site, out_dir)
    if change is not None:
        truth["change"] = change
    _, _, grid = site.terrain.height_grid(TERRAIN_GRID_CELL_M)
    assert list(grid.shape) == truth["terrain"]["grid"]["shape"]
    gpath = out_dir / TERRAIN_GRID_FILE
    np.save(gpath, grid.astype(np.float64))
    tpath = out_dir / "truth.json"
    tpath.write_text(json.dumps(truth, indent=1, allow_nan=False))
    return tpath, gpath


# -- the change between two flights of the same site ------------------------------------------------

CHANGE_GRID_FILE = "change_dod.npy"
CHANGE_CELL_M = 0.05
CHANGED_MIN_M = 0.10
"""A cell has changed when the true |Δh| is at least this (the smallest change the maps must detect)."""
MACHINE_MARGIN_M = 0.3
"""Footprint margin of the machine's box excluded from the compared area (its edges, shadows, rubble)."""
MIN_VIEWS = 2
"""A cell is covered by a flight when at least this many of its photos see it (stereo)."""

CHANGE_FRAME = ("the BEFORE flight's map frame {W} with true north: x east, y north, z up, metres, origin at the "
                "before machine's {R} origin (footprint centre on the ground); from the simulator's world: "
                "E = -(y - y_R), N = x - x_R, U = z - z_R. A map whose north is off true north differs by a "
                "turn about z through {R}'s origin (evaluate_change corrects for the before map's yaw_map_deg)")


def _w_grid(before: "Site", cell_m: float) -> dict:
    """The truth raster in the before {W}: x_min (west edge), y_max (north edge), row 0 north, like `Dem`."""
    ex, ey = before.scenario.terrain.extent_m
    px, py, _ = before.machine_pose.position
    rows, cols = int(round(ex / cell_m)), int(round(ey / cell_m))
    x_min, y_max = py - ey / 2, ex / 2 - px
    e = x_min + (np.arange(cols) + 0.5) * cell_m
    n = y_max - (np.arange(rows) + 0.5) * cell_m
    gn, ge = np.meshgrid(n, e, indexing="ij")
    return {"x_min": x_min, "y_max": y_max, "cell_m": cell_m, "shape": [rows, cols],
            "world_x": gn + px, "world_y": py - ge, "e": ge, "n": gn}


def _views(site: "Site", x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """How many of the site's photos see each ground point (in front, inside the image; no occlusion test)."""
    pts = np.stack([x.ravel(), y.ravel(), site.terrain.height(x.ravel(), y.ravel())], axis=1)
    count = np.zeros(pts.shape[0], np.int32)
    for s in site.shots:
        px, depth = site.intrinsics.project(s.rotation, s.centre, pts)
        count += (depth > 0.1) & site.intrinsics.in_image(px)
    return count.reshape(x.shape)


def _footprint(site: "Site", x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Ground points under the machine's box (plus `MACHINE_MARGIN_M`): not terrain in either map."""
    ms = site.scenario.machine
    p = np.stack([x, y, site.terrain.height(x, y)], axis=-1)
    q = site.machine_pose.to_machine(p.reshape(-1, 3)).reshape(p.shape)
    return ((np.abs(q[..., 0]) <= ms.length_m / 2 + MACHINE_MARGIN_M)
            & (np.abs(q[..., 1]) <= ms.width_m / 2 + MACHINE_MARGIN_M))


def _changed_features(before: "Site", after: "Site") -> list[tuple[str, object]]:
    """Pits and mounds in one terrain and not the other: ("pit dug" | "mound added" | ... , feature)."""
    b, a = before.scenario.terrain, after.scenario.terrain
    out = []
    for kind, old, new in (("pit", b.pits, a.pits), ("mound", b.mounds, a.mounds)):
        out += [(f"{kind} added" if kind == "mound" else "pit dug", f) for f in new if f not in old]
        out += [(f"{kind} removed" if kind == "mound" else "pit filled", f) for f in old if f not in new]
    return out


def feature_volume_m3(feature) -> float:
    """Exact volume of a pit's hollow or a mound's heap (the terrain's own profiles, integrated in r)."""
    if hasattr(feature, "height_m"):
        return math.pi * feature.radius_m ** 2 * feature.height_m / 3.0  # ∫ H (1 − r²/R²)² 2πr dr
    r = np.linspace(0.0, feature.radius_m, 20001)
    u = np.clip((feature.radius_m - r) / feature.wall_m, 0.0, 1.0)
    f = feature.depth_m * u * u * (3 - 2 * u) * 2 * math.pi * r
    return float(np.sum((f[1:] + f[:-1]) / 2 * np.diff(r)))


def _region(what: str, feature, dh: np.ndarray, grid: dict, compared: np.ndarray) -> dict:
    """One changed feature's truth, integrated over its disc on the grid (features do not overlap)."""
    cx, cy = feature.centre_m
    disc = (grid["world_x"] - cx) ** 2 + (grid["world_y"] - cy) ** 2 <= (feature.radius_m + grid["cell_m"]) ** 2
    a = grid["cell_m"] ** 2
    v = float(dh[disc].sum() * a)
    w = np.abs(dh) * disc
    sw = float(w.sum())
    centre = [float((w * grid["e"]).sum() / sw), float((w * grid["n"]).sum() / sw)] if sw > 0 else None
    signed = feature_volume_m3(feature) * (-1.0 if what in ("pit dug", "mound removed") else 1.0)
    return {"kind": "cut" if v < 0 else "fill", "feature": what, "volume_m3": abs(v), "net_m3": v,
            "analytic_volume_m3": signed, "area_m2": float((disc & (np.abs(dh) >= CHANGED_MIN_M)).sum() * a),
            "centre_m": centre, "radius_m": feature.radius_m,
            "covered_fraction": float((disc & compared).sum() / max(1, disc.sum()))}


def _machine_motion(before: "Site", after: "Site") -> dict:
    """The machine's shift (in the before {W}) and turn about the vertical between the flights."""
    to_enu = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])  # world NWU → ENU
    p0, p1 = np.asarray(before.machine_pose.position), np.asarray(after.machine_pose.position)
    r0, r1 = before.machine_pose.rotation, after.machine_pose.rotation
    f0, f1 = r0[:, 0], r1[:, 0]
    turn = math.degrees(math.atan2(f1[1], f1[0]) - math.atan2(f0[1], f0[0]))
    tilt = math.degrees(math.acos(max(-1.0, min(1.0, float(r0[:, 2] @ r1[:, 2])))))
    m_after = np.eye(4)
    m_after[:3, :3] = to_enu @ r1
    m_after[:3, 3] = to_enu @ (p1 - p0)
    shift = to_enu @ (p1 - p0)
    return {"machine_shift_m": _l(shift), "machine_shift_horizontal_m": float(np.hypot(shift[0], shift[1])),
            "machine_turn_deg": (turn + 180.0) % 360.0 - 180.0, "machine_tilt_change_deg": tilt,
            "machine_moved": bool(np.linalg.norm(shift) > 0.05 or abs(turn) > 0.5),
            "after_machine_in_before_w": _l(m_after), "before_machine_yaw_deg": before.machine_pose.yaw_deg,
            "note": "turn: counter-clockwise seen from above, of the machine's forward axis projected on the level"}


def change_truth_grid(before: "Site", after: "Site", cell_m: float = CHANGE_CELL_M) -> tuple[dict, np.ndarray]:
    """(`change_truth`'s dict, the true DoD raster in the before {W}: NaN outside the compared area)."""
    grid = _w_grid(before, cell_m)
    x, y = grid["world_x"], grid["world_y"]
    dh = after.terrain.height(x, y) - before.terrain.height(x, y)
    machine = _footprint(before, x, y) | _footprint(after, x, y)
    covered = (_views(before, x, y) >= MIN_VIEWS) & (_views(after, x, y) >= MIN_VIEWS)
    compared = covered & ~machine
    a = cell_m ** 2
    d = np.where(compared, dh, 0.0)
    changed = compared & (np.abs(dh) >= CHANGED_MIN_M)
    out = {
        "before": before.scenario.name, "before_digest": before.scenario.digest(), "after": after.scenario.name,
        "frame": CHANGE_FRAME, "cell_m": cell_m,
        "grid": {"file": CHANGE_GRID_FILE, "x_min": grid["x_min"], "y_max": grid["y_max"], "cell_m": cell_m,
                 "shape": grid["shape"], "dtype": "float32",
                 "indexing": "dod[i, j] is after - before height at x = x_min + (j + 0.5) cell, y = y_max - "
                             "(i + 0.5) cell in {W}; NaN outside the compared area"},
        "compared_area": f"ground seen by at least {MIN_VIEWS} photos of each flight (true cameras, no occlusion "
                         f"test), less the machine's footprint in either flight (its box plus {MACHINE_MARGIN_M} m: "
                         "the box is not terrain, so neither its appearance nor its removal is change)",
        "compared_area_m2": float(compared.sum() * a), "machine_excluded_m2": float(machine.sum() * a),
        "cut_m3": float(-np.minimum(d, 0.0).sum() * a) + 0.0, "fill_m3": float(np.maximum(d, 0.0).sum() * a),
        "net_m3": float(d.sum() * a),
        "volumes": "cut and fill are positive; net = fill - cut; exact heights integrated on the grid over the "
                   "compared area (all of dh, the part under the detection threshold included)",
        "changed_mask_rule": f"|dh| >= {CHANGED_MIN_M:.2f} m", "changed_min_m": CHANGED_MIN_M,
        "changed_area_m2": float(changed.sum() * a),
        "unchanged_area_m2": float((compared & (np.abs(dh) < CHANGED_MIN_M)).sum() * a),
        "regions": [_region(w, f, dh, grid, compared) for w, f in _changed_features(before, after)],
        **_machine_motion(before, after),
    }
    return out, np.where(compared, dh, np.nan).astype(np.float32)


def change_truth(before: "Site", after: "Site", cell_m: float = CHANGE_CELL_M) -> dict:
    """The true change from `before` to `after` (two flights of one site), in the before flight's {W}.

    Cut, fill and net volumes, each changed pit or mound (volume integrated on the grid and its exact
    analytic volume, area over the detection threshold, |dh|-weighted centre), the changed-area rule
    and its area, the compared area, and the machine's shift and turn. See `CHANGE_FRAME`.
    """
    return change_truth_grid(before, after, cell_m)[0]


def write_change_truth(site: "Site", out_dir: Path) -> dict | None:
    """An "after" site's change block for truth.json, and its DoD raster beside it; None for a plain site."""
    before = site.before_site()
    if before is None:
        return None
    block, dod = change_truth_grid(before, site)
    np.save(Path(out_dir) / CHANGE_GRID_FILE, dod)
    return block
