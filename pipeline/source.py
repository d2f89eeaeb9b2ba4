"""Pipeline input: a flight record (`flight.mcap`) or a folder of photos with the attitude given by hand.

Either way the result is a `FlightInput`: the photos on disk with their capture priors (GPS, camera
attitude), a guess of the camera intrinsics, the machine attitude with its uncertainty and a `moved`
flag, and the marker layout. Everything later stages need, nothing they have to look up again.

Machine attitude from a flight record: roll and pitch are the mean gravity direction over the
stationary stretch of the machine's IMU that covers the photos (recomputed from the raw `/imu` samples
with the mounting rotation; the daemon's recorded `/imu/attitude` gravity is the fallback and a
cross-check), yaw is the AHRS heading (magnetometer, against magnetic north) when the samples carry a
magnetic field, else 0 (the machine's heading). Where {W}'s north finally comes from (the photos' GPS,
the declination, …) is the correction's decision (`correct.decide_north`). No stationary stretch during the photos is
a refusal; a machine that moved between stationary stretches is a warning (`moved`), and the stretch
covering most photos is used.

Camera file (TOML or JSON; `--camera`, `images.camera_calibration`), the README's words::

    width = 1600                # pixels of the calibrated mode
    height = 1200
    # then one of:
    opencv = {fx = 1400.0, fy = 1400.0, cx = 799.5, cy = 599.5, k1 = 0.0, k2 = 0.0, p1 = 0.0, p2 = 0.0}
    model = "OPENCV"            # a COLMAP camera model (default OPENCV), with
    params = [fx, fy, cx, cy, k1, k2, p1, p2]   # the model's COLMAP parameter order
    focal_px = 1400.0           # (cx, cy optional: centred)
    focal_length_mm = 8.8       # with sensor_width_mm = 13.2 (principal point centred)

Values must be finite, focal lengths positive. Photos of another size are the calibration's scaled
centre crop (`_fit_to_photos`).
"""

from __future__ import annotations

import json
import logging
import math
import os
import tomllib
import zlib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..core import flight_record as fr
from ..core import geodesy
from ..core.images import DEFAULT_MAX_PIXELS, ImageCheckError, image_problem, image_size
from ..core.rotations import roll_pitch_from_gravity
from ..core.stillness import StillnessCriteria, gravity_angles, still_samples, still_windows
from ..drivers.imu.attitude import AttitudeEstimator
from ..drivers.imu.sample import ImuSample
from .correct import MACHINE_DISTURBANCE_SIGMA_DEG
from .errors import AttitudeError, InputError
from .markers_layout import MarkerLayout, load_marker_layout, parse_marker_layout

log = logging.getLogger(__name__)

__all__ = ["AttitudeInput", "CameraPrior", "FlightInput", "ImageRecord", "attitude_from_imu",
           "check_jpeg", "enu_from_geodetic", "from_image_folder", "geodetic_from_enu", "load_camera_file",
           "read_flight_record"]

# GPS → {W} metres: the WGS 84 ellipsoid's local plane, the one the GIS products declare (`core.geodesy`).
enu_from_geodetic = geodesy.enu_from_geodetic
geodetic_from_enu = geodesy.geodetic_from_enu
MAGNETIC_YAW_SIGMA_DEG = MACHINE_DISTURBANCE_SIGMA_DEG
"""1σ of a compass yaw on the machine (steel and motors nearby): the correction's own figure."""
IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".tif", ".tiff")


@dataclass(frozen=True)
class ImageRecord:
    name: str
    """File name inside `FlightInput.images_dir` (what COLMAP calls the image)."""
    index: int
    time_ns: int | None = None
    lat_deg: float | None = None
    lon_deg: float | None = None
    alt_amsl_m: float | None = None
    rel_alt_m: float | None = None
    q_wxyz: tuple[float, float, float, float] | None = None
    """Camera attitude in local NED as CAMERA_IMAGE_CAPTURED reports it."""

    @property
    def has_gps(self) -> bool:
        return self.lat_deg is not None and self.lon_deg is not None and self.alt_amsl_m is not None \
            and all(math.isfinite(v) for v in (self.lat_deg, self.lon_deg, self.alt_amsl_m)) \
            and not (self.lat_deg == 0.0 and self.lon_deg == 0.0)


@dataclass(frozen=True)
class CameraPrior:
    model: str
    width: int
    height: int
    params: tuple[float, ...]
    source: str
    """Where the focal length came from: "camera_file", "calibration" (the record's), "xmp" (DJI's
    calibrated focal), "camera_information" (MAVLink), "exif_sensor_table", "exif_focal_plane",
    "exif_35mm" (`intrinsics`), or "default" (the 1.2 × long side guess)."""
    known: bool
    """True when the parameters come from a calibration or the camera itself (not a guess)."""

    @property
    def focal_px(self) -> float:
        return float(self.params[0])

    def to_json_dict(self) -> dict:
        return {"model": self.model, "width": self.width, "height": self.height, "params": list(self.params),
                "source": self.source, "known": self.known}


@dataclass(frozen=True)
class AttitudeInput:
    roll_deg: float
    pitch_deg: float
    yaw_deg: float
    roll_std_deg: float | None
    """Uncertainty of the mean roll (not the per-sample spread), degrees; None when given by hand."""
    pitch_std_deg: float | None
    yaw_std_deg: float | None
    yaw_reference: str
    """"north" (yaw from the magnetometer/AHRS: counter-clockwise from magnetic north, the NWU convention the
    AHRS uses), "machine" (yaw 0: the machine's heading is the reference), "given" (by hand)."""
    source: str
    """"imu" (recomputed from /imu), "recorded" (/imu/attitude), "manual"."""
    stationary_s: float = 0.0
    samples: int = 0
    moved: bool = False
    warnings: tuple[str, ...] = ()
    segments: tuple[dict, ...] = ()
    """Every stationary stretch found: start/end, roll/pitch, photos it covers."""

    def to_json_dict(self) -> dict:
        d = dict(self.__dict__)
        d["warnings"] = list(self.warnings)
        d["segments"] = list(self.segments)
        return d


