"""Scenario files: one small TOML file describes a whole simulated site, parsed into frozen dataclasses.

A scenario is the only input of the simulated site: terrain, texture, machine and markers, IMU,
camera, flight and render settings, the gauges of the ground truth. Everything downstream is a pure,
seeded function of it, so the scenario's digest identifies a rendered flight (the render cache keys
on it). Parsing collects every problem instead of stopping at the first, and each problem names its
dotted key (``flight.layers[1].height_m: expected a number, got string '20'``): the person fixing a
scenario wants the whole list at once, as with the daemon's config.

Conventions (binding for the pipeline and the truth): world x north, y west, z up, metres, origin at
the site centre at nominal ground level. Azimuths called ``*_azimuth_deg`` are compass bearings
(clockwise from north, east = 90); yaw angles called ``yaw_deg`` are world rotations about z up
(counter-clockwise from north towards west), as ``R = Rz(yaw) Ry(pitch) Rx(roll)`` uses them.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import os
import tomllib
from dataclasses import dataclass
from importlib.resources.abc import Traversable
from pathlib import Path
from typing import Any, Iterable, Sequence

from slopemap.core.errors import SlopemapError
from slopemap.fixtures import scenarios as builtin_scenarios

Vec2 = tuple[float, float]
Vec3 = tuple[float, float, float]

SCENARIO_DIR_ENV = "SLOPEMAP_SCENARIOS"
"""Environment variable naming an extra folder of scenario files (searched before the built-in ones)."""

ARUCO_DICTIONARY = "DICT_4X4_50"
ARUCO_DICTIONARY_SIZE = 50
IMU_PROTOCOLS = ("rt-usb", "rt-bt", "rt-ascii", "witmotion", "vectornav")
GAUGE_KINDS = ("road_width", "pit_size", "machine_distance", "points")


class ScenarioError(SlopemapError):
    """A scenario that cannot be used; `problems` lists each one as ``key: what is wrong``."""

    def __init__(self, source: str, problems: Sequence[str]):
        self.source = source
        self.problems = list(problems)
        super().__init__(f"{source}: {len(self.problems)} problem(s):\n"
                         + "\n".join(f"  {p}" for p in self.problems))


# -- the typed scenario ----------------------------------------------------------------------------

@dataclass(frozen=True)
class GeoOrigin:
    """Where the world origin is on the Earth; world ↔ geodetic uses a flat earth around it."""

    lat_deg: float = 35.6812
    lon_deg: float = 139.7671
    alt_amsl_m: float = 40.0


@dataclass(frozen=True)
class Pit:
    """A shallow excavation: flat bottom `depth_m` down, walls `wall_m` wide ending at `radius_m`."""

    centre_m: Vec2
    radius_m: float
    depth_m: float
    wall_m: float


@dataclass(frozen=True)
class Mound:
    """A heap of soil: height ``height_m * (1 - (r/R)^2)^2`` (steepest about 1.5 h/R, like a real heap)."""

    centre_m: Vec2
    radius_m: float
    height_m: float


@dataclass(frozen=True)
class Road:
    """A straight road cut into the slope: level across, following the slope along its line."""

    through_m: Vec2
    azimuth_deg: float
    width_m: float
    cut_m: float
    shoulder_m: float


@dataclass(frozen=True)
class TerrainSpec:
    extent_m: Vec2 = (70.0, 70.0)
    """Size of the site along x (north) and y (west), centred on the origin."""
    slope_deg: float = 7.0
    downhill_azimuth_deg: float = 210.0
    """Compass bearing water runs towards on the base plane."""
    undulation_m: float = 0.0
    """Total amplitude of gentle long waves (wavelengths 10–40 m) on top of the plane."""
    undulation_waves: int = 5
    pits: tuple[Pit, ...] = ()
    mounds: tuple[Mound, ...] = ()
    road: Road | None = None


@dataclass(frozen=True)
class TextureSpec:
    texel_m: float = 0.02
    """Ground texture resolution over the whole site (about the GSD at 20 m with 1600 px)."""
    margin_m: float = 12.0
    """Texture beyond the site's edge, for photos that look past it."""
    detail_centre_m: Vec2 | None = None
    """Centre of the high-resolution patch; None: under the machine."""
    detail_size_m: float = 20.0
    detail_texel_m: float = 0.005
    stone_density_per_m2: float = 2.0
    grass_cover: float = 0.25
    """Fraction of the soil grown over by patchy grass (0–1)."""


@dataclass(frozen=True)
class MachineSpec:
    position_m: Vec2 = (3.0, -2.0)
    """x, y of the footprint centre; z and the tilt follow the terrain."""
    yaw_deg: float = 30.0
    length_m: float = 3.4
    width_m: float = 2.6
    height_m: float = 1.6
    marker_size_m: float = 0.5
    """Side of the black square of each tag (what ArUco detects), not of the white plate."""
    marker_spacing_m: Vec2 = (2.0, 1.5)
    """Centre-to-centre distances of the top rectangle along machine x (forward) and y (left)."""
    marker_offset_m: Vec2 = (0.0, 0.0)
    """Centre of the top rectangle relative to the top face's centre."""
    marker_ids: tuple[int, int, int, int] = (0, 1, 2, 3)
    """Front-left, front-right, rear-right, rear-left."""
    marker_rotations_deg: tuple[int, int, int, int] = (0, 0, 0, 0)
    """Quarter turns of each printed tag on its plate (0 = the tag's top points forward)."""
    side_markers: bool = False
    side_marker_ids: tuple[int, int, int, int] = (4, 5, 6, 7)
    """Front, left, back, right faces."""
    quiet_zone_cells: float = 1.0
    """White border of each plate, in tag cells (a 4x4 tag is 6 cells wide with its black border)."""


