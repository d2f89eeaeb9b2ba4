"""The systemd unit verifies clean and is hardened; the install script builds a working tree."""

import ast
import inspect
import os
import shutil
import subprocess
import sys
import textwrap
from pathlib import Path
from types import SimpleNamespace

import pytest

ROOT = Path(__file__).resolve().parents[1]
UNIT = ROOT / "systemd" / "slopemap.service"


def _analyze() -> str:
    exe = shutil.which("systemd-analyze")
    if exe is None:
        if os.environ.get("CI"):
            pytest.fail("systemd-analyze is missing: .ci/run installs Debian's systemd package")
        pytest.skip("systemd-analyze not installed (apt-get install systemd); CI runs this test")
    return exe


def test_unit_verifies_without_any_warning(tmp_path):
    # verify checks that ExecStart exists: point the unit at this venv's slopemap (install.sh puts the
    # same console script at /opt/slopemap/venv/bin/slopemap).
    unit = tmp_path / "slopemap.service"
    unit.write_text(UNIT.read_text().replace("/opt/slopemap/venv", sys.prefix))
    r = subprocess.run([_analyze(), "verify", str(unit)], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0 and not (r.stdout + r.stderr).strip(), r.stdout + r.stderr


def test_unit_security_exposure_is_1_5_or_lower():
    r = subprocess.run([_analyze(), "security", "--offline=true", str(UNIT)], capture_output=True, text=True,
                       timeout=60)
    line = [l for l in (r.stdout + r.stderr).splitlines() if "Overall exposure level" in l]
    assert line, r.stdout + r.stderr
    exposure = float(line[0].split(":")[1].split()[0])
    assert exposure <= 1.5, line[0]


def test_unit_has_the_operational_settings():
    text = UNIT.read_text()
    for setting in ("Type=notify", "WatchdogSec=", "Restart=on-failure", "User=slopemap",
                    "SupplementaryGroups=dialout", "StateDirectory=slopemap", "ConfigurationDirectory=slopemap",
                    "ProtectSystem=strict", "DevicePolicy=closed", "DeviceAllow=char-ttyUSB rw",
                    "DeviceAllow=char-ttyACM rw", "OOMPolicy=continue"):
        assert setting in text, setting


@pytest.mark.slow
def test_install_script_builds_a_tree_whose_daemon_runs(tmp_path):
    root = tmp_path / "root"
    env = {**os.environ, "DESTDIR": str(root), "PYTHON": sys.executable,
           # The test venv already holds every dependency: reuse it rather than download them again.
           "PIP_EXTRA_ARGS": "--no-deps"}
    r = subprocess.run(["bash", str(ROOT / "systemd" / "install.sh")], env=env, capture_output=True, text=True,
                       timeout=600)
    assert r.returncode == 0, r.stdout + r.stderr
    for p in ("etc/systemd/system/slopemap.service", "etc/udev/rules.d/99-slopemap.rules",
              "etc/slopemap/slopemap.toml", "opt/slopemap/venv/bin/slopemap"):
        assert (root / p).exists(), p
    cfg = (root / "etc/slopemap/slopemap.toml").read_text()
    assert 'data_dir = "/var/lib/slopemap"' in cfg
    # The installed console script runs (its venv sees the test venv's packages through a .pth).
    site = next((root / "opt/slopemap/venv/lib").glob("python3*/site-packages"))
    # Installed from the wheel, which carries the data the sim and demo commands read.
    assert (site / "slopemap" / "fixtures" / "scenarios" / "tiny.toml").is_file()
    test_site = next(Path(sys.prefix, "lib").glob("python3*/site-packages"))
    (site / "zz_test_deps.pth").write_text(str(test_site) + "\n")
    out = subprocess.run([str(root / "opt/slopemap/venv/bin/slopemap"), "check-config",
                          str(root / "etc/slopemap/slopemap.toml")], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0 and "OK" in out.stdout, out.stdout + out.stderr


def _timeouts_in(func, **given) -> float:
    """The seconds `func` may wait: the sum of its `.join(x)`, `.wait(x)` and `timeout=x` arguments,
    names resolved from `given`, then its own defaults, then its module."""
    defaults = {k: p.default for k, p in inspect.signature(func).parameters.items()
                if p.default is not inspect.Parameter.empty}
    names = {**vars(sys.modules[func.__module__]), **defaults, **given}
    total = 0.0
    for node in ast.walk(ast.parse(textwrap.dedent(inspect.getsource(func)))):
        if not isinstance(node, ast.Call):
            continue
        args = [k.value for k in node.keywords if k.arg == "timeout"]
        if isinstance(node.func, ast.Attribute) and node.func.attr in ("join", "wait") and node.args:
            args.append(node.args[0])
        for a in args:
            total += float(eval(compile(ast.Expression(a), "<timeout>", "eval"), names))
    return total


def _stop_path_budget_s() -> dict[str, float]:
    """Each step of the daemon's stop path (`Service._shutdown`), with how long it may take."""
    from slopemap.daemon.change_jobs import ChangeJobs
    from slopemap.daemon.feature_warmer import FeatureWarmer
    from slopemap.daemon.jobs import PipelineJobs
    from slopemap.daemon.photos import PhotoRetriever
    from slopemap.daemon.publisher import Publisher
    from slopemap.daemon.recorder import McapRecorder
    from slopemap.drivers.imu.serial_reader import SerialImuReader
    from slopemap.drivers.mavlink.connection import MavlinkLink
    from slopemap.drivers.sim.imu import SimulatedImu

    return {
        "reader": _timeouts_in(SerialImuReader.stop),
        "imu_raw": 0.0,  # a flush of what is buffered
        "bus": 0.0,  # the DaemonStopping event, handed to listeners
        "sim": _timeouts_in(SimulatedImu.stop),
        # A hung child gets its kill grace (an instance setting: its constructor default) before the join.
        "jobs": _timeouts_in(PipelineJobs.stop, self=SimpleNamespace(
            kill_grace_s=inspect.signature(PipelineJobs).parameters["kill_grace_s"].default)),
        # The change child gets its kill grace (at most the stop's timeout), then the thread its join.
        "changes": _timeouts_in(ChangeJobs.stop, self=SimpleNamespace(
            kill_grace_s=inspect.signature(ChangeJobs).parameters["kill_grace_s"].default)),
        "uav": _timeouts_in(PhotoRetriever.stop) + _timeouts_in(MavlinkLink.stop),
        # One feature worker at most is running: the open flight's (the others stop when processing starts).
        # The stop passes wait_refinement=False: no wait on an in-flight refinement (final_wait_s).
        "warmer": _timeouts_in(FeatureWarmer.stop_flight, timeout=_timeouts_in(FeatureWarmer.stop),
                               self=SimpleNamespace(final_wait_s=0.0)),
        "recorder": _timeouts_in(McapRecorder.stop),
        # The zenoh session's own close has no timeout of ours; a few seconds on a quiet network.
        "publisher": _timeouts_in(Publisher.close) + 5.0,
        "store": 0.0,
        "lock": 0.0,  # releasing the data folder's flock
    }


def test_unit_stop_timeout_covers_the_daemons_stop_path():
    from slopemap.daemon.service import Service

    tree = ast.parse(textwrap.dedent(inspect.getsource(Service._shutdown)))
    steps = {n.func.value.attr for n in ast.walk(tree) if isinstance(n, ast.Call)
             and isinstance(n.func, ast.Attribute) and isinstance(n.func.value, ast.Attribute)
             and isinstance(n.func.value.value, ast.Name) and n.func.value.value.id == "self"}
    budget = _stop_path_budget_s()
    assert steps <= set(budget), f"new steps in the stop path, count them here: {sorted(steps - set(budget))}"
    [value] = [line.split("=", 1)[1] for line in UNIT.read_text().splitlines() if line.startswith("TimeoutStopSec=")]
    total = sum(budget.values())
    assert float(value) >= total, f"TimeoutStopSec={value} is shorter than the stop path ({total:.0f} s): {budget}"


def test_the_daemons_stop_never_waits_on_an_inflight_refinement():
    """The budget above counts no `final_wait_s`: it holds only while the stop path says so."""
    from slopemap.daemon.feature_warmer import FeatureWarmer

    assert "wait_refinement=False" in inspect.getsource(FeatureWarmer.stop)
