"""A simulated UAV on UDP: an autopilot and a camera that speak real MAVLink 2, and a MAVLink FTP server.

The daemon cannot tell it from a vehicle behind a telemetry radio: it flies a timed path, arms and
disarms, reports its landed state, broadcasts CAMERA_IMAGE_CAPTURED at each planned photo and serves
the photos over MAVLink FTP from the camera component. Every datagram in and out goes through one
UDP socket, so link faults (loss, duplication, reordering, blackouts, a dropped link) hit telemetry,
commands and FTP alike, as they would on a radio link.

Time: `time_scale` compresses the *flight*, not the clock. Every timestamp the vehicle sends
(time_boot_ms, time_utc, TIMESYNC) runs at the real rate on the UAV clock, which is host time plus
`clock_offset_s`; stream rates are in real seconds too. So a fast flight still gives the daemon a
clock it can map onto host time (and onto the IMU's samples), exactly as a real flight would.

Threads: a clock thread (streams, flight state, captures), a receive thread (commands, TIMESYNC) and
an FTP thread. The FTP thread keeps taking requests while a burst streams, as the server expects: a
new request on the burst's session ends the burst (that is how a client stops one).
"""

from __future__ import annotations

import argparse
import logging
import math
import queue
import random
import signal
import socket
import threading
import time
from dataclasses import dataclass, field
from typing import Callable, Iterable, Iterator, Literal, Mapping, Sequence

from .ftp_server import FtpServer
from ..mavlink.mav import mavlink
from .faults import CameraQuirks, LinkFaults
from .http_server import PhotoHttpServer

log = logging.getLogger(__name__)

EARTH_RADIUS_M = 6_371_000.0
AIRBORNE_REL_ALT_M = 0.5
"""Above this height over home the vehicle counts as in the air (and the landed state says so)."""
FTP_PAYLOAD_LEN = 251
MAX_FILE_URL_LEN = 205
AUTOPILOT_COMPONENT = 1

_M = mavlink
ARMED_FLAG = _M.MAV_MODE_FLAG_SAFETY_ARMED
_CAPTURED_ID = _M.MAVLINK_MSG_ID_CAMERA_IMAGE_CAPTURED


# -- the flight ------------------------------------------------------------------------------------

@dataclass(frozen=True)
class Waypoint:
    """Where the vehicle is at mission time `t_s`; between waypoints it moves linearly."""

    t_s: float
    lat_deg: float
    lon_deg: float
    alt_amsl_m: float
    rel_alt_m: float
    yaw_deg: float = 0.0


@dataclass(frozen=True)
class Pose:
    """The vehicle's state at one instant, interpolated from the path."""

    lat_deg: float
    lon_deg: float
    alt_amsl_m: float
    rel_alt_m: float
    yaw_deg: float
    velocity_ned_mps: tuple[float, float, float]


@dataclass(frozen=True)
class PlannedCapture:
    """A photo the camera takes at mission time `t_s`.

    Position and yaw come from the path at `t_s` unless given, so a renderer can place photos at
    exact poses. Roll/pitch/yaw are the camera's in the local NED frame, as CAMERA_IMAGE_CAPTURED.q
    carries them: zero rotation looks forward (north at yaw 0), pitch -90° looks straight down.
    """

    t_s: float
    name: str
    """File name on the camera, e.g. ``IMG_0001.JPG`` (served as ``<photo_dir>/<name>``)."""
    data: bytes
    lat_deg: float | None = None
    lon_deg: float | None = None
    alt_amsl_m: float | None = None
    rel_alt_m: float | None = None
    yaw_deg: float | None = None
    roll_deg: float = 0.0
    pitch_deg: float = -90.0


@dataclass(frozen=True)
class SimCamera:
    """What the camera says about itself in CAMERA_INFORMATION."""

    vendor: str = "slopemap"
    model: str = "SimCam 1"
    firmware_version: int = 0x01000000
    focal_length_mm: float = 8.8
    sensor_width_mm: float = 13.2
    sensor_height_mm: float = 8.8
    resolution: tuple[int, int] = (5472, 3648)
    capacity_mib: float = 30000.0


