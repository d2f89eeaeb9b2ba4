"""SfM while the UAV flies: ``python -m slopemap.pipeline.inflight FLIGHT_DIR PRESET``.

The daemon's feature warmer starts this worker (nice 10, idle I/O) at a flight's first photo and
writes one JSON line per event on its stdin::

    {"context": {"flight": id, "metadata": {"camera": {...}, "machine": {...}}, "camera_model": "OPENCV",
                 "preview_every": 8, "preview_min_period_s": 10.0}}      first: what the record will say
    {"photo": "/…/photos/IMG_0003.JPG", "capture": {...CAMERA_IMAGE_CAPTURED...}}   each photo on disk
    {"attitude": {"roll_deg": …, "pitch_deg": …, "yaw_deg": …}}          the machine's latest still attitude

End of stdin: the flight is over (one last growth of the model). For each photo: its features into
the flight's feature cache (`features.FeatureCache`, as the features-only worker does), its markers
into the marker cache (`markers.MarkerCache`), the photo into ``inflight/database.db`` with the
matches of its footprint pairs among the photos seen so far (one `pycolmap.match_image_pairs` call),
and every `inflight.map_every` photos the model grown by COLMAP's incremental mapper from the previous
one (``inflight/model``, `inflight_sfm`). The camera prior, marker layout and photo records are built
by the same functions `source.read_flight_record` uses, from the same metadata the record will carry;
the pipeline resumes the model only when its own key agrees.

Stdout: ``{"photo": name, "features": n, "cached": bool, "seconds": s}`` per photo (or ``"error"``),
and ``{"preview": {...}}`` (`inflight_preview`) every `preview_every` photos, at most every
`preview_min_period_s`. SIGTERM ends it at once: everything on disk is transactional or atomic.
"""

from __future__ import annotations

import itertools
import json
import logging
import math
import shutil
import signal
import sys
import time
from pathlib import Path

import pycolmap

from ..core import flight_record as fr
from . import inflight_preview
from .confs import get_conf
from .errors import PipelineError
from .features import FeatureCache
from .focal import focal_policy
from .inflight_sfm import InflightDb, capture_image, state_key, write_model, STATE_SCHEMA
from .markers import MarkerCache, _detector
from .source import (FlightInput, _camera_from_record, _image_size, _layout_from_record, _photo_name,
                     manual_attitude)

log = logging.getLogger(__name__)

__all__ = ["Worker", "context_from_record", "main"]


def context_from_record(record: Path, flight: str = "", **extra) -> dict:
    """The context line for a flight whose record exists (tests, benchmarks): its camera and machine
    metadata, as the daemon knows them before writing the record."""
    rec = fr.read_flight_record(Path(record))
    meta = {"camera": {"information": rec.camera.information, "calibration": rec.camera.calibration},
            "machine": {"marker_layout_toml": rec.machine.marker_layout_toml}}
    return {"flight": flight or rec.metadata.get(fr.META_FLIGHT, {}).get("id", ""), "metadata": meta, **extra}


