"""When is the machine standing still: the one stillness test, for the live daemon and the pipeline.

The slope correction needs roll and pitch from the mean gravity direction while the machine stands
still. A window of IMU samples is still when the gyro's spread on every axis and the spread of the
accelerometer's magnitude both stay under their thresholds: the gyro catches turning, the magnitude
catches driving and vibration without being fooled by a steady tilt. The daemon judges the window
ending at the newest sample as samples stream in (`drivers.imu.attitude.StationaryGravity`); the
pipeline judges every window of a whole flight at once. Both call `still_windows`, so a record
replayed offline agrees with what the daemon saw live.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class StillnessCriteria:
    window_s: float = 2.0
    gyro_std_dps: float = 0.5
    """Largest gyro standard deviation (any axis) over a still window."""
    accel_std_g: float = 0.01
    """Largest standard deviation of the accelerometer magnitude over a still window."""

    def window_samples(self, rate_hz: float) -> int:
        """Samples in one window at `rate_hz` (never fewer than 5: a spread of 2 samples means nothing)."""
        return max(5, int(round(self.window_s * rate_hz)))


def rolling_std(x: np.ndarray, n: int) -> np.ndarray:
    """Population std over the `n` samples ending at each index along axis 0 (NaN for the first n−1)."""
    x = np.asarray(x, dtype=float)
    c1 = np.cumsum(np.insert(x, 0, 0.0, axis=0), axis=0)
    c2 = np.cumsum(np.insert(x * x, 0, 0.0, axis=0), axis=0)
    s1 = c1[n:] - c1[:-n]
    s2 = c2[n:] - c2[:-n]
    var = np.maximum(s2 / n - (s1 / n) ** 2, 0.0)
    out = np.full(x.shape, np.nan)
    out[n - 1:] = np.sqrt(var)
    return out


def still_windows(accel_g: np.ndarray, gyro_dps: np.ndarray, n: int, criteria: StillnessCriteria) -> np.ndarray:
    """For each sample, whether the window of `n` samples ending at it is still (False for the first n−1).

    `accel_g` and `gyro_dps` are (N, 3) in any one frame (the magnitude and per-axis spreads do not
    depend on which).
    """
    gyr_spread = rolling_std(gyro_dps, n).max(axis=1)
    acc_spread = rolling_std(np.linalg.norm(np.asarray(accel_g, dtype=float), axis=1), n)
    with np.errstate(invalid="ignore"):
        return (gyr_spread < criteria.gyro_std_dps) & (acc_spread < criteria.accel_std_g)  # NaN → False


def window_is_still(accel_g: np.ndarray, gyro_dps: np.ndarray, criteria: StillnessCriteria) -> bool:
    """Whether one whole window of samples is still."""
    return bool(still_windows(accel_g, gyro_dps, len(accel_g), criteria)[-1])


def still_samples(still_end: np.ndarray, n: int) -> np.ndarray:
    """A sample is still when some still window of `n` samples contains it (ending at it or later)."""
    still = np.zeros(len(still_end), dtype=bool)
    idx = np.flatnonzero(still_end)
    if idx.size:
        diff = np.zeros(len(still_end) + 1, dtype=int)
        np.add.at(diff, idx - n + 1, 1)
        np.add.at(diff, idx + 1, -1)
        still = np.cumsum(diff)[:-1] > 0
    return still


def gravity_angles(f: np.ndarray, roll_ref_deg: float) -> np.ndarray:
    """Per-sample (roll − `roll_ref_deg`, pitch) in degrees of specific forces `f` (N, 3), as (N, 2).

    Roll is taken about a reference and wrapped: a sensor mounted upside down sits at ±180°, where raw
    angles jump between +179.9 and −179.9 and a plain spread is meaningless.
    """
    f = np.asarray(f, dtype=float)
    roll = np.degrees(np.arctan2(f[:, 1], f[:, 2]))
    pitch = np.degrees(np.arctan2(-f[:, 0], np.hypot(f[:, 1], f[:, 2])))
    return np.stack([(roll - roll_ref_deg + 180.0) % 360.0 - 180.0, pitch], axis=1)
