"""SfM while the UAV flies: ``python -m slopemap.pipeline.inflight FLIGHT_DIR PRESET``.

The daemon's feature warmer starts this worker (nice 10, idle I/O) at a flight's first photo and
writes one JSON line per event on its stdin::

    {"context": {"flight": id, "metadata": {"camera": {...}, "machine": {...}}, "camera_model": "OPENCV",
                 "preview_every": 8, "preview_min_period_s": 10.0}}      first: what the record will say
    {"photo": "/…/photos/IMG_0003.JPG", "capture": {...CAMERA_IMAGE_CAPTURED...}}   each photo on disk
    {"attitude": {"roll_deg": …, "pitch_deg": …, "yaw_deg": …}}          the machine's latest still attitude

End of stdin: the flight is over (one last growth of the model). Each photo's path goes at once to
a features child (`inflight_steps.Describer`: the features-only worker, on the second core), so its
features are usually in the flight's feature cache (`features.FeatureCache`) when this loop gets to
the photo; without the child this loop describes it itself. Then its markers into the marker cache
(`markers.MarkerCache`), the photo into ``inflight/database.db`` with the matches of those of its
footprint pairs among the photos seen so far that later photos are unlikely to push out of the final
list (`settled_pairs`; one `pycolmap.match_image_pairs` call), and every `inflight.map_every`
photos the model grown by COLMAP's incremental mapper from the previous one (``inflight/model``,
`inflight_sfm`). The camera prior, marker layout and photo records are built
by the same functions `source.read_flight_record` uses, from the same metadata the record will carry;
the pipeline resumes the model only when its own key agrees.

Stdout: ``{"photo": name, "features": n, "cached": bool, "seconds": s}`` per photo (or ``"error"``),
``{"done": name, "seconds": s}`` once the photo is matched (and the model grown), one
``{"profile": {"steps": {step: {"wall_s", "cpu_s", "calls"}}, ...}}`` at the end (`inflight_steps.Clock`),
and ``{"preview": {...}}`` (`inflight_preview`) every `preview_every` photos, at most every
`preview_min_period_s`. SIGTERM ends it at once: everything on disk is transactional or atomic.
"""

from __future__ import annotations

import contextlib
import itertools
import json
import logging
import math
import queue
import shutil
import signal
import sys
import threading
import time
from pathlib import Path

import pycolmap

