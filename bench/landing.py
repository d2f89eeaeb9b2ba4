"""Landing to published map through the real daemon, side by side in one run.

    python bench/landing.py [--scenario paper|paper-12mp|demo|tiny|FILE] [--runs N] [--skip-baseline]
                            [--paths inflight,after] [--time-scale 1] [--keep DIR] [--json FILE]
                            [--cpu-quota CORES] [--busy N]

Each column flies the scenario against the real daemon as `slopemap demo` does (the daemon in this
process, the simulated UAV and IMU and a zenoh monitor in their own processes, sharing the cores):
  (a) in-flight work: `pipeline.inflight = true` — photos matched and mapped during the flight;
  (b) after landing: `pipeline.inflight = false` — features described during the flight, matching
      and mapping after the landing (the path before in-flight mapping);
  (c) pycolmap's defaults on the same photos (bench/pipeline.py's `run_baseline`: default SIFT,
      exhaustive matching, incremental mapping). It has nothing to do during a flight, so its
      landing-to-map figure is its SfM time, a lower bound (no flight record, markers or products).
For (a) and (b) it prints: landing (disarm) → published map (`after_disarm_s` of the flight's
result), CPU seconds the daemon and its children spent before the landing (sampled from /proc),
IMU frames lost (the serial parser's counter gaps, bad frames, samples the recorder refused or
dropped), peak memory (VmHWM of the daemon process and of each child), and the map's accuracy
against the site's truth (`slopemap.pipeline.evaluate`). Then the ratios against the defaults.

`--runs N` flies (a) and (b) N times each, interleaved, and prints every run and the medians.

A slower day, on purpose (both for (a) and (b), so they stay side by side):
  `--cpu-quota 1.4` holds this process and everything it starts to 1.4 cores' worth of CPU time (a
      cgroup CPU quota: needs root and a cgroup v1 `cpu` or v2 `cpu.max` controller);
  `--busy N` runs N busy loops beside each flight, at the bench's own nice level (0 when it is started
      plainly): another job on the machine, and the daemon's nice-10 children get what they leave.
      With `--cpu-quota` too, the loops share the quota.
"""

from __future__ import annotations

import argparse
import errno
import importlib.util
import json
import logging
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import threading
from dataclasses import dataclass, field, replace
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
CLK_TCK = os.sysconf("SC_CLK_TCK")
BUSY_TAG = "slopemap-bench-busy"
ROLES = (("pipeline.features", "worker"), ("pipeline.inflight", "worker"), ("pipeline_child", "pipeline"),
         (" sim ", "sim"), (" monitor ", "monitor"), ("sim.site._worker", "render"), (BUSY_TAG, "busy"))
"""A child's role from its command line: the feature / in-flight worker, the after-landing pipeline, …"""


def _bench_pipeline():
    """bench/pipeline.py as a module (its `run_baseline` and `camera_centre_rmse`)."""
    spec = importlib.util.spec_from_file_location("bench_pipeline", ROOT / "bench" / "pipeline.py")
    mod = importlib.util.module_from_spec(spec)
    sys.modules["bench_pipeline"] = mod  # dataclasses look their module up
    spec.loader.exec_module(mod)
    return mod


# -- the process tree, from /proc -------------------------------------------------------------------

def _children_map() -> dict[int, list[int]]:
    kids: dict[int, list[int]] = {}
    for d in os.listdir("/proc"):
        if not d.isdigit():
            continue
        try:
            stat = Path(f"/proc/{d}/stat").read_text()
        except OSError:
            continue
        ppid = int(stat.rsplit(")", 1)[1].split()[1])
        kids.setdefault(ppid, []).append(int(d))
    return kids


def descendants(pid: int) -> list[int]:
    kids, out, todo = _children_map(), [], [pid]
    while todo:
        for c in kids.get(todo.pop(), []):
            out.append(c)
            todo.append(c)
    return out


