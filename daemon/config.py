"""The daemon's one TOML configuration file, parsed into typed dataclasses.

Parsing collects every problem instead of stopping at the first, because the person fixing a config
on a site computer wants the whole list at once. Each problem names its dotted key.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import re
import tomllib
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from slopemap.core.errors import SlopemapError
from slopemap.core.rotations import euler_to_matrix
from slopemap.drivers.imu.protocols import DEVICES as IMU_DEVICES
from slopemap.drivers.imu.protocols import PROTOCOLS
from slopemap.pipeline.confs import CONFS

from . import zenoh_auth
from .publisher import PublisherError, PublisherSettings, read_command_token

IMU_PROTOCOLS = tuple(PROTOCOLS)
COMPRESSIONS = ("zstd", "lz4", "none")
IMAGE_SOURCES = ("mavlink-ftp", "directory")
ZENOH_MODES = ("peer", "client", "router")


class ConfigError(SlopemapError):
    """The configuration is invalid; `problems` lists each one as ``key: what is wrong``."""

    def __init__(self, source: str, problems: list[str]):
        self.source = source
        self.problems = problems
        super().__init__(f"{source}: {len(problems)} problem(s):\n" + "\n".join(f"  {p}" for p in problems))


@dataclass(frozen=True)
class SiteConfig:
    name: str = "site"
    """Short site name; used in file names and the zenoh key prefix, so letters, digits, - and _."""
    description: str = ""


@dataclass(frozen=True)
class StorageConfig:
    data_dir: Path = Path("/var/lib/slopemap")
    split_seconds: float = 600.0
    """Start a new recording file after this long, so a crash or a corrupt disk costs one file at most."""
    split_mib: float = 256.0
    compression: str = "zstd"
    flush_interval_s: float = 1.0
    """Flush and fsync the open file this often: the most a power cut can lose."""
    max_disk_use_percent: float = 90.0
    min_free_mib: float = 500.0
    """Below this much free space recording refuses to start (retention keeps the disk above it)."""
    disk_low_mib: float = 2048.0
    """Below this much free space (at least `min_free_mib`) health says ``disk_low`` and a
    ``disk.low`` warning is logged: the operator's notice before the disk is full."""


@dataclass(frozen=True)
class ImuConfig:
    enabled: bool = True
    port: str = ""
    """Serial device, ideally a stable udev name such as /dev/slopemap-imu."""
    baud: int = 115200
    protocol: str = "auto"
    rate_hz: float = 0.0
    """Sample rate the device is set to; 0 means the protocol's usual rate (RT USB 100 Hz, BT 20 Hz)."""
    mounting_rotation_deg: tuple[float, float, float] = (0.0, 0.0, 0.0)
    """Roll, pitch, yaw (degrees) of the IMU in the machine frame: R_machine_imu = Rz(y) Ry(p) Rx(r)."""
    mounting_matrix: tuple[tuple[float, float, float], ...] | None = None
    """Alternatively the full 3x3 rotation IMU→machine, row-major; overrides mounting_rotation_deg."""
    reconnect_interval_s: float = 0.5
    stationary_window_s: float = 2.0
    stationary_gyro_dps: float = 0.5
    """Gyro standard deviation (deg/s) below which the machine counts as stationary."""
    stationary_accel_g: float = 0.01
    """Accelerometer-magnitude standard deviation (g) below which the machine counts as stationary."""


    def mounting(self):
        """The IMU→machine rotation matrix (3x3 numpy array) from whichever form the config gave."""
        if self.mounting_matrix is not None:
            return np.asarray(self.mounting_matrix, dtype=float)
        return euler_to_matrix(*self.mounting_rotation_deg)