@dataclass
class FlightInput:
    flight_id: str
    images_dir: Path
    images: list[ImageRecord]
    camera: CameraPrior
    attitude: AttitudeInput
    layout: MarkerLayout | None
    """None: no marker layout (a survey without the machine); the map is then scaled from GPS."""
    climb_limit_deg: float | None = None
    source: str = "images"
    warnings: list[str] = field(default_factory=list)
    skipped_images: list[dict] = field(default_factory=list)
    """Photos left out, each {"name", "reason"} (corrupt JPEG, CRC mismatch, unreadable)."""
    metadata: dict = field(default_factory=dict)

    @property
    def has_gps(self) -> bool:
        return sum(im.has_gps for im in self.images) >= max(3, len(self.images) // 2)

    def local_positions(self, vertical: str = "mean") -> tuple[np.ndarray, np.ndarray]:
        """(names mask, (N, 3) positions) in a local east-north-up frame [m] around the mean fix (`geo_origin`).

        Heights are the relative (barometric) altitude when every photo with GPS has one (DJI XMP
        RelativeAltitude, MAVLink relative_alt): decimetres between photos, where GPS altitude wanders
        by metres. Only differences are used, so the two kinds are never mixed. `vertical`: "mean" puts
        z = 0 at the photos' mean height; "datum" keeps the heights' own zero (`height_datum`): a camera
        at relative altitude h has z = h (the take-off point is z = 0), or z = its GPS altitude.
        """
        ok = np.array([im.has_gps for im in self.images])
        if not ok.any():
            return ok, np.zeros((0, 3))
        lat = np.array([im.lat_deg for im in self.images if im.has_gps])
        lon = np.array([im.lon_deg for im in self.images if im.has_gps])
        alt = np.array([im.alt_amsl_m for im in self.images if im.has_gps])
        rel = [im.rel_alt_m for im in self.images if im.has_gps]
        if all(r is not None and math.isfinite(r) for r in rel):
            alt = np.array(rel, dtype=float)
        alt0 = alt.mean() if vertical == "mean" else 0.0
        en = enu_from_geodetic(lat, lon, float(lat.mean()), float(lon.mean()))
        return ok, np.column_stack([en, alt - alt0])

    @property
    def height_datum(self) -> str:
        """What z = 0 is in `local_positions(vertical="datum")`, in words (for labels)."""
        if self.heights_source == "relative_altitude":
            return "the take-off point (the photos' relative altitude)"
        return "the GPS altitude datum (the photos' GPS altitude, as the receiver reports it)"

    @property
    def heights_source(self) -> str:
        """"relative_altitude" or "gps_altitude": what `local_positions` takes its heights from."""
        rel = [im.rel_alt_m for im in self.images if im.has_gps]
        return "relative_altitude" if rel and all(r is not None and math.isfinite(r) for r in rel) else "gps_altitude"

    def geo_origin(self) -> tuple[float, float, float] | None:
        fixes = [(im.lat_deg, im.lon_deg, im.alt_amsl_m) for im in self.images if im.has_gps]
        if not fixes:
            return None
        a = np.array(fixes)
        return tuple(float(v) for v in a.mean(axis=0))

    def summary(self) -> dict:
        return {"flight_id": self.flight_id, "source": self.source, "images": len(self.images),
                "images_with_gps": sum(im.has_gps for im in self.images), "camera": self.camera.to_json_dict(),
                "attitude": self.attitude.to_json_dict(), "markers": self.layout.ids if self.layout is not None else None,
                "climb_limit_deg": self.climb_limit_deg, "skipped_images": list(self.skipped_images),
                "warnings": list(self.warnings)}


# -- images -----------------------------------------------------------------------------------------

def check_jpeg(data: bytes, max_pixels: int = DEFAULT_MAX_PIXELS) -> str | None:
    """Why these bytes are not a whole, decodable JPEG (None when they are).

    Decoded in full (`core.images`): data after the end-of-image marker (MPF previews, maker
    trailers, padding) is fine, a truncated stream is not.
    """
    if len(data) < 4 or data[:2] != b"\xff\xd8":
        return "not a JPEG (no start-of-image marker)"
    return image_problem(data, max_pixels)


def _check_image_file(path: Path, max_pixels: int = DEFAULT_MAX_PIXELS) -> str | None:
    """Why the photo at `path` is not usable (None when it decodes in full within the pixel limit)."""
    return image_problem(path, max_pixels)


def _image_size(path: Path, max_pixels: int = DEFAULT_MAX_PIXELS) -> tuple[int, int]:
    """(width, height) from the header, without decoding."""
    try:
        return image_size(path, max_pixels)
    except ImageCheckError as e:
        raise InputError(f"{path}: {e}", code="bad_image") from None


# -- cameras ----------------------------------------------------------------------------------------

def _model_params(model: str, f: float, cx: float, cy: float) -> tuple[float, ...]:
    import pycolmap

    cam = pycolmap.Camera.create_from_model_name(0, model, f, int(round(2 * cx)), int(round(2 * cy)))
    params = list(cam.params)
    # create() puts the principal point at (w/2, h/2); keep the exact centre asked for.
    for i, v in zip(cam.principal_point_idxs(), (cx, cy)):
        params[i] = v
    return tuple(float(v) for v in params)


def load_camera_file(path: str | Path, width: int | None = None, height: int | None = None,
                     warnings: list[str] | None = None) -> CameraPrior:
    """A camera file (module docstring) at the photos' size `width` × `height` (`camera_from_dict`)."""
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as e:
        raise InputError(f"camera file {str(p)!r}: cannot read: {getattr(e, 'strerror', None) or e}",
                         code="bad_camera_file") from e
    try:
        doc = json.loads(text) if p.suffix.lower() == ".json" else tomllib.loads(text)
    except (json.JSONDecodeError, tomllib.TOMLDecodeError) as e:
        raise InputError(f"camera file {str(p)!r}: cannot parse: {e}", code="bad_camera_file") from e
    if not isinstance(doc, dict):
        raise InputError(f"camera file {str(p)!r}: expected a table of keys, got a {type(doc).__name__}",
                         code="bad_camera_file")
    if "camera" in doc and isinstance(doc["camera"], dict):
        doc = doc["camera"]
    return camera_from_dict(doc, repr(str(p)), width, height, warnings=warnings)


class _CameraFileError(Exception):
    """A camera file's key and what is wrong with it (`camera_from_dict` adds the file)."""


def _positive(d: dict, key: str, default=None) -> float:
    """`d[key]` as a finite positive number (JSON gives NaN and 1e400 = inf; a bool is no number)."""
    v = d.get(key, default)
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v <= 0:
        raise _CameraFileError(key, f"expected a finite positive number, got {v!r}")
    return float(v)


def _finite(d: dict, key: str, default=None) -> float:
    v = d.get(key, default)
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise _CameraFileError(key, f"expected a finite number, got {v!r}")
    return float(v)


def _camera_params(doc: dict, model: str, w: int, h: int) -> tuple[str, tuple[float, ...]]:
    """(model, COLMAP params) from the camera file's `opencv`, `params`, `focal_px` or
    `focal_length_mm` + `sensor_width_mm` (module docstring)."""
    import pycolmap

    if isinstance(doc.get("opencv"), dict):
        # OpenCV convention (pixel centres at integers): COLMAP's principal point is 0.5 px larger.
        o = doc["opencv"]
        try:
            return "OPENCV", (_positive(o, "fx"), _positive(o, "fy"), _finite(o, "cx") + 0.5,
                              _finite(o, "cy") + 0.5, *(_finite(o, k, 0.0) for k in ("k1", "k2", "p1", "p2")))
        except _CameraFileError as e:
            raise _CameraFileError(f"opencv.{e.args[0]}", e.args[1]) from None
    if "params" in doc:
        params = doc["params"]
        if not isinstance(params, list) or not all(isinstance(v, (int, float)) and not isinstance(v, bool)
                                                   for v in params):
            raise _CameraFileError("params", "expected an array of numbers in the model's COLMAP order")
        if not all(math.isfinite(v) for v in params):
            raise _CameraFileError("params", f"expected finite numbers, got {params}")
        try:
            cam = pycolmap.Camera.create_from_model_name(0, model, 1.0, w, h)
        except Exception:  # noqa: BLE001 - pycolmap's error for an unknown model name
            raise _CameraFileError("model", f"{model!r} is not a COLMAP camera model") from None
        if len(params) != len(cam.params):
            raise _CameraFileError("params", f"{model} takes {len(cam.params)} parameters ({cam.params_info}), "
                                   f"got {len(params)}")
        if any(params[i] <= 0 for i in cam.focal_length_idxs()):
            raise _CameraFileError("params", f"the focal length(s) must be positive, got {params}")
        return model, tuple(float(v) for v in params)
    if "focal_length_mm" in doc or "sensor_width_mm" in doc:
        f = _positive(doc, "focal_length_mm") / _positive(doc, "sensor_width_mm") * w
        return model, _model_params(model, f, w / 2.0, h / 2.0)
    if "focal_px" in doc:
        return model, _model_params(model, _positive(doc, "focal_px"), _finite(doc, "cx", w / 2.0),
                                    _finite(doc, "cy", h / 2.0))
    raise _CameraFileError("params", "expected opencv, params, focal_px, or focal_length_mm with sensor_width_mm")


def camera_from_dict(doc: dict, source: str, width: int | None = None, height: int | None = None, *,
                     origin: str = "camera_file", warnings: list[str] | None = None) -> CameraPrior:
    """The camera a camera file's keys describe, at the photos' size when given (`_fit_to_photos`);
    `InputError` naming `source` and the key otherwise."""
    def fail(key: str, msg: str):
        raise InputError(f"camera file {source}: {key}: {msg}", code="bad_camera_file")

    model = doc.get("model", "OPENCV")
    if not isinstance(model, str):
        fail("model", "expected a COLMAP camera model name such as \"OPENCV\"")
    w, h = doc.get("width", width), doc.get("height", height)
    if not all(isinstance(v, int) and not isinstance(v, bool) and v > 0 for v in (w, h)):
        fail("width/height", f"expected positive integers (pixels), got {w!r} × {h!r}")
    try:
        model, params = _camera_params(doc, model, w, h)
    except _CameraFileError as e:
        fail(*e.args)
    if width and height and (width, height) != (w, h):
        params = _fit_to_photos(model, params, (w, h), (width, height), source, warnings)
        w, h = width, height
    return CameraPrior(model, w, h, params, origin, True)


def _fit_to_photos(model: str, params, calib_wh: tuple[int, int], photo_wh: tuple[int, int], source: str,
                   warnings: list[str] | None) -> tuple[float, ...]:
    """A calibration of another size applied to the photos: scaled when the aspect is the same, else the
    photos are taken as the centre crop of the scaled sensor (a 16:9 mode of a 4:3 sensor): f kept, the
    principal point shifted, and a warning. Scaling each axis on its own would make the pixels
    anisotropic (fx 2340, fy 1755), which no camera mode does. A photo in the other orientation is
    refused: that is another camera, or a rotated one."""
    import pycolmap

    (cw, ch), (pw, ph) = calib_wh, photo_wh
    if (cw >= ch) != (pw >= ph) and cw != ch and pw != ph:
        raise InputError(f"camera file {source}: calibrated for {cw} × {ch} but the photos are {pw} × {ph} "
                         "(the other orientation): give a calibration of this camera mode", code="bad_camera_file")
    s = max(pw / cw, ph / ch)
    cam = pycolmap.Camera.create_from_model_name(0, model, 1.0, cw, ch)
    out = list(params)
    crop = ((cw * s - pw) / 2.0, (ch * s - ph) / 2.0)
    for i in cam.focal_length_idxs():
        out[i] *= s
    for i, off in zip(cam.principal_point_idxs(), crop):
        out[i] = out[i] * s - off
    if max(crop) > 0.5 and warnings is not None:
        warnings.append(f"camera file {source}: calibrated for {cw} × {ch}, the photos are {pw} × {ph}: taken "
                        f"as the sensor's centre crop (scaled by {s:.4g}, principal point shifted by "
                        f"{crop[0]:.1f}, {crop[1]:.1f} px); give a calibration of this camera mode to be sure")
    return tuple(float(v) for v in out)


def camera_from_information(info: dict, width: int, height: int, model: str) -> CameraPrior | None:
    """Focal length from CAMERA_INFORMATION (mm and sensor mm) at the photos' real pixel size."""
    try:
        f_mm = float(info["focal_length_mm"])
        sw, sh = (float(v) for v in info["sensor_size_mm"])
    except (KeyError, TypeError, ValueError):
        return None
    if not (f_mm > 0 and sw > 0):
        return None
    f = f_mm / sw * width
    return CameraPrior(model, width, height, _model_params(model, f, width / 2.0, height / 2.0),
                       "camera_information", True)


def camera_from_photo(path: Path | None, width: int, height: int, model: str, warnings: list[str]) -> CameraPrior:
    """The focal length the photo's EXIF/XMP gives (`intrinsics.focal_from_photo`), else the default guess.

    What was used goes into `warnings` (the report shows it): a nominal lens value is refined by bundle
    adjustment, and only a calibration keeps slopes exact.
    """
    from ..core.exif import read_photo_meta
    from .intrinsics import focal_from_photo

    est = None
    if path is not None:
        try:
            est = focal_from_photo(read_photo_meta(path), width, height)
        except OSError:
            est = None
    if est is None:
        warnings.append("no focal length in the photos' EXIF/XMP or a camera file: focal length guessed "
                        "(1.2 × the long side) and refined by bundle adjustment; give --camera for the slope accuracy")
        return default_camera(width, height, model)
    warnings.append(f"camera from the photos ({est.source}): {est.note}; a nominal value (sfm.camera.focal_fixed "
                    "says whether bundle adjustment refined it)"
                    if not est.known else f"camera from the photos ({est.source}): {est.note}")
    return CameraPrior(model, width, height, _model_params(model, est.focal_px, est.cx, est.cy), est.source,
                       est.known)


def default_camera(width: int, height: int, model: str) -> CameraPrior:
    """COLMAP's own guess (1.2 × the long side) when nothing is known."""
    f = 1.2 * max(width, height)
    return CameraPrior(model, width, height, _model_params(model, f, width / 2.0, height / 2.0), "default", False)


# -- IMU attitude -----------------------------------------------------------------------------------

def _circular_mean_deg(a) -> float:
    r = np.radians(np.asarray(a, dtype=float))
    return math.degrees(math.atan2(np.sin(r).mean(), np.cos(r).mean()))


def attitude_from_imu(t_ns: np.ndarray, accel_g: np.ndarray, gyro_dps: np.ndarray, mag_ut: np.ndarray | None,
                      photo_times_ns: list[int], *, mounting: np.ndarray | None = None, window_s: float = 2.0,
                      gyro_std_dps: float = 0.5, accel_std_g: float = 0.01, moved_threshold_deg: float = 0.3,
                      max_moving_fraction: float = 0.2) -> AttitudeInput:
    """Machine attitude over the photos from raw IMU samples (sensor axes; `mounting` turns them into {R}).

    Stillness is the daemon's test (`slopemap.core.stillness`), applied to every window of the record.
    """
    t, acc, gyr, mag = _imu_in_machine_frame(t_ns, accel_g, gyro_dps, mag_ut, mounting)
    rate = _sample_rate(t)
    criteria = StillnessCriteria(window_s, gyro_std_dps, accel_std_g)
    n = criteria.window_samples(rate)
    if len(t) < n:
        raise AttitudeError(f"only {len(t)} IMU samples: not one {window_s:g} s stillness window", code="no_stationary")
    still = still_samples(still_windows(acc, gyr, n, criteria), n)
    photos = np.asarray(sorted(photo_times_ns), dtype=np.int64)
    p0, p1 = (int(photos[0]), int(photos[-1])) if photos.size else (int(t[0]), int(t[-1]))
    segments = [_segment_stats(t, acc, a, b, photos) for a, b in _still_stretches(t, still, rate)
                if not (t[b - 1] - t[a]) / 1e9 < window_s * 0.99]
    if not segments:
        raise AttitudeError("the machine never stood still in the IMU record (no stationary stretch of "
                            f"{window_s:g} s): the slope correction needs the machine at rest during the flight",
                            code="no_stationary")
    in_window = [s for s in segments if s["end_ns"] >= p0 and s["start_ns"] <= p1]
    if not in_window:
        raise AttitudeError("the machine was moving (never stationary) while the photos were taken: its "
                            "attitude during the flight is unknown", code="machine_moving")
    best = max(in_window, key=lambda s: (s["photos"], s["duration_s"]))
    in_photo = (t >= p0) & (t <= p1)
    moving_fraction = float((~still[in_photo]).mean()) if in_photo.any() else 0.0
    if photos.size and moving_fraction > max_moving_fraction:
        raise AttitudeError(f"the machine was moving during {100 * moving_fraction:.0f} % of the photo window "
                            f"({max(1e-9, (p1 - p0) / 1e9):.0f} s): the markers and the terrain were photographed "
                            "with the machine in different places", code="machine_moving",
                            details={"moving_fraction": moving_fraction})
    moved, warnings = _moved_warnings(in_window, best, moving_fraction, moved_threshold_deg, photos.size)
    # Extend the averaging to stretches with the same attitude (before the flight, after a pause).
    same = [s for s in segments if math.hypot(s["roll_deg"] - best["roll_deg"],
                                              s["pitch_deg"] - best["pitch_deg"]) <= moved_threshold_deg / 3
            and (s is best or not moved)]
    sel = np.concatenate([np.arange(s["_a"], s["_b"]) for s in same])
    roll, pitch, roll_sem, pitch_sem = _mean_gravity(acc[sel], rate)
    yaw, yaw_std, yaw_ref = 0.0, None, "machine"
    if mag is not None and np.isfinite(mag[best["_a"]:best["_b"]]).all():
        yaw = _magnetic_yaw(acc, gyr, mag, best["_a"], best["_b"], rate, criteria)
        yaw_ref = "north"
        yaw_std = MAGNETIC_YAW_SIGMA_DEG  # the map's north decides whether it matters (`correction.north_warnings`)
    for s in segments:
        s.pop("_a", None)
        s.pop("_b", None)
    return AttitudeInput(roll, pitch, yaw, roll_sem, pitch_sem, yaw_std, yaw_ref, "imu",
                         float(len(sel) / rate), int(len(sel)), moved, tuple(warnings), tuple(segments))


def _imu_in_machine_frame(t_ns, accel_g, gyro_dps, mag_ut, mounting):
    t = np.asarray(t_ns, dtype=np.int64)
    if len(t) < 10:
        raise AttitudeError("the flight record holds no IMU samples (/imu): the machine attitude is unknown; "
                            "give it with --attitude ROLL,PITCH,YAW", code="no_imu")
    mnt = np.eye(3) if mounting is None else np.asarray(mounting, dtype=float)
    acc = np.asarray(accel_g, dtype=float) @ mnt.T
    gyr = np.asarray(gyro_dps, dtype=float) @ mnt.T
    mag = None if mag_ut is None else np.asarray(mag_ut, dtype=float) @ mnt.T
    return t, acc, gyr, mag


def _sample_rate(t: np.ndarray) -> float:
    dt = np.diff(t) / 1e9
    return 1.0 / float(np.median(dt[dt > 0])) if (dt > 0).any() else 100.0


def _still_stretches(t: np.ndarray, still: np.ndarray, rate: float) -> list[tuple[int, int]]:
    """[a, b) index ranges of consecutive still samples.

    Gaps in the samples (link loss) also break a stretch: we cannot vouch for what happened then.
    """
    gap = np.concatenate([[True], np.diff(t) / 1e9 > max(0.5, 10.0 / rate)])
    segs = []
    start = None
    for i in range(len(t)):
        if still[i] and (start is None or not gap[i]):
            if start is None:
                start = i
        else:
            if start is not None:
                segs.append((start, i))
            start = i if still[i] else None
    if start is not None:
        segs.append((start, len(t)))
    return segs


def _segment_stats(t: np.ndarray, acc: np.ndarray, a: int, b: int, photos: np.ndarray) -> dict:
    """One stationary stretch as the report lists it (plus its index range as "_a", "_b")."""
    roll, pitch = roll_pitch_from_gravity(acc[a:b].mean(axis=0))
    ang = gravity_angles(acc[a:b], roll)
    covered = int(((photos >= t[a]) & (photos <= t[b - 1])).sum()) if photos.size else 0
    return {"start_ns": int(t[a]), "end_ns": int(t[b - 1]), "samples": int(b - a),
            "duration_s": float((t[b - 1] - t[a]) / 1e9), "roll_deg": roll, "pitch_deg": pitch,
            "roll_std_deg": float(ang[:, 0].std(ddof=1)), "pitch_std_deg": float(ang[:, 1].std(ddof=1)),
            "photos": covered, "_a": a, "_b": b}


def _moved_warnings(in_window: list[dict], best: dict, moving_fraction: float, moved_threshold_deg: float,
                    n_photos: int) -> tuple[bool, list[str]]:
    """Whether the machine's attitude changed between the stretches during the photos, and what to say."""
    moved = False
    warnings = []
    for s in in_window:
        if s is best:
            continue
        d = math.hypot(s["roll_deg"] - best["roll_deg"], s["pitch_deg"] - best["pitch_deg"])
        if d > moved_threshold_deg:
            moved = True
            warnings.append(f"the machine moved during the flight: its attitude changed by {d:.2f}° between "
                            "stationary stretches; using the stretch covering the most photos "
                            f"({best['photos']} of {n_photos})")
            break
    if moving_fraction > 0.0 and not moved and len(in_window) > 1:
        warnings.append(f"the machine was not still for {100 * moving_fraction:.1f} % of the photo window")
    return moved, warnings


def _mean_gravity(f: np.ndarray, rate: float) -> tuple[float, float, float, float]:
    """Roll and pitch of the mean specific force, with the uncertainty of each mean."""
    roll, pitch = roll_pitch_from_gravity(f.mean(axis=0))
    ang = gravity_angles(f, roll)
    # Samples at 100 Hz are not independent (vibration, filtering): count one per 0.1 s.
    n_eff = max(1.0, len(f) / max(1.0, 0.1 * rate))
    return (roll, pitch, float(ang[:, 0].std(ddof=1)) / math.sqrt(n_eff),
            float(ang[:, 1].std(ddof=1)) / math.sqrt(n_eff))


def _magnetic_yaw(acc, gyr, mag, a: int, b: int, rate: float, criteria: StillnessCriteria) -> float:
    """The AHRS heading after converging on the stationary stretch [a, b) (repeated if it is short)."""
    est = AttitudeEstimator(rate, None, criteria.window_s, criteria.gyro_std_dps, criteria.accel_std_g)
    reps = max(1, int(math.ceil(20.0 * rate / (b - a))))
    for _ in range(reps):
        for i in range(a, b):
            est.update(ImuSample("pipeline", tuple(gyr[i]), tuple(acc[i]), tuple(mag[i])))
    e = est.estimate()
    return e.yaw_deg if e is not None else 0.0


# -- flight records ---------------------------------------------------------------------------------

def read_flight_record(path: str | Path, workdir: str | Path, *, markers_file: str | Path | None = None,
                       attitude_rpy_deg: tuple[float, float, float] | None = None,
                       camera_file: str | Path | None = None, mounting: np.ndarray | None = None,
                       camera_model: str = "OPENCV", climb_limit_deg: float | None = None,
                       max_pixels: int = DEFAULT_MAX_PIXELS) -> FlightInput:
    """Read `flight.mcap`; photos are written to ``workdir/images/``. Arguments override the record."""
    path = Path(path)
    images_dir = Path(workdir) / "images"
    images_dir.mkdir(parents=True, exist_ok=True)
    try:
        rec = fr.read_flight_record(path)
    except fr.FlightRecordError as e:
        raise InputError(str(e), code=e.code) from e
    warnings: list[str] = []
    records, skipped = _photos_from_record(rec.photos, images_dir, max_pixels, twins=path.parent / "photos")
    warnings.extend(f"photo {s['name']} skipped: {s['reason']}" for s in skipped)
    warnings.extend(_bad_message_warnings(rec.bad_messages))
    if not records:
        raise InputError(f"flight record {str(path)!r}: no usable photos (/camera/image)", code="no_images",
                         details={"skipped": skipped})
    layout = _layout_from_record(rec.machine, path, markers_file, warnings)
    if climb_limit_deg is None:
        climb_limit_deg = _climb_limit_from_record(rec.machine, warnings)
    else:
        _check_climb_limit(climb_limit_deg)
    w, h = _image_size(images_dir / records[0].name, max_pixels)
    camera, cam_info = _camera_from_record(rec.camera, w, h, camera_file, camera_model, warnings,
                                           images_dir / records[0].name)
    photo_times = [r.time_ns for r in records if r.time_ns is not None]
    if mounting is None:
        mounting = _mounting_from_record(rec.imu_metadata, warnings)
    if attitude_rpy_deg is not None:
        attitude = manual_attitude(attitude_rpy_deg)
    else:
        attitude = _attitude_from_record(rec, photo_times, mounting, warnings)
    warnings.extend(attitude.warnings)
    flight = rec.metadata.get(fr.META_FLIGHT, {})
    return FlightInput(flight.get("id", path.parent.name), images_dir, records, camera, attitude, layout,
                       climb_limit_deg, "flight_record", warnings, skipped,
                       {"flight": flight, "camera_information": cam_info, "imu": rec.metadata.get(fr.META_IMU, {}),
                        "site": rec.metadata.get("site", {}), "record": str(path)})


CHECK_THREADS = max(1, min(4, os.cpu_count() or 1))
"""Photos checked at once (a 12 MP JPEG's full entropy decode at 1/8 scale: ~20 ms)."""


def _photos_from_record(photos: list[fr.RecordedPhoto], images_dir: Path, max_pixels: int = DEFAULT_MAX_PIXELS,
                        twins: Path | None = None) -> tuple[list[ImageRecord], list[dict]]:
    """The record's usable photos, written to `images_dir`, and those left out (why).

    `twins`: a folder that may hold the same photos (the daemon downloads a flight's photos to
    ``photos/`` beside its record); a file there with the record's very bytes is linked, not copied."""
    from concurrent.futures import ThreadPoolExecutor

    records: list[ImageRecord] = []
    skipped: list[dict] = []
    ordered = fr.photo_order(photos)
    with ThreadPoolExecutor(CHECK_THREADS) as pool:  # the CRC and the decode release the GIL
        problems = list(pool.map(lambda p: _photo_problem(p, max_pixels), ordered))
    for k, (photo, why) in enumerate(zip(ordered, problems)):
        name = _photo_name(photo.capture, k)
        if why:
            skipped.append({"name": name, "reason": why})
            continue
        _write_once(images_dir / name, photo.data, twins / name if twins is not None else None)
        records.append(_capture_record(name, k, photo))
    return records, skipped


def _photo_name(info: dict, k: int) -> str:
    """The photo's file name from its capture (a safe base name), else one from its index."""
    name = os.path.basename(info["file"]) if isinstance(info.get("file"), str) else ""
    if name in ("", ".", ".."):
        index = info.get("image_index")
        name = f"image_{index if isinstance(index, int) else k:04d}.jpg"
    return name


def _photo_problem(photo: fr.RecordedPhoto, max_pixels: int = DEFAULT_MAX_PIXELS) -> str | None:
    """Why a recorded photo is left out (None when it is usable)."""
    if photo.problem:
        return photo.problem
    if photo.data is None:
        return "capture without photo data"
    crc = photo.capture.get("crc32")
    if crc is not None and not (isinstance(crc, int) and 0 <= crc < 2**32):
        return f"capture crc32 {crc!r} is not a 32-bit integer"
    if crc is not None and zlib.crc32(photo.data) != crc:
        return "CRC32 mismatch: photo damaged in the record"
    return check_jpeg(photo.data, max_pixels)


def _bad_message_warnings(bad: list[str], show: int = 3) -> list[str]:
    """The record's undecodable IMU/attitude messages as warnings: the first few, then a count."""
    out = [f"message left out: {why}" for why in bad[:show]]
    if len(bad) > show:
        out.append(f"{len(bad) - show} more IMU/attitude message(s) left out (they do not decode)")
    return out


def _write_once(dest: Path, data: bytes, twin: Path | None = None) -> None:
    """Put a photo at `dest` unless it is already there (a rerun), atomically: a hard link to `twin`
    when that file holds the same bytes (no second copy of a 12 MP flight on the disk), else written.

    What is there or linked is compared byte for byte: the record is the truth, a file changed since
    (or one of the same size from another flight) is replaced by the record's bytes."""
    if _same_bytes(dest, data):
        return
    tmp = dest.with_suffix(dest.suffix + ".tmp")
    tmp.unlink(missing_ok=True)
    if twin is not None and _same_bytes(twin, data):
        try:
            os.link(twin, tmp)
        except OSError:  # another file system, or links not allowed: copy
            tmp.write_bytes(data)
    else:
        tmp.write_bytes(data)
    os.replace(tmp, dest)


def _same_bytes(path: Path, data: bytes) -> bool:
    try:
        return path.stat().st_size == len(data) and path.read_bytes() == data
    except OSError:
        return False


def _number(info: dict, key: str) -> float | None:
    """A finite number from a capture message, else None (a missing or garbled value is no prior)."""
    v = info.get(key)
    return float(v) if isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) else None


