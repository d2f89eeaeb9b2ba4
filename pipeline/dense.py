"""The dense stage: many more ground points from pairs of registered photos, on the CPU, in {W}.

SfM keeps a few thousand points (its features): a 12-megapixel survey fills a fraction of the DEM's
cells with them. COLMAP's patch-match stereo needs CUDA, so this stage measures the ground itself,
pair by pair, with the poses the model already has:

1. pairs: each photo's best covisible partners (shared SfM points) whose rays meet at a useful angle;
   then a greedy cover keeps, pair by pair, the one that adds most uncovered footprint cells, so a
   survey of 81 photos is densified with a dozen or two pairs, not 81 × k (the daemon's budget);
2. correspondence: the partner is warped onto the photo by the homography of their shared SfM points
   (the ground plane), and OpenCV's DIS optical flow finds the small parallax left, forward and back
   (left-right consistency), on photos reduced to `max_image_size`;
3. triangulation with the known poses (`triangulate_midpoint`), kept where the rays meet at
   `min_angle_deg` or more and reproject within `max_reproj_px` in both photos;
4. fusion per DEM cell (`fuse_cells`): each pair's median height in the cell, then the median over the
   pairs that agree within `agree_m` of it; one point per cell, at the cell centre.

Pixel coordinates follow COLMAP (pixel centres at +0.5) wherever they meet the model, OpenCV's
(centres at integers) on the reduced images; `_to_colmap` converts.
"""

from __future__ import annotations

import math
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
                   max_range_factor: float = 5.0) -> np.ndarray | None:
    """The photo's corners (normalised coordinates, (4, 2)) projected onto the plane z = ground_z: (4, 2) xy.

    None when the photo does not look down at the plane (a corner ray is level or rising); a ray
    near the horizon is cut at `max_range_factor` × the height above the plane."""
    c = -R.T @ t
    h = c[2] - ground_z
    if h <= 0:
        return None
    rays = np.column_stack([corners_norm, np.ones(len(corners_norm))]) @ R  # R.T @ ray for each row
    if np.any(rays[:, 2] >= -1e-6):
        return None
    s = np.minimum(h / -rays[:, 2], max_range_factor * h / np.linalg.norm(rays, axis=1))
    return (c[None, :] + s[:, None] * rays)[:, :2]


def footprint_mask(quads: list[np.ndarray], x_max: float, y_max: float, cell_m: float, shape: tuple[int, int],
                   min_views: int = 2) -> tuple[np.ndarray, np.ndarray]:
    """(mask, views): cells of the north-up grid whose centre lies in at least `min_views` quads."""
    import cv2

    views = np.zeros(shape, dtype=np.int32)
    one = np.zeros(shape, dtype=np.uint8)
    for q in quads:
        # Grid coordinates (column, row) of the corners; fillConvexPoly wants pixel-centre units.
        col = (y_max - q[:, 1]) / cell_m - 0.5
        row = (x_max - q[:, 0]) / cell_m - 0.5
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