@dataclass(frozen=True)
class ImuSpec:
    """The machine's IMU: the RT unit's noise by default, plus a configurable bias and mounting."""

    protocol: str = "rt-usb"
    accel_noise_g: float = 0.003
    gyro_noise_dps: float = 0.05
    mag_noise_ut: float = 0.3
    accel_bias_g: Vec3 = (0.0, 0.0, 0.0)
    gyro_bias_dps: Vec3 = (0.0, 0.0, 0.0)
    mounting_deg: Vec3 = (0.0, 0.0, 0.0)
    """Roll, pitch, yaw of the IMU in the machine frame (the daemon's imu.mounting_rotation_deg)."""
    declination_deg: float = 0.0
    """Magnetic declination at the site (east positive); world x stays true north."""
    mag_disturbance_deg: float = 0.0
    """The machine's own magnetic disturbance of the compass heading (east positive), degrees."""


@dataclass(frozen=True)
class CameraSpec:
    image_size: tuple[int, int] = (1600, 1200)
    hfov_deg: float = 73.7
    """Horizontal field of view of the pinhole (before distortion); 73.7° is an 8.8 mm lens on 13.2 mm."""
    principal_offset_px: Vec2 = (0.0, 0.0)
    """Principal point minus the image centre, pixels."""
    distortion: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)
    """OpenCV k1, k2, p1, p2."""
    nominal_focal_error: float = 0.0
    """Relative error of the focal length handed to the pipeline (0.02: 2 % too long)."""
    nominal_distortion: str = "true"
    """"true": the pipeline is told the real distortion; "none": it is told there is none."""
    sensor_width_mm: float = 13.2
    """Only for CAMERA_INFORMATION's millimetre focal length."""


@dataclass(frozen=True)
class LayerSpec:
    """One lawnmower survey at constant altitude; legs run along world x (north/south)."""

    name: str
    height_m: float
    """Above the ground at the layer's centre (the layer is flown at constant altitude)."""
    centre_m: Vec2
    area_m: Vec2
    """Ground area the photos cover, along x and y."""
    legs: int | None
    photos_per_leg: int | None
    forward_overlap: float
    side_overlap: float
    speed_mps: float


@dataclass(frozen=True)
class ObliqueSpec:
    """A ring of photos around a point, each looking at it."""

    count: int
    height_m: float
    """Above the ground at the centre."""
    radius_m: float
    centre_m: Vec2 | None
    """None: the machine."""
    start_azimuth_deg: float = 0.0


@dataclass(frozen=True)
class FlightSpec:
    home_m: Vec2 = (-30.0, 30.0)
    layers: tuple[LayerSpec, ...] = ()
    obliques: ObliqueSpec | None = None
    gps_sigma_m: Vec2 = (1.0, 2.0)
    """Standard deviation of the GPS error, horizontal (each axis) and vertical."""
    gps_correlation_s: float = 60.0
    """GPS errors wander slowly (first-order Gauss-Markov), as consumer GNSS does."""
    attitude_jitter_deg: float = 0.5
    """Gimbal error: the true camera attitude differs from the reported one by about this much."""
    climb_rate_mps: float = 3.0
    transit_speed_mps: float = 5.0
    hover_s: float = 1.0
    """Pause at each oblique photo."""


@dataclass(frozen=True)
class RenderSpec:
    supersample: int = 2
    """Samples per pixel axis on the machine and its silhouette (1 or 2)."""
    jpeg_quality: int = 90
    noise_sigma: float = 1.5
    """Sensor noise, digital numbers (0–255)."""
    vignetting: float = 0.25
    """Brightness loss in the image corners (0–1)."""
    exposure_jitter: float = 0.03
    """Random gain per photo (auto-exposure), relative."""
    sun_azimuth_deg: float = 135.0
    sun_elevation_deg: float = 50.0
    ambient: float = 0.45


@dataclass(frozen=True)
class GaugeSpec:
    """A checked distance (the study's Table I): the endpoints are derived from the named feature."""

    kind: str
    name: str
    station_m: float = 0.0
    """road_width: where along the road, metres from its `through_m` point (positive towards its azimuth)."""
    pit: int = 0
    azimuth_deg: float = 0.0
    """pit_size: the compass bearing of the measured diameter."""
    from_m: Vec2 | None = None
    to_m: Vec2 | None = None
    """points: world x, y; machine_distance: x, y in the machine frame. Heights follow the terrain."""


@dataclass(frozen=True)
class SlopeRegionSpec:
    polygon_m: tuple[Vec2, ...]


@dataclass(frozen=True)
class Scenario:
    name: str
    description: str = ""
    seed: int = 0
    origin: GeoOrigin = GeoOrigin()
    terrain: TerrainSpec = TerrainSpec()
    texture: TextureSpec = TextureSpec()
    machine: MachineSpec = MachineSpec()
    imu: ImuSpec = ImuSpec()
    camera: CameraSpec = CameraSpec()
    flight: FlightSpec = FlightSpec()
    render: RenderSpec = RenderSpec()
    gauges: tuple[GaugeSpec, ...] = ()
    slope_region: SlopeRegionSpec | None = None
    before: str | None = None
    """An "after" scenario's "before" (the same site flown earlier); None for a plain scenario."""
    source: str = ""
    """Where it was read from (not part of the digest)."""

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d.pop("source")
        if d["before"] is None:
            d.pop("before")  # a plain scenario's digest (hence its truth) stays what it was
        return d

    def digest(self, *, exclude: Iterable[str] = ("name", "description")) -> str:
        """SHA-256 of the canonical JSON of everything except `exclude` (top-level keys)."""
        d = self.to_dict()
        for k in exclude:
            d.pop(k, None)
        return hashlib.sha256(canonical_json(d).encode()).hexdigest()


