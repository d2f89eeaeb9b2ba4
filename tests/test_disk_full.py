"""The disk-full chain loses nothing, on real small tmpfs disks (root only, as in CI; skipped elsewhere).

- start-up: retention runs before the daemon refuses to record for lack of space;
- a photo download that hits ENOSPC waits for space (no attempt counted, retention asked for at
  once) instead of failing after a few tries;
- a flight whose record cannot be written stays ``images_complete`` (its recordings protected from
  retention) and is written on a later try;
- a ``disk_low`` health state and a ``disk.low`` warning come before the disk is full.
"""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import threading
import time
from pathlib import Path

import pytest

from slopemap.daemon.lifecycle import (EventBus, FlightState, ImagesComplete, PhotoFailed, PhotoRetry,
                                       PhotoWaitingForSpace)
from slopemap.daemon.photos import DirectoryPhotoSource, PhotoRetriever
from slopemap.daemon.retention import apply_retention
from slopemap.daemon.store import Store
from slopemap.daemon.store_recovery import open_store
from slopemap.drivers.mavlink.telemetry import CameraImageCaptured
from slopemap.drivers.sim.uav import SimulatedUav, survey_mission

from harness.config import uav_config
from harness.daemon import Daemon
from harness.flight import check_flight
from harness.mcap import read_topic
from harness.net import free_udp_port

MiB = 2**20


def mount_tmpfs(path: Path, size: str) -> None:
    path.mkdir(parents=True, exist_ok=True)
    if subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(path)],
                      capture_output=True).returncode != 0:
        pytest.skip("cannot mount a tmpfs here (needs root, as in CI)")


@pytest.fixture
def tmpfs(tmp_path):
    mounted: list[Path] = []

    def mount(path: Path, size: str) -> Path:
        mount_tmpfs(path, size)
        mounted.append(path)
        return path

    yield mount
    for path in mounted:
        subprocess.run(["umount", "-l", str(path)], capture_output=True)


def fill(disk: Path, leave_bytes: int, name: str = "filler") -> Path:
    """A file taking all but `leave_bytes` of the free space of `disk`."""
    st = os.statvfs(disk)
    filler = disk / name
    with open(filler, "wb") as f:
        f.write(b"\0" * max(0, st.f_bavail * st.f_frsize - leave_bytes))
    return filler


def old_recording(rec: Path, hours_ago: float, size: int) -> Path:
    t = time.time() - hours_ago * 3600
    p = rec / f"uavtest_{time.strftime('%Y%m%dT%H%M%SZ', time.gmtime(t))}.mcap"
    p.write_bytes(os.urandom(size))
    os.utime(p, (t + 60, t + 60))
    return p


def capture(i: int) -> CameraImageCaptured:
    return CameraImageCaptured(1, 100, 1000 * i, int(time.time() * 1e6), 0, 35.0, 139.0, 40.0, 20.0,
                               (1.0, 0.0, 0.0, 0.0), i, 1, f"/DCIM/IMG_{i:04d}.jpg")


def test_a_photo_download_on_a_full_disk_waits_for_space_and_loses_nothing(tmp_path, tmpfs):
    card = tmp_path / "card"
    card.mkdir()
    for i in range(3):
        (card / f"IMG_{i:04d}.jpg").write_bytes(os.urandom(300_000))
    disk = tmpfs(tmp_path / "disk", "4m")
    filler = fill(disk, 100_000)
    store = Store(tmp_path / "slopemap.db")
    store.upsert_flight(id="F1", system_id=1, start_ns=time.time_ns(), state=FlightState.LANDED,
                        end_ns=time.time_ns())
    for i in range(3):
        store.add_capture("F1", capture(i))
    events, complete = [], threading.Event()
    bus = EventBus([lambda e: (events.append(e), isinstance(e, ImagesComplete) and complete.set())])
    retriever = PhotoRetriever(store, disk / "flights", DirectoryPhotoSource(card), bus=bus,
                               on_images_complete=lambda f: None, max_attempts=2, retry_backoff_s=0.05,
                               space_backoff_s=0.05, space_backoff_max_s=0.2)
    retriever.start()
    try:
        deadline = time.monotonic() + 20
        while time.monotonic() < deadline and sum(isinstance(e, PhotoWaitingForSpace) for e in events) < 10:
            time.sleep(0.05)
        waits = [e for e in events if isinstance(e, PhotoWaitingForSpace)]
        assert len(waits) >= 10, events  # five times max_attempts, and still waiting
        assert not any(isinstance(e, (PhotoFailed, PhotoRetry)) for e in events), events
        assert all(r.status == "pending" and r.attempts == 0 for r in store.captures("F1"))
        assert "No space left" in waits[0].reason and waits[-1].retry_in_s <= 0.2
        filler.unlink()  # what retention does when the service hears of the full disk
        assert complete.wait(20), events[-5:]
    finally:
        retriever.stop()
    done = [e for e in events if isinstance(e, ImagesComplete)]
    assert (done[0].photos, done[0].failed) == (3, 0)
    photos = disk / "flights" / "F1" / "photos"
    for i in range(3):
        assert (photos / f"{i:04d}_IMG_{i:04d}.jpg").read_bytes() == (card / f"IMG_{i:04d}.jpg").read_bytes()
    assert sorted(p.name for p in photos.iterdir() if ".part" in p.name) == []
    store.close()