def fuse_cells(pairs: list[PairPoints], cell_m: float, agree_m: float, min_pairs: int = 1
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray, dict]:
    """One point per cell (the grid snapped to multiples of `cell_m`, as `terrain.build_dem` snaps it).

    Each pair's median height in the cell, then the median of those within `agree_m` of the median
    over all the cell's pairs: a pair that matched the wrong texture in a cell is outvoted there.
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
    agree = np.abs(gmed - ref) <= agree_m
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
    x_max, y_max = allq[:, 0].max() + cell_m, allq[:, 1].max() + cell_m
    shape = (int((x_max - allq[:, 0].min()) / cell_m) + 2, int((y_max - allq[:, 1].min()) / cell_m) + 2)
    masks = [footprint_mask([quads[a], quads[b]], x_max, y_max, cell_m, shape)[0].ravel() for a, b in cands]
    covered = np.zeros(shape[0] * shape[1], dtype=np.int32)
    total = max(1, int(np.logical_or.reduce(masks).sum()))
    chosen: list[tuple[int, int]] = []
    want = int(dc["cover_times"])
    while len(chosen) < dc["max_pairs"]:
        gains = [int((m & (covered < want)).sum()) if c not in chosen else -1 for c, m in zip(cands, masks)]
        k = int(np.argmax(gains))
        if gains[k] < dc["min_gain_fraction"] * total:
            break
        chosen.append(cands[k])
        covered += masks[k]
    return chosen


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


def guide_field(src: np.ndarray, dst: np.ndarray, H: np.ndarray, shape: tuple[int, int], sigma_px: float
                ) -> tuple[np.ndarray, np.ndarray]:
    """(map_x, map_y): where each pixel of photo 1 is expected in photo 2, from the shared SfM points.

    The homography of the shared points (the ground plane) plus a smooth, Gaussian-weighted mean of
    the SfM matches' residuals from it: trees, walls and banks stand far off that plane (tens of pixels
    of parallax), more than the flow finds on its own; near an SfM match the guide follows the match,
    far from every match it is the homography. Computed on a grid 8× coarser, then upsampled."""
    import cv2

    h, w = shape
    Hinv = np.linalg.inv(H)
    f = 8
    gh, gw = (h + f - 1) // f, (w + f - 1) // f
    acc = np.zeros((gh, gw, 3), np.float32)
    pred = np.column_stack([src, np.ones(len(src))]) @ Hinv.T
    res = dst - pred[:, :2] / pred[:, 2:3]
    gi = np.clip((src[:, 1] / f).astype(int), 0, gh - 1)
    gj = np.clip((src[:, 0] / f).astype(int), 0, gw - 1)
    np.add.at(acc, (gi, gj), np.column_stack([res, np.ones(len(res))]).astype(np.float32))
    acc = cv2.GaussianBlur(acc, (0, 0), sigma_px / f)
    with np.errstate(divide="ignore", invalid="ignore"):
        corr = np.where(acc[..., 2:3] > 1e-3, acc[..., :2] / acc[..., 2:3], 0.0).astype(np.float32)
    # Far from every match the weight fades, and the guide with it, back to the homography.
    fade = np.clip(acc[..., 2:3] / 1e-2, 0.0, 1.0)
    corr = cv2.resize(corr * fade, (w, h), interpolation=cv2.INTER_LINEAR)
    ys, xs = np.mgrid[0:h, 0:w].astype(np.float32)
    q = np.stack([xs, ys, np.ones_like(xs)], axis=-1) @ Hinv.T.astype(np.float32)
    return q[..., 0] / q[..., 2] + corr[..., 0], q[..., 1] / q[..., 2] + corr[..., 1]


def _flow_matches(p1: _Photo, p2: _Photo, guide: tuple[np.ndarray, np.ndarray], dc: dict
                  ) -> tuple[np.ndarray, np.ndarray]:
    """Pixels of photo 1 (OpenCV coordinates, reduced) and where they are in photo 2, flow-consistent.

    Photo 2 is resampled along the guide (`guide_field`) so the flow only measures what the sparse
    model does not know; forward and backward flows must agree within `max_fb_px`."""
    import cv2

    h, w = p1.gray.shape
    gx, gy = guide
    warped = cv2.remap(p2.gray, gx, gy, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    inside = cv2.remap(np.full(p2.gray.shape, 255, np.uint8), gx, gy, cv2.INTER_NEAREST,
                       borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    dis = cv2.DISOpticalFlow_create(int(dc["dis_preset"]))
    fwd = dis.calc(p1.gray, warped, None)
    bwd = dis.calc(warped, p1.gray, None)
    step = int(dc["sample_step_px"])
    ys, xs = np.mgrid[0:h:step, 0:w:step]
    f = fwd[ys, xs]
    qx, qy = (xs + f[..., 0]).astype(np.float32), (ys + f[..., 1]).astype(np.float32)
    back = cv2.remap(bwd, qx, qy, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=(1e6, 1e6))
    ok_in = cv2.remap(inside, qx, qy, cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT, borderValue=0) == 255
    ok = ok_in & (np.linalg.norm(f + back, axis=-1) <= dc["max_fb_px"]) & _textured(p1.gray, dc["min_texture"])[ys, xs]
    src = np.column_stack([xs[ok], ys[ok]]).astype(float)
    dst = np.column_stack([bilinear(gx, qx[ok], qy[ok]), bilinear(gy, qx[ok], qy[ok])])
    return src, dst


def bilinear(img: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """`img` at the points (x, y), bilinearly, clamped to the edges (cv2.remap takes at most 32,767 points)."""
    h, w = img.shape
    x = np.clip(np.asarray(x, float), 0, w - 1.001)
    y = np.clip(np.asarray(y, float), 0, h - 1.001)
    x0, y0 = x.astype(int), y.astype(int)
    fx, fy = x - x0, y - y0
    top = img[y0, x0] * (1 - fx) + img[y0, x0 + 1] * fx
    bottom = img[y0 + 1, x0] * (1 - fx) + img[y0 + 1, x0 + 1] * fx
    return top * (1 - fy) + bottom * fy


def _to_colmap(px_cv: np.ndarray, scale: float) -> np.ndarray:
    """Reduced OpenCV pixel coordinates → full-size COLMAP ones (pixel centres at +0.5)."""
    return (px_cv + 0.5) / scale


def measure_pair(rec, a: View, b: View, ia: int, ib: int, photos: dict, dc: dict) -> tuple[PairPoints, dict]:
    """The ground points one pair measures: flow on the homography-warped partner, triangulated, filtered."""
    import cv2

    im1, im2 = rec.image(ia), rec.image(ib)
    o1, o2 = _observations(im1), _observations(im2)
    common = sorted(set(o1) & set(o2))
    info = {"a": a.name, "b": b.name, "shared": len(common), "kept": 0}
    if len(common) < 8:
        return PairPoints(np.zeros((0, 3)), np.zeros((0, 3), np.uint8)), info
    p1, p2 = photos[a.name], photos[b.name]
    s1 = np.array([o1[k] for k in common]) * p1.scale - 0.5
    s2 = np.array([o2[k] for k in common]) * p2.scale - 0.5
    H, _ = cv2.findHomography(s2, s1, cv2.RANSAC, 3.0)
    if H is None:
        return PairPoints(np.zeros((0, 3)), np.zeros((0, 3), np.uint8)), info
    guide = guide_field(s1, s2, H, p1.gray.shape, dc["guide_sigma_px"])
    src, dst = _flow_matches(p1, p2, guide, dc)
    cam1, cam2 = rec.cameras[im1.camera_id], rec.cameras[im2.camera_id]
    n1 = cam1.cam_from_img(_to_colmap(src, p1.scale))
    n2 = cam2.cam_from_img(_to_colmap(dst, p2.scale))
    d1 = np.column_stack([n1, np.ones(len(n1))]) @ a.R
    d2 = np.column_stack([n2, np.ones(len(n2))]) @ b.R
    X, s, u, angle = triangulate_midpoint(a.centre[None, :], d1, b.centre[None, :], d2)
    f1 = cam1.mean_focal_length() * p1.scale
    f2 = cam2.mean_focal_length() * p2.scale
    with np.errstate(invalid="ignore"):
        ok = (s > 0) & (u > 0) & (angle >= dc["min_angle_deg"]) & \
             (reprojection_px(X, a.R, a.t, n1, f1) <= dc["max_reproj_px"]) & \
             (reprojection_px(X, b.R, b.t, n2, f2) <= dc["max_reproj_px"])
    ok &= np.isfinite(X).all(axis=1)
    xi, yi = src[ok, 0].astype(int), src[ok, 1].astype(int)
    info.update(pixels=int(len(src)), kept=int(ok.sum()))
    return PairPoints(X[ok], p1.rgb[yi, xi]), info


def measure_pairs(rec, views: list[View], index: dict[int, int], pairs: list[tuple[int, int]], images_dir: Path,
                  dc: dict) -> tuple[list[PairPoints], list[dict]]:
    """Every chosen pair measured; each photo decoded once (reduced), a photo that cannot be read skipped."""
    ids = {k: iid for iid, k in index.items()}
    photos: dict[str, _Photo] = {}
    out, info = [], []
    for a, b in pairs:
        try:
            for k in (a, b):
                if views[k].name not in photos:
                    cam = rec.cameras[rec.image(ids[k]).camera_id]
                    photos[views[k].name] = _load_photo(images_dir / views[k].name, cam.width, dc["max_image_size"])
        except OSError as e:
            info.append({"a": views[a].name, "b": views[b].name, "error": str(e)})
            continue
        pts, i = measure_pair(rec, views[a], views[b], ids[a], ids[b], photos, dc)
        out.append(pts)
        info.append(i)
    return out, info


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
        measured, per_pair = measure_pairs(rec, views, index, pairs, Path(images_dir), dc)
        xyz, rgb, agreeing, stats = fuse_cells(measured, conf["terrain"]["cell_m"], dc["agree_m"],
                                               dc["min_pairs"])
    summary = {"enabled": True, "pairs": len(pairs), "image_size": dc["max_image_size"],
               "pixels_triangulated": int(sum(len(p.xyz) for p in measured)), "per_pair": per_pair, **stats,
               "seconds": stages.timings_s.get("dense")}
    return DenseResult(xyz, rgb, agreeing, quads, summary)
