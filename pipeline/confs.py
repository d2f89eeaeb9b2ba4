"""Named pipeline presets, as data (hloc style): `CONFS["fast"]`, `CONFS["accurate"]`.

`get_conf(name, overrides)` returns a deep copy with overrides merged in, so a caller can change
one value (``{"terrain": {"cell_m": 0.5}}``) without restating a preset.
"""

from __future__ import annotations

import copy
import math
from typing import Any

from ..core.images import DEFAULT_MAX_PIXELS
from .errors import InputError

_BASE: dict[str, Any] = {
    "features": {
        # Long side of the image features are extracted on. Survey photos are far larger than SfM
        # needs, and the markers are detected on the full-size photos anyway. On the paper flight
        # (1600 × 1200) 1280 described 27 % faster than 1600 with the same gauge and slope errors, and
        # 1024 (with 1200 features, below) 0.34 CPU s a photo instead of 0.60 at 1280 (bench/README.md).
        "max_image_size": 1024,
        # SIFT keeps up to this many keypoints (each may carry two orientations: paper photos give
        # ~1.8 descriptors per keypoint). Matching costs grow with the square of it and bundle
        # adjustment with the points it makes. On the paper flight, processed twice side by side,
        # 1200 at 1024 px against 2048 at 1280 px: features 20.0 s / 27.8 s, matching 10.1 / 18.6 s,
        # mapping 19.4 / 32.4 s, with the same gauge (≤ 0.048 % / ≤ 0.041 %) and slope (+0.062° /
        # +0.054°) errors; on paper-12mp the same errors too (≤ 0.047 %, +0.132° / ≤ 0.040 %, +0.140°).
        # The in-flight worker then keeps up with the photos on fewer cores.
        "max_num_features": 1200,
        # SIFT on the 2× upsampled image (-1) finds several times more features on small photos but
        # costs ~5× the time; "auto": -1 below 1000 px on the long side, else 0.
        "first_octave": "auto",
        "num_threads": -1,              # extraction processes; -1: one per core
    },
    "pairs": {
        # GPS priors → pairs whose ground footprints overlap (hloc's pairs_from_poses, for nadir
        # photos); without priors: sequential for large sets, exhaustive up to `exhaustive_max`.
        "min_footprint_overlap": 0.15,
        # Partners per photo, best footprint overlap first. On the paper flight 12 gives 622 pairs
        # instead of 933 (20), a quarter less matching, every photo registered, the same accuracy.
        "max_neighbors": 12,
        "sequential_overlap": 8,
        "exhaustive_max": 40,
        "ground_depth_fallback_m": 20.0,
    },
    "matching": {"max_ratio": 0.8, "max_num_matches": 8192, "min_num_inliers": 15},
    "mapper": {
        "min_num_matches": 15,
        "ba_refine_focal_length": True,
        "ba_refine_principal_point": False,
        "ba_refine_extra_params": True,
        "init_min_num_inliers": 100,
        "ba_global_max_num_iterations": 50,
        "ba_local_max_num_iterations": 10,
        # Global BA each time the model grows by this factor (COLMAP: 1.1). Local BA keeps the growing
        # model in shape between them and a final global BA always runs: on the paper flight 2.0 maps
        # in 66 s instead of 142 s with the same points and reprojection error (bench/README.md).
        "ba_global_frames_ratio": 2.0,
        "ba_global_points_ratio": 2.0,
        # Re-runs of BA after filtering outliers (COLMAP: 2 local, 5 global). 1 and 2 map the paper
        # flight 15 % faster with the same points and reprojection error.
        "ba_local_max_refinements": 1,
        "ba_global_max_refinements": 2,
        "num_threads": -1,
        "random_seed": 0,
        "min_registered_images": 3,
        "min_registered_fraction": 0.5,
    },
    "inflight": {
        # The daemon's in-flight worker (`pipeline/inflight.py`) and the pipeline resuming its model.
        # Grow the model every this many new photos: each growth reads the matches from the database
        # (0.1-0.5 s) and registers the new photos with local BA (`reconstruct.extend_model`); fewer
        # growths cost less CPU, more keep the preview fresh and leave fewer photos to register after
        # the landing.
        "map_every": 6,
        # While photos wait (the worker fell behind), grow only every this many: the worker catches up on
        # matching first.
        "map_every_busy": 18,
        # In flight, a global refinement each time the model grows by this factor (the batch mapper's
        # `mapper.ba_global_frames_ratio` is 2.0): local BA keeps the growing model in shape, and the
        # final refinement over every photo runs anyway once they are all down (`Worker.complete`).
        "ba_global_frames_ratio": 4.0,
        # Which footprint pairs to match during the flight. Early in a flight a photo's partners include
        # weak ones that later photos push out of the final list (paper: 886 matched in flight, 622 in
        # the list): match at once only the pairs among the first `match_rank` partners of either photo,
        # and the others once they are still wanted `match_after` photos later; the rest after the
        # landing, if the final list has them. 0: every pair at once.
        "match_rank": 4,
        "match_after": 15,
        # While no photo waits, the worker matches this many of the waiting pairs at a time (oldest
        # first): idle CPU in flight instead of matching after the landing. 0: never.
        "idle_batch": 8,
        # The first model needs a pair with enough inliers and a third view; fewer photos rarely start one.
        "min_photos_to_map": 6,
        # Threads of the worker's matcher and mapper: it runs at nice 10 beside the recorder, never
        # more than the two cores of the edge computer.
        "num_threads": 2,
        # After the landing, start from the in-flight model (same key) instead of the batch path.
        "resume": True,
        # An in-flight model with fewer registered photos is not worth resuming: batch is as fast.
        "min_registered_to_resume": 6,
    },
    "camera": {
        # Model used when intrinsics are estimated; OPENCV when a calibration gives k1,k2,p1,p2.
        "model": "OPENCV",
        # A calibration (camera file, the record's, DJI XMP) gives f: kept fixed in BA unless
        # refine_known is set. A nominal focal (EXIF, CAMERA_INFORMATION: the marked lens value) is
        # refined where side-face markers (or camera heights finer than the nominal's own error) check
        # the vertical stretch it trades with, and fixed otherwise: `focal.focal_policy`.
        "refine_known": False,
    },
    "gravity_stretch": {
        # The focal-length trap: for nadir photos f and the depth scale trade off, so a wrong f
        # stretches the map vertically and tilts every slope. Camera heights from the GPS/baro
        # priors (two flying heights) measure that stretch; it is removed when significant.
        "enabled": True,
        "min_height_span_m": 5.0,
        "min_images": 6,
        "apply_min_sigma": 3.0,
        "max_abs_stretch": 0.15,
        # Markers' height over the ground around the machine (needs the layout's ground_z_m, or
        # markers.ground_z_m here): inner and outer margin of the ground ring around the footprint.
        "ground_ring_m": [0.4, 3.0],
        "prior_vertical_sigma_m": 2.0,
        # Markers at different heights on the machine (side faces) measure the stretch directly; markers
        # in one plane do not, however the machine tilts them (`correct.stretch_leverage_m`: a tilted
        # plane of top markers gives ~0.01 m, side faces 0.2–0.6 m).
        "min_marker_stretch_leverage_m": 0.1,
        "min_marker_stretch": 0.005,
    },
    "markers": {
        # Long side markers are searched on, the corners then refined on the full-size photo
        # (cornerSubPix). 0: search at full size. On rendered 4000 × 3000 paper photos 2000 found the
        # same markers, corners within 0.005 px, 0.37 s instead of 0.51 s per photo with the decode
        # (bench/markers.py); on the tiny photos a smaller search loses the smallest tags (152 corners
        # of 188) at the same accuracy against the truth. Full size costs half a second a photo during
        # the flight (the in-flight worker's marker cache), nothing after it: kept.
        "detect_max_image_size": 0,
        "min_views": 2,
        "preferred_views": 3,
        "max_reproj_px": 2.0,
        "inlier_threshold_m": 0.03,
        "inlier_threshold_rel": 0.01,
        "min_markers": 2,
        "ground_z_m": None,             # the layout's ground_z_m wins when it has one
    },
    "terrain": {
        "cell_m": 0.25,
        "slope_window_m": 1.5,
        "min_points_per_cell": 1,
        "climb_limit_deg": 20.0,
        "caution_fraction": 0.75,
        "max_points_ply": 2_000_000,
        "machine_margin_m": 0.6,
        "stray_point_m": 1.0,
        # Empty cells inside the footprint with measured neighbours this close are interpolated
        # (confidence band 1); slope and traversability use measured cells only.
        "fill_holes_m": 0.5,
        # The footprint coverage is counted in: cells seen by at least this many registered photos.
        "footprint_min_views": 2,
    },
    "dense": {
        # Dense ground points from pairs of registered photos (pipeline/dense.py), CPU only: the
        # sparse SfM points of a 12-megapixel survey fill a fraction of the DEM's cells.
        "enabled": True,
        # Long side of the photos the matcher runs on: `cell_px` pixels across a DEM cell at the
        # median flying height, within [min_image_size, max_image_size]. Brighton (4000 px from 46 m):
        # 1485 px, 91 % of its footprint measured (4 px per cell: 990 px, 86 %); the paper flight
        # (1600 px from 19 m): 671 px, the same accuracy as without the dense points (bench/README.md).
        "cell_px": 6.0,
        "min_image_size": 320,
        "max_image_size": 1600,
        "partners": 5,                  # candidate partners per photo (most shared SfM points first)
        "max_pairs": 40,                # pairs densified at most (greedy cover of the footprint)
        "cover_times": 4,               # each footprint cell wanted from this many pairs (agreement)
        "min_gain_fraction": 0.01,      # stop adding pairs that add fewer new cells than this
        "min_shared_points": 30,
        "min_angle_deg": 3.0,           # triangulation angle
        "max_reproj_px": 1.0,           # in both photos, at max_image_size
        "max_lr_px": 2,                 # SGBM left-right consistency (disp12MaxDiff)
        "uniqueness": 5,                # SGBM uniqueness ratio [%]
        "block_px": 5,
        "speckle_window_px": 0,         # SGBM drops disparity blobs smaller than this (0: keeps them)
        "disparity_margin_px": 16.0,    # beyond the SfM points' disparities
        "max_disparities": 256,
        "min_texture": 1.0,             # grey-level standard deviation in 7 × 7 pixels
        "sample_step_px": 2,
        "agree_m": 0.2,                 # pairs' heights in a cell within this of their median,
        "rough_sigma": 3.0,             # or within this many robust sigmas of the local spread
        "min_pairs": 1,
    },
    "change": {
        # A new flight against the site's previous map (pipeline/align.py, pipeline/change.py).
        # A cell changed where |new - old| >= max(min_detectable_m, k_sigma * sqrt(s_old² + s_new² + s_align²)):
        # 3 sigma keeps noise-only pairs under 1 % of cells flagged; 10 cm is the change a crew asks about.
        "k_sigma": 3.0,
        "min_detectable_m": 0.10,
        # A region found at the threshold grows into its same-signed neighbours above this many sigmas,
        # so a pit's or mound's shallow skirt counts in its volume instead of being cut off at 10 cm.
        "grow_k_sigma": 2.0,
        "min_region_m2": 0.5,           # smaller changed blobs are noise or stray points, not earthworks
        # A region's volume sums the DoD (signed) over the region and the unchanged cells this close to
        # it: the skirt under the threshold holds earth too, and its noise cancels in the sum.
        "volume_skirt_m": 0.5,
        # A slope crossing the climb limit counts when it also steepened by this much: ground already near
        # the limit flips across it with either map's noise.
        "min_slope_change_deg": 3.0,
        # Height sigma of a cell by the DEM's confidence band where the map gives no per-cell sigma (or
        # as its floor): dense stereo points, SfM points only, interpolated from neighbours.
        "sigma_dense_m": 0.02,
        "sigma_sparse_m": 0.04,
        "sigma_interpolated_m": 0.08,
        # Alignment is refused beyond these: the 5 cm RMS target on stable ground; a map half changed,
        # or overlapping the old one by less than a third, has too little common ground to trust.
        "max_rms_m": 0.05,
        "min_stable_fraction": 0.5,
        "min_overlap_fraction": 0.3,
        # The terrain alignment's RMS is taken over every compared cell but gross changes (|dh| at
        # least gross_change_m): the cells within min_detectable_m alone hide a slide's 10-25 cm misfits.
        "gross_change_m": 0.25,
        # Machine still (the frames coincide, markers align): the IMU's roll/pitch agree within
        # 3 sigma of their own means' sigmas (at least still_tilt_deg), the yaw within still_yaw_deg
        # (a compass: degrees of noise), the marker corners within still_marker_m, the GPS origins
        # within still_gps_m (GPS-placed origins wander by a metre or two).
        "still_tilt_deg": 0.2,
        "still_yaw_deg": 3.0,
        "still_marker_m": 0.05,
        "still_gps_m": 2.0,
        # Terrain ICP (new cloud, point-to-plane, against the old DEM): points used, iterations,
        # trimmed fractions kept per stage (coarse to fine), the step that counts as converged, and the
        # weakest direction's share of the strongest (below it the ground is too flat to fix x, y, yaw).
        "icp_max_points": 20000,
        "icp_max_iterations": 60,
        "icp_trim": [0.9, 0.8, 0.7],
        "icp_converged_m": 0.0001,
        "icp_min_conditioning": 0.0005,
        # No GPS and the machine moved: a grid search over translation (± coarse_search_m) and yaw
        # (± coarse_yaw_deg) seeds the ICP; the compass keeps both maps' yaw within a few degrees.
        "coarse_search_m": 5.0,
        "coarse_step_m": 0.5,
        "coarse_yaw_deg": 12.0,
        "coarse_yaw_step_deg": 3.0,
        "coarse_points": 800,
        # The seed is placed on the ground's relief (height less its mean over relief_window_m): on a
        # sloped site the heights alone fix only z and the tilt, the pits, mounds and ruts fix x, y and
        # yaw. A cell's relief mismatch counts at most relief_cap_m (changed ground does not pull).
        "relief_window_m": 2.0,
        "relief_cap_m": 0.1,
    },
    "products": {"picture_max_px": 1200},
    # Photos whose header claims more pixels are refused before decoding (core/images.py says why 160 MP).
    "input": {"max_pixels": DEFAULT_MAX_PIXELS},
}