def canonical_json(obj: Any) -> str:
    """JSON with sorted keys and repr-exact floats: equal inputs give equal text, hence equal hashes."""
    return json.dumps(obj, sort_keys=True, separators=(",", ":"), allow_nan=False)


# -- reading ---------------------------------------------------------------------------------------

_REQUIRED = object()


def _type_name(v: Any) -> str:
    return {bool: "boolean", int: "integer", float: "number", str: "string", list: "array",
            dict: "table"}.get(type(v), type(v).__name__)


class _Table:
    """One TOML table being read: each `take_*` consumes a key; `finish` reports the keys left over.

    Problems are appended to a shared list rather than raised, so one pass reports them all; a
    failed read returns the default (or None) so parsing can go on.
    """

    def __init__(self, data: Any, path: str, problems: list[str]):
        self.path = path
        self.problems = problems
        if not isinstance(data, dict):
            self.problem(None, f"expected a table, got {_type_name(data)}")
            data = {}
        self.data = dict(data)
        self._seen: set[str] = set()

    def key(self, k: str | None) -> str:
        if k is None:
            return self.path or "(top level)"
        return f"{self.path}.{k}" if self.path else k

    def problem(self, k: str | None, msg: str) -> None:
        self.problems.append(f"{self.key(k)}: {msg}")

    def has(self, k: str) -> bool:
        return k in self.data

    def _get(self, k: str, default: Any) -> Any:
        self._seen.add(k)
        if k in self.data:
            return self.data[k]
        if default is _REQUIRED:
            self.problem(k, "missing (required)")
            return None
        return default

    def number(self, k: str, default: Any = _REQUIRED, *, lo: float | None = None, hi: float | None = None,
               lo_open: bool = False, hi_open: bool = False) -> float | None:
        v = self._get(k, default)
        if v is None or (v is default and k not in self.data):
            return v
        return self._check_number(k, v, lo, hi, lo_open, hi_open)

    def _check_number(self, k: str, v: Any, lo, hi, lo_open, hi_open) -> float | None:
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            self.problem(k, f"expected a number, got {_type_name(v)} {v!r}")
            return None
        v = float(v)
        if not math.isfinite(v):
            self.problem(k, f"must be finite, got {v}")
            return None
        if lo is not None and (v < lo or (lo_open and v == lo)):
            self.problem(k, f"must be {'>' if lo_open else '>='} {lo:g}, got {v:g}")
            return None
        if hi is not None and (v > hi or (hi_open and v == hi)):
            self.problem(k, f"must be {'<' if hi_open else '<='} {hi:g}, got {v:g}")
            return None
        return v

    def integer(self, k: str, default: Any = _REQUIRED, *, lo: int | None = None, hi: int | None = None) -> int | None:
        v = self._get(k, default)
        if v is None or (v is default and k not in self.data):
            return v
        if isinstance(v, bool) or not isinstance(v, int):
            self.problem(k, f"expected an integer, got {_type_name(v)} {v!r}")
            return None
        if (lo is not None and v < lo) or (hi is not None and v > hi):
            rng = f"between {lo} and {hi}" if lo is not None and hi is not None else (
                f">= {lo}" if lo is not None else f"<= {hi}")
            self.problem(k, f"must be {rng}, got {v}")
            return None
        return v

    def string(self, k: str, default: Any = _REQUIRED, *, choices: Sequence[str] | None = None) -> str | None:
        v = self._get(k, default)
        if v is None or (v is default and k not in self.data):
            return v
        if not isinstance(v, str):
            self.problem(k, f"expected a string, got {_type_name(v)} {v!r}")
            return None
        if choices is not None and v not in choices:
            self.problem(k, f"expected one of {', '.join(map(repr, choices))}, got {v!r}")
            return None
        return v

    def boolean(self, k: str, default: Any = _REQUIRED) -> bool | None:
        v = self._get(k, default)
        if v is None or (v is default and k not in self.data):
            return v
        if not isinstance(v, bool):
            self.problem(k, f"expected true or false, got {_type_name(v)} {v!r}")
            return None
        return v

    def vector(self, k: str, n: int, default: Any = _REQUIRED, *, lo: float | None = None,
               hi: float | None = None, lo_open: bool = False, integer: bool = False) -> tuple | None:
        v = self._get(k, default)
        if v is None or (v is default and k not in self.data):
            return v
        what = "integers" if integer else "numbers"
        if not isinstance(v, list) or len(v) != n:
            self.problem(k, f"expected an array of {n} {what}, got {_type_name(v)} {v!r}")
            return None
        out = []
        for i, x in enumerate(v):
            if integer:
                if isinstance(x, bool) or not isinstance(x, int):
                    self.problem(f"{k}[{i}]", f"expected an integer, got {_type_name(x)} {x!r}")
                    return None
                out.append(x)
                continue
            y = self._check_number(f"{k}[{i}]", x, lo, hi, lo_open, False)
            if y is None:
                return None
            out.append(y)
        return tuple(out)

    def points(self, k: str, default: Any = _REQUIRED, *, min_count: int = 1) -> tuple[Vec2, ...] | None:
        v = self._get(k, default)
        if v is None or (v is default and k not in self.data):
            return v
        if not isinstance(v, list) or len(v) < min_count:
            self.problem(k, f"expected an array of at least {min_count} [x, y] points, got {_type_name(v)} {v!r}")
            return None
        out = []
        for i, p in enumerate(v):
            if (not isinstance(p, list) or len(p) != 2
                    or any(isinstance(c, bool) or not isinstance(c, (int, float)) for c in p)):
                self.problem(f"{k}[{i}]", f"expected [x, y] (two numbers), got {p!r}")
                return None
            out.append((float(p[0]), float(p[1])))
        return tuple(out)

    def table(self, k: str) -> "_Table":
        v = self._get(k, {})
        return _Table(v, self.key(k), self.problems)

    def tables(self, k: str) -> list["_Table"]:
        v = self._get(k, [])
        if not isinstance(v, list) or any(not isinstance(x, dict) for x in v):
            self.problem(k, f"expected an array of tables ([[{self.key(k)}]]), got {_type_name(v)}")
            return []
        return [_Table(x, f"{self.key(k)}[{i}]", self.problems) for i, x in enumerate(v)]

    def finish(self) -> None:
        extra = sorted(set(self.data) - self._seen)
        for k in extra:
            known = ", ".join(sorted(self._seen)) or "none"
            self.problem(k, f"unknown key (known here: {known})")