def test_start_up_runs_retention_before_refusing_for_lack_of_space(tmp_path, tmpfs):
    data = tmpfs(tmp_path / "data", "8m")
    rec = data / "recordings"
    rec.mkdir()
    olds = [old_recording(rec, h, 2 * MiB) for h in (30, 20, 10)]
    free_mib = shutil.disk_usage(data).free / MiB
    cfg = uav_config(tmp_path, free_udp_port(), extra="")
    text = cfg.read_text().replace("min_free_mib = 1", f"min_free_mib = {free_mib + 1:.1f}\nmax_disk_use_percent = 50")
    cfg.write_text(text.replace("[mavlink]\nenabled = true", "[mavlink]\nenabled = false"))
    daemon = Daemon(cfg)
    try:
        assert daemon.wait_for("event=daemon.ready"), daemon.log()
        assert "refusing to record" not in daemon.log()
        assert daemon.log().count("event=retention.deleted") >= 2, daemon.log()
        assert daemon.terminate() == 0
    finally:
        if daemon.proc.poll() is None:
            daemon.kill()
    assert not olds[0].exists() and not olds[1].exists()


def test_start_up_still_refuses_when_retention_cannot_make_room(tmp_path, tmpfs):
    data = tmpfs(tmp_path / "data", "4m")
    fill(data, MiB)  # not a recording: retention may not touch it
    cfg = uav_config(tmp_path, free_udp_port())
    cfg.write_text(cfg.read_text().replace("min_free_mib = 1", "min_free_mib = 2")
                   .replace("[mavlink]\nenabled = true", "[mavlink]\nenabled = false"))
    daemon = Daemon(cfg)
    try:
        assert daemon.proc.wait(30) == 1
    finally:
        if daemon.proc.poll() is None:
            daemon.kill()
    daemon._t.join(5)
    [line] = [l for l in daemon.lines if "daemon.start_failed" in l]
    assert "after retention" in line and "refusing to record" in line, daemon.log()


def test_disk_low_is_in_health_and_logged_before_the_disk_is_full(tmp_path, tmpfs):
    data = tmpfs(tmp_path / "data", "16m")
    cfg = uav_config(tmp_path, free_udp_port())
    cfg.write_text(cfg.read_text().replace("min_free_mib = 1", "min_free_mib = 1\ndisk_low_mib = 8")
                   .replace("[mavlink]\nenabled = true", "[mavlink]\nenabled = false"))
    daemon = Daemon(cfg)
    try:
        assert daemon.wait_for("event=daemon.ready"), daemon.log()
        assert "event=disk.low" not in daemon.log()
        filler = fill(data, 4 * MiB)  # 4 MiB free: low, and still recording
        assert daemon.wait_for("event=disk.low", timeout=10), daemon.log()
        filler.unlink()
        assert daemon.wait_for("event=disk.ok", timeout=10), daemon.log()
        assert daemon.terminate() == 0
    finally:
        if daemon.proc.poll() is None:
            daemon.kill()
    health = [m for _, m in read_topic(sorted((data / "recordings").glob("*.mcap")), "/daemon/health")]
    assert any(h["disk_low"] for h in health) and not health[-1]["disk_low"]
    assert all(h["disk_low_mib"] == 8 for h in health)


def _flight_id(daemon: Daemon, timeout: float = 30) -> str:
    assert daemon.wait_for("event=flight.started", timeout=timeout), daemon.log()
    line = next(l for l in daemon.lines if "event=flight.started" in l)
    return re.search(r"flight=(\S+)", line).group(1)