@dataclass(frozen=True)
class UavMission:
    """A timed path, when the vehicle arms, the photos it takes; takeoff and landing follow from the path.

    The vehicle is in the air while the path is above `AIRBORNE_REL_ALT_M`; it disarms
    `disarm_delay_s` after the last touchdown (or at `disarm_t_s` when given, e.g. for a vehicle
    that arms and never flies). Image indexes are the captures' order in time, from 0.
    """

    path: Sequence[Waypoint]
    captures: Sequence[PlannedCapture] = ()
    arm_t_s: float = 0.0
    disarm_delay_s: float = 1.0
    disarm_t_s: float | None = None
    photo_dir: str = "/DCIM"
    camera: SimCamera = field(default_factory=SimCamera)
    takeoff_t_s: float | None = field(init=False, default=None)
    touchdown_t_s: float | None = field(init=False, default=None)
    _climb_end_t_s: float = field(init=False, default=0.0, repr=False)
    _descent_start_t_s: float = field(init=False, default=0.0, repr=False)

    def __post_init__(self) -> None:
        path = tuple(self.path)
        if not path:
            raise ValueError("UavMission.path: expected at least one waypoint")
        if any(b.t_s <= a.t_s for a, b in zip(path, path[1:])):
            raise ValueError("UavMission.path: waypoint times must increase strictly")
        captures = tuple(sorted(self.captures, key=lambda c: c.t_s))
        names = [c.name for c in captures]
        if len(set(names)) != len(names):
            raise ValueError("UavMission.captures: file names must be unique")
        object.__setattr__(self, "path", path)
        object.__setattr__(self, "captures", captures)
        self._find_flight_phases()
        if self.disarm_t_s is None and self.touchdown_t_s is None:
            raise ValueError("UavMission: the path never leaves the ground; give disarm_t_s")
        if self.end_t_s <= self.arm_t_s:
            raise ValueError("UavMission: disarm must come after arm_t_s")
        if self.takeoff_t_s is not None and self.takeoff_t_s < self.arm_t_s:
            raise ValueError(f"UavMission: takes off at {self.takeoff_t_s:.2f} s, before arming at {self.arm_t_s} s")
        for c in captures:
            url = self.file_url(c, 255)
            if len(url) > MAX_FILE_URL_LEN:
                raise ValueError(f"UavMission.captures: file_url {url!r} is longer than {MAX_FILE_URL_LEN}")

    def _find_flight_phases(self) -> None:
        path, th = self.path, AIRBORNE_REL_ALT_M
        for a, b in zip(path, path[1:]):
            if a.rel_alt_m <= th < b.rel_alt_m and self.takeoff_t_s is None:
                object.__setattr__(self, "takeoff_t_s", _cross(a, b, th))
            if a.rel_alt_m > th >= b.rel_alt_m:
                object.__setattr__(self, "touchdown_t_s", _cross(a, b, th))
        if path[0].rel_alt_m > th:
            raise ValueError("UavMission.path: must start on the ground")
        if self.takeoff_t_s is None:
            return
        if self.touchdown_t_s is None or self.touchdown_t_s < self.takeoff_t_s:
            raise ValueError("UavMission.path: must end on the ground")
        # TAKEOFF lasts until the first climb ends, LANDING from the start of the final descent.
        climb_end = next(a.t_s for a, b in zip(path, path[1:])
                         if b.t_s > self.takeoff_t_s and b.rel_alt_m <= a.rel_alt_m)
        i = max(k for k in range(1, len(path)) if path[k - 1].t_s < self.touchdown_t_s)
        while i > 1 and path[i - 1].rel_alt_m < path[i - 2].rel_alt_m:
            i -= 1
        object.__setattr__(self, "_climb_end_t_s", climb_end)
        object.__setattr__(self, "_descent_start_t_s", path[i - 1].t_s)

    @property
    def end_t_s(self) -> float:
        """Mission time of the disarm."""
        if self.disarm_t_s is not None:
            return self.disarm_t_s
        assert self.touchdown_t_s is not None
        return self.touchdown_t_s + self.disarm_delay_s

    def armed_at(self, t_s: float) -> bool:
        return self.arm_t_s <= t_s < self.end_t_s

    def landed_state_at(self, t_s: float) -> int:
        if self.takeoff_t_s is None or self.touchdown_t_s is None:
            return _M.MAV_LANDED_STATE_ON_GROUND
        if t_s < self.takeoff_t_s or t_s >= self.touchdown_t_s:
            return _M.MAV_LANDED_STATE_ON_GROUND
        if t_s < self._climb_end_t_s:
            return _M.MAV_LANDED_STATE_TAKEOFF
        if t_s >= self._descent_start_t_s:
            return _M.MAV_LANDED_STATE_LANDING
        return _M.MAV_LANDED_STATE_IN_AIR

    def pose_at(self, t_s: float) -> Pose:
        path = self.path
        if t_s <= path[0].t_s or len(path) == 1:
            return _pose(path[0], path[0], 0.0)
        if t_s >= path[-1].t_s:
            return _pose(path[-1], path[-1], 0.0)
        k = next(i for i in range(1, len(path)) if path[i].t_s >= t_s)
        a, b = path[k - 1], path[k]
        return _pose(a, b, (t_s - a.t_s) / (b.t_s - a.t_s))

    def file_path(self, capture: PlannedCapture) -> str:
        return f"{self.photo_dir.rstrip('/')}/{capture.name}"

    def file_url(self, capture: PlannedCapture, camera_component: int) -> str:
        return f"mftp://[;comp={camera_component}]{self.file_path(capture)}"


def _cross(a: Waypoint, b: Waypoint, height: float) -> float:
    return a.t_s + (height - a.rel_alt_m) / (b.rel_alt_m - a.rel_alt_m) * (b.t_s - a.t_s)


def _pose(a: Waypoint, b: Waypoint, f: float) -> Pose:
    def lerp(x: float, y: float) -> float:
        return x + (y - x) * f

    dyaw = (b.yaw_deg - a.yaw_deg + 180.0) % 360.0 - 180.0  # turn the short way round
    dt = b.t_s - a.t_s
    if dt > 0:
        lat_rad = math.radians(a.lat_deg)
        vn = math.radians(b.lat_deg - a.lat_deg) * EARTH_RADIUS_M / dt
        ve = math.radians(b.lon_deg - a.lon_deg) * EARTH_RADIUS_M * math.cos(lat_rad) / dt
        vd = -(b.alt_amsl_m - a.alt_amsl_m) / dt
    else:
        vn = ve = vd = 0.0
    return Pose(lerp(a.lat_deg, b.lat_deg), lerp(a.lon_deg, b.lon_deg), lerp(a.alt_amsl_m, b.alt_amsl_m),
                lerp(a.rel_alt_m, b.rel_alt_m), (a.yaw_deg + dyaw * f) % 360.0, (vn, ve, vd))


def synthetic_jpeg(rng: random.Random, size: int) -> bytes:
    """Random bytes framed as a JPEG (SOI + APP0 marker ... EOI): enough for size and CRC checks."""
    head, tail = b"\xff\xd8\xff\xe0\x00\x10JFIF\x00", b"\xff\xd9"
    return head + rng.randbytes(max(0, size - len(head) - len(tail))) + tail