def proc_sample(pid: int) -> tuple[str, float, int] | None:
    """(command line, CPU seconds user + system, VmHWM KiB) of a live process; None when it is gone."""
    try:
        cmd = Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
        status = Path(f"/proc/{pid}/status").read_text()
    except OSError:
        return None
    cpu = (int(fields[11]) + int(fields[12])) / CLK_TCK
    hwm = next((int(line.split()[1]) for line in status.splitlines() if line.startswith("VmHWM:")), 0)
    return cmd, cpu, hwm


def role_of(cmd: str) -> str:
    return next((role for key, role in ROLES if key in f" {cmd} "), "other")


@dataclass
class TreeSampler:
    """The daemon's children every `period_s`: the last CPU time and peak RSS seen of each (a child's
    last half second before it exits is lost). `mark()` snapshots the CPU seconds by role now."""

    period_s: float = 0.5
    procs: dict[int, tuple[str, float, int]] = field(default_factory=dict)
    marks: dict[str, dict[str, float]] = field(default_factory=dict)
    _stop: threading.Event = field(default_factory=threading.Event)
    _lock: threading.Lock = field(default_factory=threading.Lock)

    def start(self) -> None:
        threading.Thread(target=self._loop, daemon=True, name="tree-sampler").start()

    def stop(self) -> None:
        self.sample()
        self._stop.set()

    def _loop(self) -> None:
        while not self._stop.wait(self.period_s):
            self.sample()

    def sample(self) -> None:
        for pid in descendants(os.getpid()):
            s = proc_sample(pid)
            if s is not None:
                with self._lock:
                    self.procs[pid] = _merge(self.procs.get(pid), s)

    def cpu_by_role(self) -> dict[str, float]:
        out: dict[str, float] = {}
        with self._lock:
            for cmd, cpu, _ in self.procs.values():
                out[role_of(cmd)] = out.get(role_of(cmd), 0.0) + cpu
        return {k: round(v, 1) for k, v in sorted(out.items())}

    def peak_mib_by_role(self) -> dict[str, float]:
        out: dict[str, float] = {}
        with self._lock:
            for cmd, _, hwm in self.procs.values():
                out[role_of(cmd)] = max(out.get(role_of(cmd), 0.0), hwm / 1024)
        return {k: round(v, 0) for k, v in sorted(out.items())}

    def mark(self, name: str) -> None:
        self.sample()
        self.marks[name] = {**self.cpu_by_role(), "daemon": round(_self_cpu_s(), 1)}


def _merge(seen: tuple[str, float, int] | None, now: tuple[str, float, int]) -> tuple[str, float, int]:
    """A process's sample kept across its exit: a zombie (exited, not yet waited for) reads an empty
    command line and no VmHWM, so the command line and peak seen while it lived are kept."""
    if seen is None:
        return now
    return (now[0] or seen[0], max(now[1], seen[1]), max(now[2], seen[2]))


def _self_cpu_s() -> float:
    t = os.times()
    return t.user + t.system


def _reset_peak_rss() -> None:
    """Reset this process's VmHWM (Linux ≥ 4.0), so each column's daemon peak is its own."""
    try:
        Path("/proc/self/clear_refs").write_text("5")
    except OSError:
        pass


def _self_peak_mib() -> float:
    s = proc_sample(os.getpid())
    return round(s[2] / 1024, 0) if s else float("nan")


# -- one flight through the daemon ------------------------------------------------------------------

def build_site(scenario: str, site: Path) -> None:
    """The site's photos, truth and layout (rendered once per machine, then from the cache)."""
    from slopemap.daemon.demo import _sim_command

    print(f"landing: building the {scenario} site in {site} (the first run renders its photos)", flush=True)
    subprocess.run([*_sim_command(site, scenario), "--render-only"], check=True, stdout=subprocess.DEVNULL)


def _daemon_config(data_dir: Path, site: Path, inflight: bool):
    """`slopemap demo`'s config with `pipeline.inflight` set: (config, UAV port, zenoh port)."""
    from slopemap.daemon.demo import _write_config

    cfg, port, zport = _write_config(data_dir, site)
    return replace(cfg, pipeline=replace(cfg.pipeline, inflight=inflight)), port, zport