@dataclass(frozen=True)
class MavlinkConfig:
    enabled: bool = False
    url: str = "udpin:127.0.0.1:14550"
    system_id: int = 254
    """Our own MAVLink system id as a ground station."""
    component_id: int = 190
    camera_component: int = 100
    # Restarts and clocks.
    open_flight_timeout_s: float = 1800.0
    """An armed/in-air flight whose UAV has not been heard for this long is closed as landed (at the
    last time it was heard), so its photos, record and processing go ahead; 0: never."""
    clock_offset_warn_s: float = 2.0
    """Host clock versus the autopilot's GPS time (SYSTEM_TIME) beyond which health warns (once)."""


@dataclass(frozen=True)
class ImagesConfig:
    source: str = "mavlink-ftp"
    directory: Path | None = None
    camera_calibration: Path | None = None
    """A camera file (JSON: width, height and OpenCV fx, fy, cx, cy, k1, k2, p1, p2) embedded in every
    flight record. Known intrinsics keep slopes exact: nadir photos constrain the focal length weakly."""
    ftp_sessions: int = 4
    """MAVLink FTP: photos downloaded at once, one FTP session each, where the camera gives that many
    (learnt at the first download: a one-session server such as MAVSDK's or ArduPilot's gets one)."""
    ftp_read_mode: str = "auto"
    """MAVLink FTP: ``burst`` (BurstReadFile), ``read`` (pipelined ReadFile) or ``auto`` (measure both
    on the first photos, keep the faster: a camera that paces its bursts answers reads far faster)."""
    downloads: int = 4
    """Photos fetched at once by the retriever (FTP sessions, HTTP requests or directory copies)."""
    slow_link_fallback_s: float = 0.0
    """After the landing, when the photos still to fetch would take longer than this over the link (at
    the rate measured so far) and `directory` is set, take them from `directory` (the card copied off
    or a mounted share) instead. 0: never."""


@dataclass(frozen=True)
class MachineConfig:
    marker_layout: Path | None = None
    climb_limit_deg: float = 20.0


PREVIEW_MIN_PERIOD_MAX_S = 3600.0
"""A preview less often than hourly is none during a flight: a larger value is a typo (or inf)."""


@dataclass(frozen=True)
class PipelineConfig:
    enabled: bool = True
    """Process each flight automatically once its flight record is written."""
    preset: str = "fast"
    """A named pipeline configuration (pipeline/confs.py): ``fast`` or ``accurate``."""
    prepare_features: bool = True
    """Describe each photo (SIFT) as it arrives during the flight, in a low-priority child process, so
    that after the landing the pipeline only matches and maps (daemon/feature_warmer.py)."""
    inflight: bool = True
    """With `prepare_features`: also match each photo against its footprint partners already seen and
    register it into a growing model during the flight (`pipeline.inflight`), so that after the
    landing only the last photos, a final bundle adjustment and the products remain. False: features
    only (the after-landing path)."""
    preview_every: int = 8
    """In-flight: publish a preview of the map (`flights/<id>/preview`) every this many photos."""
    preview_min_period_s: float = 10.0
    """In-flight: and at most once per this many seconds (0 to `PREVIEW_MIN_PERIOD_MAX_S`)."""
    # Restarts and hung children.
    max_attempts: int = 3
    """Processing attempts that crashed (the daemon or the child killed, or timed out) before the
    flight is `failed`."""
    timeout_base_s: float = 1800.0
    timeout_per_photo_s: float = 20.0
    """The child is killed after base + per-photo × photos seconds (counted as an attempt)."""

    def timeout_s(self, photos: int) -> float:
        return min(self.timeout_base_s + self.timeout_per_photo_s * photos, MAX_TIMEOUT_S)