def _capture_record(name: str, k: int, photo: fr.RecordedPhoto) -> ImageRecord:
    info = photo.capture
    q = info.get("q")
    qt = None
    if isinstance(q, dict) and all(_number(q, c) is not None for c in "wxyz"):
        qt = tuple(_number(q, c) for c in "wxyz")
    t_us = info.get("time_utc_us")
    t = int(t_us) * 1000 if _number(info, "time_utc_us") and t_us > 0 else photo.time_ns
    index = info.get("image_index")
    return ImageRecord(name, index if isinstance(index, int) and not isinstance(index, bool) else k, t,
                       _number(info, "lat_deg"), _number(info, "lon_deg"), _number(info, "alt_amsl_m"),
                       _number(info, "rel_alt_m"), qt)


def _layout_from_record(machine: fr.MachineMetadata, path: Path, markers_file, warnings: list[str]
                        ) -> MarkerLayout | None:
    """The layout file given, else the one the daemon copied into the record, else None (a GPS-only map)."""
    if markers_file is not None:
        return load_marker_layout(markers_file)
    if machine.marker_layout_toml:
        return parse_marker_layout(machine.marker_layout_toml, f"{path.name}: metadata machine.marker_layout_toml")
    warnings.append("no marker layout (the flight record has no \"machine\" metadata with marker_layout_toml; "
                    "--markers FILE gives one): the map can only be scaled from GPS")
    return None


