"""The README's main job: the real daemon against the built-in simulated site, end to end.

1. `slopemap sim --scenario demo --render-only` builds the site: a 7° slope with pits, mounds and a
   road, the construction machine with four ArUco markers, a two-height survey rendered to JPEG
   (cached after the first run), `truth.json` and the marker layout.
2. The daemon starts from a config written next to the data (a newcomer can read it): the IMU on the
   pty the simulator will create, MAVLink on UDP, the marker layout, the pipeline on.
3. `slopemap sim --scenario demo` (its own process) streams the machine's IMU and flies the UAV: it
   arms, takes the photos, serves them over MAVLink FTP, lands.
4. The daemon records it, downloads the photos, writes the flight record, processes it in a child
   process (SfM, markers, scale and slope correction, products) and stops once the flight is done.
5. The demo prints the flight record, the report and the accuracy table against the site's truth.
"""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
import time
from pathlib import Path

from .config import Config, load_config
from .inspect_mcap import format_report, inspect_file
from .logs import setup_logging
from .service import Service

DEMO_CONFIG = """\
# Written by `slopemap demo`: the daemon on the built-in simulated site.
[site]
name = "demo"
description = "built-in simulated site"

[storage]
data_dir = "."
split_seconds = 600
flush_interval_s = 1.0
min_free_mib = 200

[imu]
port = "{link}"            # the simulator's pty; the daemon waits for it to appear
protocol = "auto"          # the RT binary stream is recognised by its header

[mavlink]
enabled = true
url = "udpin:127.0.0.1:{port}"   # the simulated UAV sends from its own process

[images]
camera_calibration = "{camera}"   # the survey camera's intrinsics, as a calibration would give them

[machine]
marker_layout = "{layout}"

[pipeline]
enabled = true
preset = "fast"

[zenoh]
enabled = true             # remote monitoring: `slopemap monitor --connect tcp/127.0.0.1:{zport} --site demo`
listen = ["tcp/127.0.0.1:{zport}"]
"""


def _free_port(kind) -> int:
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _last_view(text: str) -> str:
    """The monitor redraws a whole view at a time, separated by blank lines: the last complete one."""
    views = [v for v in text.strip().split("\n\n") if v.strip()]
    return views[-1] if views else "(the monitor printed nothing)"


def _sim_command(site: Path, scenario: str) -> list[str]:
    return [sys.executable, "-m", "slopemap.daemon.cli", "sim", "--scenario", scenario, "--out", str(site)]


def _write_config(data_dir: Path, site: Path) -> tuple[Config, int, int]:
    """The daemon's config next to the data (a newcomer can read it): (config, UAV port, zenoh port)."""
    link = data_dir / "imu.pty"
    port, zport = _free_port(socket.SOCK_DGRAM), _free_port(socket.SOCK_STREAM)
    cfg_path = data_dir / "slopemap.toml"
    cfg_path.write_text(DEMO_CONFIG.format(link=link, port=port, layout=site / "markers.toml", zport=zport,
                                           camera=site / "camera.json"))
    print(f"demo: daemon config {cfg_path}", flush=True)
    return load_config(cfg_path), port, zport


def _run_daemon(service: Service, sim_cmd: list[str], data_dir: Path, port: int, zport: int,
                time_scale: float) -> int:
    """The daemon until its flight is processed, with the simulator and a remote monitor beside it."""
    link = data_dir / "imu.pty"
    sim = subprocess.Popen([*sim_cmd, "--connect", f"udpout:127.0.0.1:{port}", "--imu-link", str(link),
                            "--time-scale", str(time_scale)], stdout=subprocess.DEVNULL)
    # An operator's monitor in its own process, as it would run on a laptop far from the site.
    monitor_log = data_dir / "monitor.txt"
    print(f"demo: a remote monitor follows over zenoh (tcp/127.0.0.1:{zport}); its view goes to {monitor_log}",
          flush=True)
    with open(monitor_log, "w") as mlog:
        monitor = subprocess.Popen([sys.executable, "-m", "slopemap.daemon.cli", "monitor", "--connect",
                                    f"tcp/127.0.0.1:{zport}", "--site", "demo", "--interval", "2"],
                                   stdout=mlog, stderr=subprocess.STDOUT)
    try:
        rc = service.run()
        time.sleep(2.5)  # the monitor redraws every 2 s: let it show the result it just received
    finally:
        for child in (sim, monitor):
            child.terminate()
            try:
                child.wait(10)
            except subprocess.TimeoutExpired:
                child.kill()
    return rc


