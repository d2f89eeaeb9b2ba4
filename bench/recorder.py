"""Sustained throughput of McapRecorder: messages/s and MB/s, small IMU-like and 64 KiB messages.

    python bench/recorder.py [--seconds N] [--runs 3] [--dir PATH]

A producer thread offers messages as fast as the recorder takes them (retrying briefly when the
queue is full, so the number measures the writer thread and the disk, not the producer); the rate
is what reached the files divided by the time from start until ``stop()`` returned, so the final
drain and the last fsync are included. Each case runs ``--runs`` times; the table shows medians.

Sections: :func:`throughput_section` is one; add more by appending to ``SECTIONS`` (each takes the
parsed arguments and returns a title and table rows).
"""

from __future__ import annotations

import argparse
import logging
import os
import random
import shutil
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

from mcap.reader import make_reader

from slopemap.daemon.recorder import Compression, McapRecorder
from slopemap.core.schemas import encode_json, imu_sample_channel, raw_bytes_channel

MiB = 1024 * 1024


@dataclass(frozen=True)
class Workload:
    """Distinct payloads cycled by the producer: repeating one payload would let the compressor
    match whole messages inside a chunk and overstate both throughput and ratio."""

    name: str
    payloads: tuple[bytes, ...]
    channel: str  # "imu" or "raw"

    @property
    def message_size(self) -> int:
        return round(statistics.mean(len(p) for p in self.payloads))


@dataclass(frozen=True)
class ThroughputResult:
    messages: int
    payload_bytes: int
    file_bytes: int
    seconds: float
    refused_offers: int

    @property
    def messages_per_s(self) -> float:
        return self.messages / self.seconds

    @property
    def payload_mb_per_s(self) -> float:
        return self.payload_bytes / self.seconds / 1e6

    @property
    def file_mb_per_s(self) -> float:
        return self.file_bytes / self.seconds / 1e6


def imu_workload(count: int = 4096) -> Workload:
    """~300 B JSON like one decoded 9-axis sample, with sensor-like noise in every field."""
    rng = random.Random(1)

    def noisy(centre: float, spread: float) -> float:
        return round(rng.gauss(centre, spread), 6)

    samples = []
    for counter in range(count):
        sample = {
            "protocol": "rt-binary",
            "gyro_dps": {"x": noisy(0, 0.2), "y": noisy(0, 0.2), "z": noisy(0, 0.2)},
            "accel_g": {"x": noisy(0.02, 0.003), "y": noisy(-0.03, 0.003), "z": noisy(0.999, 0.003)},
            "mag_ut": {"x": noisy(23, 0.5), "y": noisy(-12, 0.5), "z": noisy(41, 0.5)},
            "temperature_c": noisy(31, 0.05),
            "counter": counter % 256,
            "battery_v": noisy(3.9, 0.001),
            "device_euler_deg": {"roll": noisy(1.2, 0.05), "pitch": noisy(-2.3, 0.05), "yaw": noisy(123, 0.1)},
        }
        samples.append(encode_json(sample))
    return Workload("imu json", tuple(samples), "imu")


def large_workload(count: int = 32) -> Workload:
    """64 KiB of random bytes, like JPEG photo fragments (incompressible: the worst case)."""
    return Workload("64 KiB", tuple(os.urandom(64 * 1024) for _ in range(count)), "raw")


def measure_throughput(
    directory: Path, workload: Workload, compression: Compression, seconds: float
) -> ThroughputResult:
    """Record ``workload`` for ``seconds`` into a fresh sub-directory of ``directory``."""
    run_dir = Path(tempfile.mkdtemp(prefix=f"bench-{compression}-", dir=directory))
    recorder = McapRecorder(run_dir, prefix="bench", compression=compression)
    spec = imu_sample_channel() if workload.channel == "imu" else raw_bytes_channel("/raw")
    channel = recorder.add_channel(spec)
    refused = 0
    stop_producing = threading.Event()

    def produce() -> None:
        nonlocal refused
        payloads = workload.payloads
        index = 0
        while not stop_producing.is_set():
            if recorder.write(channel, time.time_ns(), payloads[index % len(payloads)]):
                index += 1
            else:
                refused += 1
                time.sleep(0.0002)  # queue full: let the writer catch up

    producer = threading.Thread(target=produce, name="bench-producer")
    began = time.perf_counter()
    recorder.start()
    producer.start()
    time.sleep(seconds)
    stop_producing.set()
    producer.join()
    recorder.stop(timeout=120)
    elapsed = time.perf_counter() - began
    stats = recorder.snapshot()
    file_bytes = sum(p.stat().st_size for p in run_dir.glob("*.mcap"))
    for path in run_dir.iterdir():
        path.unlink()
    run_dir.rmdir()
    return ThroughputResult(stats.messages, stats.bytes, file_bytes, elapsed, refused)


Row = tuple[str, ...]
Section = Callable[[argparse.Namespace], tuple[str, Sequence[str], list[Row]]]