def _climb_limit_from_record(machine: fr.MachineMetadata, warnings: list[str]) -> float | None:
    if not machine.climb_limit_deg:
        return None
    try:
        return _check_climb_limit(float(machine.climb_limit_deg))
    except (ValueError, InputError):
        warnings.append(f"metadata machine.climb_limit_deg {machine.climb_limit_deg!r} is not an angle within "
                        "0..90°; ignored")
        return None


def _check_climb_limit(deg: float) -> float:
    """A climb limit is an angle strictly between 0 and 90°: nan, 0 or 95 is a typo, never a map setting."""
    if not (isinstance(deg, (int, float)) and 0.0 < deg < 90.0):
        raise InputError(f"climb limit {deg!r}°: expected an angle between 0 and 90°", code="bad_input")
    return float(deg)


def _camera_from_record(meta: fr.CameraMetadata, w: int, h: int, camera_file, camera_model: str,
                        warnings: list[str], first_photo: Path | None = None) -> tuple[CameraPrior, dict | None]:
    """Camera: the file given, else the record's calibration, else CAMERA_INFORMATION, else the photos'
    EXIF/XMP (`camera_from_photo`), else a guess."""
    cam_info = None
    if meta.information:
        try:
            cam_info = json.loads(meta.information)
        except json.JSONDecodeError:
            warnings.append("metadata camera.information is not JSON; ignored")
    calib = None
    if meta.calibration:
        try:
            calib = camera_from_dict(json.loads(meta.calibration), "metadata camera.calibration", w, h,
                                     origin="calibration")
        except (json.JSONDecodeError, InputError) as e:
            warnings.append(f"metadata camera.calibration ignored: {e}")
    if camera_file is not None:
        return load_camera_file(camera_file, w, h, warnings), cam_info
    if calib is not None:
        return calib, cam_info
    if cam_info and (c := camera_from_information(cam_info, w, h, camera_model)) is not None:
        warnings.append("camera from CAMERA_INFORMATION: focal length only, lens distortion estimated by bundle "
                        "adjustment; a calibration (metadata camera.calibration or --camera) keeps slopes exact")
        return c, cam_info
    return camera_from_photo(first_photo, w, h, camera_model, warnings), cam_info


