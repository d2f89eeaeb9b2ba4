"""ArUco markers in the registered photos, triangulated into the SfM model frame {O}.

Detection runs on the full-size photos (the SfM features may come from resized ones) with OpenCV's
sub-pixel corner refinement. Corners are undistorted with the model's refined camera and
triangulated from every view that saw them (DLT, then Gauss-Newton on the reprojection error, then
the worst views dropped until all agree; see `multiview`). OpenCV puts a pixel's centre at integer
coordinates and COLMAP at +0.5, hence the half-pixel shift below.
"""

from __future__ import annotations

import hashlib
import json
import os
import time
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from .errors import MarkerError
from .markers_layout import MarkerLayout
from .multiview import TriangulatedPoint, triangulate_dlt, triangulate_robust  # noqa: F401 (re-exported)
from .stages import Cached, StageRunner

__all__ = ["MarkerDetections", "MarkerTriangulation", "MarkersResult", "detect_markers", "run",
           "triangulate_markers", "triangulate_dlt", "triangulate_robust"]


@dataclass
class MarkerDetections:
    """image name → {marker id → (4, 2) pixel corners, COLMAP convention}."""

    per_image: dict[str, dict[int, np.ndarray]]
    unknown_ids: dict[int, int] = field(default_factory=dict)
    """Ids detected that the layout does not have → how many photos."""
    images_searched: int = 0
    seconds: float = 0.0

    def views(self, marker_id: int) -> int:
        return sum(marker_id in d for d in self.per_image.values())

    def to_json_dict(self) -> dict:
        return {"images_searched": self.images_searched, "seconds": self.seconds,
                "unknown_ids": {str(k): v for k, v in self.unknown_ids.items()},
                "per_image": {n: {str(m): c.tolist() for m, c in d.items()} for n, d in self.per_image.items()}}

    @classmethod
    def from_json_dict(cls, d: dict) -> "MarkerDetections":
        return cls({n: {int(m): np.asarray(c, float) for m, c in v.items()} for n, v in d["per_image"].items()},
                   {int(k): v for k, v in d.get("unknown_ids", {}).items()}, d.get("images_searched", 0),
                   d.get("seconds", 0.0))


def _detector(dictionary: str):
    params = cv2.aruco.DetectorParameters()
    params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
    params.cornerRefinementWinSize = 5
    params.cornerRefinementMaxIterations = 50
    params.cornerRefinementMinAccuracy = 0.01
    return cv2.aruco.ArucoDetector(cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, dictionary)), params)


def detect_photo(path: Path, layout: MarkerLayout, max_size: int = 0, detector=None
                 ) -> tuple[dict[int, np.ndarray], dict[int, int]] | None:
    """({marker id → (4, 2) corners, COLMAP convention}, {unknown id → 1}) of one photo; None: unreadable.

    `max_size` > 0 and a larger photo: the markers are found on a copy resized to that long side
    (the quad search dominates the time and grows with the pixels), then each corner is refined with
    `cv2.cornerSubPix` on the full-size photo, the same refinement OpenCV applies at full size."""
    img = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    if img is None:
        return None
    det = detector or _detector(layout.dictionary)
    scale = max_size / max(img.shape) if max_size and max(img.shape) > max_size else 1.0
    if scale < 1.0:
        small = cv2.resize(img, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA)
        corners, ids, _ = det.detectMarkers(small)
        modules = det.getDictionary().markerSize + 2  # the tag's cells and its black border
        corners = [_refine_full_size(img, c, scale, modules) for c in corners] if ids is not None else corners
    else:
        corners, ids, _ = det.detectMarkers(img)
    return _wanted(corners, ids, set(layout.ids))


def _refine_full_size(img: np.ndarray, corners: np.ndarray, scale: float, modules: int) -> np.ndarray:
    """Corners found on a copy resized by `scale`, refined on the full-size photo. The window follows
    OpenCV's own rule (0.3 of a marker module, at most `_detector`'s 5 px): a larger one on a small
    tag reaches its inner cells and pulls the corner off."""
    # Corners of the resized copy in full-size pixels: (x + 0.5) / s - 0.5 (pixel centres at integers).
    pts = ((np.asarray(corners, np.float32).reshape(-1, 2) + 0.5) / scale - 0.5).astype(np.float32)
    side = float(np.mean(np.linalg.norm(pts - np.roll(pts, 1, axis=0), axis=1)))
    win = int(max(1, min(5, round(0.3 * side / modules))))
    crit = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 50, 0.01)
    for w in (max(win, int(round(1.0 / scale)) + 1), win):  # first pull in from the coarse search's error
        cv2.cornerSubPix(img, pts.reshape(-1, 1, 2), (w, w), (-1, -1), crit)
    return pts.reshape(1, 4, 2)


