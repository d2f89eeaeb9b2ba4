"""The simulated site as one object: the world, its photos, its IMU signal, its flight and its truth.

`Site(scenario)` computes the geometry at once (cheap); photos are rendered, or taken from the render
cache, on first use. The pieces it hands on are the real simulators' inputs: `imu_settings()` for
`SimulatedImu`, `uav_mission()` for `SimulatedUav`. `write()` lays out what a test or the demo
needs on disk: the photos, `truth.json` (+ the terrain height grid), the marker layout and the
nominal camera the pipeline is told about.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np

from slopemap.core.rotations import euler_to_matrix, roll_pitch_from_gravity

from ..imu import SimImuSettings
from ..uav import PlannedCapture, SimCamera, UavMission, Waypoint
from .camera import CameraIntrinsics, nominal_intrinsics, true_intrinsics
from .flight import FlightPlan, Shot, plan_flight
from .frames import world_to_geodetic
from .machine import (Face, MachinePose, Marker, machine_faces, machine_markers, marker_corners_machine,
                      marker_layout_toml, place_machine)
from .render import (RenderReport, Renderer, SceneModel, default_cache_dir, ensure_textures, load_textures,
                     render_flight)
from .scenario import GaugeSpec, Scenario, load_scenario
from .terrain import Terrain
from .texture import GroundInputs, PaintMark, TrackPath


@dataclass(frozen=True, eq=False)
class Gauge:
    """A checked distance between two world points on the ground (the study's Table I)."""

    name: str
    kind: str
    start: np.ndarray
    end: np.ndarray

    @property
    def distance_m(self) -> float:
        return float(np.linalg.norm(self.end - self.start))


@dataclass(frozen=True)
class SiteFiles:
    out_dir: Path
    photos_dir: Path
    truth: Path
    markers: Path
    camera: Path
    terrain_grid: Path


class Site:
    """A built scenario. Geometry is ready on construction; photos render on first use (cached)."""

    def __init__(self, scenario: Scenario, *, cache_dir: str | Path | None = None, workers: int = 2):
        self.scenario = scenario
        self.cache_dir = Path(cache_dir) if cache_dir is not None else default_cache_dir()
        self.workers = workers
        self.terrain = Terrain(scenario.terrain, scenario.seed)
        self.machine_pose: MachinePose = place_machine(self.terrain, scenario.machine)
        self.faces: tuple[Face, ...] = machine_faces(scenario.machine)
        self.markers: tuple[Marker, ...] = machine_markers(scenario.machine)
        self.intrinsics: CameraIntrinsics = true_intrinsics(scenario.camera)
        self.nominal_intrinsics: CameraIntrinsics = nominal_intrinsics(scenario.camera)
        self.flight: FlightPlan = plan_flight(scenario, self.terrain, self.machine_pose, self.intrinsics)
        self.gauges: tuple[Gauge, ...] = tuple(self._gauge(g) for g in scenario.gauges)
        self._render_report: RenderReport | None = None
        self._before: Site | None = None

    @classmethod
    def load(cls, name_or_path: str | Path, **kwargs) -> "Site":
        return cls(load_scenario(name_or_path), **kwargs)

    # -- geometry ---------------------------------------------------------------------------------
    @property
    def shots(self) -> tuple[Shot, ...]:
        return self.flight.shots

    def marker_corners_machine(self) -> dict[int, np.ndarray]:
        """{id: (4, 3)} in {R}, OpenCV corner order."""
        return {m.id: marker_corners_machine(m, self.faces) for m in self.markers}

    def marker_corners_world(self) -> dict[int, np.ndarray]:
        return {i: self.machine_pose.to_world(c) for i, c in self.marker_corners_machine().items()}

    def _gauge(self, g: GaugeSpec) -> Gauge:
        t = self.terrain
        if g.kind == "road_width":
            a, b = t.road_edge_points(g.station_m)
        elif g.kind == "pit_size":
            a, b = t.pit_rim_points(g.pit, g.azimuth_deg)
        elif g.kind == "machine_distance":
            pa = self.machine_pose.to_world([g.from_m[0], g.from_m[1], 0.0])
            pb = self.machine_pose.to_world([g.to_m[0], g.to_m[1], 0.0])
            a, b = t.point(pa[0], pa[1]), t.point(pb[0], pb[1])
        else:
            a, b = t.point(*g.from_m), t.point(*g.to_m)
        return Gauge(g.name, g.kind, a, b)

    def paint_marks(self) -> list[PaintMark]:
        """Surveyor's marks on the ground at every gauge endpoint, so a person can find them in the map."""
        return [PaintMark(float(p[0]), float(p[1])) for g in self.gauges for p in (g.start, g.end)]

    def track_paths(self) -> tuple[TrackPath, ...]:
        """The machine's crawler tracks: fresh ones from where it drove in, and an older pair elsewhere."""
        ms = self.scenario.machine
        p = np.asarray(self.machine_pose.position[:2])
        g = math.radians(self.machine_pose.yaw_deg)
        fwd = np.array([math.cos(g), math.sin(g)])
        left = np.array([-fwd[1], fwd[0]])
        ex, ey = self.scenario.terrain.extent_m
        reach = 0.4 * min(ex, ey)
        # A quadratic Bézier: straight out behind the machine, then curving to its left.
        a, b, c = p, p - fwd * reach * 0.5, p - fwd * reach * 0.8 + left * reach * 0.6
        u = np.linspace(0, 1, 48)[:, None]
        fresh = (1 - u) ** 2 * a + 2 * u * (1 - u) * b + u * u * c
        rng = np.random.default_rng([self.scenario.seed, 0x7A])
        th = rng.uniform(0, 2 * math.pi)
        d = np.array([math.cos(th), math.sin(th)])
        q0 = p + np.array([d[1], -d[0]]) * reach * 0.7 - d * reach
        q2 = q0 + d * 2 * reach
        q1 = (q0 + q2) / 2 + np.array([-d[1], d[0]]) * reach * 0.3
        old = (1 - u) ** 2 * q0 + 2 * u * (1 - u) * q1 + u * u * q2
        gauge = max(0.5, ms.width_m - 0.5)
        return (TrackPath(tuple(map(tuple, fresh.tolist())), gauge, 0.5, 1.0),
                TrackPath(tuple(map(tuple, old.tolist())), gauge, 0.5, 0.5))

    def ground_inputs(self) -> GroundInputs:
        before = self.before_site()
        if before is None:
            return GroundInputs(self.scenario.texture, self.detail_centre(), tuple(self.paint_marks()),
                                self.track_paths(), self.scenario.render.sun_azimuth_deg, self.scenario.seed)
        # The same ground flown again: what was painted and driven stays, the drive here is added.
        old = before.ground_inputs()
        marks = old.marks + tuple(m for m in self.paint_marks() if m not in old.marks)
        return GroundInputs(self.scenario.texture, self.detail_centre(), marks,
                            old.tracks + self.drive_track(before), self.scenario.render.sun_azimuth_deg,
                            self.scenario.seed)

    def before_site(self) -> "Site | None":
        """The site as flown before (an "after" scenario's `before`), geometry only; None for a plain one."""
        if self.scenario.before is None:
            return None
        if self._before is None:
            self._before = Site(load_scenario(self.scenario.before), cache_dir=self.cache_dir, workers=self.workers)
        return self._before

    def drive_track(self, before: "Site") -> tuple[TrackPath, ...]:
        """Fresh tracks from where the machine stood before to where it stands now (none if it stayed)."""
        p0 = np.asarray(before.machine_pose.position[:2])
        p1 = np.asarray(self.machine_pose.position[:2])
        d = float(np.linalg.norm(p1 - p0))
        if d < 0.05:
            return ()
        g = math.radians(before.machine_pose.yaw_deg)
        ctrl = p0 + np.array([math.cos(g), math.sin(g)]) * d / 2 * np.sign((p1 - p0) @ [math.cos(g), math.sin(g)])
        u = np.linspace(0, 1, 24)[:, None]
        pts = (1 - u) ** 2 * p0 + 2 * u * (1 - u) * ctrl + u * u * p1
        gauge = max(0.5, self.scenario.machine.width_m - 0.5)
        return (TrackPath(tuple(map(tuple, pts.tolist())), gauge, 0.5, 1.0),)

    def detail_centre(self) -> tuple[float, float]:
        c = self.scenario.texture.detail_centre_m
        return tuple(c) if c is not None else tuple(self.machine_pose.position[:2])

    def scene_model(self) -> SceneModel:
        return SceneModel(self.terrain, self.scenario.machine, self.machine_pose, self.scenario.render,
                          self.scenario.seed)

    # -- photos -----------------------------------------------------------------------------------
    def render(self, progress: Callable[[int, int, str], None] | None = None) -> RenderReport:
        """Render every photo into the cache (or find them there)."""
        self._render_report = render_flight(self.scene_model(), self.intrinsics, self.shots,
                                            ground=self.ground_inputs(), cache_dir=self.cache_dir,
                                            workers=self.workers, progress=progress)
        return self._render_report

    @property
    def photos_dir(self) -> Path:
        if self._render_report is None:
            self.render()
        assert self._render_report is not None
        return self._render_report.folder

    def photo_path(self, shot: Shot | str) -> Path:
        name = shot if isinstance(shot, str) else shot.name
        return self.photos_dir / name

    def photo_bytes(self, shot: Shot | str) -> bytes:
        """The photo as the drone's camera would store it: the rendered JPEG with its GPS in EXIF
        (and the height over home as DJI-style XMP), the same position CAMERA_IMAGE_CAPTURED reports."""
        from slopemap.core.exif import with_gps_exif

        s = shot if isinstance(shot, Shot) else next(x for x in self.shots if x.name == shot)
        lat, lon, alt = s.gps_geodetic
        return with_gps_exif(self.photo_path(s).read_bytes(), lat, lon, alt, s.gps_rel_alt_m)

    def renderer(self, intrinsics: CameraIntrinsics | None = None) -> Renderer:
        """An in-process renderer (textures made or loaded from the cache), for tests and previews;
        `intrinsics` other than the site's camera's (a window of its photo, say) render through those."""
        tdir, _ = ensure_textures(self.scene_model(), self.ground_inputs(), self.cache_dir)
        loaded = load_textures(tdir)
        assert loaded is not None
        return Renderer(self.scene_model(), intrinsics or self.intrinsics, *loaded)

    # -- the IMU ----------------------------------------------------------------------------------
    def imu_settings(self, *, protocol: str | None = None, seed: int | None = None) -> SimImuSettings:
        """The machine's IMU standing at the true attitude, with the scenario's noise, bias and mounting."""
        s = self.scenario.imu
        p = self.machine_pose
        return SimImuSettings(protocol=protocol or s.protocol, roll_deg=p.roll_deg, pitch_deg=p.pitch_deg,
                              yaw_deg=p.yaw_deg, mounting_deg=tuple(s.mounting_deg), accel_noise_g=s.accel_noise_g,
                              gyro_noise_dps=s.gyro_noise_dps, mag_noise_ut=s.mag_noise_ut,
                              accel_bias_g=tuple(s.accel_bias_g), gyro_bias_dps=tuple(s.gyro_bias_dps),
                              declination_deg=s.declination_deg, mag_disturbance_deg=s.mag_disturbance_deg,
                              seed=self.scenario.seed + 1 if seed is None else seed)

    def imu_expected_gravity_attitude(self) -> tuple[float, float]:
        """Roll, pitch (degrees) a perfect stationary-gravity estimate reads: the truth plus the bias's effect.

        This is "the IMU's own attitude error": the pipeline cannot do better than this on slope.
        """
        s = self.scenario.imu
        p = self.machine_pose
        mount = euler_to_matrix(*s.mounting_deg)
        f_sensor = mount.T @ p.rotation.T @ np.array([0.0, 0.0, 1.0]) + np.asarray(s.accel_bias_g)
        return roll_pitch_from_gravity(mount @ f_sensor)

    # -- the UAV ----------------------------------------------------------------------------------
    def uav_mission(self, *, arm_t_s: float = 0.5, disarm_delay_s: float = 1.0) -> UavMission:
        """The flight for `SimulatedUav`: the timed path and every photo with its reported pose and bytes."""
        origin = self.scenario.origin
        home_z = float(self.flight.home[2])
        path = []
        for p in self.flight.path:
            lat, lon, alt = world_to_geodetic(p.x, p.y, p.z, origin)
            path.append(Waypoint(p.t_s, lat, lon, alt, max(0.0, p.z - home_z), p.yaw_deg))
        captures = []
        for s in self.shots:
            lat, lon, alt = s.gps_geodetic
            roll, pitch, yaw = s.reported_ned_deg
            captures.append(PlannedCapture(s.t_s, s.name, self.photo_bytes(s), lat, lon, alt, s.gps_rel_alt_m,
                                           yaw % 360.0, roll, pitch))
        return UavMission(path, captures, arm_t_s=arm_t_s, disarm_delay_s=disarm_delay_s, camera=self.sim_camera())

    def sim_camera(self) -> SimCamera:
        """CAMERA_INFORMATION as the camera would state it: the nominal focal length in millimetres."""
        n = self.nominal_intrinsics
        sw = self.scenario.camera.sensor_width_mm
        return SimCamera(model="SimCam site", focal_length_mm=n.fx * sw / n.width, sensor_width_mm=sw,
                         sensor_height_mm=sw * n.height / n.width * n.fx / n.fy, resolution=(n.width, n.height))

    # -- files ------------------------------------------------------------------------------------
    def write(self, out_dir: str | Path, *, photos: bool = True) -> SiteFiles:
        """Photos (``photos/``), ``truth.json`` + ``terrain_height.npy``, ``markers.toml``, ``camera.json``."""
        from .truth import write_truth

        out = Path(out_dir)
        out.mkdir(parents=True, exist_ok=True)
        pdir = out / "photos"
        if photos:
            pdir.mkdir(exist_ok=True)
            for s in self.shots:
                (pdir / s.name).write_bytes(self.photo_bytes(s))
        markers = out / "markers.toml"
        markers.write_text(marker_layout_toml(
            self.marker_corners_machine(),
            comment=f"Marker layout of the simulated machine, scenario {self.scenario.name!r}."))
        camera = out / "camera.json"
        camera.write_text(json.dumps({
            "note": "the nominal camera the pipeline is told about (true one in truth.json)",
            **self.nominal_intrinsics.to_json_dict()}, indent=1))
        truth, grid = write_truth(self, out)
        return SiteFiles(out, pdir, truth, markers, camera, grid)

    def summary(self) -> str:
        sc = self.scenario
        p = self.machine_pose
        layers = ", ".join(f"{d['name']} {d.get('height_m', 0):g} m: "
                           + (f"{d['legs']}x{d['photos_per_leg']}" if "legs" in d else f"{d['count']} oblique")
                           for d in self.flight.layer_summary)
        w, h = sc.camera.image_size
        return (f"scenario {sc.name}: {len(self.shots)} photos {w}x{h} ({layers}); terrain "
                f"{sc.terrain.extent_m[0]:g} x {sc.terrain.extent_m[1]:g} m, slope {sc.terrain.slope_deg:g}° "
                f"towards {sc.terrain.downhill_azimuth_deg:g}°; machine at ({p.position[0]:.2f}, {p.position[1]:.2f}, "
                f"{p.position[2]:.3f}) roll {p.roll_deg:.3f}° pitch {p.pitch_deg:.3f}° yaw {p.yaw_deg:.1f}°; "
                f"flight {self.flight.path[-1].t_s:.0f} s")
