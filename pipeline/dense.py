"""The dense stage: many more ground points from pairs of registered photos, on the CPU, in {W}.

SfM keeps a few thousand points (its features): a 12-megapixel survey fills a fraction of the DEM's
cells with them. COLMAP's patch-match stereo needs CUDA, so this stage measures the ground itself,
pair by pair, with the poses the model already has:

1. pairs: each photo's best covisible partners (shared SfM points) whose rays meet at a useful angle;
   then a greedy cover keeps, pair by pair, the one that adds most uncovered footprint cells, so a
   survey of 81 photos is densified with a dozen or two pairs, not 81 × k (the daemon's budget);
2. correspondence: both photos rectified with their poses (`cv2.stereoRectify`), reduced to a
   few pixels per DEM cell (`matching_size`), matched along rows by OpenCV's semi-global matcher (StereoSGBM, with its
   left-right check) over the disparities of their shared SfM points. A 2-D optical flow (DIS) was
   tried first: over tree canopies it locked onto wrong matches tens of pixels away, where the 1-D
   search along the epipolar line does not. Disparities at either end of the search range and
   windows touching the rectified photos' black border are dropped (wrong patches metres off);
3. triangulation with the known poses (`triangulate_midpoint`), kept where the rays meet at
   `min_angle_deg` or more and reproject within `max_reproj_px` in both photos;
4. fusion per DEM cell (`fuse_cells`): each pair's median height in the cell, then the median over the
   pairs that agree with it (within `agree_m`, or `rough_sigma` robust sigmas of the local spread
   on rough ground); one point per cell, at the cell centre.

Pixel coordinates follow COLMAP (pixel centres at +0.5) wherever they meet the model, OpenCV's
(centres at integers) on the reduced images; `opencv_intrinsics` converts.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .stages import StageRunner

__all__ = ["DenseResult", "PairPoints", "View", "choose_pairs", "footprint_mask", "footprint_quad", "fuse_cells",
           "ground_footprints", "run", "triangulate_midpoint"]


@dataclass(frozen=True)
class View:
    """One registered photo's pose: x_cam = R x_world + t; `centre` the camera centre in {W}."""

    name: str
    R: np.ndarray
    t: np.ndarray
    ground_z: float
    """Median height of the SfM points this photo sees (its footprint's plane)."""

    @property
    def centre(self) -> np.ndarray:
        return -self.R.T @ self.t


# -- pure maths -------------------------------------------------------------------------------------