from ..core import flight_record as fr
from . import inflight_preview
from .confs import get_conf
from .errors import PipelineError
from .features import FeatureCache
from .focal import focal_policy, layout_stretch_leverage_m
from .inflight_sfm import InflightDb, capture_image, state_key, write_model, STATE_SCHEMA
from .inflight_steps import Clock, Describer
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
        self.conf, self.ctx = conf, context
        # Benchmarks may override the growth cadence (not part of the state key: it cannot change the map).
        self.ic = {**conf["inflight"], **{k: v for k, v in (context.get("inflight") or {}).items()
                                          if k in ("map_every", "min_photos_to_map", "match_rank", "match_after", "idle_batch", "map_every_busy")}}
        self.clock = Clock()
        self.pair_seen: dict[tuple[str, str], int] = {}
        self.pending: list[tuple[str, str]] = []
        self.backlog = lambda: 0
        """How many photos wait on stdin (`_serve` sets it)."""
        self.describer: Describer | None = None
        self.dir = Path(flight_dir) / "inflight"
        self.dir.mkdir(parents=True, exist_ok=True)
        self.cache = FeatureCache(Path(flight_dir) / "features")
        self.mcache = MarkerCache(Path(flight_dir) / "markers")
        self.emit = emit or (lambda msg: print(json.dumps(msg), flush=True))
        self.images, self.markers = [], {}
        self.camera = self.layout = self.db = self.rec = self.attitude = None
        self.last_global = 0
        """Photos in the model at its last global refinement (`extend_model`)."""
        self.detector = self.photos_dir = None
        self.received = self.described = self.matched_pairs = 0
        self.arrived = 0
        """Photo lines read from stdin so far (`_read_ahead` counts them as they come); `received`
        counts those this loop has taken, fewer while the worker is behind."""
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
            with self.clock("features"):
                if self.describer is not None:
                    self.describer.wait(path.name)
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
            with self.clock("markers"):
                res = self.mcache.detect(path, self.layout, int(self.conf["markers"]["detect_max_image_size"]),
                                         self.detector)
            self.markers[name] = res[0] if res else {}
        try:
            self._register(name, feats, capture)
        except Exception as e:  # noqa: BLE001 - the features are cached; the pipeline does the rest after landing
            print(f"inflight: {path.name}: {type(e).__name__}: {e}", file=sys.stderr, flush=True)
        self.emit({"done": path.name, "seconds": round(time.perf_counter() - t0, 3)})

    def _register(self, name: str, feats, capture: dict) -> None:
        with self.clock("db_add"):
            self.db.add([name], {name: feats})
        self.images.append(capture_image(name, self.received - 1, capture))
        self._match_new()
        self.since_map += 1
        self.since_preview += 1
        if self._grow_now():
            with self.clock("grow"):
                self.grow()
        with self.clock("preview"):
            self._maybe_preview()

    def _grow_now(self) -> bool:
        """Every `map_every` photos; while photos wait (the worker is behind), only every
        `map_every_busy` once a model exists: each growth reads every match from the database and
        adjusts the model around the new photos, so growing less often is how a worker that fell behind
        catches up."""
        if len(self.images) < int(self.ic["min_photos_to_map"]) or self.since_map < int(self.ic["map_every"]):
            return False
        if self.rec is None:
            return True  # the first model (and the preview's) is never put off
        return self.backlog() == 0 or self.since_map >= int(self.ic.get("map_every_busy", self.ic["map_every"]))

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
        if len(self.images) < 2:
            return
        with self.clock("pairs"):
            pairs = self._settled_pairs()
        with self.clock("matching"):
            self.matched_pairs += self.db.match(pairs, self.conf, int(self.ic["num_threads"]))

    def _settled_pairs(self) -> list[tuple[str, str]]:
        """The footprint pairs of the photos so far worth matching now (`settled_pairs`): the others
        are likely displaced by later photos from the final list, and are left to after the landing."""
        from .reconstruct import choose_pairs, footprint_overlaps

        flight = self._flight()
        pairs, method = choose_pairs(flight, self.conf["pairs"])
        rank, after = int(self.ic.get("match_rank", 0)), int(self.ic.get("match_after", 0))
        if method != "gps_footprints" or rank <= 0:
            return pairs
        cam = self.camera
        imgs, overlap = footprint_overlaps(flight, cam.focal_px, cam.width, cam.height,
                                           ground_depth_m=self.conf["pairs"]["ground_depth_fallback_m"])
        now = settled_pairs(pairs, [im.name for im in imgs], overlap, self.pair_seen, len(self.images), rank, after)
        self.pending = sorted(set(pairs) - set(now), key=lambda p: self.pair_seen[p])
        return now

    def idle(self) -> bool:
        """No photo waiting: match a few of the pairs still waiting (wanted longest first), so fewer
        are left to after the landing; False when none is left (then the caller waits for stdin)."""
        n = int(self.ic.get("idle_batch", 8))
        todo, self.pending = self.pending[:n], self.pending[n:]
        if not todo or self.db is None:
            return False
        try:
            with self.clock("matching_idle"):
                self.matched_pairs += self.db.match(todo, self.conf, int(self.ic["num_threads"]))
        except Exception as e:  # noqa: BLE001 - the pipeline matches them after landing
            print(f"inflight: idle matching: {type(e).__name__}: {e}", file=sys.stderr, flush=True)
            self.pending = []
        return True

    # -- the model --------------------------------------------------------------------------------

    def focal_fixed(self) -> bool:
        flight = self._flight()
        ok, pos = flight.local_positions()
        heights = pos[:, 2] if flight.has_gps else None
        return focal_policy(self.camera.source, self.camera.known, layout_stretch_leverage_m(self.layout), heights,
                            self.conf).fixed

    def grow(self) -> None:
        """Register the new photos into the model (or start one), then write model + state atomically.

        The first model comes from COLMAP's pipeline (`incremental_mapping`); later photos are added to
        the model held in memory by `extend_model` (local BA per photo, a global refinement each time
        the model grows by ``inflight.ba_global_frames_ratio``), with no reload of the model."""
        from .reconstruct import extend_model, mapper_options

        self.since_map = 0
        fixed = self.focal_fixed()
        opts = mapper_options(self.conf, not fixed, int(self.ic["num_threads"]))
        # Colours mean decoding every registered photo at each growth; the preview has none, and the
        # pipeline's final mapping after the landing extracts them (geometry does not depend on them).
        opts.extract_colors = False
        if self.rec is None:
            rec = self._first_model(opts)
            if rec is None:
                return
            self.last_global = rec.num_reg_images()
        else:
            rec = self.rec
            ratio = float(self.ic["ba_global_frames_ratio"])
            with self._reloaded_on_error():
                grown = extend_model(rec, self.db.path, opts, global_ratio=ratio, last_global=self.last_global)
            self.last_global = grown["last_global"]
            if not grown["added"]:
                return
        write_model(self.dir, rec, self._state(rec, fixed))
        self.rec = rec

    def _state(self, rec, fixed: bool, **extra) -> dict:
        """The ``state.json`` written with `rec` (`inflight_sfm`: its key decides whether it is resumed)."""
        return {"schema": STATE_SCHEMA, "key": state_key(self.conf, self.camera, fixed),
                "camera_prior": self.camera.to_json_dict(), "focal_fixed": fixed,
                "photos_in_db": [im.name for im in self.images],
                "registered": sorted(rec.image(i).name for i in rec.reg_image_ids()),
                "pairs_matched": self.matched_pairs, "t_ns": time.time_ns(), **extra}

    @contextlib.contextmanager
    def _reloaded_on_error(self):
        """The model edited in place: on an error, back to the last one written (consistent)."""
        try:
            yield
        except Exception:
            self.rec = pycolmap.Reconstruction(str(self.dir / "model"))
            raise

    def _first_model(self, opts):
        out = self.dir / "mapper"
        shutil.rmtree(out, ignore_errors=True)
        out.mkdir()
        recs = pycolmap.incremental_mapping(self.db.path, self.photos_dir, out, options=opts)
        shutil.rmtree(out, ignore_errors=True)
        return max(recs.values(), key=lambda r: r.num_reg_images()) if recs else None

    def complete(self) -> None:
        """Every photo of the flight is down (the daemon's ``flight.images_complete``): match the pairs
        still waiting, register what is left, then run the final refinement the pipeline would start
        with (`reconstruct.refine_resumed`, the same options), and mark the state ``refined`` with the
        pairs it covered: the daemon writes the flight record meanwhile, and the pipeline, finding the
        database unchanged, skips the refinement. A photo arriving later makes a new, unrefined state."""
        from .reconstruct import choose_pairs, mapper_options, refine_resumed

        if self.db is None or self.rec is None:
            return
        self.emit({"refining": True})
        # The pipeline keeps exactly the final list's pairs (`match_resumed`): pairs matched early that
        # later photos pushed out of it go now, the ones still missing are matched.
        final = {tuple(sorted(p)) for p in choose_pairs(self._flight(), self.conf["pairs"])[0]}
        verified, raw = self.db.pairs()
        self.db.drop((verified | raw) - final)
        self.pending = sorted(final - verified)
        with self.clock("matching_idle"):
            while self.idle():
                pass
        if self.since_map:
            with self.clock("grow"):
                self.grow()
        fixed = self.focal_fixed()
        opts = mapper_options(self.conf, not fixed, int(self.ic["num_threads"]))
        opts.extract_colors = False  # the pipeline extracts them (it decodes the photos anyway)
        with self.clock("refine"), self._reloaded_on_error():
            info = refine_resumed(self.rec, self.db.path, self.photos_dir, opts, self.rec.num_reg_images())
        verified, _ = self.db.pairs()
        write_model(self.dir, self.rec, self._state(self.rec, fixed, refined=True, pairs_verified=len(verified)))
        self.emit({"refined": {"registered": self.rec.num_reg_images(), "points": self.rec.num_points3D(),
                               "seconds": info.get("seconds")}})

    def finish(self) -> None:
        """The flight is over: register what is left, and a last preview."""
        if self.db is not None and self.since_map and len(self.images) >= int(self.ic["min_photos_to_map"]):
            with self.clock("grow"):
                self.grow()
        with self.clock("preview"):
            self._maybe_preview(force=True)
        self.emit({"profile": {"steps": self.clock.report(), "cpu_s": round(time.process_time(), 2),
                               "pairs_matched": self.matched_pairs, "photos": len(self.images)}})

    # -- preview ----------------------------------------------------------------------------------

    def _maybe_preview(self, force: bool = False) -> None:
        now = time.monotonic()
        if not force and (self.since_preview < self.preview_every or now - self.last_preview < self.preview_period):
            return
        self.since_preview, self.last_preview = 0, now
        registered = self.rec.num_reg_images() if self.rec is not None else 0
        received = max(self.arrived, self.received)  # no stdin reader (tests, benchmarks): those taken
        counts = {"photos_received": received, "photos_described": self.described,
                  "photos_matched": len(self.images), "behind": received - registered}
        cpu = time.process_time()
        p = inflight_preview.build(self.rec, flight=str(self.ctx.get("flight", "")), counts=counts,
                                   per_image=self.markers, layout=self.layout, attitude=self.attitude,
                                   conf=self.conf, cpu_s=cpu)
        self.emit({"preview": p})


