"""SIFT features per photo, cached by the photo's bytes, so no photo is described twice.

Photos reach the edge computer one by one over MAVLink FTP while the UAV is still flying, minutes
before it lands. The daemon describes each one as it arrives (`python -m slopemap.pipeline.features`,
a low-priority child fed photo paths on stdin); after the landing the pipeline finds them in the
flight's cache and only matches and maps. The cache entry's name is the SHA-1 of the photo's bytes
under a folder named for the extraction settings, so a changed preset, or a photo that came down
differently, never reuses features that do not belong to it. Entries are written to a temporary name
and renamed, so a worker killed mid-write leaves nothing half-written behind.

Keypoints are stored as COLMAP stores them: (x, y, scale, orientation) in full-size pixel coordinates,
even when the photo was described at a smaller size; descriptors as COLMAP's unsigned-byte SIFT.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..core.child_messages import json_messages
from .confs import get_conf
from .errors import InputError
from .source import _image_size as header_size

log = logging.getLogger(__name__)

__all__ = ["FeatureCache", "Features", "describe", "extract_file", "settings_key", "write_database"]


@dataclass(frozen=True)
class Features:
    keypoints: np.ndarray
    """(N, 4) float32: x, y, scale, orientation in full-size pixels (COLMAP's convention)."""
    descriptors: np.ndarray
    """(N, 128) uint8."""
    width: int
    height: int
    seconds: float = 0.0
    """Time it took to describe (0 when loaded from the cache)."""

    def __len__(self) -> int:
        return len(self.keypoints)


def resolved_settings(fconf: dict, width: int, height: int) -> dict:
    """The settings that decide the features of a `width` × `height` photo ("auto" made concrete)."""
    max_size = int(fconf["max_image_size"])
    long_side = max(width, height)
    if max_size > 0:
        long_side = min(long_side, max_size)
    octave = fconf["first_octave"]
    if octave == "auto":
        octave = -1 if long_side < 1000 else 0
    return {"max_image_size": max_size, "max_num_features": int(fconf["max_num_features"]),
            "first_octave": int(octave), "descriptor": "sift-l1root-u8", "version": 1}


def settings_key(fconf: dict, width: int, height: int) -> str:
    s = resolved_settings(fconf, width, height)
    return hashlib.sha1(json.dumps(s, sort_keys=True).encode()).hexdigest()[:12]


def _extractor(settings: dict):
    """One pycolmap SIFT extractor per thread: an extractor keeps scratch state between calls."""
    import pycolmap

    local = _thread_local
    key = json.dumps(settings, sort_keys=True)
    cache = getattr(local, "sift", None)
    if cache is None or cache[0] != key:
        fo = pycolmap.FeatureExtractionOptions()
        fo.use_gpu = False
        fo.num_threads = 1
        fo.max_image_size = 0  # we resize: the keypoints must come back in full-size pixels
        fo.sift.max_num_features = settings["max_num_features"]
        fo.sift.first_octave = settings["first_octave"]
        local.sift = (key, pycolmap.FeatureExtractor.create(fo, pycolmap.Device.cpu))
    return local.sift[1]


_thread_local = threading.local()


def describe(gray: np.ndarray, fconf: dict) -> Features:
    """SIFT on a full-size 8-bit grey photo, resized to the preset's `max_image_size` first."""
    import cv2
    import pycolmap

    t0 = time.perf_counter()
    h, w = gray.shape[:2]
    settings = resolved_settings(fconf, w, h)
    img = gray
    max_size = settings["max_image_size"]
    if max_size > 0 and max(w, h) > max_size:
        f = max_size / max(w, h)
        img = cv2.resize(gray, (max(1, round(w * f)), max(1, round(h * f))), interpolation=cv2.INTER_AREA)
    kps, desc = _extractor(settings).extract_from_uint8_array(np.ascontiguousarray(img, dtype=np.uint8))
    kps = np.array(pycolmap.keypoints_to_matrix(kps), dtype=np.float32).reshape(-1, 4)
    if img is not gray:
        sx, sy = w / img.shape[1], h / img.shape[0]
        kps[:, 0] *= sx
        kps[:, 1] *= sy
        kps[:, 2] *= 0.5 * (sx + sy)
    data = np.asarray(desc.data)
    if data.dtype != np.uint8:
        raise RuntimeError(f"SIFT descriptors came back as {data.dtype}, expected COLMAP's uint8")
    return Features(kps, np.ascontiguousarray(data.reshape(-1, 128)), w, h, time.perf_counter() - t0)


def extract_file(path: str | Path, fconf: dict) -> Features:
    import cv2

    path = Path(path)
    gray = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    if gray is None:
        raise InputError(f"{path.name}: not a readable image (truncated or not a photo)", code="bad_image",
                         details={"path": str(path)})
    return describe(gray, fconf)


def file_digest(path: str | Path) -> str:
    h = hashlib.sha1()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


class FeatureCache:
    """``root/<settings key>/<photo sha1>.npz``; `get` returns None for anything missing or unreadable."""

    def __init__(self, root: str | Path):
        self.root = Path(root)

    def _path(self, digest: str, key: str) -> Path:
        return self.root / key / f"{digest}.npz"

    def get(self, digest: str, key: str) -> Features | None:
        p = self._path(digest, key)
        try:
            with np.load(p) as z:
                f = Features(z["keypoints"], z["descriptors"], int(z["size"][0]), int(z["size"][1]))
        except FileNotFoundError:
            return None
        except Exception as e:  # noqa: BLE001 - a damaged entry is re-extracted, never trusted
            log.warning("feature cache entry %s unreadable (%s): extracting again", p.name, e)
            return None
        if f.keypoints.ndim != 2 or f.keypoints.shape[1] != 4 or f.descriptors.shape != (len(f.keypoints), 128):
            log.warning("feature cache entry %s has the wrong shape: extracting again", p.name)
            return None
        return f

    def put(self, digest: str, key: str, feats: Features) -> None:
        p = self._path(digest, key)
        p.parent.mkdir(parents=True, exist_ok=True)
        tmp = p.with_name(f".{p.stem}.{os.getpid()}.{threading.get_ident()}.tmp")
        with open(tmp, "wb") as f:
            np.savez(f, keypoints=feats.keypoints, descriptors=feats.descriptors,
                     size=np.array([feats.width, feats.height]))
        os.replace(tmp, p)

    @staticmethod
    def entry_for(path: str | Path, fconf: dict) -> tuple[str, str]:
        """(photo digest, settings key) naming the photo's entry; the size comes from the header."""
        w, h = _image_size(path)
        return file_digest(path), settings_key(fconf, w, h)

    def features_for(self, path: str | Path, fconf: dict) -> tuple[Features, bool]:
        """(features, came from the cache) for the photo at `path`, extracting and storing on a miss."""
        digest, key = self.entry_for(path, fconf)
        hit = self.get(digest, key)
        if hit is not None:
            return hit, True
        feats = extract_file(path, fconf)
        self.put(digest, key, feats)
        return feats, False


def _image_size(path) -> tuple[int, int]:
    """From the header, no decode (this runs for every photo, cached or not); a photo over the pixel
    limit is an `InputError` here, before OpenCV would abort on it."""
    return header_size(Path(path))


def extract_all(paths: list[Path], fconf: dict, cache: FeatureCache, *, workers: int = 0,
                progress=None) -> tuple[dict[str, Features], int]:
    """Features of every photo: cached ones loaded, the rest extracted by `workers` worker processes
    (pycolmap's SIFT holds the GIL, so threads would not help) into the cache; (by name, cache hits).

    The workers are this module's own stdin worker, the one the daemon runs during the flight.
    """
    workers = workers if workers > 0 else (os.cpu_count() or 1)
    found: dict[str, Features] = {}
    todo: list[Path] = []
    keys: dict[str, tuple[str, str]] = {}
    for p in paths:
        keys[p.name] = cache.entry_for(p, fconf)
        hit = cache.get(*keys[p.name])
        if hit is not None:
            found[p.name] = hit
        else:
            todo.append(p)
    hits = len(found)
    if progress and hits:
        progress(hits, len(paths))
    if len(todo) == 1 or workers == 1:
        for p in todo:
            found[p.name] = cache.features_for(p, fconf)[0]
            if progress:
                progress(len(found), len(paths))
    elif todo:
        done = _run_workers(todo, fconf, cache, min(workers, len(todo)),
                            lambda n: progress(hits + n, len(paths)) if progress else None)
        for p in todo:
            f = cache.get(*keys[p.name])
            if f is None:
                raise InputError(f"{p.name}: features could not be extracted ({done.get(p.name, 'no answer')})",
                                 code="bad_image", details={"photo": p.name})
            found[p.name] = f
    return {p.name: found[p.name] for p in paths}, hits


def _run_workers(todo: list[Path], fconf: dict, cache: FeatureCache, n: int, tick) -> dict[str, str]:
    """Round-robin `todo` over `n` worker processes; {photo: error} for the ones that failed."""
    cmd = [sys.executable, "-m", "slopemap.pipeline.features", str(cache.root), json.dumps(fconf)]
    procs = [subprocess.Popen(cmd, stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True) for _ in range(n)]
    for i, proc in enumerate(procs):
        proc.stdin.write("".join(f"{p}\n" for p in todo[i::n]))
        proc.stdin.close()
    errors: dict[str, str] = {}
    count = [0]
    lock = threading.Lock()

    def read(proc) -> None:
        for msg in json_messages(proc.stdout):
            with lock:
                count[0] += 1
                if "error" in msg:
                    errors[msg.get("photo", "?")] = msg["error"]
                tick(count[0])

    readers = [threading.Thread(target=read, args=(p,), daemon=True) for p in procs]
    for t in readers:
        t.start()
    try:
        for t in readers:
            t.join()
        for p in procs:
            p.wait()
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
    return errors


def write_database(db_path: Path, images_dir: Path, names: list[str], feats: dict[str, Features],
                   reader_options) -> None:
    """A COLMAP database with one shared camera, every photo, and its keypoints and descriptors."""
    import pycolmap

    pycolmap.Database.open(db_path).close()  # import_images wants the file to exist
    pycolmap.import_images(db_path, images_dir, pycolmap.CameraMode.SINGLE, names, reader_options)
    db = pycolmap.Database.open(db_path)
    try:
        for image in db.read_all_images():
            f = feats[image.name]
            db.write_keypoints(image.image_id, f.keypoints.astype(np.float32))
            db.write_descriptors(image.image_id, pycolmap.FeatureDescriptors(
                pycolmap.FeatureExtractorType.SIFT, np.ascontiguousarray(f.descriptors, dtype=np.uint8)))
    finally:
        db.close()


# -- the daemon's worker: photo paths on stdin, one JSON line per photo on stdout -------------------

def main(argv: list[str] | None = None) -> int:
    """``python -m slopemap.pipeline.features CACHE_DIR [PRESET|JSON]``: describe each photo path on stdin.

    Ends at the end of stdin (the daemon closes it when the flight's record is written) or on SIGTERM;
    a photo that cannot be read is reported and skipped: the pipeline reports it properly later.
    """
    argv = sys.argv[1:] if argv is None else argv
    if not 1 <= len(argv) <= 2:
        print("usage: python -m slopemap.pipeline.features CACHE_DIR [PRESET] < photo paths", file=sys.stderr)
        return 2
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(143))
    import pycolmap

    pycolmap.logging.minloglevel = 1  # no INFO line per extractor on the parent's stderr
    cache = FeatureCache(argv[0])
    spec = argv[1] if len(argv) > 1 else "fast"
    # A preset name (the daemon), or the features table itself as JSON (`extract_all`'s workers).
    fconf = json.loads(spec) if spec.lstrip().startswith("{") else get_conf(spec)["features"]
    for line in sys.stdin:
        path = Path(line.strip())
        if not line.strip():
            continue
        t0 = time.perf_counter()
        try:
            f, hit = cache.features_for(path, fconf)
            msg = {"photo": path.name, "features": len(f), "cached": hit,
                   "seconds": round(time.perf_counter() - t0, 3)}
        except (OSError, InputError) as e:
            msg = {"photo": path.name, "error": str(e)}
        print(json.dumps(msg), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
