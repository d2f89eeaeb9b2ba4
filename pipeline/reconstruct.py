"""SfM for nadir survey photos with pycolmap (4.2): features → pairs → matches → incremental mapping.

Each step writes its output under ``workdir/sfm/`` and is skipped when that output exists (hloc style):
``database.db`` with a ``features.done`` marker, ``pairs.txt``, ``matches.done``, and the model in
``model/`` with ``summary.json``. The camera is shared by all photos (one drone camera), initialised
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

import json
import logging
import math
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from .errors import ReconstructionError
from .source import FlightInput

log = logging.getLogger(__name__)

__all__ = ["SfmResult", "footprint_pairs", "reconstruct", "sequential_pairs"]

Progress = Callable[[str, float, str], None]
"""progress(stage, fraction 0..1, message)."""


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

    def to_json_dict(self) -> dict:
        d = dict(self.__dict__)
        d["model_dir"] = str(self.model_dir)
        d["database"] = str(self.database)
        return d

    def load(self):
        import pycolmap

        return pycolmap.Reconstruction(str(self.model_dir))


# -- pairs ------------------------------------------------------------------------------------------

def _optical_axes(images, fallback_down: bool = True) -> np.ndarray:
    """World (x north, y west, z up) direction of each photo's optical axis, from the capture quaternion."""
    from ..core.rotations import quaternion_to_matrix

    r_world_ned = np.diag([1.0, -1.0, -1.0])
    out = []
    for im in images:
        if im.q_wxyz is None or not all(math.isfinite(v) for v in im.q_wxyz) or sum(v * v for v in im.q_wxyz) < 0.5:
            out.append([0.0, 0.0, -1.0])
            continue
        # The camera body's x axis is the optical axis (MAVLink camera convention).
        axis = r_world_ned @ quaternion_to_matrix(*im.q_wxyz) @ np.array([1.0, 0.0, 0.0])
        out.append(axis)
    return np.asarray(out, dtype=float)


def footprint_pairs(flight: FlightInput, focal_px: float, width: int, height: int, *,
                    min_overlap: float = 0.15, max_neighbors: int = 20, ground_depth_m: float = 20.0
                    ) -> list[tuple[str, str]]:
    ok, pos = flight.local_positions()
    imgs = [im for im, g in zip(flight.images, ok) if g]
    if len(imgs) < 2:
        return []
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


def extract(flight: FlightInput, sfm_dir: Path, conf: dict, cache_dir: Path | None = None,
            progress: Progress | None = None) -> tuple[Path, bool, dict]:
    """The database with every photo's features: from the feature cache (the daemon fills it while the
    UAV flies) where it has them, extracted here in parallel where not."""
    import pycolmap

    from .features import FeatureCache, extract_all, write_database

    db = sfm_dir / "database.db"
    done = sfm_dir / "features.done"
    if done.exists() and db.exists():
        try:
            info = json.loads(done.read_text())
        except ValueError:
            info = {}
        return db, True, info if isinstance(info, dict) else {}
    if db.exists():
        db.unlink()
    names = [im.name for im in flight.images]
    cache = FeatureCache(cache_dir if cache_dir is not None else sfm_dir / "features")
    workers = int(conf["features"]["num_threads"])

    def tick(i: int, n: int) -> None:
        if progress and (i == n or i % 5 == 0):
            progress("features", i / n, f"{i}/{n} photos")

    feats, hits = extract_all([flight.images_dir / n for n in names], conf["features"], cache,
                              workers=workers, progress=tick)
    reader = pycolmap.ImageReaderOptions()
    reader.camera_model = flight.camera.model
    reader.camera_params = _camera_params_str(flight.camera.params)
    write_database(db, flight.images_dir, names, feats, reader)
    _write_pose_priors(db, flight)
    info = {"photos": len(names), "from_cache": hits, "extracted": len(names) - hits,
            "keypoints_mean": round(sum(len(f) for f in feats.values()) / max(1, len(feats)), 1)}
    done.write_text(json.dumps(info) + "\n")
    return db, False, info


def _write_pose_priors(db_path: Path, flight: FlightInput) -> None:
    """GPS positions as COLMAP pose priors (local metric frame), for COLMAP's own spatial tools."""
    import pycolmap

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


def make_pairs(flight: FlightInput, sfm_dir: Path, conf: dict) -> tuple[Path, str, int, bool]:
    path = sfm_dir / "pairs.txt"
    meta = sfm_dir / "pairs.json"
    if path.exists() and meta.exists():
        m = json.loads(meta.read_text())
        return path, m["method"], m["pairs"], True
    pc = conf["pairs"]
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
    path.write_text("".join(f"{a} {b}\n" for a, b in pairs))
    meta.write_text(json.dumps({"method": method, "pairs": len(pairs)}))
    return path, method, len(pairs), False


def match(db: Path, pairs_path: Path, sfm_dir: Path, conf: dict) -> bool:
    import pycolmap

    done = sfm_dir / "matches.done"
    if done.exists():
        return True
    mo = pycolmap.FeatureMatchingOptions()
    mo.use_gpu = False
    mo.max_num_matches = int(conf["matching"]["max_num_matches"])
    mo.sift.max_ratio = float(conf["matching"]["max_ratio"])
    vo = pycolmap.TwoViewGeometryOptions()
    vo.min_num_inliers = int(conf["matching"]["min_num_inliers"])
    po = pycolmap.ImportedPairingOptions()
    po.match_list_path = str(pairs_path)
    pycolmap.match_image_pairs(db, matching_options=mo, pairing_options=po, verification_options=vo,
                               device=pycolmap.Device.cpu)
    done.write_text("ok\n")
    return False


