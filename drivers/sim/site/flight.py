"""The survey flight: a timed path, the photos along it, and what the UAV reports about each photo.

Layers are lawnmower surveys at constant altitude with legs along world x (north/south), the
camera looking straight down and turning with the vehicle (image top = direction of flight).
Obliques are a ring of photos each looking at the machine, taken while hovering. Photo times are
exact points on the path, so the telemetry and the photo positions agree.

Truth and report differ as they do on a real drone: the true camera attitude is the nominal
(gimbal) one with a small random error, and the reported GPS position wanders around the true one
with a slowly varying error (first-order Gauss-Markov, as consumer GNSS does), horizontally and
vertically, the vertical error larger.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from .camera import CameraIntrinsics
from .frames import camera_rotation, look_at_ned, small_rotation, world_to_geodetic
from .machine import MachinePose
from .scenario import LayerSpec, Scenario
from .terrain import Terrain


@dataclass(frozen=True)
class PathPoint:
    """The vehicle at mission time `t_s` (world metres, NED compass yaw); linear in between."""

    t_s: float
    x: float
    y: float
    z: float
    yaw_deg: float


@dataclass(frozen=True, eq=False)
class Shot:
    """One photo: where the camera truly was and what the UAV says about it."""

    index: int
    name: str
    layer: str
    t_s: float
    centre: np.ndarray
    """True camera centre, world."""
    rotation: np.ndarray
    """True R_world_cam (OpenCV camera → world)."""
    reported_ned_deg: tuple[float, float, float]
    """Roll, pitch, yaw (NED, the camera body as MAVLink describes it) sent in CAMERA_IMAGE_CAPTURED."""
    gps_world: np.ndarray
    """Reported position, world (the true centre plus the GPS error)."""
    gps_geodetic: tuple[float, float, float]
    """Reported lat°, lon°, alt AMSL m."""
    gps_rel_alt_m: float
    """Reported height above home."""


@dataclass(frozen=True, eq=False)
class FlightPlan:
    path: tuple[PathPoint, ...]
    shots: tuple[Shot, ...]
    home: np.ndarray
    """Take-off point on the ground, world."""
    layer_summary: tuple[dict, ...] = field(default=())

    def shot(self, name: str) -> Shot:
        return next(s for s in self.shots if s.name == name)


class _PathBuilder:
    def __init__(self, start: np.ndarray, t0: float):
        self.points = [PathPoint(0.0, *map(float, start), 0.0)]
        if t0 > 0:
            self.points.append(PathPoint(t0, *map(float, start), 0.0))

    @property
    def last(self) -> PathPoint:
        return self.points[-1]

    @property
    def pos(self) -> np.ndarray:
        p = self.last
        return np.array([p.x, p.y, p.z])

    def go(self, target, speed: float, yaw: float | None = None) -> float:
        """Fly straight to `target`; returns the arrival time."""
        target = np.asarray(target, float)
        d = float(np.linalg.norm(target - self.pos))
        if d < 1e-9:
            return self.last.t_s
        t = self.last.t_s + max(d / speed, 0.2)
        self.points.append(PathPoint(t, *map(float, target), self.last.yaw_deg if yaw is None else yaw))
        return t

    def turn(self, yaw: float, rate_dps: float = 90.0) -> None:
        diff = abs((yaw - self.last.yaw_deg + 180.0) % 360.0 - 180.0)
        if diff < 1e-6:
            return
        p = self.last
        self.points.append(PathPoint(p.t_s + max(diff / rate_dps, 0.3), p.x, p.y, p.z, yaw % 360.0))

    def hold(self, seconds: float) -> None:
        if seconds > 0:
            p = self.last
            self.points.append(PathPoint(p.t_s + seconds, p.x, p.y, p.z, p.yaw_deg))


def footprint_m(intr: CameraIntrinsics, height_m: float) -> tuple[float, float]:
    """Ground footprint of a nadir photo (across track = image width, along track = image height)."""
    return height_m * intr.width / intr.fx, height_m * intr.height / intr.fy


def layer_grid(layer: LayerSpec, intr: CameraIntrinsics) -> tuple[int, int]:
    """(legs, photos per leg): as given, or from the overlaps over the area spanned by the photo centres."""
    if layer.legs is not None and layer.photos_per_leg is not None:
        return layer.legs, layer.photos_per_leg
    across, along = footprint_m(intr, layer.height_m)
    legs = 1 + math.ceil(layer.area_m[1] / max(across * (1 - layer.side_overlap), 1e-6) - 1e-9)
    per_leg = 1 + math.ceil(layer.area_m[0] / max(along * (1 - layer.forward_overlap), 1e-6) - 1e-9)
    return (legs if layer.area_m[1] > 0 else 1), (per_leg if layer.area_m[0] > 0 else 1)


def plan_flight(scenario: Scenario, terrain: Terrain, machine: MachinePose, intr: CameraIntrinsics) -> FlightPlan:
    """The whole flight, deterministic in the scenario's seed."""
    fs = scenario.flight
    rng = np.random.default_rng([scenario.seed, 0xF11647])
    home = terrain.point(*fs.home_m)
    pb = _PathBuilder(home, 1.0)
    planned: list[tuple[float, str, np.ndarray, float, float, float]] = []  # t, layer, centre, roll, pitch, yaw
    summary = []

    def up_to(z: float) -> None:
        p = pb.pos
        pb.go((p[0], p[1], z), fs.climb_rate_mps)

    for layer in fs.layers:
        legs, per_leg = layer_grid(layer, intr)
        cx, cy = layer.centre_m
        z = float(terrain.height(np.array([cx]), np.array([cy]))[0]) + layer.height_m
        ax, ay = layer.area_m
        ys = [cy] if legs == 1 else list(np.linspace(cy + ay / 2, cy - ay / 2, legs))
        xs = [cx] if per_leg == 1 else list(np.linspace(cx - ax / 2, cx + ax / 2, per_leg))
        spacing = ax / (per_leg - 1) if per_leg > 1 else 0.0
        summary.append({"name": layer.name, "height_m": layer.height_m, "altitude_z_m": z, "legs": legs,
                        "photos_per_leg": per_leg, "photo_spacing_m": spacing,
                        "leg_spacing_m": ay / (legs - 1) if legs > 1 else 0.0})
        for k, y in enumerate(ys):
            north = k % 2 == 0
            yaw = 0.0 if north else 180.0
            line = xs if north else xs[::-1]
            start = np.array([line[0], y, z])
            if k == 0:
                # Reach the layer: across at the current altitude (or climb first if lower), then vertically.
                if pb.pos[2] < z:
                    up_to(z)
                pb.go((start[0], start[1], pb.pos[2]), fs.transit_speed_mps)
                up_to(z)
            else:
                pb.go(start, layer.speed_mps)
            pb.turn(yaw)
            t0 = pb.last.t_s
            for x in line:
                t = t0 + abs(x - line[0]) / layer.speed_mps
                planned.append((t, layer.name, np.array([x, y, z]), 0.0, -90.0, yaw))
            pb.go((line[-1], y, z), layer.speed_mps, yaw)

    ob = fs.obliques
    if ob is not None:
        ocx, ocy = ob.centre_m if ob.centre_m is not None else machine.position[:2]
        ground = float(terrain.height(np.array([ocx]), np.array([ocy]))[0])
        target = np.array([ocx, ocy, ground + (scenario.machine.height_m / 2 if ob.centre_m is None else 0.0)])
        z = ground + ob.height_m
        for k in range(ob.count):
            az = math.radians(ob.start_azimuth_deg + 360.0 * k / ob.count)
            # Compass bearing az from the target: north = +x, east = −y.
            c = np.array([ocx + ob.radius_m * math.cos(az), ocy - ob.radius_m * math.sin(az), z])
            pitch, yaw = look_at_ned(c, target)
            pb.go((c[0], c[1], pb.pos[2]), fs.transit_speed_mps)
            up_to(z)
            pb.turn(yaw)
            planned.append((pb.last.t_s + fs.hover_s / 2, "oblique", c, 0.0, pitch, yaw))
            pb.hold(fs.hover_s)
        summary.append({"name": "oblique", "count": ob.count, "height_m": ob.height_m, "radius_m": ob.radius_m,
                        "target": target.tolist()})

    pb.go((home[0], home[1], pb.pos[2]), fs.transit_speed_mps)
    pb.turn(0.0)
    pb.go(home, fs.climb_rate_mps)

    planned.sort(key=lambda p: p[0])
    gps_err = _gauss_markov(rng, [p[0] for p in planned], fs.gps_sigma_m, fs.gps_correlation_s)
    shots = []
    for i, ((t, layer, c, roll, pitch, yaw), err) in enumerate(zip(planned, gps_err)):
        r_nominal = camera_rotation(roll, pitch, yaw)
        r_true = r_nominal @ small_rotation(rng, fs.attitude_jitter_deg) if fs.attitude_jitter_deg > 0 else r_nominal
        gps = c + err
        lat, lon, alt = world_to_geodetic(*gps, scenario.origin)
        shots.append(Shot(i, f"IMG_{i + 1:04d}.JPG", layer, float(t), c, r_true, (roll, pitch, yaw), gps,
                          (lat, lon, alt), float(gps[2] - home[2])))
    return FlightPlan(tuple(pb.points), tuple(shots), home, tuple(summary))


def _gauss_markov(rng: np.random.Generator, times, sigma: tuple[float, float], tau_s: float) -> list[np.ndarray]:
    """Errors (x, y, z) at the given times: stationary std `sigma` (horizontal, vertical), correlation `tau_s`."""
    s = np.array([sigma[0], sigma[0], sigma[1]])
    out = []
    e = rng.normal(0.0, 1.0, 3) * s
    prev = None
    for t in times:
        if prev is not None:
            phi = math.exp(-(t - prev) / tau_s) if tau_s > 0 else 0.0
            e = phi * e + math.sqrt(max(0.0, 1 - phi * phi)) * rng.normal(0.0, 1.0, 3) * s
        out.append(e.copy())
        prev = t
    return out