def _file_log(path: Path) -> logging.Handler:
    from slopemap.daemon.logs import KeyValueFormatter

    handler = logging.FileHandler(path)
    handler.setFormatter(KeyValueFormatter(syslog_prefix=False))
    handler.setLevel(logging.INFO)
    return handler


def own_cgroup(proc_cgroup: str, controller: str | None) -> str:
    """This process's cgroup path from /proc/self/cgroup's text: for v1 the line naming `controller`
    (``4:cpu,cpuacct:/user.slice``), for v2 (None) the unified ``0::/…`` line."""
    for line in proc_cgroup.splitlines():
        hid, ctrls, path = line.split(":", 2)
        if (controller is None and hid == "0" and ctrls == "") or (controller in ctrls.split(",")):
            return path
    return "/"


@dataclass(frozen=True)
class QuotaPlan:
    folder: Path
    """The new cgroup."""
    files: dict[str, str]
    """Its control files and their text."""
    home: Path
    """The cgroup this process is in now (it goes back there at the end)."""


def cpu_quota_plan(cgroup_root: Path, cores: float, proc_cgroup: str) -> QuotaPlan | None:
    """How to hold a process to `cores` of CPU time: cgroup v1's `cpu` controller (cfs quota over a 100 ms
    period), a child of this process's own cgroup; or v2's `cpu.max`, under the root (v2 keeps processes
    out of inner cgroups), where the root hands the `cpu` controller down (`cgroup.subtree_control`).
    None where neither is there."""
    period = 100_000
    quota = max(1000, round(cores * period))
    name = f"slopemap-bench-{os.getpid()}"
    if (cgroup_root / "cpu" / "cpu.cfs_quota_us").exists():
        home = cgroup_root / "cpu" / own_cgroup(proc_cgroup, "cpu").lstrip("/")
        return QuotaPlan(home / name, {"cpu.cfs_period_us": str(period), "cpu.cfs_quota_us": str(quota)}, home)
    subtree = cgroup_root / "cgroup.subtree_control"
    if subtree.exists() and "cpu" in subtree.read_text().split():
        home = cgroup_root / own_cgroup(proc_cgroup, None).lstrip("/")
        return QuotaPlan(cgroup_root / name, {"cpu.max": f"{quota} {period}"}, home)
    return None


class CpuQuota:
    """This process (and what it starts from now on) in a cgroup with a CPU quota, until `close()`.

    Failing to set it up ends the bench with one line naming the file and the reason."""

    def __init__(self, cores: float, cgroup_root: Path = Path("/sys/fs/cgroup"), proc_cgroup: str | None = None):
        if proc_cgroup is None:
            proc_cgroup = Path("/proc/self/cgroup").read_text()
        plan = cpu_quota_plan(cgroup_root, cores, proc_cgroup)
        if plan is None:
            raise SystemExit(f"--cpu-quota: no cgroup CPU controller under {cgroup_root} (v1: cpu/cpu.cfs_quota_us; "
                             f"v2: 'cpu' in cgroup.subtree_control)")
        self.folder, self.home = plan.folder, plan.home
        made, step = False, self.folder
        try:
            self.folder.mkdir()
            made = True
            for name, text in plan.files.items():
                step = self.folder / name
                step.write_text(text)
            step = self.folder / "cgroup.procs"
            step.write_text(str(os.getpid()))
        except OSError as e:
            if made:
                self._remove()
            hint = ": it needs root" if e.errno in (errno.EACCES, errno.EPERM) else ""
            raise SystemExit(f"--cpu-quota: {step}: {e.strerror}{hint}") from None

    def _remove(self) -> None:
        try:
            self.folder.rmdir()
        except OSError as e:  # a process still inside keeps the folder: say so, do not fail the bench
            print(f"landing: could not remove {self.folder}: {e.strerror}", file=sys.stderr)

    def close(self) -> None:
        try:
            (self.home / "cgroup.procs").write_text(str(os.getpid()))
        except OSError as e:
            print(f"landing: could not move back to {self.home}: {e.strerror}", file=sys.stderr)
        self._remove()


