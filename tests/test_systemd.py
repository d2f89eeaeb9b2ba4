"""The systemd unit verifies clean and is hardened; the install script builds a working tree."""

import os
import shutil
import subprocess
import sys
from pathlib import Path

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


def test_unit_security_exposure_is_2_or_lower():
    r = subprocess.run([_analyze(), "security", "--offline=true", str(UNIT)], capture_output=True, text=True,
                       timeout=60)
    line = [l for l in (r.stdout + r.stderr).splitlines() if "Overall exposure level" in l]
    assert line, r.stdout + r.stderr
    exposure = float(line[0].split(":")[1].split()[0])
    assert exposure <= 2.0, line[0]


def test_unit_has_the_operational_settings():
    text = UNIT.read_text()
    for setting in ("Type=notify", "WatchdogSec=", "Restart=on-failure", "User=slopemap",
                    "SupplementaryGroups=dialout", "StateDirectory=slopemap", "ConfigurationDirectory=slopemap",
                    "ProtectSystem=strict", "DevicePolicy=closed", "DeviceAllow=char-ttyUSB rw",
                    "DeviceAllow=char-ttyACM rw"):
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
