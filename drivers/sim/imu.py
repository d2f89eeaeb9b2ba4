"""A simulated IMU on a real pty: real frames of a real protocol at the real rate.

The pty's slave end is symlinked at a stable path, as udev would name the real device, so the daemon
opens it with pyserial exactly as it opens hardware. Faults are the real ones: garbage bytes on the
line, frames lost inside the device (the counter jumps), and the device vanishing (the pty closes and
the link disappears) and coming back as a new pty at the same path.
"""

from __future__ import annotations

import errno
import logging
import math
import os
import threading
import time
import tty
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from slopemap.core.rotations import euler_to_matrix

from .imu_frames import ImuTruth, make_encoder

log = logging.getLogger(__name__)

EARTH_FIELD_UT = (20.0, 0.0, -45.0)
"""A mid-latitude geomagnetic field in the world frame (x true north, y west, z up), microtesla, with no
declination; `SimImuSettings.declination_deg` and `mag_disturbance_deg` turn its horizontal part."""


def magnetic_field_world(declination_deg: float = 0.0, disturbance_deg: float = 0.0) -> np.ndarray:
    """The field the IMU sees, in the world frame (x true north, y west, z up), microtesla.

    Magnetic north lies `declination_deg` east of true north (a compass bearing, east positive); the
    machine's steel turns the field it measures by `disturbance_deg` more (modelled as a turn of the
    horizontal field, which is what a compass on a stationary machine reads). East is −y, so the
    horizontal field turns clockwise seen from above: a counter-clockwise yaw read from it is the true
    yaw plus declination plus disturbance."""
    g = -math.radians(declination_deg + disturbance_deg)
    rz = np.array([[math.cos(g), -math.sin(g), 0.0], [math.sin(g), math.cos(g), 0.0], [0.0, 0.0, 1.0]])
    return rz @ np.asarray(EARTH_FIELD_UT, dtype=float)


@dataclass(frozen=True)
class SimImuSettings:
    protocol: str = "rt-usb"
    rate_hz: float | None = None
    """Defaults to the protocol's real rate."""
    roll_deg: float = 0.0
    pitch_deg: float = 0.0
    yaw_deg: float = 0.0
    mounting_deg: tuple[float, float, float] = (0.0, 0.0, 0.0)
    """How the IMU sits on the machine (roll, pitch, yaw of the IMU in the machine frame)."""
    accel_noise_g: float = 0.003
    """White noise per sample; an MPU-9250-class part at 100 Hz shows about 3 mg rms."""
    gyro_noise_dps: float = 0.05
    mag_noise_ut: float = 0.3
    declination_deg: float = 0.0
    """Magnetic declination at the site (east positive): magnetic north's compass bearing."""
    mag_disturbance_deg: float = 0.0
    """What the machine's steel adds to the compass error (degrees, the same sense as the declination)."""
    accel_bias_g: tuple[float, float, float] = (0.0, 0.0, 0.0)
    gyro_bias_dps: tuple[float, float, float] = (0.0, 0.0, 0.0)
    temperature_c: float = 25.0
    seed: int = 1
    drop_probability: float = 0.0
    """Chance that a frame is lost inside the device (its counter still advances)."""
    garbage_interval_s: float = 0.0
    """Every this many seconds (0: never) a burst of random bytes goes on the line."""
    garbage_bytes: int = 17
    encoder_options: dict = field(default_factory=dict)