def _or(v: Any, default: Any) -> Any:
    return default if v is None else v


def _parse_site(t: _Table) -> GeoOrigin:
    d = GeoOrigin()
    o = GeoOrigin(_or(t.number("lat_deg", d.lat_deg, lo=-85, hi=85), d.lat_deg),
                  _or(t.number("lon_deg", d.lon_deg, lo=-180, hi=180), d.lon_deg),
                  _or(t.number("alt_amsl_m", d.alt_amsl_m, lo=-500, hi=9000), d.alt_amsl_m))
    t.finish()
    return o


def _parse_terrain(t: _Table) -> TerrainSpec:
    d = TerrainSpec()
    extent = _or(t.vector("extent_m", 2, d.extent_m, lo=5.0, hi=1000.0), d.extent_m)
    pits = []
    for p in t.tables("pits"):
        centre = p.vector("centre_m", 2)
        radius = p.number("radius_m", lo=0.2, hi=50.0)
        depth = p.number("depth_m", lo=0.0, hi=5.0, lo_open=True)
        wall = p.number("wall_m", None, lo=0.05)
        if radius is not None and wall is None:
            wall = min(0.8, radius / 2)
        if radius is not None and wall is not None and wall > radius:
            p.problem("wall_m", f"must not exceed radius_m ({radius:g}), got {wall:g}")
        p.finish()
        if None not in (centre, radius, depth, wall):
            pits.append(Pit(centre, radius, depth, wall))
    mounds = []
    for m in t.tables("mounds"):
        centre = m.vector("centre_m", 2)
        radius = m.number("radius_m", lo=0.2, hi=50.0)
        height = m.number("height_m", lo=0.0, hi=10.0, lo_open=True)
        if radius is not None and height is not None and height > 0.8 * radius:
            m.problem("height_m", f"too steep for a heap: must be <= 0.8 * radius_m ({0.8 * radius:g}), got {height:g}")
        m.finish()
        if None not in (centre, radius, height):
            mounds.append(Mound(centre, radius, height))
    road = None
    if t.has("road"):
        r = t.table("road")
        through = r.vector("through_m", 2)
        az = r.number("azimuth_deg", lo=-360, hi=360)
        width = r.number("width_m", lo=1.0, hi=30.0)
        cut = r.number("cut_m", 0.15, lo=0.0, hi=2.0)
        shoulder = r.number("shoulder_m", 0.6, lo=0.05, hi=10.0)
        r.finish()
        if None not in (through, az, width, cut, shoulder):
            road = Road(through, az, width, cut, shoulder)
    spec = TerrainSpec(
        extent_m=extent,
        slope_deg=_or(t.number("slope_deg", d.slope_deg, lo=0.0, hi=30.0), d.slope_deg),
        downhill_azimuth_deg=_or(t.number("downhill_azimuth_deg", d.downhill_azimuth_deg, lo=-360, hi=360),
                                 d.downhill_azimuth_deg),
        undulation_m=_or(t.number("undulation_m", d.undulation_m, lo=0.0, hi=2.0), d.undulation_m),
        undulation_waves=_or(t.integer("undulation_waves", d.undulation_waves, lo=1, hi=20), d.undulation_waves),
        pits=tuple(pits), mounds=tuple(mounds), road=road)
    t.finish()
    return spec


def _parse_texture(t: _Table) -> TextureSpec:
    d = TextureSpec()
    spec = TextureSpec(
        texel_m=_or(t.number("texel_m", d.texel_m, lo=0.005, hi=0.2), d.texel_m),
        margin_m=_or(t.number("margin_m", d.margin_m, lo=0.0, hi=200.0), d.margin_m),
        detail_centre_m=t.vector("detail_centre_m", 2, None),
        detail_size_m=_or(t.number("detail_size_m", d.detail_size_m, lo=0.0, hi=60.0), d.detail_size_m),
        detail_texel_m=_or(t.number("detail_texel_m", d.detail_texel_m, lo=0.002, hi=0.05), d.detail_texel_m),
        stone_density_per_m2=_or(t.number("stone_density_per_m2", d.stone_density_per_m2, lo=0.0, hi=50.0),
                                  d.stone_density_per_m2),
        grass_cover=_or(t.number("grass_cover", d.grass_cover, lo=0.0, hi=1.0), d.grass_cover))
    if spec.detail_texel_m > spec.texel_m:
        t.problem("detail_texel_m", f"must not exceed texel_m ({spec.texel_m:g}), got {spec.detail_texel_m:g}")
    t.finish()
    return spec


