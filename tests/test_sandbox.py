"""The daemon under its shipped unit's sandbox: the unit's system call filter (built from the unit
file by `harness.sandbox`, through libseccomp), no-new-privileges and the unit's user. A flight of the
simulated `tiny` site goes from the UAV to `done`, the pipeline child included; and the helpers that
lower a child's priority survive a filter that refuses it."""

import os
import pwd
import shutil
import sqlite3
import subprocess
import sys
import tempfile
import time
import uuid
from pathlib import Path

import pytest

from slopemap.drivers.sim.imu import SimulatedImu
from slopemap.drivers.sim.site.site import Site
from slopemap.drivers.sim.uav import SimulatedUav

from harness.config import tiny_site_config
from harness.net import free_udp_port
from harness.sandbox import SandboxedDaemon

ROOT = Path(__file__).resolve().parents[1]
UNIT = ROOT / "systemd" / "slopemap.service"
TESTS = ROOT / "tests"


def _need_tools():
    """systemd-analyze expands the filter's sets; pyseccomp (libseccomp2) installs it."""
    missing = [] if shutil.which("systemd-analyze") else ["systemd-analyze (apt-get install systemd)"]
    try:
        import pyseccomp  # noqa: F401
    except (ImportError, OSError) as e:
        missing.append(f"pyseccomp with libseccomp2 ({e})")
    if missing:
        if os.environ.get("CI"):
            pytest.fail("missing for the sandbox tests: " + "; ".join(missing))
        pytest.skip("missing: " + "; ".join(missing))


def _sandboxed(code: str, *filters: str, user: str | None = None) -> subprocess.CompletedProcess:
    """`python -c code` under the unit's sandbox (its filter, or `filters` in its place)."""
    cmd = [sys.executable, "-m", "harness.sandbox", str(UNIT), *(["--user", user] if user else [])]
    cmd += [a for f in filters for a in ("--syscall-filter", f)]
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(TESTS), os.environ.get("PYTHONPATH", "")])}
    return subprocess.run([*cmd, "--", sys.executable, "-c", code], capture_output=True, text=True, env=env,
                          timeout=120)


@pytest.fixture
def unit_user():
    """A throwaway system user standing in for the unit's `User=slopemap` (root only), or None."""
    if os.geteuid() != 0 or not shutil.which("useradd"):
        import warnings

        warnings.warn("not root: the unit's User= part is left out (the filter and NNP still apply)", stacklevel=1)
        yield None
        return
    name = f"smt{uuid.uuid4().hex[:8]}"
    subprocess.run(["useradd", "--system", "--no-create-home", "--shell", "/usr/sbin/nologin", name],
                   check=True, capture_output=True, timeout=60)
    try:
        yield name
    finally:
        subprocess.run(["userdel", name], capture_output=True, timeout=60)


@pytest.fixture
def world_dir():
    """A folder the unit's user can reach (pytest's own tmp folders are root's, mode 0700)."""
    d = Path(tempfile.mkdtemp(prefix="slopemap-sandbox-"))
    d.chmod(0o755)
    yield d
    shutil.rmtree(d, ignore_errors=True)


def _user_can_run_the_daemon(user: str) -> bool:
    """The unit's user reaches this interpreter and the source (a checkout under /root would not)."""
    return _sandboxed("import slopemap.daemon.cli", user=user).returncode == 0


def _give_to(user: str | None, *paths: Path) -> None:
    if user is None:
        return
    pw = pwd.getpwnam(user)
    for p in paths:
        os.chown(p, pw.pw_uid, pw.pw_gid)