def _mounting_from_record(meta: fr.ImuMetadata, warnings: list[str]) -> np.ndarray | None:
    if not meta.mounting_matrix:
        return None
    try:
        return np.asarray(json.loads(meta.mounting_matrix), dtype=float).reshape(3, 3)
    except (ValueError, TypeError):
        warnings.append("metadata imu.mounting_matrix is not a 3×3 JSON matrix; ignored")
        return None


def _attitude_from_record(rec: fr.FlightRecord, photo_times: list[int], mounting: np.ndarray | None,
                          warnings: list[str]) -> AttitudeInput:
    """From the raw IMU samples when the mounting is known (or nothing else is), else the daemon's estimate.

    `mounting` is sensor → machine; None means unknown (not the identity).
    """
    mnt = mounting
    imu = rec.imu
    if imu is not None and len(imu) and (mnt is not None or not rec.attitude):
        if mnt is None:
            warnings.append("no IMU mounting in the record (metadata imu.mounting_matrix): IMU axes taken as the "
                            "machine's")
        attitude = attitude_from_imu(imu.t_ns, imu.accel_g, imu.gyro_dps, imu.mag_ut if imu.has_mag else None,
                                     photo_times, mounting=mnt)
        return _cross_check(attitude, rec.attitude, photo_times, warnings)
    if rec.attitude:
        return attitude_from_recorded(rec.attitude, photo_times)
    raise AttitudeError("the flight record holds no IMU data (/imu or /imu/attitude): give the machine "
                        "attitude with --attitude ROLL,PITCH,YAW", code="no_imu")