@dataclass(frozen=True)
class ZenohConfig:
    enabled: bool = False
    mode: str = "peer"
    listen: tuple[str, ...] = ("tcp/127.0.0.1:7447",)
    connect: tuple[str, ...] = ()
    key_prefix: str = ""
    """Defaults to ``slopemap/<site.name>``."""
    multicast_scouting: bool = False
    tls_root_ca_certificate: Path | None = None
    """CA that signed the other side's certificate (the router's, or the monitors' with tls_mtls)."""
    tls_certificate: Path | None = None
    """The daemon's own PEM certificate for ``tls/`` endpoints."""
    tls_private_key: Path | None = None
    tls_mtls: bool = False
    """Require a client certificate signed by the CA from everyone who connects."""
    command_token_file: Path | None = None
    """File holding the shared secret for commands (reprocess); without it every command is refused."""
    config_file: Path | None = None
    """Optional zenoh JSON5 config applied first (zenoh's own settings); ours is written over it."""
    access_control: bool = False
    """Apply our zenoh ``access_control`` rules (daemon/zenoh_auth.py) on this session: only `identity`
    publishes and declares queryables under the prefix, `operators` subscribe and query, `commanders`
    may also query ``commands/**``; everyone else is refused by zenoh itself."""
    identity: str = ""
    """This daemon's identity: its certificate's common name (mTLS) or its usrpwd user name."""
    operators: tuple[str, ...] = ()
    commanders: tuple[str, ...] = ()
    usrpwd_file: Path | None = None
    """Our own ``user:password`` (one line, mode 600) for zenoh's user-password authentication."""
    usrpwd_dictionary_file: Path | None = None
    """Who may connect to us: one ``user:password`` per line (mode 600); without it no password is asked."""
    allow_insecure: bool = False
    """Listen beyond loopback without TLS, authentication or access control anyway (a warning at start)."""


@dataclass(frozen=True)
class SimConfig:
    """Only for the simulated site: the daemon starts the simulated IMU itself."""

    imu: bool = False
    imu_protocol: str = "rt-usb"
    imu_link: str = ""
    """Path of the symlink to the simulated IMU's pty (what ``imu.port`` points at)."""
    roll_deg: float = 3.0
    pitch_deg: float = -7.0
    yaw_deg: float = 30.0


@dataclass(frozen=True)
class Config:
    site: SiteConfig = field(default_factory=SiteConfig)
    storage: StorageConfig = field(default_factory=StorageConfig)
    imu: ImuConfig = field(default_factory=ImuConfig)
    mavlink: MavlinkConfig = field(default_factory=MavlinkConfig)
    images: ImagesConfig = field(default_factory=ImagesConfig)
    machine: MachineConfig = field(default_factory=MachineConfig)
    pipeline: PipelineConfig = field(default_factory=PipelineConfig)
    zenoh: ZenohConfig = field(default_factory=ZenohConfig)
    sim: SimConfig = field(default_factory=SimConfig)
    source: str = "<defaults>"
    digest: str = ""
    """SHA-256 of the config file's bytes, recorded in every MCAP file."""

    @property
    def key_prefix(self) -> str:
        return self.zenoh.key_prefix or f"slopemap/{self.site.name}"


_SECTIONS = {f.name: f.type for f in dataclasses.fields(Config) if f.name not in ("source", "digest")}


def _type_name(tp) -> str:
    names = {bool: "a boolean", int: "an integer", float: "a number", str: "a string", Path: "a path string"}
    return names.get(tp, getattr(tp, "__name__", str(tp)))


def _convert(value, tp, key: str, problems: list[str]):
    """Check `value` against the annotation `tp`; return the converted value or None (problem noted)."""
    origin = typing.get_origin(tp)
    if origin in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        return _convert(value, args[0], key, problems)
    if origin is tuple:
        args = typing.get_args(tp)
        if not isinstance(value, list):
            problems.append(f"{key}: expected an array, got {type(value).__name__} {value!r}")
            return None
        if len(args) == 2 and args[1] is Ellipsis:
            items = [_convert(v, args[0], f"{key}[{i}]", problems) for i, v in enumerate(value)]
        else:
            if len(value) != len(args):
                problems.append(f"{key}: expected an array of {len(args)} items, got {len(value)}")
                return None
            items = [_convert(v, a, f"{key}[{i}]", problems) for i, (v, a) in enumerate(zip(value, args))]
        return None if any(i is None for i in items) else tuple(items)
    if tp is bool:
        if isinstance(value, bool):
            return value
    elif tp is int:
        if isinstance(value, int) and not isinstance(value, bool):
            return value
    elif tp is float:
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            if math.isfinite(value):
                return float(value)
            problems.append(f"{key}: expected a finite number, got {value!r}")
            return None
    elif tp is str:
        if isinstance(value, str):
            return value
    elif tp is Path:
        if isinstance(value, str) and value:
            return Path(value)
    problems.append(f"{key}: expected {_type_name(tp)}, got {type(value).__name__} {value!r}")
    return None


