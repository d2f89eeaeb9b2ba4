"""The in-flight SfM state on disk, shared by the worker that grows it and the pipeline that resumes it.

``FLIGHT_DIR/inflight/``::

    database.db        COLMAP database: one camera, the photos in arrival order (ids never change),
                       their features, the matches of the footprint pairs seen so far
    model/             the latest model, written atomically, with its own ``state.json`` inside
    state.json         a copy of the model's state, for people and the preview

The state's `key` is a digest of everything that decides the result (features, pairs, matching and
mapper conf, camera conf, the camera prior, the focal policy): the pipeline resumes only from a state
whose key is the one it would compute itself, so an in-flight state can make the map sooner, never
different in kind. The database only grows and each of pycolmap's writes is an sqlite transaction;
the model and its state replace the old ones in one rename: a worker killed at any moment leaves the
previous model with the state that describes it.
"""

from __future__ import annotations

import hashlib
import json
import sqlite3
import types
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pycolmap

from ..core.atomic import atomic_dir, write_text
from .features import Features
from .source import CameraPrior, ImageRecord, _capture_record

STATE_SCHEMA = "slopemap.inflight/1"

__all__ = ["InflightDb", "Resume", "capture_image", "find_resume", "state_key", "write_model"]


def state_key(conf: dict, camera: CameraPrior, focal_fixed: bool) -> str:
    """Digest of what decides the in-flight model: a different one means the model is not reusable."""
    doc = {"schema": STATE_SCHEMA, "camera_prior": camera.to_json_dict(), "focal_fixed": bool(focal_fixed),
           **{k: conf[k] for k in ("features", "pairs", "matching", "mapper", "camera")}}
    return hashlib.sha1(json.dumps(doc, sort_keys=True, default=str).encode()).hexdigest()[:16]


def capture_image(name: str, k: int, capture: dict) -> ImageRecord:
    """The photo's `ImageRecord`, by the very code `read_flight_record` uses on the recorded capture."""
    return _capture_record(name, k, types.SimpleNamespace(capture=capture or {}, time_ns=None))


def _params_str(params) -> str:
    return ",".join(repr(float(v)) for v in params)


class InflightDb:
    """The COLMAP database grown photo by photo: one shared camera, images added in arrival order."""

    def __init__(self, path: Path, images_dir: Path, camera: CameraPrior):
        self.path, self.images_dir, self.camera = Path(path), Path(images_dir), camera
        self.path.parent.mkdir(parents=True, exist_ok=True)
        pycolmap.Database.open(self.path).close()
        self.tried: set[tuple[str, str]] = set()
        """Pairs matched by this object: COLMAP stores nothing for a pair that fails verification, so
        without this every new photo would match those again."""

    def _open(self):
        return pycolmap.Database.open(self.path)

    def names(self) -> dict[str, int]:
        db = self._open()
        try:
            return {im.name: im.image_id for im in db.read_all_images()}
        finally:
            db.close()

    def add(self, names: list[str], feats: dict[str, Features]) -> None:
        """Import `names` (already described) with the one camera, then their keypoints and descriptors."""
        have = self.names()
        todo = [n for n in names if n not in have]
        if not todo:
            return
        reader = pycolmap.ImageReaderOptions()
        reader.camera_model = self.camera.model
        reader.camera_params = _params_str(self.camera.params)
        db = self._open()
        try:
            cams = db.read_all_cameras()
        finally:
            db.close()
        if cams:
            self._write_rows(cams[0], todo)
        else:  # the first photo: COLMAP makes the camera and its rig
            pycolmap.import_images(self.path, self.images_dir, pycolmap.CameraMode.SINGLE, todo, reader)
        db = self._open()
        try:
            for name in todo:
                image = db.read_image_with_name(name)
                f = feats[name]
                db.write_keypoints(image.image_id, f.keypoints.astype(np.float32))
                db.write_descriptors(image.image_id, pycolmap.FeatureDescriptors(
                    pycolmap.FeatureExtractorType.SIFT, np.ascontiguousarray(f.descriptors, dtype=np.uint8)))
        finally:
            db.close()

    def _write_rows(self, cam, names: list[str]) -> None:
        """The image and frame rows `import_images` writes for photos of an existing camera, without
        decoding each photo as it does (124 ms for 12 MP): the same rows, checked by the tests."""
        db = self._open()
        try:
            rig = db.read_rig_with_sensor(cam.sensor_id)
            for name in names:
                image_id = db.write_image(pycolmap.Image(name=name, camera_id=cam.camera_id))
                frame = pycolmap.Frame()
                frame.rig_id = rig.rig_id
                frame.add_data_id(pycolmap.data_t(cam.sensor_id, image_id))
                db.write_frame(frame)
        finally:
            db.close()

    def incomplete(self) -> list[str]:
        """Images without keypoints or descriptors (a worker killed between the two writes)."""
        db = self._open()
        try:
            return [im.name for im in db.read_all_images()
                    if not db.exists_keypoints(im.image_id) or not db.exists_descriptors(im.image_id)]
        finally:
            db.close()

    def pairs(self) -> tuple[set[tuple[str, str]], set[tuple[str, str]]]:
        """(pairs with a two-view geometry, pairs with raw matches), as sorted name pairs.

        Only the pair ids are read (COLMAP's own tables, read-only): pycolmap's readers would load every
        match array, once per new photo."""
        by_id = {i: n for n, i in self.names().items()}
        con = sqlite3.connect(f"file:{self.path}?mode=ro", uri=True)
        try:
            verified = {_pair_names(r[0], by_id) for r in con.execute("SELECT pair_id FROM two_view_geometries")}
            raw = {_pair_names(r[0], by_id) for r in con.execute("SELECT pair_id FROM matches")}
        finally:
            con.close()
        return verified, raw

    def drop(self, pairs: set[tuple[str, str]]) -> None:
        """Delete the matches and geometry of `pairs` (not in the batch list, or half written)."""
        if not pairs:
            return
        db = self._open()
        try:
            ids = {im.name: im.image_id for im in db.read_all_images()}
            for a, b in pairs:
                i, j = ids[a], ids[b]
                if db.exists_matches(i, j):
                    db.delete_matches(i, j)
                if db.exists_two_view_geometry(i, j):
                    db.delete_two_view_geometry(i, j)
        finally:
            db.close()

    def match(self, pairs: list[tuple[str, str]], conf: dict, num_threads: int) -> int:
        """Match `pairs` the database does not have yet, in one pycolmap call; how many were matched."""
        from .reconstruct import match_listed

        verified, raw = self.pairs()
        self.drop(raw - verified)  # matches without a verdict: a match killed half way
        todo = sorted({tuple(sorted(p)) for p in pairs} - verified - self.tried)
        if not todo:
            return 0
        self.tried.update(todo)
        lst = self.path.with_name("pairs.new.txt")
        lst.write_text("".join(f"{a} {b}\n" for a, b in todo))
        match_listed(self.path, lst, conf, num_threads)
        return len(todo)

    def copy_to(self, dest: Path) -> None:
        """A consistent copy (sqlite's online backup), whatever journal mode COLMAP left."""
        dest = Path(dest)
        if dest.exists():
            dest.unlink()
        src = sqlite3.connect(f"file:{self.path}?mode=ro", uri=True)
        try:
            out = sqlite3.connect(dest)
            try:
                src.backup(out)
            finally:
                out.close()
        finally:
            src.close()


