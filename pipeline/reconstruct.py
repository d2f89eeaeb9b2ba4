"""SfM for nadir survey photos with pycolmap (4.2): features → pairs → matches → incremental mapping.

Each step is a stage of the `stages.StageRunner` with its outputs under ``workdir/sfm/`` (hloc style):
``database.db`` (features, then matches), ``pairs.txt`` and the model in ``model/``, each with the
stage's record (``features.json``, ``pairs.json``, ``matching.json``, ``mapping.json``) that lets the
next run skip it. The camera is shared by all photos (one drone camera), initialised
from the camera file or CAMERA_INFORMATION when known.

Pairs: with GPS priors, photos whose ground footprints overlap (each footprint is the photo's ground
rectangle, approximated by a circle around where its optical axis meets the ground — that handles
both flying heights and oblique photos); without priors, sequential neighbours, or every pair for a
small set. Features come from the flight's feature cache (`pipeline/features.py`: the daemon describes
each photo during the flight), the rest are extracted here by one worker process per core; they are
described on photos resized to `features.max_image_size` and stored in full-size pixel coordinates, so
the model's camera is the full-size one.
"""

from __future__ import annotations

import logging
import math
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pycolmap

from ..core.rotations import quaternion_to_matrix
from .errors import ReconstructionError
from .focal import FocalPolicy, focal_policy, layout_stretch_leverage_m
from .features import FeatureCache, extract_all, write_database
from .inflight_sfm import InflightDb, Resume, find_resume, state_key
from .source import FlightInput
from .stages import Cached, Progress, StageRunner

log = logging.getLogger(__name__)

__all__ = ["ModelSummary", "SfmResult", "footprint_pairs", "run", "sequential_pairs"]


@dataclass(frozen=True)
class ModelSummary:
    """What the mapping stage made: the registered photos, points and refined camera of ``sfm/model``."""

    registered: int
    images: int
    points: int
    mean_reproj_px: float
    mean_track_length: float
    camera: dict
    unregistered: tuple[str, ...]
    final_ba: dict = field(default_factory=dict)
    """A resumed model's refinement after COLMAP continued it (`refine_resumed`); empty otherwise."""


@dataclass
class SfmResult:
    model_dir: Path
    database: Path
    registered: int
    images: int
    points: int
    mean_reproj_px: float
    mean_track_length: float
    pairs: int
    pairing: str
    camera: dict
    timings_s: dict = field(default_factory=dict)
    skipped_stages: list = field(default_factory=list)
    unregistered: list = field(default_factory=list)
    features: dict = field(default_factory=dict)
    """Where the features came from: photos, from_cache, extracted, keypoints_mean."""
    inflight: dict = field(default_factory=dict)
    """Whether the in-flight model was resumed: used, reason, registered_in_flight, added_after_landing..."""

    def to_json_dict(self) -> dict:
        d = dict(self.__dict__)
        d["model_dir"] = str(self.model_dir)
        d["database"] = str(self.database)
        return d

    @property
    def warnings(self) -> list[str]:
        out = []
        if self.unregistered:
            out.append(f"{len(self.unregistered)} photo(s) not registered: " + ", ".join(self.unregistered[:10])
                       + ("…" if len(self.unregistered) > 10 else ""))
        fc = self.camera.get("focal_change_pct", 0.0)
        if abs(fc) > 1.0:
            out.append(f"bundle adjustment moved the focal length {fc:+.2f} % from the camera's nominal value")
        return out

    def load(self):
        """The model in {O}, as a pycolmap.Reconstruction."""
        return pycolmap.Reconstruction(str(self.model_dir))


# -- pairs ------------------------------------------------------------------------------------------

def _optical_axes(images, fallback_down: bool = True) -> np.ndarray:
    """World ({W} east-north-up) direction of each photo's optical axis, from the capture quaternion (NED)."""
    r_world_ned = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
    out = []
    for im in images:
        if im.q_wxyz is None or not all(math.isfinite(v) for v in im.q_wxyz) or sum(v * v for v in im.q_wxyz) < 0.5:
            out.append([0.0, 0.0, -1.0])
            continue
        # The camera body's x axis is the optical axis (MAVLink camera convention).
        axis = r_world_ned @ quaternion_to_matrix(*im.q_wxyz) @ np.array([1.0, 0.0, 0.0])
        out.append(axis)
    return np.asarray(out, dtype=float)