def _parse_machine(t: _Table) -> MachineSpec:
    d = MachineSpec()
    ids = _or(t.vector("marker_ids", 4, d.marker_ids, integer=True), d.marker_ids)
    side_ids = _or(t.vector("side_marker_ids", 4, d.side_marker_ids, integer=True), d.side_marker_ids)
    rots = _or(t.vector("marker_rotations_deg", 4, d.marker_rotations_deg, integer=True), d.marker_rotations_deg)
    for i, r in enumerate(rots):
        if r % 90 != 0:
            t.problem(f"marker_rotations_deg[{i}]", f"must be a multiple of 90, got {r}")
    spec = MachineSpec(
        position_m=_or(t.vector("position_m", 2, d.position_m), d.position_m),
        yaw_deg=_or(t.number("yaw_deg", d.yaw_deg, lo=-360, hi=360), d.yaw_deg),
        length_m=_or(t.number("length_m", d.length_m, lo=0.5, hi=20.0), d.length_m),
        width_m=_or(t.number("width_m", d.width_m, lo=0.5, hi=10.0), d.width_m),
        height_m=_or(t.number("height_m", d.height_m, lo=0.3, hi=6.0), d.height_m),
        marker_size_m=_or(t.number("marker_size_m", d.marker_size_m, lo=0.05, hi=2.0), d.marker_size_m),
        marker_spacing_m=_or(t.vector("marker_spacing_m", 2, d.marker_spacing_m, lo=0.0), d.marker_spacing_m),
        marker_offset_m=_or(t.vector("marker_offset_m", 2, d.marker_offset_m), d.marker_offset_m),
        marker_ids=tuple(ids), marker_rotations_deg=tuple(rots),
        side_markers=_or(t.boolean("side_markers", d.side_markers), d.side_markers),
        side_marker_ids=tuple(side_ids),
        quiet_zone_cells=_or(t.number("quiet_zone_cells", d.quiet_zone_cells, lo=0.5, hi=4.0), d.quiet_zone_cells))
    used = list(spec.marker_ids) + (list(spec.side_marker_ids) if spec.side_markers else [])
    for i in used:
        if not 0 <= i < ARUCO_DICTIONARY_SIZE:
            t.problem("marker_ids", f"ids must be in 0..{ARUCO_DICTIONARY_SIZE - 1} ({ARUCO_DICTIONARY}), got {i}")
    if len(set(used)) != len(used):
        t.problem("marker_ids", f"ids must be unique (side_marker_ids included), got {used}")
    plate = spec.marker_size_m * (6 + 2 * spec.quiet_zone_cells) / 6
    sx, sy = spec.marker_spacing_m
    ox, oy = spec.marker_offset_m
    if sx + plate + 2 * abs(ox) > spec.length_m or sy + plate + 2 * abs(oy) > spec.width_m:
        t.problem("marker_spacing_m", f"the marker plates ({plate:.3f} m) at spacing {sx:g} x {sy:g} m do not "
                                      f"fit on the {spec.length_m:g} x {spec.width_m:g} m top face")
    if spec.side_markers and (plate > spec.height_m or plate > spec.width_m):
        t.problem("side_markers", f"a {plate:.3f} m plate does not fit on the machine's sides "
                                  f"({spec.height_m:g} m high)")
    t.finish()
    return spec


def _parse_imu(t: _Table) -> ImuSpec:
    d = ImuSpec()
    spec = ImuSpec(
        protocol=_or(t.string("protocol", d.protocol, choices=IMU_PROTOCOLS), d.protocol),
        accel_noise_g=_or(t.number("accel_noise_g", d.accel_noise_g, lo=0.0, hi=0.5), d.accel_noise_g),
        gyro_noise_dps=_or(t.number("gyro_noise_dps", d.gyro_noise_dps, lo=0.0, hi=10.0), d.gyro_noise_dps),
        mag_noise_ut=_or(t.number("mag_noise_ut", d.mag_noise_ut, lo=0.0, hi=20.0), d.mag_noise_ut),
        accel_bias_g=_or(t.vector("accel_bias_g", 3, d.accel_bias_g, lo=-0.2, hi=0.2), d.accel_bias_g),
        gyro_bias_dps=_or(t.vector("gyro_bias_dps", 3, d.gyro_bias_dps, lo=-10, hi=10), d.gyro_bias_dps),
        mounting_deg=_or(t.vector("mounting_deg", 3, d.mounting_deg, lo=-360, hi=360), d.mounting_deg),
        declination_deg=_or(t.number("declination_deg", d.declination_deg, lo=-180, hi=180), d.declination_deg),
        mag_disturbance_deg=_or(t.number("mag_disturbance_deg", d.mag_disturbance_deg, lo=-180, hi=180),
                                d.mag_disturbance_deg))
    t.finish()
    return spec


def _parse_camera(t: _Table) -> CameraSpec:
    d = CameraSpec()
    size = _or(t.vector("image_size", 2, d.image_size, integer=True), d.image_size)
    if not (64 <= size[0] <= 8192 and 64 <= size[1] <= 8192):
        t.problem("image_size", f"width and height must be within 64..8192, got {list(size)}")
        size = d.image_size
    dist = _or(t.vector("distortion", 4, d.distortion, lo=-1.0, hi=1.0), d.distortion)
    spec = CameraSpec(
        image_size=tuple(size),
        hfov_deg=_or(t.number("hfov_deg", d.hfov_deg, lo=20.0, hi=120.0), d.hfov_deg),
        principal_offset_px=_or(t.vector("principal_offset_px", 2, d.principal_offset_px, lo=-200, hi=200),
                                d.principal_offset_px),
        distortion=tuple(dist),
        nominal_focal_error=_or(t.number("nominal_focal_error", d.nominal_focal_error, lo=-0.2, hi=0.2),
                                d.nominal_focal_error),
        nominal_distortion=_or(t.string("nominal_distortion", d.nominal_distortion, choices=("true", "none")),
                               d.nominal_distortion),
        sensor_width_mm=_or(t.number("sensor_width_mm", d.sensor_width_mm, lo=1.0, hi=100.0), d.sensor_width_mm))
    # The lens must map radius monotonically over the whole image, or rays cannot be undistorted.
    k1, k2 = spec.distortion[0], spec.distortion[1]
    w, h = spec.image_size
    half = math.tan(math.radians(spec.hfov_deg) / 2)
    r2 = (half * 1.3) ** 2 * (1 + (h / w) ** 2)
    if 1 + 3 * k1 * r2 + 5 * k2 * r2 * r2 <= 0.1:
        t.problem("distortion", "radial distortion folds over within the image (1 + 3 k1 r² + 5 k2 r⁴ <= 0)")
    t.finish()
    return spec