CONFS: dict[str, dict[str, Any]] = {
    "fast": copy.deepcopy(_BASE),
    "accurate": copy.deepcopy(_BASE),
}
CONFS["accurate"]["features"].update(max_image_size=2400, max_num_features=8192)
CONFS["accurate"]["pairs"].update(max_neighbors=30, min_footprint_overlap=0.1)
CONFS["accurate"]["mapper"].update(ba_global_max_num_iterations=100, ba_local_max_num_iterations=40,
                                   ba_global_frames_ratio=1.1, ba_global_points_ratio=1.1,
                                   ba_local_max_refinements=2, ba_global_max_refinements=5)
CONFS["accurate"]["terrain"].update(cell_m=0.2)


def _merge(base: dict, over: dict, path: str) -> None:
    for k, v in over.items():
        if k not in base:
            raise InputError(f"pipeline conf: unknown key {path}{k!r}", code="bad_conf")
        if isinstance(base[k], dict):
            if not isinstance(v, dict):
                raise InputError(f"pipeline conf: {path}{k} must be a table", code="bad_conf")
            _merge(base[k], v, f"{path}{k}.")
        else:
            base[k] = _checked(base[k], v, f"{path}{k}")


def _checked(default, v, key: str):
    """An override of a boolean or a number must be one too (finite; whole where the default is), and
    within the key's range (`_range_problem`): a zero cell size or a negative feature count would
    otherwise surface later as an OverflowError or a "negative dimensions" traceback."""
    number = lambda x: isinstance(x, (int, float)) and not isinstance(x, bool)  # noqa: E731
    if key == "features.first_octave":
        if v != "auto" and not (number(v) and v == int(v) and -1 <= v <= 4):
            raise InputError(f"pipeline conf: {key}: expected \"auto\" or a whole number -1..4, got {v!r}",
                             code="bad_conf")
        return v if v == "auto" else int(v)
    if isinstance(default, bool) and not isinstance(v, bool):
        raise InputError(f"pipeline conf: {key}: expected true or false, got {v!r}", code="bad_conf")
    if number(default) and not (number(v) and math.isfinite(v) and (isinstance(default, float) or v == int(v))):
        kind = "a whole number" if isinstance(default, int) else "a finite number"
        raise InputError(f"pipeline conf: {key}: expected {kind}, got {v!r}", code="bad_conf")
    if number(default) and (why := _range_problem(key, v, isinstance(default, int))) is not None:
        raise InputError(f"pipeline conf: {key}: {why}, got {v!r}", code="bad_conf")
    return int(v) if isinstance(default, int) and not isinstance(default, bool) else v


