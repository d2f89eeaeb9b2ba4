"""Frames and rotations of the simulated site: pure functions, no state.

The simulator's world frame: x north, y west, z up (metres; NWU), origin at the site centre at nominal ground
level. It is not the pipeline's {W} (east-north-up): east = −y, north = x.
Machine {R}: x forward, y left, z up, origin at the centre of its footprint on the ground;
``R_world_machine = Rz(yaw) Ry(pitch) Rx(roll)`` (`slopemap.core.rotations.euler_to_matrix`).
Camera: OpenCV (x right, y down, z forward). MAVLink reports camera attitude in local NED as
roll/pitch/yaw of a body whose x axis is the optical axis (pitch −90° looks straight down, yaw is the
compass heading), see `slopemap.drivers.sim.uav.PlannedCapture`.
Geodetic: the WGS 84 ellipsoid's local plane around the scenario's origin (`slopemap.core.geodesy`, the
same definition the pipeline uses for the photos' GPS): east = −y, north = x, ``alt = alt0 + z``.
"""

from __future__ import annotations

import math

import numpy as np

from slopemap.core import geodesy
from slopemap.core.rotations import euler_to_matrix, matrix_to_euler

from .scenario import GeoOrigin

R_WORLD_NED = np.diag([1.0, -1.0, -1.0])
"""NED vectors → world vectors (north stays, east = −west, down = −up)."""

R_BODY_CV = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
"""OpenCV camera axes → MAVLink camera body axes (body x = optical axis, y right, z down)."""


def world_to_geodetic(x: float, y: float, z: float, origin: GeoOrigin) -> tuple[float, float, float]:
    """(lat°, lon°, alt AMSL m) of a point of the simulator's world frame."""
    lat, lon = geodesy.geodetic_from_enu(-y, x, origin.lat_deg, origin.lon_deg)
    return lat, lon, origin.alt_amsl_m + z


def geodetic_to_world(lat_deg: float, lon_deg: float, alt_amsl_m: float, origin: GeoOrigin) -> tuple[float, float, float]:
    """Inverse of `world_to_geodetic`."""
    east, north = geodesy.enu_from_geodetic([lat_deg], [lon_deg], origin.lat_deg, origin.lon_deg)[0]
    return float(north), float(-east), alt_amsl_m - origin.alt_amsl_m


def compass_to_world_xy(azimuth_deg: float) -> np.ndarray:
    """Unit world (x, y) vector of a compass bearing (0 north, 90 east = −y)."""
    a = math.radians(azimuth_deg)
    return np.array([math.cos(a), -math.sin(a)])


def world_xy_to_compass(v) -> float:
    """Compass bearing (0..360) of a world (x, y) direction."""
    return math.degrees(math.atan2(-float(v[1]), float(v[0]))) % 360.0


def ned_euler_to_matrix(roll_deg: float, pitch_deg: float, yaw_deg: float) -> np.ndarray:
    """Body → NED rotation of the aerospace ZYX angles (yaw = compass heading)."""
    return euler_to_matrix(roll_deg, pitch_deg, yaw_deg)


def camera_rotation(roll_deg: float, pitch_deg: float, yaw_deg: float) -> np.ndarray:
    """``R_world_cam`` (OpenCV camera → world) of a camera whose MAVLink NED attitude is given."""
    return R_WORLD_NED @ ned_euler_to_matrix(roll_deg, pitch_deg, yaw_deg) @ R_BODY_CV


def camera_ned_euler(r_world_cam: np.ndarray) -> tuple[float, float, float]:
    """Inverse of `camera_rotation`: the NED roll, pitch, yaw (degrees) MAVLink would report."""
    r_ned_body = R_WORLD_NED.T @ np.asarray(r_world_cam) @ R_BODY_CV.T
    return matrix_to_euler(r_ned_body)


def look_at_ned(centre, target) -> tuple[float, float]:
    """NED (pitch°, yaw°) that point a camera's optical axis from `centre` at `target` (world points)."""
    d = np.asarray(target, float) - np.asarray(centre, float)
    yaw = world_xy_to_compass(d[:2])
    pitch = math.degrees(math.atan2(d[2], math.hypot(d[0], d[1])))
    return pitch, yaw


def attitude_on_surface(normal, yaw_deg: float) -> tuple[float, float]:
    """Roll and pitch (degrees) of a body with heading `yaw_deg` whose z axis is the surface `normal`.

    With ``R = Rz(γ) Ry(β) Rx(α)``, the body z axis in the world is ``Rz(γ) (cos α sin β, −sin α,
    cos α cos β)``; undoing the heading and solving gives α and β.
    """
    n = np.asarray(normal, float)
    n = n / np.linalg.norm(n)
    g = math.radians(yaw_deg)
    nx = math.cos(g) * n[0] + math.sin(g) * n[1]
    ny = -math.sin(g) * n[0] + math.cos(g) * n[1]
    nz = n[2]
    roll = -math.asin(max(-1.0, min(1.0, ny)))
    pitch = math.atan2(nx, nz)
    return math.degrees(roll), math.degrees(pitch)


def small_rotation(rng: np.random.Generator, sigma_deg: float) -> np.ndarray:
    """A random rotation whose axis-angle components are N(0, sigma) (degrees)."""
    w = np.radians(rng.normal(0.0, sigma_deg, 3))
    return rodrigues(w)


def rodrigues(w) -> np.ndarray:
    """Rotation matrix of the rotation vector `w` (radians)."""
    w = np.asarray(w, float)
    th = float(np.linalg.norm(w))
    if th < 1e-12:
        return np.eye(3)
    k = w / th
    kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + math.sin(th) * kx + (1 - math.cos(th)) * (kx @ kx)


def rotation_angle_deg(a: np.ndarray, b: np.ndarray) -> float:
    """Angle of the rotation taking `a` to `b`."""
    c = (np.trace(np.asarray(a).T @ np.asarray(b)) - 1.0) / 2.0
    return math.degrees(math.acos(max(-1.0, min(1.0, c))))