def footprint_overlaps(flight: FlightInput, focal_px: float, width: int, height: int, *,
                       ground_depth_m: float = 20.0) -> tuple[list, np.ndarray]:
    """(photos with a fix, their footprint overlap matrix, -inf on the diagonal): the overlap proxy
    `footprint_pairs` ranks partners by."""
    ok, pos = flight.local_positions()
    imgs = [im for im, g in zip(flight.images, ok) if g]
    if len(imgs) < 2:
        return imgs, np.zeros((len(imgs), len(imgs)))
    axes = _optical_axes(imgs)
    rel = np.array([im.rel_alt_m if im.rel_alt_m is not None and math.isfinite(im.rel_alt_m) else np.nan
                    for im in imgs])
    # Height above the ground: the relative altitude (home is on the ground), else above the lowest photo.
    if np.isfinite(rel).sum() >= len(imgs) // 2:
        h = np.where(np.isfinite(rel), rel, np.nanmedian(rel))
    else:
        h = pos[:, 2] - pos[:, 2].min() + ground_depth_m
    h = np.maximum(h, 1.0)
    down = np.maximum(-axes[:, 2], 0.2)  # rays near the horizon: cap the range at 5 × height
    rng = h / down
    centre = pos[:, :2] + axes[:, :2] * rng[:, None]
    # Footprint radius: half the short image side at that range (a circle inside the rectangle).
    radius = 0.5 * rng * min(width, height) / focal_px
    d = np.linalg.norm(centre[:, None, :] - centre[None, :, :], axis=2)
    rsum = radius[:, None] + radius[None, :]
    rmin = np.minimum(radius[:, None], radius[None, :])
    # Overlap proxy: how far the circles interpenetrate, relative to the smaller one's diameter.
    overlap = (rsum - d) / (2.0 * rmin)
    np.fill_diagonal(overlap, -np.inf)
    return imgs, overlap


def footprint_pairs(flight: FlightInput, focal_px: float, width: int, height: int, *,
                    min_overlap: float = 0.15, max_neighbors: int = 20, ground_depth_m: float = 20.0
                    ) -> list[tuple[str, str]]:
    imgs, overlap = footprint_overlaps(flight, focal_px, width, height, ground_depth_m=ground_depth_m)
    if len(imgs) < 2:
        return []
    pairs = set()
    for i in range(len(imgs)):
        order = np.argsort(-overlap[i])
        for j in order[:max_neighbors]:
            if overlap[i, j] < min_overlap:
                break
            a, b = sorted((imgs[i].name, imgs[j].name))
            pairs.add((a, b))
    return sorted(pairs)


def sequential_pairs(names: list[str], overlap: int) -> list[tuple[str, str]]:
    out = set()
    for i in range(len(names)):
        for k in range(1, overlap + 1):
            if i + k < len(names):
                out.add(tuple(sorted((names[i], names[i + k]))))
    return sorted(out)


def exhaustive_pairs(names: list[str]) -> list[tuple[str, str]]:
    return [(a, b) for i, a in enumerate(names) for b in names[i + 1:]]


# -- the stages -------------------------------------------------------------------------------------

def _camera_params_str(params) -> str:
    return ",".join(repr(float(v)) for v in params)


def extract(flight: FlightInput, db: Path, conf: dict, cache: FeatureCache, say: Progress) -> dict:
    """The database with every photo's features: from the feature cache (the daemon fills it while the
    UAV flies) where it has them, extracted here in parallel where not; returns where they came from."""
    if db.exists():
        db.unlink()
    names = [im.name for im in flight.images]
    workers = int(conf["features"]["num_threads"])

    def tick(i: int, n: int) -> None:
        if i == n or i % 5 == 0:
            say("features", i / n, f"{i}/{n} photos")

    feats, hits = extract_all([flight.images_dir / n for n in names], conf["features"], cache,
                              workers=workers, progress=tick)
    reader = pycolmap.ImageReaderOptions()
    reader.camera_model = flight.camera.model
    reader.camera_params = _camera_params_str(flight.camera.params)
    write_database(db, flight.images_dir, names, feats, reader)
    _write_pose_priors(db, flight)
    return {"photos": len(names), "from_cache": hits, "extracted": len(names) - hits,
            "keypoints_mean": round(sum(len(f) for f in feats.values()) / max(1, len(feats)), 1)}