@pytest.mark.slow
def test_a_flight_reaches_done_under_the_units_sandbox(world_dir, unit_user):
    _need_tools()
    if unit_user is not None and not _user_can_run_the_daemon(unit_user):
        import warnings

        warnings.warn(f"the unit's User= part is left out: a system user cannot reach {sys.executable} or this "
                      "checkout (under /root?); the daemon runs as root, with the unit's filter and NNP", stacklevel=1)
        unit_user = None
    site = Site.load("tiny")
    files = site.write(world_dir / "site")
    (world_dir / "data").mkdir()
    port, link = free_udp_port(), world_dir / "imu.pty"
    cfg = tiny_site_config(world_dir, port, link, files)
    imu = SimulatedImu(link, site.imu_settings()).start()
    _give_to(unit_user, world_dir / "data", Path(os.path.realpath(link)))  # udev gives the unit the device
    daemon = SandboxedDaemon(UNIT, cfg, user=unit_user, env={"HOME": str(world_dir / "data")})
    uav = SimulatedUav(f"udpout:127.0.0.1:{port}", site.uav_mission(), time_scale=2.0)
    try:
        assert daemon.wait_for("event=daemon.ready", timeout=60), daemon.log()
        assert "system calls allowed" in daemon.log() and (unit_user is None or f"user {unit_user}" in daemon.log())
        time.sleep(3.0)  # the machine stands still before the UAV arms: the slope data
        uav.start()
        assert daemon.wait_for("event=flight.recorded", timeout=180), daemon.log()[-4000:]
        assert daemon.wait_for("event=flight.done", timeout=400), daemon.log()[-6000:]
        assert daemon.terminate(timeout=60) == 0, daemon.log()[-3000:]
    finally:
        uav.stop()
        imu.stop()
        if daemon.proc.poll() is None:
            daemon.kill()
    log = daemon.log()
    assert "Traceback" not in log, log[-6000:]
    assert "could not lower" not in log, "the shipped unit lets the pipeline child lower its priority"
    db = sqlite3.connect(world_dir / "data" / "slopemap.db")
    [(fid, state)] = db.execute("SELECT id, state FROM flights").fetchall()
    assert state == "done"


PROBE = """
import logging, subprocess, sys
logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(message)s")
from slopemap.daemon.jobs import spawn_low_priority
probe = ("import os, subprocess; io = subprocess.run(['ionice'], capture_output=True, text=True).stdout;"
         "print(os.getpriority(os.PRIO_PROCESS, 0), open('/proc/self/oom_score_adj').read().strip(), io.strip())")
for _ in range(2):
    p = spawn_low_priority([sys.executable, "-c", probe], stdout=subprocess.PIPE, text=True)
    print(p.communicate()[0].strip(), "rc", p.returncode)
"""


def _probe_children(*filters: str) -> tuple[list[list[str]], str]:
    r = _sandboxed(PROBE, *filters)
    assert r.returncode == 0, r.stderr
    return [line.split() for line in r.stdout.splitlines()], r.stderr


def test_a_child_whose_priority_is_refused_still_runs_and_says_so_once():
    _need_tools()
    # The unit as it was: @resources denied whole, setpriority and ioprio_set fail with EPERM.
    rows, stderr = _probe_children("@system-service", "~@privileged @resources @mount @debug @raw-io @reboot @swap")
    parent = -2 if os.geteuid() == 0 else os.getpriority(os.PRIO_PROCESS, 0)
    assert [r[-2:] for r in rows] == [["rc", "0"]] * 2, rows
    assert {int(r[0]) for r in rows} == {parent}, rows  # not lowered, but it ran
    assert {r[1] for r in rows} == {"500"}, rows  # oom_score_adj is no system call filter's business
    assert stderr.count("could not lower the pipeline's nice") == 1, stderr
    assert "Traceback" not in stderr, stderr


def test_under_the_shipped_unit_the_child_runs_lowered():
    _need_tools()
    rows, stderr = _probe_children()
    parent = -2 if os.geteuid() == 0 else os.getpriority(os.PRIO_PROCESS, 0)
    assert all(r[-2:] == ["rc", "0"] for r in rows), rows
    assert {int(r[0]) for r in rows} == {min(parent + 10, 19)}, rows
    assert {r[1] for r in rows} == {"500"}, rows
    if shutil.which("ionice"):
        assert {r[2] for r in rows} == {"idle"}, rows
    assert "could not lower" not in stderr, stderr


def test_the_sandbox_is_what_the_unit_says():
    _need_tools()
    r = _sandboxed("import os; print(open('/proc/self/status').read()); os.setpriority(os.PRIO_PROCESS, 0, 19)",
                   "@system-service", "~@resources")
    assert "NoNewPrivs:\t1" in r.stdout and "Seccomp:\t2" in r.stdout, r.stdout
    assert "PermissionError: [Errno 1]" in r.stderr, r.stderr  # a refused call fails with EPERM, as configured
    from harness.sandbox import allowed_syscalls, unit_settings

    allowed = allowed_syscalls(unit_settings(UNIT)["SystemCallFilter"])
    assert {"read", "write", "execve", "clone", "setpriority", "ioprio_set"} <= allowed
    assert not {"mount", "reboot", "setrlimit", "sched_setscheduler", "ptrace"} & allowed