def _wanted(corners, ids, wanted: set[int]) -> tuple[dict[int, np.ndarray], dict[int, int]]:
    found: dict[int, np.ndarray | None] = {}
    unknown: dict[int, int] = {}
    if ids is not None:
        for c, i in zip(corners, ids.reshape(-1)):
            i = int(i)
            if i not in wanted:
                unknown[i] = 1
                continue
            if i in found:  # the same id twice in one photo: ambiguous, keep neither
                found[i] = None
                continue
            found[i] = np.asarray(c, float).reshape(4, 2) + 0.5
    return {k: v for k, v in found.items() if v is not None}, unknown


class MarkerCache:
    """``root/<settings key>/<photo sha1>.json``: one photo's detections, like `features.FeatureCache`
    keyed by the photo's bytes and everything that decides them (dictionary, ids, detection size),
    written to a temporary name and renamed, so the daemon's in-flight worker and the pipeline share it."""

    VERSION = 1

    def __init__(self, root: str | Path):
        self.root = Path(root)

    def key(self, layout: MarkerLayout, max_size: int) -> str:
        doc = {"dictionary": layout.dictionary, "ids": sorted(layout.ids), "max_size": int(max_size),
               "version": self.VERSION, "opencv": cv2.__version__}
        return hashlib.sha1(json.dumps(doc, sort_keys=True).encode()).hexdigest()[:12]

    def detect(self, path: Path, layout: MarkerLayout, max_size: int = 0, detector=None):
        """`detect_photo`, from the cache when this photo was searched with these settings."""
        from .features import file_digest

        entry = self.root / self.key(layout, max_size) / f"{file_digest(path)}.json"
        try:
            d = json.loads(entry.read_text())
            return ({int(k): np.asarray(v, float).reshape(4, 2) for k, v in d["found"].items()},
                    {int(k): 1 for k in d["unknown"]})
        except (OSError, ValueError, KeyError, TypeError):
            pass  # missing or damaged: search again
        res = detect_photo(path, layout, max_size, detector)
        if res is not None:
            entry.parent.mkdir(parents=True, exist_ok=True)
            tmp = entry.with_name(f".{entry.stem}.{os.getpid()}.tmp")
            tmp.write_text(json.dumps({"found": {str(k): v.tolist() for k, v in res[0].items()},
                                       "unknown": sorted(res[1])}))
            os.replace(tmp, entry)
        return res


def detect_markers(images_dir: Path, names: list[str], layout: MarkerLayout, *, max_size: int = 0,
                   cache: MarkerCache | None = None) -> MarkerDetections:
    det = _detector(layout.dictionary)
    out: dict[str, dict[int, np.ndarray]] = {}
    unknown: dict[int, int] = {}
    t0 = time.perf_counter()
    for name in names:
        path = Path(images_dir) / name
        res = cache.detect(path, layout, max_size, det) if cache is not None else detect_photo(path, layout,
                                                                                                 max_size, det)
        if res is None:
            continue
        out[name] = res[0]
        for i in res[1]:
            unknown[i] = unknown.get(i, 0) + 1
    return MarkerDetections(out, unknown, len(names), time.perf_counter() - t0)


@dataclass
class CornerResult:
    marker: int
    corner: int
    xyz: list
    views: int
    inlier_views: int
    rms_px: float
    max_px: float
    max_angle_deg: float
    images: list

    def to_json_dict(self) -> dict:
        return dict(self.__dict__)


@dataclass
class MarkerTriangulation:
    corners_o: dict[int, np.ndarray]
    """marker id → (4, 3) corners in {O} (NaN where not triangulated)."""
    corners: list[CornerResult]
    warnings: list[str]

    def to_json_dict(self) -> dict:
        return {"corners_o": {str(k): v.tolist() for k, v in self.corners_o.items()},
                "corners": [c.to_json_dict() for c in self.corners], "warnings": self.warnings}

    @classmethod
    def from_json_dict(cls, d: dict) -> "MarkerTriangulation":
        return cls({int(k): np.asarray(v, float) for k, v in d["corners_o"].items()},
                   [CornerResult(**c) for c in d["corners"]], list(d["warnings"]))