def _write_pose_priors(db_path: Path, flight: FlightInput) -> None:
    """GPS positions as COLMAP pose priors (local metric frame), for COLMAP's own spatial tools."""
    ok, pos = flight.local_positions()
    if not ok.any():
        return
    by_name = {im.name: p for im, g, p in zip(flight.images, ok, _expand(ok, pos)) if g}
    db = pycolmap.Database.open(db_path)
    try:
        # COLMAP's importer writes priors of its own from EXIF GPS (WGS84); ours are the same fixes (or
        # the capture messages') in the local metric frame, one per photo.
        db.clear_pose_priors()
        for image in db.read_all_images():
            p = by_name.get(image.name)
            if p is None:
                continue
            prior = pycolmap.PosePrior(position=np.asarray(p, float),
                                       coordinate_system=pycolmap.PosePriorCoordinateSystem.CARTESIAN)
            prior.position_covariance = np.diag([1.0, 1.0, 4.0])
            prior.corr_data_id = image.data_id
            db.write_pose_prior(prior)
    finally:
        db.close()



def _expand(ok: np.ndarray, pos: np.ndarray):
    it = iter(pos)
    return [next(it) if g else None for g in ok]



def choose_pairs(flight: FlightInput, pc: dict) -> tuple[list[tuple[str, str]], str]:
    """(pairs, method): GPS footprints where the photos have fixes, else exhaustive or sequential."""
    names = [im.name for im in flight.images]
    method = "none"
    pairs: list[tuple[str, str]] = []
    if flight.has_gps:
        pairs = footprint_pairs(flight, flight.camera.focal_px, flight.camera.width, flight.camera.height,
                                min_overlap=pc["min_footprint_overlap"], max_neighbors=pc["max_neighbors"],
                                ground_depth_m=pc["ground_depth_fallback_m"])
        method = "gps_footprints"
        # Photos without a fix still need partners.
        no_gps = [im.name for im in flight.images if not im.has_gps]
        if no_gps:
            pairs = sorted(set(pairs) | {tuple(sorted((a, b))) for a in no_gps for b in names if a != b})
    if not pairs:
        if len(names) <= pc["exhaustive_max"]:
            pairs, method = exhaustive_pairs(names), "exhaustive"
        else:
            pairs, method = sequential_pairs(names, pc["sequential_overlap"]), "sequential"
    return pairs, method


def make_pairs(flight: FlightInput, path: Path, conf: dict) -> dict:
    pairs, method = choose_pairs(flight, conf["pairs"])
    path.write_text("".join(f"{a} {b}\n" for a, b in pairs))
    return {"method": method, "pairs": len(pairs)}


def matching_options(conf: dict, num_threads: int = -1):
    """(matching, two-view verification) options of the `matching` conf, shared by the batch and in-flight paths."""
    mo = pycolmap.FeatureMatchingOptions()
    mo.use_gpu = False
    mo.num_threads = int(num_threads)
    mo.max_num_matches = int(conf["matching"]["max_num_matches"])
    mo.sift.max_ratio = float(conf["matching"]["max_ratio"])
    vo = pycolmap.TwoViewGeometryOptions()
    vo.min_num_inliers = int(conf["matching"]["min_num_inliers"])
    return mo, vo


def match_listed(db: Path, pairs_path: Path, conf: dict, num_threads: int = -1) -> None:
    """Match the pairs listed in `pairs_path` (one call: COLMAP batches them over its threads)."""
    mo, vo = matching_options(conf, num_threads)
    po = pycolmap.ImportedPairingOptions()
    po.match_list_path = str(pairs_path)
    pycolmap.match_image_pairs(db, matching_options=mo, pairing_options=po, verification_options=vo,
                               device=pycolmap.Device.cpu)


