"""The README's main job: the real daemon against the built-in simulated site.

The site so far: the construction machine's IMU on a pty (standing on a 7° slope) and a UAV in its
own process that flies a survey over MAVLink on UDP, takes photos and serves them over MAVLink FTP.
The demo writes its own config next to its data so a newcomer can read it, runs the daemon with a
live status line until the flight is recorded, then summarises the recording and the flight record.
Later issues add the rendered site, the map and its report.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

from .config import load_config
from .logs import setup_logging

DEMO_CONFIG = """\
# Written by `slopemap demo`: the daemon recording the simulated construction machine's IMU.
[site]
name = "demo"
description = "built-in simulated site"

[storage]
data_dir = "."
split_seconds = 600
flush_interval_s = 1.0

[imu]
port = "{link}"
protocol = "auto"          # the RT binary stream is recognised by its header

[mavlink]
enabled = true
url = "udpin:127.0.0.1:{port}"   # the simulated UAV sends from its own process

[sim]
imu = true                 # the daemon starts the simulated IMU itself, on a real pty
imu_link = "{link}"
imu_protocol = "rt-usb"
roll_deg = 3.0
pitch_deg = -7.0           # the study's slope
yaw_deg = 30.0
"""


def _free_udp_port() -> int:
    import socket

    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def run_demo(data_dir: Path, seconds: float = 120.0, photos: int = 20) -> int:
    import subprocess

    from .inspect_mcap import format_report, inspect_file
    from .service import Service, recordings_dir

    setup_logging("info")
    data_dir = data_dir.resolve()
    data_dir.mkdir(parents=True, exist_ok=True)
    link = data_dir / "imu.pty"
    cfg_path = data_dir / "slopemap.toml"
    port = _free_udp_port()
    cfg_path.write_text(DEMO_CONFIG.format(link=link, port=port))
    cfg = load_config(cfg_path)
    print(f"demo: config {cfg_path}\ndemo: simulated IMU (roll 3°, pitch −7°, yaw 30°) on {link}\n"
          f"demo: simulated UAV flying a {photos}-photo survey at udp 127.0.0.1:{port}\n"
          f"demo: recording into {recordings_dir(cfg)} until the flight is recorded "
          f"(at most {seconds:g} s; Ctrl-C stops early)", flush=True)
    before = set(recordings_dir(cfg).glob("*.mcap")) if recordings_dir(cfg).exists() else set()
    service = Service(cfg, status_interval_s=1.0, duration_s=seconds, stop_after_flights=1)
    service.install_signal_handlers()
    uav = subprocess.Popen([sys.executable, "-m", "slopemap.drivers.sim.uav", "--connect",
                            f"udpout:127.0.0.1:{port}", "--photos", str(photos), "--seed", "1"],
                           stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        rc = service.run()
    finally:
        uav.terminate()
        uav.wait(10)
    new = sorted(set(recordings_dir(cfg).glob("*.mcap")) - before)
    if rc != 0 or not new:
        print("demo: the daemon did not finish a recording; see the log above", file=sys.stderr)
        return rc or 1
    for path in new:
        print(f"\ndemo: continuous recording {path} ({os.path.getsize(path) / 1024:.0f} KiB)")
        print(format_report(inspect_file(path)))
    if not service.flights_recorded:
        print("\ndemo: no flight was recorded in time; see the log above", file=sys.stderr)
        return 1
    for fid, path in service.flights_recorded:
        print(f"\ndemo: flight {fid}: flight record {path} ({os.path.getsize(path) / 2**20:.1f} MiB), "
              f"photos in {path.parent / 'photos'}")
        print(format_report(inspect_file(path)))
    print("\ndemo: open the files in Foxglove, or run `slopemap inspect` on them.")
    return 0
