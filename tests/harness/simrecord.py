"""Test helper: a flight record (`flight.mcap`) of a simulated site, as the daemon would write it.

Photos with their CAMERA_IMAGE_CAPTURED-style capture messages (reported GPS and attitude from the
site's truth), the machine's IMU standing still over the flight window (the simulated IMU's own noisy
samples), the camera information and the metadata the pipeline reads ("flight", "camera", "imu",
"machine"). Faults for the bad-input tests: a corrupt extra photo, the machine driving during the
photos, no layout in the record.
"""

from __future__ import annotations

import json
import zlib
from pathlib import Path

import numpy as np

from slopemap.core import flight_record as fr
from slopemap.core.flight_record import FlightRecordWriter
from slopemap.core.rotations import euler_to_matrix, matrix_to_quaternion

T0_NS = 1_800_000_000_000_000_000


def write_sim_flight_record(site, site_dir: Path, path: Path, *, photos: list[str] | None = None,
                            corrupt_extra: bool = False, moving_during_photos: bool = False,
                            layout: bool = True, imu: bool = True, pre_s: float = 20.0) -> Path:
    truth = json.loads((site_dir / "truth.json").read_text())
    cams = [c for c in truth["cameras"] if photos is None or c["name"] in photos]
    path.parent.mkdir(parents=True, exist_ok=True)
    t_photos = [T0_NS + int(c["t_s"] * 1e9) for c in cams]
    with open(path, "wb") as f:
        w = FlightRecordWriter(f, library="slopemap tests")
        w.open_photo_channels()
        if imu:
            _add_imu(w, site, site_dir, t_photos, pre_s, moving_during_photos)
        for c, t in zip(cams, t_photos):
            data = (site_dir / "photos" / c["name"]).read_bytes()
            w.add_photo(t, data, _capture_info(c, c["name"], data, t, capture_result=1, system_id=1))
        if corrupt_extra:
            data = (site_dir / "photos" / cams[0]["name"]).read_bytes()
            bad = data[: len(data) // 2]  # a download cut short: the CRC of what we have still matches
            t = t_photos[-1] + int(1e9)
            info = _capture_info(cams[0], "IMG_9999.JPG", bad, t, q={"w": 1, "x": 0, "y": 0, "z": 0})
            w.add_photo(t, bad, {**info, "image_index": 999})
        _add_metadata(w, truth, site_dir, t_photos, len(cams), layout)
        w.finish()
    return path


def _add_imu(w: FlightRecordWriter, site, site_dir: Path, t_photos: list[int], pre_s: float,
             moving_during_photos: bool) -> None:
    """The simulated IMU's own noisy samples at 100 Hz, standing still unless told to drive."""
    from slopemap.drivers.sim.imu import SimulatedImu

    sim = SimulatedImu(site_dir / "unused.pty", site.imu_settings())
    rng = np.random.default_rng(5)
    period = int(1e9 / 100)
    p0, p1 = min(t_photos), max(t_photos)
    for t in range(p0 - int(pre_s * 1e9), p1 + int(5e9), period):
        s = sim.truth()
        acc, gyr = np.array(s.accel_g), np.array(s.gyro_dps)
        if moving_during_photos and p0 - 1e9 <= t <= p1 + 1e9:
            # Driving: vibration and turning, never still for two seconds.
            acc = acc + rng.normal(0.0, 0.05, 3)
            gyr = gyr + rng.normal(0.0, 3.0, 3)
        w.add_imu_sample(t, {"protocol": "rt-usb", "gyro_dps": dict(zip("xyz", gyr.tolist())),
                             "accel_g": dict(zip("xyz", acc.tolist())), "mag_ut": dict(zip("xyz", s.mag_ut))})


def _capture_info(cam: dict, name: str, data: bytes, t: int, q: dict | None = None, **extra) -> dict:
    """A capture message as the daemon writes it, with the position and attitude the UAV reported."""
    rep = cam["reported"]
    if q is None:
        ned = rep["ned_deg"]
        q = dict(zip("wxyz", matrix_to_quaternion(euler_to_matrix(ned["roll"], ned["pitch"], ned["yaw"]))))
    return {"image_index": cam["index"], "file": name, "bytes": len(data), "crc32": zlib.crc32(data),
            "time_utc_us": t // 1000, "lat_deg": rep["lat_deg"], "lon_deg": rep["lon_deg"],
            "alt_amsl_m": rep["alt_amsl_m"], "rel_alt_m": rep["rel_alt_m"], "q": q, **extra}


def _add_metadata(w: FlightRecordWriter, truth: dict, site_dir: Path, t_photos: list[int], photos: int,
                  layout: bool) -> None:
    cam_json = json.loads((site_dir / "camera.json").read_text())
    o = cam_json["opencv"]
    sensor_w = float(truth["scenario"]["parameters"]["camera"]["sensor_width_mm"])
    width, height = cam_json["width"], cam_json["height"]
    info = {"vendor": "slopemap", "model": "SimCam", "focal_length_mm": o["fx"] * sensor_w / width,
            "sensor_size_mm": [sensor_w, sensor_w * height / width], "resolution_px": [width, height]}
    w.add_metadata(fr.META_FLIGHT, fr.FlightMetadata(id=f"sim-{truth['scenario']['name']}", start_ns=min(t_photos),
                                                     end_ns=max(t_photos), photos=photos))
    w.add_metadata(fr.META_CAMERA, fr.CameraMetadata(information=json.dumps(info)))
    w.add_metadata("site", {"name": f"sim-{truth['scenario']['name']}", "description": "simulated site"})
    w.add_metadata(fr.META_IMU, fr.ImuMetadata(mounting_matrix=json.dumps(np.eye(3).tolist()), protocol="rt-usb"))
    if layout:
        w.add_metadata(fr.META_MACHINE, fr.MachineMetadata(
            marker_layout_toml=(site_dir / "markers.toml").read_text(), climb_limit_deg="20.0"))