def match(db: Path, pairs_path: Path, conf: dict) -> dict:
    database = pycolmap.Database.open(db)
    try:
        # Matching again on the same features (a changed matching conf) starts from no matches.
        database.clear_matches()
        database.clear_two_view_geometries()
    finally:
        database.close()
    match_listed(db, pairs_path, conf)
    return {"pairs_matched": True}


def flight_focal_policy(flight: FlightInput, conf: dict) -> FocalPolicy:
    """`focal.focal_policy` for this flight: its camera prior, its layout and its photos' prior heights."""
    ok, pos = flight.local_positions()
    heights = pos[:, 2] if flight.has_gps else None
    return focal_policy(flight.camera.source, flight.camera.known, layout_stretch_leverage_m(flight.layout), heights,
                        conf)


def mapper_options(conf: dict, refine_focal: bool, num_threads: int | None = None):
    """COLMAP's incremental mapper options of the `mapper` conf (batch and in-flight alike)."""
    mc = conf["mapper"]
    opts = pycolmap.IncrementalPipelineOptions()
    opts.min_num_matches = int(mc["min_num_matches"])
    opts.num_threads = int(mc["num_threads"] if num_threads is None else num_threads)
    opts.random_seed = int(mc["random_seed"])
    opts.multiple_models = True
    opts.max_num_models = 5
    opts.extract_colors = True
    opts.ba_refine_focal_length = refine_focal
    opts.ba_refine_principal_point = bool(mc["ba_refine_principal_point"])
    opts.ba_refine_extra_params = bool(mc["ba_refine_extra_params"])
    opts.ba_global_max_num_iterations = int(mc["ba_global_max_num_iterations"])
    opts.ba_local_max_num_iterations = int(mc["ba_local_max_num_iterations"])
    opts.ba_global_frames_ratio = float(mc["ba_global_frames_ratio"])
    opts.ba_global_points_ratio = float(mc["ba_global_points_ratio"])
    opts.ba_local_max_refinements = int(mc["ba_local_max_refinements"])
    opts.ba_global_max_refinements = int(mc["ba_global_max_refinements"])
    opts.mapper.init_min_num_inliers = int(mc["init_min_num_inliers"])
    opts.mapper.abs_pose_refine_focal_length = refine_focal
    return opts


def map_images(db: Path, flight: FlightInput, sfm_dir: Path, conf: dict, say: Progress,
               input_model: Path | None = None, refined: bool = False):
    """(the best model COLMAP grows from the database, {}); with `input_model` (the in-flight one), that
    model continued and refined instead (`resume_model`), with its refinement's record."""
    out = sfm_dir / "mapper"
    if out.exists():
        shutil.rmtree(out)
    out.mkdir(parents=True)
    opts = mapper_options(conf, not flight_focal_policy(flight, conf).fixed)
    n_images = len(flight.images)
    count = MappingCount(n_images, say)
    if input_model is not None:
        return resume_model(db, flight.images_dir, input_model, opts, count, refined)
    recs = pycolmap.incremental_mapping(db, flight.images_dir, out, options=opts,
                                        initial_image_pair_callback=count.new_model, next_image_callback=count.next_image)
    if not recs:
        raise ReconstructionError(
            f"SfM could not start a model from {n_images} photos: no pair of photos shares enough features "
            "(too few photos, too little overlap, or featureless ground)", code="too_few_images",
            details={"images": n_images})
    best = max(recs.values(), key=lambda r: r.num_reg_images())
    return best, {}


