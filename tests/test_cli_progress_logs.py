"""The command line's progress and the daemon's log lines: what a terminal, a pipe and the journal get.

`slopemap --version`; `core.progress` drawing bars only on a terminal and whole lines elsewhere; the
daemon's log lines carrying syslog priorities (``<4>`` warning, ``<6>`` info) when its stderr is the
journal stream systemd names in JOURNAL_STREAM, so ``journalctl -p warning`` filters them.
"""

from __future__ import annotations

import io
import os
import subprocess
import sys
import time
from importlib import metadata
from pathlib import Path

from harness.config import write_config
from harness.timing import deadline, wait_for

from slopemap.core.progress import CountProgress, StageProgress

SLOPEMAP = [sys.executable, "-m", "slopemap.daemon.cli"]


def test_version_is_the_installed_package_version():
    r = subprocess.run(SLOPEMAP + ["--version"], capture_output=True, text=True, timeout=deadline(30))
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == f"slopemap {metadata.version('slopemap')}"


def _feed(p: StageProgress) -> None:
    p("sfm", 0.0, "")
    p("features", 0.0, "")
    for i in range(1, 17):
        p("features", i / 16, f"{i}/16 photos")
    p("features", 1.0, "6.8 s")
    p("matching", 0.0, "")


def test_stage_progress_writes_plain_lines_when_not_on_a_terminal():
    out = io.StringIO()                                   # no terminal: isatty() is False
    with StageProgress(out, interval_s=0.0, heartbeat_s=0.2) as p:
        _feed(p)
        wait_for(lambda: "[matching] still running" in out.getvalue(), 10, "a heartbeat line for a silent stage")
        p("matching", 1.0, "3.7 s")
        p("sfm", 1.0, "13.1 s")
        p("done", 1.0, "ok")
    text = out.getvalue()
    assert "\r" not in text and "\x1b" not in text
    lines = text.splitlines()
    assert lines[:3] == ["[sfm] start", "[features] start", "[features] 6% 1/16 photos"]
    assert "[features] done 6.8 s" in lines and "[matching] done 3.7 s" in lines and lines[-2:] == ["[sfm] done 13.1 s",
                                                                                                    "[done] ok"]
    assert all(line.startswith("[") for line in lines)


def test_stage_progress_draws_bars_on_a_terminal():
    out = io.StringIO()
    with StageProgress(out, bars=True, heartbeat_s=0.2) as p:
        _feed(p)
        p("matching", 1.0, "3.7 s")
        p("sfm", 1.0, "13.1 s")
    text = out.getvalue()
    assert "\r" in text and "100%" in text and "16/16 photos" in text and "[sfm] done 13.1 s" in text


def test_bar_suffix_has_no_stray_comma():
    out = io.StringIO()
    with StageProgress(out, bars=True, heartbeat_s=0.2) as p:
        _feed(p)
    assert "16/16 photos" in out.getvalue() and " , " not in out.getvalue()


_ON_A_PTY = """
from slopemap.core.progress import CountProgress, StageProgress
with StageProgress(heartbeat_s=0.2) as p:
    p("sfm", 0.0, ""); p("features", 0.0, "")
    for i in range(1, 17):
        p("features", i / 16, f"{i}/16 photos")
    p("features", 1.0, "6.8 s"); p("sfm", 1.0, "13.1 s")
bar = CountProgress("fetch", "photos")
for i in range(1, 5):
    bar.update(i, 4)
bar.close()
"""


def _pty_output(code: str) -> str:
    """stderr of a real process on a pseudo-terminal with no window size (0 × 0, as a serial console, a
    container's console or `script` without a size gives), with no COLUMNS/LINES to fall back on."""
    import pty
    import select

    master, slave = pty.openpty()
    env = {k: v for k, v in os.environ.items() if k not in ("COLUMNS", "LINES")}
    p = subprocess.Popen([sys.executable, "-c", code], stdin=slave, stdout=slave, stderr=slave, env=env)
    os.close(slave)
    out, end = b"", time.monotonic() + deadline(60)
    try:
        while True:
            assert time.monotonic() < end, "the process on the pty did not finish"
            if select.select([master], [], [], 0.5)[0]:
                try:
                    data = os.read(master, 65536)
                except OSError:   # the pty closes when the process exits
                    break
                if not data:
                    break
                out += data
            elif p.poll() is not None:
                break
    finally:
        os.close(master)
        p.wait(timeout=10)
    return out.decode(errors="replace")


