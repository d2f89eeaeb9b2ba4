"""SfM during the flight (`python -m slopemap.pipeline.inflight`) and the pipeline resuming it.

One real worker subprocess is fed the `tiny` flight's photos as the daemon would (a context line,
then a photo line with its capture per photo, an attitude line); its stdout protocol, its on-disk
state and the map the pipeline then makes from it are checked against the batch run of the same
record (the session's `processed` fixture).
"""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

pytestmark = [pytest.mark.slow, pytest.mark.timeout(900)]

PREVIEW_FIELDS = {"schema", "flight", "t_ns", "photos_received", "photos_described", "photos_matched", "registered",
                  "points", "markers_seen", "scale", "slope", "cloud", "cpu_s", "behind"}


def _photo_lines(record: Path, photos_dir: Path) -> list[str]:
    from slopemap.core import flight_record as fr

    lines = []
    for p in fr.photo_order(fr.read_flight_record(record).photos):
        dest = photos_dir / p.capture["file"]
        dest.write_bytes(p.data)
        lines.append(json.dumps({"photo": str(dest), "capture": p.capture}))
    return lines


@pytest.fixture(scope="module")
def inflight_run(processed, tiny, tmp_path_factory):
    """(flight folder after the worker, its stdout messages): the worker as a real subprocess."""
    from slopemap.pipeline.inflight import context_from_record

    _, _, rec, _ = processed
    site, d = tiny
    m = json.loads((d / "truth.json").read_text())["machine"]
    fd = tmp_path_factory.mktemp("inflight-flight")
    (fd / "photos").mkdir()
    shutil.copy(rec, fd / "flight.mcap")
    ctx = context_from_record(rec, preview_every=4, preview_min_period_s=0.0)
    att = json.dumps({"attitude": {"roll_deg": m["roll_deg"], "pitch_deg": m["pitch_deg"], "yaw_deg": m["yaw_deg"]}})
    lines = [json.dumps({"context": ctx}), att] + _photo_lines(rec, fd / "photos")
    proc = subprocess.run([sys.executable, "-m", "slopemap.pipeline.inflight", str(fd), "fast"],
                          input="\n".join(lines) + "\n", capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-2000:]
    return fd, [json.loads(line) for line in proc.stdout.splitlines() if line.strip()]


def _centres(rec) -> dict[str, np.ndarray]:
    return {rec.image(i).name: np.asarray(rec.image(i).projection_center()) for i in rec.reg_image_ids()}


def test_worker_protocol_previews_and_scale(inflight_run, processed):
    import pycolmap

    fd, msgs = inflight_run
    photos = [m for m in msgs if "photo" in m]
    assert len(photos) == 16 and all(m["features"] > 100 and "seconds" in m for m in photos)
    previews = [m["preview"] for m in msgs if "preview" in m]
    assert len(previews) >= 3, msgs
    for p in previews:
        assert PREVIEW_FIELDS <= set(p), set(p) ^ PREVIEW_FIELDS
        assert p["schema"] == "slopemap.preview/1" and len(p["cloud"]["points"]) <= 2000
    last = previews[-1]
    assert last["registered"] == 16 and last["behind"] == 0 and last["markers_seen"] == 4
    assert last["scale"] is not None and last["slope"] is not None and last["cloud"]["frame"] == "world"
    # The preview's scale puts the in-flight model in metres: camera baselines agree with the batch map's.
    state = json.loads((fd / "inflight" / "state.json").read_text())
    assert len(state["registered"]) == 16
    c_in = _centres(pycolmap.Reconstruction(str(fd / "inflight" / "model")))
    _, out, _, _ = processed
    c_b = _centres(pycolmap.Reconstruction(str(out / "model")))
    a, b = "IMG_0001.JPG", "IMG_0016.JPG"
    d_in = last["scale"]["metres_per_unit"] * np.linalg.norm(c_in[a] - c_in[b])
    d_b = np.linalg.norm(c_b[a] - c_b[b])
    assert abs(d_in / d_b - 1.0) < 0.01, (d_in, d_b)


def test_preview_counts_the_photos_sent_not_those_taken(inflight_run):
    """`photos_received` is what has arrived on stdin: the fixture sends all 16 photos at once, so
    the first preview (after 4 photos taken) already says 16, and `behind` is received − registered."""
    _, msgs = inflight_run
    previews = [m["preview"] for m in msgs if "preview" in m]
    first = previews[0]
    assert first["photos_received"] == 16 and first["photos_matched"] < 16, first
    for p in previews:
        assert p["photos_received"] == 16 and p["behind"] == 16 - p["registered"], p


