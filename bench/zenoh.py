"""Zenoh publishing on loopback: rate (msgs/s) and one-way latency of a health-sized JSON message.

    python bench/zenoh.py [--seconds 3] [--latency-count 2000] [--latency-rate 200] [--runs 3]

The daemon's side is the real `Publisher` (peer, listening on 127.0.0.1, scouting off) in this
process; the subscriber is a plain zenoh peer session in a child process (this script with
``--role sub``), so both sides pay for their own GIL, as in the field. Each run measures:

- latency: messages offered at ``--latency-rate`` per second; one-way latency is the subscriber's
  ``time.time_ns()`` at its callback minus the ``t_ns`` the publisher stamped when the caller handed
  the message over, so it includes the queue, the publisher thread, JSON encoding, zenoh and the
  subscriber's callback dispatch (same host, same clock). The same for a bare ``session.put`` of the
  same bytes, for what the queue and thread add.
- rate: the caller offers as fast as the queue takes without dropping (it backs off while the queue
  is over half full), for ``--seconds``; the rate is what the subscriber received per second. The
  same for a bare ``session.put`` loop (``CongestionControl.DROP``): sent and received per second.
- caller: the cost of one ``publish_health`` call (enqueue only), median and p99 in microseconds,
  with the publisher thread draining at the same time.

Each case runs ``--runs`` times; the table shows medians of the runs.

    python bench/zenoh.py --flood [--flood-n 400] [--piece-mib 4] [--runs 3]

measures the query side instead: the real `Publisher` on a temporary data dir with one known flight
and a 4 MiB product; one child process (``--role flood``) sends ``--flood-n`` parallel requests for a
whole-file piece, another (``--role probe``) asks for metadata (the flight list, the flight's result,
its file listing) one at a time, first on a quiet daemon, then during the flood. It reports the pieces
answered and refused "busy", the metadata queries refused, their latency (median, p99, max), the
largest file data the pieces lane held at once, and the daemon process's peak RSS growth.
"""

from __future__ import annotations

import argparse
import json
import resource
import socket
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable, Sequence
from pathlib import Path

# This file is called zenoh.py and Python puts its folder first on sys.path: without this,
# `import zenoh` would import this script instead of the zenoh package.
_HERE = Path(__file__).resolve().parent
sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != _HERE]

from slopemap.daemon.publisher import Publisher, PublisherSettings, encode_payload, zenoh_config

PREFIX = "slopemap/bench"


def health_fields(i: int) -> dict:
    """What `Service._write_health` sends, with plausible values (about 450 bytes as JSON)."""
    return {"uptime_s": 1234.567 + i, "imu_rate_hz": 100.02,
            "recorder": {"messages": 123456 + i, "bytes": 98765432, "dropped": 0, "queue_depth": 3,
                         "file": "/var/lib/slopemap/recordings/north_20261214T101500Z.mcap.active", "error": ""},
            "imu": {"imu_connected": True, "imu_bytes": 4567890, "imu_samples": 123000 + i, "imu_dropped": 0,
                    "imu_bad_frames": 0, "imu_discarded_bytes": 0, "imu_disconnects": 0},
            "uav": {"link_up": True, "messages": 45678, "bad_data": 0, "bytes": 3456789, "flight_state": "in_air"},
            "disk_free_mib": 48213.4}