def settled_pairs(pairs, names: list[str], overlap, seen: dict, count: int, rank: int, after: int) -> list:
    """The `pairs` to match now: those among the first `rank` partners (by footprint overlap) of
    either photo, whom later photos can hardly push out of the final list, and those still wanted
    `after` photos after they were first wanted. `seen` (pair -> photo count when first wanted) is
    updated; the pairs still waiting are matched after the landing if the final list has them."""
    idx = {n: i for i, n in enumerate(names)}
    out = []
    for a, b in pairs:
        first = seen.setdefault((a, b), count)
        i, j = idx.get(a), idx.get(b)
        if i is None or j is None or count - first >= after > 0:
            out.append((a, b))
            continue
        o = overlap[i, j]
        if min(int((overlap[i] > o).sum()), int((overlap[j] > o).sum())) < rank:
            out.append((a, b))
    return out


def _parse(line: str) -> dict:
    try:
        msg = json.loads(line)
    except ValueError:
        msg = {"photo": line.strip()} if line.strip() else {}  # a bare path, as the features worker takes
    return msg if isinstance(msg, dict) else {}


def _read_ahead(lines, describer: Describer | None, q: queue.Queue, worker: Worker) -> None:
    """Stdin as it comes: each photo counted as arrived (the preview's `photos_received`) and sent to
    the features child at once, every message to the worker."""
    for line in lines:
        msg = _parse(line)
        if msg.get("photo"):
            worker.arrived += 1  # this thread is the only writer
            if describer is not None:
                describer.send(Path(msg["photo"]))
        q.put(msg)
    q.put(None)


