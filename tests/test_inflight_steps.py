"""The in-flight worker's features child (`inflight_steps.Describer`) and step clock, with a real
features worker process: a photo sent is in the cache when `wait` returns; a dead child never
leaves the worker waiting (it then describes the photo itself)."""

from __future__ import annotations

import threading

import numpy as np
import pytest

pytestmark = [pytest.mark.timeout(120)]


def _photo(path):
    import cv2

    rng = np.random.default_rng(1)
    img = cv2.GaussianBlur(rng.integers(0, 255, (300, 400), dtype=np.uint8), (5, 5), 0)
    cv2.imwrite(str(path), img)
    return path


def test_child_describes_ahead_into_the_cache(tmp_path):
    from slopemap.pipeline.confs import get_conf
    from slopemap.pipeline.features import FeatureCache
    from slopemap.pipeline.inflight_steps import Describer

    photo = _photo(tmp_path / "IMG_0001.JPG")
    d = Describer(tmp_path / "features", "fast")
    try:
        d.send(photo)
        done = threading.Event()
        threading.Thread(target=lambda: (d.wait(photo.name), done.set()), daemon=True).start()
        assert done.wait(60), "the child never answered for the photo"
        _, hit = FeatureCache(tmp_path / "features").features_for(photo, get_conf("fast")["features"])
        assert hit, "the child's features are not in the cache"
    finally:
        d.close()
    assert d.proc.returncode == 0


def test_a_dead_child_never_blocks_the_worker(tmp_path):
    from slopemap.pipeline.inflight_steps import Describer

    d = Describer(tmp_path / "features", "fast")
    d.proc.kill()
    d.proc.wait()
    done = threading.Event()
    threading.Thread(target=lambda: (d.wait("IMG_0009.JPG"), done.set()), daemon=True).start()
    assert done.wait(20), "wait() blocked on a dead child"
    d.send(tmp_path / "IMG_0009.JPG")  # no error: the photo is simply described by the worker
    assert not d.alive
    d.close()


def test_clock_sums_steps():
    from slopemap.pipeline.inflight_steps import Clock

    c = Clock()
    for _ in range(3):
        with c("grow"):
            sum(range(10000))
    r = c.report()
    assert r["grow"]["calls"] == 3 and r["grow"]["wall_s"] >= 0 and set(r) == {"grow"}


def test_growth_is_put_off_while_photos_wait_but_never_the_first_model(tmp_path):
    """Behind (photos waiting on stdin) the worker grows every `map_every_busy` photos, not
    `map_every`; the first model is made at `map_every` regardless, or a worker that is behind from
    the start would have no model (and no preview) during the whole flight."""
    from slopemap.pipeline.confs import get_conf
    from slopemap.pipeline.inflight import Worker

    w = Worker(tmp_path, get_conf("fast"), {"inflight": {"map_every": 6, "map_every_busy": 18}})
    w.images = [object()] * 8
    w.since_map, w.backlog = 6, (lambda: 3)
    assert w._grow_now(), "the first model was put off because photos were waiting"
    w.rec = object()
    assert not w._grow_now()
    w.backlog = lambda: 0
    assert w._grow_now()
    w.backlog, w.since_map = (lambda: 3), 18
    assert w._grow_now()