def _section(cls, data, name: str, problems: list[str]):
    if not isinstance(data, dict):
        problems.append(f"{name}: expected a table, got {type(data).__name__}")
        return cls()
    hints = typing.get_type_hints(cls)
    known = {f.name for f in dataclasses.fields(cls)}
    for k in data:
        if k not in known:
            problems.append(f"{name}.{k}: unknown key (known keys: {', '.join(sorted(known))})")
    kwargs = {}
    for k in known & data.keys():
        v = _convert(data[k], hints[k], f"{name}.{k}", problems)
        if v is not None:
            kwargs[k] = v
    return cls(**kwargs)


def rotation_problem(m) -> str | None:
    """Why the 3x3 `m` is not a proper rotation, or None when it is one."""
    a = np.asarray(m, dtype=float)
    if a.shape != (3, 3):
        return f"expected 3 rows of 3 numbers, got shape {a.shape}"
    err = float(np.abs(a @ a.T - np.eye(3)).max())
    if err > 1e-4:
        return f"rows are not orthonormal (max |M·Mᵀ − I| = {err:.3g})"
    det = float(np.linalg.det(a))
    if det < 0:
        return "determinant is −1: a reflection, not a rotation (check an axis sign)"
    return None


MAX_TIMEOUT_S = 365 * 86400.0


def _validate_restart_keys(cfg: Config, problems: list[str]) -> None:
    p, m = cfg.pipeline, cfg.mavlink
    if p.max_attempts < 1:
        problems.append(f"pipeline.max_attempts: must be at least 1, got {p.max_attempts}")
    if p.timeout_base_s <= 0:
        problems.append(f"pipeline.timeout_base_s: must be positive, got {p.timeout_base_s}")
    for key, val in (("pipeline.timeout_per_photo_s", p.timeout_per_photo_s),
                     ("mavlink.open_flight_timeout_s", m.open_flight_timeout_s),
                     ("mavlink.clock_offset_warn_s", m.clock_offset_warn_s)):
        if val < 0:
            problems.append(f"{key}: must be 0 or positive, got {val}")
    # The timeouts become threading.Timer intervals: past TIMEOUT_MAX the timer thread dies.
    for key, val in (("pipeline.timeout_base_s", p.timeout_base_s), ("pipeline.timeout_per_photo_s",
                     p.timeout_per_photo_s), ("mavlink.open_flight_timeout_s", m.open_flight_timeout_s)):
        if val > MAX_TIMEOUT_S:
            problems.append(f"{key}: at most {MAX_TIMEOUT_S:.0f} s (a year), got {val}")


MAX_RATE_HZ = 2000.0
"""Above any IMU the protocols speak (VectorNav: 800 Hz); the stillness windows are sized from it."""
BAUD_RANGE = (50, 4_000_000)
"""Linux's named serial rates run from B50 to B4000000; outside them termios refuses (a huge value
used to kill the reader thread with an OverflowError)."""
MAVLINK_NET_SCHEMES = ("udpin", "udpout", "udp", "tcp", "tcpin", "udpbcast")
"""What the daemon's MAVLink connection opens (drivers/mavlink/connection.py `parse_url`), as SCHEME:HOST:PORT."""