def run_demo(data_dir: Path, seconds: float = 900.0, scenario: str = "demo", time_scale: float = 2.0) -> int:
    setup_logging("info")
    data_dir = data_dir.resolve()
    try:  # the default is ./demo-data: from an installed package, the folder the operator runs it in
        data_dir.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        print(f"demo: cannot create the data dir {data_dir}: {e.strerror} (choose one with --data-dir)",
              file=sys.stderr)
        return 2
    site = data_dir / "site"
    sim_cmd = _sim_command(site, scenario)
    print(f"demo: building the simulated site ({scenario} scenario; the first run renders its photos)", flush=True)
    if subprocess.run([*sim_cmd, "--render-only"]).returncode != 0:
        print("demo: the simulated site could not be built", file=sys.stderr)
        return 1
    cfg, port, zport = _write_config(data_dir, site)
    print(f"demo: the UAV flies at udp 127.0.0.1:{port}; the daemon records, "
          f"downloads, maps, and stops when the flight is processed (at most {seconds:g} s; Ctrl-C stops early)",
          flush=True)
    service = Service(cfg, status_interval_s=2.0, duration_s=seconds, stop_after_flights=1)
    service.install_signal_handlers()
    rc = _run_daemon(service, sim_cmd, data_dir, port, zport, time_scale)
    if rc != 0 or not service.flights_recorded:
        print("\ndemo: no flight was recorded; see the log above", file=sys.stderr)
        return rc or 1
    fid, record = service.flights_recorded[-1]
    print(f"\ndemo: flight {fid}: flight record {record} ({os.path.getsize(record) / 2**20:.1f} MiB)")
    print(format_report(inspect_file(record)))
    report_path = record.parent / "report.json"
    if not report_path.exists():
        print("\ndemo: the flight was not processed; see the log above", file=sys.stderr)
        return 1
    return _print_results(service, json.loads(report_path.read_text()), record.parent, site,
                          data_dir / "monitor.txt")


_PRODUCTS = (("report.html", "the page for the site"), ("report.json", ""), ("dem.tif", "heights, GeoTIFF"),
             ("slope.tif", "slope, GeoTIFF"), ("cloud.laz", "point cloud, LAZ"), ("cloud.ply", "point cloud, PLY"),
             ("products.mcap", "the map for Foxglove"), ("dem.npz", "for slopemap measure"),
             ("model", "COLMAP, in the map's frame"))
"""The products the demo names, in this order, with a word on each: only those the run made are listed."""


def product_list(out: Path) -> str:
    """"report.html (the page for the site), report.json, dem.tif (heights, GeoTIFF), …" of the files in `out`."""
    names = []
    for name, what in _PRODUCTS:
        p = Path(out) / name
        if p.exists():
            label = name + "/" if p.is_dir() else name
            names.append(f"{label} ({what})" if what else label)
    return ", ".join(names) or "none"


def _print_results(service: Service, report: dict, out: Path, site: Path, monitor_log: Path) -> int:
    """The report, the landing-to-map figure, the accuracy table and the monitor's last view."""
    from slopemap.pipeline.cli import main_evaluate, summary_text

    print("\n" + summary_text(report))
    if report.get("status") != "ok":
        return 1
    done = dict(service.flights_processed[-1][1]) if service.flights_processed else {}
    if "after_disarm_s" in done:
        feats = (report.get("sfm") or {}).get("features") or {}
        print(f"\ndemo: the corrected map was published {done['after_disarm_s']:.0f} s after the UAV disarmed "
              f"(pipeline {done.get('processing_s', float('nan')):.0f} s; {feats.get('from_cache', 0)} of "
              f"{feats.get('photos', 0)} photos described during the flight)")
    print(f"\ndemo: products in {out}: {product_list(out)}")
    print("\ndemo: accuracy against the simulated site's truth:")
    main_evaluate([str(out), "--truth", str(site / "truth.json")])
    print(f"\ndemo: the remote monitor's last view (from {monitor_log}):\n")
    print(_last_view(monitor_log.read_text()))
    return 0
