"""The daemon's feature warmer running the in-flight SfM worker (`pipeline.inflight` true).

A real worker process is fed eight photos of the `tiny` flight through `FeatureWarmer.add`, as the
retriever's `PhotoDownloaded` events would; its preview lines must come back as `FlightPreview`
events on the bus, with the captures and attitude the warmer looked up sent along. Told that every
photo is down (`ImagesComplete`), the worker refines its model, and stopping the flight waits for it.
"""

from __future__ import annotations

import threading
from pathlib import Path

import pytest

from harness.timing import wait_for

pytestmark = [pytest.mark.slow, pytest.mark.timeout(600)]


def test_warmer_runs_the_inflight_worker_and_publishes_previews(processed, tmp_path):
    from slopemap.core import flight_record as fr
    from slopemap.daemon.feature_warmer import FeatureWarmer, worker_command
    from slopemap.daemon.lifecycle import EventBus, FlightPreview, ImagesComplete
    from slopemap.pipeline.inflight import context_from_record

    _, _, rec, _ = processed
    photos = tmp_path / "flights" / "F1" / "photos"
    photos.mkdir(parents=True)
    captures = {photos / p.capture["file"]: p for p in fr.photo_order(fr.read_flight_record(rec).photos)[:8]}
    previews: list[dict] = []
    lock = threading.Lock()

    def on(e):
        if isinstance(e, FlightPreview):
            with lock:
                previews.append(e.preview)

    meta = context_from_record(rec)["metadata"]
    asked: list[str] = []
    warmer = FeatureWarmer(tmp_path / "flights", "fast", bus=EventBus([on]), inflight=True,
                           context_of=lambda fid: asked.append(fid) or meta,
                           capture_of=lambda fid, path: captures[path].capture,
                           attitude=lambda: {"roll_deg": 2.0, "pitch_deg": -1.0, "yaw_deg": 30.0},
                           preview_every=4, preview_min_period_s=0.0)
    assert worker_command(photos.parent / "features", "fast", True)[2] == "slopemap.pipeline.inflight"
    for path, photo in captures.items():  # each photo as the retriever finishes it
        path.write_bytes(photo.data)
        warmer.add("F1", path)
    try:
        wait_for(lambda: any(p["registered"] >= 6 for p in previews), 400,
                 "a preview with the first model from the in-flight worker")
        wait_for(lambda: warmer.status().get("F1", {}).get("described", 0) == 8, 120, "all eight photos described")
        warmer.on_event(ImagesComplete(flight="F1", photos=8, failed=0))
        w = warmer._workers["F1"]
        wait_for(lambda: w.refining, 120, "the worker to start its final refinement")
    finally:
        summary = warmer.stop_flight("F1")
    assert w.refined  # stop_flight waited for it
    import json

    state = json.loads((tmp_path / "flights" / "F1" / "inflight" / "model" / "state.json").read_text())
    assert state["refined"] is True and state["pairs_verified"] > 0 and len(state["registered"]) >= 6
    assert asked == ["F1"]
    assert summary["photos_sent"] == 8 and summary["described"] == 8 and summary["failed"] == 0
    last = max(previews, key=lambda p: p["registered"])
    assert last["schema"] == "slopemap.preview/1" and last["flight"] == "F1" and last["photos_received"] >= 6
    assert (tmp_path / "flights" / "F1" / "inflight" / "model" / "state.json").exists()
    assert len(list((tmp_path / "flights" / "F1" / "features").glob("*/*.npz"))) == 8


def test_a_worker_that_dies_in_its_refinement_is_not_waited_for(tmp_path):
    """The worker said it was refining, then exited without a "refined" line (killed, crashed): stopping
    its flight must not wait out `final_wait_s` for a line that will never come."""
    import subprocess
    import sys

    from slopemap.daemon.feature_warmer import FeatureWarmer, _Worker
    from slopemap.daemon.lifecycle import EventBus

    warmer = FeatureWarmer(tmp_path / "flights", "fast", bus=EventBus([]), inflight=True, final_wait_s=300.0)
    # The worker exits once the test tells it to (a line on stdin), after stop_flight has begun to wait.
    proc = subprocess.Popen([sys.executable, "-c", "import sys; print('{\"refining\": true}', flush=True); "
                             "sys.stdin.readline()"], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    w = _Worker("F9", proc, None)
    warmer._workers["F9"] = w
    wait_for(lambda: w.refining, 30, "the refining line")

    waiting = threading.Event()
    settled_wait = w.settled.wait
    w.settled.wait = lambda timeout=None: (waiting.set(), settled_wait(timeout))[1]
    done = threading.Event()
    threading.Thread(target=lambda: (warmer.stop_flight("F9"), done.set()), daemon=True).start()
    wait_for(waiting, 30, "stop_flight to wait on the refinement")
    proc.stdin.write("exit\n")
    proc.stdin.flush()
    wait_for(done, 30, "stop_flight to return once the worker is gone")
    assert not w.refined
