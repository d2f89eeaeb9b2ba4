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
    _, _, grid = site.terrain.height_grid(TERRAIN_GRID_CELL_M)
    assert list(grid.shape) == truth["terrain"]["grid"]["shape"]
    gpath = out_dir / TERRAIN_GRID_FILE
    np.save(gpath, grid.astype(np.float64))
    tpath = out_dir / "truth.json"
    tpath.write_text(json.dumps(truth, indent=1, allow_nan=False))
    return tpath, gpath