def baud_problem(baud: int) -> str | None:
    lo, hi = BAUD_RANGE
    if not lo <= baud <= hi:
        return f"must be a serial rate within {lo}..{hi:,} (e.g. 115200), got {baud}"
    return None


def _port_problem(text: str) -> str | None:
    if not text.isdigit() or not 1 <= int(text) <= 65535:
        return f"port {text!r} is not a number within 1..65535"
    return None


def mavlink_url_problem(url: str) -> str | None:
    """Why the daemon's MAVLink connection could not open `url` (None when it can)."""
    from slopemap.drivers.mavlink.connection import parse_url

    try:
        _device, opts = parse_url(url)
    except ValueError as e:
        return str(e)
    scheme, _, rest = url.partition(":")
    if scheme in MAVLINK_NET_SCHEMES:
        host, sep, port = rest.rpartition(":")
        if not sep or not host:
            return f"MAVLink URL {url!r}: expected {scheme}:HOST:PORT"
        return _port_problem(port)
    if "baud" in opts:
        return baud_problem(opts["baud"])
    return None


def _endpoint_port_problem(ep: str) -> str | None:
    """A zenoh PROTO/HOST:PORT endpoint's port (the rest is checked with the zenoh settings)."""
    proto, _, addr = ep.partition("/")
    if proto not in ("tcp", "udp", "tls", "quic") or ":" not in addr:
        return None
    return _port_problem(addr.rpartition(":")[2].split("#")[0])


def _validate_mavlink(m: MavlinkConfig, problems: list[str]) -> None:
    if (why := mavlink_url_problem(m.url)) is not None:
        problems.append(f"mavlink.url: {why}")
    if not 1 <= m.system_id <= 255:
        problems.append(f"mavlink.system_id: must be within 1..255, got {m.system_id}")
    # 0 is MAV_COMP_ID_ALL (broadcast): a sender needs an id of its own.
    if not 1 <= m.component_id <= 255:
        problems.append(f"mavlink.component_id: must be within 1..255, got {m.component_id}")
    # 0 would address every component (MAV_COMP_ID_ALL): re-requests and FTP need the camera's own id.
    if not 1 <= m.camera_component <= 255:
        problems.append(f"mavlink.camera_component: must be within 1..255, got {m.camera_component}")


def _validate_durations(cfg: Config, problems: list[str]) -> None:
    """Every duration (a key ending in _s or _seconds) at most a year: they become sleeps and timers, which fail
    past their C limits ("timestamp too large", TIMEOUT_MAX)."""
    for name in _SECTIONS:
        section = getattr(cfg, name)
        for f in dataclasses.fields(section):
            val = getattr(section, f.name)
            if f.name.endswith(("_s", "_seconds")) and isinstance(val, float) and val > MAX_TIMEOUT_S \
                    and f"{name}.{f.name}" not in _TIMEOUT_KEYS:
                problems.append(f"{name}.{f.name}: at most {MAX_TIMEOUT_S:.0f} s (a year), got {val}")


def _validate_pipeline(p: PipelineConfig, problems: list[str]) -> None:
    if p.preset not in CONFS:
        problems.append(f"pipeline.preset: expected one of {', '.join(sorted(CONFS))}, got {p.preset!r}")
    if p.preview_every < 1:
        problems.append(f"pipeline.preview_every: must be at least 1 photo, got {p.preview_every}")
    if not 0 <= p.preview_min_period_s <= PREVIEW_MIN_PERIOD_MAX_S:  # NaN and inf fail too
        problems.append(f"pipeline.preview_min_period_s: must be 0 to {PREVIEW_MIN_PERIOD_MAX_S:g} seconds, "
                        f"got {p.preview_min_period_s}")


_TIMEOUT_KEYS = ("pipeline.timeout_base_s", "pipeline.timeout_per_photo_s", "mavlink.open_flight_timeout_s")
"""Durations `_validate_restart_keys` already bounds (with its own message)."""