def _process(fd: Path, inflight_src: Path | None, dest: Path):
    from slopemap.pipeline.process import process_record

    (dest / "photos").mkdir(parents=True)
    if inflight_src is not None:
        shutil.copytree(inflight_src / "inflight", dest / "inflight")
        shutil.copytree(inflight_src / "features", dest / "features")
    return process_record(fd / "flight.mcap", dest, "fast")


def test_resumed_map_matches_the_batch_map(inflight_run, processed, tiny, tmp_path):
    from slopemap.pipeline.evaluate import evaluate

    fd, _ = inflight_run
    site, d = tiny
    batch_report, batch_out, _, _ = processed
    report = _process(fd, fd, tmp_path / "out")
    assert report.ok, report.failure
    sfm = report.data["sfm"]
    assert sfm["inflight"]["used"] is True, sfm["inflight"]
    assert sfm["inflight"]["registered_in_flight"] == 16
    assert sfm["registered"] == batch_report.data["sfm"]["registered"] == 16
    assert sfm["pairs"] == batch_report.data["sfm"]["pairs"]
    ev, ev_b = evaluate(tmp_path / "out", d / "truth.json", write=False), evaluate(batch_out, d / "truth.json",
                                                                                   write=False)
    for g, gb in zip(ev["gauges"], ev_b["gauges"]):
        assert abs(g["error_pct"]) < 1.5 and abs(g["error_pct"] - gb["error_pct"]) < 0.5, (g, gb)
    assert abs(ev["region_slope"]["error_deg"]) < 0.3
    assert abs(ev["region_slope"]["estimated_deg"] - ev_b["region_slope"]["estimated_deg"]) < 0.15
    # The database holds exactly the batch path's pairs that verified: nothing matched twice, none extra.
    from slopemap.pipeline.inflight_sfm import InflightDb

    verified, raw = InflightDb(tmp_path / "out" / "work" / "sfm" / "database.db", Path("."), None).pairs()
    listed = {tuple(line.split()) for line in (tmp_path / "out" / "work" / "sfm" / "pairs.txt").read_text().splitlines()}
    assert verified == raw and verified <= listed and len(verified) >= len(listed) - 5


def _flight_input(processed, tmp_path):
    from slopemap.pipeline.source import read_flight_record

    _, _, rec, _ = processed
    return read_flight_record(rec, tmp_path / "work")


def test_mismatched_or_damaged_state_falls_back_to_batch(inflight_run, processed, tmp_path):
    from slopemap.pipeline.confs import get_conf
    from slopemap.pipeline.reconstruct import find_inflight
    from slopemap.pipeline.inflight_sfm import Resume

    fd, _ = inflight_run
    flight = _flight_input(processed, tmp_path)
    conf = get_conf("fast")
    work = tmp_path / "copy"
    shutil.copytree(fd / "inflight", work / "inflight")
    assert isinstance(find_inflight(conf, flight, work / "inflight"), Resume)
    # Other settings: the key differs.
    assert "key mismatch" in find_inflight(get_conf("fast", {"matching": {"max_ratio": 0.7}}), flight,
                                           work / "inflight")
    # A damaged model.
    (work / "inflight" / "model" / "images.bin").write_bytes(b"\0" * 10)
    assert "unreadable" in find_inflight(conf, flight, work / "inflight")
    # No state at all.
    assert "no in-flight state" in find_inflight(conf, flight, tmp_path / "nothing")
    # End to end: a state with another key is not used and the batch map is made.
    bad = tmp_path / "bad"
    shutil.copytree(fd / "inflight", bad / "inflight")
    st = json.loads((bad / "inflight" / "model" / "state.json").read_text())
    (bad / "inflight" / "model" / "state.json").write_text(json.dumps({**st, "key": "0" * 16}))
    shutil.copytree(bad / "inflight", tmp_path / "out2" / "inflight")
    from slopemap.pipeline.process import process_record

    report = process_record(fd / "flight.mcap", tmp_path / "out2", "fast")
    assert report.ok and report.data["sfm"]["inflight"]["used"] is False
    assert "key mismatch" in report.data["sfm"]["inflight"]["reason"]
    assert report.data["sfm"]["registered"] == 16