def triangulate_markers(rec, detections: MarkerDetections, layout: MarkerLayout, *, max_reproj_px: float = 2.0,
                        min_views: int = 2, preferred_views: int = 3) -> MarkerTriangulation:
    """Triangulate each corner of each layout marker from every registered photo that saw it."""
    by_name = {rec.image(i).name: rec.image(i) for i in rec.reg_image_ids()}
    obs: dict[tuple[int, int], list] = {}
    for name, dets in detections.per_image.items():
        image = by_name.get(name)
        if image is None:
            continue
        cam = rec.camera(image.camera_id)
        pose = image.cam_from_world()
        R = np.asarray(pose.rotation.matrix())
        t = np.asarray(pose.translation).reshape(3)
        f = float(cam.mean_focal_length())
        for mid, px in dets.items():
            norm = np.asarray(cam.cam_from_img(np.ascontiguousarray(px, dtype=np.float64)))
            for c in range(4):
                obs.setdefault((mid, c), []).append((R, t, norm[c], f, name))
    corners_o = {m.id: np.full((4, 3), np.nan) for m in layout.markers}
    results: list[CornerResult] = []
    warnings: list[str] = []
    for m in layout.markers:
        for c in range(4):
            o = obs.get((m.id, c), [])
            if len(o) < min_views:
                continue
            Rs = np.array([v[0] for v in o])
            ts = np.array([v[1] for v in o])
            xy = np.array([v[2] for v in o])
            fs = np.array([v[3] for v in o])
            tp = triangulate_robust(Rs, ts, xy, fs, max_reproj_px=max_reproj_px, min_views=min_views)
            if not tp.ok:
                continue
            corners_o[m.id][c] = tp.X
            inl = list(tp.inlier_views)
            results.append(CornerResult(m.id, c, tp.X.tolist(), len(o), len(inl), tp.rms_px,
                                        float(np.max(tp.reproj_px[inl])), tp.max_angle_deg,
                                        [o[i][4] for i in inl]))
        n_ok = int(np.isfinite(corners_o[m.id]).all(axis=1).sum())
        views = detections.views(m.id)
        if views == 0:
            warnings.append(f"marker {m.id}: not seen in any registered photo")
        elif n_ok == 0:
            warnings.append(f"marker {m.id}: seen in {views} photo(s) but not triangulated (need {min_views} "
                            "agreeing views)")
        elif views < preferred_views:
            warnings.append(f"marker {m.id}: only {views} view(s); {preferred_views} or more make a corner robust")
    return MarkerTriangulation(corners_o, results, warnings)


@dataclass(frozen=True)
class MarkersResult:
    """The markers stage: where the layout's markers were seen and their corners in {O}."""

    detections: MarkerDetections
    triangulation: MarkerTriangulation
    layout: MarkerLayout
    photos: int
    """Registered photos searched."""

    @property
    def views(self) -> dict[int, int]:
        return {m.id: self.detections.views(m.id) for m in self.layout.markers}

    @property
    def warnings(self) -> list[str]:
        out = list(self.triangulation.warnings)
        if self.detections.unknown_ids:
            out.append(f"marker id(s) {sorted(self.detections.unknown_ids)} seen but not in the layout")
        return out

    def to_json_dict(self) -> dict:
        det = self.detections
        return {"views": {str(k): v for k, v in self.views.items()}, "photos_searched": det.images_searched,
                "unknown_ids": {str(k): v for k, v in det.unknown_ids.items()},
                "corners": [c.to_json_dict() for c in self.triangulation.corners],
                "warnings": self.triangulation.warnings}

    @property
    def seen(self) -> bool:
        """Whether any marker of the layout was detected in a registered photo."""
        return any(self.views.values())

    def not_seen_reason(self) -> str:
        lay = self.layout
        return (f"no marker of the layout ({lay.dictionary}, ids {lay.ids}) was detected in any of the "
                f"{self.photos} registered photos")

    def require_seen(self) -> None:
        """Raise `MarkerError` when no marker of the layout was seen: no scale, no machine frame."""
        if self.seen:
            return
        raise MarkerError(f"{self.not_seen_reason()}: no scale, no machine frame", code="no_markers",
                          details={"unknown_ids": sorted(self.detections.unknown_ids)})


def run(conf: dict, rec, layout: MarkerLayout, images_dir: Path, workdir: Path, stages: StageRunner,
        model_stamp: str, cache_dir: Path | None = None) -> MarkersResult:
    """Detect the layout's markers in the registered photos of `rec` (in {O}) and triangulate their corners.

    Both steps are cached under ``workdir/markers``, keyed by the model they ran on (`model_stamp`), the
    layout and the markers conf. `cache_dir`: the flight's per-photo `MarkerCache` (the daemon's
    in-flight worker fills it)."""
    mk = conf["markers"]
    mdir = Path(workdir) / "markers"
    names = [rec.image(i).name for i in rec.reg_image_ids()]
    key = {"model": model_stamp, "layout": layout.to_json_dict(), "markers": mk}
    with stages.timed("markers", "detecting"):
        det = stages.run("markers.detect", lambda: detect_markers(
            images_dir, names, layout, max_size=int(mk["detect_max_image_size"]),
            cache=MarkerCache(cache_dir) if cache_dir is not None else None), key=key,
                         cache=Cached(mdir / "detections.json", MarkerDetections.to_json_dict,
                                      MarkerDetections.from_json_dict))
        tri = stages.run("markers.triangulate",
                         lambda: triangulate_markers(rec, det, layout, max_reproj_px=mk["max_reproj_px"],
                                                     min_views=mk["min_views"], preferred_views=mk["preferred_views"]),
                         key={"detections": stages.stamp("markers.detect"), **key},
                         cache=Cached(mdir / "triangulation.json", MarkerTriangulation.to_json_dict,
                                      MarkerTriangulation.from_json_dict))
    return MarkersResult(det, tri, layout, len(names))