def start_busy(n: int) -> list[subprocess.Popen]:
    """`n` busy loops at the bench's own nice level (0 unless it was started niced): another job on the
    machine. Their CPU is counted as role "busy"; under `--cpu-quota` they share the quota."""
    return [subprocess.Popen([sys.executable, "-c", "while True: pass", BUSY_TAG]) for _ in range(n)]


def stop_busy(procs: list[subprocess.Popen]) -> None:
    for p in procs:
        p.kill()
    for p in procs:
        p.wait()


def fly(scenario: str, site: Path, data_dir: Path, *, inflight: bool, time_scale: float,
        seconds: float) -> dict:
    """Fly the scenario once against the daemon (in this process); the column's figures."""
    from slopemap.daemon.demo import _run_daemon, _sim_command
    from slopemap.daemon.lifecycle import FeaturesPrepared, FlightLanded
    from slopemap.daemon.service import Service

    if data_dir.exists():
        shutil.rmtree(data_dir)
    data_dir.mkdir(parents=True)
    cfg, port, zport = _daemon_config(data_dir, site, inflight)
    handler = _file_log(data_dir / "daemon.log")
    logging.getLogger().addHandler(handler)
    sampler, prepared = TreeSampler(), {}
    with open(data_dir / "status.txt", "w") as status:
        service = Service(cfg, status_interval_s=2.0, duration_s=seconds, status_out=status, stop_after_flights=1)

        def on_event(ev) -> None:
            if isinstance(ev, FlightLanded):
                sampler.mark("landed")
            elif isinstance(ev, FeaturesPrepared):
                prepared.update(ev.fields())

        service.bus.add_listener(on_event)
        _reset_peak_rss()
        sampler.mark("start")
        sampler.start()
        try:
            rc = _run_daemon(service, _sim_command(site, scenario), data_dir, port, zport, time_scale)
        finally:
            sampler.stop()
            logging.getLogger().removeHandler(handler)
            handler.close()
    return _column(service, rc, sampler, prepared, site / "truth.json", inflight)


def _imu_losses(service) -> dict:
    out = {"recorder_dropped": service.recorder.snapshot().dropped if service.recorder else None,
           "bad_samples": getattr(service, "bad_samples", None)}
    if service.reader is not None:
        ps = service.reader.parser.stats
        out.update(parser_dropped=ps.dropped, bad_frames=ps.bad_frames, samples=service.reader.stats.samples)
    return out


def _in_flight_cpu(sampler: TreeSampler) -> dict:
    a, b = sampler.marks.get("start", {}), sampler.marks.get("landed")
    if b is None:
        return {}
    return {k: round(b[k] - a.get(k, 0.0), 1) for k in b if k not in ("sim", "monitor", "render")}


def _column(service, rc: int, sampler: TreeSampler, prepared: dict, truth: Path, inflight: bool) -> dict:
    from slopemap.pipeline.evaluate import evaluate

    res = {"mode": "in-flight" if inflight else "after landing", "rc": rc, "imu": _imu_losses(service),
           "cpu_in_flight_s": _in_flight_cpu(sampler), "features_prepared": prepared,
           "peak_rss_mib": {"daemon": _self_peak_mib(), **{k: v for k, v in sampler.peak_mib_by_role().items()
                                                            if k in ("worker", "pipeline")}}}
    if not service.flights_recorded:
        return {**res, "failure": "no flight was recorded"}
    fid, record = service.flights_recorded[-1]
    out = Path(record).parent
    done = dict(service.flights_processed[-1][1]) if service.flights_processed else {}
    report = json.loads((out / "report.json").read_text()) if (out / "report.json").exists() else {}
    sfm = report.get("sfm") or {}
    res.update(flight=fid, out=str(out), after_disarm_s=done.get("after_disarm_s"),
               processing_s=done.get("processing_s"), status=report.get("status"),
               timings_s=report.get("timings_s"), registered=sfm.get("registered"), images=sfm.get("images"))
    if report.get("status") in ("ok", "degraded"):
        res["evaluation"] = evaluate(out, truth, write=False)
    return res


# -- the table --------------------------------------------------------------------------------------

