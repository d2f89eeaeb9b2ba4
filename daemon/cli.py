"""The one console script, ``slopemap``, and its subcommands."""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from slopemap.drivers.imu.protocols import DEVICES as IMU_DEVICES

from .config import ConfigError, load_config
from .logs import print_problem

DESCRIPTION = """\
slopemap: a field daemon that records a construction machine's IMU and a UAV's telemetry and photos
into MCAP files, and turns each flight into a metric, gravity-aligned terrain map."""


def _cmd_run(args) -> int:
    from .logs import setup_logging
    from .service import Service

    setup_logging(args.log_level, args.syslog_prefix)
    try:
        cfg = load_config(args.config)
    except ConfigError as e:
        print_problem(e)
        return 2
    service = Service(cfg, status_interval_s=args.status_interval, duration_s=args.duration)
    service.install_signal_handlers()
    return service.run()


def _cmd_check_config(args) -> int:
    try:
        cfg = load_config(args.config)
    except ConfigError as e:
        print_problem(e)
        return 2
    from .zenoh_auth import insecure_exposure

    exposed = insecure_exposure(cfg.zenoh) if cfg.zenoh.enabled else []
    verdict = "OK, INSECURE" if exposed else "OK"
    print(f"{args.config}: {verdict} (site {cfg.site.name!r}, data in {cfg.storage.data_dir}, "
          f"IMU {'on ' + cfg.imu.port if cfg.imu.enabled else 'off'}, digest {cfg.digest[:12]})")
    if exposed:  # valid, but say it as loudly as `run` will: a warning, with its journal priority
        print_problem(f"warning: zenoh.allow_insecure: anyone who reaches {', '.join(exposed)} may read, publish "
                      "and answer in this daemon's place (no TLS, authentication or access control there)",
                      priority=4)
    return 0


def _cmd_inspect(args) -> int:
    from .inspect_mcap import format_report, inspect_file

    status = 0
    for path in args.files:
        try:
            print(format_report(inspect_file(Path(path))))
        except (OSError, ValueError) as e:
            print_problem(f"{path}: cannot inspect: {e}")
            status = 1
    return status


def _cmd_sim_imu(args) -> int:
    from slopemap.drivers.sim.imu import SimImuSettings, SimulatedImu

    settings = SimImuSettings(protocol=args.protocol, roll_deg=args.roll, pitch_deg=args.pitch, yaw_deg=args.yaw,
                              seed=args.seed, drop_probability=args.drop, garbage_interval_s=args.garbage_every)
    sim = SimulatedImu(args.link, settings).start()
    print(f"simulated {args.protocol} IMU at {sim.rate_hz:g} Hz on {args.link} -> {sim.link.resolve()}",
          flush=True)
    import signal

    stop = {"now": False}

    def handler(*_):
        stop["now"] = True

    signal.signal(signal.SIGTERM, handler)
    signal.signal(signal.SIGINT, handler)
    t0 = time.monotonic()
    next_disconnect = args.disconnect_every or None
    try:
        while not stop["now"] and (not args.duration or time.monotonic() - t0 < args.duration):
            time.sleep(0.05)
            if next_disconnect and time.monotonic() - t0 >= next_disconnect:
                print(f"unplugging for {args.disconnect_for:g} s", flush=True)
                sim.disconnect(args.disconnect_for)
                next_disconnect += args.disconnect_every
    finally:
        sim.stop()
    print(f"wrote {sim.frames_written} frames, dropped {sim.frames_dropped} on purpose, "
          f"{sim.frames_unread} not taken by the pty", flush=True)
    return 0


def _cmd_demo(args) -> int:
    from .demo import run_demo

    return run_demo(Path(args.data_dir), seconds=args.seconds, scenario=args.scenario, time_scale=args.time_scale)


def version() -> str:
    """The installed package's version (importlib.metadata), "unknown" when run from an uninstalled tree."""
    from importlib import metadata

    try:
        return metadata.version("slopemap")
    except metadata.PackageNotFoundError:
        return "unknown"


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="slopemap", description=DESCRIPTION,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--version", action="version", version=f"slopemap {version()}")
    sub = p.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for add in (_add_run, _add_check_config, _add_inspect, _add_sim_imu, _add_monitor, _add_dashboard, _add_router,
                _add_passthrough, _add_demo):
        add(sub)
    return p