def test_matching_skips_pairs_already_matched(tiny, tmp_path):
    """`InflightDb.match` with pairs the database has: nothing matched again, the database still valid."""
    import pycolmap
    from slopemap.pipeline.confs import get_conf
    from slopemap.pipeline.features import FeatureCache
    from slopemap.pipeline.inflight_sfm import InflightDb
    from slopemap.pipeline.source import default_camera

    site, d = tiny
    conf = get_conf("fast")
    names = ["IMG_0001.JPG", "IMG_0002.JPG", "IMG_0003.JPG"]
    cache = FeatureCache(tmp_path / "features")
    feats = {n: cache.features_for(d / "photos" / n, conf["features"])[0] for n in names}
    f0 = feats[names[0]]
    db = InflightDb(tmp_path / "database.db", d / "photos", default_camera(f0.width, f0.height, "OPENCV"))
    db.add(names[:2], feats)
    assert db.match([(names[0], names[1])], conf, 2) == 1
    db.add(names, feats)  # the first two again: not added twice
    assert db.names() == {n: i + 1 for i, n in enumerate(names)}
    pairs = [(names[0], names[1]), (names[0], names[2]), (names[1], names[2])]
    assert db.match(pairs, conf, 2) == 2
    assert db.match(pairs, conf, 2) == 0
    # A fresh handle (the pipeline after the landing) sees the verified pairs and skips them too.
    again = InflightDb(tmp_path / "database.db", d / "photos", db.camera)
    assert again.match(pairs, conf, 2) == 0
    verified, raw = again.pairs()
    assert verified == raw == set(pairs)
    handle = pycolmap.Database.open(tmp_path / "database.db")
    try:
        assert handle.num_images() == 3 and handle.num_cameras() == 1 and handle.num_verified_image_pairs() == 3
    finally:
        handle.close()


def test_worker_stopped_part_way_the_pipeline_adds_the_rest(inflight_run, processed, tiny, tmp_path):
    """The daemon stops the worker when processing starts, often before it caught up: the pipeline adds
    the photos the in-flight database lacks, matches only the missing pairs and registers the rest."""
    from slopemap.pipeline.confs import get_conf
    from slopemap.pipeline.evaluate import evaluate
    from slopemap.pipeline.inflight import Worker, context_from_record
    from slopemap.pipeline.process import process_record

    fd, _ = inflight_run
    site, d = tiny
    _, batch_out, rec, _ = processed
    out = tmp_path / "flight"
    shutil.copytree(fd / "features", out / "features")  # described in flight already: only mapping here
    (out / "photos").mkdir()
    worker = Worker(out, get_conf("fast"), context_from_record(rec), emit=lambda msg: None)
    for line in _photo_lines(rec, out / "photos")[:10]:
        msg = json.loads(line)
        worker.photo(Path(msg["photo"]), msg["capture"])
    worker.finish()
    assert len(json.loads((out / "inflight" / "state.json").read_text())["registered"]) >= 6
    report = process_record(rec, out, "fast")
    assert report.ok, report.failure
    sfm = report.data["sfm"]
    assert sfm["inflight"]["used"] is True and sfm["inflight"]["added_after_landing"] == 6, sfm["inflight"]
    assert sfm["inflight"]["pairs_matched_after_landing"] > 0
    assert sfm["registered"] == 16 and sfm["features"]["from_cache"] == 16
    ev, ev_b = evaluate(out, d / "truth.json", write=False), evaluate(batch_out, d / "truth.json", write=False)
    for g, gb in zip(ev["gauges"], ev_b["gauges"]):
        assert abs(g["error_pct"] - gb["error_pct"]) < 0.5, (g, gb)
    assert abs(ev["region_slope"]["estimated_deg"] - ev_b["region_slope"]["estimated_deg"]) < 0.15


def test_reprocess_child_runs_the_batch_path(inflight_run, processed, tmp_path):
    """A reprocess (the child's ``batch`` argument) ignores the in-flight state: the batch path is the reference."""
    from slopemap.daemon.jobs import child_command

    fd, _ = inflight_run
    out = tmp_path / "out"
    (out / "photos").mkdir(parents=True)
    shutil.copytree(fd / "inflight", out / "inflight")
    shutil.copytree(fd / "features", out / "features")
    cmd = child_command(fd / "flight.mcap", out, "fast", batch=True)
    assert cmd[-1] == "batch"
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-2000:]
    sfm = json.loads((out / "report.json").read_text())["sfm"]
    assert sfm["inflight"]["used"] is False and "not asked" in sfm["inflight"]["reason"], sfm["inflight"]
    assert sfm["registered"] == 16
    assert child_command(fd / "flight.mcap", out, "fast")[-1] == "fast"