# -- subscriber process -------------------------------------------------------------------------------
def run_subscriber(connect: str) -> int:
    import zenoh

    session = zenoh.open(zenoh_config(connect=[connect]))
    phases: dict[str, dict] = {}
    done = threading.Event()
    ready = threading.Event()

    def on_sample(sample) -> None:
        now = time.time_ns()
        msg = json.loads(sample.payload.to_bytes())
        phase = msg.get("phase", "")
        if phase == "warmup":
            ready.set()
            return
        if phase == "done":
            done.set()
            return
        p = phases.setdefault(phase, {"n": 0, "lat": [], "first": now, "last": now})
        p["n"] += 1
        p["last"] = now
        if phase.startswith("latency"):
            p["lat"].append(now - msg["t_ns"])

    sub = session.declare_subscriber(f"{PREFIX}/**", on_sample)
    ready.wait(30)
    print("ready", flush=True)
    done.wait(300)
    sub.undeclare()
    session.close()
    out = {}
    for name, p in phases.items():
        lat = sorted(p["lat"])
        out[name] = {"n": p["n"], "seconds": (p["last"] - p["first"]) / 1e9,
                     "median_us": lat[len(lat) // 2] / 1e3 if lat else None,
                     "p99_us": lat[min(len(lat) - 1, int(0.99 * len(lat)))] / 1e3 if lat else None,
                     "max_us": lat[-1] / 1e3 if lat else None}
    print(json.dumps(out), flush=True)
    return 0


# -- query flood: flooder and prober processes --------------------------------------------------------
FLOOD_FLIGHT = "F0"


def _open_connected(connect: str):
    """A peer session that has seen the publisher answer the flight list."""
    import zenoh

    session = zenoh.open(zenoh_config(connect=[connect]))
    deadline = time.monotonic() + 30
    while not any(r.ok is not None for r in session.get(f"{PREFIX}/flights", timeout=1)):
        if time.monotonic() > deadline:
            raise RuntimeError("the publisher never answered")
    return session


def run_flood(connect: str, n: int, piece_bytes: int) -> int:
    """`n` parallel requests for one piece of `piece_bytes`; prints {ok, busy, other, seconds}."""
    import zenoh

    session = _open_connected(connect)
    counts = {"ok": 0, "busy": 0, "other": 0, "no_reply": 0}
    lock, done, left = threading.Lock(), threading.Event(), [n]

    def on_reply(reply) -> None:
        err = reply.err.payload.to_bytes() if reply.err is not None else b""
        with lock:
            counts["ok" if reply.ok is not None else "busy" if b"busy" in err else "other"] += 1

    def on_done() -> None:
        with lock:
            left[0] -= 1
            if left[0] == 0:
                done.set()

    print("ready", flush=True)
    t0, wall0 = time.perf_counter(), time.time()
    sel = zenoh.Selector(f"{PREFIX}/flights/{FLOOD_FLIGHT}/files/cloud.ply", {"offset": "0", "length": str(piece_bytes)})
    for _ in range(n):
        session.get(sel, zenoh.handlers.Callback(on_reply, on_done), timeout=120)
    done.wait(180)
    counts["seconds"] = time.perf_counter() - t0
    counts["wall"] = (wall0, time.time())
    counts["no_reply"] = n - counts["ok"] - counts["busy"] - counts["other"]
    session.close()
    print(json.dumps(counts), flush=True)
    return 0


def _probe_once(session, key: str) -> tuple[float, bool, float]:
    """(latency s, answered ok, wall clock at the start)."""
    wall, t0 = time.time(), time.perf_counter()
    replies = list(session.get(key, timeout=10))
    return time.perf_counter() - t0, bool(replies) and replies[0].ok is not None, wall


def run_probe(connect: str, quiet_n: int) -> int:
    """Metadata queries one after another: `quiet_n` on a quiet daemon (then prints "quiet"), then
    until stdin says stop; prints {phase: [(latency, ok, wall), ...]} (the caller keeps the probes
    that started while the flood was on)."""
    session = _open_connected(connect)
    keys = [f"{PREFIX}/flights", f"{PREFIX}/flights/{FLOOD_FLIGHT}/result", f"{PREFIX}/flights/{FLOOD_FLIGHT}/files"]
    stop = threading.Event()
    threading.Thread(target=lambda: (sys.stdin.readline(), stop.set()), daemon=True).start()
    phases: dict[str, list[tuple[float, bool, float]]] = {"quiet": [], "flood": []}
    for i in range(quiet_n):
        phases["quiet"].append(_probe_once(session, keys[i % 3]))
    print("quiet", flush=True)
    i = 0
    while not stop.is_set():
        phases["flood"].append(_probe_once(session, keys[i % 3]))
        i += 1
    session.close()
    print(json.dumps(phases), flush=True)
    return 0


def _latency_figures(got: list) -> dict:
    lat = sorted(t for t, _, _ in got)
    pick = (lambda q: lat[min(len(lat) - 1, int(q * len(lat)))] * 1e3) if lat else (lambda q: None)
    return {"n": len(got), "refused": sum(1 for _, ok, _ in got if not ok), "median_ms": pick(0.5),
            "p99_ms": pick(0.99), "max_ms": lat[-1] * 1e3 if lat else None}


def _child(role: str, endpoint: str, *extra: str) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, __file__, "--role", role, "--connect", endpoint, *extra],
                            stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)