def resume_model(db: Path, images_dir: Path, input_model: Path, opts, count: "MappingCount | None" = None,
                 refined: bool = False):
    """(the in-flight model grown by the photos it lacks, then finally refined; the refinement's record).

    `incremental_mapping(input_path=…)` would do the same with two global bundle adjustments more: a
    continued pipeline counts the model's photos from one, so the first photo it adds already passes
    ``ba_global_frames_ratio`` (paper, 74 → 81 photos: 30.8 s against 6.2 s for `extend_model`, side by
    side, same points). The final refinement is the batch path's (`refine_resumed`),
    unless `refined`: the worker ran it on this very database (`inflight_finished`) and no photo was added."""
    rec = pycolmap.Reconstruction(str(input_model))
    before = rec.num_reg_images()
    if count is not None:
        count.resumed(before)
    grown = extend_model(rec, db, opts, on_image=count.next_image if count is not None else None)
    if refined and grown["added"] == 0:
        t0 = time.perf_counter()
        if opts.extract_colors:
            rec.extract_colors_for_all_images(str(images_dir))
        return rec, {"final_ba": True, "by": "inflight worker", "added_photos": 0, "points_after": rec.num_points3D(),
                     "seconds": round(time.perf_counter() - t0, 2), "extend_seconds": grown["seconds"]}
    return rec, {**refine_resumed(rec, db, images_dir, opts, before), "extend_seconds": grown["seconds"]}


def inflight_finished(resume: Resume, feats: dict, matching: dict) -> bool:
    """The worker's final refinement covers this run's database exactly: its state says ``refined``, no
    photo was added after the landing, and the pair list kept every pair it had verified, no more."""
    st = resume.state
    return bool(st.get("refined")) and feats.get("photos") == feats.get("from_inflight") \
        and matching.get("matched_after_landing") == 0 and matching.get("dropped_not_in_list") == 0 \
        and st.get("pairs_verified") == matching.get("matched_in_flight")


def _database_cache(db: Path, opts):
    handle = pycolmap.Database.open(db)
    try:
        cache_opts = pycolmap.DatabaseCacheOptions()
        cache_opts.min_num_matches = int(opts.min_num_matches)
        return pycolmap.DatabaseCache.create(handle, cache_opts)
    finally:
        handle.close()


def extend_model(rec, db: Path, opts, on_image=None, global_ratio: float | None = None,
                 last_global: int | None = None) -> dict:
    """Register the database's photos that `rec` lacks into it, in place, as COLMAP's incremental mapper
    grows a model: the best next photo (``find_next_images``) registered, its points triangulated,
    then the local bundle adjustment around it; again until no photo registers. A global refinement
    runs each time the model grows by `global_ratio` since `last_global` photos (None: never; the
    caller refines at the end); the returned ``last_global`` carries the count to the next call.

    Driven from here rather than by `incremental_mapping(input_path=…)`, whose continuation adjusts the
    whole model twice per call (`resume_model`): on the growing in-flight model that was most of the
    worker's CPU."""
    t0 = time.perf_counter()
    mapper = pycolmap.IncrementalMapper(_database_cache(db, opts))
    mapper.begin_reconstruction(rec)
    mo, tri = opts.get_mapper(), opts.get_triangulation()
    local_ba, global_ba = opts.get_local_bundle_adjustment(), opts.get_global_bundle_adjustment()
    added, refinements = 0, 0
    last_global = max(int(last_global if last_global is not None else rec.num_reg_images()), 1)
    try:
        while True:
            image_id = next((i for i in mapper.find_next_images(mo, False) if mapper.register_next_image(mo, i)), None)
            if image_id is None:
                break
            added += 1
            mapper.triangulate_image(tri, image_id)
            mapper.iterative_local_refinement(opts.ba_local_max_refinements, opts.ba_local_max_refinement_change, mo,
                                              local_ba, tri, image_id)
            if global_ratio is not None and rec.num_reg_images() >= global_ratio * last_global:
                mapper.iterative_global_refinement(opts.ba_global_max_refinements,
                                                   opts.ba_global_max_refinement_change, mo, global_ba, tri)
                mapper.filter_frames(mo)
                last_global, refinements = rec.num_reg_images(), refinements + 1
            if on_image is not None:
                on_image()
    finally:
        mapper.end_reconstruction(False)
    return {"added": added, "global_refinements": refinements, "last_global": last_global,
            "seconds": round(time.perf_counter() - t0, 2)}