def test_all_registered_in_flight_the_pipeline_triangulates_and_adjusts(processed, tiny, tmp_path):
    """Every photo registered in flight, many pairs put off to after the landing: COLMAP continuing the
    model registers nothing, so it triangulates none of those matches and skips its final global BA.
    The pipeline does both (`reconstruct.refine_resumed`): more points than the in-flight model, the
    camera refined only as the batch path would, and the map within the batch map's noise."""
    import pycolmap
    from slopemap.pipeline.confs import get_conf
    from slopemap.pipeline.evaluate import evaluate
    from slopemap.pipeline.inflight import Worker, context_from_record
    from slopemap.pipeline.process import process_record

    site, d = tiny
    batch_report, batch_out, rec, _ = processed
    out = tmp_path / "flight"
    (out / "photos").mkdir(parents=True)
    ctx = context_from_record(rec, inflight={"match_rank": 2, "match_after": 100})
    worker = Worker(out, get_conf("fast"), ctx, emit=lambda msg: None)
    for line in _photo_lines(rec, out / "photos"):
        msg = json.loads(line)
        worker.photo(Path(msg["photo"]), msg["capture"])
    worker.finish()
    assert len(json.loads((out / "inflight" / "state.json").read_text())["registered"]) == 16
    assert len(worker.pending) > 0, "no pair was left to after the landing"
    in_flight = pycolmap.Reconstruction(str(out / "inflight" / "model"))
    report = process_record(rec, out, "fast")
    assert report.ok, report.failure
    sfm = report.data["sfm"]
    inf = sfm["inflight"]
    assert inf["used"] is True and inf["added_after_landing"] == 0 and inf["pairs_matched_after_landing"] > 0, inf
    assert inf["final_ba"] is True and inf["refinement"]["by"] == "slopemap", inf
    assert inf["refinement"]["points_after"] > inf["refinement"]["points_before"], inf
    assert sfm["registered"] == 16 and sfm["points"] > in_flight.num_points3D()
    final = pycolmap.Reconstruction(str(out / "work" / "sfm" / "model"))
    f_in, f_out = (next(iter(r.cameras.values())).mean_focal_length() for r in (in_flight, final))
    if sfm["camera"]["focal_fixed"]:
        assert f_out == pytest.approx(f_in, rel=1e-9), (f_in, f_out)
    # The global BA moved the in-flight poses (it ran), the map agrees with the batch one.
    moved = max(np.linalg.norm(_centres(final)[n] - c) for n, c in _centres(in_flight).items())
    assert moved > 0.0
    ev, ev_b = evaluate(out, d / "truth.json", write=False), evaluate(batch_out, d / "truth.json", write=False)
    for g, gb in zip(ev["gauges"], ev_b["gauges"]):
        assert abs(g["error_pct"]) < 1.5 and abs(g["error_pct"] - gb["error_pct"]) < 0.5, (g, gb)
    assert abs(ev["region_slope"]["error_deg"]) < 0.3
    assert abs(ev["region_slope"]["estimated_deg"] - ev_b["region_slope"]["estimated_deg"]) < 0.15


def test_extend_model_registers_the_rest_photo_by_photo(processed, tmp_path):
    """`extend_model` grows a model of the first 8 tiny photos to all 16 from the same database, with a
    global refinement each time the model grows by the ratio, and leaves a model as good as the batch one."""
    import pycolmap

    from slopemap.pipeline.confs import get_conf
    from slopemap.pipeline.reconstruct import extend_model, mapper_options

    _, out, _, _ = processed
    db = tmp_path / "database.db"
    shutil.copy(out / "work" / "sfm" / "database.db", db)
    handle = pycolmap.Database.open(db)
    names = sorted(im.name for im in handle.read_all_images())
    handle.close()
    opts = mapper_options(get_conf("fast"), False, 2)
    opts.extract_colors = False
    opts.image_names = names[:8]
    (tmp_path / "m").mkdir()
    recs = pycolmap.incremental_mapping(db, out / "work" / "images", tmp_path / "m", options=opts)
    rec = max(recs.values(), key=lambda r: r.num_reg_images())
    start = rec.num_reg_images()
    assert start <= 8
    opts.image_names = []
    grown = extend_model(rec, db, opts, global_ratio=1.5, last_global=start)
    assert grown["added"] == 16 - start and rec.num_reg_images() == 16
    assert grown["global_refinements"] >= 1 and grown["last_global"] > start
    assert rec.compute_mean_reprojection_error() < 1.0
    batch = pycolmap.Reconstruction(str(out / "work" / "sfm" / "model"))
    assert rec.num_points3D() > 0.8 * batch.num_points3D()
    assert extend_model(rec, db, opts)["added"] == 0  # nothing left: a no-op