def _expect(proc: subprocess.Popen, line: str) -> None:
    got = proc.stdout.readline().strip()  # blocks: each child prints its marker or exits (its sessions time out)
    if got != line:
        proc.kill()
        raise RuntimeError(f"expected {line!r} from a child, got {got!r}")


def flood_run(args: argparse.Namespace) -> dict:
    """One flood: a Publisher on a fresh data dir, the prober's quiet phase, the flood beside it."""
    data = Path(tempfile.mkdtemp())
    (data / "flights" / FLOOD_FLIGHT).mkdir(parents=True)
    (data / "flights" / FLOOD_FLIGHT / "cloud.ply").write_bytes(bytes(args.piece_mib << 20))
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    rows = [{"id": FLOOD_FLIGHT, "state": "done"}]
    pub = Publisher(PublisherSettings(PREFIX, listen=(endpoint,)), data_dir=data, list_flights=lambda: rows).start()
    pub.publish_result(FLOOD_FLIGHT, {"rmse_m": 0.02})
    rss0 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    probe = flood = None
    try:
        probe = _child("probe", endpoint, "--quiet-n", "60")
        _expect(probe, "quiet")
        flood = _child("flood", endpoint, "--flood-n", str(args.flood_n), "--piece-mib", str(args.piece_mib))
        _expect(flood, "ready")
        counts = json.loads(flood.stdout.readline())
        probe.stdin.write("stop\n")
        probe.stdin.flush()
        got = json.loads(probe.stdout.readline())
        w0, w1 = counts["wall"]
        lat = {"quiet": _latency_figures(got["quiet"]),
               "flood": _latency_figures([g for g in got["flood"] if w0 <= g[2] <= w1])}
    finally:
        for child in (probe, flood):
            if child is not None:
                child.kill()
                child.wait(10)
        lanes = pub.query_lanes() if hasattr(pub, "query_lanes") else {"pieces": {"max_in_flight_bytes": -1}}
        pub.close()
    return {"pieces": counts, "probe": lat, "max_piece_bytes_held": lanes["pieces"]["max_in_flight_bytes"],
            "rss_growth_mib": (resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - rss0) / 1024}


def flood_table(runs: list[dict], args: argparse.Namespace) -> str:
    def med(f) -> float:
        return statistics.median(f(r) for r in runs)

    rows = [[f"{phase} ({'while the flood is on' if phase == 'flood' else 'no flood'})",
             f"{med(lambda r: r['probe'][phase]['n']):.0f}", f"{med(lambda r: r['probe'][phase]['refused']):.0f}",
             f"{med(lambda r: r['probe'][phase]['median_ms']):.1f}", f"{med(lambda r: r['probe'][phase]['p99_ms']):.1f}",
             f"{med(lambda r: r['probe'][phase]['max_ms']):.1f}"] for phase in ("quiet", "flood")]
    pieces = [[f"{args.flood_n} x {args.piece_mib} MiB", f"{med(lambda r: r['pieces']['ok']):.0f}",
               f"{med(lambda r: r['pieces']['busy']):.0f}",
               f"{med(lambda r: r['pieces']['other'] + r['pieces']['no_reply']):.0f}",
               f"{med(lambda r: r['pieces']['seconds']):.2f}", f"{med(lambda r: r['max_piece_bytes_held']) / 2**20:.0f}",
               f"{med(lambda r: r['rss_growth_mib']):.0f}"]]
    return "\n\n".join([
        format_table(f"Metadata queries (flights, result, files listing), one at a time (median of {len(runs)} runs)",
                     ["phase", "queries", "refused", "median ms", "p99 ms", "max ms"], rows),
        format_table("File-piece flood, parallel requests", ["flood", "answered", "busy", "other/none", "seconds",
                                                            "MiB held (max)", "RSS growth MiB"], pieces)])


# -- publisher side -----------------------------------------------------------------------------------
def free_tcp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_drained(pub: Publisher, timeout: float = 10.0) -> None:
    deadline = time.monotonic() + timeout
    while pub.stats().queue_depth and time.monotonic() < deadline:
        time.sleep(0.01)
    time.sleep(0.2)