def _accuracy(ev: dict | None) -> str:
    if not ev:
        return "–"
    gauges = [abs(g["error_pct"]) for g in ev.get("gauges", []) if g.get("error_pct") is not None]
    slope = (ev.get("region_slope") or {}).get("error_deg")
    parts = [f"gauges ≤{max(gauges):.3f} %" if gauges else "gauges –"]
    parts.append(f"slope {slope:+.3f}°" if slope is not None else "slope –")
    return ", ".join(parts)


def _num(v, fmt: str = "{:.1f}") -> str:
    return "–" if v is None else fmt.format(v)


def _rows(col: dict) -> list[tuple[str, str]]:
    cpu, imu, mem = col.get("cpu_in_flight_s", {}), col.get("imu", {}), col.get("peak_rss_mib", {})
    fp = col.get("features_prepared") or {}
    t = col.get("timings_s") or {}
    return [("landing → map [s]", _num(col.get("after_disarm_s"))),
            ("pipeline after landing [s]", _num(col.get("processing_s"))),
            ("  of which sfm / dense / products", " / ".join(_num(t.get(k)) for k in ("sfm", "dense", "products"))),
            ("CPU in flight: worker / daemon [s]", f"{_num(cpu.get('worker'))} / {_num(cpu.get('daemon'))}"),
            ("worker CPU (features.prepared) [s]", _num(fp.get("cpu_seconds"))),
            ("photos described in flight", f"{fp.get('described', '–')} of {fp.get('photos_sent', '–')}"),
            ("IMU: parser gaps / bad frames", f"{imu.get('parser_dropped', '–')} / {imu.get('bad_frames', '–')}"),
            ("IMU: recorder dropped", str(imu.get("recorder_dropped", "–"))),
            ("peak RSS daemon / worker / pipeline [MiB]",
             " / ".join(_num(mem.get(k), "{:.0f}") for k in ("daemon", "worker", "pipeline"))),
            ("registered", f"{col.get('registered', '–')}/{col.get('images', '–')}"),
            ("accuracy", _accuracy(col.get("evaluation")))]


def _baseline_rows(base: dict, n) -> dict[str, str]:
    t = base["timings_s"]
    cams = base.get("cameras") or {}
    return {"landing → map [s]": f"{t['total']:.1f} (SfM)",
            "  of which sfm / dense / products": f"{t['total']:.1f} / – / –",
            "registered": f"{base['registered']}/{n}",
            "accuracy": f"centres {cams['rmse_after_sim3_m']:.3f} m" if cams else "–"}


def print_table(cols: list[dict], base: dict | None) -> None:
    """One row per figure, one column per path; the defaults' column has only what it measures."""
    heads = [c["mode"] for c in cols] + (["pycolmap defaults"] if base else [])
    rows = [_rows(c) for c in cols]
    extra = _baseline_rows(base, cols[0].get("images", "–")) if base else {}
    width = 32
    print("\n" + f"{'':<44}" + "".join(f"{h:>{width}}" for h in heads))
    for k, (label, _) in enumerate(rows[0]):
        vals = [r[k][1] for r in rows] + ([extra.get(label, "–")] if base else [])
        print(f"{label:<44}" + "".join(f"{v:>{width}}" for v in vals))
    for c in cols if base else []:
        if c.get("after_disarm_s"):
            print(f"defaults' SfM vs ours, landing to map ({c['mode']}): "
                  f"{base['timings_s']['total'] / c['after_disarm_s']:.1f}x "
                  f"({base['timings_s']['total']:.1f} s vs {c['after_disarm_s']:.1f} s)")


def _medians(runs: list[dict]) -> dict:
    vals = [r["after_disarm_s"] for r in runs if r.get("after_disarm_s") is not None]
    return {"after_disarm_s": statistics.median(vals) if vals else None, "runs": vals}


