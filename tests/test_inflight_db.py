"""The in-flight database and pair policy, without a worker process (fast, real pycolmap).

`InflightDb.add` writes the image and frame rows of photos after the first itself instead of
through `pycolmap.import_images` (which decodes every photo): the rows must be COLMAP's own.
`settled_pairs` decides which footprint pairs the worker matches during the flight.
"""

from __future__ import annotations

import sqlite3
from pathlib import Path

import numpy as np
import pycolmap

TABLES = ("cameras", "rigs", "rig_sensors", "frames", "frame_data", "images")


def _photos(d: Path, n: int) -> list[str]:
    import cv2

    rng = np.random.default_rng(0)
    d.mkdir()
    for k in range(n):
        cv2.imwrite(str(d / f"IMG_{k:04d}.JPG"), rng.integers(0, 255, (120, 160, 3), dtype=np.uint8))
    return [f"IMG_{k:04d}.JPG" for k in range(n)]


def _rows(db: Path) -> dict:
    con = sqlite3.connect(db)
    try:
        return {t: con.execute(f"SELECT * FROM {t}").fetchall() for t in TABLES}
    finally:
        con.close()


def test_direct_rows_are_import_images_rows(tmp_path):
    from slopemap.pipeline.features import Features
    from slopemap.pipeline.inflight_sfm import InflightDb
    from slopemap.pipeline.source import CameraPrior

    names = _photos(tmp_path / "photos", 5)
    cam = CameraPrior("OPENCV", 160, 120, (150.0, 150.0, 80.0, 60.0, 0.0, 0.0, 0.0, 0.0), "default", False)
    feats = {n: Features(np.zeros((3, 4), np.float32) + k, np.zeros((3, 128), np.uint8), 160, 120)
             for k, n in enumerate(names)}
    idb = InflightDb(tmp_path / "a.db", tmp_path / "photos", cam)
    idb.add(names[:1], feats)
    idb.add(names[1:3], feats)
    idb.add(names[3:], feats)
    ref = tmp_path / "ref.db"
    pycolmap.Database.open(ref).close()
    ro = pycolmap.ImageReaderOptions()
    ro.camera_model, ro.camera_params = "OPENCV", ",".join(repr(v) for v in cam.params)
    pycolmap.import_images(ref, tmp_path / "photos", pycolmap.CameraMode.SINGLE, names, ro)
    got, want = _rows(tmp_path / "a.db"), _rows(ref)
    assert got == want and len(got["frames"]) == 5
    assert idb.names() == {n: k + 1 for k, n in enumerate(names)} and idb.incomplete() == []


def test_settled_pairs_waits_for_weak_partners():
    from slopemap.pipeline.inflight import settled_pairs

    names = ["a", "b", "c", "d"]
    ov = np.array([[-np.inf, 0.9, 0.5, 0.2], [0.9, -np.inf, 0.6, 0.3], [0.5, 0.6, -np.inf, 0.8],
                   [0.2, 0.3, 0.8, -np.inf]])
    pairs = [("a", "b"), ("a", "c"), ("a", "d"), ("b", "c"), ("b", "d"), ("c", "d")]
    seen: dict = {}
    now = settled_pairs(pairs, names, ov, seen, 4, rank=1, after=3)
    assert now == [("a", "b"), ("c", "d")]  # each photo's best partner
    assert settled_pairs(pairs, names, ov, seen, 6, rank=1, after=3) == now  # two photos later: still waiting
    assert settled_pairs(pairs, names, ov, seen, 7, rank=1, after=3) == pairs  # still wanted 3 photos later
