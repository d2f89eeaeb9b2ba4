"""Installed as shipped: the wheel alone runs the site computer's own end-to-end check.

The wheel is built from a copy of the source tree (a build in the checkout would leave `build/` and
`*.egg-info` behind) by pip, whose isolated build takes setuptools from pip's configured index as a
site computer's would, and installed with `--no-index --no-deps` into a fresh venv in tmp; that venv
sees this test venv's packages through a `.pth`, so no dependency is downloaded. Every command runs from a
folder outside the checkout, with an audit hook in each of its processes (the sim, the daemon, its
pipeline child, the monitor) that records any file or folder of the checkout opened or listed: the
test venv's own packages, the dependencies, are the only part of the checkout they may touch.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import sysconfig
from dataclasses import dataclass
from pathlib import Path

import pytest

# Building the wheel and the whole tiny demo, on a machine other work may keep busy.
pytestmark = pytest.mark.timeout(600)

ROOT = Path(__file__).resolve().parents[1]
NOT_SHIPPED = (".git", ".venv", "venv", "build", "dist", "demo-data", "__pycache__", ".pytest_cache",
               ".hypothesis", "*.egg-info")

# Loaded by a .pth in the fresh venv, so it runs in every process of that venv before the program.
GUARD = '''\
import os, sys
_root, _deps, _log = (os.environ.get(k) for k in ("GUARD_CHECKOUT", "GUARD_DEPS", "GUARD_LOG"))
if _root and _deps and _log:
    _fd = os.open(_log, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)

    def _guard(event, args):
        if event not in ("open", "os.listdir", "os.scandir") or not args or isinstance(args[0], int):
            return
        if args[0] is None:
            return
        p = os.path.abspath(os.fsdecode(args[0]))
        if (p == _root or p.startswith(_root + os.sep)) and not p.startswith(_deps + os.sep):
            os.write(_fd, (event + " " + p + "\\n").encode())

    sys.addaudithook(_guard)
'''


def _run(cmd: list[str], cwd: Path, env: dict, timeout: float) -> subprocess.CompletedProcess:
    return subprocess.run(cmd, cwd=cwd, env=env, capture_output=True, text=True, timeout=timeout)


def _build_wheel(tmp: Path) -> Path:
    """`pip wheel` of a copy of the source tree, as a site computer's install would build it."""
    src = tmp / "src"
    shutil.copytree(ROOT, src, ignore=shutil.ignore_patterns(*NOT_SHIPPED))
    r = _run([sys.executable, "-m", "pip", "wheel", "--quiet", "--no-deps", "-w", str(tmp / "dist"), str(src)],
             cwd=tmp, env=os.environ.copy(), timeout=300)
    assert r.returncode == 0, r.stdout + r.stderr
    return next((tmp / "dist").glob("slopemap-*.whl"))