def _parse_layer(t: _Table, i: int, machine_xy: Vec2) -> LayerSpec | None:
    name = _or(t.string("name", f"layer{i + 1}"), f"layer{i + 1}")
    height = t.number("height_m", lo=1.0, hi=200.0)
    centre = _or(t.vector("centre_m", 2, None), machine_xy)
    area = t.vector("area_m", 2, lo=0.0)
    legs = t.integer("legs", None, lo=1, hi=100)
    per_leg = t.integer("photos_per_leg", None, lo=1, hi=500)
    fo = _or(t.number("forward_overlap", 0.8, lo=0.0, hi=0.95), 0.8)
    so = _or(t.number("side_overlap", 0.65, lo=0.0, hi=0.95), 0.65)
    speed = _or(t.number("speed_mps", 3.0, lo=0.2, hi=20.0, lo_open=True), 3.0)
    if (legs is None) != (per_leg is None):
        t.problem("legs" if legs is None else "photos_per_leg",
                  "give both legs and photos_per_leg, or neither (then they follow from the overlaps)")
    t.finish()
    if height is None or area is None:
        return None
    return LayerSpec(name, height, tuple(centre), area, legs, per_leg, fo, so, speed)


def _parse_flight(t: _Table, machine_xy: Vec2) -> FlightSpec:
    d = FlightSpec()
    layers = [_parse_layer(lt, i, machine_xy) for i, lt in enumerate(t.tables("layers"))]
    if not t.has("layers"):
        t.problem("layers", "missing (required): at least one [[flight.layers]]")
    names = [layer.name for layer in layers if layer is not None]
    if len(set(names)) != len(names):
        t.problem("layers", f"layer names must be unique, got {names}")
    obliques = None
    if t.has("obliques"):
        o = t.table("obliques")
        count = o.integer("count", lo=1, hi=64)
        height = o.number("height_m", lo=1.0, hi=100.0)
        radius = o.number("radius_m", lo=1.0, hi=200.0)
        centre = o.vector("centre_m", 2, None)
        start = _or(o.number("start_azimuth_deg", 0.0, lo=-360, hi=360), 0.0)
        o.finish()
        if None not in (count, height, radius):
            obliques = ObliqueSpec(count, height, radius, centre, start)
    spec = FlightSpec(
        home_m=_or(t.vector("home_m", 2, d.home_m), d.home_m),
        layers=tuple(layer for layer in layers if layer is not None),
        obliques=obliques,
        gps_sigma_m=_or(t.vector("gps_sigma_m", 2, d.gps_sigma_m, lo=0.0, hi=50.0), d.gps_sigma_m),
        gps_correlation_s=_or(t.number("gps_correlation_s", d.gps_correlation_s, lo=0.0, hi=3600.0),
                              d.gps_correlation_s),
        attitude_jitter_deg=_or(t.number("attitude_jitter_deg", d.attitude_jitter_deg, lo=0.0, hi=10.0),
                                d.attitude_jitter_deg),
        climb_rate_mps=_or(t.number("climb_rate_mps", d.climb_rate_mps, lo=0.2, hi=20.0), d.climb_rate_mps),
        transit_speed_mps=_or(t.number("transit_speed_mps", d.transit_speed_mps, lo=0.2, hi=30.0),
                              d.transit_speed_mps),
        hover_s=_or(t.number("hover_s", d.hover_s, lo=0.0, hi=60.0), d.hover_s))
    t.finish()
    return spec


def _parse_render(t: _Table) -> RenderSpec:
    d = RenderSpec()
    spec = RenderSpec(
        supersample=_or(t.integer("supersample", d.supersample, lo=1, hi=2), d.supersample),
        jpeg_quality=_or(t.integer("jpeg_quality", d.jpeg_quality, lo=30, hi=100), d.jpeg_quality),
        noise_sigma=_or(t.number("noise_sigma", d.noise_sigma, lo=0.0, hi=20.0), d.noise_sigma),
        vignetting=_or(t.number("vignetting", d.vignetting, lo=0.0, hi=0.8), d.vignetting),
        exposure_jitter=_or(t.number("exposure_jitter", d.exposure_jitter, lo=0.0, hi=0.3), d.exposure_jitter),
        sun_azimuth_deg=_or(t.number("sun_azimuth_deg", d.sun_azimuth_deg, lo=-360, hi=360), d.sun_azimuth_deg),
        sun_elevation_deg=_or(t.number("sun_elevation_deg", d.sun_elevation_deg, lo=5.0, hi=90.0),
                              d.sun_elevation_deg),
        ambient=_or(t.number("ambient", d.ambient, lo=0.0, hi=1.0), d.ambient))
    t.finish()
    return spec


def _parse_gauge(t: _Table, i: int, terrain: TerrainSpec) -> GaugeSpec | None:
    kind = t.string("kind", choices=GAUGE_KINDS)
    name = _or(t.string("name", None), f"{kind}{i + 1}" if kind else f"gauge{i + 1}")
    g = None
    if kind == "road_width":
        station = _or(t.number("station_m", 0.0), 0.0)
        if terrain.road is None:
            t.problem("kind", "road_width needs a [terrain.road]")
        else:
            g = GaugeSpec(kind, name, station_m=station)
    elif kind == "pit_size":
        pit = _or(t.integer("pit", 0, lo=0), 0)
        az = _or(t.number("azimuth_deg", 0.0, lo=-360, hi=360), 0.0)
        if pit >= len(terrain.pits):
            t.problem("pit", f"there are {len(terrain.pits)} [[terrain.pits]], got index {pit}")
        else:
            g = GaugeSpec(kind, name, pit=pit, azimuth_deg=az)
    elif kind in ("machine_distance", "points"):
        a, b = t.vector("from_m", 2), t.vector("to_m", 2)
        if a is not None and b is not None:
            if math.dist(a, b) < 0.05:
                t.problem("to_m", "must be at least 5 cm from from_m")
            else:
                g = GaugeSpec(kind, name, from_m=a, to_m=b)
    t.finish()
    return g