class Worker:
    """One flight's in-flight SfM; `photo`, `attitude` and `finish` are called in arrival order."""

    def __init__(self, flight_dir: Path, conf: dict, context: dict, emit=None):
        self.conf, self.ic, self.ctx = conf, conf["inflight"], context
        self.dir = Path(flight_dir) / "inflight"
        self.dir.mkdir(parents=True, exist_ok=True)
        self.cache = FeatureCache(Path(flight_dir) / "features")
        self.mcache = MarkerCache(Path(flight_dir) / "markers")
        self.emit = emit or (lambda msg: print(json.dumps(msg), flush=True))
        self.images, self.markers = [], {}
        self.camera = self.layout = self.db = self.rec = self.attitude = None
        self.detector = self.photos_dir = None
        self.received = self.described = self.matched_pairs = 0
        self.since_map = self.since_preview = 0
        self.last_preview = -math.inf
        self.warnings: list[str] = []
        self.preview_every = int(context.get("preview_every", 8))
        self.preview_period = float(context.get("preview_min_period_s", 10.0))

    # -- per photo --------------------------------------------------------------------------------

    def photo(self, path: Path, capture: dict) -> None:
        path = Path(path)
        self.received += 1
        t0 = time.perf_counter()
        name = _photo_name({"file": path.name, **{k: v for k, v in (capture or {}).items() if k != "file"}},
                           self.received - 1)
        try:
            feats, hit = self.cache.features_for(path, self.conf["features"])
        except (OSError, PipelineError) as e:
            self.emit({"photo": path.name, "error": str(e)})
            return
        self.described += 1
        self.emit({"photo": path.name, "features": len(feats), "cached": hit,
                   "seconds": round(time.perf_counter() - t0, 3)})
        if name != path.name or any(im.name == name for im in self.images):
            return  # the record names the photo by its file; a photo sent twice (a restart) is mapped once
        if self.camera is None:
            self._start(path)
        if self.layout is not None:
            res = self.mcache.detect(path, self.layout, int(self.conf["markers"]["detect_max_image_size"]),
                                     self.detector)
            self.markers[name] = res[0] if res else {}
        try:
            self.db.add([name], {name: feats})
            self.images.append(capture_image(name, self.received - 1, capture))
            self._match_new()
            self.since_map += 1
            self.since_preview += 1
            if self.since_map >= int(self.ic["map_every"]) and len(self.images) >= int(self.ic["min_photos_to_map"]):
                self.grow()
            self._maybe_preview()
        except Exception as e:  # noqa: BLE001 - the features are cached; the pipeline does the rest after landing
            print(f"inflight: {path.name}: {type(e).__name__}: {e}", file=sys.stderr, flush=True)

    def _start(self, first: Path) -> None:
        """Camera prior and layout from the context's metadata, as `read_flight_record` builds them."""
        meta = self.ctx.get("metadata", {})
        w, h = _image_size(first)
        cam = meta.get("camera", {})
        self.camera, _ = _camera_from_record(
            fr.CameraMetadata(information=cam.get("information"), calibration=cam.get("calibration")), w, h,
            self.ctx.get("camera_file"), self.ctx.get("camera_model", self.conf["camera"]["model"]),
            self.warnings, first)
        machine = meta.get("machine", {})
        try:
            self.layout = _layout_from_record(fr.MachineMetadata(marker_layout_toml=machine.get("marker_layout_toml")),
                                              Path("flight.mcap"), self.ctx.get("markers_file"), self.warnings)
        except PipelineError as e:
            self.warnings.append(f"marker layout unusable in flight: {e}")
        if self.layout is not None:
            self.detector = _detector(self.layout.dictionary)
        self.photos_dir = first.parent
        self.db = InflightDb(self.dir / "database.db", self.photos_dir, self.camera)

    def _flight(self) -> FlightInput:
        return FlightInput(str(self.ctx.get("flight", "")), self.photos_dir, list(self.images), self.camera,
                           manual_attitude((0.0, 0.0, 0.0)), self.layout)

    def _match_new(self) -> None:
        from .reconstruct import choose_pairs

        if len(self.images) < 2:
            return
        pairs, _ = choose_pairs(self._flight(), self.conf["pairs"])
        self.matched_pairs += self.db.match(pairs, self.conf, int(self.ic["num_threads"]))

    # -- the model --------------------------------------------------------------------------------

    def focal_fixed(self) -> bool:
        flight = self._flight()
        ok, pos = flight.local_positions()
        heights = pos[:, 2] if flight.has_gps else None
        return focal_policy(self.camera.source, self.camera.known, self.layout is not None, heights, self.conf).fixed

    def grow(self) -> None:
        """Register the new photos into the model (or start one), then write model + state atomically."""
        from .reconstruct import mapper_options

        self.since_map = 0
        fixed = self.focal_fixed()
        opts = mapper_options(self.conf, not fixed, int(self.ic["num_threads"]))
        out = self.dir / "mapper"
        shutil.rmtree(out, ignore_errors=True)
        out.mkdir()
        prev = self.dir / "model"
        recs = pycolmap.incremental_mapping(self.db.path, self.photos_dir, out, options=opts,
                                            input_path=str(prev) if self.rec is not None else "")
        shutil.rmtree(out, ignore_errors=True)
        if not recs:
            return
        rec = max(recs.values(), key=lambda r: r.num_reg_images())
        if self.rec is not None and rec.num_reg_images() < self.rec.num_reg_images():
            return  # never replace a model by a smaller one
        names = sorted(rec.image(i).name for i in rec.reg_image_ids())
        state = {"schema": STATE_SCHEMA, "key": state_key(self.conf, self.camera, fixed),
                 "camera_prior": self.camera.to_json_dict(), "focal_fixed": fixed,
                 "photos_in_db": [im.name for im in self.images], "registered": names,
                 "pairs_matched": self.matched_pairs, "t_ns": time.time_ns()}
        write_model(self.dir, rec, state)
        self.rec = rec

    def finish(self) -> None:
        """The flight is over: register what is left, and a last preview."""
        if self.db is not None and self.since_map and len(self.images) >= int(self.ic["min_photos_to_map"]):
            self.grow()
        self._maybe_preview(force=True)

    # -- preview ----------------------------------------------------------------------------------

    def _maybe_preview(self, force: bool = False) -> None:
        now = time.monotonic()
        if not force and (self.since_preview < self.preview_every or now - self.last_preview < self.preview_period):
            return
        self.since_preview, self.last_preview = 0, now
        registered = self.rec.num_reg_images() if self.rec is not None else 0
        counts = {"photos_received": self.received, "photos_described": self.described,
                  "photos_matched": len(self.images), "behind": self.received - registered}
        cpu = time.process_time()
        p = inflight_preview.build(self.rec, flight=str(self.ctx.get("flight", "")), counts=counts,
                                   per_image=self.markers, layout=self.layout, attitude=self.attitude,
                                   conf=self.conf, cpu_s=cpu)
        self.emit({"preview": p})


def _serve(worker: Worker, lines) -> None:
    for line in lines:
        try:
            msg = json.loads(line)
        except ValueError:
            msg = {"photo": line.strip()} if line.strip() else {}  # a bare path, as the features worker takes
        if "attitude" in msg and isinstance(msg["attitude"], dict):
            worker.attitude = msg["attitude"]
        elif msg.get("photo"):
            worker.photo(Path(msg["photo"]), msg.get("capture") or {})
    worker.finish()


def main(argv: list[str] | None = None) -> int:
    """Entry point; ends at the end of stdin or on SIGTERM (at once: nothing on disk is half written)."""
    argv = sys.argv[1:] if argv is None else argv
    if len(argv) != 2:
        print("usage: python -m slopemap.pipeline.inflight FLIGHT_DIR PRESET < context, photo and attitude lines",
              file=sys.stderr)
        return 2
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    pycolmap.logging.minloglevel = 2
    conf = get_conf(argv[1])
    first = sys.stdin.readline()
    try:
        head = json.loads(first) if first.strip() else {}
    except ValueError:
        head = {}
    context = head.get("context") if isinstance(head, dict) and isinstance(head.get("context"), dict) else None
    lines = sys.stdin if context is not None else itertools.chain([first], sys.stdin)
    _serve(Worker(Path(argv[0]), conf, context or {}), lines)
    return 0


if __name__ == "__main__":
    sys.exit(main())