FTP_READ_MODES = ("auto", "burst", "read")


def _images_problems(im: ImagesConfig) -> list[str]:
    problems = []
    if im.source not in IMAGE_SOURCES:
        problems.append(f"images.source: expected one of {', '.join(IMAGE_SOURCES)}, got {im.source!r}")
    if im.source == "directory" and im.directory is None:
        problems.append("images.directory: missing; required when images.source = \"directory\"")
    if not 1 <= im.ftp_sessions <= 16:
        problems.append(f"images.ftp_sessions: must be within 1..16, got {im.ftp_sessions}")
    if im.ftp_read_mode not in FTP_READ_MODES:
        problems.append(f"images.ftp_read_mode: expected one of {', '.join(FTP_READ_MODES)}, got {im.ftp_read_mode!r}")
    if not 1 <= im.downloads <= 16:
        problems.append(f"images.downloads: must be within 1..16, got {im.downloads}")
    if not 0 <= im.slow_link_fallback_s <= MAX_TIMEOUT_S:
        problems.append(f"images.slow_link_fallback_s: must be 0 (never) or a positive number of seconds, "
                        f"got {im.slow_link_fallback_s}")
    elif im.slow_link_fallback_s and im.directory is None:
        problems.append("images.slow_link_fallback_s: needs images.directory (where the photos are taken from instead)")
    return problems


def _validate(cfg: Config, present: dict, problems: list[str]) -> None:
    if not re.fullmatch(r"[A-Za-z0-9_-]+", cfg.site.name):
        problems.append(f"site.name: expected letters, digits, '-' or '_', got {cfg.site.name!r}")
    st = cfg.storage
    for key, val, lo in (("split_seconds", st.split_seconds, 1.0), ("split_mib", st.split_mib, 1.0),
                         ("flush_interval_s", st.flush_interval_s, 0.05), ("min_free_mib", st.min_free_mib, 0.0),
                         ("disk_low_mib", st.disk_low_mib, 0.0)):
        if val < lo:
            problems.append(f"storage.{key}: must be at least {lo}, got {val}")
    if not 1 <= st.max_disk_use_percent <= 100:
        problems.append(f"storage.max_disk_use_percent: must be within 1..100, got {st.max_disk_use_percent}")
    if st.compression not in COMPRESSIONS:
        problems.append(f"storage.compression: expected one of {', '.join(COMPRESSIONS)}, got {st.compression!r}")
    imu = cfg.imu
    if imu.enabled and not imu.port:
        problems.append("imu.port: missing; the serial device of the IMU (e.g. /dev/slopemap-imu) is required "
                        "when imu.enabled is true")
    if imu.protocol not in IMU_PROTOCOLS:
        problems.append(f"imu.protocol: expected one of {', '.join(IMU_PROTOCOLS)}, got {imu.protocol!r}")
    if imu.rate_hz < 0:
        problems.append(f"imu.rate_hz: must be 0 (the protocol's usual rate) or positive, got {imu.rate_hz}")
    if (why := baud_problem(imu.baud)) is not None:
        problems.append(f"imu.baud: {why}")
    if imu.rate_hz > MAX_RATE_HZ:
        problems.append(f"imu.rate_hz: at most {MAX_RATE_HZ:g} Hz, got {imu.rate_hz}")
    if imu.mounting_matrix is not None:
        why = rotation_problem(imu.mounting_matrix)
        if why:
            problems.append(f"imu.mounting_matrix: not a rotation: {why}")
    for k in ("reconnect_interval_s", "stationary_window_s", "stationary_gyro_dps", "stationary_accel_g"):
        if getattr(imu, k) <= 0:
            problems.append(f"imu.{k}: must be positive, got {getattr(imu, k)}")
    problems.extend(_images_problems(cfg.images))
    _validate_restart_keys(cfg, problems)
    _validate_pipeline(cfg.pipeline, problems)
    if cfg.zenoh.mode not in ZENOH_MODES:
        problems.append(f"zenoh.mode: expected one of {', '.join(ZENOH_MODES)}, got {cfg.zenoh.mode!r}")
    _validate_mavlink(cfg.mavlink, problems)
    if not 0 < cfg.machine.climb_limit_deg < 90:
        problems.append(f"machine.climb_limit_deg: must be between 0 and 90 degrees (exclusive), got "
                        f"{cfg.machine.climb_limit_deg}")
    _validate_durations(cfg, problems)
    for key in ("listen", "connect"):
        for ep in getattr(cfg.zenoh, key):
            if (why := _endpoint_port_problem(ep)) is not None:
                problems.append(f"zenoh.{key}: {ep!r}: {why}")
    if cfg.sim.imu_protocol not in IMU_DEVICES:
        problems.append(f"sim.imu_protocol: expected one of {', '.join(IMU_DEVICES)}, got {cfg.sim.imu_protocol!r}")
    if cfg.sim.imu and not cfg.sim.imu_link:
        problems.append("sim.imu_link: missing; the path the simulated IMU's pty is linked at")
    if cfg.sim.imu and cfg.sim.imu_link and imu.port and cfg.sim.imu_link != imu.port:
        problems.append(f"sim.imu_link: {cfg.sim.imu_link!r} differs from imu.port {imu.port!r}; "
                        "the daemon would not read the simulated IMU")


