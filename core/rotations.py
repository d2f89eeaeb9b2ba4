"""Frames and rotations shared by the drivers, the simulator and the pipeline.

Conventions: machine frame x forward, y left, z up; world z up against gravity;
``R = Rz(yaw) Ry(pitch) Rx(roll)`` turns machine vectors into world vectors. A stationary
accelerometer measures specific force ``f = Rᵀ (0, 0, 1) g``, so roll = atan2(f_y, f_z) and
pitch = atan2(−f_x, √(f_y² + f_z²)).
"""

from __future__ import annotations

import math

import numpy as np


def euler_to_matrix(roll_deg: float, pitch_deg: float, yaw_deg: float) -> np.ndarray:
    """``Rz(yaw) Ry(pitch) Rx(roll)``, angles in degrees (the study's eq. 7 rotation)."""
    a, b, g = (math.radians(v) for v in (roll_deg, pitch_deg, yaw_deg))
    ca, sa, cb, sb, cg, sg = math.cos(a), math.sin(a), math.cos(b), math.sin(b), math.cos(g), math.sin(g)
    rx = np.array([[1, 0, 0], [0, ca, -sa], [0, sa, ca]])
    ry = np.array([[cb, 0, sb], [0, 1, 0], [-sb, 0, cb]])
    rz = np.array([[cg, -sg, 0], [sg, cg, 0], [0, 0, 1]])
    return rz @ ry @ rx


def matrix_to_euler(r: np.ndarray) -> tuple[float, float, float]:
    """Inverse of `euler_to_matrix` (degrees); pitch is kept within ±90°."""
    pitch = math.asin(max(-1.0, min(1.0, -float(r[2, 0]))))
    roll = math.atan2(float(r[2, 1]), float(r[2, 2]))
    yaw = math.atan2(float(r[1, 0]), float(r[0, 0]))
    return math.degrees(roll), math.degrees(pitch), math.degrees(yaw)


def roll_pitch_from_gravity(f) -> tuple[float, float]:
    """Roll and pitch (degrees) of a body whose accelerometer reads specific force `f` at rest."""
    fx, fy, fz = (float(v) for v in f)
    return math.degrees(math.atan2(fy, fz)), math.degrees(math.atan2(-fx, math.hypot(fy, fz)))


def quaternion_to_matrix(w: float, x: float, y: float, z: float) -> np.ndarray:
    """Rotation matrix of the quaternion (w, x, y, z), normalised first."""
    n = math.sqrt(w * w + x * x + y * y + z * z)
    w, x, y, z = w / n, x / n, y / n, z / n
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])


def matrix_to_quaternion(r: np.ndarray) -> tuple[float, float, float, float]:
    """(w, x, y, z) of a rotation matrix, w ≥ 0 where the pivot allows (Shepperd's method: the largest
    pivot, so no loss near 180°). Hand-written: the only library among the dependencies that has it is
    pycolmap, too heavy for the daemon's per-fix transforms; tests/test_frame_tree.py checks it against
    pycolmap's. The one conversion the transform trees (live /tf, products.mcap) use."""
    m = np.asarray(r, float)
    tr = m[0, 0] + m[1, 1] + m[2, 2]
    if tr > 0:
        s = 2.0 * math.sqrt(1.0 + tr)
        q = (s / 4, (m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s)
    else:
        i = int(np.argmax(np.diag(m)))
        j, k = (i + 1) % 3, (i + 2) % 3
        s = 2.0 * math.sqrt(max(1e-12, 1.0 + m[i, i] - m[j, j] - m[k, k]))
        v = [0.0, 0.0, 0.0]
        v[i], v[j], v[k] = s / 4, (m[j, i] + m[i, j]) / s, (m[k, i] + m[i, k]) / s
        q = ((m[k, j] - m[j, k]) / s, *v)
    return tuple(float(c) for c in q)  # type: ignore[return-value]


ENU_FROM_NWU = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
"""North-west-up vectors (the AHRS's convention) → east-north-up (REP-103, {W}): E = −W, N = N."""