def test_a_worker_told_every_photo_is_down_refines_and_the_pipeline_keeps_its_model(processed, tiny, tmp_path):
    """`Worker.complete` (the daemon's `ImagesComplete`): pairs outside the final list dropped, the final
    refinement run on the worker's own database, the state marked ``refined``; the pipeline, finding
    nothing to add or match, keeps that model (colours aside) and the map agrees with the batch one."""
    import pycolmap
    from slopemap.pipeline.confs import get_conf
    from slopemap.pipeline.evaluate import evaluate
    from slopemap.pipeline.inflight import Worker, context_from_record
    from slopemap.pipeline.process import process_record

    site, d = tiny
    batch_report, batch_out, rec, _ = processed
    out = tmp_path / "flight"
    (out / "photos").mkdir(parents=True)
    msgs: list[dict] = []
    # Every pair matched as soon as both photos are in: some are later pushed out of the final list.
    worker = Worker(out, get_conf("fast"), context_from_record(rec, inflight={"match_rank": 0}), emit=msgs.append)
    for line in _photo_lines(rec, out / "photos"):
        msg = json.loads(line)
        worker.photo(Path(msg["photo"]), msg["capture"])
    verified, _ = worker.db.pairs()
    worker.complete()
    assert worker.pending == [] and {"refining": True} in msgs and any("refined" in m for m in msgs)
    state = json.loads((out / "inflight" / "model" / "state.json").read_text())
    assert state["refined"] is True and len(state["registered"]) == 16
    refined = pycolmap.Reconstruction(str(out / "inflight" / "model"))
    report = process_record(rec, out, "fast")
    assert report.ok, report.failure
    inf = report.data["sfm"]["inflight"]
    assert inf["used"] is True and inf["pairs_matched_after_landing"] == 0, inf
    assert inf["refinement"]["by"] == "inflight worker", inf
    listed = {tuple(line.split()) for line in (out / "work" / "sfm" / "pairs.txt").read_text().splitlines()}
    assert state["pairs_verified"] <= len(listed) < len(verified)  # those outside the final list were dropped
    final = pycolmap.Reconstruction(str(out / "work" / "sfm" / "model"))
    assert final.num_points3D() == refined.num_points3D()
    ev, ev_b = evaluate(out, d / "truth.json", write=False), evaluate(batch_out, d / "truth.json", write=False)
    for g, gb in zip(ev["gauges"], ev_b["gauges"]):
        assert abs(g["error_pct"]) < 1.5 and abs(g["error_pct"] - gb["error_pct"]) < 0.5, (g, gb)
    assert abs(ev["region_slope"]["estimated_deg"] - ev_b["region_slope"]["estimated_deg"]) < 0.15


def test_the_workers_refinement_is_kept_only_for_the_database_it_covered():
    from types import SimpleNamespace

    from slopemap.pipeline.reconstruct import inflight_finished

    state = {"refined": True, "pairs_verified": 40}
    feats = {"photos": 16, "from_inflight": 16}
    matching = {"matched_in_flight": 40, "matched_after_landing": 0, "dropped_not_in_list": 0}
    assert inflight_finished(SimpleNamespace(state=state), feats, matching)
    assert not inflight_finished(SimpleNamespace(state={**state, "refined": False}), feats, matching)
    assert not inflight_finished(SimpleNamespace(state={"pairs_verified": 40}), feats, matching)
    assert not inflight_finished(SimpleNamespace(state=state), {**feats, "from_inflight": 15}, matching)  # a photo added
    for k, v in (("matched_after_landing", 2), ("dropped_not_in_list", 1), ("matched_in_flight", 39)):
        assert not inflight_finished(SimpleNamespace(state=state), feats, {**matching, k: v}), k