def _default_gauges(terrain: TerrainSpec, machine: MachineSpec) -> tuple[GaugeSpec, ...]:
    """The study's three kinds of check, from whatever features the terrain has."""
    out = []
    if terrain.road is not None:
        out.append(GaugeSpec("road_width", "road width"))
    if terrain.pits:
        out.append(GaugeSpec("pit_size", "pit size", pit=0))
    half_l, half_w = machine.length_m / 2 + 1.5, machine.width_m / 2 + 1.0
    out.append(GaugeSpec("machine_distance", "distance near the machine", from_m=(half_l, half_w),
                         to_m=(-half_l, half_w)))
    return tuple(out)


def parse_scenario(data: dict[str, Any], source: str = "<scenario>") -> Scenario:
    """A validated `Scenario` from a parsed TOML document; `ScenarioError` lists every problem."""
    problems: list[str] = []
    top = _Table(data, "", problems)
    name = _or(top.string("name"), "")
    if name and not name.replace("-", "").replace("_", "").isalnum():
        top.problem("name", f"letters, digits, - and _ only, got {name!r}")
    description = _or(top.string("description", ""), "")
    before = top.string("before", None)
    seed = _or(top.integer("seed", 0, lo=0, hi=2**31 - 1), 0)
    origin = _parse_site(top.table("site"))
    terrain = _parse_terrain(top.table("terrain"))
    texture = _parse_texture(top.table("texture"))
    machine = _parse_machine(top.table("machine"))
    imu = _parse_imu(top.table("imu"))
    camera = _parse_camera(top.table("camera"))
    flight = _parse_flight(top.table("flight"), machine.position_m)
    render = _parse_render(top.table("render"))
    if top.has("gauges"):
        gauges = tuple(g for i, gt in enumerate(top.tables("gauges")) if (g := _parse_gauge(gt, i, terrain)))
    else:
        gauges = _default_gauges(terrain, machine)
    region = None
    if top.has("slope_region"):
        rt = top.table("slope_region")
        poly = rt.points("polygon_m", min_count=3)
        rt.finish()
        if poly is not None:
            if abs(_polygon_area(poly)) < 1.0:
                rt.problem("polygon_m", "encloses less than 1 m²")
            else:
                region = SlopeRegionSpec(poly)
    top.finish()

    # Cross-checks that need several sections.
    ex, ey = terrain.extent_m[0] / 2, terrain.extent_m[1] / 2
    mx, my = machine.position_m
    reach = math.hypot(machine.length_m, machine.width_m) / 2
    if abs(mx) + reach > ex or abs(my) + reach > ey:
        problems.append(f"machine.position_m: the machine must stand inside the terrain extent, got {list(machine.position_m)}")
    for i, f in enumerate([*terrain.pits, *terrain.mounds]):
        kind = "pits" if i < len(terrain.pits) else "mounds"
        k = i if i < len(terrain.pits) else i - len(terrain.pits)
        if math.dist(f.centre_m, machine.position_m) < f.radius_m + reach + 0.3:
            problems.append(f"terrain.{kind}[{k}].centre_m: overlaps the machine's footprint "
                            "(the machine stands on the plain slope)")
    if terrain.road is not None:
        r = terrain.road
        a = math.radians(r.azimuth_deg)
        along = (math.cos(a), -math.sin(a))  # compass bearing → world (north, west)
        d = (mx - r.through_m[0], my - r.through_m[1])
        s = abs(d[0] * along[1] - d[1] * along[0])
        if s < r.width_m / 2 + r.shoulder_m + reach + 0.3:
            problems.append("terrain.road: runs under the machine (the machine stands on the plain slope)")
        for i, f in enumerate([*terrain.pits, *terrain.mounds]):
            kind = "pits" if i < len(terrain.pits) else "mounds"
            k = i if i < len(terrain.pits) else i - len(terrain.pits)
            d = (f.centre_m[0] - r.through_m[0], f.centre_m[1] - r.through_m[1])
            if abs(d[0] * along[1] - d[1] * along[0]) < r.width_m / 2 + r.shoulder_m + f.radius_m:
                problems.append(f"terrain.{kind}[{k}].centre_m: reaches into the road (keep features off it, so "
                                "the road width gauge measures a road)")
    hx, hy = flight.home_m
    if abs(hx) > ex + 50 or abs(hy) > ey + 50:
        problems.append(f"flight.home_m: more than 50 m outside the site, got {list(flight.home_m)}")
    if region is not None:
        for x, y in region.polygon_m:
            if abs(x) > ex or abs(y) > ey:
                problems.append(f"slope_region.polygon_m: point {[x, y]} lies outside the terrain extent")
                break
    if problems:
        raise ScenarioError(source, problems)
    return Scenario(name=name, description=description, seed=seed, origin=origin, terrain=terrain,
                    texture=texture, machine=machine, imu=imu, camera=camera, flight=flight, render=render,
                    gauges=gauges, slope_region=region, before=before, source=source)


def _polygon_area(poly: Sequence[Vec2]) -> float:
    return 0.5 * sum(x0 * y1 - x1 * y0 for (x0, y0), (x1, y1) in zip(poly, [*poly[1:], poly[0]]))


