"""One-way latency from a site daemon to an operator through a zenoh router, against a direct link.

    python bench/fleet.py [--seconds 10] [--rate 100] [--runs 3]

Three processes on 127.0.0.1, as in the field each with its own GIL:

- the router: ``slopemap router --listen tcp/127.0.0.1:P`` (a router-mode session of the pip build);
- the site: the real `Publisher` in this process, in client mode connected out to the router (how a
  site behind NAT reaches the office);
- the operator: a client session of the router in a child process (this script with ``--role op``).

For ``--seconds`` the site offers health messages at ``--rate`` per second and attitude at its own
limit (5 Hz, the publisher drops the rest) at the same time. One-way latency is the operator's
``time.time_ns()`` in its callback minus the ``t_ns`` the publisher stamped when the caller handed the
message over (same host, same clock): the publisher's queue and thread, JSON, zenoh twice (site →
router → operator) and the operator's callback. The same again with no router (the operator a peer
connected to the site's listening endpoint), for what the extra hop costs. Each case runs ``--runs``
times; the table shows the medians over the runs of each run's median, p99 and max.
"""

from __future__ import annotations

import argparse
import json
import socket
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Sequence
from pathlib import Path

# bench/zenoh.py sits beside this file and Python puts this folder first on sys.path: without this,
# `import zenoh` would import that script instead of the zenoh package.
_HERE = Path(__file__).resolve().parent
sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != _HERE]

from slopemap.daemon.publisher import Publisher, PublisherSettings, zenoh_config

PREFIX = "slopemap/benchsite"
ATTITUDE = {"roll_deg": 2.91, "pitch_deg": -7.03, "yaw_deg": 123.4, "stationary": True,
            "quaternion": {"w": 0.99, "x": 0.02, "y": -0.06, "z": 0.1},
            "gravity": {"roll_deg": 2.9, "pitch_deg": -7.0, "samples": 200}}


def health(i: int) -> dict:
    """A health message of the daemon's size (about 450 bytes as JSON)."""
    return {"uptime_s": 1234.5 + i, "imu_rate_hz": 100.02, "disk_free_mib": 48213.4,
            "recorder": {"messages": 123456 + i, "bytes": 98765432, "dropped": 0, "queue_depth": 3,
                         "file": "/var/lib/slopemap/recordings/north_20261214T101500Z.mcap.active", "error": ""},
            "imu": {"imu_connected": True, "imu_samples": 123000 + i, "imu_dropped": 0, "imu_bad_frames": 0},
            "uav": {"link_up": True, "messages": 45678, "bad_data": 0, "flight_state": "in_air"}}


# -- operator process --------------------------------------------------------------------------------
def run_operator(connect: str, mode: str) -> int:
    import zenoh

    session = zenoh.open(zenoh_config(mode=mode, connect=[connect]))
    lat: dict[str, list[int]] = {"health": [], "attitude": []}
    ready, done = threading.Event(), threading.Event()

    def on_sample(sample) -> None:
        now = time.time_ns()
        msg = json.loads(sample.payload.to_bytes())
        phase = msg.get("phase")
        if phase == "warmup":
            ready.set()
        elif phase == "done":
            done.set()
        elif phase == "measure":
            lat["attitude" if str(sample.key_expr).endswith("/attitude") else "health"].append(now - msg["t_ns"])

    sub = session.declare_subscriber(f"{PREFIX}/**", on_sample)
    ready.wait(30)
    print("ready", flush=True)
    done.wait(300)
    sub.undeclare()
    session.close()
    print(json.dumps({k: _stats(v) for k, v in lat.items()}), flush=True)
    return 0