def _parse(data: dict, source: str, digest: str, problems: list[str]) -> Config:
    """A `Config` from parsed TOML, every problem appended to `problems` (a bad key keeps its default)."""
    sections = {}
    for name in data:
        if name not in _SECTIONS:
            problems.append(f"{name}: unknown section (known sections: {', '.join(_SECTIONS)})")
    for name in _SECTIONS:
        cls = typing.get_type_hints(Config)[name]
        sections[name] = _section(cls, data.get(name, {}), name, problems)
    cfg = Config(**sections, source=source, digest=digest)
    _validate(cfg, data, problems)
    return cfg


def parse_config(data: dict, source: str = "<dict>", digest: str = "") -> Config:
    """Build a `Config` from parsed TOML; raise `ConfigError` listing every problem."""
    problems: list[str] = []
    cfg = _parse(data, source, digest, problems)
    if problems:
        raise ConfigError(source, problems)
    return cfg


def load_config(path: str | Path) -> Config:
    """Read and validate a TOML config file and the files it names (their content too); relative paths
    inside it are relative to the file. Every problem is listed at once, the files' with the keys'.

    `slopemap check-config` and `slopemap run` both call this: a config that fails here never starts.
    """
    path = Path(path)
    try:
        raw = path.read_bytes()
    except OSError as e:
        raise ConfigError(str(path), [f"cannot read the file: {e.strerror or e}"]) from e
    try:
        data = tomllib.loads(raw.decode("utf-8"))
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as e:
        raise ConfigError(str(path), [f"not valid TOML: {e}"]) from e
    problems: list[str] = []
    cfg = _resolve_paths(_parse(data, str(path), hashlib.sha256(raw).hexdigest(), problems), path.absolute().parent)
    problems += file_problems(cfg)
    if problems:
        raise ConfigError(str(path), problems)
    return cfg


def file_problems(cfg: Config) -> list[str]:
    """What is wrong with the files the config names: missing, or content the daemon could not use."""
    problems = []
    if cfg.machine.marker_layout is not None:
        problems += _layout_problems(cfg.machine.marker_layout)
    if cfg.images.camera_calibration is not None:
        problems += _calibration_problems(cfg.images.camera_calibration)
    d = cfg.images.directory
    if cfg.images.source == "directory" and d is not None and d.exists() and not d.is_dir():
        problems.append(f"images.directory: {str(d)!r} is not a folder")
    if cfg.zenoh.enabled:
        problems += _zenoh_problems(cfg)
    return problems