def throughput_section(args: argparse.Namespace) -> tuple[str, Sequence[str], list[Row]]:
    """Messages/s and MB/s per workload and compression ("refused" = write() calls that found the
    queue full and were retried, a sign that the writer, not the producer, set the pace)."""
    headings = ("workload", "compression", "msg/s", "payload MB/s", "file MB/s", "ratio", "refused")
    rows: list[Row] = []
    for workload in (imu_workload(), large_workload()):
        for compression in ("zstd", "lz4"):
            runs = [
                measure_throughput(args.dir, workload, compression, args.seconds)  # type: ignore[arg-type]
                for _ in range(args.runs)
            ]
            median = statistics.median
            rows.append(
                (
                    f"{workload.name} (~{workload.message_size} B)",
                    compression,
                    f"{median(r.messages_per_s for r in runs):,.0f}",
                    f"{median(r.payload_mb_per_s for r in runs):.2f}",
                    f"{median(r.file_mb_per_s for r in runs):.2f}",
                    f"{median(r.payload_bytes / max(r.file_bytes, 1) for r in runs):.2f}",
                    f"{median(r.refused_offers for r in runs):,.0f}",
                )
            )
    title = f"Recorder throughput (median of {args.runs} runs of {args.seconds:g} s, dir {args.dir})"
    return title, headings, rows


def _cpu_seconds(pid: int) -> float:
    """utime + stime of a process, from /proc (Linux), in seconds."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def daemon_cpu_run(directory: Path, protocol: str, seconds: float) -> tuple[float, int]:
    """Run the real daemon (`slopemap run`) against a simulated IMU in another process; return the
    daemon's CPU share of one core over `seconds` of steady recording and the IMU samples recorded."""
    run_dir = Path(tempfile.mkdtemp(prefix="bench-daemon-", dir=directory))
    link = run_dir / "imu"
    cfg = run_dir / "slopemap.toml"
    cfg.write_text(f'[site]\nname = "bench"\n[storage]\ndata_dir = "{run_dir}"\nmin_free_mib = 1\n'
                   f'[imu]\nport = "{link}"\nprotocol = "auto"\n')
    cli = [sys.executable, "-m", "slopemap.daemon.cli"]
    sim = subprocess.Popen([*cli, "sim-imu", "--link", str(link), "--protocol", protocol, "--pitch", "-7"],
                           stdout=subprocess.DEVNULL)
    daemon = subprocess.Popen([*cli, "run", "--config", str(cfg)], stdout=subprocess.DEVNULL,
                              stderr=subprocess.DEVNULL)
    try:
        time.sleep(3.0)  # start-up (imports, first file) is not the steady state being measured
        c0, t0 = _cpu_seconds(daemon.pid), time.monotonic()
        time.sleep(seconds)
        c1, t1 = _cpu_seconds(daemon.pid), time.monotonic()
    finally:
        daemon.terminate()
        daemon.wait(30)
        sim.terminate()
        sim.wait(30)

    samples = 0
    for path in (run_dir / "recordings").glob("*.mcap"):
        with open(path, "rb") as f:
            summary = make_reader(f).get_summary()
            samples += sum(n for cid, n in summary.statistics.channel_message_counts.items()
                           if summary.channels[cid].topic == "/imu")

    shutil.rmtree(run_dir, ignore_errors=True)
    return (c1 - c0) / (t1 - t0), samples


def daemon_cpu_section(args: argparse.Namespace) -> tuple[str, Sequence[str], list[Row]]:
    """The daemon's CPU share while recording a 100 Hz IMU (target: under 5 % of one core)."""
    headings = ("device", "rate", "cpu % of one core", "samples recorded")
    rows: list[Row] = []
    seconds = max(10.0, args.seconds * 3)
    for protocol, rate in (("rt-usb", "100 Hz"), ("rt-ascii", "100 Hz")):
        runs = [daemon_cpu_run(args.dir, protocol, seconds) for _ in range(args.runs)]
        rows.append((protocol, rate, f"{100 * statistics.median(r[0] for r in runs):.2f}",
                     f"{statistics.median(r[1] for r in runs):,.0f}"))
    title = f"Daemon CPU while recording (median of {args.runs} runs of {seconds:g} s, simulated IMU on a pty)"
    return title, headings, rows


SECTIONS: list[Section] = [throughput_section, daemon_cpu_section]


def format_table(title: str, headings: Sequence[str], rows: list[Row]) -> str:
    widths = [max(len(h), *(len(r[i]) for r in rows)) if rows else len(h) for i, h in enumerate(headings)]

    def line(cells: Sequence[str]) -> str:
        return "  ".join(c.ljust(w) if i < 2 else c.rjust(w) for i, (c, w) in enumerate(zip(cells, widths)))

    return "\n".join([title, line(headings), line(["-" * w for w in widths]), *map(line, rows)])


def parse_args(argv: Sequence[str] | None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=3.0, help="duration of one run (default 3)")
    parser.add_argument("--runs", type=int, default=3, help="runs per case; the median is shown (default 3)")
    parser.add_argument(
        "--dir", type=Path, default=Path(tempfile.gettempdir()),
        help="where to write (put it on the disk you want to measure; default the temp dir)",
    )
    args = parser.parse_args(argv)
    if args.seconds <= 0 or args.runs < 1:
        parser.error("--seconds must be > 0 and --runs >= 1")
    return args


def main(argv: Sequence[str] | None = None) -> int:
    args = parse_args(argv)
    # A full queue is the point of the benchmark; the recorder's drop warnings would be noise.
    logging.getLogger("slopemap.daemon.recorder").setLevel(logging.ERROR)
    for index, section in enumerate(SECTIONS):
        title, headings, rows = section(args)
        sys.stdout.write(("\n" if index else "") + format_table(title, headings, rows) + "\n")
        sys.stdout.flush()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
