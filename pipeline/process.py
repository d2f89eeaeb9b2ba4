"""The whole pipeline: `process(flight_input, out_dir, conf)` composes the stages.

    sfm → markers → correct → dense → terrain → products

Each stage is a module with a `run` returning a typed result (`reconstruct`, `markers`, `correction`,
`dense`, `terrain_stage`, `products`); `stages.StageRunner` times them, reports progress and skips the cached
ones; `report.PipelineReport` is assembled from their results. Every failure ends up in
``report.json`` as ``status: "failed"`` with ``failure.code`` and ``failure.reason`` (and
``report.html`` says the same): never a crash and never a map that looks fine but is wrong. A map
made with less than the pipeline needs for its accuracy (no marker seen: scaled from GPS; fewer than
90 % of the photos registered) is ``status: "degraded"`` with each reason in ``degraded``.

Output folder::

    DIR/report.json, DIR/report.html      what was done, how well, and why not
    DIR/model/                            corrected COLMAP model in {W} (pycolmap.Reconstruction(DIR/model))
    DIR/cloud.ply                         coloured points in {W}, binary PLY
    DIR/dem.tif, DIR/slope.tif (+ .json)  rasters, GeoTIFF when georeferenced
    DIR/dem.npz                           the DEM for `slopemap measure`
    DIR/map.png, DIR/slope.png, DIR/traversability.png
    DIR/features/, DIR/markers/           the flight's feature and marker caches (the daemon fills them in flight)
    DIR/inflight/                         the in-flight SfM state (`inflight_sfm`), resumed when it fits
    DIR/work/                             cached stage outputs and their records (SfM, marker detections)
"""

from __future__ import annotations

import contextlib
import logging
import math
import time
import traceback
from pathlib import Path

import pycolmap

from . import correction, dense, markers, products, reconstruct, terrain_stage
from .confs import get_conf
from .errors import PipelineError
from .focal import focal_slope_error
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
            report.status = "degraded" if report.degraded else "ok"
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
    sfm = reconstruct.run(conf, flight, out / "work", stages, feature_cache=out / "features",
                          inflight_dir=out / "inflight")
    report.add_sfm(sfm, flight.skipped_images)
    rec = sfm.load()
    mk = None
    if flight.layout is not None:
        mk = markers.run(conf, rec, flight.layout, flight.images_dir, out / "work", stages,
                         stages.stamp("sfm.mapping"), cache_dir=out / "markers")
        report.add_markers(mk)
    climb = flight.climb_limit_deg if flight.climb_limit_deg is not None else conf["terrain"]["climb_limit_deg"]
    cor = _correct(conf, flight, rec, mk, out, stages, report, sfm.camera, climb)
    report.add_correction(cor)
    if cor.north is not None:
        report.attitude = {**(report.attitude or {}), **cor.north.to_json_dict()}
    report.frames["W"] = products.map_frame(cor.method, flight, cor.north)["W"]
    machine = flight.layout if cor.method == "markers" else None     # no machine to cut out of a GPS-only map
    dense_pts = dense.run(conf, cor.rec, flight.images_dir, stages)
    ground = terrain_stage.run(conf, cor.rec, cor.M, machine, climb, stages, dense_pts)
    report.add_terrain(ground)
    quads = cor.marker_quads_w(mk.triangulation.corners_o if mk is not None else None, flight.layout)
    made = products.run(conf, flight, cor.rec, ground, quads, out, stages, method=cor.method, north=cor.north,
                         M=cor.M)
    report.add_products(made)
    return made.pictures


def _correct(conf: dict, flight: FlightInput, rec, mk: markers.MarkersResult | None, out: Path,
             stages: StageRunner, report: PipelineReport, sfm_camera: dict,
             climb_deg: float) -> correction.CorrectionResult:
    """Markers when one was seen; else GPS, with the map marked degraded ("no_markers"); else a failure.

    The expected slope error of a GPS map is the GPS fit's level error (`correct.estimate_gps_sim3`) and
    the focal length's vertical stretch at the climb limit (`focal.focal_slope_error`), in quadrature;
    None when the focal was refined with nothing to check the stretch (the reason says it is unknown)."""
    if mk is not None and mk.seen:
        return correction.run(conf, flight, rec, mk, out, stages)
    why = "no marker layout was given" if mk is None else mk.not_seen_reason()
    if mk is not None and not flight.has_gps:
        mk.require_seen()  # the markers' own failure, with its details
    try:
        cor = correction.run_gps(conf, flight, rec, out, stages)
    except PipelineError as e:
        raise PipelineError(f"{why}; {e.reason}", code=e.code, details=e.details) from e
    if flight.attitude.source != "none":
        report.warnings.append(f"the machine attitude ({flight.attitude.source}) was not used: with no marker seen "
                               "the map is levelled and turned to true north from the GPS, not put in the machine's frame")
    fit = cor.fit
    fe = focal_slope_error(sfm_camera, climb_deg, cor.focal_check.priors)
    total = None if fe["slope_error_deg"] is None else math.hypot(fit.expected_slope_error_deg, fe["slope_error_deg"])
    slope_txt = f"slope error ~{total:.2g}° at the {climb_deg:g}° climb limit (1σ; level ~" \
                f"{fit.expected_slope_error_deg:.2g}° from the GPS fit, {fe['note']})" if total is not None else \
        f"level error ~{fit.expected_slope_error_deg:.2g}° from the GPS fit (1σ), but {fe['note']}"
    report.add_degraded("no_markers", f"{why}: the map is scaled and levelled from the photos' GPS "
                        f"({flight.heights_source.replace('_', ' ')}), not marker-corrected; expected scale error "
                        f"~{fit.expected_scale_error_pct:.2g} %, {slope_txt}",
                        expected_scale_error_pct=fit.expected_scale_error_pct, expected_slope_error_deg=total,
                        expected_level_error_deg=fit.expected_slope_error_deg,
                        expected_height_stretch_pct=fe["stretch_pct"], focal_slope_error_deg=fe["slope_error_deg"])
    return cor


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
