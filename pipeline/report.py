"""``report.json``: the typed report of one pipeline run, assembled from the stage results.

`PipelineReport` is the one place that knows the report's fields: the pipeline fills it stage by stage
(`add_sfm`, `add_markers`, …), `write_report` serialises it (with ``report.html`` beside it), and
`read_report` / `PipelineReport.from_json_dict` read it back for the daemon, the demo and `evaluate`.
A section a run did not reach is left out of the file; keys this version does not know are kept.

``schema_version`` counts changes that break a reader of the fields; adding a field does not
(``degraded``, ``correction.method`` and ``scale.method`` were added at version 1: a reader that only
knows "ok" and "failed" sees a degraded map as not ok, which is the safe reading).

``status`` is "ok", "degraded" or "failed". "degraded": a map was made, with every product, but with
less than its accuracy needs; ``degraded`` lists why, each ``{"code", "reason", ...}`` (codes
``no_markers``: scaled from GPS, with ``expected_scale_error_pct`` and ``expected_slope_error_deg``;
``few_registered``: under 90 % of the photos offered — usable and skipped — in the model, with ``missing``
(names) and ``skipped`` ({name, reason})). ``degraded`` is
[] when the status is "ok".
This module imports no stage module (nor pycolmap): the daemon reads reports without loading SfM.
"""

from __future__ import annotations

import json
import platform
from importlib import metadata
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from ..core import atomic
from .report_html import write_report_html

if TYPE_CHECKING:
    from .correction import CorrectionResult
    from .markers import MarkersResult
    from .products import ProductsResult
    from .reconstruct import SfmResult
    from .source import FlightInput
    from .stages import StageRunner
    from .terrain_stage import TerrainResult

__all__ = ["SCHEMA_VERSION", "PipelineReport", "Report", "add_change_to_report", "flight_context", "operator_summary",
           "read_report", "versions", "write_report"]

SCHEMA_VERSION = 1

DEGRADED_REGISTERED_FRACTION = 0.9
"""Fewer registered photos than this fraction of the usable ones: the map has holes where they were."""

_PICTURES = ("map", "slope", "traversability")