def scenario_dirs() -> list[Traversable]:
    """Where scenario names are looked up: ``$SLOPEMAP_SCENARIOS``, then the built-in ones shipped in
    the package (`slopemap.fixtures`: the repository's ``fixtures/scenarios``, or the installed copy)."""
    dirs: list[Traversable] = []
    if os.environ.get(SCENARIO_DIR_ENV):
        dirs.append(Path(os.environ[SCENARIO_DIR_ENV]))
    dirs.append(builtin_scenarios())
    return dirs


def scenario_names() -> list[str]:
    return sorted({p.name.removesuffix(".toml") for d in scenario_dirs() if d.is_dir() for p in d.iterdir()
                   if p.name.endswith(".toml") and p.is_file()})


def find_scenario(name_or_path: str | os.PathLike) -> Traversable:
    """The file for a scenario name (``paper``) or path (``./my.toml``)."""
    p = Path(name_or_path)
    if p.suffix == ".toml" or p.is_file() or os.sep in str(name_or_path):
        if not p.is_file():
            raise ScenarioError(str(p), ["file not found"])
        return p
    for d in scenario_dirs():
        if (d / f"{p.name}.toml").is_file():
            return d / f"{p.name}.toml"
    raise ScenarioError(str(name_or_path), [f"no such scenario; known: {', '.join(scenario_names()) or 'none'}"])


def load_scenario(name_or_path: str | os.PathLike, overrides: dict[str, str] | None = None) -> Scenario:
    """Read and validate a scenario by name or path.

    `overrides` maps dotted keys (``camera.nominal_focal_error``, ``flight.layers[0].height_m``) to
    TOML values as text (``0.0``, ``[1.0, 2.0]``, ``"none"``), applied before validation.
    """
    path = find_scenario(name_or_path)
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except tomllib.TOMLDecodeError as e:
        raise ScenarioError(str(path), [f"not valid TOML: {e}"]) from None
    except OSError as e:
        raise ScenarioError(str(path), [f"cannot read: {e.strerror}"]) from None
    data = resolve_before(data, str(path))
    if overrides:
        problems = [p for k, v in overrides.items() if (p := _override(data, k, v))]
        if problems:
            raise ScenarioError(str(path), problems)
    return parse_scenario(data, str(path))


def _override(data: dict, dotted: str, value: str) -> str | None:
    """Set one dotted key in a parsed document; a problem message or None."""
    try:
        v = tomllib.loads(f"v = {value}")["v"]
    except tomllib.TOMLDecodeError:
        return f"{dotted}: override value {value!r} is not a TOML value (strings need quotes)"
    node: Any = data
    parts = dotted.split(".")
    for i, part in enumerate(parts):
        name, _, idx = part.partition("[")
        last = i == len(parts) - 1
        if idx:
            try:
                k = int(idx.rstrip("]"))
                node = node[name][k]
            except (KeyError, IndexError, ValueError, TypeError):
                return f"{dotted}: no such table to override"
            if last:
                return f"{dotted}: cannot replace a whole table"
            continue
        if not isinstance(node, dict):
            return f"{dotted}: no such table to override"
        if last:
            node[name] = v
        else:
            node = node.setdefault(name, {})
    return None


def loads_scenario(text: str, source: str = "<string>") -> Scenario:
    """`load_scenario` for TOML text (tests, generated scenarios)."""
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise ScenarioError(source, [f"not valid TOML: {e}"]) from None
    return parse_scenario(resolve_before(data, source), source)


# -- "after" scenarios: the same site flown again ---------------------------------------------------

def _merged(base: dict, top: dict) -> dict:
    """`top` over `base`: tables merge key by key, anything else (arrays of tables included) replaces."""
    out = dict(base)
    for k, v in top.items():
        out[k] = _merged(base[k], v) if isinstance(v, dict) and isinstance(base.get(k), dict) else v
    return out


def resolve_before(data: dict[str, Any], source: str, depth: int = 0) -> dict[str, Any]:
    """An "after" document (top-level ``before = "<name>"``) as the whole scenario it describes.

    The after file says only what differs from its before, so a reader sees the change at a glance:
    tables merge key by key and arrays replace (``[[terrain.pits]]`` lists every pit after the change).
    What the scenario derives from the machine's position but that must not move with the machine
    (the flight's layer and oblique centres, the ground texture's detail patch) is pinned to the
    before's machine position unless the after file gives it, so the second flight covers the same
    ground and stable ground looks the same in both.
    """
    name = data.get("before")
    if name is None:
        return data
    if not isinstance(name, str) or depth > 3:
        raise ScenarioError(source, [f"before: expected the name of a scenario (at most 4 deep), got {name!r}"])
    path = find_scenario(name)
    try:
        base = resolve_before(tomllib.loads(path.read_text(encoding="utf-8")), str(path), depth + 1)
    except tomllib.TOMLDecodeError as e:
        raise ScenarioError(str(path), [f"not valid TOML: {e}"]) from None
    base = {k: v for k, v in base.items() if k not in ("before", "name", "description")}
    return _merged(_pinned_to_before(base, data), data)


def _pinned_to_before(base: dict, after: dict) -> dict:
    """The before document with the machine-derived centres written out (see `resolve_before`)."""
    machine = base.get("machine") if isinstance(base.get("machine"), dict) else {}
    where = list(machine.get("position_m", MachineSpec.position_m))
    moved = list((after.get("machine") or {}).get("position_m", where)) != where
    out = _merged(base, {})
    flight = dict(out.get("flight") or {})
    if isinstance(flight.get("layers"), list):
        flight["layers"] = [{"centre_m": where, **layer} if isinstance(layer, dict) else layer
                            for layer in flight["layers"]]
    if moved and isinstance(flight.get("obliques"), dict):
        flight["obliques"] = {"centre_m": where, **flight["obliques"]}
    out["flight"] = flight
    texture = dict(out.get("texture") or {})
    if moved:
        texture.setdefault("detail_centre_m", where)
    out["texture"] = texture
    return out