def run_all(args, work: Path) -> dict:
    site = work / "site"
    build_site(args.scenario, site)
    modes = [m for m in (True, False) if ("inflight" if m else "after") in args.paths]
    runs: dict[str, list[dict]] = {("in-flight" if m else "after landing"): [] for m in modes}
    for k in range(args.runs):
        for inflight in modes:
            name = "in-flight" if inflight else "after landing"
            print(f"landing: run {k + 1}/{args.runs}, {name} (pipeline.inflight = {str(inflight).lower()})",
                  flush=True)
            busy = start_busy(args.busy)
            try:
                col = fly(args.scenario, site, work / f"{'a' if inflight else 'b'}{k}", inflight=inflight,
                          time_scale=args.time_scale, seconds=args.seconds)
            finally:
                stop_busy(busy)
            print(f"landing:   map {_num(col.get('after_disarm_s'))} s after disarm, status {col.get('status')}",
                  flush=True)
            runs[name].append(col)
    base = None
    if not args.skip_baseline:
        bp = _bench_pipeline()
        print("landing: pycolmap defaults on the same photos", flush=True)
        base = bp.run_baseline(site / "photos", work / "baseline-work")
        base["cameras"] = bp.camera_centre_rmse(work / "baseline-work" / "baseline", site / "truth.json") \
            if base["registered"] else None
    last = [cols[-1] for cols in runs.values()]
    print_table(last, base)
    if args.runs > 1:
        for name, cols in runs.items():
            m = _medians(cols)
            print(f"{name}: landing → map over {args.runs} runs: {m['runs']} s, median {_num(m['after_disarm_s'])} s")
    return {"scenario": args.scenario, "runs": runs, "baseline": base, "load_average": os.getloadavg(),
            "cpu_quota_cores": args.cpu_quota, "busy_loops": args.busy}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", default="paper")
    ap.add_argument("--runs", type=int, default=1, help="flights per column (interleaved)")
    ap.add_argument("--skip-baseline", action="store_true", help="leave out pycolmap's defaults")
    ap.add_argument("--paths", default="inflight,after", type=lambda v: set(v.split(",")),
                    help="which columns to fly: inflight, after, or both (the default)")
    ap.add_argument("--time-scale", type=float, default=1.0, help="the UAV flies this many times real time")
    ap.add_argument("--seconds", type=float, default=1800.0, help="give up on a flight after this long")
    ap.add_argument("--keep", type=Path, default=None, help="work folder to keep (default: a temp folder)")
    ap.add_argument("--json", type=Path, default=None, help="also write the figures here")
    ap.add_argument("--cpu-quota", type=float, default=None, metavar="CORES",
                    help="hold the bench and all it starts to this many cores of CPU time (cgroup; root)")
    ap.add_argument("--busy", type=int, default=0, metavar="N",
                    help="N busy loops beside each flight (at the bench's nice level; inside --cpu-quota too)")
    args = ap.parse_args(argv)
    if args.runs < 1:
        ap.error("--runs must be at least 1")
    if not args.paths or not args.paths <= {"inflight", "after"}:
        ap.error("--paths takes inflight, after or inflight,after")
    if args.cpu_quota is not None and not 0.01 <= args.cpu_quota <= (os.cpu_count() or 1):
        ap.error(f"--cpu-quota takes a number of cores between 0.01 and {os.cpu_count()}")
    if args.busy < 0:
        ap.error("--busy takes a number of loops, 0 or more")

    import pycolmap

    pycolmap.logging.minloglevel = 1
    logging.getLogger().setLevel(logging.INFO)
    quota = CpuQuota(args.cpu_quota) if args.cpu_quota is not None else None   # before any folder is made
    work = None
    try:
        work = (args.keep or Path(tempfile.mkdtemp(prefix="bench-landing-"))).resolve()
        work.mkdir(parents=True, exist_ok=True)
        print(f"landing: load average {' '.join(f'{x:.2f}' for x in os.getloadavg())} at the start", flush=True)
        if quota is not None:
            print(f"landing: held to {args.cpu_quota:g} cores of CPU time ({quota.folder})", flush=True)
        figures = run_all(args, work)
        print(f"landing: load average {' '.join(f'{x:.2f}' for x in os.getloadavg())} at the end")
        if args.json:
            args.json.write_text(json.dumps(figures, default=str, indent=1))
    finally:
        if quota is not None:
            quota.close()
        if args.keep is None and work is not None:
            shutil.rmtree(work, ignore_errors=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