@dataclass
class PipelineReport:
    """Every field of ``report.json``, in the file's order; None: the run did not reach that section."""

    schema_version: int = SCHEMA_VERSION
    status: str = "running"
    """"running" while the stages run, then "ok", "degraded" (with `degraded`) or "failed" (with `failure`)."""
    degraded: list[dict] | None = None
    """Why a map that was made is less than it should be: [{"code", "reason", ...}]; [] when ok."""
    flight_id: str | None = None
    conf: str | None = None
    versions: dict | None = None
    input: dict | None = None
    warnings: list[str] = field(default_factory=list)
    timings_s: dict | None = None
    skipped_stages: list[str] | None = None
    attitude: dict | None = None
    frames: dict | None = None
    sfm: dict | None = None
    markers: dict | None = None
    scale: dict | None = None
    correction: dict | None = None
    focal_check: dict | None = None
    terrain: dict | None = None
    traversability_legend: str | None = None
    georeference: dict | None = None
    """Written (null when not georeferenced) whenever `products` is."""
    products: dict | None = None
    failure: dict | None = None
    """{"code", "reason", "details"?} when the run failed."""
    evaluation: dict | None = None
    """Added by `slopemap evaluate` (simulated sites only)."""
    extra: dict = field(default_factory=dict)
    """Keys of the file this version does not know, written back unchanged."""
    path: Path | None = field(default=None, compare=False)

    # -- the pipeline's view ------------------------------------------------------------------------

    @classmethod
    def started(cls, flight: FlightInput, conf: dict) -> "PipelineReport":
        att = flight.attitude
        x = "magnetic north" if att.yaw_reference == "north" else "the machine's heading (yaw given/unknown)"
        rep = cls(flight_id=flight.flight_id, conf=conf.get("name", "custom"), versions=versions(),
                  input={**flight.summary(), **flight_context(flight)}, warnings=list(flight.warnings),
                  timings_s={}, skipped_stages=[], degraded=[],
                  attitude=att.to_json_dict(),
                  frames={"W": "x east, y north (" + x + "), z up against gravity; origin at the machine frame's origin",
                          "R": "machine: x forward, y left, z up"})
        if att.moved:
            rep.warnings.append("the machine moved during the flight: the map is corrected with the attitude "
                                "of the stretch covering most photos; check the marker residuals")
        return rep

    @classmethod
    def failed_input(cls, failure: dict, **known: Any) -> "PipelineReport":
        """A run that failed before its first stage (bad arguments, an unreadable flight record)."""
        return cls(status="failed", failure=failure, versions=versions(), **known)

    def add_sfm(self, sfm: SfmResult, skipped: list[dict] | None = None) -> None:
        """The SfM section; degraded ("few_registered") when under 90 % of every photo offered — usable
        ones and `skipped` ones ({"name", "reason"}: unreadable, truncated) alike — is in the model."""
        self.sfm = sfm.to_json_dict()
        self.warnings += sfm.warnings
        skipped = list(skipped or [])
        offered = sfm.images + len(skipped)
        if sfm.registered < DEGRADED_REGISTERED_FRACTION * offered:
            left = f"; {len(skipped)} left out before SfM ({_reasons(skipped)})" if skipped else ""
            self.add_degraded("few_registered", f"only {sfm.registered} of {offered} photos in the map "
                              f"(under {100 * DEGRADED_REGISTERED_FRACTION:.0f} %): {len(sfm.unregistered)} did "
                              f"not register{left}; the map has gaps where the missing ones looked",
                              missing=list(sfm.unregistered) + [str(s.get("name")) for s in skipped],
                              skipped=skipped, offered=offered)

    def add_degraded(self, code: str, reason: str, **details: Any) -> None:
        """One reason the map is degraded (the status becomes "degraded" when the run ends)."""
        if self.degraded is None:
            self.degraded = []
        self.degraded.append({"code": code, "reason": reason, **details})

    def add_markers(self, markers: MarkersResult) -> None:
        self.markers = markers.to_json_dict()
        self.warnings += markers.warnings

    def add_correction(self, cor: CorrectionResult) -> None:
        self.scale = cor.fit.to_json_dict()
        self.correction = cor.correction_json()
        self.focal_check = cor.focal_check.to_json_dict()
        self.warnings += cor.warnings

    def add_terrain(self, terrain: TerrainResult) -> None:
        self.terrain = terrain.to_json_dict()
        self.traversability_legend = terrain.legend

    def add_products(self, products: ProductsResult) -> None:
        self.georeference = products.georeference
        self.products = products.files

    def finish(self, stages: StageRunner, total_s: float) -> None:
        """The stages' timings and skips, the total, and each warning once."""
        self.timings_s = {**stages.timings_s, "total": round(total_s, 3)}
        self.skipped_stages = list(stages.skipped_stages)
        self.warnings = list(dict.fromkeys(self.warnings))

    # -- the readers' view --------------------------------------------------------------------------

    @property
    def ok(self) -> bool:
        return self.status == "ok"

    @property
    def data(self) -> dict:
        """The report as ``report.json`` holds it."""
        return self.to_json_dict()

    def __getitem__(self, key: str):
        return self.to_json_dict()[key]

    def to_json_dict(self) -> dict:
        out: dict = {}
        for f in fields(self):
            if f.name in ("extra", "path"):
                continue
            v = getattr(self, f.name)
            if v is not None or (f.name == "georeference" and self.products is not None):
                out[f.name] = v
        return {**out, **self.extra}

    @classmethod
    def from_json_dict(cls, d: dict, path: Path | None = None) -> "PipelineReport":
        """Any report, old or partial ({} included): missing fields stay None."""
        known = {f.name for f in fields(cls)} - {"extra", "path"}
        kw = {k: v for k, v in d.items() if k in known}
        kw.setdefault("schema_version", d.get("schema_version", 0))
        kw.setdefault("status", None)
        return cls(**kw, extra={k: v for k, v in d.items() if k not in known}, path=path)


Report = PipelineReport
"""What `process` returns (the name it has always had)."""


def flight_context(flight: FlightInput) -> dict:
    """``input.site`` ({name, description}: the daemon's ``[site]``, from the record's "site" metadata, or
    ``process --site``) and ``input.time`` ({start_ns, end_ns, source, zone_known}: the record's flight
    times, else the photos'), where known. ``zone_known`` False: the times are a camera clock's reading
    in a time zone the photos do not name (`core.exif.PhotoTime`)."""
    meta = flight.metadata or {}
    out: dict = {}
    site = meta.get("site") or {}
    if site.get("name"):
        out["site"] = {"name": str(site["name"]), "description": str(site.get("description") or "")}
    rec = meta.get("flight") or {}
    start, end, source, known = _int(rec.get("start_ns")), _int(rec.get("end_ns")), "the flight record", True
    if start is None:
        times = [im.time_ns for im in flight.images if isinstance(im.time_ns, int) and im.time_ns > 0]
        start, end = (min(times), max(times)) if times else (None, None)
        source, known = _photo_time_source(flight) if times else ("", True)
    if start is not None:
        out["time"] = {"start_ns": start, "end_ns": end if end is not None and end >= start else start,
                       "source": source, "zone_known": known}
    return out


def _photo_time_source(flight: FlightInput) -> tuple[str, bool]:
    """(where the photos' times came from, whether they are UTC): a folder's photos say it in their EXIF."""
    if flight.source != "images":
        return "the photos", True
    from ..core.exif import read_photo_time

    for im in flight.images:
        if im.time_ns is not None and (t := read_photo_time(Path(flight.images_dir) / im.name)) is not None:
            return t.source, t.zone_known
    return "the photos", True


