"""The UAV and its camera in the live recording's transform tree, so Foxglove shows them beside the machine.

Tree (``/tf``, foxglove.FrameTransform): ``world → uav_home → uav → camera``, beside the service's
``world → machine`` (`machine_in_world`). ``world`` is east-north-up (REP-103) in both, with magnetic north:
the machine's attitude comes from its compass and the daemon knows no declination (products.mcap, from
the processed map, uses true north).

- ``uav_home`` is the UAV's first position fix of the run. The daemon does not know where the machine
  stands relative to it (only the processed map does: products.mcap places machine and cameras exactly),
  so world → uav_home is the identity: the UAV's track is drawn from the machine's origin, correct in
  shape and height change, offset by the unknown distance between take-off point and machine.
- uav_home → uav: the fix's east/north/up offset from home (`core.geodesy`'s local plane on the
  WGS 84 ellipsoid; GPS east/north are true, so the UAV's track is turned from the machine's by the
  declination) and the autopilot's ATTITUDE, turned from MAVLink's north-east-down / forward-right-down
  into east-north-up / forward-left-up (REP-103, like {W}).
- uav → camera: a nadir camera, image top towards the nose (x right, y down, z forward, the optical
  frame Foxglove and COLMAP use); a gimbal's own angles are not followed.

The images' calibration (`camera_calibration`) comes from CAMERA_INFORMATION when it gives focal length,
sensor size and resolution: a nominal pinhole, no distortion — enough to draw the images' frusta and
project into them, not a calibration for measuring.
"""

from __future__ import annotations

import math

import numpy as np

from ..core import geodesy, rotations, schemas

__all__ = ["CAMERA_FRAME", "CALIBRATION_TOPIC", "UavFrames", "camera_calibration", "camera_mount", "enu_from_ned",
           "machine_in_world", "quaternion_of"]

WORLD, HOME, UAV, CAMERA_FRAME = "world", "uav_home", "uav", "camera"
CALIBRATION_TOPIC = "/uav/camera/calibration"
"""Under /uav/ so the flight record copies it with the rest of the UAV's telemetry."""

_ENU_FROM_NED = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
_FRD_FROM_FLU = np.diag([1.0, -1.0, -1.0])


def quaternion_of(r: np.ndarray) -> tuple[float, float, float, float]:
    """(w, x, y, z) of a rotation matrix (`core.rotations.matrix_to_quaternion`)."""
    return rotations.matrix_to_quaternion(r)


def machine_in_world(q_nwu: tuple[float, float, float, float]) -> tuple[float, float, float, float]:
    """world → machine for /tf: the AHRS's attitude (imufusion's north-west-up, yaw from magnetic north)
    turned into the tree's east-north-up `world`, so the machine and the UAV share one set of axes.
    Its north is magnetic (and carries the machine's own disturbance): the daemon knows no declination;
    the processed map (products.mcap) places the machine against true north."""
    return quaternion_of(rotations.ENU_FROM_NWU @ rotations.quaternion_to_matrix(*q_nwu))


def enu_from_ned(roll_rad: float, pitch_rad: float, yaw_rad: float) -> np.ndarray:
    """The UAV body (forward-left-up) in east-north-up, from MAVLink's ATTITUDE (FRD body in NED)."""
    r_ned_frd = rotations.euler_to_matrix(*(math.degrees(a) for a in (roll_rad, pitch_rad, yaw_rad)))
    return _ENU_FROM_NED @ r_ned_frd @ _FRD_FROM_FLU


def camera_mount() -> np.ndarray:
    """Camera (x right, y down, z forward) in the UAV body (x forward, y left, z up), looking straight down."""
    return np.array([[0.0, -1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])


def camera_calibration(info) -> tuple[int, int, np.ndarray] | None:
    """(width, height, K) of a nominal pinhole from CAMERA_INFORMATION (`telemetry.CameraInformation`);
    None when it lacks focal length, sensor size or resolution. Pixel centres at integers (OpenCV, ROS)."""
    w, h = (int(v) for v in info.resolution_px)
    sw, sh = (float(v) for v in info.sensor_size_mm)
    f = float(info.focal_length_mm or 0.0)
    if not (w > 0 and h > 0 and math.isfinite(f) and f > 0 and sw > 0 and sh > 0):
        return None
    return w, h, np.array([[f * w / sw, 0.0, (w - 1) / 2], [0.0, f * h / sh, (h - 1) / 2], [0.0, 0.0, 1.0]])


class UavFrames:
    """Turns each position fix into the /tf messages of the tree (and the calibration, when known)."""

    def __init__(self) -> None:
        self.home: tuple[float, float, float] | None = None
        self.attitude: tuple[float, float, float] = (0.0, 0.0, 0.0)
        """Latest ATTITUDE (roll, pitch, yaw) [rad] of the autopilot; level and north until one comes."""

    def on_attitude(self, msg) -> None:
        self.attitude = (float(msg.roll), float(msg.pitch), float(msg.yaw))

    def transforms(self, t_ns: int, lat_deg: float, lon_deg: float, alt_m: float) -> list[bytes]:
        """world → uav_home, uav_home → uav, uav → camera at `t_ns` (all three with every fix, so the
        flight record's window holds the whole tree whichever part of the flight it starts in)."""
        if self.home is None:
            self.home = (lat_deg, lon_deg, alt_m)
        lat0, lon0, alt0 = self.home
        east, north = (float(v) for v in geodesy.enu_from_geodetic([lat_deg], [lon_deg], lat0, lon0)[0])
        return [schemas.frame_transform_message(t_ns, WORLD, HOME, (1.0, 0.0, 0.0, 0.0)),
                schemas.frame_transform_message(t_ns, HOME, UAV, quaternion_of(enu_from_ned(*self.attitude)),
                                                (east, north, alt_m - alt0)),
                schemas.frame_transform_message(t_ns, UAV, CAMERA_FRAME, quaternion_of(camera_mount()))]

    @staticmethod
    def calibration(t_ns: int, info) -> bytes | None:
        cal = None if info is None else camera_calibration(info)
        if cal is None:
            return None
        w, h, K = cal
        return schemas.camera_calibration_message(t_ns, CAMERA_FRAME, w, h, K, (0.0, 0.0, 0.0, 0.0, 0.0))