def _start_subscriber(pub: Publisher, endpoint: str) -> tuple[subprocess.Popen, list[str], threading.Thread]:
    """The subscriber process, once it said "ready" (health keeps flowing meanwhile)."""
    sub = subprocess.Popen([sys.executable, __file__, "--role", "sub", "--connect", endpoint],
                           stdout=subprocess.PIPE, text=True)
    lines: list[str] = []
    reader = threading.Thread(target=lambda: lines.extend(sub.stdout), daemon=True)
    reader.start()
    deadline = time.monotonic() + 30
    while "ready\n" not in lines:
        if time.monotonic() > deadline or sub.poll() is not None:
            sub.kill()
            raise RuntimeError("the subscriber process did not start")
        pub.publish_health({"phase": "warmup"})
        time.sleep(0.05)
    wait_drained(pub)
    return sub, lines, reader


def _paced(count: int, rate: float, send: Callable[[int], None]) -> None:
    """`send(i)` for i < count at `rate` per second."""
    period = 1.0 / rate
    t_next = time.perf_counter()
    for i in range(count):
        send(i)
        t_next += period
        time.sleep(max(0.0, t_next - time.perf_counter()))


def _publisher_rate(pub: Publisher, seconds: float) -> dict:
    """Offer health as fast as the queue drains for `seconds`: offered rate, drops, caller time."""
    before = pub.stats()
    half = pub.settings.queue_size // 2
    caller_ns: list[int] = []
    t0 = time.perf_counter()
    i = 0
    while time.perf_counter() - t0 < seconds:
        if pub.stats().queue_depth > half:
            time.sleep(0.0002)
            continue
        fields = {**health_fields(i), "phase": "rate"}
        c0 = time.perf_counter_ns()
        pub.publish_health(fields)
        caller_ns.append(time.perf_counter_ns() - c0)
        i += 1
    wait_drained(pub)
    after = pub.stats()
    caller_ns.sort()
    return {"rate_offered": i / seconds, "rate_dropped": after.dropped - before.dropped,
            "caller_median_us": caller_ns[len(caller_ns) // 2] / 1e3,
            "caller_p99_us": caller_ns[int(0.99 * len(caller_ns))] / 1e3}


def _raw_rate(raw_pub, seconds: float) -> float:
    """Puts per second of a bare put loop of one health-sized payload."""
    data = encode_payload({**health_fields(0), "phase": "rate_raw", "t_ns": 0})
    n = 0
    t0 = time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        raw_pub.put(data)
        n += 1
    return n / (time.perf_counter() - t0)


def _measure(pub: Publisher, args: argparse.Namespace) -> dict:
    """Latency and rate, each through the Publisher and as bare puts of the same bytes."""
    import zenoh

    _paced(args.latency_count, args.latency_rate,
           lambda i: pub.publish_health({**health_fields(i), "phase": "latency"}))
    wait_drained(pub)
    raw_pub = pub.session.declare_publisher(f"{PREFIX}/raw", congestion_control=zenoh.CongestionControl.DROP)
    _paced(args.latency_count, args.latency_rate, lambda i: raw_pub.put(
        encode_payload({**health_fields(i), "phase": "latency_raw", "t_ns": time.time_ns()})))
    time.sleep(0.3)
    result = _publisher_rate(pub, args.seconds)
    result["raw_sent_per_s"] = _raw_rate(raw_pub, args.seconds)
    time.sleep(0.5)
    raw_pub.undeclare()
    return result


def one_run(args: argparse.Namespace) -> dict:
    port = free_tcp_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    pub = Publisher(PublisherSettings(PREFIX, listen=(endpoint,)), data_dir=Path(tempfile.mkdtemp())).start()
    sub = None
    try:
        sub, lines, reader = _start_subscriber(pub, endpoint)
        result = _measure(pub, args)
        deadline = time.monotonic() + 10
        while sub.poll() is None and time.monotonic() < deadline:
            pub.publish_health({"phase": "done"})
            time.sleep(0.1)
        sub.wait(10)
        reader.join(5)
        result["sub"] = json.loads(lines[-1])
    finally:
        if sub is not None and sub.poll() is None:
            sub.kill()
            sub.wait(10)
        pub.close()
    return result


def format_table(title: str, headings: Sequence[str], rows: list[Sequence[str]]) -> str:
    widths = [max(len(h), *(len(r[i]) for r in rows)) if rows else len(h) for i, h in enumerate(headings)]

    def line(cells: Sequence[str]) -> str:
        return "  ".join(c.ljust(w) if i < 1 else c.rjust(w) for i, (c, w) in enumerate(zip(cells, widths)))

    return "\n".join([title, line(headings), line(["-" * w for w in widths]), *map(line, rows)])


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--role", choices=["bench", "sub", "flood", "probe"], default="bench", help=argparse.SUPPRESS)
    ap.add_argument("--connect", help=argparse.SUPPRESS)
    ap.add_argument("--seconds", type=float, default=3.0, help="duration of each rate case (default 3)")
    ap.add_argument("--latency-count", type=int, default=2000, help="messages per latency case (default 2000)")
    ap.add_argument("--latency-rate", type=float, default=200.0, help="messages/s in the latency cases (default 200)")
    ap.add_argument("--runs", type=int, default=3, help="runs; the median is shown (default 3)")
    ap.add_argument("--flood", action="store_true", help="measure queries under a file-piece flood instead")
    ap.add_argument("--flood-n", type=int, default=400, help="parallel piece requests in the flood (default 400)")
    ap.add_argument("--piece-mib", type=int, default=4, help="size of each requested piece in MiB (default 4)")
    ap.add_argument("--quiet-n", type=int, default=60, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.role == "sub":
        return run_subscriber(args.connect)
    if args.role == "flood":
        return run_flood(args.connect, args.flood_n, args.piece_mib << 20)
    if args.role == "probe":
        return run_probe(args.connect, args.quiet_n)
    import logging

    logging.getLogger("slopemap.daemon.publisher").setLevel(logging.WARNING)
    if args.flood:
        sys.stdout.write(flood_table([flood_run(args) for _ in range(args.runs)], args) + "\n")
        return 0
    runs = [one_run(args) for _ in range(args.runs)]

    def med(f) -> float:
        vals = [f(r) for r in runs]
        return statistics.median(v for v in vals if v is not None)

    size = len(encode_payload({**health_fields(0), "schema": "slopemap.health/1", "t_ns": time.time_ns(), "seq": 1}))
    lat_rows = []
    for label, phase in (("Publisher (queue + thread)", "latency"), ("bare session put", "latency_raw")):
        lat_rows.append([label, f"{med(lambda r: r['sub'][phase]['n']):.0f}/{args.latency_count}",
                         f"{med(lambda r: r['sub'][phase]['median_us']):.0f}",
                         f"{med(lambda r: r['sub'][phase]['p99_us']):.0f}",
                         f"{med(lambda r: r['sub'][phase]['max_us']):.0f}"])
    rate_rows = [
        ["Publisher (queue + thread)", f"{med(lambda r: r['rate_offered']):,.0f}",
         f"{med(lambda r: r['sub']['rate']['n'] / max(r['sub']['rate']['seconds'], 1e-9)):,.0f}",
         f"{med(lambda r: r['rate_dropped']):.0f}"],
        ["bare session put (DROP)", f"{med(lambda r: r['raw_sent_per_s']):,.0f}",
         f"{med(lambda r: r['sub']['rate_raw']['n'] / max(r['sub']['rate_raw']['seconds'], 1e-9)):,.0f}", "-"],
    ]
    caller_rows = [["publish_health (enqueue)", f"{med(lambda r: r['caller_median_us']):.1f}",
                    f"{med(lambda r: r['caller_p99_us']):.1f}"]]
    out = [
        format_table(f"One-way latency, {size}-byte health JSON at {args.latency_rate:g}/s, peer on 127.0.0.1 "
                     f"(median of {args.runs} runs)", ["path", "received", "median µs", "p99 µs", "max µs"],
                     lat_rows),
        format_table(f"Rate, {size}-byte health JSON, {args.seconds:g} s", ["path", "offered/s", "received/s",
                                                                            "queue drops"], rate_rows),
        format_table("Caller cost", ["call", "median µs", "p99 µs"], caller_rows),
    ]
    sys.stdout.write("\n\n".join(out) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