def _fresh_venv(tmp: Path, wheel: Path) -> Path:
    """A venv with only the wheel installed; its dependencies come from this test venv through a .pth."""
    venv = tmp / "venv"
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(venv)], check=True, timeout=120)
    site = Path(_run([str(venv / "bin" / "python"), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
                     cwd=tmp, env={}, timeout=60).stdout.strip())
    (site / "zz_test_deps.pth").write_text(sysconfig.get_paths()["purelib"] + "\n")
    (site / "zz_checkout_guard.py").write_text(GUARD)
    (site / "zz_checkout_guard.pth").write_text("import zz_checkout_guard\n")
    r = _run([sys.executable, "-m", "pip", "--python", str(venv / "bin" / "python"), "install", "--quiet",
              "--no-deps", "--no-index", str(wheel)], cwd=tmp, env=os.environ.copy(), timeout=300)
    assert r.returncode == 0, r.stdout + r.stderr
    return venv


@dataclass
class Installed:
    venv: Path
    elsewhere: Path  # the working folder of every command: outside the checkout
    env: dict
    reads: Path      # the guard's log of the checkout's files opened or listed

    def python(self, code: str, timeout: float = 60) -> subprocess.CompletedProcess:
        return self._checked([str(self.venv / "bin" / "python"), "-c", code], timeout)

    def slopemap(self, *args: str, timeout: float = 120) -> subprocess.CompletedProcess:
        return self._checked([str(self.venv / "bin" / "slopemap"), *args], timeout)

    def _checked(self, cmd: list[str], timeout: float) -> subprocess.CompletedProcess:
        r = _run(cmd, cwd=self.elsewhere, env=self.env, timeout=timeout)
        reads = self.reads.read_text() if self.reads.exists() else ""
        assert not reads, f"{cmd[1:3]} read the checkout:\n{reads[:2000]}"
        return r


@pytest.fixture(scope="module")
def installed(tmp_path_factory) -> Installed:
    tmp = tmp_path_factory.mktemp("install")
    assert not tmp.resolve().is_relative_to(ROOT), "tmp must lie outside the checkout"
    venv = _fresh_venv(tmp, _build_wheel(tmp))
    elsewhere = tmp / "elsewhere"
    elsewhere.mkdir()
    env = {k: v for k, v in os.environ.items() if not k.startswith(("PYTHON", "VIRTUAL_ENV", "SLOPEMAP_"))}
    env.update(PATH=f"{venv / 'bin'}{os.pathsep}{env.get('PATH', '')}", GUARD_CHECKOUT=str(ROOT),
               GUARD_DEPS=str(Path(sys.prefix).resolve()), GUARD_LOG=str(tmp / "checkout-reads.txt"))
    return Installed(venv, elsewhere, env, tmp / "checkout-reads.txt")


def test_the_guard_sees_the_checkout_opened_or_listed(installed, tmp_path):
    log = tmp_path / "reads.txt"
    code = f"import os; open({str(ROOT / 'README.md')!r}).close(); os.listdir({str(ROOT / 'fixtures')!r})"
    r = _run([str(installed.venv / "bin" / "python"), "-c", code], cwd=installed.elsewhere,
             env={**installed.env, "GUARD_LOG": str(log)}, timeout=60)
    assert r.returncode == 0, r.stdout + r.stderr
    assert log.read_text().split() == ["open", str(ROOT / "README.md"), "os.listdir", str(ROOT / "fixtures")]


def test_the_installed_package_is_the_one_imported(installed):
    code = ("import importlib, sys; from importlib.resources import files; "
            "mods = ['slopemap.daemon.cli', 'slopemap.daemon.demo', 'slopemap.drivers.sim.site.scenario', "
            "'slopemap.pipeline.process', 'slopemap.core.errors']; "
            "print('\\n'.join(importlib.import_module(m).__file__ for m in mods)); "
            "print(files('slopemap.fixtures') / 'slopemap.toml')")
    r = installed.python(code)
    assert r.returncode == 0, r.stdout + r.stderr
    for path in r.stdout.split():
        assert Path(path).resolve().is_relative_to(installed.venv.resolve()), path
        assert Path(path).is_file(), path


def test_installed_sim_finds_its_scenarios(installed):
    r = installed.slopemap("sim", "--scenario", "tiny", "--render-only", "--out", "site", timeout=300)
    assert r.returncode == 0, r.stdout + r.stderr
    site = installed.elsewhere / "site"
    for name in ("truth.json", "markers.toml", "camera.json"):
        assert (site / name).is_file(), name


def test_installed_example_config_checks_clean(installed):
    r = installed.python("from slopemap.fixtures import example_config; print(example_config())")
    assert r.returncode == 0, r.stdout + r.stderr
    example = Path(r.stdout.strip())
    assert example.resolve().is_relative_to(installed.venv.resolve()), example
    r = installed.slopemap("check-config", str(example))
    assert r.returncode == 0 and "OK" in r.stdout, r.stdout + r.stderr


@pytest.mark.slow
def test_installed_tiny_demo_finishes_with_a_map(installed):
    venv, elsewhere = installed.venv, installed.elsewhere
    before = sorted(p for p in venv.rglob("*") if "__pycache__" not in p.parts)
    r = installed.slopemap("demo", "--scenario", "tiny", "--time-scale", "4", "--seconds", "240", timeout=300)
    assert r.returncode == 0, r.stdout[-4000:] + r.stderr[-4000:]
    # The data dir defaults to the working folder, never into the installed package.
    reports = list((elsewhere / "demo-data" / "flights").glob("*/report.json"))
    assert len(reports) == 1 and json.loads(reports[0].read_text())["status"] == "ok", reports
    assert (reports[0].parent / "dem.tif").is_file()
    assert " done " in (elsewhere / "demo-data" / "monitor.txt").read_text()
    assert sorted(p for p in venv.rglob("*") if "__pycache__" not in p.parts) == before


def test_installed_demo_names_a_data_dir_it_cannot_create(installed):
    (installed.elsewhere / "a-file").write_text("")
    r = installed.slopemap("demo", "--scenario", "tiny", "--data-dir", "a-file/demo-data")
    assert r.returncode == 2 and "Traceback" not in r.stderr, r.stdout + r.stderr
    assert "cannot create the data dir" in r.stderr and "a-file/demo-data" in r.stderr, r.stderr