def manual_attitude(rpy) -> AttitudeInput:
    r, p, y = (float(v) for v in rpy)
    return AttitudeInput(r, p, y, None, None, None, "given", "manual")


def _cross_check(att: AttitudeInput, recorded: list[tuple[int, dict]], photo_times, warnings) -> AttitudeInput:
    """Compare with the daemon's own stationary gravity: a disagreement means a mounting mismatch."""
    grav = [d["gravity"] for t, d in recorded if isinstance(d.get("gravity"), dict)
            and (not photo_times or min(photo_times) <= t <= max(photo_times) + 10**10)]
    if not grav:
        return att
    g = grav[-1]
    d = math.hypot(float(g["roll_deg"]) - att.roll_deg, float(g["pitch_deg"]) - att.pitch_deg)
    if d > 0.5:
        warnings.append(f"the daemon's recorded attitude differs from the IMU samples' by {d:.2f}°: check the IMU "
                        "mounting (metadata imu.mounting_matrix)")
    return att


def attitude_from_recorded(recorded: list[tuple[int, dict]], photo_times) -> AttitudeInput:
    """The daemon's /imu/attitude: its stationary gravity for roll/pitch, its AHRS yaw."""
    p0 = min(photo_times) if photo_times else recorded[0][0]
    p1 = max(photo_times) if photo_times else recorded[-1][0]
    window = [(t, d) for t, d in recorded if p0 <= t <= p1] or recorded
    still = [d for _, d in window if d.get("stationary") and isinstance(d.get("gravity"), dict)]
    if not still:
        raise AttitudeError("the recorded attitude (/imu/attitude) never reports the machine stationary during "
                            "the photos", code="no_stationary")
    moving = 1.0 - len([1 for _, d in window if d.get("stationary")]) / len(window)
    g = still[-1]["gravity"]
    warnings = []
    rolls = [float(d["gravity"]["roll_deg"]) for d in still]
    pitches = [float(d["gravity"]["pitch_deg"]) for d in still]
    moved = (max(rolls) - min(rolls) > 0.3) or (max(pitches) - min(pitches) > 0.3)
    if moved:
        warnings.append("the machine's stationary attitude changed during the flight (recorded /imu/attitude)")
    if moving > 0.2:
        raise AttitudeError(f"the machine was moving during {100 * moving:.0f} % of the photo window",
                            code="machine_moving")
    n = int(g.get("samples", 1))
    sem = lambda s: float(s) / math.sqrt(max(1.0, n / 10.0)) if s is not None else None  # noqa: E731
    yaws = [float(d["yaw_deg"]) for d in still]
    return AttitudeInput(float(g["roll_deg"]), float(g["pitch_deg"]), _circular_mean_deg(yaws),
                         sem(g.get("roll_std_deg")), sem(g.get("pitch_std_deg")), MAGNETIC_YAW_SIGMA_DEG, "north", "recorded",
                         float(g.get("window_s", 0.0)), n, moved, tuple(warnings))