def map_images(db: Path, flight: FlightInput, sfm_dir: Path, conf: dict, progress: Progress | None = None):
    import pycolmap

    mc = conf["mapper"]
    out = sfm_dir / "mapper"
    if out.exists():
        shutil.rmtree(out)
    out.mkdir(parents=True)
    opts = pycolmap.IncrementalPipelineOptions()
    opts.min_num_matches = int(mc["min_num_matches"])
    opts.num_threads = int(mc["num_threads"])
    opts.random_seed = int(mc["random_seed"])
    opts.multiple_models = True
    opts.max_num_models = 5
    opts.extract_colors = True
    known = flight.camera.known
    refine = bool(mc["ba_refine_focal_length"]) and (not known or bool(conf["camera"]["refine_known"]))
    opts.ba_refine_focal_length = refine
    opts.ba_refine_principal_point = bool(mc["ba_refine_principal_point"])
    opts.ba_refine_extra_params = bool(mc["ba_refine_extra_params"])
    opts.ba_global_max_num_iterations = int(mc["ba_global_max_num_iterations"])
    opts.ba_local_max_num_iterations = int(mc["ba_local_max_num_iterations"])
    opts.ba_global_frames_ratio = float(mc["ba_global_frames_ratio"])
    opts.ba_global_points_ratio = float(mc["ba_global_points_ratio"])
    opts.ba_local_max_refinements = int(mc["ba_local_max_refinements"])
    opts.ba_global_max_refinements = int(mc["ba_global_max_refinements"])
    opts.mapper.init_min_num_inliers = int(mc["init_min_num_inliers"])
    opts.mapper.abs_pose_refine_focal_length = refine
    n_images = len(flight.images)
    count = [0]

    def next_image():
        count[0] += 1
        if progress:
            progress("mapping", min(1.0, count[0] / max(1, n_images)), f"{count[0]} images registered")

    recs = pycolmap.incremental_mapping(db, flight.images_dir, out, options=opts, next_image_callback=next_image)
    if not recs:
        raise ReconstructionError(
            f"SfM could not start a model from {n_images} photos: no pair of photos shares enough features "
            "(too few photos, too little overlap, or featureless ground)", code="too_few_images",
            details={"images": n_images})
    best = max(recs.values(), key=lambda r: r.num_reg_images())
    return best


def reconstruct(flight: FlightInput, workdir: Path, conf: dict, progress: Progress | None = None,
                feature_cache: Path | None = None) -> SfmResult:
    """Run (or resume) SfM; raises `ReconstructionError` when too few photos register.

    `feature_cache`: a `features.FeatureCache` folder to take (and leave) each photo's features in."""
    import pycolmap

    sfm_dir = Path(workdir) / "sfm"
    sfm_dir.mkdir(parents=True, exist_ok=True)
    model_dir = sfm_dir / "model"
    summary = sfm_dir / "summary.json"
    if summary.exists() and (model_dir / "cameras.bin").exists():
        d = json.loads(summary.read_text())
        d["model_dir"], d["database"] = Path(d["model_dir"]), Path(d["database"])
        r = SfmResult(**d)
        r.skipped_stages = ["features", "pairs", "matching", "mapping"]
        return r
    n = len(flight.images)
    min_reg = max(int(conf["mapper"]["min_registered_images"]), 2)
    if n < min_reg:
        raise ReconstructionError(f"{n} usable photo(s): SfM needs at least {min_reg}", code="too_few_images",
                                  details={"images": n})
    timings, skipped = {}, []

    def stage(name, fn):
        if progress:
            progress(name, 0.0, "")
        t0 = time.perf_counter()
        out = fn()
        timings[name] = round(time.perf_counter() - t0, 3)
        if progress:
            progress(name, 1.0, f"{timings[name]:.1f} s")
        return out

    db, sk, feature_info = stage("features", lambda: extract(flight, sfm_dir, conf, feature_cache, progress))
    if sk:
        skipped.append("features")
    pairs_path, method, npairs, sk = stage("pairs", lambda: make_pairs(flight, sfm_dir, conf))
    if sk:
        skipped.append("pairs")
    if npairs == 0:
        raise ReconstructionError("no image pairs to match (photos' footprints do not overlap)", code="too_few_images")
    if stage("matching", lambda: match(db, pairs_path, sfm_dir, conf)):
        skipped.append("matching")
    rec = stage("mapping", lambda: map_images(db, flight, sfm_dir, conf, progress))
    reg = rec.num_reg_images()
    frac = float(conf["mapper"]["min_registered_fraction"])
    registered_names = {rec.image(i).name for i in rec.reg_image_ids()}
    unregistered = sorted(im.name for im in flight.images if im.name not in registered_names)
    if reg < min_reg or reg < frac * n:
        raise ReconstructionError(
            f"only {reg} of {n} photos registered in the SfM model (need {max(min_reg, math.ceil(frac * n))}): "
            "too little overlap or texture", code="too_few_registered",
            details={"registered": reg, "images": n, "unregistered": unregistered[:50]})
    if model_dir.exists():
        shutil.rmtree(model_dir)
    model_dir.mkdir(parents=True)
    rec.write(model_dir)
    cam = next(iter(rec.cameras.values()))
    result = SfmResult(model_dir, db, reg, n, rec.num_points3D(), float(rec.compute_mean_reprojection_error()),
                       float(rec.compute_mean_track_length()), npairs, method,
                       {"model": cam.model.name, "width": cam.width, "height": cam.height,
                        "params": [float(v) for v in cam.params], "prior": flight.camera.to_json_dict(),
                        "focal_change_pct": 100.0 * (cam.mean_focal_length() / flight.camera.focal_px - 1.0)},
                       timings, skipped, unregistered, feature_info)
    summary.write_text(json.dumps(result.to_json_dict(), indent=1))
    return result
