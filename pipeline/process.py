"""The whole pipeline: `process(flight_input, out_dir, conf)` composes the stages.

    sfm → markers → correct → terrain → products

Each stage is a module with a `run` returning a typed result (`reconstruct`, `markers`, `correction`,
`terrain_stage`, `products`); `stages.StageRunner` times them, reports progress and skips the cached
ones; `report.PipelineReport` is assembled from their results. Every failure ends up in
``report.json`` as ``status: "failed"`` with ``failure.code`` and ``failure.reason`` (and
``report.html`` says the same): never a crash and never a map that looks fine but is wrong.

Output folder::

    DIR/report.json, DIR/report.html      what was done, how well, and why not
    DIR/model/                            corrected COLMAP model in {W} (pycolmap.Reconstruction(DIR/model))
    DIR/cloud.ply                         coloured points in {W}, binary PLY
    DIR/dem.tif, DIR/slope.tif (+ .json)  rasters, GeoTIFF when georeferenced
    DIR/dem.npz                           the DEM for `slopemap measure`
    DIR/map.png, DIR/slope.png, DIR/traversability.png
    DIR/features/                         the flight's feature cache (the daemon fills it during the flight)
    DIR/work/                             cached stage outputs and their records (SfM, marker detections)
"""

from __future__ import annotations

import contextlib
import logging
import time
import traceback
from pathlib import Path

import pycolmap

from . import correction, markers, products, reconstruct, terrain_stage
from .confs import get_conf
from .errors import PipelineError
from .report import PipelineReport, Report, write_report
from .source import FlightInput, read_flight_record
from .stages import Progress, StageRunner

log = logging.getLogger(__name__)

__all__ = ["Report", "process", "process_record"]


def process(flight: FlightInput, out_dir, conf: dict | str | None = None, progress: Progress | None = None) -> Report:
    """Run every stage; always writes ``report.json`` and ``report.html`` and returns the report."""
    conf = _conf(conf)
    out = Path(out_dir)
    (out / "work").mkdir(parents=True, exist_ok=True)
    t_start = time.perf_counter()
    stages = StageRunner(progress)
    report = PipelineReport.started(flight, conf)
    pictures: dict[str, bytes] = {}
    with _quiet_colmap():
        try:
            pictures = _run_stages(conf, flight, out, stages, report)
            report.status = "ok"
        except PipelineError as e:
            report.status, report.failure = "failed", e.to_json_dict()
            log.warning("pipeline failed: %s: %s", e.code, e.reason)
        except Exception as e:  # noqa: BLE001 - a job fails with a reason, it never takes the caller down
            report.status = "failed"
            report.failure = {"code": "internal_error", "reason": f"{type(e).__name__}: {e}",
                              "details": {"traceback": traceback.format_exc(limit=8)}}
            log.exception("pipeline crashed")
    report.finish(stages, time.perf_counter() - t_start)
    write_report(out, report, pictures)
    stages.say("done", 1.0, report.status)
    return report


def _run_stages(conf: dict, flight: FlightInput, out: Path, stages: StageRunner, report: PipelineReport
                ) -> dict[str, bytes]:
    """The stages in order, each result added to `report` as soon as it exists; the pictures made."""
    # The daemon fills out/features while the UAV is still flying (pipeline/features.py).
    sfm = reconstruct.run(conf, flight, out / "work", stages, feature_cache=out / "features")
    report.add_sfm(sfm)
    rec = sfm.load()
    mk = markers.run(conf, rec, flight.layout, flight.images_dir, out / "work", stages, stages.stamp("sfm.mapping"))
    report.add_markers(mk)
    mk.require_seen()
    cor = correction.run(conf, flight, rec, mk, out, stages)
    report.add_correction(cor)
    climb = flight.climb_limit_deg if flight.climb_limit_deg is not None else conf["terrain"]["climb_limit_deg"]
    ground = terrain_stage.run(conf, cor.rec, cor.M, flight.layout, climb, stages)
    report.add_terrain(ground)
    quads = cor.marker_quads_w(mk.triangulation.corners_o, flight.layout)
    made = products.run(conf, flight, cor.rec, ground, quads, out, stages)
    report.add_products(made)
    return made.pictures


def process_record(record, out_dir, conf: dict | str | None = None, progress: Progress | None = None,
                   **read_kwargs) -> Report:
    """`read_flight_record` + `process`, with input failures (no IMU, machine moving...) in the report too."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    try:
        conf = _conf(conf)
        read_kwargs.setdefault("camera_model", conf["camera"]["model"])
        read_kwargs.setdefault("max_pixels", conf["input"]["max_pixels"])
        flight = read_flight_record(record, out / "work", **read_kwargs)
    except PipelineError as e:
        report = PipelineReport.failed_input(e.to_json_dict(), input={"record": str(record)}, timings_s={})
        write_report(out, report, {})
        return report
    return process(flight, out, conf, progress)


def _conf(conf: dict | str | None) -> dict:
    return get_conf(conf or "fast") if conf is None or isinstance(conf, str) else conf


@contextlib.contextmanager
def _quiet_colmap():
    """COLMAP's INFO lines would drown the job log (kept when this module logs at DEBUG)."""
    prev = pycolmap.logging.minloglevel
    if not log.isEnabledFor(logging.DEBUG):
        pycolmap.logging.minloglevel = 1
    try:
        yield
    finally:
        pycolmap.logging.minloglevel = prev
