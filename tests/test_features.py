"""Feature extraction and its cache (pipeline/features.py), and the daemon's worker that fills it."""

from __future__ import annotations

import json
import subprocess
import sys

import cv2
import numpy as np
import pytest

from slopemap.daemon.lifecycle import EventBus
from slopemap.pipeline.confs import get_conf
from slopemap.pipeline.features import (FeatureCache, Features, describe, extract_file, file_digest,
                                        settings_key)

from harness.timing import deadline, wait_for


def _texture(h: int = 480, w: int = 640, seed: int = 3) -> np.ndarray:
    """Blobs and edges at several scales: plenty of SIFT features, deterministic."""
    rng = np.random.default_rng(seed)
    img = np.zeros((h, w), np.float32)
    for scale in (4, 9, 23):
        noise = rng.random((h // scale + 2, w // scale + 2)).astype(np.float32)
        img += cv2.resize(noise, (w, h), interpolation=cv2.INTER_CUBIC)
    img = (img - img.min()) / (img.max() - img.min())
    return (img * 255).astype(np.uint8)


@pytest.fixture()
def fconf():
    c = get_conf("fast")["features"]
    c.update(max_num_features=1024, first_octave=0)
    return c


def test_keypoints_come_back_in_full_size_pixels(fconf):
    small = _texture()
    big = cv2.resize(small, (small.shape[1] * 2, small.shape[0] * 2), interpolation=cv2.INTER_CUBIC)
    fconf["max_image_size"] = small.shape[1]
    f_big = describe(big, fconf)      # described after resizing back to 640 × 480
    fconf["max_image_size"] = 0
    f_small = describe(small, fconf)
    assert (f_big.width, f_big.height) == (1280, 960)
    assert len(f_big) > 200 and f_big.descriptors.dtype == np.uint8 and f_big.descriptors.shape[1] == 128
    # Every keypoint of the resized run sits at twice a keypoint of the small image.
    d = np.linalg.norm(f_big.keypoints[:, None, :2] / 2.0 - f_small.keypoints[None, :, :2], axis=2).min(axis=1)
    assert np.median(d) < 0.5
    assert f_big.keypoints[:, 0].max() > small.shape[1]  # not left in resized coordinates


def test_cache_round_trip_and_damaged_entries(tmp_path, fconf):
    path = tmp_path / "a.png"
    cv2.imwrite(str(path), _texture())
    cache = FeatureCache(tmp_path / "cache")
    f1, hit1 = cache.features_for(path, fconf)
    f2, hit2 = cache.features_for(path, fconf)
    assert (hit1, hit2) == (False, True)
    assert np.array_equal(f1.keypoints, f2.keypoints) and np.array_equal(f1.descriptors, f2.descriptors)
    key = settings_key(fconf, 640, 480)
    entry = tmp_path / "cache" / key / f"{file_digest(path)}.npz"
    assert entry.exists() and not list(entry.parent.glob("*.tmp*"))
    # Other settings: another entry, never the old one.
    other = dict(fconf, max_num_features=512)
    assert settings_key(other, 640, 480) != key
    assert cache.get(file_digest(path), settings_key(other, 640, 480)) is None
    # A truncated entry is extracted again, not trusted.
    entry.write_bytes(entry.read_bytes()[:100])
    f3, hit3 = cache.features_for(path, fconf)
    assert not hit3 and len(f3) == len(f1)


def test_auto_octave_follows_the_described_size():
    c = get_conf("fast")["features"]
    c["max_image_size"] = 1600
    assert settings_key(c, 800, 600) != settings_key(c, 4000, 3000)  # -1 below 1000 px, 0 above


def test_unreadable_photo_names_the_file(tmp_path, fconf):
    bad = tmp_path / "IMG_9.JPG"
    bad.write_bytes(b"\xff\xd8\xff\xe0 not really")
    with pytest.raises(Exception, match="IMG_9.JPG"):
        extract_file(bad, fconf)


def test_worker_reads_paths_on_stdin_and_fills_the_cache(tmp_path):
    photos = []
    for i in range(3):
        p = tmp_path / f"p{i}.png"
        cv2.imwrite(str(p), _texture(seed=i))
        photos.append(p)
    bad = tmp_path / "broken.jpg"
    bad.write_bytes(b"\xff\xd8 truncated")
    cache = tmp_path / "cache"
    lines = "".join(f"{p}\n" for p in (photos[0], bad, photos[1], photos[2], photos[0]))
    r = subprocess.run([sys.executable, "-m", "slopemap.pipeline.features", str(cache), "fast"], input=lines,
                       capture_output=True, text=True, timeout=deadline(120))
    assert r.returncode == 0, r.stderr
    out = [json.loads(line) for line in r.stdout.splitlines()]
    assert [o["photo"] for o in out] == ["p0.png", "broken.jpg", "p1.png", "p2.png", "p0.png"]
    assert "broken.jpg" in out[1]["error"]
    assert [o.get("cached") for o in out] == [False, None, False, False, True]
    assert all(o["features"] > 100 for o in out if "features" in o)
    assert len(list(cache.glob("*/*.npz"))) == 3


def test_features_dataclass_len():
    f = Features(np.zeros((5, 4), np.float32), np.zeros((5, 128), np.uint8), 10, 10)
    assert len(f) == 5


def _wait_described(warmer, flight: str, n: int, timeout: float = 60.0) -> None:
    """The worker runs at the lowest priority (nice 10, idle I/O) by design: on a busy machine it
    is the last to get a core, so its bound is the one to scale most generously."""
    wait_for(lambda: warmer.status().get(flight, {}).get("described", 0) >= n, timeout,
             f"the feature worker to describe {n} photos of flight {flight}")


def test_feature_warmer_describes_photos_as_they_arrive(tmp_path):
    from slopemap.daemon.feature_warmer import FeatureWarmer

    events = []
    warmer = FeatureWarmer(tmp_path / "flights", "fast", bus=EventBus([lambda e: events.append((e.name, e.fields()))]))
    photos = tmp_path / "flights" / "F1" / "photos"
    photos.mkdir(parents=True)
    for i in range(3):
        p = photos / f"IMG_{i}.png"
        cv2.imwrite(str(p), _texture(seed=10 + i))
        warmer.add("F1", p)
    cache = tmp_path / "flights" / "F1" / "features"
    _wait_described(warmer, "F1", 3)
    assert len(list(cache.glob("*/*.npz"))) == 3
    summary = warmer.stop_flight("F1")
    assert summary["photos_sent"] == 3 and summary["described"] == 3 and summary["failed"] == 0
    assert ("features.prepared", summary) in events
    # After the hand-over to the pipeline nothing more goes to a worker for that flight.
    warmer.add("F1", photos / "IMG_0.png")
    assert warmer.status() == {}


def test_feature_warmer_reports_a_dead_worker_once(tmp_path):
    from slopemap.daemon.feature_warmer import FeatureWarmer

    events = []
    warmer = FeatureWarmer(tmp_path / "flights", "fast", bus=EventBus([lambda e: events.append(e.name)]))
    p = tmp_path / "a.png"
    cv2.imwrite(str(p), _texture())
    warmer.add("F2", p)
    warmer._workers["F2"].proc.kill()
    warmer._workers["F2"].proc.wait()
    warmer.add("F2", p)
    warmer.add("F2", p)
    assert events.count("features.worker_died") == 1
    warmer.stop()


def test_feature_warmer_picks_up_photos_downloaded_before_it_started(tmp_path):
    """A daemon restarted mid-flight: the photos already on disk are described too (partial ones not)."""
    from slopemap.daemon.feature_warmer import FeatureWarmer

    warmer = FeatureWarmer(tmp_path / "flights", "fast", bus=EventBus())
    photos = tmp_path / "flights" / "F3" / "photos"
    photos.mkdir(parents=True)
    for i in range(3):
        cv2.imwrite(str(photos / f"IMG_{i}.png"), _texture(seed=20 + i))
    (photos / "IMG_3.png.part").write_bytes(b"half a photo")
    warmer.add("F3", photos / "IMG_2.png")
    _wait_described(warmer, "F3", 3)
    summary = warmer.stop_flight("F3")
    assert summary["photos_sent"] == 3 and summary["described"] == 3 and summary["failed"] == 0
