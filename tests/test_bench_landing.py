"""bench/landing.py's measurements: the process-tree sampler reads a real child's CPU time and peak
memory from /proc, and the table prints every column (its flights are the lead's benchmark runs)."""

from __future__ import annotations

import importlib.util
import subprocess
import sys
from pathlib import Path

import pytest

from harness.timing import wait_for

ROOT = Path(__file__).resolve().parents[1]


def _landing():
    spec = importlib.util.spec_from_file_location("bench_landing", ROOT / "bench" / "landing.py")
    mod = importlib.util.module_from_spec(spec)
    sys.modules["bench_landing"] = mod  # dataclasses look their module up
    spec.loader.exec_module(mod)
    return mod


def test_the_sampler_sees_a_childs_cpu_seconds_and_peak_memory():
    landing = _landing()
    # Named like the feature worker, so it is counted as one: 80 MB held, ~0.6 s of CPU burnt, then it
    # waits for its stdin to close, so the sampler sees it however busy the machine is.
    code = ("import sys, time; b = bytearray(80 * 2**20); b[::4096] = b'x' * len(b[::4096]); t = time.process_time()\n"
            "while time.process_time() - t < 0.6: pass\nsys.stdin.read()")
    sampler = landing.TreeSampler(period_s=0.1)
    sampler.mark("start")
    sampler.start()
    child = subprocess.Popen([sys.executable, "-c", code, "pipeline.features"], stdin=subprocess.PIPE)
    try:
        wait_for(lambda: sampler.cpu_by_role().get("worker", 0.0) >= 0.4
                 and sampler.peak_mib_by_role().get("worker", 0.0) >= 80, 60.0,
                 "the sampler to see the worker's 0.4 CPU s and 80 MiB")
    finally:
        child.stdin.close()
    assert child.wait(30) == 0
    sampler.mark("landed")
    sampler.stop()
    assert landing._in_flight_cpu(sampler)["worker"] >= 0.4
    assert landing.role_of("python -m slopemap.daemon.pipeline_child rec out fast") == "pipeline"
    assert landing.role_of("python -m slopemap.daemon.cli sim --scenario tiny") == "sim"


def test_the_table_has_a_column_per_path_and_the_ratio(capsys):
    landing = _landing()
    col = {"mode": "in-flight", "after_disarm_s": 20.0, "processing_s": 14.0, "images": 16, "registered": 16,
           "timings_s": {"sfm": 10.0, "dense": 1.0, "products": 1.0}, "cpu_in_flight_s": {"worker": 9.0},
           "imu": {"parser_dropped": 0, "bad_frames": 0, "recorder_dropped": 0}, "peak_rss_mib": {"daemon": 170},
           "evaluation": {"gauges": [{"error_pct": -0.1}, {"error_pct": 0.05}], "region_slope": {"error_deg": 0.02}}}
    base = {"timings_s": {"total": 600.0}, "registered": 16, "cameras": {"rmse_after_sim3_m": 0.5}}
    landing.print_table([col, {**col, "mode": "after landing", "after_disarm_s": 30.0}], base)
    out = capsys.readouterr().out
    assert "in-flight" in out and "after landing" in out and "pycolmap defaults" in out
    assert "30.0x" in out and "20.0x" in out and "gauges ≤0.100 %, slope +0.020°" in out