def survey_mission(n_photos: int = 20, *, home_lat_deg: float = 35.6812, home_lon_deg: float = 139.7671,
                   home_alt_amsl_m: float = 40.0, altitude_m: float = 20.0, area_m: float = 40.0,
                   legs: int = 4, photo_interval_s: float = 0.5, climb_rate_mps: float = 5.0,
                   arm_t_s: float = 0.5, takeoff_t_s: float = 1.0, disarm_delay_s: float = 1.0,
                   photo_size_range: tuple[int, int] = (50_000, 200_000), seed: int = 0) -> UavMission:
    """A lawnmower survey over a square centred on home: climb, `legs` north/south legs, return, land.

    Photos are evenly spaced along the legs, one every `photo_interval_s`; with the defaults a
    20-photo flight lasts about 23 s. Photo bytes are deterministic in `seed`.
    """
    if n_photos < 1 or legs < 1:
        raise ValueError("survey_mission: n_photos and legs must be at least 1")
    legs = min(legs, n_photos)
    rng = random.Random(seed)
    per_leg = [n_photos // legs + (1 if i < n_photos % legs else 0) for i in range(legs)]
    spacing = area_m / max(1, max(per_leg) - 1)
    speed = spacing / photo_interval_s
    half = area_m / 2.0
    lat_per_m = math.degrees(1.0 / EARTH_RADIUS_M)
    lon_per_m = lat_per_m / math.cos(math.radians(home_lat_deg))

    path: list[Waypoint] = []
    t = 0.0

    def at(t_s: float, east: float, north: float, rel: float, yaw: float) -> Waypoint:
        return Waypoint(t_s, home_lat_deg + north * lat_per_m, home_lon_deg + east * lon_per_m,
                        home_alt_amsl_m + rel, rel, yaw)

    def go(east: float, north: float, rel: float, yaw: float, duration: float | None = None) -> None:
        nonlocal t
        last = path[-1]
        if duration is None:
            pe = (last.lon_deg - home_lon_deg) / lon_per_m
            pn = (last.lat_deg - home_lat_deg) / lat_per_m
            duration = max(math.hypot(east - pe, north - pn) / speed, 0.2)
        t += duration
        path.append(at(t, east, north, rel, yaw))

    path.append(at(0.0, 0.0, 0.0, 0.0, 0.0))
    t = takeoff_t_s
    path.append(at(t, 0.0, 0.0, 0.0, 0.0))
    go(0.0, 0.0, altitude_m, 0.0, altitude_m / climb_rate_mps)
    captures: list[PlannedCapture] = []
    xs = [-half + area_m * i / max(1, legs - 1) for i in range(legs)] if legs > 1 else [0.0]
    for leg, (x, k) in enumerate(zip(xs, per_leg)):
        north_bound = leg % 2 == 0
        yaw = 0.0 if north_bound else 180.0
        y0, y1 = (-half, half) if north_bound else (half, -half)
        go(x, y0, altitude_m, yaw)
        t_leg = t
        go(x, y1, altitude_m, yaw, duration=abs(y1 - y0) / speed)
        for j in range(k):
            f = j / (k - 1) if k > 1 else 0.5
            size = rng.randint(*photo_size_range)
            captures.append(PlannedCapture(t_leg + f * (t - t_leg), f"IMG_{len(captures) + 1:04d}.JPG",
                                           synthetic_jpeg(rng, size)))
    go(0.0, 0.0, altitude_m, 0.0)
    go(0.0, 0.0, 0.0, 0.0, altitude_m / climb_rate_mps)
    return UavMission(path, captures, arm_t_s=arm_t_s, disarm_delay_s=disarm_delay_s)


def ground_arming_mission(armed_s: float = 5.0, *, arm_t_s: float = 0.5, home_lat_deg: float = 35.6812,
                          home_lon_deg: float = 139.7671, home_alt_amsl_m: float = 40.0) -> UavMission:
    """Armed for `armed_s` on the ground and disarmed, no take-off, no photo (a motor test, a pre-flight
    check): what a real log's short arm cycles look like."""
    home = Waypoint(0.0, home_lat_deg, home_lon_deg, home_alt_amsl_m, 0.0)
    return UavMission([home], (), arm_t_s=arm_t_s, disarm_t_s=arm_t_s + armed_s)


# -- the vehicle -----------------------------------------------------------------------------------

@dataclass(frozen=True)
class UavLinkStats:
    """Datagrams on the vehicle's socket; `dropped_*` were lost to faults or a link drop."""

    sent: int = 0
    received: int = 0
    dropped_out: int = 0
    dropped_in: int = 0
    send_errors: int = 0
    bad_data: int = 0
    ftp_requests: int = 0
    ftp_requests_overflowed: int = 0

    @property
    def dropped(self) -> int:
        return self.dropped_out + self.dropped_in


@dataclass(frozen=True)
class _TakenCapture:
    """A photo as taken: the CAMERA_IMAGE_CAPTURED contents, kept so a resend is identical."""

    index: int
    planned: PlannedCapture
    time_boot_ms: int
    time_utc_us: int
    lat_e7: int
    lon_e7: int
    alt_mm: int
    rel_alt_mm: int
    q: tuple[float, float, float, float]
    file_url: str


def euler_to_quaternion(roll_deg: float, pitch_deg: float, yaw_deg: float) -> tuple[float, float, float, float]:
    """(w, x, y, z) of the ZYX (yaw, pitch, roll) rotation, as MAVLink's attitude quaternions use."""
    r, p, y = (math.radians(v) / 2.0 for v in (roll_deg, pitch_deg, yaw_deg))
    cr, sr, cp, sp, cy, sy = math.cos(r), math.sin(r), math.cos(p), math.sin(p), math.cos(y), math.sin(y)
    return (cr * cp * cy + sr * sp * sy, sr * cp * cy - cr * sp * sy,
            cr * sp * cy + sr * cp * sy, cr * cp * sy - sr * sp * cy)


def parse_udp_url(url_or_port: str | int) -> tuple[str, tuple[str, int]]:
    """("out" | "in", (host, port)) from ``udpout:HOST:PORT``, ``udpin:HOST:PORT`` (``udp:`` = in) or a port."""
    if isinstance(url_or_port, int):
        return "out", ("127.0.0.1", url_or_port)
    scheme, _, rest = url_or_port.partition(":")
    host, _, port = rest.rpartition(":")
    if scheme not in ("udpout", "udpin", "udp") or not host or not port.isdigit():
        raise ValueError(f"simulated UAV URL {url_or_port!r}: expected udpout:HOST:PORT, udpin:HOST:PORT or a port")
    return ("out" if scheme == "udpout" else "in"), (host, int(port))


class _Component:
    """One MAVLink component of the vehicle: its encoder (own sequence numbers) and its streams."""

    def __init__(self, system_id: int, component_id: int,
                 builders: Mapping[int, Callable[[], object]], rates_hz: Mapping[int, float]):
        self.id = component_id
        self.mav = mavlink.MAVLink(None, srcSystem=system_id, srcComponent=component_id)
        self.builders = dict(builders)
        self.default_interval_s = {m: 1.0 / hz for m, hz in rates_hz.items() if hz > 0}
        self.interval_s: dict[int, float] = dict(self.default_interval_s)
        self.next_due: dict[int, float] = {}


class SimulatedUav:
    """An autopilot (component 1) and a camera (`camera_component`) of system `system_id` on UDP.

    With ``udpout:HOST:PORT`` (or a bare port, meaning 127.0.0.1) it sends to the daemon's
    ``udpin`` from an ephemeral local port and the daemon replies there; with ``udpin:HOST:PORT``
    it listens and talks to whoever spoke last. Start with `start()`, end with `stop()` (or use it
    as a context manager). After disarming it keeps heartbeating and serving FTP until stopped.
    """

    def __init__(self, url_or_port: str | int, mission: UavMission, *, system_id: int = 1,
                 camera_component: int = 100, time_scale: float = 1.0, faults: LinkFaults | None = None,
                 faults_in: LinkFaults | None | Literal["mirror"] = "mirror", clock_offset_s: float = 0.0,
                 autopilot: int = _M.MAV_AUTOPILOT_ARDUPILOTMEGA, vehicle_type: int = _M.MAV_TYPE_QUADROTOR,
                 stream_extended_sys_state: bool = True, telemetry_rate_hz: float = 5.0,
                 stream_rates_hz: Mapping[str, float] | None = None,
                 miss_capture_messages: Iterable[int] = (), link_rate_bytes_s: float | None = None,
                 ftp_quirk_eof_offset_zero: bool = False, ftp_quirk_foreign_session_after_read: bool = False,
                 ftp_burst_packets: int = 0, camera_quirks: CameraQuirks | None = None, seed: int = 0):
        """`faults` acts on every datagram out and in: a `LinkFaults` is one direction, so incoming
        datagrams get a twin with the same probabilities (and `faults`' blackouts hold both ways).
        Give `faults_in` (another `LinkFaults`, or None for a clean incoming side) to set it apart.
        `stream_rates_hz` overrides default rates by message name (e.g. ``{"HEARTBEAT": 10}``, for
        fast tests). `link_rate_bytes_s` paces everything sent like a radio of that capacity; None
        sends as fast as the socket takes them. `camera_quirks` makes the camera behave like the
        third-party cameras `CameraQuirks` describes (indexes from 1, padded photos, bare names, …)."""
        if time_scale <= 0:
            raise ValueError("time_scale must be positive")
        self.mode, self.address = parse_udp_url(url_or_port)
        self.mission = mission
        self.system_id = system_id
        self.camera_component = camera_component
        self.time_scale = time_scale
        self.faults = faults
        if faults_in == "mirror":
            faults_in = None if faults is None else LinkFaults(
                loss=faults.loss, duplicate=faults.duplicate, reorder=faults.reorder, seed=seed + 7919)
        self.faults_in = faults_in
        self.clock_offset_ns = int(round(clock_offset_s * 1e9))
        self.autopilot_type = autopilot
        self.vehicle_type = vehicle_type
        self.miss_capture_messages = frozenset(miss_capture_messages)
        """Announced image indexes whose CAMERA_IMAGE_CAPTURED is not broadcast (re-requests answer)."""
        self.quirks = camera_quirks or CameraQuirks()
        self._pad_rng = random.Random(seed + 104729)
        self._http: PhotoHttpServer | None = None
        self.link_rate_bytes_s = link_rate_bytes_s
        self._link_drops: list[tuple[float, float]] = []
        self._ftp = FtpServer(self._served_files, quirk_eof_offset_zero=ftp_quirk_eof_offset_zero,
                              quirk_foreign_session_after_read=ftp_quirk_foreign_session_after_read,
                              burst_packets=ftp_burst_packets, rng_seed=seed,
                              flavour=self.quirks.ftp_server, max_sessions=self.quirks.ftp_sessions)

        ap_rates = {"HEARTBEAT": 1.0, "SYS_STATUS": 1.0, "SYSTEM_TIME": 1.0, "BATTERY_STATUS": 1.0,
                    "GLOBAL_POSITION_INT": telemetry_rate_hz, "GPS_RAW_INT": telemetry_rate_hz,
                    "ATTITUDE": telemetry_rate_hz}
        ap_builders: dict[str, Callable[[], object]] = {
            "HEARTBEAT": self._autopilot_heartbeat, "SYS_STATUS": self._sys_status,
            "SYSTEM_TIME": self._system_time, "BATTERY_STATUS": self._battery_status,
            "GLOBAL_POSITION_INT": self._global_position_int, "GPS_RAW_INT": self._gps_raw_int,
            "ATTITUDE": self._attitude}
        if stream_extended_sys_state:
            ap_rates["EXTENDED_SYS_STATE"] = 1.0
            ap_builders["EXTENDED_SYS_STATE"] = self._extended_sys_state
        cam_rates = {"HEARTBEAT": 1.0, "CAMERA_CAPTURE_STATUS": 1.0}
        cam_builders = {"HEARTBEAT": self._camera_heartbeat, "CAMERA_CAPTURE_STATUS": self._camera_capture_status,
                        "CAMERA_INFORMATION": self._camera_information}
        for name, hz in (stream_rates_hz or {}).items():
            if name not in ap_builders and name not in cam_builders:
                raise ValueError(f"stream_rates_hz: {name!r} is not a message this vehicle streams")
            for rates, builders in ((ap_rates, ap_builders), (cam_rates, cam_builders)):
                if name in builders:
                    rates[name] = hz

        def ids(d: Mapping[str, object]) -> dict[int, object]:
            return {getattr(_M, f"MAVLINK_MSG_ID_{n}"): v for n, v in d.items()}

        self._autopilot = _Component(system_id, AUTOPILOT_COMPONENT, ids(ap_builders), ids(ap_rates))
        self._camera = _Component(system_id, camera_component, ids(cam_builders), ids(cam_rates))
        self._components = (self._autopilot, self._camera) if self.quirks.camera else (self._autopilot,)

        self._sock: socket.socket | None = None
        self._peer: tuple[str, int] | None = self.address if self.mode == "out" else None
        self._send_lock = threading.Lock()
        self._state_lock = threading.Lock()
        self._stop = threading.Event()
        self._disarmed = threading.Event()
        self._threads: list[threading.Thread] = []
        self._ftp_queue: queue.Queue[tuple[int, int, bytes]] = queue.Queue(maxsize=256)
        self._t0 = 0.0
        self._boot_monotonic = 0.0
        self._taken: list[_TakenCapture] = []
        self._files: dict[str, bytes] = {}
        self._captures_sent = 0
        self._link_free_at = 0.0
        self._counts = dict(sent=0, received=0, dropped_out=0, dropped_in=0, send_errors=0, bad_data=0,
                            ftp_requests=0, ftp_requests_overflowed=0)

    # -- lifecycle ---------------------------------------------------------------------------------
    def start(self) -> None:
        if self._sock is not None:
            raise RuntimeError("SimulatedUav.start: already started (a stopped vehicle cannot restart)")
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        sock.bind(self.address if self.mode == "in" else ("0.0.0.0", 0))
        sock.settimeout(0.05)
        self._sock = sock
        if self.quirks.file_url_form == "http":
            self._http = PhotoHttpServer(self._served_files).start()
        self._t0 = self._boot_monotonic = time.monotonic()
        for name, target in (("clock", self._clock_loop), ("rx", self._receive_loop), ("ftp", self._ftp_loop)):
            th = threading.Thread(target=target, name=f"sim-uav{self.system_id}-{name}", daemon=True)
            self._threads.append(th)
            th.start()
        log.info("simulated UAV %d %s %s:%d (local port %d), %d photos, time x%g", self.system_id,
                 "sending to" if self.mode == "out" else "listening on", *self.address,
                 self.local_address[1], len(self.mission.captures), self.time_scale)

    def stop(self, timeout: float = 2.0) -> None:
        self._stop.set()
        for th in self._threads:
            th.join(timeout)
        if self._http is not None:
            self._http.stop()
        if self._sock is not None:
            self._sock.close()

    def __enter__(self) -> "SimulatedUav":
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def wait_until_disarmed(self, timeout: float | None = None) -> bool:
        """True once the vehicle has disarmed at the end of its mission (False on timeout)."""
        return self._disarmed.wait(timeout)

    def link_drop(self, start_s: float, duration_s: float) -> None:
        """From mission time `start_s` for `duration_s` (mission seconds) nothing is sent or received."""
        with self._state_lock:
            self._link_drops.append((start_s, start_s + duration_s))

    # -- state -------------------------------------------------------------------------------------
    @property
    def local_address(self) -> tuple[str, int]:
        """The vehicle's own socket address (where the daemon's replies arrive)."""
        if self._sock is None:
            raise RuntimeError("SimulatedUav: not started")
        return self._sock.getsockname()

    @property
    def mission_time_s(self) -> float:
        return 0.0 if not self._t0 else (time.monotonic() - self._t0) * self.time_scale

    @property
    def armed(self) -> bool:
        return self.mission.armed_at(self.mission_time_s)

    @property
    def captures_taken(self) -> int:
        """Photos taken so far (their files are on the FTP server from that moment)."""
        with self._state_lock:
            return len(self._taken)

    @property
    def captures_sent(self) -> int:
        """CAMERA_IMAGE_CAPTURED messages handed to the link, resends included (faults may still lose them)."""
        with self._state_lock:
            return self._captures_sent

    @property
    def stats(self) -> UavLinkStats:
        with self._state_lock:
            return UavLinkStats(**self._counts)

    def _count(self, key: str, n: int = 1) -> None:
        with self._state_lock:
            self._counts[key] += n

    def _link_is_down(self) -> bool:
        t = self.mission_time_s
        with self._state_lock:
            return any(a <= t < b for a, b in self._link_drops)

    def _boot_ms(self) -> int:
        return int((time.monotonic() - self._boot_monotonic) * 1000)

    def _uav_time_ns(self) -> int:
        return time.time_ns() + self.clock_offset_ns

    def _served_files(self) -> Mapping[str, bytes]:
        with self._state_lock:
            return dict(self._files)

    # -- the link ----------------------------------------------------------------------------------
    def _send(self, component: _Component, msg) -> None:
        # Packing under the lock keeps each component's sequence numbers in wire order.
        with self._send_lock:
            self._transmit(msg.pack(component.mav))

    def _transmit(self, packet: bytes) -> None:
        if self._peer is None or self._sock is None or self._link_is_down():
            self._count("dropped_out")
            return
        datagrams = self.faults.apply(packet) if self.faults is not None else [packet]
        if not datagrams:
            self._count("dropped_out")
        self._put_on_wire(datagrams)

    def _flush_faults_out(self) -> None:
        """Release a datagram that `faults` held back for reordering, so it is late, never lost."""
        if self.faults is None:
            return
        with self._send_lock:
            held = self.faults.flush()
            if held and (self._peer is None or self._sock is None or self._link_is_down()):
                self._count("dropped_out", len(held))
                return
            self._put_on_wire(held)

    def _put_on_wire(self, datagrams: list[bytes]) -> None:
        assert self._sock is not None and self._peer is not None or not datagrams
        for d in datagrams:
            if self.link_rate_bytes_s:
                now = time.monotonic()
                if self._link_free_at > now:
                    time.sleep(self._link_free_at - now)
                self._link_free_at = max(now, self._link_free_at) + len(d) / self.link_rate_bytes_s
            try:
                self._sock.sendto(d, self._peer)
                self._count("sent")
            except OSError as e:
                self._count("send_errors")
                log.debug("simulated UAV: send failed: %s", e)

    def _receive_loop(self) -> None:
        sock = self._sock
        assert sock is not None
        while not self._stop.is_set():
            try:
                data, addr = sock.recvfrom(65535)
            except socket.timeout:
                if self.faults_in is not None:
                    self._deliver(self.faults_in.flush())
                continue
            except OSError as e:
                if not self._stop.is_set():
                    log.warning("simulated UAV: receive failed: %s", e)
                    self._stop.wait(0.1)
                continue
            if self._link_is_down() or (self.faults is not None and self.faults.in_blackout()):
                self._count("dropped_in")
                continue
            if self.mode == "in":
                self._peer = addr
            datagrams = self.faults_in.apply(data) if self.faults_in is not None else [data]
            if not datagrams:
                self._count("dropped_in")
            self._deliver(datagrams)

    def _deliver(self, datagrams: list[bytes]) -> None:
        for d in datagrams:
            self._count("received")
            # A fresh parser per datagram: a frame never spans UDP datagrams, so a truncated frame
            # must not swallow the start of the next datagram.
            parser = mavlink.MAVLink(None)
            parser.robust_parsing = True
            for msg in parser.parse_buffer(d) or ():
                try:
                    self._dispatch(msg)
                except Exception:
                    log.exception("simulated UAV: handling %s failed", msg.get_type())
            if parser.buf_len():
                self._count("bad_data")

    def _dispatch(self, msg) -> None:
        kind = msg.get_type()
        if kind == "BAD_DATA":
            self._count("bad_data")
        elif kind == "COMMAND_LONG":
            if msg.target_system in (0, self.system_id):
                self._on_command(msg)
        elif kind == "TIMESYNC":
            if msg.tc1 == 0:  # a request; tc1 != 0 is someone's reply
                self._send(self._autopilot, self._autopilot.mav.timesync_encode(self._uav_time_ns(), msg.ts1))
        elif kind == "FILE_TRANSFER_PROTOCOL" and self.quirks.camera:
            if msg.target_system in (0, self.system_id) and msg.target_component in (0, self.camera_component):
                try:
                    self._ftp_queue.put_nowait((msg.get_srcSystem(), msg.get_srcComponent(), bytes(msg.payload)))
                    self._count("ftp_requests")
                except queue.Full:
                    self._count("ftp_requests_overflowed")

    # -- commands ----------------------------------------------------------------------------------
    def _on_command(self, msg) -> None:
        addressed = next((c for c in self._components if c.id == msg.target_component), None)
        if addressed is None and msg.target_component != 0:
            return
        cmd = msg.command
        if cmd == _M.MAV_CMD_REQUEST_CAMERA_INFORMATION:
            cmd, msg_id = _M.MAV_CMD_REQUEST_MESSAGE, _M.MAVLINK_MSG_ID_CAMERA_INFORMATION
        elif cmd == _M.MAV_CMD_REQUEST_CAMERA_CAPTURE_STATUS:
            cmd, msg_id = _M.MAV_CMD_REQUEST_MESSAGE, _M.MAVLINK_MSG_ID_CAMERA_CAPTURE_STATUS
        else:
            msg_id = int(msg.param1)
        # Lenient routing, as ArduPilot forwards camera requests: a request to the autopilot about a
        # camera message is served by the camera; the answer still comes from whom was asked.
        owner = self._owner(msg_id, addressed)
        acker = addressed or owner or self._autopilot
        then: Callable[[], None] | None = None
        if cmd == _M.MAV_CMD_SET_MESSAGE_INTERVAL:
            result = self._set_interval(owner, msg_id, msg.param2)
        elif cmd == _M.MAV_CMD_REQUEST_MESSAGE and msg_id == _CAPTURED_ID:
            taken = self._taken_capture(int(msg.param2))
            result = _M.MAV_RESULT_ACCEPTED if taken else _M.MAV_RESULT_FAILED
            if taken:
                def then() -> None:
                    self._send_captured(taken)
        elif cmd == _M.MAV_CMD_REQUEST_MESSAGE:
            result = _M.MAV_RESULT_ACCEPTED if owner else _M.MAV_RESULT_UNSUPPORTED
            if owner:
                def then() -> None:
                    self._send(owner, owner.builders[msg_id]())
        else:
            result = _M.MAV_RESULT_UNSUPPORTED
        self._send(acker, acker.mav.command_ack_encode(msg.command, result, 0, 0,
                                                       msg.get_srcSystem(), msg.get_srcComponent()))
        if then is not None:
            then()

    def _owner(self, msg_id: int, addressed: _Component | None) -> _Component | None:
        if msg_id == _CAPTURED_ID:
            return self._camera
        if addressed is not None and msg_id in addressed.builders:
            return addressed
        return next((c for c in self._components if msg_id in c.builders), None)

    def _set_interval(self, owner: _Component | None, msg_id: int, interval_us: float) -> int:
        if owner is None:
            return _M.MAV_RESULT_UNSUPPORTED
        with self._state_lock:
            if interval_us < 0:
                owner.interval_s.pop(msg_id, None)
            elif interval_us == 0:
                if msg_id in owner.default_interval_s:
                    owner.interval_s[msg_id] = owner.default_interval_s[msg_id]
                else:
                    owner.interval_s.pop(msg_id, None)
            else:
                owner.interval_s[msg_id] = interval_us / 1e6
            owner.next_due.pop(msg_id, None)  # the new rate starts now
        log.debug("simulated UAV: message %d from component %d every %s s", msg_id, owner.id,
                  owner.interval_s.get(msg_id))
        return _M.MAV_RESULT_ACCEPTED

    # -- the clock: streams, flight, captures ------------------------------------------------------
    def _clock_loop(self) -> None:
        next_capture = 0
        captures = self.mission.captures
        while not self._stop.is_set():
            now = time.monotonic()
            t = self.mission_time_s
            while next_capture < len(captures) and captures[next_capture].t_s <= t:
                self._take_capture(next_capture, captures[next_capture])
                next_capture += 1
            if t >= self.mission.end_t_s and not self._disarmed.is_set():
                log.info("simulated UAV %d disarmed at mission time %.1f s", self.system_id, t)
                self._disarmed.set()
            wake = now + 0.05
            for comp in self._components:
                with self._state_lock:
                    due = [(m, iv) for m, iv in comp.interval_s.items() if comp.next_due.get(m, now) <= now]
                    for m, iv in due:
                        # Keep the phase, unless we fell more than a period behind.
                        comp.next_due[m] = max(comp.next_due.get(m, now) + iv, now)
                    wake = min([wake, *comp.next_due.values()])
                for m, _ in due:
                    self._send(comp, comp.builders[m]())
            self._flush_faults_out()
            if next_capture < len(captures):
                wake = min(wake, self._t0 + captures[next_capture].t_s / self.time_scale)
            self._stop.wait(max(0.0005, wake - time.monotonic()))

    def _take_capture(self, index: int, c: PlannedCapture) -> None:
        pose = self.mission.pose_at(c.t_s)
        lat = pose.lat_deg if c.lat_deg is None else c.lat_deg
        lon = pose.lon_deg if c.lon_deg is None else c.lon_deg
        alt = pose.alt_amsl_m if c.alt_amsl_m is None else c.alt_amsl_m
        rel = pose.rel_alt_m if c.rel_alt_m is None else c.rel_alt_m
        yaw = pose.yaw_deg if c.yaw_deg is None else c.yaw_deg
        announced = index + self.quirks.index_base
        taken = _TakenCapture(announced, c, self._boot_ms(), self._uav_time_ns() // 1000, round(lat * 1e7),
                              round(lon * 1e7), round(alt * 1000), round(rel * 1000),
                              euler_to_quaternion(c.roll_deg, c.pitch_deg, yaw), self._file_url(c, index))
        if not self.quirks.camera:
            return
        with self._state_lock:
            self._taken.append(taken)
            self._files[self.mission.file_path(c)] = self.quirks.served_bytes(index, c.data, self._pad_rng)
        if announced in self.miss_capture_messages:
            log.info("simulated UAV: photo %d taken, its CAMERA_IMAGE_CAPTURED deliberately not sent", announced)
            return
        self._send_captured(taken)

    def _file_url(self, c: PlannedCapture, order: int) -> str:
        form, path = self.quirks.file_url_form, self.mission.file_path(c)
        if form == "mftp":
            return self.mission.file_url(c, self.camera_component)
        if form == "mftp_nocomp":
            return f"mftp://{path}"
        if form == "absolute":
            return path
        if form == "bare":
            return c.name
        if form == "http":
            assert self._http is not None
            return self._http.url(path)
        return "" if order % 2 else c.name

    def served_photo(self, name: str) -> bytes | None:
        """The bytes the camera's card holds for photo `name` (padding included), once it is taken."""
        with self._state_lock:
            return next((d for p, d in self._files.items() if p.rsplit("/", 1)[-1] == name), None)

    def _taken_capture(self, index: int) -> _TakenCapture | None:
        with self._state_lock:
            if index == -1:  # MAVLink: -1 asks for the latest image
                return self._taken[-1] if self._taken else None
            order = index - self.quirks.index_base
            return self._taken[order] if 0 <= order < len(self._taken) else None

    def _send_captured(self, c: _TakenCapture) -> None:
        cam = self._camera
        self._send(cam, cam.mav.camera_image_captured_encode(
            c.time_boot_ms, c.time_utc_us, 1, c.lat_e7, c.lon_e7, c.alt_mm, c.rel_alt_mm, list(c.q),
            c.index, 1, c.file_url.encode()))
        with self._state_lock:
            self._captures_sent += 1

    # -- message builders (called on the clock or receive thread) ----------------------------------
    def _pose_now(self) -> tuple[float, Pose]:
        t = self.mission_time_s
        return t, self.mission.pose_at(t)

    def _autopilot_heartbeat(self):
        armed = self.armed
        base = _M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (ARMED_FLAG if armed else 0)
        status = _M.MAV_STATE_ACTIVE if armed else _M.MAV_STATE_STANDBY
        return self._autopilot.mav.heartbeat_encode(self.vehicle_type, self.autopilot_type, base,
                                                    3 if armed else 0, status)  # ArduCopter AUTO / STABILIZE

    def _camera_heartbeat(self):
        return self._camera.mav.heartbeat_encode(_M.MAV_TYPE_CAMERA, _M.MAV_AUTOPILOT_INVALID, 0, 0,
                                                 _M.MAV_STATE_ACTIVE)

    def _battery(self) -> tuple[int, int, int]:
        """(remaining %, voltage mV, current cA): a 4S pack draining 0.2 %/s while armed."""
        t = self.mission_time_s
        armed_s = max(0.0, min(t, self.mission.end_t_s) - self.mission.arm_t_s)
        remaining = max(0.0, 100.0 - 0.2 * armed_s)
        volts = 4 * (3.5 + 0.7 * remaining / 100.0)
        state = self.mission.landed_state_at(t)
        amps = 15.0 if state != _M.MAV_LANDED_STATE_ON_GROUND else (1.0 if self.armed else 0.4)
        return round(remaining), round(volts * 1000), round(amps * 100)

    def _sys_status(self):
        sensors = (_M.MAV_SYS_STATUS_SENSOR_3D_GYRO | _M.MAV_SYS_STATUS_SENSOR_3D_ACCEL
                   | _M.MAV_SYS_STATUS_SENSOR_3D_MAG | _M.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
                   | _M.MAV_SYS_STATUS_SENSOR_GPS)
        remaining, mv, ca = self._battery()
        return self._autopilot.mav.sys_status_encode(sensors, sensors, sensors, 250, mv, ca, remaining,
                                                     0, 0, 0, 0, 0, 0)

    def _battery_status(self):
        remaining, mv, ca = self._battery()
        cells = [mv // 4] * 4 + [65535] * 6
        return self._autopilot.mav.battery_status_encode(0, _M.MAV_BATTERY_FUNCTION_ALL, _M.MAV_BATTERY_TYPE_LIPO,
                                                         2500, cells, ca, -1, -1, remaining)

    def _system_time(self):
        return self._autopilot.mav.system_time_encode(self._uav_time_ns() // 1000, self._boot_ms())

    def _global_position_int(self):
        _, p = self._pose_now()
        vn, ve, vd = (max(-32767, min(32767, round(v * 100))) for v in p.velocity_ned_mps)
        return self._autopilot.mav.global_position_int_encode(
            self._boot_ms(), round(p.lat_deg * 1e7), round(p.lon_deg * 1e7), round(p.alt_amsl_m * 1000),
            round(p.rel_alt_m * 1000), vn, ve, vd, round(p.yaw_deg * 100) % 36000)

    def _gps_raw_int(self):
        _, p = self._pose_now()
        vn, ve, _vd = p.velocity_ned_mps
        cog = round(math.degrees(math.atan2(ve, vn)) * 100) % 36000
        return self._autopilot.mav.gps_raw_int_encode(
            self._uav_time_ns() // 1000, _M.GPS_FIX_TYPE_3D_FIX, round(p.lat_deg * 1e7), round(p.lon_deg * 1e7),
            round(p.alt_amsl_m * 1000), 70, 110, round(math.hypot(vn, ve) * 100), cog, 16)

    def _attitude(self):
        _, p = self._pose_now()
        yaw = math.radians((p.yaw_deg + 180.0) % 360.0 - 180.0)
        return self._autopilot.mav.attitude_encode(self._boot_ms(), 0.0, 0.0, yaw, 0.0, 0.0, 0.0)

    def _extended_sys_state(self):
        return self._autopilot.mav.extended_sys_state_encode(
            _M.MAV_VTOL_STATE_UNDEFINED, self.mission.landed_state_at(self.mission_time_s))

    def _camera_capture_status(self):
        t = self.mission_time_s
        caps = self.mission.captures
        busy = bool(caps) and caps[0].t_s <= t <= caps[-1].t_s
        taken = self.captures_taken
        count = taken + (self.quirks.count_failed_shots if taken else 0)
        return self._camera.mav.camera_capture_status_encode(
            self._boot_ms(), 3 if busy else 0, 0, 0.0, 0, self.mission.camera.capacity_mib, count)

    def _camera_information(self):
        cam = self.mission.camera

        def text32(s: str) -> list[int]:
            return list(s.encode()[:32].ljust(32, b"\0"))

        return self._camera.mav.camera_information_encode(
            self._boot_ms(), text32(cam.vendor), text32(cam.model), cam.firmware_version, cam.focal_length_mm,
            cam.sensor_width_mm, cam.sensor_height_mm, cam.resolution[0], cam.resolution[1], 0,
            _M.CAMERA_CAP_FLAGS_CAPTURE_IMAGE, 0, b"")

    # -- FTP -------------------------------------------------------------------------------------
    def _ftp_loop(self) -> None:
        """Serve requests as they come and stream bursts in between, one packet per turn each.

        `FtpServer` ends a burst itself when its session sees a newer request, so requests must be
        taken while a burst streams (a client stops a burst, or fills a gap, by sending one).
        """
        bursts: list[tuple[int, int, Iterator[bytes]]] = []
        while not self._stop.is_set():
            try:
                request = self._ftp_queue.get(timeout=0.1) if not bursts else self._ftp_queue.get_nowait()
            except queue.Empty:
                request = None
            if request is not None:
                sysid, compid, payload = request
                try:
                    replies = self._ftp.handle(payload)
                    if isinstance(replies, (list, tuple)):
                        for reply in replies:
                            self._send_ftp(sysid, compid, reply)
                    else:
                        bursts.append((sysid, compid, iter(replies)))
                except Exception:
                    log.exception("simulated UAV: FTP request failed")
                continue
            for burst in list(bursts):
                sysid, compid, packets = burst
                try:
                    self._send_ftp(sysid, compid, next(packets))
                except StopIteration:
                    bursts.remove(burst)
                except Exception:
                    log.exception("simulated UAV: FTP burst failed")
                    bursts.remove(burst)

    def _send_ftp(self, sysid: int, compid: int, reply: bytes) -> None:
        cam = self._camera
        body = bytes(reply)[:FTP_PAYLOAD_LEN].ljust(FTP_PAYLOAD_LEN, b"\0")
        self._send(cam, cam.mav.file_transfer_protocol_encode(0, sysid, compid, list(body)))


# -- command line ----------------------------------------------------------------------------------

def main(argv: Sequence[str] | None = None) -> int:
    """Fly a survey against a daemon: ``python -m slopemap.drivers.sim.uav --connect udpout:HOST:PORT``."""
    ap = argparse.ArgumentParser(prog="slopemap-sim-uav", description=main.__doc__)
    ap.add_argument("--connect", default="udpout:127.0.0.1:14550",
                    help="udpout:HOST:PORT (the daemon listens with udpin) or udpin:HOST:PORT")
    ap.add_argument("--photos", type=int, default=20)
    ap.add_argument("--time-scale", type=float, default=1.0)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--system-id", type=int, default=1)
    ap.add_argument("--camera-component", type=int, default=100)
    ap.add_argument("--generic", action="store_true", help="say MAV_AUTOPILOT_GENERIC, not ArduPilot")
    ap.add_argument("--no-extended-sys-state", action="store_true")
    ap.add_argument("--clock-offset", type=float, default=0.0, help="UAV clock minus host clock, seconds")
    ap.add_argument("--loss", type=float, default=0.0, help="packet loss probability, each direction")
    ap.add_argument("--duplicate", type=float, default=0.0)
    ap.add_argument("--reorder", type=float, default=0.0)
    ap.add_argument("--miss-capture", type=int, action="append", default=[], metavar="INDEX",
                    help="image index whose CAMERA_IMAGE_CAPTURED is not broadcast (repeatable)")
    ap.add_argument("--ftp-quirk-eof-offset-zero", action="store_true")
    ap.add_argument("--ftp-quirk-foreign-session", action="store_true")
    ap.add_argument("--ftp-server", choices=("ardupilot", "mavsdk"), default="ardupilot",
                    help="the camera's FTP server: mavsdk = one session, bursts paced to ~0.11 MB/s")
    ap.add_argument("--ftp-sessions", type=int, default=1, help="FTP sessions at once (ardupilot flavour)")
    ap.add_argument("--linger", type=float, default=None,
                    help="seconds to keep serving after disarm, then exit (default: until interrupted)")
    ap.add_argument("-v", "--verbose", action="store_true")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.INFO,
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")

    def faults(seed: int) -> LinkFaults | None:
        if not (args.loss or args.duplicate or args.reorder):
            return None
        return LinkFaults(loss=args.loss, duplicate=args.duplicate, reorder=args.reorder, seed=seed)

    uav = SimulatedUav(args.connect, survey_mission(args.photos, seed=args.seed), system_id=args.system_id,
                       camera_component=args.camera_component, time_scale=args.time_scale,
                       faults=faults(args.seed), faults_in=faults(args.seed + 1), clock_offset_s=args.clock_offset,
                       autopilot=_M.MAV_AUTOPILOT_GENERIC if args.generic else _M.MAV_AUTOPILOT_ARDUPILOTMEGA,
                       stream_extended_sys_state=not args.no_extended_sys_state,
                       miss_capture_messages=args.miss_capture,
                       ftp_quirk_eof_offset_zero=args.ftp_quirk_eof_offset_zero,
                       ftp_quirk_foreign_session_after_read=args.ftp_quirk_foreign_session, seed=args.seed,
                       camera_quirks=CameraQuirks(ftp_server=args.ftp_server, ftp_sessions=args.ftp_sessions))
    done = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: done.set())
    uav.start()
    try:
        while not done.is_set() and not uav.wait_until_disarmed(0.2):
            pass
        if not done.is_set():
            log.info("flight over: %d photos taken; serving FTP %s", uav.captures_taken,
                     "until interrupted" if args.linger is None else f"for {args.linger:g} s")
            done.wait(args.linger)
    finally:
        uav.stop()
        log.info("stopped: %s", uav.stats)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