def _int(v) -> int | None:
    """A metadata value (a string, as MCAP stores it) as a positive int; None when it is not one."""
    try:
        n = int(v)
    except (TypeError, ValueError):
        return None
    return n if n > 0 else None


def versions() -> dict:
    """The versions that made the map (OpenCV and pycolmap imported here: the daemon reads reports without them)."""
    import cv2
    import pycolmap

    try:
        ours = metadata.version("slopemap")
    except metadata.PackageNotFoundError:
        ours = "unknown"
    return {"slopemap": ours, "pycolmap": pycolmap.__version__, "colmap": getattr(pycolmap, "COLMAP_version", ""),
            "opencv": cv2.__version__, "numpy": np.__version__, "python": platform.python_version()}


def write_report(out: Path, report: PipelineReport, pictures: dict[str, bytes] | None = None) -> None:
    """DIR/report.json and DIR/report.html, each durably (`core.atomic`); `pictures` default to the PNGs in `out`."""
    out = Path(out)
    if pictures is None:
        pictures = {k: (out / f"{k}.png").read_bytes() for k in _PICTURES if (out / f"{k}.png").exists()}
    d = report.to_json_dict()
    atomic.write_text(out / "report.json", json.dumps(d, indent=1, default=_json_default, allow_nan=True))
    report.path = out / "report.json"
    write_report_html(out / "report.html", d, pictures)


CHANGE_IN_REPORT_DROPPED = ("georeference", "dod_grid_w", "picture", "files")
"""change.json blocks the report's change section never reads (the map's report has its own georeference)."""


def add_change_to_report(out: Path, change: dict) -> None:
    """Put a flight's change since the previous flight (a change.json, done or refused) into its own
    report: report.json gets a "change" key and report.html is rendered again with the change section,
    each file replaced atomically; the rest of the report is left as the pipeline wrote it."""
    out = Path(out)
    d = json.loads((out / "report.json").read_text())
    if not isinstance(d, dict):
        raise ValueError(f"{out / 'report.json'}: not a report")
    d["change"] = {k: v for k, v in change.items() if k not in CHANGE_IN_REPORT_DROPPED}
    pictures = {k: (out / f"{k}.png").read_bytes() for k in _PICTURES if (out / f"{k}.png").exists()}
    atomic.write_text(out / "report.json", json.dumps(d, indent=1, default=_json_default, allow_nan=True))
    write_report_html(out / "report.html", d, pictures)


def read_report(path: Path) -> PipelineReport:
    """DIR/report.json (or the file itself) as a `PipelineReport`; OSError/ValueError when unreadable."""
    path = Path(path)
    if path.is_dir():
        path = path / "report.json"
    return PipelineReport.from_json_dict(json.loads(path.read_text()), path)


def _reasons(skipped: list[dict]) -> str:
    return "; ".join(f"{s.get('name')}: {s.get('reason')}" for s in skipped[:5]) + ("…" if len(skipped) > 5 else "")


def _json_default(o):
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, (np.floating, np.integer)):
        return o.item()
    return str(o)


def _numbers(section: dict | None, keys, rename=lambda k: k, kind=(int, float)) -> dict:
    section = section or {}
    return {rename(k): section[k] for k in keys if isinstance(section.get(k), kind)}


def operator_summary(report: dict) -> dict:
    """The few figures an operator wants first (missing ones left out), from a report as JSON.

    Also takes the daemon's own figures added to it (``processing_s``, ``after_disarm_s``)."""
    r = PipelineReport.from_json_dict(report)
    out: dict = {}
    if "status" in report:
        out["status"] = r.status
    out.update(_numbers(r.scale, ("scale", "rms_m", "rms_horizontal_m", "rms_vertical_m"),
                        lambda k: f"scale_{k}" if k != "scale" else "scale"))
    out.update(_numbers((r.terrain or {}).get("slope_statistics"),
                        ("mean_deg", "median_deg", "p95_deg", "fraction_over_limit"), lambda k: f"slope_{k}"))
    out.update(_numbers(r.attitude, ("roll_deg", "pitch_deg", "yaw_deg"), lambda k: f"machine_{k}"))
    out.update(_numbers(r.sfm, ("registered", "images", "points"),
                        lambda k: f"photos_{k}" if k != "points" else "points", kind=int))
    total = (r.timings_s or {}).get("total")
    if isinstance(total, (int, float)):
        out["pipeline_s"] = total
    for key in ("processing_s", "after_disarm_s"):
        if key in r.extra:
            out[key] = r.extra[key]
    if r.degraded:
        out["degraded"] = r.degraded
    if isinstance((r.correction or {}).get("method"), str):
        out["correction_method"] = r.correction["method"]  # "gps": scale_rms_m is then against GPS, not markers
    if r.failure:
        out["failure"] = r.failure
    return out
