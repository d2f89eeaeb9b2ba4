"""``slopemap sim``: build and render a simulated site, write its truth, and fly it against a daemon.

    slopemap sim --scenario NAME|FILE [--out DIR] [--render-only]
                 [--connect udpout:127.0.0.1:14550] [--imu-link PATH] [--time-scale X]

Renders (or reuses from the cache) the scenario's photos, writes ``DIR/photos``, ``DIR/truth.json``,
``DIR/markers.toml`` and ``DIR/camera.json``; then, unless ``--render-only``, starts the machine's
simulated IMU on a pty at ``--imu-link`` and flies the simulated UAV at ``--connect`` until it
disarms. After the flight the UAV keeps serving its photos over MAVLink FTP (the daemon downloads
them after landing) for ``--linger`` seconds, or until interrupted.
"""

from __future__ import annotations

import argparse
import json
import logging
import signal
import sys
import threading
from pathlib import Path
from typing import Sequence

from ....core.progress import CountProgress
from .scenario import ScenarioError, scenario_names


def _parse_overrides(items: Sequence[str]) -> dict[str, str]:
    out = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or not key.strip():
            raise SystemExit(f"slopemap sim: --set expects KEY=VALUE (a TOML value), got {item!r}")
        out[key.strip()] = value.strip()
    return out


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        prog="slopemap sim", formatter_class=argparse.RawDescriptionHelpFormatter,
        description="Build and render a simulated site, write its truth, and fly it against a daemon.",
        epilog="Writes OUT/photos, OUT/truth.json (+ terrain_height.npy), OUT/markers.toml and OUT/camera.json;\n"
               "photos are rendered once and cached. Unless --render-only, the machine's IMU streams on a pty\n"
               "and the UAV flies the survey over MAVLink, then serves its photos over MAVLink FTP.")
    ap.add_argument("--scenario", required=True,
                    help=f"a scenario name ({', '.join(scenario_names()) or 'none found'}) or a TOML file")
    ap.add_argument("--out", type=Path, default=None, help="where to write photos and truth (default: ./sim-<name>)")
    ap.add_argument("--render-only", action="store_true", help="render and write the files, fly nothing")
    ap.add_argument("--connect", default="udpout:127.0.0.1:14550",
                    help="the UAV's MAVLink link: udpout:HOST:PORT (the daemon listens with udpin) or udpin:HOST:PORT")
    ap.add_argument("--imu-link", type=Path, default=None,
                    help="path of the simulated IMU's pty link (default: OUT/imu.pty); 'none' starts no IMU")
    ap.add_argument("--time-scale", type=float, default=1.0, help="fly this many times faster than real time")
    ap.add_argument("--linger", type=float, default=None,
                    help="seconds to keep serving photos after the UAV disarms (default: until interrupted)")
    ap.add_argument("--cache-dir", type=Path, default=None, help="render cache (default: ~/.cache/slopemap/sim)")
    ap.add_argument("--workers", type=int, default=2, help="render processes")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="override a scenario value, e.g. --set camera.nominal_focal_error=0.0 (repeatable)")
    ap.add_argument("--system-id", type=int, default=1)
    ap.add_argument("-v", "--verbose", action="store_true")
    return ap


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``slopemap sim``; returns the exit status."""
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.WARNING,
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    from .scenario import load_scenario
    from .site import Site

    try:
        scenario = load_scenario(args.scenario, overrides=_parse_overrides(args.set))
    except ScenarioError as e:
        print(f"slopemap sim: {e}", file=sys.stderr)
        return 2
    if args.time_scale <= 0:
        print("slopemap sim: --time-scale must be positive", file=sys.stderr)
        return 2
    out = args.out if args.out is not None else Path(f"sim-{scenario.name}")
    site = Site(scenario, cache_dir=args.cache_dir, workers=max(1, args.workers))
    print(f"sim: {site.summary()}", flush=True)

    bar = CountProgress("sim: rendering photos", "photos")

    def progress(done: int, total: int, name: str) -> None:
        if name:
            bar.update(done, total)

    try:
        report = site.render(progress)
    finally:
        bar.close()
    if report.rendered:
        print(f"sim: rendered {report.rendered} photos in {report.seconds:.1f} s "
              f"({report.seconds_per_photo:.2f} s per photo per worker, {report.cpu_seconds_per_photo:.2f} s CPU; "
              f"textures {report.texture_seconds:.1f} s), "
              f"{report.reused} reused from {report.folder}", flush=True)
    else:
        print(f"sim: all {report.reused} photos from the cache {report.folder}", flush=True)
    files = site.write(out)
    print(f"sim: wrote {files.photos_dir}/, {files.truth}, {files.markers}, {files.camera}", flush=True)
    for g in site.gauges:
        print(f"sim:   gauge {g.name!r} ({g.kind}): {g.distance_m:.4f} m", flush=True)
    change = json.loads(files.truth.read_text()).get("change")
    if change:
        print(f"sim:   change since {change['before']!r}: cut {change['cut_m3']:.3f} m³, "
              f"fill {change['fill_m3']:.3f} m³, changed {change['changed_area_m2']:.2f} m² of "
              f"{change['compared_area_m2']:.1f} m² compared; machine moved "
              f"{change['machine_shift_horizontal_m']:.3f} m, turned {change['machine_turn_deg']:+.2f}°", flush=True)
    if args.render_only:
        return 0
    return _fly(site, args, out)


def _fly(site, args, out: Path) -> int:
    from ..imu import SimulatedImu
    from ..uav import SimulatedUav

    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    imu = None
    link = args.imu_link if args.imu_link is not None else out / "imu.pty"
    if str(link) != "none":
        settings = site.imu_settings()
        imu = SimulatedImu(link, settings).start()
        print(f"sim: machine IMU ({settings.protocol}, roll {settings.roll_deg:.3f}° pitch {settings.pitch_deg:.3f}° "
              f"yaw {settings.yaw_deg:.2f}°) on {link} -> {imu.link.resolve()}", flush=True)
    mission = site.uav_mission()
    uav = SimulatedUav(args.connect, mission, system_id=args.system_id, time_scale=args.time_scale,
                       seed=site.scenario.seed)
    print(f"sim: UAV {args.system_id} flying {len(mission.captures)} photos over {mission.end_t_s:.0f} s of mission "
          f"time (x{args.time_scale:g}) at {args.connect}", flush=True)
    uav.start()
    taking = CountProgress("sim: photos taken", "photos")
    try:
        while not stop.is_set() and not uav.wait_until_disarmed(0.5):
            taking.update(uav.captures_taken, len(mission.captures))
        taking.close()
        if not stop.is_set():
            print(f"sim: UAV disarmed, {uav.captures_taken} photos taken; serving them over MAVLink FTP "
                  + ("until interrupted" if args.linger is None else f"for {args.linger:g} s"), flush=True)
            stop.wait(args.linger)
    finally:
        taking.close()
        uav.stop()
        if imu is not None:
            imu.stop()
    print(f"sim: stopped ({uav.stats})", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
