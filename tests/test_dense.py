"""The dense stage's maths and the DEM's confidence band, on synthetic data with a known truth.

Two posed pinhole cameras over a textured plane test the whole pair path (rectification, SGBM,
triangulation, filters) without SfM; the rest are the pure functions one by one.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from slopemap.pipeline import dense, terrain
from slopemap.pipeline.confs import get_conf


def _look_down(centre, yaw_deg=0.0):
    """(R, t) of a nadir camera at `centre`: image x along world x, image y along world −y (at yaw 0)."""
    c, s = math.cos(math.radians(yaw_deg)), math.sin(math.radians(yaw_deg))
    # Rows: camera axes in world coordinates (x right, y down, z forward = world −z).
    R = np.array([[c, s, 0.0], [s, -c, 0.0], [0.0, 0.0, -1.0]])
    t = -R @ np.asarray(centre, float)
    return R, t


def test_triangulate_midpoint_recovers_known_points_and_angles():
    rng = np.random.default_rng(0)
    X = rng.uniform([-5, -5, 0], [5, 5, 2], size=(200, 3))
    c1, c2 = np.array([0.0, -2.0, 20.0]), np.array([0.0, 2.0, 20.0])
    Xh, s, u, angle = dense.triangulate_midpoint(c1, X - c1, c2, X - c2)
    np.testing.assert_allclose(Xh, X, atol=1e-9)
    assert (s > 0).all() and (u > 0).all()
    expect = np.degrees(np.arccos(np.sum((X - c1) * (X - c2), axis=1)
                                  / np.linalg.norm(X - c1, axis=1) / np.linalg.norm(X - c2, axis=1)))
    np.testing.assert_allclose(angle, expect, atol=1e-9)
    # Rays pointing away from the point: behind the camera (negative range).
    _, s_back, _, _ = dense.triangulate_midpoint(c1, c1 - X, c2, X - c2)
    assert (s_back < 0).all()


def test_reprojection_px_measures_the_offset_in_pixels():
    R, t = _look_down([0, 0, 10])
    X = np.array([[1.0, 2.0, 0.0]])
    xc = R @ X[0] + t
    n = (xc[:2] / xc[2])[None, :]
    assert dense.reprojection_px(X, R, t, n, 1000.0)[0] == pytest.approx(0.0, abs=1e-9)
    assert dense.reprojection_px(X, R, t, n + [[0.003, 0.004]], 1000.0)[0] == pytest.approx(5.0)


def test_footprint_quad_of_a_nadir_camera_and_none_looking_up():
    R, t = _look_down([3.0, 4.0, 12.0])
    corners = np.array([[-0.5, -0.25], [0.5, -0.25], [0.5, 0.25], [-0.5, 0.25]])  # normalised
    q = dense.footprint_quad(R, t, corners, ground_z=2.0)
    # Height 10 m: a 10 m (image x, world x) × 5 m rectangle centred under the camera.
    assert q.mean(axis=0) == pytest.approx([3.0, 4.0])
    assert np.ptp(q[:, 0]) == pytest.approx(10.0) and np.ptp(q[:, 1]) == pytest.approx(5.0)
    up = np.diag([1.0, 1.0, 1.0])  # optical axis along world +z
    assert dense.footprint_quad(up, -up @ np.array([0, 0, 12.0]), corners, 2.0) is None
    assert dense.footprint_quad(R, t, corners, ground_z=20.0) is None  # camera below the plane


def test_footprint_mask_counts_cells_seen_twice():
    a = np.array([[0, 0], [10, 0], [10, 10], [0, 10]], float)
    b = a + [5, 0]
    mask, views = dense.footprint_mask([a, b], x_min=0.0, y_max=20.0, cell_m=0.5, shape=(40, 40))
    assert views.max() == 2
    # The overlap is 5 m × 10 m = 200 cells of 0.25 m².
    assert abs(int(mask.sum()) - 200) <= 30
    # North-up grid: columns run east from x_min, rows south from y_max.
    X = 0.0 + (np.arange(40) + 0.5) * 0.5
    cols = np.nonzero(mask.any(axis=0))[0]
    assert X[cols].min() > 4.5 and X[cols].max() < 10.5
    Y = 20.0 - (np.arange(40) + 0.5) * 0.5
    rows = np.nonzero(mask.any(axis=1))[0]
    assert Y[rows].min() > -0.5 and Y[rows].max() < 10.5


def test_fuse_cells_median_outvotes_a_wrong_pair_and_drops_a_split_cell():
    cell = 0.5
    # Cell A (centre 0.25, 0.25): three pairs, one wrong by 2 m. Cell B (centre 1.25, 0.25): two
    # pairs 1 m apart (no majority: left out). Cell C: one pair only (kept).
    p1 = dense.PairPoints(np.array([[0.2, 0.2, 1.0], [0.3, 0.3, 1.02], [1.2, 0.2, 0.0], [2.2, 0.2, 5.0]]),
                          np.full((4, 3), 100, np.uint8))
    p2 = dense.PairPoints(np.array([[0.1, 0.1, 1.04], [1.3, 0.3, 1.0]]), np.full((2, 3), 200, np.uint8))
    p3 = dense.PairPoints(np.array([[0.4, 0.4, 3.0]]), np.zeros((1, 3), np.uint8))
    xyz, rgb, agreeing, stats = dense.fuse_cells([p1, p2, p3], cell, agree_m=0.1)
    got = {(round(x, 2), round(y, 2)): (z, n) for (x, y, z), n in zip(xyz, agreeing)}
    assert set(got) == {(0.25, 0.25), (2.25, 0.25)}
    z, n = got[(0.25, 0.25)]
    assert n == 2 and z == pytest.approx(np.median([1.01, 1.04]))
    assert got[(2.25, 0.25)] == (5.0, 1)
    assert stats["cells_with_several_pairs"] == 2 and stats["pair_cells_disagreeing"] == 3


def test_fuse_cells_rough_ground_widens_the_tolerance():
    rng = np.random.default_rng(1)
    # 4 × 4 cells of rough ground (pairs scatter by ±1 m): with rough_sigma the cells are kept.
    pts = []
    for k in range(2):
        xy = np.array([[0.25 + 0.5 * i, 0.25 + 0.5 * j] for i in range(4) for j in range(4)])
        z = rng.normal(0.0, 1.0, len(xy))
        pts.append(dense.PairPoints(np.column_stack([xy, z]), np.zeros((len(xy), 3), np.uint8)))
    strict = dense.fuse_cells(pts, 0.5, agree_m=0.1)[0]
    rough = dense.fuse_cells(pts, 0.5, agree_m=0.1, rough_sigma=3.0)[0]
    assert len(strict) < 16 and len(rough) == 16


def test_disparity_range_covers_the_sparse_disparities_with_margin():
    d = np.array([100.0, 120, 130, 140, 150, 110, 125, 135, 145, np.nan])
    lo, n = dense.disparity_range(d, 16.0, 256)
    assert lo <= 100 - 16 + 1 and lo + n >= 150 + 16 - 1 and n % 16 == 0
    assert dense.disparity_range(np.linspace(0, 1000, 50), 16.0, 256) is None
    assert dense.disparity_range(np.array([1.0, 2.0]), 16.0, 256) is None


def test_confidence_band_fill_holes_and_coverage():
    h = np.full((6, 6), np.nan)
    h[1:5, 1:5] = 2.0
    h[2, 2] = np.nan                      # a one-cell hole: interpolated
    footprint = np.zeros((6, 6), bool)
    footprint[1:5, 1:5] = True
    filled_h, filled = terrain.fill_holes(h, footprint, 1)
    assert filled[2, 2] and filled.sum() == 1 and filled_h[2, 2] == pytest.approx(2.0)
    sparse = np.zeros((6, 6), int)
    dense_n = np.zeros((6, 6), int)
    sparse[1, 1:5] = 1
    dense_n[2:5, 1:5] = 3
    dense_n[2, 2] = 0
    band = terrain.confidence_band(sparse, dense_n, filled)
    assert band[1, 1] == terrain.SPARSE and band[3, 3] == terrain.DENSE and band[2, 2] == terrain.INTERPOLATED
    assert band[0, 0] == terrain.EMPTY
    c = terrain.coverage(band, footprint)
    assert c["footprint_cells"] == 16
    assert c["measured_fraction"] == pytest.approx(15 / 16, abs=1e-4)
    assert c["dense_fraction"] == pytest.approx(11 / 16, abs=1e-4)
    assert c["interpolated_fraction"] == pytest.approx(1 / 16, abs=1e-4)
    # A wide gap is not invented: no measured neighbour within the radius.
    g = np.full((9, 9), np.nan)
    g[:, 0] = 1.0
    _, f2 = terrain.fill_holes(g, np.ones((9, 9), bool), 1)
    assert not f2[:, 3:].any()


def _textured_plane_photo(R, t, K, size, texture):
    """What a pinhole camera (R, t, K) sees of the textured plane z = 0 (texture 1 px = 1 cm)."""
    import cv2

    w, h = size
    # Plane → image homography for z = 0: K [r1 r2 t]; texture pixel (u, v) at world (u, v) cm.
    Hp = K @ np.column_stack([R[:, 0], R[:, 1], t])
    S = np.diag([0.01, 0.01, 1.0])
    return cv2.warpPerspective(texture, Hp @ S, (w, h), flags=cv2.INTER_LINEAR)


@pytest.mark.parametrize("b", [[0.0, 8.0], [0.0, -8.0], [8.0, 0.0], [-8.0, 0.0]], ids=["down", "up", "right", "left"])
def test_a_rectified_pair_over_a_plane_measures_the_plane(b):
    """Two nadir cameras 8 m apart, 20 m over a textured plane, the partner on each side of the
    photo (a vertical baseline is transposed, a negative one mirrored): the points lie on the plane."""
    import cv2

    rng = np.random.default_rng(3)
    tex = cv2.GaussianBlur((rng.random((2600, 2600)) * 255).astype(np.uint8), (0, 0), 1.5)
    size = (800, 600)
    K = np.array([[600.0, 0, 399.5], [0, 600.0, 299.5], [0, 0, 1]])
    D = np.zeros(4)
    Ra, ta = _look_down([12.5 - b[0] / 2, 13.0 - b[1] / 2, 20.0])
    Rb, tb = _look_down([12.5 + b[0] / 2, 13.0 + b[1] / 2, 20.0])
    ga, gb = (_textured_plane_photo(R, t, K, size, tex) for R, t in ((Ra, ta), (Rb, tb)))
    R = Rb @ Ra.T
    r, maps = dense.rectify(K, D, K, D, size, R, tb - R @ ta)
    d_true = 600.0 * 8.0 / 20.0  # f B / Z, the same for every pixel of a fronto-parallel plane
    conf = get_conf("fast")["dense"]
    x1, x2 = dense.match_rows(ga, gb, r, maps, (int(d_true) - 32, 64), conf)
    d1, _ = dense.rays_world(x1, r.K, r.R1, Ra)
    d2, _ = dense.rays_world(x2, r.K, r.R2, Rb)
    X, s, u, _ = dense.triangulate_midpoint(-Ra.T @ ta, d1, -Rb.T @ tb, d2)
    good = (s > 0) & (u > 0)
    assert good.sum() > 20_000
    z = X[good, 2]
    assert abs(np.median(z)) < 0.02 and np.percentile(np.abs(z), 95) < 0.15


def test_choose_pairs_greedy_cover_picks_what_the_plain_loop_picks_and_stops_on_small_gains():
    """Two flight lines of nadir photos at 20 m: the cover takes, pair by pair, the one that adds most
    cells seen fewer than `cover_times` times, as a plain loop over the candidates does."""
    rng = np.random.default_rng(3)
    views, quads = [], []
    for k in range(12):
        c = np.array([5.0 * (k % 6) + rng.normal(0, 0.5), 12.0 * (k // 6) + rng.normal(0, 0.5), 20.0])
        views.append(dense.View(f"p{k}", np.diag([1.0, -1.0, -1.0]), -np.diag([1.0, -1.0, -1.0]) @ c, 0.0))
        h = 8.0 + rng.uniform(0, 3)
        quads.append(np.array([[c[0] - h, c[1] - h], [c[0] + h, c[1] - h], [c[0] + h, c[1] + h], [c[0] - h, c[1] + h]]))
    shared = {(a, b): int(rng.integers(20, 200)) for a in range(12) for b in range(a + 1, 12)
              if np.linalg.norm(views[a].centre - views[b].centre) < 16}
    dc = dict(get_conf("fast")["dense"], partners=5, max_pairs=40, cover_times=2, min_gain_fraction=0.01)
    chosen = dense.choose_pairs(views, shared, quads, dc, 0.5)

    # The plain greedy loop, over the same candidates and grid.
    cands = set()
    for i in range(12):
        mine = sorted(((n, b if a == i else a) for (a, b), n in shared.items() if i in (a, b)), reverse=True)
        mine = [(n, j) for n, j in mine if n >= dc["min_shared_points"] and dense._baseline_ok(views[i], views[j], dc)]
        cands |= {(min(i, j), max(i, j)) for _, j in mine[:dc["partners"]]}
    cands = sorted(cands)
    allq = np.concatenate([quads[k] for c in cands for k in c])
    x_min, y_max = allq[:, 0].min() - 0.5, allq[:, 1].max() + 0.5
    shape = (int((y_max - allq[:, 1].min()) / 0.5) + 2, int((allq[:, 0].max() - x_min) / 0.5) + 2)
    masks = [dense.footprint_mask([quads[a], quads[b]], x_min, y_max, 0.5, shape)[0].ravel() for a, b in cands]
    covered, want, total = np.zeros(shape[0] * shape[1], int), [], int(np.logical_or.reduce(masks).sum())
    while len(want) < dc["max_pairs"]:
        gains = [int((m & (covered < 2)).sum()) if c not in want else -1 for c, m in zip(cands, masks)]
        k = int(np.argmax(gains))
        if gains[k] < 0.01 * total:
            break
        want.append(cands[k])
        covered += masks[k]
    assert len(chosen) >= 5 and chosen == want
    assert len(chosen) < len(cands)        # it stopped when the next pair added too little