class SimulatedImu:
    """Writes frames to a pty whose slave is linked at `link`; thread-based, start/stop."""

    def __init__(self, link: str | Path, settings: SimImuSettings = SimImuSettings(), *,
                 keep_bytes: bool = False):
        self.link = Path(link)
        self.settings = settings
        self.encoder = make_encoder(settings.protocol, **settings.encoder_options)
        self.rate_hz = settings.rate_hz or self.encoder.rate_hz
        self._rng = np.random.default_rng(settings.seed)
        self._truth_rotation = euler_to_matrix(settings.roll_deg, settings.pitch_deg, settings.yaw_deg)
        mount = euler_to_matrix(*settings.mounting_deg)
        # World → sensor: v_sensor = Mᵀ Rᵀ v_world.
        self._world_to_sensor = mount.T @ self._truth_rotation.T
        self.keep_bytes = keep_bytes
        self.written = bytearray()
        """Every byte that reached the pty, when `keep_bytes` (for end-to-end checks)."""
        self.frames_written = 0
        self.frames_dropped = 0
        self.frames_unread = 0
        """Frames the pty would not take (nobody reading and the buffer full): lost, as on a real line."""
        self.garbage_written = 0
        self.drop_times: list[float] = []
        """Monotonic times of the frames dropped on purpose, to match against what a reader counted."""
        self._paused = threading.Event()
        self._lock = threading.Lock()
        self._master: int | None = None
        self._slave: int | None = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._next_garbage = settings.garbage_interval_s or math.inf
        self._t0 = 0.0

    # -- pty lifecycle -------------------------------------------------------------------------
    def _open_pty(self) -> None:
        master, slave = os.openpty()
        # Raw mode: no echo, no CR/LF translation — a binary protocol must pass byte for byte.
        tty.setraw(slave)
        os.set_blocking(master, False)
        name = os.ttyname(slave)
        tmp = self.link.with_name(self.link.name + ".tmp")
        tmp.unlink(missing_ok=True)
        os.symlink(name, tmp)
        os.replace(tmp, self.link)
        self._master, self._slave = master, slave

    def _close_pty(self) -> None:
        self.link.unlink(missing_ok=True)
        for fd in (self._master, self._slave):
            if fd is not None:
                try:
                    os.close(fd)
                except OSError:
                    pass
        self._master = self._slave = None

    def start(self) -> "SimulatedImu":
        self.link.parent.mkdir(parents=True, exist_ok=True)
        with self._lock:
            self._open_pty()
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name="sim-imu", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(2.0)
        with self._lock:
            self._close_pty()

    def disconnect(self, seconds: float) -> None:
        """Pull the plug: the pty and its link vanish, and come back as a new pty after `seconds`."""
        with self._lock:
            self._close_pty()

        def replug() -> None:
            if not self._stop.wait(seconds):
                with self._lock:
                    if self._master is None:
                        self._open_pty()

        threading.Thread(target=replug, name="sim-imu-replug", daemon=True).start()

    def pause(self, paused: bool = True) -> None:
        """Stop (or resume) writing frames while keeping the pty open, as a device gone quiet."""
        if paused:
            self._paused.set()
        else:
            self._paused.clear()

    @property
    def connected(self) -> bool:
        return self._master is not None

    # -- signal --------------------------------------------------------------------------------
    def truth(self) -> ImuTruth:
        """One noisy, biased sample of a machine standing still at the configured attitude."""
        s = self.settings
        rng = self._rng
        f = self._world_to_sensor @ np.array([0.0, 0.0, 1.0])
        acc = f + np.asarray(s.accel_bias_g) + rng.normal(0.0, s.accel_noise_g, 3)
        gyr = np.asarray(s.gyro_bias_dps) + rng.normal(0.0, s.gyro_noise_dps, 3)
        field_w = magnetic_field_world(s.declination_deg, s.mag_disturbance_deg)
        mag = self._world_to_sensor @ field_w + rng.normal(0.0, s.mag_noise_ut, 3)
        return ImuTruth(tuple(gyr.tolist()), tuple(acc.tolist()), tuple(mag.tolist()), s.temperature_c)

    def inject_garbage(self, n: int | None = None) -> None:
        n = self.settings.garbage_bytes if n is None else n
        self._write(self._rng.integers(0, 256, n, dtype=np.uint8).tobytes(), garbage=True)

    def _write(self, data: bytes, garbage: bool = False) -> bool:
        with self._lock:
            if self._master is None:
                return False
            try:
                n = os.write(self._master, data)
            except OSError as e:
                if e.errno in (errno.EAGAIN, errno.EIO):
                    return False
                raise
            if self.keep_bytes:
                self.written += data[:n]
            if garbage:
                self.garbage_written += n
            # A partial write leaves a cut frame on the line (the reader resyncs): not "written".
            return n == len(data)

    def _run(self) -> None:
        period = 1.0 / self.rate_hz
        self._t0 = t0 = time.monotonic()
        k = 0
        while not self._stop.is_set():
            deadline = t0 + k * period
            delay = deadline - time.monotonic()
            if delay > 0 and self._stop.wait(delay):
                break
            k += 1
            if self._paused.is_set():
                continue
            elapsed = k * period
            if elapsed >= self._next_garbage:
                self._next_garbage += self.settings.garbage_interval_s
                self.inject_garbage()
            if self.settings.drop_probability and self._rng.random() < self.settings.drop_probability:
                self.encoder.skip()
                self.frames_dropped += 1
                self.drop_times.append(time.monotonic())
                continue
            frame = self.encoder.encode(self.truth())
            if self._write(frame):
                self.frames_written += 1
            else:
                self.frames_unread += 1
