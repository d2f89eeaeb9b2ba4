"""Durable products: every product is written tmp → fsync → rename (folder fsynced), a failed write
(a real ENOSPC on a small tmpfs) leaves the earlier version whole and no temporary behind, and the
zenoh file queryable never lists or serves a write in progress."""

from __future__ import annotations

import errno
import json
import os
import subprocess
from pathlib import Path

import numpy as np
import pytest

from slopemap.core import atomic
from slopemap.daemon.monitor import ClientSettings, Monitor, list_files
from slopemap.daemon.publisher import KeySpace, Publisher, PublisherSettings
from slopemap.pipeline import products, report_html
from slopemap.pipeline import terrain as T

from harness.net import free_tcp_port

PREFIX = "slopemap/durability"


@pytest.fixture
def small_disk(tmp_path):
    """A 1 MiB tmpfs (root only, as in CI); skipped where it cannot be mounted."""
    path = tmp_path / "disk"
    path.mkdir()
    if subprocess.run(["mount", "-t", "tmpfs", "-o", "size=1m", "tmpfs", str(path)],
                      capture_output=True).returncode != 0:
        pytest.skip("cannot mount a tmpfs here (needs root, as in CI)")
    try:
        yield path
    finally:
        subprocess.run(["umount", "-l", str(path)], capture_output=True)


def leftovers(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.iterdir() if atomic.is_temporary(p.name))


def test_atomic_write_replaces_whole_and_a_failed_write_keeps_the_old_file(tmp_path):
    target = tmp_path / "report.json"
    atomic.write_text(target, "old")
    with pytest.raises(RuntimeError):
        with atomic.atomic_path(target) as tmp:
            tmp.write_text("half of the new")
            raise RuntimeError("killed mid-write")
    assert target.read_text() == "old" and leftovers(tmp_path) == []
    atomic.write_text(target, "new")
    assert target.read_text() == "new" and leftovers(tmp_path) == []


def test_enospc_mid_write_keeps_the_earlier_product_and_no_temporary(small_disk):
    target = small_disk / "cloud.ply"
    products.write_ply(target, np.zeros((10, 3)))
    before = target.read_bytes()
    with pytest.raises(OSError) as e:
        products.write_ply(target, np.zeros((200_000, 3)))  # 4.8 MB into 1 MiB
    assert e.value.errno == errno.ENOSPC
    assert target.read_bytes() == before and leftovers(small_disk) == []


def test_model_folder_is_replaced_whole(tmp_path):
    model = tmp_path / "model"
    model.mkdir()
    (model / "old.bin").write_bytes(b"old")
    with pytest.raises(RuntimeError), atomic.atomic_dir(model) as tmp:
        (tmp / "cameras.bin").write_bytes(b"half")
        raise RuntimeError("pycolmap died")
    assert sorted(p.name for p in model.iterdir()) == ["old.bin"]
    with atomic.atomic_dir(model) as tmp:
        (tmp / "cameras.bin").write_bytes(b"new")
    assert sorted(p.name for p in model.iterdir()) == ["cameras.bin"]
    assert leftovers(tmp_path) == []


def test_every_product_writer_leaves_only_finished_files(tmp_path):
    heights = np.arange(12, dtype=float).reshape(3, 4)
    dem = T.Dem(heights, np.ones_like(heights), 1.0, 2.0, 0.5)
    products.write_ply(tmp_path / "cloud.ply", np.ones((5, 3)), np.zeros((5, 3)))
    info = products.write_raster(tmp_path / "dem.tif", heights, dem, geo=None, description="d")
    report_html.write_report_html(tmp_path / "report.html", {}, {})
    with atomic.atomic_path(tmp_path / "dem.npz") as tmp:
        np.savez_compressed(tmp, heights=heights)
    assert np.load(tmp_path / "dem.npz")["heights"].tolist() == heights.tolist()
    assert products.read_ply(tmp_path / "cloud.ply")[0].shape == (5, 3)
    assert json.loads((tmp_path / "dem.json").read_text())["rows"] == info["rows"] == 3
    assert sorted(p.name for p in tmp_path.iterdir()) == ["cloud.ply", "dem.json", "dem.npz", "dem.tif",
                                                          "report.html"]


TEMPORARY = ["report.json.tmp", "flight.mcap.tmp", "IMG_1.jpg.part", "IMG_1.jpg.part.json",
             "test_20260101T000000Z.mcap.active", ".dem.123.tmp.tif"]


def test_the_file_queryable_never_lists_or_serves_a_write_in_progress(tmp_path):
    flight = tmp_path / "data" / "flights" / "F1"
    flight.mkdir(parents=True)
    (flight / "report.json").write_text('{"ok": true}\n')
    for name in TEMPORARY:
        (flight / name).write_bytes(b"partial")
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    pub = Publisher(PublisherSettings(PREFIX, listen=(endpoint,)), data_dir=tmp_path / "data").start()
    mon = None
    try:
        assert pub.publish_flight_event("F1", "done")  # files are served for flights the daemon knows
        mon = Monitor(KeySpace(PREFIX), ClientSettings((endpoint,))).open()
        assert [f["name"] for f in list_files(None, PREFIX, "F1", session=mon.session)] == ["report.json"]
        for name in TEMPORARY:
            replies = list(mon.session.get(f"{PREFIX}/flights/F1/files/{name}", timeout=5))
            assert len(replies) == 1 and replies[0].err is not None, name
            err = json.loads(replies[0].err.payload.to_bytes())["error"]
            assert "refused" in err, (name, err)
        [ok] = list(mon.session.get(f"{PREFIX}/flights/F1/files/report.json", timeout=5))
        assert ok.ok.payload.to_bytes() == b'{"ok": true}\n'
    finally:
        if mon is not None:
            mon.close()
        pub.close()
    assert os.path.exists(flight / "report.json")