# -- image folders ----------------------------------------------------------------------------------

def from_image_folder(images_dir: str | Path, markers_file: str | Path | None = None, attitude_rpy_deg=None,
                      camera_file=None, *, camera_model: str = "OPENCV", climb_limit_deg: float | None = None,
                      attitude_std_deg: float | None = None, max_pixels: int = DEFAULT_MAX_PIXELS) -> FlightInput:
    """Photos from a folder (an SD card), the attitude measured by hand; {W} is the frame of those angles.

    Without a marker layout (a survey without the machine) `layout` is None and the attitude is zero
    and {W} east-north-up: the map is then scaled, levelled and turned from the photos' GPS (`correction`).
    """
    d = Path(images_dir)
    if climb_limit_deg is not None:
        _check_climb_limit(climb_limit_deg)
    layout = load_marker_layout(markers_file) if markers_file is not None else None
    warnings: list[str] = []
    records, camera, skipped = photos_in_folder(d, camera_file, camera_model, warnings, max_pixels)
    if layout is None and not any(r.has_gps for r in records):
        # correction.py would refuse the same after feature extraction and SfM: say it before any work.
        raise InputError(f"images folder {str(d)!r}: no photo has a GPS position and no --markers were given, so "
                         "nothing gives the map its scale or level; give --markers (with --attitude) or use "
                         "photos with GPS", code="no_scale")
    if attitude_rpy_deg is None:
        att = AttitudeInput(0.0, 0.0, 0.0, None, None, None, "north", "none")
    else:
        att = manual_attitude(attitude_rpy_deg)
    if attitude_std_deg is not None:
        att = AttitudeInput(att.roll_deg, att.pitch_deg, att.yaw_deg, attitude_std_deg, attitude_std_deg, None,
                            "given", "manual")
    warnings[:0] = [f"photo {s['name']} skipped: {s['reason']}" for s in skipped]
    if layout is None:
        warnings.append("no marker layout (--markers): the map is scaled and levelled from the photos' GPS only")
    return FlightInput(d.name, d, records, camera, att, layout, climb_limit_deg, "images", warnings, skipped)