def refine_resumed(rec, db: Path, images_dir: Path, opts, registered_before: int) -> dict:
    """The end of a batch mapping, for a model continued from the in-flight one (`resume_model`), and
    the in-flight worker's last step once every photo is down (`inflight.Worker.complete`).

    As COLMAP's final refinement: each photo's correspondences in the final database triangulated
    (the pairs matched after the landing, too), then the iterative global refinement (track completion
    and merging, retriangulation, global BA, filtering) with the mapping's own options, so the focal
    policy is the batch path's."""
    added = rec.num_reg_images() - registered_before
    t0 = time.perf_counter()
    points = rec.num_points3D()
    mapper = pycolmap.IncrementalMapper(_database_cache(db, opts))
    mapper.begin_reconstruction(rec)
    tri, mo = opts.get_triangulation(), opts.get_mapper()
    for image_id in rec.reg_image_ids():
        mapper.triangulate_image(tri, image_id)
    mapper.iterative_global_refinement(opts.ba_global_max_refinements, opts.ba_global_max_refinement_change,
                                       mo, opts.get_global_bundle_adjustment(), tri)
    mapper.filter_frames(mo)
    mapper.end_reconstruction(False)
    if opts.extract_colors:
        rec.extract_colors_for_all_images(str(images_dir))
    return {"final_ba": True, "by": "slopemap", "added_photos": added, "points_before": points,
            "points_after": rec.num_points3D(), "seconds": round(time.perf_counter() - t0, 2)}




class MappingCount:
    """Mapping's progress: the photos in the model being grown, out of all of them.

    COLMAP calls `new_model` when it starts a model from a pair of photos and `next_image` for each photo
    added to it; a model it discards (too small) is followed by a new pair, so counting every call would
    pass the number of photos ("76 registered" of 18). The count restarts with each model."""

    def __init__(self, n_images: int, say: Progress):
        self.n, self.say = max(1, n_images), say
        self.models = self.in_model = 0

    def new_model(self) -> None:
        self.models += 1
        self.in_model = 2
        self._report()

    def resumed(self, registered: int) -> None:
        """Continuing a model that already holds `registered` photos (the in-flight one)."""
        self.models, self.in_model = 1, registered
        self._report()

    def next_image(self) -> None:
        self.in_model = self.in_model + 1 if self.models else 3  # no pair callback seen: the pair plus this one
        self.models = max(self.models, 1)
        self._report()

    def _report(self) -> None:
        shown = min(self.in_model, self.n)
        which = f" (model {self.models})" if self.models > 1 else ""
        self.say("mapping", shown / self.n, f"{shown}/{self.n} photos in the model{which}")


def build_model(db: Path, flight: FlightInput, sfm_dir: Path, conf: dict, say: Progress,
                input_model: Path | None = None, refined: bool = False) -> ModelSummary:
    """Map the photos, check that enough registered, and write the best model to ``sfm/model``."""
    rec, final_ba = map_images(db, flight, sfm_dir, conf, say, input_model, refined)
    n = len(flight.images)
    min_reg = _min_registered(conf)
    reg = rec.num_reg_images()
    frac = float(conf["mapper"]["min_registered_fraction"])
    registered_names = {rec.image(i).name for i in rec.reg_image_ids()}
    unregistered = sorted(im.name for im in flight.images if im.name not in registered_names)
    if reg < min_reg or reg < frac * n:
        raise ReconstructionError(
            f"only {reg} of {n} photos registered in the SfM model (need {max(min_reg, math.ceil(frac * n))}): "
            "too little overlap or texture", code="too_few_registered",
            details={"registered": reg, "images": n, "unregistered": unregistered[:50]})
    model_dir = sfm_dir / "model"
    if model_dir.exists():
        shutil.rmtree(model_dir)
    model_dir.mkdir(parents=True)
    rec.write(model_dir)
    cam = next(iter(rec.cameras.values()))
    camera = {"model": cam.model.name, "width": cam.width, "height": cam.height,
              "params": [float(v) for v in cam.params], "prior": flight.camera.to_json_dict(),
              "focal_change_pct": 100.0 * (cam.mean_focal_length() / flight.camera.focal_px - 1.0),
              "focal_px": float(cam.mean_focal_length()), **flight_focal_policy(flight, conf).to_json_dict()}
    return ModelSummary(reg, n, rec.num_points3D(), float(rec.compute_mean_reprojection_error()),
                        float(rec.compute_mean_track_length()), camera, tuple(unregistered), final_ba)


