"""The pure maths of comparing two maps of a site: rigid fits, terrain ICP, re-gridding, thresholds, regions.

No I/O and no pipeline objects: arrays in, arrays out, so each piece is tested on synthetic ground with a
known answer. `align` and `change` compose them. Grids follow `terrain.Dem`: row 0 the north edge
(`y_max`), column 0 the west edge (`x_min`), {W} east-north-up.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass

import numpy as np

__all__ = ["IcpResult", "cell_spread", "coarse_search", "footprint_polygon", "grow_regions", "icp_point_to_plane",
           "relief", "relief_score", "relief_search",
           "rigid_fit", "rot_z", "sample_surface", "transform"]


def transform(T: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """Points (N, 3) moved by the 4x4 rigid `T`."""
    p = np.asarray(pts, float).reshape(-1, 3)
    return p @ T[:3, :3].T + T[:3, 3]


def rot_z(deg: float, about=(0.0, 0.0)) -> np.ndarray:
    """4x4 turn by `deg` counter-clockwise about the vertical through `about` (x, y)."""
    a = math.radians(deg)
    T = np.eye(4)
    T[:2, :2] = [[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]]
    c = np.array([about[0], about[1], 0.0])
    T[:3, 3] = c - T[:3, :3] @ c
    return T


def rigid_fit(src: np.ndarray, dst: np.ndarray) -> tuple[np.ndarray, float]:
    """(T, rms): the least-squares rigid motion (Kabsch, no scale) with dst ≈ T src, and its residual RMS."""
    s, d = np.asarray(src, float).reshape(-1, 3), np.asarray(dst, float).reshape(-1, 3)
    cs, cd = s.mean(axis=0), d.mean(axis=0)
    U, _, Vt = np.linalg.svd((s - cs).T @ (d - cd))
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(Vt.T @ U.T))])
    R = Vt.T @ D @ U.T
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = cd - R @ cs
    rms = float(np.sqrt(np.mean(np.sum((transform(T, s) - d) ** 2, axis=1))))
    return T, rms


def sample_surface(heights: np.ndarray, x_min: float, y_max: float, cell_m: float, x, y):
    """(h, dh/dx, dh/dy) of the bilinear surface through the cell centres at (x, y); NaN where any of the
    four surrounding cells is empty. The gradient is the surface's own, so ICP's linearisation is exact."""
    rows, cols = heights.shape
    u = (np.asarray(x, float) - x_min) / cell_m - 0.5
    v = (y_max - np.asarray(y, float)) / cell_m - 0.5
    c0, r0 = np.floor(u).astype(np.int64), np.floor(v).astype(np.int64)
    fu, fv = u - c0, v - r0
    ok = (c0 >= 0) & (r0 >= 0) & (c0 + 1 < cols) & (r0 + 1 < rows)
    cc, rr = np.where(ok, c0, 0), np.where(ok, r0, 0)
    h00, h01 = heights[rr, cc], heights[rr, cc + 1]
    h10, h11 = heights[rr + 1, cc], heights[rr + 1, cc + 1]
    h = (h00 * (1 - fu) + h01 * fu) * (1 - fv) + (h10 * (1 - fu) + h11 * fu) * fv
    gx = ((h01 - h00) * (1 - fv) + (h11 - h10) * fv) / cell_m
    gy = -((h10 - h00) * (1 - fu) + (h11 - h01) * fu) / cell_m
    bad = ~ok | ~np.isfinite(h)
    return np.where(bad, np.nan, h), np.where(bad, np.nan, gx), np.where(bad, np.nan, gy)


@dataclass(frozen=True)
class IcpResult:
    T: np.ndarray
    """4x4: x_old = T @ x_new."""
    rms_m: float
    """Point-to-plane RMS of the inliers of the last iteration."""
    inliers: int
    overlap: float
    """Share of the points that fall on the old surface at the solution."""
    iterations: int
    converged: bool
    conditioning: float
    """Weakest / strongest eigenvalue of the (scaled) normal equations: ~0 on flat or one-way sloped ground."""


def _residuals(T, pts, surf):
    p = transform(T, pts)
    h, gx, gy = sample_surface(*surf, p[:, 0], p[:, 1])
    ok = np.isfinite(h)
    norm = np.sqrt(1.0 + gx * gx + gy * gy)
    n = np.column_stack([-gx, -gy, np.ones_like(gx)]) / norm[:, None]
    return p, (p[:, 2] - h) / norm, n, ok


def _icp_step(p, d, n, sel, L):
    """One Gauss-Newton step (ω, t) about the inliers' centroid, and the scaled normal equations' conditioning."""
    c = p[sel].mean(axis=0)
    J = np.hstack([np.cross(p[sel] - c, n[sel]), n[sel]])
    A = J.T @ J
    S = np.diag([1 / L, 1 / L, 1 / L, 1, 1, 1])
    ev = np.linalg.eigvalsh(S @ A @ S)
    cond = float(ev[0] / ev[-1]) if ev[-1] > 0 else 0.0
    delta = np.linalg.lstsq(A, -J.T @ d[sel], rcond=None)[0]
    w, t = delta[:3], delta[3:]
    th = float(np.linalg.norm(w))
    K = np.array([[0, -w[2], w[1]], [w[2], 0, -w[0]], [-w[1], w[0], 0]]) / (th if th > 0 else 1.0)
    R = np.eye(3) + math.sin(th) * K + (1 - math.cos(th)) * K @ K
    D = np.eye(4)
    D[:3, :3] = R
    D[:3, 3] = c - R @ c + t
    return D, float(np.linalg.norm(t) + L * th), cond


def icp_point_to_plane(pts: np.ndarray, surf: tuple, T0: np.ndarray, trims=(0.9, 0.8, 0.7), max_iter: int = 60,
                       tol_m: float = 1e-4) -> IcpResult:
    """Trimmed point-to-plane ICP (6 DoF) of `pts` (new {W}) against the surface `surf` = (heights, x_min,
    y_max, cell_m) of the old DEM, from `T0`. Each stage keeps the `trim` share of the points with the
    smallest residuals that are also within 3 robust sigmas (changed ground and the other flight's
    debris drop out); a stage ends when a step moves the points less than `tol_m`."""
    T, it, step, cond = np.asarray(T0, float).copy(), 0, np.inf, 0.0
    L = float(np.sqrt(np.mean(np.sum((pts[:, :2] - pts[:, :2].mean(axis=0)) ** 2, axis=1)))) + 1e-9
    per_stage = max(1, max_iter // max(1, len(trims)))
    sel = np.zeros(len(pts), bool)
    for trim in trims:
        for _ in range(per_stage):
            p, d, n, ok = _residuals(T, pts, surf)
            if ok.sum() < 50:
                return IcpResult(T, math.inf, 0, float(ok.mean()), it, False, 0.0)
            a = np.abs(d[ok])
            mad = 1.4826 * float(np.median(np.abs(d[ok] - np.median(d[ok])))) + 1e-4
            sel = ok & (np.abs(d) <= min(float(np.quantile(a, trim)), 3.0 * mad + abs(float(np.median(d[ok])))))
            D, step, cond = _icp_step(p, d, n, sel, L)
            T, it = D @ T, it + 1
            if step < tol_m:
                break
    p, d, n, ok = _residuals(T, pts, surf)
    rms = float(np.sqrt(np.mean(d[sel & ok] ** 2))) if (sel & ok).any() else math.inf
    return IcpResult(T, rms, int((sel & ok).sum()), float(ok.mean()), it, bool(step < tol_m), cond)


def coarse_search(pts: np.ndarray, surf: tuple, T0: np.ndarray, half_m: float, step_m: float, yaw_half_deg: float,
                  yaw_step_deg: float, min_overlap: float) -> tuple[np.ndarray | None, float]:
    """(T, score): the best of a grid of turns about the points' centre and shifts around `T0`, scored
    by the median |height residual| after the best vertical shift (robust to changed ground); each
    candidate samples the nearest cell only. (None, inf) when no candidate overlaps enough."""
    heights, x_min, y_max, cell = surf
    p0 = transform(T0, pts)
    ctr = p0[:, :2].mean(axis=0)
    shifts = np.arange(-half_m, half_m + 1e-9, step_m)
    yaws = np.arange(-yaw_half_deg, yaw_half_deg + 1e-9, yaw_step_deg) if yaw_step_deg > 0 else np.zeros(1)
    dx, dy = (a.ravel() for a in np.meshgrid(shifts, shifts, indexing="xy"))
    best, best_T = math.inf, None
    for yaw in yaws:
        Rz = rot_z(float(yaw), ctr)
        q = transform(Rz, p0)
        r = np.floor((y_max - (q[None, :, 1] + dy[:, None])) / cell).astype(np.int64)
        c = np.floor((q[None, :, 0] + dx[:, None] - x_min) / cell).astype(np.int64)
        ok = (r >= 0) & (r < heights.shape[0]) & (c >= 0) & (c < heights.shape[1])
        h = np.where(ok, heights[np.where(ok, r, 0), np.where(ok, c, 0)], np.nan)
        res = q[None, :, 2] - h
        frac = np.isfinite(res).mean(axis=1)
        with np.errstate(all="ignore"), warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)     # all-NaN rows: candidates off the map
            med = np.nanmedian(np.where(frac[:, None] >= min_overlap, res, np.nan), axis=1)
            score = np.nanmedian(np.abs(res - med[:, None]), axis=1)
        score = np.where(frac >= min_overlap, score, np.inf)
        k = int(np.argmin(score))
        if score[k] < best:
            S = np.eye(4)
            S[:3, 3] = [dx[k], dy[k], med[k] * -1.0]
            best, best_T = float(score[k]), S @ Rz @ T0
    return best_T, best


def cell_spread(points: np.ndarray, heights: np.ndarray, x_min: float, y_max: float, cell_m: float) -> np.ndarray:
    """Per-cell median absolute deviation of the points' heights from the cell's height (NaN: no point)."""
    rows, cols = heights.shape
    p = np.asarray(points, float).reshape(-1, 3)
    r = np.floor((y_max - p[:, 1]) / cell_m).astype(np.int64)
    c = np.floor((p[:, 0] - x_min) / cell_m).astype(np.int64)
    ok = (r >= 0) & (r < rows) & (c >= 0) & (c < cols)
    flat = r[ok] * cols + c[ok]
    dev = np.abs(p[ok, 2] - heights.ravel()[flat])
    keep = np.isfinite(dev)
    flat, dev = flat[keep], dev[keep]
    order = np.lexsort((dev, flat))
    flat, dev = flat[order], dev[order]
    out = np.full(rows * cols, np.nan)
    if len(flat) == 0:
        return out.reshape(rows, cols)
    uniq, start, counts = np.unique(flat, return_index=True, return_counts=True)
    out[uniq] = 0.5 * (dev[start + (counts - 1) // 2] + dev[start + counts // 2])
    return out.reshape(rows, cols)


def footprint_polygon(corners_w: np.ndarray, M: np.ndarray | None, margin_m: float) -> np.ndarray:
    """(4, 2) {W} x, y of the machine's footprint: the marker corners' extent plus `margin_m`, a box in
    the machine frame {R} when M is known (as `terrain_stage.machine_mask` excludes it), else in {W}."""
    c = np.asarray(corners_w, float).reshape(-1, 3)
    if M is not None:
        c_r = (c - M[:3, 3]) @ M[:3, :3]
    else:
        c_r = c
    lo, hi = c_r[:, :2].min(axis=0) - margin_m, c_r[:, :2].max(axis=0) + margin_m
    box = np.array([[lo[0], lo[1], 0], [hi[0], lo[1], 0], [hi[0], hi[1], 0], [lo[0], hi[1], 0]], float)
    if M is not None:
        box[:, 2] = c_r[:, 2].mean()
        box = box @ M[:3, :3].T + M[:3, 3]
    return box[:, :2]


def grow_regions(dod: np.ndarray, sigma: np.ndarray, threshold: np.ndarray, compared: np.ndarray,
                 grow_k: float, min_cells: int) -> tuple[np.ndarray, list[tuple[str, np.ndarray]]]:
    """(changed, regions): cells at or over `threshold` seed regions of one sign (cut, fill) that grow
    through same-signed neighbours over `grow_k`·sigma (hysteresis: a pit's shallow skirt belongs to
    it); a region counts when it holds at least `min_cells` seed cells. Each region: (kind, its mask).

    `changed` is the seed cells of the counted regions only: the cells whose change is over the
    detection threshold. The grown skirt counts in a region's volume, but a cell under the threshold
    is not reported as changed (on the `tiny` dig pair, flagging the skirt put 1.5 % of the ground that
    truly moved less than 10 cm in the changed mask; the seeds alone, 0.4 %)."""
    from scipy import ndimage

    changed = np.zeros(dod.shape, bool)
    regions: list[tuple[str, np.ndarray]] = []
    d = np.where(compared, dod, 0.0)
    for kind, sign in (("cut", -1.0), ("fill", 1.0)):
        s = sign * d
        seed = compared & (s >= threshold)
        low = compared & ((s >= grow_k * sigma) | seed)
        labels, n = ndimage.label(low, structure=np.ones((3, 3), int))
        if n == 0:
            continue
        seeds_per = np.bincount(labels[seed], minlength=n + 1)
        for lab in np.nonzero(seeds_per >= max(1, min_cells))[0]:
            if lab == 0:
                continue
            m = labels == lab
            changed |= m & seed
            regions.append((kind, m))
    return changed, regions



def relief(heights: np.ndarray, cell_m: float, window_m: float) -> np.ndarray:
    """The ground's relief: each cell's height less the mean of its `window_m` neighbourhood (NaN-aware).

    The mean of a plane over a centred window is the plane's own height, so a uniform slope drops out
    and what is left are the pits, mounds, ruts and edges: the only things that fix a horizontal
    position on a sloped site (point-to-plane ICP slides freely along a plane's contours)."""
    from scipy import ndimage

    k = max(3, 2 * int(round(window_m / (2.0 * cell_m))) + 1)
    ok = np.isfinite(heights)
    w = ndimage.uniform_filter(ok.astype(float), k, mode="constant")
    s = ndimage.uniform_filter(np.where(ok, heights, 0.0), k, mode="constant")
    with np.errstate(invalid="ignore", divide="ignore"):
        mean = s / w
    return np.where(ok & (w > 0.5), heights - mean, np.nan)


def _grid_sample(grid: np.ndarray, x_min: float, y_max: float, cell: float, x: np.ndarray, y: np.ndarray):
    r = np.floor((y_max - y) / cell).astype(np.int64)
    c = np.floor((x - x_min) / cell).astype(np.int64)
    ok = (r >= 0) & (r < grid.shape[0]) & (c >= 0) & (c < grid.shape[1])
    return np.where(ok, grid[np.where(ok, r, 0), np.where(ok, c, 0)], np.nan)


def relief_score(xy: np.ndarray, r_new: np.ndarray, rel_old: tuple, cap_m: float, min_overlap: float) -> np.ndarray:
    """(K,) truncated mean squared relief mismatch of K candidate placements `xy` (K, N, 2) of N points
    whose relief is `r_new`, on the old relief grid `rel_old` = (relief, x_min, y_max, cell_m); the cap
    keeps changed ground from dominating; inf where fewer than `min_overlap` of the points land."""
    g, x_min, y_max, cell = rel_old
    ro = _grid_sample(g, x_min, y_max, cell, xy[..., 0], xy[..., 1])
    d2 = np.minimum((ro - r_new[None, :]) ** 2, cap_m * cap_m)
    ok = np.isfinite(d2)
    frac = ok.mean(axis=1)
    score = np.where(ok, d2, 0.0).sum(axis=1) / np.maximum(1, ok.sum(axis=1))
    return np.where(frac >= min_overlap, score, np.inf)


def relief_search(pts: np.ndarray, r_new: np.ndarray, rel_old: tuple, T0: np.ndarray, half_m: float, step_m: float,
                  yaw_half_deg: float, yaw_step_deg: float, cap_m: float, min_overlap: float,
                  levels: int = 3) -> tuple[np.ndarray | None, float]:
    """(T, score): the horizontal placement (x, y, yaw about the points' centre) of `pts` (new {W}, with
    relief `r_new`) that best matches the old relief, from `T0`; a grid search refined `levels` times
    around its best, each level a fifth of the step (the relief of a pit holds it to a few cm where
    heights alone leave a sloped plane free). (None, inf) when no candidate overlaps enough."""
    T, best = np.asarray(T0, float), math.inf
    for level in range(levels):
        p0 = transform(T, pts)
        ctr = p0[:, :2].mean(axis=0)
        shifts = np.arange(-half_m, half_m + 1e-9, step_m)
        yaws = np.arange(-yaw_half_deg, yaw_half_deg + 1e-9, yaw_step_deg) if yaw_step_deg > 0 else np.zeros(1)
        dx, dy = (a.ravel() for a in np.meshgrid(shifts, shifts, indexing="xy"))
        found = None
        for yaw in yaws:
            q = transform(rot_z(float(yaw), ctr), p0)[:, :2]
            s = relief_score(q[None] + np.column_stack([dx, dy])[:, None, :], r_new, rel_old, cap_m, min_overlap)
            k = int(np.argmin(s))
            if s[k] < best or (found is None and np.isfinite(s[k]) and level > 0 and s[k] <= best):
                S = np.eye(4)
                S[:2, 3] = [dx[k], dy[k]]
                best, found = float(s[k]), S @ rot_z(float(yaw), ctr) @ T
        if found is None and level == 0:
            return None, math.inf
        T = found if found is not None else T
        half_m, step_m = step_m, step_m / 5.0
        yaw_half_deg, yaw_step_deg = yaw_step_deg, yaw_step_deg / 5.0
    return T, best