def _pair_names(pair_id: int, by_id: dict[int, str]) -> tuple[str, str]:
    i, j = pycolmap.pair_id_to_image_pair(pair_id)
    return tuple(sorted((by_id[i], by_id[j])))  # type: ignore[return-value]


def write_model(inflight_dir: Path, rec, state: dict) -> None:
    """The model and the state that describes it, replacing the previous pair in one rename."""
    with atomic_dir(Path(inflight_dir) / "model") as d:
        rec.write(d)
        (d / "state.json").write_text(json.dumps(state, indent=1))
    write_text(Path(inflight_dir) / "state.json", json.dumps(state, indent=1))


@dataclass(frozen=True)
class Resume:
    """An in-flight state the pipeline may start from."""

    db: InflightDb
    model: Path
    state: dict
    registered: tuple[str, ...]
    in_db: tuple[str, ...]


def find_resume(inflight_dir: Path | None, key: str, names: list[str], camera: CameraPrior,
                min_registered: int) -> Resume | str:
    """The usable in-flight state for this run, or why there is none (the batch path then runs)."""
    if inflight_dir is None or not (Path(inflight_dir) / "model" / "state.json").exists():
        return "no in-flight state"
    d = Path(inflight_dir)
    try:
        state = json.loads((d / "model" / "state.json").read_text())
        if state.get("schema") != STATE_SCHEMA or state.get("key") != key:
            return "in-flight state made with other settings or another camera prior (key mismatch)"
        rec = pycolmap.Reconstruction(str(d / "model"))
        db = InflightDb(d / "database.db", d, camera)
        in_db = db.names()
        if db.incomplete():
            return "in-flight database has photos without features (worker stopped mid-write)"
    except Exception as e:  # noqa: BLE001 - pycolmap raises anything on a damaged model: batch then runs
        return f"in-flight state unreadable ({type(e).__name__}: {str(e)[:120]})"
    registered = tuple(sorted(rec.image(i).name for i in rec.reg_image_ids()))
    wanted = set(names)
    if any(n not in wanted for n in in_db) or any(in_db.get(n) != i for n, i in _model_ids(rec).items()):
        return "in-flight database does not match this flight's photos"
    if len(registered) < max(min_registered, 3):
        return f"only {len(registered)} photo(s) registered in flight"
    return Resume(db, d / "model", state, registered, tuple(in_db))


def _model_ids(rec) -> dict[str, int]:
    return {rec.image(i).name: int(i) for i in rec.reg_image_ids()}