def _stats(ns: list[int]) -> dict:
    s = sorted(ns)
    if not s:
        return {"n": 0}
    return {"n": len(s), "median_us": s[len(s) // 2] / 1e3, "p99_us": s[min(len(s) - 1, int(0.99 * len(s)))] / 1e3,
            "max_us": s[-1] / 1e3}


# -- site side ----------------------------------------------------------------------------------------
def free_endpoint() -> str:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return f"tcp/127.0.0.1:{s.getsockname()[1]}"


def _child(argv: list[str], ready_text: str, pub: Publisher | None = None):
    """A child process and its output lines, once a line holding `ready_text` came (warm-up meanwhile)."""
    proc = subprocess.Popen(argv, stdout=subprocess.PIPE, text=True)
    lines: list[str] = []
    reader = threading.Thread(target=lambda: lines.extend(proc.stdout), daemon=True)
    reader.start()
    deadline = time.monotonic() + 30
    while not any(ready_text in line for line in lines):
        if time.monotonic() > deadline or proc.poll() is not None:
            proc.kill()
            raise RuntimeError(f"{argv[2:4]} did not start")
        if pub is not None:
            pub.publish_health({"phase": "warmup"})
        time.sleep(0.05)
    return proc, lines, reader


def _offer(pub: Publisher, seconds: float, rate: float) -> None:
    """Health at `rate` and attitude as often as the publisher lets it out (5 Hz), for `seconds`."""
    period = 1.0 / rate
    t0 = t_next = time.perf_counter()
    i = 0
    while time.perf_counter() - t0 < seconds:
        pub.publish_health({**health(i), "phase": "measure"})
        if i % max(1, int(rate / 10)) == 0:  # offered at 10 Hz, sent at 5
            pub.publish_attitude({**ATTITUDE, "phase": "measure"})
        i += 1
        t_next += period
        time.sleep(max(0.0, t_next - time.perf_counter()))


def one_case(via_router: bool, args: argparse.Namespace) -> dict:
    """One run: the site publisher, the operator (through a router or directly), their latencies."""
    ep = free_endpoint()
    router = None
    if via_router:
        router, _, _ = _child([sys.executable, "-m", "slopemap.daemon.cli", "router", "--listen", ep], "listening on")
        settings = PublisherSettings(PREFIX, mode="client", listen=(), connect=(ep,))
    else:
        settings = PublisherSettings(PREFIX, listen=(ep,))
    pub = Publisher(settings, data_dir=Path(tempfile.mkdtemp())).start()
    op = None
    try:
        op, lines, reader = _child([sys.executable, __file__, "--role", "op", "--connect", ep,
                                    "--mode", "client" if via_router else "peer"], "ready", pub)
        time.sleep(0.5)
        _offer(pub, args.seconds, args.rate)
        deadline = time.monotonic() + 10
        while op.poll() is None and time.monotonic() < deadline:
            pub.publish_health({"phase": "done"})
            time.sleep(0.1)
        op.wait(10)
        reader.join(5)
        return json.loads(lines[-1])
    finally:
        if op is not None and op.poll() is None:
            op.kill()
        pub.close()
        if router is not None:
            router.terminate()
            router.wait(10)


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--role", choices=["bench", "op"], default="bench", help=argparse.SUPPRESS)
    ap.add_argument("--connect", help=argparse.SUPPRESS)
    ap.add_argument("--mode", default="client", help=argparse.SUPPRESS)
    ap.add_argument("--seconds", type=float, default=10.0, help="seconds of messages per run (default 10)")
    ap.add_argument("--rate", type=float, default=100.0, help="health messages per second (default 100)")
    ap.add_argument("--runs", type=int, default=3, help="runs per case; medians are shown (default 3)")
    args = ap.parse_args(argv)
    if args.role == "op":
        return run_operator(args.connect, args.mode)
    import logging

    logging.getLogger("slopemap.daemon.publisher").setLevel(logging.WARNING)
    rows = []
    for label, via in (("site → router → operator", True), ("site → operator (direct peer)", False)):
        runs = [one_case(via, args) for _ in range(args.runs)]
        for kind in ("health", "attitude"):
            med = {k: statistics.median(r[kind][k] for r in runs) for k in ("n", "median_us", "p99_us", "max_us")}
            rows.append(f"{label:<32} {kind:<9} {med['n']:>6.0f} {med['median_us']:>10.0f} {med['p99_us']:>9.0f} "
                        f"{med['max_us']:>9.0f}")
    print(f"One-way latency on 127.0.0.1, health at {args.rate:g}/s + attitude at 5 Hz for {args.seconds:g} s, "
          f"median of {args.runs} runs")
    print(f"{'path':<32} {'message':<9} {'n':>6} {'median µs':>10} {'p99 µs':>9} {'max µs':>9}")
    print("\n".join(rows))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