def _zenoh_problems(cfg: Config) -> list[str]:
    """The zenoh settings', files' and exposure's problems, each on its own (an unreadable token must
    not hide a missing certificate): every missing or unsafe file is listed."""
    z = cfg.zenoh
    files = zenoh_auth.file_problems(z)
    bad = {p.split(":", 1)[0] for p in files}
    out = PublisherSettings.config_problems(dataclasses.replace(cfg, zenoh=dataclasses.replace(
        z, command_token_file=None, usrpwd_file=None)))
    # `_validate` says the mode, zenoh on or off; `file_problems` already said why a file is unusable
    out = [p for p in out if p.split(":", 1)[0] not in bad | {"zenoh.mode"}]
    out += files + zenoh_auth.exposure_problems(z)
    if z.command_token_file is not None and "zenoh.command_token_file" not in bad:
        try:
            read_command_token(z.command_token_file)
        except PublisherError as e:
            out.append(str(e))
    if z.usrpwd_file is not None and "zenoh.usrpwd_file" not in bad:
        try:
            zenoh_auth.read_usrpwd(z.usrpwd_file)
        except (OSError, ValueError) as e:
            out.append(f"zenoh.usrpwd_file: {e}")
    return out



def _layout_problems(layout: Path) -> list[str]:
    """The layout file parsed as the pipeline will parse it (pipeline/markers_layout.py)."""
    from slopemap.pipeline.errors import PipelineError
    from slopemap.pipeline.markers_layout import load_marker_layout

    if not layout.is_file():
        return [f"machine.marker_layout: no such file {str(layout)!r}"]
    try:
        load_marker_layout(layout)
    except PipelineError as e:
        return [f"machine.marker_layout: {e}"]
    return []


def _calibration_problems(calib: Path) -> list[str]:
    """The camera file parsed as the pipeline will parse it (pipeline/source.py `camera_from_dict`)."""
    from slopemap.pipeline.errors import PipelineError
    from slopemap.pipeline.source import camera_from_dict

    try:
        doc = json.loads(calib.read_text(encoding="utf-8"))
    except OSError:
        return [f"images.camera_calibration: no such file {str(calib)!r}"]
    except ValueError as e:
        return [f"images.camera_calibration: {str(calib)!r} is not valid JSON: {e}"]
    if not isinstance(doc, dict):
        return [f"images.camera_calibration: {str(calib)!r}: expected a JSON object, got a {type(doc).__name__}"]
    try:
        camera_from_dict(doc, repr(str(calib)))
    except PipelineError as e:
        return [f"images.camera_calibration: {e}"]
    except (TypeError, ValueError) as e:
        return [f"images.camera_calibration: {str(calib)!r}: {e}"]
    return []


def _resolve_paths(cfg: Config, base: Path) -> Config:
    def fix(p: Path | None) -> Path | None:
        return None if p is None or p.is_absolute() else (base / p)

    storage = dataclasses.replace(cfg.storage, data_dir=fix(cfg.storage.data_dir) or cfg.storage.data_dir)
    images = dataclasses.replace(cfg.images, directory=fix(cfg.images.directory) or cfg.images.directory,
                                 camera_calibration=fix(cfg.images.camera_calibration)
                                 or cfg.images.camera_calibration)
    machine = dataclasses.replace(cfg.machine,
                                  marker_layout=fix(cfg.machine.marker_layout) or cfg.machine.marker_layout)
    z = cfg.zenoh
    zenoh = dataclasses.replace(z, **{k: fix(getattr(z, k)) or getattr(z, k) for k in (
        "tls_root_ca_certificate", "tls_certificate", "tls_private_key", "command_token_file", "config_file",
        "usrpwd_file", "usrpwd_dictionary_file")})
    return dataclasses.replace(cfg, storage=storage, images=images, machine=machine, zenoh=zenoh)
