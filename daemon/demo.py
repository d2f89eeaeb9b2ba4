"""The README's main job: the real daemon against the built-in simulated site.

For now the site is the construction machine's IMU on a pty (standing on a 7° slope); later issues add
the UAV flight, the photos and the map. The demo writes its own config next to its data so a newcomer
can read it, runs the service with a live status line, then summarises the recording.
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

[sim]
imu = true                 # the daemon starts the simulated IMU itself, on a real pty
imu_link = "{link}"
imu_protocol = "rt-usb"
roll_deg = 3.0
pitch_deg = -7.0           # the study's slope
yaw_deg = 30.0
"""


def run_demo(data_dir: Path, seconds: float = 15.0) -> int:
    from .inspect_mcap import format_report, inspect_file
    from .service import Service, recordings_dir

    setup_logging("info")
    data_dir = data_dir.resolve()
    data_dir.mkdir(parents=True, exist_ok=True)
    link = data_dir / "imu.pty"
    cfg_path = data_dir / "slopemap.toml"
    cfg_path.write_text(DEMO_CONFIG.format(link=link))
    cfg = load_config(cfg_path)
    print(f"demo: config {cfg_path}\ndemo: simulated IMU (roll 3°, pitch −7°, yaw 30°) on {link}\n"
          f"demo: recording for {seconds:g} s into {recordings_dir(cfg)} (Ctrl-C stops early)", flush=True)
    before = set(recordings_dir(cfg).glob("*.mcap")) if recordings_dir(cfg).exists() else set()
    service = Service(cfg, status_interval_s=1.0, duration_s=seconds)
    service.install_signal_handlers()
    rc = service.run()
    new = sorted(set(recordings_dir(cfg).glob("*.mcap")) - before)
    if rc != 0 or not new:
        print("demo: the daemon did not finish a recording; see the log above", file=sys.stderr)
        return rc or 1
    for path in new:
        print(f"\ndemo: finished recording {path} ({os.path.getsize(path) / 1024:.0f} KiB)")
        print(format_report(inspect_file(path)))
    print("\ndemo: open the file in Foxglove, or run `slopemap inspect` on it.")
    return 0
