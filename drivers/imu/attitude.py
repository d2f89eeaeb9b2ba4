"""Machine attitude from the IMU: a continuous AHRS and a stationary gravity estimate for slope.

Two estimates, for two uses. The AHRS (x-io Fusion via ``imufusion``) follows the machine as it moves
and gives a heading; it is what operators watch live. The slope correction instead needs roll and
pitch as exactly as the sensor allows, and the best estimate of those is the mean gravity direction
while the machine stands still: averaging N samples beats any filter's steady state, and its spread
tells how much to trust it. Stillness is judged by `slopemap.core.stillness`, the same test the
pipeline applies to a whole flight record.

Frames and angle conventions are those of `slopemap.core.rotations`.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np

from ...core.rotations import roll_pitch_from_gravity
from ...core.stillness import StillnessCriteria, gravity_angles, window_is_still
from .sample import ImuSample


@dataclass(frozen=True, slots=True)
class GravityEstimate:
    """Roll and pitch from the mean gravity direction over a stationary stretch."""

    roll_deg: float
    pitch_deg: float
    roll_std_deg: float
    """Spread of the per-sample roll: the sensor noise, not the error of the mean."""
    pitch_std_deg: float
    samples: int
    window_s: float

    @property
    def roll_sem_deg(self) -> float:
        """Standard error of the mean roll, assuming independent samples."""
        return self.roll_std_deg / math.sqrt(max(1, self.samples))

    @property
    def pitch_sem_deg(self) -> float:
        return self.pitch_std_deg / math.sqrt(max(1, self.samples))

    def to_json_dict(self) -> dict:
        return {"roll_deg": self.roll_deg, "pitch_deg": self.pitch_deg, "roll_std_deg": self.roll_std_deg,
                "pitch_std_deg": self.pitch_std_deg, "samples": self.samples, "window_s": self.window_s}


@dataclass(frozen=True, slots=True)
class AttitudeEstimate:
    roll_deg: float
    pitch_deg: float
    yaw_deg: float
    quaternion: tuple[float, float, float, float]
    """(w, x, y, z), machine → world."""
    stationary: bool
    gravity: GravityEstimate | None
    warming_up: bool = False
    """True until a full stillness window has been seen."""

    def to_json_dict(self) -> dict:
        w, x, y, z = self.quaternion
        d = {"roll_deg": self.roll_deg, "pitch_deg": self.pitch_deg, "yaw_deg": self.yaw_deg,
             "quaternion": {"w": w, "x": x, "y": y, "z": z}, "source": "ahrs", "stationary": self.stationary}
        if self.gravity is not None:
            d["gravity"] = self.gravity.to_json_dict()
        return d


class StationaryGravity:
    """Judges stillness (`slopemap.core.stillness`) over a sliding window and averages gravity while
    the machine stays still.

    Samples enter the running mean only when the window ending at them is judged still, and the mean
    resets as soon as a window is not: the first samples of a movement (less than one evaluation
    period, 0.1 s) can leak in before the window notices; their effect is diluted by the many still ones.
    """

    def __init__(self, rate_hz: float, window_s: float = 2.0, gyro_std_dps: float = 0.5,
                 accel_std_g: float = 0.01, max_segment_s: float = 600.0):
        self.criteria = StillnessCriteria(window_s, gyro_std_dps, accel_std_g)
        self.window_n = self.criteria.window_samples(rate_hz)
        self.window_s = window_s
        self.rate_hz = rate_hz
        self.max_n = int(max_segment_s * rate_hz)
        self._acc: deque[tuple[float, float, float]] = deque(maxlen=self.window_n)
        self._gyr: deque[tuple[float, float, float]] = deque(maxlen=self.window_n)
        self._pending: list[tuple[float, float, float]] = []
        self.stationary = False
        self._reset_segment()

    @property
    def warming_up(self) -> bool:
        """True until one full window has been seen: stillness cannot be judged yet."""
        return len(self._acc) < self.window_n

    def _reset_segment(self) -> None:
        self._n = 0
        self._sum_f = np.zeros(3)
        self._sum_rp = np.zeros(2)
        self._sum_rp2 = np.zeros(2)
        self._roll_ref = 0.0

    def add(self, accel_g, gyro_dps) -> None:
        self._acc.append(tuple(accel_g))
        self._gyr.append(tuple(gyro_dps))
        self._pending.append(tuple(accel_g))

    def evaluate(self) -> GravityEstimate | None:
        """Judge the current window; fold the samples seen since the last call into the mean."""
        pending, self._pending = self._pending, []
        if len(self._acc) < self.window_n:
            self.stationary = False
            return None
        if not window_is_still(np.asarray(self._acc), np.asarray(self._gyr), self.criteria):
            self.stationary = False
            self._reset_segment()
            return None
        if not self.stationary:
            # Newly still: the whole window qualifies, not just what arrived since the last call.
            pending = list(self._acc)
            self.stationary = True
        if self._n < self.max_n and pending:
            f = np.asarray(pending)
            if self._n == 0:
                self._roll_ref = roll_pitch_from_gravity(f.mean(axis=0))[0]
            rp = gravity_angles(f, self._roll_ref)
            self._n += len(f)
            self._sum_f += f.sum(axis=0)
            self._sum_rp += rp.sum(axis=0)
            self._sum_rp2 += (rp * rp).sum(axis=0)
        return self.estimate()

    def estimate(self) -> GravityEstimate | None:
        if self._n == 0:
            return None
        roll, pitch = roll_pitch_from_gravity(self._sum_f / self._n)
        mean = self._sum_rp / self._n
        var = np.maximum(self._sum_rp2 / self._n - mean * mean, 0.0)
        std = np.sqrt(var * self._n / max(1, self._n - 1))
        return GravityEstimate(roll, pitch, float(std[0]), float(std[1]), self._n, self._n / self.rate_hz)


class AttitudeEstimator:
    """Feeds IMU samples, turned into the machine frame, to the AHRS and the gravity estimator."""

    def __init__(self, rate_hz: float, mounting: np.ndarray | None = None, window_s: float = 2.0,
                 gyro_std_dps: float = 0.5, accel_std_g: float = 0.01, ahrs_gain: float = 0.5):
        import imufusion

        self.rate_hz = rate_hz
        self.mounting = np.eye(3) if mounting is None else np.asarray(mounting, dtype=float)
        self._mount_is_identity = bool(np.allclose(self.mounting, np.eye(3)))
        self._ahrs = imufusion.Ahrs()
        settings = imufusion.AhrsSettings()
        settings.convention = imufusion.CONVENTION_NWU  # x north/forward, y west/left, z up
        settings.gain = ahrs_gain
        settings.sample_rate = int(round(rate_hz))
        self._ahrs.set_settings(settings)
        self._ahrs.set_sample_period(1.0 / rate_hz)
        self._quaternion_to_euler = imufusion.quaternion_to_euler
        self.gravity = StationaryGravity(rate_hz, window_s, gyro_std_dps, accel_std_g)
        self.samples = 0
        self.rejected = 0

    def _to_machine(self, v) -> np.ndarray:
        a = np.asarray(v, dtype=float)
        return a if self._mount_is_identity else self.mounting @ a

    def update(self, sample: ImuSample) -> None:
        gyr = self._to_machine(sample.gyro_dps)
        acc = self._to_machine(sample.accel_g)
        if not (np.isfinite(gyr).all() and np.isfinite(acc).all()):
            self.rejected += 1  # one NaN would poison the AHRS state for good
            return
        mag = None if sample.mag_ut is None else self._to_machine(sample.mag_ut)
        if mag is not None and np.isfinite(mag).all():
            self._ahrs.update(gyr, acc, mag)
        else:
            self._ahrs.update_no_magnetometer(gyr, acc)
        self.gravity.add(acc, gyr)
        self.samples += 1

    def estimate(self) -> AttitudeEstimate | None:
        """The current attitude; call at the publish rate (it judges stillness each time)."""
        if self.samples == 0:
            return None
        q = self._ahrs.get_quaternion()
        roll, pitch, yaw = (float(v) for v in self._quaternion_to_euler(q))
        grav = self.gravity.evaluate()
        return AttitudeEstimate(roll, pitch, yaw, tuple(float(v) for v in q), self.gravity.stationary, grav,
                                self.gravity.warming_up)
