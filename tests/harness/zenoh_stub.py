"""A stand-in daemon for tests/test_zenoh.py: the real `Publisher` in its own process, fed by a script.

    python tests/harness/zenoh_stub.py --listen tcp/127.0.0.1:PORT --prefix slopemap/t --data-dir D --control C

It publishes health (4 Hz), attitude and UAV state (offered at 20 Hz: the publisher's rate limits
apply) until stopped, and the result of flight F0 once at start. The test steers it with files in the
control folder: ``fly`` runs flight F1's whole lifecycle and publishes its result (then writes
``flown``); ``burst`` offers BURST_N flight events as fast as possible and writes ``burst.json`` with
the per-call times and the publisher's counters. ``ready`` appears once the session is up;
``reprocess-<flight>`` when a reprocess command was accepted. SIGTERM closes the publisher cleanly;
it also stops by itself after --max-seconds or when its parent is gone, so no test leaks it.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import statistics
import sys
import time
from pathlib import Path

from slopemap.daemon.publisher import Publisher, PublisherSettings

BURST_N = 20000
FLIGHT_F1 = (
    [("started", {"system_id": 1}), ("airborne", {"system_id": 1})]
    + [("photos", {"captured": i}) for i in range(1, 6)]
    + [("ended", {"duration_s": 95.0, "photos": 5, "expected": 5, "link_losses": 0})]
    + [("photos", {"downloaded": i, "total": 5}) for i in range(1, 6)]
    + [("images_complete", {"photos": 5, "failed": 0}), ("recorded", {"photos": 5, "messages": 1234}),
       ("queued", {})]
    + [("stage", {"stage": s, "percent": p}) for s in ("extract", "match", "map") for p in (0, 50, 100)]
    + [("done", {})]
)


def parse_args(argv=None) -> argparse.Namespace:
    ap = argparse.ArgumentParser()
    ap.add_argument("--listen", action="append", required=True)
    ap.add_argument("--prefix", required=True)
    ap.add_argument("--data-dir", type=Path, required=True)
    ap.add_argument("--control", type=Path, required=True)
    ap.add_argument("--token", default="")
    ap.add_argument("--tls-cert", type=Path)
    ap.add_argument("--tls-key", type=Path)
    ap.add_argument("--mtls-ca", type=Path, help="require client certificates signed by this CA")
    ap.add_argument("--max-seconds", type=float, default=90.0)
    return ap.parse_args(argv)


def initial_flights() -> dict[str, dict]:
    return {"F0": {"id": "F0", "state": "done", "reason": "", "system_id": 1, "start_ns": 1, "end_ns": 2,
                   "link_losses": 0},
            "F1": {"id": "F1", "state": "armed", "reason": "", "system_id": 1, "start_ns": 3, "end_ns": None,
                   "link_losses": 0},
            "F2": {"id": "F2", "state": "processing", "reason": "", "system_id": 1, "start_ns": 5, "end_ns": 6,
                   "link_losses": 0}}


def start_publisher(args: argparse.Namespace, flights: dict[str, dict]) -> Publisher:
    ctl = args.control

    def on_reprocess(flight_id: str) -> bool:
        """Like `PipelineJobs.requeue`: only a finished or failed flight."""
        if flights[flight_id]["state"] not in ("done", "failed"):
            return False
        (ctl / f"reprocess-{flight_id}").write_text("requested")
        return True

    settings = PublisherSettings(args.prefix, listen=tuple(args.listen), command_token=args.token,
                                 tls_certificate=args.tls_cert, tls_private_key=args.tls_key,
                                 tls_root_ca_certificate=args.mtls_ca, tls_mtls=args.mtls_ca is not None)
    return Publisher(settings, data_dir=args.data_dir, list_flights=lambda: list(flights.values()),
                     on_reprocess=on_reprocess).start()


def publish_live(pub: Publisher) -> None:
    """Attitude and UAV state, offered at the loop's 20 Hz (the publisher's rate limits apply)."""
    pub.publish_attitude({"roll_deg": 3.0, "pitch_deg": -7.0, "yaw_deg": 30.0, "stationary": True,
                          "quaternion": {"w": 1.0, "x": 0.0, "y": 0.0, "z": 0.0}})
    pub.publish_uav_state(1, {"link_up": True, "armed": True, "rel_alt_m": 20.0, "lat_deg": 35.0, "lon_deg": 139.0})


def fly(pub: Publisher, flights: dict[str, dict], ctl: Path) -> None:
    """Flight F1's whole lifecycle, then its result."""
    for kind, fields in FLIGHT_F1:
        pub.publish_flight_event("F1", kind, fields)
        flights["F1"]["state"] = {"started": "armed", "airborne": "in_air", "ended": "landed",
                                  "stage": "processing"}.get(kind, flights["F1"]["state"])
        time.sleep(0.005)
    flights["F1"]["state"] = "done"
    pub.publish_result("F1", {"rmse_m": 0.024, "slope_deg": 6.9, "photos": 5})
    (ctl / "flown").write_text("ok")


def main(argv=None) -> int:
    args = parse_args(argv)
    ctl = args.control
    ctl.mkdir(parents=True, exist_ok=True)
    flights = initial_flights()
    pub = start_publisher(args, flights)
    stop = {"now": False}
    signal.signal(signal.SIGTERM, lambda *_: stop.update(now=True))
    pub.publish_result("F0", {"rmse_m": 0.031, "slope_deg": 7.2, "photos": 81})
    parent = os.getppid()
    t0 = time.monotonic()
    next_health = 0.0
    (ctl / "ready").write_text(str(os.getpid()))
    try:
        while not stop["now"] and time.monotonic() - t0 < args.max_seconds and os.getppid() == parent:
            now = time.monotonic()
            if now >= next_health:
                next_health = now + 0.25
                pub.publish_health({"uptime_s": round(now - t0, 3), "disk_free_mib": 4321.0,
                                    "recorder": {"messages": int(now * 100), "dropped": 0, "queue_depth": 0}})
            publish_live(pub)
            if (ctl / "fly").exists() and not (ctl / "flown").exists():
                fly(pub, flights, ctl)
            if (ctl / "burst").exists() and not (ctl / "burst.json").exists():
                burst(pub, ctl / "burst.json")
            time.sleep(0.05)
    finally:
        pub.close()
    return 0


def burst(pub: Publisher, out: Path) -> None:
    before = pub.stats()
    pad = "x" * 400  # about a health message's size
    times = []
    t_start = time.perf_counter()
    for i in range(BURST_N):
        t0 = time.perf_counter_ns()
        pub.publish_flight_event("B", "stage", {"stage": "burst", "percent": i, "pad": pad})
        times.append(time.perf_counter_ns() - t0)
    total = time.perf_counter() - t_start
    time.sleep(1.0)
    after = pub.stats()
    times.sort()
    tmp = out.with_suffix(".tmp")
    tmp.write_text(json.dumps({
        "n": BURST_N, "total_s": total, "median_us": statistics.median(times) / 1e3,
        "p99_us": times[int(0.99 * len(times))] / 1e3, "max_us": times[-1] / 1e3,
        "dropped": after.dropped - before.dropped, "published": after.published - before.published,
        "errors": after.errors - before.errors}))
    tmp.rename(out)


if __name__ == "__main__":
    sys.exit(main())