def _next(q: queue.Queue, worker: Worker):
    """The next stdin message; while none is there, the worker's idle work, then a blocking wait."""
    while True:
        try:
            return q.get_nowait()
        except queue.Empty:
            if not worker.idle():
                return q.get()


def _serve(worker: Worker, lines, describer: Describer | None = None) -> None:
    """The worker's loop; with a `describer` the photos' features are made ahead by the child."""
    worker.describer = describer
    q: queue.Queue = queue.Queue()
    worker.backlog = q.qsize
    threading.Thread(target=_read_ahead, args=(lines, describer, q, worker), name="stdin", daemon=True).start()
    while (msg := _next(q, worker)) is not None:
        if "attitude" in msg and isinstance(msg["attitude"], dict):
            worker.attitude = msg["attitude"]
        elif msg.get("photo"):
            worker.photo(Path(msg["photo"]), msg.get("capture") or {})
        elif msg.get("complete") is True:
            try:
                worker.complete()
            except Exception as e:  # noqa: BLE001 - the pipeline refines after the landing instead
                print(f"inflight: final refinement: {type(e).__name__}: {e}", file=sys.stderr, flush=True)
    if describer is not None:
        describer.close()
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
    context = context or {}
    # The features child is the second core; a context may turn it off (the benchmark's old worker).
    describer = Describer(Path(argv[0]) / "features", argv[1]) if context.get("features_child", True) else None
    _serve(Worker(Path(argv[0]), conf, context), lines, describer)
    return 0


if __name__ == "__main__":
    sys.exit(main())
