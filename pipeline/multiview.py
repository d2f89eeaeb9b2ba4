"""Multi-view triangulation of single points (marker corners): DLT, Gauss-Newton refinement, outliers.

Pure numpy. Observations are *normalised* image coordinates (undistorted, ``K⁻¹ x``) with a camera
pose ``x_cam = R x_world + t`` per view; reprojection errors are converted back to pixels with each
view's focal length so thresholds read in pixels.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass

import numpy as np

__all__ = ["TriangulatedPoint", "refine_point", "reprojection_errors", "triangulate_dlt", "triangulate_robust"]


def triangulate_dlt(rotations: np.ndarray, translations: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """Linear (DLT) triangulation from N ≥ 2 views; rows of ``[R|t]`` and normalised points ``xy``."""
    R = np.asarray(rotations, dtype=float).reshape(-1, 3, 3)
    t = np.asarray(translations, dtype=float).reshape(-1, 3)
    xy = np.asarray(xy, dtype=float).reshape(-1, 2)
    P = np.concatenate([R, t[:, :, None]], axis=2)  # (N, 3, 4)
    a = np.concatenate([xy[:, 0:1] * P[:, 2] - P[:, 0], xy[:, 1:2] * P[:, 2] - P[:, 1]], axis=0)
    a /= np.linalg.norm(a, axis=1, keepdims=True)
    _, _, vt = np.linalg.svd(a)
    X = vt[-1]
    if abs(X[3]) < 1e-12:
        return np.full(3, np.nan)
    return X[:3] / X[3]


def _project(R, t, X):
    xc = R @ X + t  # (N, 3)
    return xc[:, :2] / xc[:, 2:3], xc


def reprojection_errors(rotations, translations, xy, X, focal_px) -> np.ndarray:
    """Per-view reprojection error [px] of world point X."""
    R = np.asarray(rotations, dtype=float).reshape(-1, 3, 3)
    t = np.asarray(translations, dtype=float).reshape(-1, 3)
    proj, xc = _project(R, t, np.asarray(X, dtype=float))
    err = np.linalg.norm(proj - np.asarray(xy, dtype=float).reshape(-1, 2), axis=1) * np.asarray(focal_px, float)
    err[xc[:, 2] <= 0] = np.inf  # behind the camera
    return err


def refine_point(rotations, translations, xy, X0, focal_px=1.0, iterations: int = 10) -> np.ndarray:
    """Gauss-Newton on the (focal-weighted) reprojection error, starting from X0."""
    R = np.asarray(rotations, dtype=float).reshape(-1, 3, 3)
    t = np.asarray(translations, dtype=float).reshape(-1, 3)
    xy = np.asarray(xy, dtype=float).reshape(-1, 2)
    f = np.broadcast_to(np.asarray(focal_px, dtype=float), (len(R),))
    X = np.asarray(X0, dtype=float).copy()
    for _ in range(iterations):
        xc = np.einsum("nij,j->ni", R, X) + t
        z = xc[:, 2]
        if (z <= 0).any():
            break
        r = (xc[:, :2] / z[:, None] - xy) * f[:, None]  # (N, 2)
        # d(x/z)/dX = (R0 - x/z R2) / z
        j = (R[:, :2, :] - (xc[:, :2] / z[:, None])[:, :, None] * R[:, 2:3, :]) / z[:, None, None]
        j = j * f[:, None, None]
        jj = j.reshape(-1, 3)
        rr = r.reshape(-1)
        try:
            dx = np.linalg.lstsq(jj, -rr, rcond=None)[0]
        except np.linalg.LinAlgError:
            break
        X = X + dx
        if np.linalg.norm(dx) < 1e-10 * (1.0 + np.linalg.norm(X)):
            break
    return X


@dataclass(frozen=True)
class TriangulatedPoint:
    X: np.ndarray
    """World point, or NaN when not triangulated."""
    views: int
    inlier_views: tuple[int, ...]
    """Indices (into the given observations) used in the final estimate."""
    reproj_px: np.ndarray
    """Per-observation reprojection error [px] (outliers included)."""
    rms_px: float
    max_angle_deg: float
    """Largest angle between two inlier viewing rays (triangulation strength)."""

    @property
    def ok(self) -> bool:
        return bool(np.isfinite(self.X).all())


def _best_seed(solve, n: int, max_reproj_px: float):
    """The views that agree with the best pair of views (the seed when a bad view drags the DLT)."""
    best = None
    pairs = itertools.combinations(range(n), 2)
    if n > 12:  # enough views: sample pairs deterministically rather than all n²/2
        rng = np.random.default_rng(0)
        pairs = {tuple(sorted(rng.choice(n, 2, replace=False))) for _ in range(80)}
    for pair in pairs:
        Xp, ep = solve(pair)
        if Xp is None:
            continue
        inl = np.flatnonzero(ep <= max_reproj_px)
        score = (len(inl), -float(np.sum(np.minimum(ep, max_reproj_px))))
        if best is None or score > best[0]:
            best = (score, inl)
    return None if best is None else best[1]


def _drop_worst(solve, idx: list[int], X, err, max_reproj_px: float, min_views: int):
    """(X, errors, views): the worst view dropped until all pass, then the views that agree taken back
    (a seed pair may have left good ones out); None when too few views are left."""
    n = len(err)
    while len(idx) >= min_views:
        worst = max(idx, key=lambda i: err[i])
        if err[worst] <= max_reproj_px:
            break
        idx.remove(worst)
        if len(idx) < min_views:
            return None
        X, err = solve(idx)
        if X is None:
            return None
    more = [i for i in range(n) if err[i] <= max_reproj_px]
    if set(more) != set(idx) and len(more) >= len(idx):
        X2, err2 = solve(more)
        if X2 is not None and (err2[more] <= max_reproj_px).all():
            X, err, idx = X2, err2, more
    return X, err, idx


def _ray_angle_deg(R, t, X, idx) -> float:
    centres = -np.einsum("nji,nj->ni", R[list(idx)], t[list(idx)])
    rays = X - centres
    rays /= np.linalg.norm(rays, axis=1, keepdims=True)
    best = 0.0
    for a, b in itertools.combinations(range(len(rays)), 2):
        best = max(best, math.degrees(math.acos(max(-1.0, min(1.0, float(rays[a] @ rays[b]))))))
    return best


def triangulate_robust(rotations, translations, xy, focal_px, *, max_reproj_px: float = 2.0,
                       min_views: int = 2, min_angle_deg: float = 1.0) -> TriangulatedPoint:
    """DLT on every view, refine, then drop the worst view while any exceeds `max_reproj_px`.

    With few views a bad one drags the DLT, so when the all-view estimate fails the threshold, every
    pair of views is tried as a seed and the one with most views agreeing is kept (small N: exact).
    """
    R = np.asarray(rotations, dtype=float).reshape(-1, 3, 3)
    t = np.asarray(translations, dtype=float).reshape(-1, 3)
    xy = np.asarray(xy, dtype=float).reshape(-1, 2)
    f = np.broadcast_to(np.asarray(focal_px, dtype=float), (len(R),)).copy()
    n = len(R)
    nan = TriangulatedPoint(np.full(3, np.nan), n, (), np.full(n, np.inf), float("inf"), 0.0)
    if n < min_views:
        return nan

    def solve(idx):
        idx = list(idx)
        X = triangulate_dlt(R[idx], t[idx], xy[idx])
        if not np.isfinite(X).all():
            return None, None
        X = refine_point(R[idx], t[idx], xy[idx], X, f[idx])
        return X, reprojection_errors(R, t, xy, X, f)

    idx = list(range(n))
    X, err = solve(idx)
    if X is None or not (err[idx] <= max_reproj_px).all():
        seed = _best_seed(solve, n, max_reproj_px)
        if seed is None or len(seed) < min_views:
            return nan
        idx = list(seed)
        X, err = solve(idx)
        if X is None:
            return nan
    found = _drop_worst(solve, idx, X, err, max_reproj_px, min_views)
    if found is None:
        return nan
    X, err, idx = found
    angle = _ray_angle_deg(R, t, X, idx)
    if angle < min_angle_deg:
        return TriangulatedPoint(np.full(3, np.nan), n, tuple(idx), err, float("inf"), angle)
    rms = float(np.sqrt(np.mean(err[idx] ** 2)))
    return TriangulatedPoint(X, n, tuple(sorted(idx)), err, rms, angle)