def _add_run(sub) -> None:
    r = sub.add_parser("run", help="run the daemon: record the IMU (and UAV) into MCAP until stopped",
                       description="Run the daemon from a config file. Records until SIGTERM/SIGINT, then "
                                   "finishes every file. Tells systemd it is ready and pets its watchdog "
                                   "when NOTIFY_SOCKET is set.")
    r.add_argument("--config", "-c", required=True, help="TOML config file (see fixtures/slopemap.toml)")
    r.add_argument("--status-interval", type=float, default=None, metavar="S",
                   help="print a live status line (rate, attitude, file) every S seconds")
    r.add_argument("--duration", type=float, default=None, metavar="S", help="stop by itself after S seconds")
    r.add_argument("--log-level", default="info", choices=["debug", "info", "warning", "error"])
    r.add_argument("--syslog-prefix", default="auto", choices=["auto", "yes", "no"],
                   help="start each log line with its syslog priority (<4> warning, <6> info…) for journald; "
                        "auto: when stderr is the journal (JOURNAL_STREAM)")
    r.set_defaults(func=_cmd_run)


def _add_check_config(sub) -> None:
    c = sub.add_parser("check-config", help="validate a config file and list every problem with its key",
                       description="Validate a config without starting anything; exits 2 and prints each "
                                   "problem (unknown keys, wrong types, missing port, bad rotation).")
    c.add_argument("config")
    c.set_defaults(func=_cmd_check_config)


def _add_inspect(sub) -> None:
    i = sub.add_parser("inspect", help="summarise MCAP files: channels, counts, time span, rates, gaps",
                       description="Summarise recordings by reading every record; unfinished (.mcap.active) "
                                   "and truncated files are read as far as they go.")
    i.add_argument("files", nargs="+")
    i.set_defaults(func=_cmd_inspect)


def _add_sim_imu(sub) -> None:
    s = sub.add_parser("sim-imu", help="run a simulated IMU on a pty (real frames at the real rate)",
                       description="Create a pty linked at LINK and write IMU frames of the chosen protocol "
                                   "for a machine standing at the given attitude, with noise and optional faults.")
    s.add_argument("--link", required=True, help="path of the symlink to the pty (point imu.port here)")
    s.add_argument("--protocol", default="rt-usb", choices=IMU_DEVICES)
    s.add_argument("--roll", type=float, default=0.0, help="machine roll, degrees")
    s.add_argument("--pitch", type=float, default=0.0, help="machine pitch, degrees")
    s.add_argument("--yaw", type=float, default=0.0, help="machine yaw, degrees")
    s.add_argument("--seed", type=int, default=1)
    s.add_argument("--drop", type=float, default=0.0, help="probability a frame is lost in the device")
    s.add_argument("--garbage-every", type=float, default=0.0, metavar="S", help="garbage burst every S s")
    s.add_argument("--disconnect-every", type=float, default=0.0, metavar="S", help="unplug every S s")
    s.add_argument("--disconnect-for", type=float, default=2.0, metavar="S", help="stay unplugged S s")
    s.add_argument("--duration", type=float, default=0.0, metavar="S", help="stop after S s (0: run on)")
    s.set_defaults(func=_cmd_sim_imu)


def _add_monitor(sub) -> None:
    from .monitor import fetch_command, fetch_parser, monitor_command, monitor_parser

    mo = sub.add_parser("monitor", help="the operator's live view over zenoh (alive, health, attitude, UAV, flights)",
                        description="Connect to a daemon over zenoh and show its live state; see daemon/publisher.py "
                                    "for the key space and payloads.")
    monitor_parser(mo)
    mo.set_defaults(func=monitor_command)
    fe = sub.add_parser("fetch", help="download a flight's product over zenoh (no file: list them)",
                        description="Fetch a product file of a flight from a daemon over zenoh, in pieces, "
                                    "checked for size and SHA-256.")
    fetch_parser(fe)
    fe.set_defaults(func=fetch_command)