def test_a_flight_record_that_cannot_be_written_is_kept_protected_and_retried(tmp_path):
    mission = survey_mission(4, seed=5, photo_interval_s=0.5)
    port = free_udp_port()
    cfg = uav_config(tmp_path, port)
    cfg.write_text(cfg.read_text().replace("flush_interval_s = 0.5", "flush_interval_s = 0.5\nsplit_seconds = 2"))
    daemon = Daemon(cfg)
    uav = None
    data = tmp_path / "data"
    try:
        assert daemon.wait_for("event=daemon.ready"), daemon.log()
        uav = SimulatedUav(f"udpout:127.0.0.1:{port}", mission)
        uav.start()
        fid = _flight_id(daemon)
        # A real OSError at the record's write call: its temporary name is taken by a folder.
        blocker = data / "flights" / fid / "flight.mcap.tmp"
        blocker.mkdir(parents=True)
        assert daemon.wait_for("event=flight.record_retry", timeout=90), daemon.log()[-4000:]
        store = Store(data / "slopemap.db")
        try:
            assert store.flight(fid).state == FlightState.IMAGES_COMPLETE
            recs = data / "recordings"
            needed = sorted(recs.glob("*.mcap"))
            unneeded = old_recording(recs, 5, 1000)
            apply_retention(recs, data / "flights", store, max_use_percent=1)  # any use is too much
            assert not unneeded.exists(), "retention did not run"
            assert needed and all(p.exists() for p in needed), "retention deleted what the record needs"
        finally:
            store.close()
        blocker.rmdir()
        assert daemon.wait_for("event=flight.recorded", timeout=60), daemon.log()[-4000:]
        assert "event=flight.failed" not in daemon.log()
        assert daemon.terminate() == 0
    finally:
        if uav is not None:
            uav.stop()
        if daemon.proc.poll() is None:
            daemon.kill()
    check_flight(tmp_path, mission)


def test_a_disk_filling_up_mid_flight_is_cleared_by_retention_at_once_and_every_photo_arrives(tmp_path, tmpfs):
    data = tmpfs(tmp_path / "data", "24m")
    mission = survey_mission(6, seed=9, photo_interval_s=0.5)
    port = free_udp_port()
    cfg = uav_config(tmp_path, port)
    # No floor (min_free_mib = 0), so that the download, not the floor, is what finds the disk full.
    cfg.write_text(cfg.read_text().replace("min_free_mib = 1", "min_free_mib = 0\nmax_disk_use_percent = 50"))
    daemon = Daemon(cfg)
    uav = None
    try:
        assert daemon.wait_for("event=daemon.ready"), daemon.log()
        uav = SimulatedUav(f"udpout:127.0.0.1:{port}", mission)
        uav.start()
        _flight_id(daemon)
        rec, hours = data / "recordings", 48.0
        while shutil.disk_usage(data).free > 1.2 * MiB:  # old recordings that retention may delete
            old_recording(rec, hours, MiB)
            hours -= 1
        old_recording(rec, hours, max(0, shutil.disk_usage(data).free - 40_000))
        t_full = time.monotonic()
        assert daemon.wait_for("event=photo.waiting_for_space", timeout=60), daemon.log()[-4000:]
        assert daemon.wait_for("event=flight.recorded", timeout=90), daemon.log()[-4000:]
        assert time.monotonic() - t_full < 45, "waited for the periodic retention instead of running it at once"
        assert "event=retention.deleted" in daemon.log() and "event=photo.failed" not in daemon.log()
        assert daemon.terminate() == 0
    finally:
        if uav is not None:
            uav.stop()
        if daemon.proc.poll() is None:
            daemon.kill()
    check_flight(tmp_path, mission)
    assert not [p for p in (data / "flights").rglob("*") if ".part" in p.name]


def test_a_sound_database_on_a_full_disk_is_kept_not_moved_aside(tmp_path, tmpfs):
    """A full disk is not a corrupt file: moving it aside would lose the flights that protect their
    recordings from retention. The daemon runs on a copy in memory and leaves the file for next time."""
    disk = tmpfs(tmp_path / "disk", "4M")
    db = disk / "slopemap.db"
    store = Store(db)
    store.upsert_flight(id="F1", system_id=1, start_ns=time.time_ns(), state=FlightState.LANDED)
    store.close()
    fill(disk, 0)
    events = []
    kept = open_store(db, disk / "flights", events.append)
    try:
        assert kept.flight("F1") is not None and kept.flight("F1").state == FlightState.LANDED
        assert [type(e).__name__ for e in events] == ["DatabaseUnavailable"], events
        assert not list(disk.glob("slopemap.db.corrupt-*"))
        assert db.stat().st_size > 0
    finally:
        kept.close()


def test_a_database_that_cannot_be_created_leaves_no_empty_file(tmp_path, tmpfs):
    """An empty file left by a failed create would be opened next time as a database with no flights."""
    disk = tmpfs(tmp_path / "disk", "1M")
    fill(disk, 0)
    events = []
    store = open_store(disk / "slopemap.db", disk / "flights", events.append)
    store.close()
    assert [type(e).__name__ for e in events] == ["DatabaseUnavailable"], events
    assert not (disk / "slopemap.db").exists()