def test_a_child_that_has_exited_but_not_been_waited_for_keeps_its_role_and_peak():
    landing = _landing()
    # A zombie reads an empty command line and no VmHWM; the sampler must keep what it saw while it lived.
    code = "import sys; b = bytearray(40 * 2**20); b[::4096] = b'x' * len(b[::4096]); sys.stdin.read()"
    sampler = landing.TreeSampler(period_s=60.0)
    child = subprocess.Popen([sys.executable, "-c", code, "pipeline.features"], stdin=subprocess.PIPE)
    try:
        wait_for(lambda: (sampler.sample() or True) and sampler.peak_mib_by_role().get("worker", 0.0) >= 40,
                 60.0, "the sampler to see the worker's 40 MiB")
    finally:
        child.stdin.close()
    wait_for(lambda: Path(f"/proc/{child.pid}/cmdline").read_bytes() == b"", 60.0, "the child to become a zombie")
    sampler.sample()
    assert sampler.peak_mib_by_role().get("worker", 0.0) >= 40
    cmd, _, hwm = sampler.procs[child.pid]  # this process may have other children (a test's resource tracker)
    assert landing.role_of(cmd) == "worker" and hwm >= 40 * 1024
    assert child.wait(30) == 0


def test_a_cpu_quota_is_planned_for_cgroup_v1_beside_the_process_and_for_v2_under_the_root(tmp_path):
    landing = _landing()
    v1 = tmp_path / "v1"
    (v1 / "cpu" / "user.slice").mkdir(parents=True)
    (v1 / "cpu" / "cpu.cfs_quota_us").write_text("-1\n")
    proc = "12:memory:/x\n4:cpu,cpuacct:/user.slice\n0::/\n"
    plan = landing.cpu_quota_plan(v1, 1.4, proc)
    assert plan.home == v1 / "cpu" / "user.slice" and plan.folder.parent == plan.home
    assert plan.files == {"cpu.cfs_period_us": "100000", "cpu.cfs_quota_us": "140000"}

    v2 = tmp_path / "v2"
    v2.mkdir()
    (v2 / "cgroup.subtree_control").write_text("cpuset cpu io memory pids\n")
    plan = landing.cpu_quota_plan(v2, 0.5, "0::/session-3.scope\n")
    assert plan.folder.parent == v2 and plan.home == v2 / "session-3.scope"
    assert plan.files == {"cpu.max": "50000 100000"}

    # The controller mounted but not handed down to children (a container's usual root): no cpu.max there.
    (v2 / "cgroup.controllers").write_text("cpuset cpu io memory pids\n")
    (v2 / "cgroup.subtree_control").write_text("memory pids\n")
    assert landing.cpu_quota_plan(v2, 0.5, "0::/\n") is None


def test_a_quota_that_cannot_be_set_up_says_why_in_one_line_and_leaves_what_it_did_not_make(tmp_path):
    landing = _landing()
    root = tmp_path / "cg"
    (root / "cpu").mkdir(parents=True)
    (root / "cpu" / "cpu.cfs_quota_us").write_text("-1\n")
    plan = landing.cpu_quota_plan(root, 1.4, "1:cpu:/\n")
    plan.folder.mkdir()                                    # a folder of that name is already there
    (plan.folder / "keep.txt").write_text("not ours")
    with pytest.raises(SystemExit) as e:
        landing.CpuQuota(1.4, root, "1:cpu:/\n")
    msg = str(e.value)
    assert msg.startswith("--cpu-quota: ") and str(plan.folder) in msg and "exists" in msg.lower()
    assert "\n" not in msg and "needs root" not in msg    # not a permission problem: no root hint
    assert (plan.folder / "keep.txt").read_text() == "not ours"

    with pytest.raises(SystemExit) as e:                   # nothing to hold the bench with
        landing.CpuQuota(1.4, tmp_path / "none", "0::/\n")
    assert "no cgroup CPU controller" in str(e.value)


def test_busy_loops_burn_cpu_beside_the_flight_and_are_counted_apart():
    landing = _landing()
    sampler = landing.TreeSampler(period_s=0.1)
    sampler.start()
    busy = landing.start_busy(1)
    try:
        wait_for(lambda: sampler.cpu_by_role().get("busy", 0.0) >= 0.2, 60.0, "the busy loop to burn 0.2 CPU s")
    finally:
        landing.stop_busy(busy)
        sampler.stop()
    assert all(p.returncode is not None for p in busy)