def _add_dashboard(sub) -> None:
    from .dashboard import dashboard_command, dashboard_parser

    da = sub.add_parser("dashboard", help="the fleet view in a browser, live from zenoh (serves on 127.0.0.1)",
                        description="Follow one or several sites over zenoh and serve one self-contained page "
                                    "with each site's liveness, health, attitude, UAV, flights and last result.")
    dashboard_parser(da)
    da.set_defaults(func=dashboard_command)


def _add_router(sub) -> None:
    from .router import router_command, router_parser

    ro = sub.add_parser("router", help="run zenoh's router for many sites and operators (until SIGTERM)",
                        description="Open a zenoh session in router mode on the given endpoints: site daemons "
                                    "connect out to it, operators connect to it. Runs until SIGTERM/SIGINT.")
    router_parser(ro)
    ro.set_defaults(func=router_command)


def _add_passthrough(sub) -> None:
    """Commands whose options belong to another module: listed here for --help, dispatched in main()."""
    for name, (_module, _func, text) in PASSTHROUGH.items():
        sub.add_parser(name, help=text, add_help=False)


def _add_demo(sub) -> None:
    d = sub.add_parser("demo", help="the main job on the built-in simulated site, end to end",
                       description="Run the real daemon against the simulated site, print live progress, "
                                   "then summarise what was recorded.")
    d.add_argument("--data-dir", default="demo-data", help="where the demo's recordings go")
    d.add_argument("--seconds", type=float, default=900.0, help="give up after this long")
    d.add_argument("--scenario", default="demo", help="the simulated site's scenario (demo, tiny, paper or a file)")
    d.add_argument("--time-scale", type=float, default=2.0,
                   help="how much faster than real time the UAV flies (1: as in the field)")
    d.set_defaults(func=_cmd_demo)


PASSTHROUGH = {
    "sim": ("slopemap.drivers.sim.site.cli", "main",
            "the simulated site: render a scenario's flight (cached), write its truth, fly it at a daemon"),
    "sim-uav": ("slopemap.drivers.sim.uav", "main",
                "fly a simulated UAV (autopilot, camera, MAVLink FTP) at a daemon"),
    "process": ("slopemap.pipeline.cli", "main_process",
                "turn a flight record (or a folder of photos) into the corrected map and its report"),
    "measure": ("slopemap.pipeline.cli", "main_measure",
                "distance between two points, or mean slope of a region, of a processed map"),
    "evaluate": ("slopemap.pipeline.cli", "main_evaluate",
                 "compare a processed map with the simulated site's truth (gauges like the study's Table I)"),
    "change": ("slopemap.pipeline.cli", "main_change",
               "what changed between two processed flights of a site (DoD, volumes, the machine's move)"),
}
"""Subcommands that parse their own options (`slopemap NAME --help` shows them)."""


EX_SOFTWARE = 70
"""sysexits.h: an internal error (what the last line of defence in `main` exits with)."""


def _dispatch(argv: list[str]) -> int:
    if argv and argv[0] in PASSTHROUGH:
        import importlib

        module, func, _ = PASSTHROUGH[argv[0]]
        return getattr(importlib.import_module(module), func)(argv[1:])
    args = build_parser().parse_args(argv)
    return args.func(args)


def main(argv: list[str] | None = None) -> int:
    """Every command; an exception no command expected is one line (the traceback goes to the debug log,
    or to stderr with SLOPEMAP_DEBUG=1). The last line of defence: each bad input has its own message."""
    argv = sys.argv[1:] if argv is None else list(argv)
    try:
        return _dispatch(argv)
    except KeyboardInterrupt:
        print_problem("interrupted", 4)
        return 130
    except Exception as e:  # noqa: BLE001 - see the docstring
        import logging
        import os

        logging.getLogger("slopemap").debug("unexpected error in %s", argv[:1], exc_info=True)
        if os.environ.get("SLOPEMAP_DEBUG"):
            import traceback

            traceback.print_exc()
        name = " ".join(["slopemap", *argv[:1]])
        what = " ".join(str(e).split())[:300]
        print_problem(f"{name}: unexpected error: {type(e).__name__}: {what} (SLOPEMAP_DEBUG=1 shows the traceback)")
        return EX_SOFTWARE


if __name__ == "__main__":
    sys.exit(main())