def triangulate_midpoint(c1: np.ndarray, d1: np.ndarray, c2: np.ndarray, d2: np.ndarray
                         ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Midpoints of the closest approach of rays c1 + s d1 and c2 + u d2 (d: (N, 3) in {W}).

    Returns (X (N, 3), s, u, angle_deg): s, u the ranges along each ray (negative: behind a camera),
    angle the triangulation angle. The midpoint is enough here: the rays are filtered by reprojection
    error afterwards, and a closed form keeps a million pixels under a tenth of a second."""
    d1 = d1 / np.linalg.norm(d1, axis=1, keepdims=True)
    d2 = d2 / np.linalg.norm(d2, axis=1, keepdims=True)
    c1, c2 = np.atleast_2d(c1), np.atleast_2d(c2)
    w = c1 - c2
    b = np.sum(d1 * d2, axis=1)
    d = np.sum(d1 * w, axis=1)
    e = np.sum(d2 * w, axis=1)
    den = 1.0 - b * b
    with np.errstate(divide="ignore", invalid="ignore"):
        s = (b * e - d) / den
        u = (e - b * d) / den
    X = 0.5 * ((c1 + s[:, None] * d1) + (c2 + u[:, None] * d2))
    angle = np.degrees(np.arccos(np.clip(b, -1.0, 1.0)))
    return X, s, u, angle


def reprojection_px(X: np.ndarray, R: np.ndarray, t: np.ndarray, normalised: np.ndarray, focal_px: float) -> np.ndarray:
    """Distance [px at `focal_px`] between X's projection and the observed normalised coordinates."""
    xc = X @ R.T + t
    with np.errstate(divide="ignore", invalid="ignore"):
        proj = xc[:, :2] / xc[:, 2:3]
    return focal_px * np.linalg.norm(proj - normalised, axis=1)


def footprint_quad(R: np.ndarray, t: np.ndarray, corners_norm: np.ndarray, ground_z: float,
                   max_range_factor: float = 2.5) -> np.ndarray | None:
    """The photo's corners (normalised coordinates, (4, 2)) projected onto the plane z = ground_z: (4, 2) xy.

    None when the photo does not look down at the plane (a corner ray is level or rising). A ray is
    cut at `max_range_factor` × the height above the plane: farther out an oblique photo sees the
    ground too flat to map it (on the tiny site's oblique photos the footprint would double, with
    cells no pair can measure)."""
    c = -R.T @ t
    h = c[2] - ground_z
    if h <= 0:
        return None
    rays = np.column_stack([corners_norm, np.ones(len(corners_norm))]) @ R  # R.T @ ray for each row
    if np.any(rays[:, 2] >= -1e-6):
        return None
    s = np.minimum(h / -rays[:, 2], max_range_factor * h / np.linalg.norm(rays, axis=1))
    return (c[None, :] + s[:, None] * rays)[:, :2]


def footprint_mask(quads: list[np.ndarray], x_min: float, y_max: float, cell_m: float, shape: tuple[int, int],
                   min_views: int = 2) -> tuple[np.ndarray, np.ndarray]:
    """(mask, views): cells of the north-up grid (row 0 at `y_max`, column 0 at `x_min`, as `terrain.Dem`)
    whose centre lies in at least `min_views` quads."""
    import cv2

    views = np.zeros(shape, dtype=np.int32)
    one = np.zeros(shape, dtype=np.uint8)
    for q in quads:
        # Grid coordinates (column, row) of the corners; fillConvexPoly wants pixel-centre units.
        col = (q[:, 0] - x_min) / cell_m - 0.5
        row = (y_max - q[:, 1]) / cell_m - 0.5
        pts = np.round(np.column_stack([col, row]) * 16).astype(np.int32)
        one[:] = 0
        cv2.fillConvexPoly(one, pts.reshape(-1, 1, 2), 1, lineType=cv2.LINE_8, shift=4)
        views += one
    return views >= min_views, views


def _group_median(keys: np.ndarray, values: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(unique keys, median of the values of each key, count of each key)."""
    order = np.lexsort((values, keys))
    k, v = keys[order], values[order]
    uniq, start, counts = np.unique(k, return_index=True, return_counts=True)
    med = 0.5 * (v[start + (counts - 1) // 2] + v[start + counts // 2])
    return uniq, med, counts


@dataclass(frozen=True)
class PairPoints:
    """The points one pair measured, in {W}, with their colours."""

    xyz: np.ndarray
    rgb: np.ndarray


def _tolerance(gcell: np.ndarray, dev: np.ndarray, span: int, agree_m: float, rough_sigma: float) -> np.ndarray:
    """Per pair-cell: `agree_m`, or `rough_sigma` robust sigmas of the pairs' spread over the 4 × 4
    cells around (tree crowns, rocks: pairs see different sides of a rough surface, and that spread
    is the surface's, not a mismatch's)."""
    if rough_sigma <= 0:
        return np.full(len(dev), agree_m)
    block = (gcell // span // 4) * (span // 4 + 1) + (gcell % span) // 4
    bu, bmad, _ = _group_median(block, dev)
    return np.maximum(agree_m, rough_sigma * 1.4826 * bmad[np.searchsorted(bu, block)])


def fuse_cells(pairs: list[PairPoints], cell_m: float, agree_m: float, min_pairs: int = 1,
               rough_sigma: float = 0.0) -> tuple[np.ndarray, np.ndarray, np.ndarray, dict]:
    """One point per cell (the grid snapped to multiples of `cell_m`, as `terrain.build_dem` snaps it).

    Each pair's median height in the cell, then the median of those within a tolerance of the median
    over all the cell's pairs (`agree_m`, wider on rough ground: `_tolerance`): a pair that matched the
    wrong texture in a cell is outvoted there, a cell whose two pairs disagree is left out.
    Returns (xyz at the cell centres, rgb, agreeing pairs per cell, counts for the report)."""
    pairs = [p for p in pairs if len(p.xyz)]
    if not pairs:
        return np.zeros((0, 3)), np.zeros((0, 3), np.uint8), np.zeros(0, np.int32), {"cells": 0}
    xyz = np.concatenate([p.xyz for p in pairs])
    rgb = np.concatenate([p.rgb for p in pairs]).astype(float)
    pid = np.concatenate([np.full(len(p.xyz), i, np.int64) for i, p in enumerate(pairs)])
    ix = np.floor(xyz[:, 0] / cell_m).astype(np.int64)
    iy = np.floor(xyz[:, 1] / cell_m).astype(np.int64)
    ix0, iy0 = ix.min(), iy.min()
    span = int(iy.max() - iy0 + 1)
    cell = (ix - ix0) * span + (iy - iy0)
    npairs = len(pairs)
    gkey, gmed, _ = _group_median(cell * npairs + pid, xyz[:, 2])
    gcell = gkey // npairs
    cuniq, cmed, ccount = _group_median(gcell, gmed)
    ref = cmed[np.searchsorted(cuniq, gcell)]
    agree = np.abs(gmed - ref) <= _tolerance(gcell, np.abs(gmed - ref), span, agree_m, rough_sigma)
    funiq, fz, fcount = _group_median(gcell[agree], gmed[agree])
    keep = fcount >= min_pairs
    funiq, fz, fcount = funiq[keep], fz[keep], fcount[keep]
    # Colour: the mean over the cell's pixels (all pairs).
    cu, inv = np.unique(cell, return_inverse=True)
    col = np.zeros((len(cu), 3))
    np.add.at(col, inv, rgb)
    col /= np.bincount(inv, minlength=len(cu))[:, None]
    colour = col[np.searchsorted(cu, funiq)].astype(np.uint8)
    x = (funiq // span + ix0 + 0.5) * cell_m
    y = (funiq % span + iy0 + 0.5) * cell_m
    stats = {"cells": int(len(funiq)), "cells_with_several_pairs": int((ccount >= 2).sum()),
             "pair_cells_disagreeing": int((~agree).sum())}
    return np.column_stack([x, y, fz]), colour, fcount.astype(np.int32), stats


def choose_pairs(views: list[View], shared: dict[tuple[int, int], int], quads: list[np.ndarray | None],
                 dc: dict, cell_m: float) -> list[tuple[int, int]]:
    """Pairs to densify: per photo its `partners` best covisible photos at a useful baseline, then a
    greedy cover of the footprint (each pair adds most uncovered cells), at most `max_pairs` pairs."""
    cands = set()
    for i in range(len(views)):
        mine = sorted(((n, j if a == i else a) for (a, j), n in shared.items() if i in (a, j)), reverse=True)
        mine = [(n, j) for n, j in mine if n >= dc["min_shared_points"] and _baseline_ok(views[i], views[j], dc)]
        for _, j in mine[:dc["partners"]]:
            cands.add((min(i, j), max(i, j)))
    cands = sorted(c for c in cands if quads[c[0]] is not None and quads[c[1]] is not None)
    if not cands:
        return []
    allq = np.concatenate([quads[k] for c in cands for k in c])
    x_min, y_max = allq[:, 0].min() - cell_m, allq[:, 1].max() + cell_m
    shape = (int((y_max - allq[:, 1].min()) / cell_m) + 2, int((allq[:, 0].max() - x_min) / cell_m) + 2)
    masks = np.stack([footprint_mask([quads[a], quads[b]], x_min, y_max, cell_m, shape)[0].ravel() for a, b in cands])
    covered = np.zeros(shape[0] * shape[1], dtype=np.int32)
    total = max(1, int(masks.any(axis=0).sum()))
    taken = np.zeros(len(cands), bool)
    chosen: list[tuple[int, int]] = []
    want = int(dc["cover_times"])
    while len(chosen) < dc["max_pairs"]:
        gains = np.where(taken, -1, np.count_nonzero(masks & (covered < want), axis=1))
        k = int(np.argmax(gains))
        if gains[k] < dc["min_gain_fraction"] * total:
            break
        chosen.append(cands[k])
        taken[k] = True
        covered += masks[k]
    return chosen


def matching_size(long_side: int, focal_px: float, height_m: float, cell_m: float, dc: dict) -> int:
    """Long side [px] the photos are matched at: `cell_px` pixels across one DEM cell at the median
    height, within [`min_image_size`, `max_image_size`] and never above the photo's own size.

    Finer than a few pixels per cell buys nothing (fusion keeps one height per cell) and costs the
    square: the paper flight's 1600-px photos from 19 m see a 0.25 m cell over 14 px; matched at
    1000 px the stage took 34 s, at 671 px (6 px per cell) 5.6 s for 96 % of the footprint."""
    if not (height_m > 0 and focal_px > 0):
        return int(min(long_side, dc["max_image_size"]))
    want = long_side * dc["cell_px"] * height_m / (cell_m * focal_px)
    return int(min(long_side, dc["max_image_size"], max(dc["min_image_size"], round(want))))


def _baseline_ok(a: View, b: View, dc: dict) -> bool:
    """Base-to-height ratio of the pair inside [tan(min_angle), 1.5]: enough parallax, still overlapping."""
    base = float(np.linalg.norm(a.centre - b.centre))
    h = max(0.5 * ((a.centre[2] - a.ground_z) + (b.centre[2] - b.ground_z)), 1e-6)
    return math.tan(math.radians(dc["min_angle_deg"])) <= base / h <= 1.5


# -- pairs of photos (OpenCV) -----------------------------------------------------------------------

@dataclass(frozen=True)
class _Photo:
    gray: np.ndarray
    rgb: np.ndarray
    scale: float
    """Reduced size / full size."""


def _load_photo(path: Path, width: int, max_size: int) -> _Photo:
    """The photo at `max_size` on its long side, decoded reduced by libjpeg where it can (4× faster)."""
    import cv2

    flags = cv2.IMREAD_COLOR
    for factor, flag in ((8, cv2.IMREAD_REDUCED_COLOR_8), (4, cv2.IMREAD_REDUCED_COLOR_4),
                         (2, cv2.IMREAD_REDUCED_COLOR_2)):
        if width / factor >= max_size:
            flags = flag
            break
    img = cv2.imread(str(path), flags)
    if img is None:
        raise OSError(f"{path}: cannot decode")
    h, w = img.shape[:2]
    f = min(1.0, max_size / max(h, w))
    if f < 1.0:
        img = cv2.resize(img, (round(w * f), round(h * f)), interpolation=cv2.INTER_AREA)
    return _Photo(cv2.cvtColor(img, cv2.COLOR_BGR2GRAY), img[..., ::-1], img.shape[1] / width)


def _observations(im) -> dict[int, tuple[float, float]]:
    return {p.point3D_id: (p.xy[0], p.xy[1]) for p in im.points2D if p.has_point3D()}


def _textured(gray: np.ndarray, min_std: float) -> np.ndarray:
    """Pixels whose 7 × 7 neighbourhood varies: flat sand, water or sky give flow but no measurement."""
    import cv2

    g = gray.astype(np.float32)
    m = cv2.boxFilter(g, -1, (7, 7))
    v = cv2.boxFilter(g * g, -1, (7, 7)) - m * m
    return v >= min_std * min_std


def opencv_intrinsics(model: str, params, scale: float) -> tuple[np.ndarray, np.ndarray] | None:
    """(K, distortion) in OpenCV's convention for the photo reduced by `scale`; None for a model OpenCV
    has no distortion for (the pair is then skipped)."""
    p = [float(v) for v in params]
    if model in ("SIMPLE_PINHOLE", "SIMPLE_RADIAL", "RADIAL"):
        fx = fy = p[0]
        cx, cy = p[1], p[2]
        dist = {"SIMPLE_PINHOLE": [0, 0, 0, 0], "SIMPLE_RADIAL": [p[3], 0, 0, 0],
                "RADIAL": [p[3], p[4], 0, 0]}[model]
    elif model in ("PINHOLE", "OPENCV"):
        fx, fy, cx, cy = p[:4]
        dist = p[4:8] if model == "OPENCV" else [0, 0, 0, 0]
    else:
        return None
    # COLMAP puts pixel centres at +0.5, OpenCV at integers.
    K = np.array([[fx * scale, 0, cx * scale - 0.5], [0, fy * scale, cy * scale - 0.5], [0, 0, 1.0]])
    return K, np.array(dist, float)


@dataclass(frozen=True)
class Rectified:
    """A pair rectified so that matches share a row: rectified photo 1 → rays, disparity → photo 2."""

    K: np.ndarray
    """Intrinsics of both rectified photos."""
    R1: np.ndarray
    R2: np.ndarray
    """Rotations original camera → rectified camera."""
    vertical: bool
    """Baseline along the image's y: the photos are transposed for the matcher."""
    flip: bool
    """Photo 2 sits on the negative side: the photos are mirrored so disparities are positive."""


def rectify(K1, D1, K2, D2, size: tuple[int, int], R: np.ndarray, T: np.ndarray) -> tuple[Rectified, tuple]:
    """OpenCV's rectification of two posed photos (x2 = R x1 + T) and the remap tables of both."""
    import cv2

    R1, R2, P1, P2, *_ = cv2.stereoRectify(K1, D1, K2, D2, size, np.asarray(R, float), np.asarray(T, float).reshape(3, 1),
                                         flags=cv2.CALIB_ZERO_DISPARITY, alpha=1)
    vertical = abs(P2[1, 3]) > abs(P2[0, 3])
    flip = (P2[1, 3] if vertical else P2[0, 3]) > 0
    maps = (cv2.initUndistortRectifyMap(K1, D1, R1, P1, size, cv2.CV_32FC1),
            cv2.initUndistortRectifyMap(K2, D2, R2, P2, size, cv2.CV_32FC1))
    return Rectified(P1[:, :3].copy(), R1, R2, bool(vertical), bool(flip)), maps


def _orient(img: np.ndarray, r: Rectified) -> np.ndarray:
    """Into the matcher's orientation (baseline along +x, disparities positive)."""
    out = img.T if r.vertical else img
    return np.ascontiguousarray(out[:, ::-1] if r.flip else out)


def disparity_range(d: np.ndarray, margin: float, max_disparities: int) -> tuple[int, int] | None:
    """(minDisparity, numDisparities) for SGBM from the sparse matches' disparities `d`, with a margin;
    None when they span more than `max_disparities` (the search would cost too much)."""
    d = d[np.isfinite(d)]
    if len(d) < 8:
        return None
    lo, hi = np.percentile(d, [1, 99])
    lo, hi = math.floor(lo - margin), math.ceil(hi + margin)
    n = int(math.ceil((hi - lo) / 16.0)) * 16
    return (lo, max(16, n)) if n <= max_disparities else None


def rectified_points(px: np.ndarray, K, D, R, P) -> np.ndarray:
    """Original (reduced, OpenCV) pixel coordinates → rectified pixel coordinates."""
    import cv2

    return cv2.undistortPoints(px.reshape(-1, 1, 2).astype(np.float64), K, D, R=R, P=P).reshape(-1, 2)


def match_rows(g1: np.ndarray, g2: np.ndarray, r: Rectified, maps, drange: tuple[int, int], dc: dict
               ) -> tuple[np.ndarray, np.ndarray]:
    """(x1, x2): matched pixels of the rectified photos (each (N, 2), in rectified coordinates).

    StereoSGBM with its own left-right check (disp12MaxDiff) and uniqueness test, on photos oriented so
    the baseline runs along +x; textureless pixels (`min_texture`) are left out."""
    import cv2

    rect1 = cv2.remap(g1, *maps[0], cv2.INTER_LINEAR)
    rect2 = cv2.remap(g2, *maps[1], cv2.INTER_LINEAR)
    a, b = _orient(rect1, r), _orient(rect2, r)
    block = int(dc["block_px"])
    sgbm = cv2.StereoSGBM_create(minDisparity=drange[0], numDisparities=drange[1], blockSize=block,
                                 P1=8 * block * block, P2=32 * block * block, disp12MaxDiff=int(dc["max_lr_px"]),
                                 uniquenessRatio=int(dc["uniqueness"]), speckleWindowSize=int(dc["speckle_window_px"]), speckleRange=2,
                                 mode=cv2.STEREO_SGBM_MODE_SGBM_3WAY)
    disp = sgbm.compute(a, b).astype(np.float32) / 16.0
    step = int(dc["sample_step_px"])
    # At either end of the search range the matcher has found no minimum; near the rectified photos'
    # borders its windows straddle the black outside (both made wrong patches metres off the ground).
    lo, hi = drange[0] + 1.0, drange[0] + drange[1] - 2.0
    inside_a, inside_b = _valid_area(a, block), _valid_area(b, block)
    ok = (disp >= lo) & (disp <= hi) & _textured(a, dc["min_texture"]) & inside_a
    ys, xs = np.nonzero(ok[::step, ::step])
    ys, xs = ys * step, xs * step
    d = disp[ys, xs]
    xb = np.round(xs - d).astype(int)
    keep = (xb >= 0) & (xb < b.shape[1])
    keep[keep] = inside_b[ys[keep], xb[keep]]
    ys, xs, d = ys[keep], xs[keep], d[keep]
    pa = np.column_stack([xs, ys]).astype(float)
    pb = np.column_stack([xs - d, ys]).astype(float)
    return _unorient(pa, a.shape, r), _unorient(pb, a.shape, r)


def _valid_area(img: np.ndarray, block: int) -> np.ndarray:
    """Pixels of a rectified photo at least a matching window away from its black outside."""
    import cv2

    inside = (img > 0).astype(np.uint8)
    k = block // 2 + 1
    return cv2.erode(inside, np.ones((2 * k + 1, 2 * k + 1), np.uint8)) > 0


def _unorient(p: np.ndarray, shape: tuple[int, int], r: Rectified) -> np.ndarray:
    """Matcher coordinates → rectified photo coordinates (undo the mirror, then the transpose)."""
    q = p.copy()
    if r.flip:
        q[:, 0] = shape[1] - 1 - q[:, 0]
    return q[:, ::-1].copy() if r.vertical else q


def rays_world(px_rect: np.ndarray, K: np.ndarray, R_rect: np.ndarray, R_cam: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(rays in {W}, normalised coordinates in the original camera) of rectified pixels."""
    h = np.column_stack([px_rect, np.ones(len(px_rect))]) @ np.linalg.inv(K).T
    cam = h @ R_rect          # R_rect.T @ ray, row-wise: rectified → original camera frame
    with np.errstate(divide="ignore", invalid="ignore"):
        norm = cam[:, :2] / cam[:, 2:3]
    return cam @ R_cam, norm  # R_cam.T @ ray: camera → {W}


@dataclass(frozen=True)
class Seen:
    """What measuring a pair needs of one registered photo: its camera and its SfM observations, read from
    the model on the caller's thread, so the pairs can be measured on other threads."""

    model: str
    params: tuple[float, ...]
    observations: dict[int, tuple[float, float]]
    """point3D id → (x, y) in COLMAP's full-size pixels."""

    @classmethod
    def of(cls, rec, image_id: int) -> "Seen":
        im = rec.image(image_id)
        cam = rec.cameras[im.camera_id]
        return cls(cam.model.name, tuple(float(v) for v in cam.params), _observations(im))


def measure_pair(a: View, b: View, sa: Seen, sb: Seen, photos: dict, dc: dict) -> tuple[PairPoints, dict]:
    """The ground points one pair measures: rectified, matched along rows, triangulated, filtered."""
    p1, p2 = photos[a.name], photos[b.name]
    info = {"a": a.name, "b": b.name, "kept": 0}
    empty = PairPoints(np.zeros((0, 3)), np.zeros((0, 3), np.uint8))
    in1, in2 = opencv_intrinsics(sa.model, sa.params, p1.scale), opencv_intrinsics(sb.model, sb.params, p2.scale)
    if in1 is None or in2 is None or p1.gray.shape != p2.gray.shape:
        return empty, dict(info, skipped="camera model or photo size")
    R = b.R @ a.R.T
    size = (p1.gray.shape[1], p1.gray.shape[0])
    r, maps = rectify(*in1, *in2, size, R, b.t - R @ a.t)
    drange = _pair_disparities(sa.observations, sb.observations, p1, p2, in1, in2, r, dc)
    if drange is None:
        return empty, dict(info, skipped="disparity range")
    x1, x2 = match_rows(p1.gray, p2.gray, r, maps, drange, dc)
    d1, n1 = rays_world(x1, r.K, r.R1, a.R)
    d2, n2 = rays_world(x2, r.K, r.R2, b.R)
    X, s, u, angle = triangulate_midpoint(a.centre, d1, b.centre, d2)
    f = r.K[0, 0]
    with np.errstate(invalid="ignore"):
        ok = (s > 0) & (u > 0) & (angle >= dc["min_angle_deg"]) & \
             (reprojection_px(X, a.R, a.t, n1, f) <= dc["max_reproj_px"]) & \
             (reprojection_px(X, b.R, b.t, n2, f) <= dc["max_reproj_px"])
    ok &= np.isfinite(X).all(axis=1)
    px = rectified_points_inverse(x1[ok], maps[0], size)
    info.update(disparities=list(drange), pixels=int(len(x1)), kept=int(ok.sum()))
    return PairPoints(X[ok], p1.rgb[px[:, 1], px[:, 0]]), info


def rectified_points_inverse(x_rect: np.ndarray, maps, size: tuple[int, int]) -> np.ndarray:
    """Original pixels (integers, clipped) of rectified photo-1 pixels, read from the remap table."""
    mx, my = maps
    xi = np.clip(np.round(x_rect[:, 0]).astype(int), 0, mx.shape[1] - 1)
    yi = np.clip(np.round(x_rect[:, 1]).astype(int), 0, mx.shape[0] - 1)
    ox = np.clip(np.round(mx[yi, xi]).astype(int), 0, size[0] - 1)
    oy = np.clip(np.round(my[yi, xi]).astype(int), 0, size[1] - 1)
    return np.column_stack([ox, oy])


def _pair_disparities(o1: dict, o2: dict, p1: "_Photo", p2: "_Photo", in1, in2, r: Rectified, dc: dict):
    """The SGBM search range from the pair's shared SfM points, in the matcher's orientation."""
    common = sorted(set(o1) & set(o2))
    if len(common) < 8:
        return None
    s1 = np.array([o1[k] for k in common]) * p1.scale - 0.5
    s2 = np.array([o2[k] for k in common]) * p2.scale - 0.5
    P = np.hstack([r.K, np.zeros((3, 1))])
    q1 = rectified_points(s1, *in1, r.R1, P)
    q2 = rectified_points(s2, *in2, r.R2, P)
    k = 1 if r.vertical else 0
    d = q1[:, k] - q2[:, k]
    return disparity_range(-d if r.flip else d, dc["disparity_margin_px"], dc["max_disparities"])


def measure_pairs(rec, views: list[View], index: dict[int, int], pairs: list[tuple[int, int]], images_dir: Path,
                  dc: dict, say=None) -> tuple[list[PairPoints], list[dict]]:
    """Every chosen pair measured; each photo decoded once (reduced), a photo that cannot be read skipped.

    `say(done, total)` after each pair (measured or not), in the pairs' order: the stage's progress. Stopped
    part way (SIGTERM's SystemExit, an error), `Executor.map`'s iterator cancels the pairs not yet started."""
    from concurrent.futures import ThreadPoolExecutor

    import cv2

    ids = {k: iid for iid, k in index.items()}
    need = sorted({k for pair in pairs for k in pair})
    photos, bad = load_photos(rec, views, ids, need, images_dir, dc["max_image_size"])
    seen = {k: Seen.of(rec, ids[k]) for k in need if views[k].name not in bad}

    def measure(pair: tuple[int, int]) -> tuple[PairPoints | None, dict]:
        a, b = pair
        unread = next((bad[views[k].name] for k in (a, b) if views[k].name in bad), None)
        if unread is not None:
            return None, {"a": views[a].name, "b": views[b].name, "error": unread}
        try:
            return measure_pair(views[a], views[b], seen[a], seen[b], photos, dc)
        except (cv2.error, ValueError, np.linalg.LinAlgError) as e:
            # One pair OpenCV cannot rectify or match costs its points, never the map.
            return None, {"a": views[a].name, "b": views[b].name, "error": f"{type(e).__name__}: {e}"[:200]}

    out, info = [], []
    with ThreadPoolExecutor(PAIR_THREADS) as pool:
        for done, (pts, i) in enumerate(pool.map(measure, pairs)):   # in the pairs' order, whatever finishes first
            if say is not None and done:
                say(done, len(pairs))
            if pts is not None:
                out.append(pts)
            info.append(i)
    if say is not None and pairs:
        say(len(pairs), len(pairs))
    return out, info


PAIR_THREADS = max(1, min(4, os.cpu_count() or 1))
"""Pairs measured at once: OpenCV's rectification and matcher and numpy's array maths release the GIL, so
threads share the cores; the model (pycolmap) is only read on the caller's thread (`Seen`)."""

DECODE_THREADS = max(1, min(4, os.cpu_count() or 1))
"""Photos decoded at once: libjpeg and OpenCV's resize release the GIL, so threads share the cores
(a 12 MP JPEG takes ~35 ms at quarter scale: 40 of them 1.4 s on one core)."""


def load_photos(rec, views: list[View], ids: dict[int, int], need: list[int], images_dir: Path, max_size: int
                ) -> tuple[dict[str, _Photo], dict[str, str]]:
    """({name: photo}, {name: why unreadable}) for the views `need`, decoded on `DECODE_THREADS` threads."""
    from concurrent.futures import ThreadPoolExecutor

    widths = {k: rec.cameras[rec.image(ids[k]).camera_id].width for k in need}  # pycolmap on this thread

    def load(k: int) -> tuple[str, _Photo | str]:
        try:
            return views[k].name, _load_photo(images_dir / views[k].name, widths[k], max_size)
        except OSError as e:
            return views[k].name, str(e)

    with ThreadPoolExecutor(DECODE_THREADS) as pool:
        loaded = list(pool.map(load, need))
    return ({n: p for n, p in loaded if isinstance(p, _Photo)}, {n: p for n, p in loaded if isinstance(p, str)})


# -- the stage --------------------------------------------------------------------------------------

@dataclass(frozen=True)
class DenseResult:
    xyz: np.ndarray
    """(N, 3) fused dense points in {W}, one per DEM cell measured."""
    rgb: np.ndarray
    pairs_agreeing: np.ndarray
    """(N,) pairs whose heights agree in each cell."""
    footprints: list = field(default_factory=list)
    """Each registered photo's ground footprint, (4, 2) xy in {W} (None where it does not look down)."""
    summary: dict = field(default_factory=dict)

    def to_json_dict(self) -> dict:
        return dict(self.summary, points=int(len(self.xyz)))


def ground_footprints(rec) -> tuple[list[View], list[np.ndarray | None], dict[int, int]]:
    """Views, footprint quads and image id → index of every registered photo of `rec` (in {W})."""
    ids = sorted(rec.reg_image_ids())
    views, quads, index = [], [], {}
    for k, iid in enumerate(ids):
        im = rec.image(iid)
        cfw = im.cam_from_world()
        R, t = np.asarray(cfw.rotation.matrix()), np.asarray(cfw.translation)
        z = [rec.points3D[p.point3D_id].xyz[2] for p in im.points2D if p.has_point3D()]
        gz = float(np.median(z)) if z else float("nan")
        views.append(View(im.name, R, t, gz))
        cam = rec.cameras[im.camera_id]
        corners = np.array([[0, 0], [cam.width, 0], [cam.width, cam.height], [0, cam.height]], float)
        quads.append(footprint_quad(R, t, cam.cam_from_img(corners), gz) if z else None)
        index[iid] = k
    return views, quads, index


def _covisibility(rec, index: dict[int, int]) -> dict[tuple[int, int], int]:
    shared: dict[tuple[int, int], int] = {}
    for p in rec.points3D.values():
        ims = sorted({index[e.image_id] for e in p.track.elements if e.image_id in index})
        for a in range(len(ims)):
            for b in range(a + 1, len(ims)):
                shared[(ims[a], ims[b])] = shared.get((ims[a], ims[b]), 0) + 1
    return shared


def run(conf: dict, rec, images_dir: Path, stages: StageRunner) -> DenseResult:
    """Dense ground points of the model `rec` (a pycolmap.Reconstruction in {W}) from its photos."""
    dc = conf["dense"]
    with stages.timed("dense"):
        views, quads, index = ground_footprints(rec)
        if not dc["enabled"]:
            return DenseResult(np.zeros((0, 3)), np.zeros((0, 3), np.uint8), np.zeros(0, np.int32), quads,
                               {"enabled": False})
        pairs = choose_pairs(views, _covisibility(rec, index), quads, dc, conf["terrain"]["cell_m"])
        cam = next(iter(rec.cameras.values()))
        size = matching_size(max(cam.width, cam.height), cam.mean_focal_length(),
                             float(np.nanmedian([v.centre[2] - v.ground_z for v in views])),
                             conf["terrain"]["cell_m"], dc)
        measured, per_pair = measure_pairs(rec, views, index, pairs, Path(images_dir), dict(dc, max_image_size=size),
                                           lambda k, n: stages.say("dense", 0.95 * k / n, f"{k}/{n} photo pairs"))
        xyz, rgb, agreeing, stats = fuse_cells(measured, conf["terrain"]["cell_m"], dc["agree_m"],
                                               dc["min_pairs"], dc["rough_sigma"])
    summary = {"enabled": True, "pairs": len(pairs), "image_size": size,
               "pixels_triangulated": int(sum(len(p.xyz) for p in measured)), "per_pair": per_pair, **stats,
               "seconds": stages.timings_s.get("dense")}
    return DenseResult(xyz, rgb, agreeing, quads, summary)