_FRACTIONS = {"pairs.min_footprint_overlap", "matching.max_ratio", "mapper.min_registered_fraction",
              "terrain.caution_fraction", "dense.min_gain_fraction", "change.min_stable_fraction",
              "change.min_overlap_fraction"}
"""Keys that are fractions: within 0..1."""
_ZERO_ALLOWED = {"markers.detect_max_image_size", "mapper.random_seed", "terrain.machine_margin_m",
                 "terrain.fill_holes_m", "dense.speckle_window_px", "dense.disparity_margin_px",
                 "dense.min_texture", "dense.max_lr_px", "dense.uniqueness"}
"""Keys where 0 means something (off, none, full size); every other number must be positive."""
_THREADS = {"features.num_threads", "mapper.num_threads"}
_OWN_SECTIONS = ("camera.", "gravity_stretch.")
"""Sections whose values are checked where they are used (pipeline/correction.py, intrinsics)."""


def _range_problem(key: str, v: float, whole: bool) -> str | None:
    """Why `v` is out of range for `key` (None when it is in range); `whole`: a count."""
    if key.startswith(_OWN_SECTIONS):
        return None
    if key in _FRACTIONS:
        return None if 0.0 <= v <= 1.0 else "expected a fraction within 0..1"
    if key in _THREADS:
        return None if v == -1 or v >= 1 else "expected -1 (one per core) or at least 1"
    if key == "terrain.climb_limit_deg":
        return None if 0 < v < 90 else "expected an angle within (0, 90) degrees"
    if key == "terrain.cell_m":
        return None if v >= 0.01 else "expected a DEM cell of at least 0.01 m"
    if key in _ZERO_ALLOWED:
        return None if v >= 0 else "expected zero or more"
    if whole:
        return None if v >= 1 else "expected at least 1"
    return None if v > 0 else "expected a positive number"


def get_conf(name: str = "fast", overrides: dict | None = None) -> dict[str, Any]:
    if name not in CONFS:
        raise InputError(f"pipeline conf: unknown preset {name!r} (expected one of {sorted(CONFS)})",
                         code="bad_conf")
    conf = copy.deepcopy(CONFS[name])
    if overrides:
        _merge(conf, overrides, "")
    conf["name"] = name
    return conf