def _min_registered(conf: dict) -> int:
    return max(int(conf["mapper"]["min_registered_images"]), 2)


def _model_cache(sfm_dir: Path) -> Cached[ModelSummary]:
    def decode(d: dict) -> ModelSummary | None:
        if not (sfm_dir / "model" / "cameras.bin").exists():
            return None
        return ModelSummary(**{**d, "unregistered": tuple(d["unregistered"])})

    return Cached(sfm_dir / "mapping.json", lambda m: dict(m.__dict__, unregistered=list(m.unregistered)), decode)


def _file_cache(record: Path, needs: Path) -> Cached[dict]:
    """A stage whose result is a small dict, valid while the file it made (`needs`) is there."""
    return Cached(record, dict, lambda d: d if needs.exists() else None)


# -- resuming the in-flight model ---------------------------------------------------------------------

def find_inflight(conf: dict, flight: FlightInput, inflight_dir: Path | None) -> Resume | str:
    """The in-flight state this run may start from, or why not (then the batch path runs)."""
    if inflight_dir is None or not conf["inflight"]["resume"]:
        return "not asked for (no in-flight folder, or inflight.resume is false)"
    key = state_key(conf, flight.camera, flight_focal_policy(flight, conf).fixed)
    return find_resume(inflight_dir, key, [im.name for im in flight.images], flight.camera,
                       int(conf["inflight"]["min_registered_to_resume"]))


def extract_resumed(flight: FlightInput, db: Path, conf: dict, cache: FeatureCache, say: Progress,
                    resume: Resume) -> dict:
    """`extract`, starting from a copy of the in-flight database: only the photos it lacks are added
    (their ids follow the in-flight ones, which the in-flight model refers to)."""
    resume.db.copy_to(db)
    have = set(resume.in_db)
    missing = [im.name for im in flight.images if im.name not in have]
    feats, hits = extract_all([flight.images_dir / n for n in missing], conf["features"], cache,
                              workers=int(conf["features"]["num_threads"])) if missing else ({}, 0)
    InflightDb(db, flight.images_dir, flight.camera).add(missing, feats)
    _write_pose_priors(db, flight)
    say("features", 1.0, f"{len(have)} photos from the in-flight database, {len(missing)} added")
    handle = pycolmap.Database.open(db)
    try:
        kps = [handle.num_keypoints_for_image(im.image_id) for im in handle.read_all_images()]
    finally:
        handle.close()
    # The in-flight photos' features were described during the flight too: they count as from the cache.
    return {"photos": len(flight.images), "from_cache": hits + len(have), "extracted": len(missing) - hits,
            "from_inflight": len(have), "keypoints_mean": round(sum(kps) / max(1, len(kps)), 1)}


def match_resumed(db: Path, pairs_path: Path, conf: dict, flight: FlightInput) -> dict:
    """`match` on the resumed database: the batch path's pairs exactly — those matched in flight are
    kept, those outside the list dropped, the rest matched now in one call."""
    idb = InflightDb(db, flight.images_dir, flight.camera)
    wanted = {tuple(sorted(line.split())) for line in pairs_path.read_text().splitlines() if line.strip()}
    verified, raw = idb.pairs()
    extra = (verified | raw) - wanted
    idb.drop(extra)
    n = idb.match(sorted(wanted), conf, int(conf["mapper"]["num_threads"]))
    return {"pairs_matched": True, "matched_in_flight": len(verified & wanted), "matched_after_landing": n,
            "dropped_not_in_list": len(extra)}