def test_a_terminal_with_no_width_still_shows_the_bars():
    text = _pty_output(_ON_A_PTY)
    assert "16/16 photos" in text and "100%" in text and "fetch" in text and "4/4" in text, repr(text[-500:])


def test_count_progress_plain_lines_at_most_one_per_interval_and_the_last():
    out = io.StringIO()
    bar = CountProgress("sim: rendering photos", "photos", stream=out, interval_s=3600)
    for i in range(1, 17):
        bar.update(i, 16)
    bar.close()
    lines = out.getvalue().splitlines()
    assert len(lines) == 1 and lines[0].startswith("sim: rendering photos 16/16 photos (")
    assert "\r" not in out.getvalue()


def _daemon_lines(tmp_path: Path, journal: str | None) -> list[str]:
    """stderr of a real `slopemap run` (IMU port missing: a warning) that stops after 1 s."""
    cfg = write_config(tmp_path, tmp_path / "no-such-imu")
    err = tmp_path / "stderr.log"
    err.touch()
    env = {k: v for k, v in os.environ.items() if k != "JOURNAL_STREAM"}
    if journal == "this":
        st = os.stat(err)
        env["JOURNAL_STREAM"] = f"{st.st_dev}:{st.st_ino}"   # stderr is the journal's stream
    elif journal:
        env["JOURNAL_STREAM"] = journal
    with open(err, "ab") as f:
        r = subprocess.run(SLOPEMAP + ["run", "--config", str(cfg), "--duration", "1"], stderr=f, env=env,
                           timeout=deadline(60))
    assert r.returncode == 0, err.read_text()
    return err.read_text().splitlines()


def test_log_lines_carry_syslog_priorities_under_the_journal(tmp_path):
    lines = _daemon_lines(tmp_path, "this")
    warnings = [l for l in lines if "level=warning" in l]
    infos = [l for l in lines if "level=info" in l]
    assert warnings and infos, lines
    assert all(l.startswith("<4>") for l in warnings), warnings
    assert all(l.startswith("<6>") for l in infos), infos
    assert any("event=imu.waiting" in l for l in warnings)


def test_no_priorities_when_stderr_is_not_the_journal(tmp_path):
    # Inherited from a service but writing into a file of its own: the variable names another stream.
    lines = _daemon_lines(tmp_path, "1:2")
    assert lines and not any(l.startswith("<") for l in lines), lines[:3]
    assert any("level=warning" in l for l in lines)


def test_mapping_counts_the_photos_of_the_model_being_grown_not_every_call():
    """COLMAP discards a model that stays small and starts another from a new pair: the count restarts."""
    from slopemap.pipeline.reconstruct import MappingCount

    said: list[tuple[float, str]] = []
    count = MappingCount(18, lambda stage, frac, msg: said.append((frac, msg)))
    for _ in range(5):                      # five models started and discarded after 14 photos each
        count.new_model()
        for _ in range(12):
            count.next_image()
    count.new_model()
    for _ in range(30):                     # more calls than photos: the count never passes 18
        count.next_image()
    assert all(0.0 < f <= 1.0 for f, _ in said)
    assert said[-1] == (1.0, "18/18 photos in the model (model 6)")
    assert said[12] == (14 / 18, "14/18 photos in the model") and said[13][1] == "2/18 photos in the model (model 2)"
    assert max(int(m.split("/")[0]) for _, m in said) == 18


def test_dense_reports_its_progress_per_photo_pair(tmp_path):
    """Each pair (measured or not: here the photos cannot be read) moves the dense stage's count on."""
    from types import SimpleNamespace

    import numpy as np

    from slopemap.pipeline.dense import View, measure_pairs

    cams = {1: SimpleNamespace(width=400)}
    rec = SimpleNamespace(cameras=cams, image=lambda iid: SimpleNamespace(camera_id=1))
    views = [View(f"p{k}.jpg", np.eye(3), np.zeros(3), 0.0) for k in range(4)]
    index = {10 + k: k for k in range(4)}
    said: list[tuple[int, int]] = []
    _, info = measure_pairs(rec, views, index, [(0, 1), (1, 2), (2, 3)], tmp_path, {"max_image_size": 200},
                            lambda k, n: said.append((k, n)))
    assert said == [(1, 3), (2, 3), (3, 3)] and all("cannot decode" in i["error"] for i in info)