def photos_in_folder(d: Path, camera_file=None, camera_model: str = "OPENCV", warnings: list[str] | None = None,
                     max_pixels: int = DEFAULT_MAX_PIXELS
                     ) -> tuple[list[ImageRecord], CameraPrior, list[dict]]:
    """The usable photos of a folder with their EXIF GPS, the camera, and the photos left out (why).

    The camera: the file given, else what the first photo's EXIF/XMP says (`camera_from_photo`), else
    the default guess; how it was chosen is appended to `warnings`.
    """
    if not d.exists():
        raise InputError(f"images folder {str(d)!r} does not exist", code="no_images")
    if not d.is_dir():
        raise InputError(f"--images {str(d)!r} is not a folder (give the folder the photos are in)",
                         code="no_images")
    files = sorted(p for p in d.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES and p.is_file())
    skipped, records = [], []
    for i, p in enumerate(files):
        why = _check_image_file(p, max_pixels)
        if why:
            skipped.append({"name": p.name, "reason": why})
            continue
        records.append(_exif_record(p, i))
    if not records:
        raise InputError(f"images folder {str(d)!r}: no usable photos ({', '.join(IMAGE_SUFFIXES)})"
                         + _refused_text(skipped), code="no_images", details={"skipped": skipped})
    w, h = _image_size(d / records[0].name, max_pixels)
    notes = warnings if warnings is not None else []
    if camera_file is not None:
        camera = load_camera_file(camera_file, w, h, notes)
    else:
        camera = camera_from_photo(d / records[0].name, w, h, camera_model, notes)
    return records, camera, skipped


def _refused_text(skipped: list[dict], show: int = 3) -> str:
    """": 5 photo(s) refused: a.jpg: why; b.jpg: why; c.jpg: why; 2 more" (all of them are in the report)."""
    if not skipped:
        return ""
    text = "; ".join(f"{s['name']}: {s['reason']}" for s in skipped[:show])
    more = f"; {len(skipped) - show} more (report.json)" if len(skipped) > show else ""
    return f": {len(skipped)} photo(s) refused: {text}{more}"


def _exif_record(path: Path, index: int) -> ImageRecord:
    """GPS from EXIF (and DJI's XMP relative altitude) and the time taken, when the photo has them; else no prior.

    The time (`core.exif.photo_time`) is UTC where the photo says so, else the camera clock's reading."""
    try:
        from ..core.exif import read_photo_meta
        meta = read_photo_meta(path)
    except Exception:  # noqa: BLE001 - EXIF is a bonus, never a reason to fail
        return ImageRecord(path.name, index)
    t = meta.time.ns if meta.time is not None else None
    if meta.gps is None:
        return ImageRecord(path.name, index, t)
    lat, lon, alt, rel_alt = meta.gps
    if alt is None:
        alt = rel_alt if rel_alt is not None else 0.0
    return ImageRecord(path.name, index, t, lat, lon, alt, rel_alt)