def _sfm_stages(conf, flight, sfm_dir, stages, cache, resume) -> tuple[dict, dict, dict, ModelSummary]:
    db, pairs_path = sfm_dir / "database.db", sfm_dir / "pairs.txt"
    images = [im.name for im in flight.images]
    used = isinstance(resume, Resume)
    origin = {"key": resume.state["key"], "in_db": list(resume.in_db), "registered": list(resume.registered)} \
        if used else None
    feats = stages.run("sfm.features", (lambda: extract_resumed(flight, db, conf, cache, stages.say, resume)) if used
                       else (lambda: extract(flight, db, conf, cache, stages.say)),
                       key={"features": conf["features"], "camera": conf["camera"],
                            "cam": flight.camera.to_json_dict(), "images": images, "inflight": origin},
                       cache=_file_cache(sfm_dir / "features.json", db))
    pairs = stages.run("sfm.pairs", lambda: make_pairs(flight, pairs_path, conf),
                       key={"pairs": conf["pairs"], "images": images},
                       cache=_file_cache(sfm_dir / "pairs.json", pairs_path))
    if pairs["pairs"] == 0:
        raise ReconstructionError("no image pairs to match (photos' footprints do not overlap)",
                                  code="too_few_images")
    matching = stages.run("sfm.matching", (lambda: match_resumed(db, pairs_path, conf, flight)) if used
                          else (lambda: match(db, pairs_path, conf)),
                          key={"features": stages.stamp("sfm.features"), "pairs": stages.stamp("sfm.pairs"),
                               "matching": conf["matching"]},
                          cache=_file_cache(sfm_dir / "matching.json", db))
    refined = used and inflight_finished(resume, feats, matching)
    model = stages.run("sfm.mapping", lambda: build_model(db, flight, sfm_dir, conf, stages.say,
                                                          resume.model if used else None, refined),
                       key={"matching": stages.stamp("sfm.matching"), "mapper": conf["mapper"],
                            "camera": conf["camera"], "cam": flight.camera.to_json_dict(),
                            "focal": flight_focal_policy(flight, conf).to_json_dict()},
                       cache=_model_cache(sfm_dir))
    return feats, pairs, matching, model


def _inflight_report(resume: Resume | str, feats: dict, matching: dict, model: ModelSummary, timings: dict) -> dict:
    if not isinstance(resume, Resume):
        return {"used": False, "reason": resume}
    return {"used": True, "reason": "in-flight state matches this run's settings and camera prior",
            "photos_in_flight_db": len(resume.in_db), "registered_in_flight": len(resume.registered),
            "added_after_landing": feats.get("photos", 0) - feats.get("from_inflight", 0),
            "pairs_matched_in_flight": matching.get("matched_in_flight"),
            "pairs_matched_after_landing": matching.get("matched_after_landing"),
            "final_ba": bool(model.final_ba.get("final_ba")), "refinement": model.final_ba,
            "seconds": round(sum(timings.values()), 2)}


def run(conf: dict, flight: FlightInput, workdir: Path, stages: StageRunner,
        feature_cache: Path | None = None, inflight_dir: Path | None = None) -> SfmResult:
    """SfM as four cached stages (features → pairs → matching → mapping) under ``workdir/sfm``.

    Raises `ReconstructionError` when too few photos register. `feature_cache`: the
    `features.FeatureCache` folder to take (and leave) each photo's features in. `inflight_dir`: the
    daemon's in-flight state (`inflight_sfm`); when its key is this run's, the stages start from its
    database and model, and the set of matched pairs is still the batch path's."""
    sfm_dir = Path(workdir) / "sfm"
    sfm_dir.mkdir(parents=True, exist_ok=True)
    n = len(flight.images)
    if n < _min_registered(conf):
        raise ReconstructionError(f"{n} usable photo(s): SfM needs at least {_min_registered(conf)}",
                                  code="too_few_images", details={"images": n})
    cache = FeatureCache(feature_cache if feature_cache is not None else sfm_dir / "features")
    resume = find_inflight(conf, flight, inflight_dir)
    if not isinstance(resume, Resume):
        log.info("in-flight model not used: %s", resume)
    with stages.timed("sfm"):
        feats, pairs, matching, model = _sfm_stages(conf, flight, sfm_dir, stages, cache, resume)
    steps = ("features", "pairs", "matching", "mapping")
    timings = {s: stages.timings_s[f"sfm.{s}"] for s in steps}
    return SfmResult(sfm_dir / "model", sfm_dir / "database.db", model.registered, model.images, model.points,
                     model.mean_reproj_px, model.mean_track_length, pairs["pairs"], pairs["method"], model.camera,
                     timings, [s for s in steps if f"sfm.{s}" in stages.skipped_stages], list(model.unregistered),
                     feats, _inflight_report(resume, feats, matching, model, timings))