def _stderr_of(tmp_path: Path, args: list[str], journal: bool) -> tuple[int, list[str]]:
    """stderr lines of a real `slopemap ARGS`, its stderr a file named (or not) as the journal's stream."""
    err = tmp_path / "stderr.log"
    err.write_text("")
    env = {k: v for k, v in os.environ.items() if k != "JOURNAL_STREAM"}
    if journal:
        st = os.stat(err)
        env["JOURNAL_STREAM"] = f"{st.st_dev}:{st.st_ino}"
    with open(err, "ab") as f:
        r = subprocess.run(SLOPEMAP + args, stderr=f, stdout=subprocess.DEVNULL, env=env, timeout=deadline(60))
    return r.returncode, err.read_text().splitlines()


def test_check_config_problems_are_errors_in_the_journal(tmp_path):
    """systemd's ExecStartPre runs check-config: why the service will not start is filed as an error."""
    cfg = tmp_path / "bad.toml"
    cfg.write_text("[imu]\nport = 5\n")
    rc, lines = _stderr_of(tmp_path, ["check-config", str(cfg)], journal=True)
    assert rc == 2 and lines and any("imu.port" in l for l in lines), lines
    assert all(l.startswith("<3>") for l in lines), lines
    rc, lines = _stderr_of(tmp_path, ["check-config", str(cfg)], journal=False)
    assert rc == 2 and any("imu.port" in l for l in lines) and not any(l.startswith("<") for l in lines), lines


def test_run_with_a_bad_config_and_inspect_of_a_missing_file_are_errors_in_the_journal(tmp_path):
    cfg = tmp_path / "bad.toml"
    cfg.write_text("[imu]\nport = 5\n")
    rc, lines = _stderr_of(tmp_path, ["run", "--config", str(cfg)], journal=True)
    assert rc == 2 and lines and all(l.startswith("<3>") for l in lines), lines
    rc, lines = _stderr_of(tmp_path, ["inspect", str(tmp_path / "none.mcap")], journal=True)
    assert rc != 0 and lines and all(l.startswith("<3>") for l in lines), lines


def test_the_pipeline_childs_output_is_relayed_with_its_priority():
    """COLMAP's glog lines (I/W/E/F…) and Python's warnings from the child reach the daemon's log at their level."""
    import logging

    from slopemap.daemon.jobs import PipelineJobs
    from slopemap.daemon.logs import KeyValueFormatter

    out = io.StringIO()
    handler = logging.StreamHandler(out)
    handler.setFormatter(KeyValueFormatter(syslog_prefix=True))
    logger = logging.getLogger("slopemap.daemon.jobs")
    logger.addHandler(handler)
    old = logger.level
    logger.setLevel(logging.DEBUG)
    tail: list[str] = []
    child_err = io.StringIO("W20261216 10:00:00.1 123 incremental_pipeline.cc:821] Discarding reconstruction\n"
                            "E20261216 10:00:01.2 123 bundle_adjustment.cc:10] Solver failed\n"
                            "I20261216 10:00:02.3 123 misc.cc:1] Elapsed time: 0.1 [minutes]\n"
                            "Traceback (most recent call last):\n"
                            "no marker seen in photo 3\n"
                            "WARNING slopemap.pipeline.correction: GPS outliers left out\n")
    try:
        PipelineJobs._drain(child_err, tail, "f-1")
    finally:
        logger.removeHandler(handler)
        logger.setLevel(old)
    lines = out.getvalue().splitlines()
    assert len(tail) == 6 and len(lines) == 6, lines
    assert [l[:3] for l in lines] == ["<4>", "<3>", "<6>", "<3>", "<6>", "<4>"], lines
    assert all("event=pipeline.output" in l and "flight=f-1" in l for l in lines)
    assert "Discarding reconstruction" in lines[0]


def test_the_demo_lists_the_products_it_made(tmp_path):
    from slopemap.daemon.demo import product_list

    for name in ("report.html", "report.json", "dem.tif", "slope.tif", "cloud.ply", "cloud.laz", "products.mcap",
                 "dem.npz", "map.png"):
        (tmp_path / name).write_bytes(b"x")
    (tmp_path / "model").mkdir()
    text = product_list(tmp_path)
    for name in ("cloud.laz", "products.mcap", "dem.tif", "slope.tif", "cloud.ply", "model/", "report.html"):
        assert name in text, text
    (tmp_path / "cloud.laz").unlink()
    assert "cloud.laz" not in product_list(tmp_path)
