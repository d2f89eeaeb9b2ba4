"""Known-answer tests of the pipeline's pure maths: Sim(3), triangulation, attitude, slope, DEM."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from slopemap.core.rotations import euler_to_matrix
from slopemap.pipeline import correct, terrain
from slopemap.pipeline.errors import LayoutError, MarkerError
from slopemap.pipeline.markers_layout import parse_marker_layout
from slopemap.pipeline.multiview import triangulate_dlt, triangulate_robust


def random_rotation(rng) -> np.ndarray:
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    w, x, y, z = q
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                     [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                     [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])


def layout_corners(centres, side=0.3, z_tilt=0.0):
    """Four square tags lying flat (TL, TR, BR, BL seen from above with x forward)."""
    out = {}
    h = side / 2
    for i, (cx, cy, cz) in enumerate(centres):
        out[i] = np.array([[cx + h, cy + h, cz], [cx + h, cy - h, cz], [cx - h, cy - h, cz + z_tilt],
                           [cx - h, cy + h, cz + z_tilt]])
    return out


MACHINE = [(1.5, 1.0, 2.0), (1.5, -1.0, 2.0), (-1.5, -1.0, 2.4), (-1.5, 1.0, 2.4)]


# -- Sim(3) ---------------------------------------------------------------------------------------

def test_umeyama_recovers_exact_similarity():
    rng = np.random.default_rng(1)
    src = rng.normal(size=(20, 3))
    R, s, t = random_rotation(rng), 0.037, np.array([3.0, -2.0, 10.0])
    sim = correct.umeyama_sim3(src, s * src @ R.T + t)
    assert sim.s == pytest.approx(s, rel=1e-12)
    np.testing.assert_allclose(sim.R, R, atol=1e-12)
    np.testing.assert_allclose(sim.t, t, atol=1e-10)
    back = sim.inverse().apply(sim.apply(src))
    np.testing.assert_allclose(back, src, atol=1e-10)


def test_umeyama_handles_reflection_case_and_rejects_collinear():
    rng = np.random.default_rng(2)
    src = rng.normal(size=(4, 3))
    src[:, 2] = 0.0  # planar: the SVD sign fix-up matters
    R = random_rotation(rng)
    sim = correct.umeyama_sim3(src, 2.0 * src @ R.T)
    np.testing.assert_allclose(sim.R, R, atol=1e-10)
    assert np.linalg.det(sim.R) == pytest.approx(1.0)
    line = np.outer(np.arange(5.0), [1.0, 2.0, 3.0])
    with pytest.raises(ValueError):
        correct.umeyama_sim3(line, line)


def test_umeyama_with_noise_is_close_and_weights_work():
    rng = np.random.default_rng(3)
    src = rng.uniform(-5, 5, size=(200, 3))
    R, s, t = random_rotation(rng), 12.5, np.array([1.0, 2.0, 3.0])
    dst = s * src @ R.T + t + rng.normal(scale=0.01, size=src.shape)
    sim = correct.umeyama_sim3(src, dst)
    assert sim.s == pytest.approx(s, rel=1e-4)
    dst[0] += 100.0
    w = np.ones(len(src))
    w[0] = 0.0
    assert correct.umeyama_sim3(src, dst, w).s == pytest.approx(s, rel=1e-4)


def _observe(layout, sim_o_from_r, rng, noise=0.0):
    return {i: sim_o_from_r.apply(c) + rng.normal(scale=noise, size=c.shape) for i, c in layout.items()}


def test_marker_sim3_with_noise_reports_residuals_and_one_pair_scale():
    rng = np.random.default_rng(4)
    layout = layout_corners(MACHINE)
    truth = correct.Sim3(0.05, random_rotation(rng), np.array([0.3, -0.1, 2.0]))  # {R} → {O}
    obs = _observe(layout, truth, rng, noise=0.002 * 0.05)  # 2 mm in {R}
    fit = correct.estimate_marker_sim3(obs, layout, threshold_m=0.03)
    assert fit.sim3.s == pytest.approx(1 / truth.s, rel=2e-3)
    assert fit.outlier_ids == ()
    assert fit.rms_m < 0.005
    assert len(fit.pairs) == 6
    sp = fit.study_scale
    assert sp.one_pair_scale == pytest.approx(1 / truth.s, rel=5e-3)
    assert all(abs(p.error_m) < 0.01 for p in fit.pairs)
    assert all(abs(p.vertical_error_m) < 0.01 for p in fit.pairs)


def test_marker_sim3_absorbs_a_common_tag_size_bias():
    rng = np.random.default_rng(12)
    layout = layout_corners(MACHINE)
    truth = correct.Sim3(0.05, random_rotation(rng), np.array([0.3, -0.1, 2.0]))
    # Every detected tag 2 % smaller than printed (corners pulled inwards by blur and thresholding).
    shrunk = {i: c.mean(axis=0) + 0.98 * (c - c.mean(axis=0)) for i, c in layout.items()}
    obs = _observe(shrunk, truth, rng)
    fit = correct.estimate_marker_sim3(obs, layout, threshold_m=0.03)
    assert fit.sim3.s == pytest.approx(1 / truth.s, rel=1e-9)
    assert fit.tag_size_bias == pytest.approx(-0.02, abs=1e-9)
    plain = correct.estimate_marker_sim3(obs, layout, threshold_m=0.03, fit_tag_size=False)
    assert abs(plain.sim3.s * truth.s - 1) > 1e-4


def test_marker_sim3_flags_one_wrong_marker_and_fits_the_rest():
    rng = np.random.default_rng(5)
    layout = layout_corners(MACHINE)
    truth = correct.Sim3(0.05, random_rotation(rng), np.array([0.3, -0.1, 2.0]))
    obs = _observe(layout, truth, rng, noise=1e-5)
    wrong = {k: v.copy() for k, v in layout.items()}
    wrong[2] = wrong[2] + np.array([0.4, 0.0, 0.0])  # layout entry 40 cm off
    fit = correct.estimate_marker_sim3(obs, wrong, threshold_m=0.03)
    assert fit.outlier_ids == (2,)
    assert fit.inlier_ids == (0, 1, 3)
    assert fit.sim3.s == pytest.approx(1 / truth.s, rel=1e-3)
    assert "marker 2" in fit.warnings[0]
    assert fit.marker_residual_m[2] > 0.3


def test_marker_sim3_refuses_two_disagreeing_markers_and_too_few():
    rng = np.random.default_rng(6)
    layout = layout_corners(MACHINE[:2])
    truth = correct.Sim3(0.05, random_rotation(rng), np.zeros(3))
    obs = _observe(layout, truth, rng)
    bad = {0: layout[0], 1: layout[1] + np.array([0.5, 0.0, 0.0])}
    with pytest.raises(MarkerError) as e:
        correct.estimate_marker_sim3(obs, bad, threshold_m=0.03)
    assert e.value.code == "markers_inconsistent"
    with pytest.raises(MarkerError) as e:
        correct.estimate_marker_sim3({0: obs[0]}, layout)
    assert e.value.code == "too_few_markers"


# -- attitude and the map transform ---------------------------------------------------------------

def test_attitude_matrix_is_rz_ry_rx():
    r = correct.attitude_matrix(0.0, 0.0, 90.0)
    np.testing.assert_allclose(r @ [1, 0, 0], [0, 1, 0], atol=1e-12)
    r = correct.attitude_matrix(0.0, 10.0, 0.0)
    # Positive pitch turns the nose down: the forward axis gets a negative z.
    np.testing.assert_allclose(r @ [1, 0, 0], [math.cos(math.radians(10)), 0, -math.sin(math.radians(10))],
                               atol=1e-12)
    r = correct.attitude_matrix(10.0, 0.0, 0.0)
    np.testing.assert_allclose(r @ [0, 1, 0], [0, math.cos(math.radians(10)), math.sin(math.radians(10))],
                               atol=1e-12)
    a, b, g = 3.0, -5.0, 30.0
    rx = euler_to_matrix(a, 0, 0)
    ry = euler_to_matrix(0, b, 0)
    rz = euler_to_matrix(0, 0, g)
    np.testing.assert_allclose(correct.attitude_matrix(a, b, g), rz @ ry @ rx, atol=1e-12)
    M = correct.world_from_machine(a, b, g, (1.0, 2.0, 3.0))
    np.testing.assert_allclose(M[:3, 3], [1, 2, 3])


def test_apply_to_points_is_m_of_s_r_x_plus_t():
    rng = np.random.default_rng(7)
    x = rng.normal(size=(10, 3))
    s, R, t = 3.0, random_rotation(rng), np.array([1.0, 0.0, -1.0])
    M = correct.world_from_machine(2.0, -4.0, 15.0, (0.5, 0.5, 0.0))
    expected = (M[:3, :3] @ (s * (R @ x.T) + t[:, None])).T + M[:3, 3]
    np.testing.assert_allclose(correct.apply_to_points(x, s, R, t, M), expected, atol=1e-12)


def test_apply_to_reconstruction_moves_points_and_cameras():
    pycolmap = pytest.importorskip("pycolmap")
    rec = pycolmap.Reconstruction()
    cam = pycolmap.Camera.create_from_model_name(1, "SIMPLE_PINHOLE", 100.0, 100, 100)
    rec.add_camera_with_trivial_rig(cam)
    img = pycolmap.Image(name="a", camera_id=1, image_id=1)
    rec.add_image_with_trivial_frame(img, pycolmap.Rigid3d(pycolmap.Rotation3d(np.eye(3)), [0.0, 0.0, 5.0]))
    pid = rec.add_point3D([1.0, 2.0, 3.0], pycolmap.Track())
    s, R, t = 2.0, euler_to_matrix(0, 0, 90), np.array([1.0, 0.0, 0.0])
    M = correct.world_from_machine(0, 10.0, 0)
    before_c = rec.image(1).projection_center().copy()
    correct.apply_to_reconstruction(rec, s, R, t, M)
    np.testing.assert_allclose(rec.point3D(pid).xyz, correct.apply_to_points([[1.0, 2.0, 3.0]], s, R, t, M)[0],
                               atol=1e-9)
    np.testing.assert_allclose(rec.image(1).projection_center(), correct.apply_to_points([before_c], s, R, t, M)[0],
                               atol=1e-9)


def test_vertical_stretch_from_camera_heights():
    rng = np.random.default_rng(8)
    # Cameras at 5 m and 20 m over a 70 m square; the model is stretched 2 % along its up axis.
    xy = rng.uniform(-35, 35, size=(80, 2))
    h = np.where(np.arange(80) < 40, 5.0, 20.0)
    p = np.column_stack([xy, h])
    stretched = p.copy()
    stretched[:, 2] *= 1.02
    sim = correct.Sim3(0.1, random_rotation(rng), np.array([1.0, 2.0, 3.0]))
    c = sim.apply(stretched)
    noisy = p + np.column_stack([rng.normal(scale=0.5, size=(80, 2)), rng.normal(scale=0.1, size=80)])
    vs = correct.estimate_vertical_stretch(c, noisy)
    assert vs.k == pytest.approx(1.02, abs=0.003)
    assert vs.k_std < 0.003
    assert vs.significant(3.0)
    np.testing.assert_allclose(vs.up_o, sim.R @ [0, 0, 1], atol=0.01)
    fixed = correct.stretch_along_axis(c, vs.up_o, 1.0 / vs.k, c.mean(axis=0))
    vs2 = correct.estimate_vertical_stretch(fixed, noisy)
    assert vs2.k == pytest.approx(1.0, abs=0.001)


# -- triangulation --------------------------------------------------------------------------------

def _look_down_cameras(centres):
    """Nadir cameras: camera z looks down (−world z), camera x along world x."""
    R = np.array([[1.0, 0, 0], [0, -1.0, 0], [0, 0, -1.0]])
    Rs = np.repeat(R[None], len(centres), axis=0)
    ts = -np.einsum("ij,nj->ni", R, centres)
    return Rs, ts


def test_triangulation_dlt_and_refinement_recover_a_point():
    rng = np.random.default_rng(9)
    centres = np.array([[-3.0, -2.0, 20.0], [3.0, -2.0, 20.0], [0.0, 3.0, 20.0], [1.0, 0.0, 5.0]])
    Rs, ts = _look_down_cameras(centres)
    X = np.array([0.4, -0.3, 2.0])
    xc = np.einsum("nij,j->ni", Rs, X) + ts
    xy = xc[:, :2] / xc[:, 2:3]
    np.testing.assert_allclose(triangulate_dlt(Rs, ts, xy), X, atol=1e-9)
    f = 1500.0
    noisy = xy + rng.normal(scale=0.3 / f, size=xy.shape)
    tp = triangulate_robust(Rs, ts, noisy, f)
    assert tp.ok and len(tp.inlier_views) == 4
    assert np.linalg.norm(tp.X - X) < 0.02
    assert tp.rms_px < 1.0


def test_triangulation_drops_an_outlier_view_and_needs_two():
    centres = np.array([[-3.0, -2.0, 20.0], [3.0, -2.0, 20.0], [0.0, 3.0, 20.0], [1.0, 0.0, 15.0],
                        [-2.0, 1.0, 18.0]])
    Rs, ts = _look_down_cameras(centres)
    X = np.array([0.4, -0.3, 2.0])
    xc = np.einsum("nij,j->ni", Rs, X) + ts
    xy = xc[:, :2] / xc[:, 2:3]
    f = 1500.0
    xy[2] += 40.0 / f  # a mis-detected corner, 40 px off
    tp = triangulate_robust(Rs, ts, xy, f, max_reproj_px=2.0)
    assert tp.ok
    assert 2 not in tp.inlier_views and len(tp.inlier_views) == 4
    assert np.linalg.norm(tp.X - X) < 1e-6
    assert tp.reproj_px[2] > 20
    one = triangulate_robust(Rs[:1], ts[:1], xy[:1], f)
    assert not one.ok


# -- terrain --------------------------------------------------------------------------------------

def _plane_points(rng, slope_deg=7.0, aspect_dir=(1.0, 0.0), n=200_000, noise=0.03, size=30.0):
    xy = rng.uniform(-size / 2, size / 2, size=(n, 2))
    d = np.asarray(aspect_dir, float) / np.linalg.norm(aspect_dir)
    g = math.tan(math.radians(slope_deg))
    z = -g * (xy @ d) + rng.normal(scale=noise, size=n)
    return np.column_stack([xy, z])


def test_plane_fit_slope_on_noisy_7_degree_plane_is_unbiased():
    rng = np.random.default_rng(10)
    pts = _plane_points(rng)
    dem = terrain.build_dem(pts, 0.25)
    sm = terrain.slope_map(dem, window_m=1.5)
    inner = sm.slope_deg[8:-8, 8:-8]
    assert abs(float(np.nanmean(inner)) - 7.0) < 0.02
    # Downhill towards +x: bearing 90 ({W} is east-north-up).
    aspect = sm.aspect_deg[8:-8, 8:-8]
    a = np.radians(aspect[np.isfinite(aspect)])
    assert abs(math.degrees(math.atan2(np.sin(a).mean(), np.cos(a).mean())) - 90.0) < 0.5
    # The naive per-cell gradient of the same noisy DEM reads steeper (what the plane fit avoids).
    gx, gy = np.gradient(dem.heights, dem.cell_m)
    naive = np.degrees(np.arctan(np.hypot(gx, gy)))[8:-8, 8:-8]
    assert float(np.nanmean(naive)) > 7.2
    poly = [(-10, -10), (10, -10), (10, 10), (-10, 10)]
    rs = terrain.region_slope(pts, poly)
    assert abs(rs.slope_deg - 7.0) < 0.02
    rs_dem = terrain.region_slope(dem, poly)
    assert abs(rs_dem.slope_deg - 7.0) < 0.02


def test_dem_is_the_median_per_cell_and_north_up():
    pts = np.array([[0.1, 0.1, 1.0], [0.2, 0.2, 2.0], [0.15, 0.1, 100.0], [0.9, 0.1, 5.0], [0.1, 0.9, 7.0]])
    dem = terrain.build_dem(pts, 0.5, bounds=(0.0, 1.0, 0.0, 1.0))
    assert dem.shape == (2, 2)
    # {W} east-north-up: row 0 is the north (large y) half, column 0 the west (small x) half.
    assert (dem.x_min, dem.y_max) == (0.0, 1.0)
    assert dem.heights[1, 0] == 2.0  # median of 1, 2, 100 (south-west)
    assert dem.heights[1, 1] == 5.0  # south-east
    assert dem.heights[0, 0] == 7.0  # north-west
    assert math.isnan(dem.heights[0, 1])
    assert dem.sample([0.1], [0.1])[0] == 2.0
    X, Y = dem.centres()
    assert (X[0, 1], Y[0, 1]) == (0.75, 0.75) and dem.bounds == (0.0, 1.0, 0.0, 1.0)


def test_region_slope_polygon_and_robustness():
    rng = np.random.default_rng(11)
    pts = _plane_points(rng, slope_deg=12.0, aspect_dir=(0.0, 1.0), n=20_000, noise=0.01)
    pts[:200, 2] += 5.0  # a parked truck
    tri = [(-10, -10), (10, -10), (0, 10)]
    rs = terrain.region_slope(pts, tri)
    assert abs(rs.slope_deg - 12.0) < 0.05
    assert abs((rs.aspect_deg + 180.0) % 360.0 - 180.0) < 0.5  # downhill towards +y = north
    inside = terrain.points_in_polygon(np.array([[0, 0], [9, 9], [0, -9.9]]), tri)
    assert inside.tolist() == [True, False, True]
    with pytest.raises(ValueError):
        terrain.region_slope(pts, [(100, 100), (101, 100), (100, 101)])


def test_traversability_and_distance():
    s = np.array([[1.0, 16.0, 25.0, np.nan]])
    t = terrain.traversability(s, 20.0, 0.75)
    assert t.tolist() == [[terrain.TRAVERSABLE, terrain.CAUTION, terrain.TOO_STEEP, terrain.UNKNOWN]]
    assert terrain.distance([0, 0, 0], [3, 4, 12]) == 13.0


# -- the layout file --------------------------------------------------------------------------------

GOOD_LAYOUT = """
dictionary = "DICT_4X4_50"
[[markers]]
id = 0
corners = [[0.15, 0.15, 2.0], [0.15, -0.15, 2.0], [-0.15, -0.15, 2.0], [-0.15, 0.15, 2.0]]
[[markers]]
id = 1
corners = [[2.15, 0.15, 2.0], [2.15, -0.15, 2.0], [1.85, -0.15, 2.0], [1.85, 0.15, 2.0]]
"""


def test_layout_parses_and_errors_name_the_key():
    lay = parse_marker_layout(GOOD_LAYOUT)
    assert lay.ids == [0, 1] and lay.markers[0].side_m == pytest.approx(0.3)
    with pytest.raises(LayoutError, match="dictionary"):
        parse_marker_layout(GOOD_LAYOUT.replace("DICT_4X4_50", "DICT_9X9"))
    with pytest.raises(LayoutError, match=r"markers\[1\].id"):
        parse_marker_layout(GOOD_LAYOUT.replace("id = 1", "id = 0"))
    with pytest.raises(LayoutError, match=r"markers\[0\].corners"):
        parse_marker_layout(GOOD_LAYOUT.replace("[-0.15, 0.15, 2.0]]", "]", 1))
    with pytest.raises(LayoutError, match="order"):
        parse_marker_layout(GOOD_LAYOUT.replace(
            "[[0.15, 0.15, 2.0], [0.15, -0.15, 2.0], [-0.15, -0.15, 2.0], [-0.15, 0.15, 2.0]]",
            "[[0.15, 0.15, 2.0], [-0.15, -0.15, 2.0], [0.15, -0.15, 2.0], [-0.15, 0.15, 2.0]]"))


# -- machine attitude from IMU samples ------------------------------------------------------------

def _imu_stream(rng, segments, rate=100.0):
    """segments: list of (duration_s, roll, pitch, moving) → (t_ns, accel, gyro, mag)."""
    from slopemap.drivers.sim.imu import EARTH_FIELD_UT

    t, acc, gyr, mag = [], [], [], []
    now = 0
    for dur, roll, pitch, moving in segments:
        r = euler_to_matrix(roll, pitch, 25.0)
        n = int(dur * rate)
        f = r.T @ np.array([0.0, 0.0, 1.0])
        m = r.T @ np.asarray(EARTH_FIELD_UT)
        a = f + rng.normal(0, 0.003, (n, 3)) + (rng.normal(0, 0.05, (n, 3)) if moving else 0)
        g = rng.normal(0, 0.05, (n, 3)) + (rng.normal(0, 5.0, (n, 3)) if moving else 0)
        t.append(now + np.arange(n) * int(1e9 / rate))
        now += n * int(1e9 / rate)
        acc.append(a)
        gyr.append(g)
        mag.append(m + rng.normal(0, 0.3, (n, 3)))
    return np.concatenate(t), np.concatenate(acc), np.concatenate(gyr), np.concatenate(mag)


def test_attitude_from_imu_stationary_gives_gravity_attitude_and_heading():
    from slopemap.pipeline.source import attitude_from_imu

    rng = np.random.default_rng(20)
    t, a, g, m = _imu_stream(rng, [(60.0, 3.0, -5.0, False)])
    att = attitude_from_imu(t, a, g, m, [int(10e9), int(50e9)])
    assert att.roll_deg == pytest.approx(3.0, abs=0.01)
    assert att.pitch_deg == pytest.approx(-5.0, abs=0.01)
    assert att.roll_std_deg < 0.01 and not att.moved
    assert att.yaw_reference == "north" and abs(att.yaw_deg - 25.0) < 2.0


def test_attitude_from_imu_warns_when_the_machine_moved_and_refuses_when_moving():
    from slopemap.pipeline.errors import AttitudeError
    from slopemap.pipeline.source import attitude_from_imu

    rng = np.random.default_rng(21)
    # Still, a short drive, still again at another attitude, all while photos are taken.
    t, a, g, m = _imu_stream(rng, [(30.0, 3.0, -5.0, False), (3.0, 0, 0, True), (40.0, 1.0, -2.0, False)])
    photos = [int(s * 1e9) for s in range(5, 70, 2)]
    att = attitude_from_imu(t, a, g, None, photos)
    assert att.moved and any("moved" in w for w in att.warnings)
    assert att.roll_deg == pytest.approx(1.0, abs=0.02)  # the stretch covering most photos
    assert att.yaw_reference == "machine" and att.yaw_deg == 0.0
    t, a, g, m = _imu_stream(rng, [(10.0, 3.0, -5.0, False), (60.0, 0, 0, True)])
    with pytest.raises(AttitudeError) as e:
        attitude_from_imu(t, a, g, m, [int(s * 1e9) for s in range(15, 65, 2)])
    assert e.value.code == "machine_moving"
    t, a, g, m = _imu_stream(rng, [(30.0, 0, 0, True)])
    with pytest.raises(AttitudeError) as e:
        attitude_from_imu(t, a, g, m, [int(5e9)])
    assert e.value.code in ("no_stationary", "machine_moving")


def test_vertical_stretch_of_a_reconstruction_keeps_every_projection():
    pycolmap = pytest.importorskip("pycolmap")
    rec = pycolmap.Reconstruction()
    cam = pycolmap.Camera.create_from_model_name(1, "OPENCV", 100.0, 200, 200)
    cam.params = [100.0, 100.0, 100.0, 100.0, -0.05, 0.01, 0.001, -0.001]
    rec.add_camera_with_trivial_rig(cam)
    down = np.diag([1.0, -1.0, -1.0])
    rec.add_image_with_trivial_frame(pycolmap.Image(name="a", camera_id=1, image_id=1),
                                     pycolmap.Rigid3d(pycolmap.Rotation3d(down), -down @ np.array([0.3, 0.2, 20.0])))
    pid = rec.add_point3D([1.0, 2.0, 3.0], pycolmap.Track())
    before = rec.image(1).project_point(rec.point3D(pid).xyz)
    correct.stretch_reconstruction_vertical(rec, 1 / 1.02, 1.0)
    assert rec.point3D(pid).xyz[2] == pytest.approx(1.0 + 2.0 / 1.02)
    assert rec.image(1).projection_center()[2] == pytest.approx(1.0 + 19.0 / 1.02)
    np.testing.assert_allclose(rec.image(1).project_point(rec.point3D(pid).xyz), before, atol=1e-9)


def test_footprint_pairs_link_photos_whose_ground_overlaps():
    from slopemap.pipeline.reconstruct import footprint_pairs
    from slopemap.pipeline.source import AttitudeInput, CameraPrior, FlightInput, ImageRecord

    R = 6_371_000.0
    def rec(i, x, y, h):
        return ImageRecord(f"{i}.jpg", i, None, 35.0 + math.degrees(x / R),
                           139.0 - math.degrees(y / (R * math.cos(math.radians(35.0)))), 40.0 + h, h,
                           (0.7071067811865476, 0.0, -0.7071067811865476, 0.0))  # pitch −90°: looking down
    imgs = [rec(0, 0, 0, 20), rec(1, 8, 0, 20), rec(2, 60, 0, 20), rec(3, 1, 1, 5)]
    cam = CameraPrior("PINHOLE", 1600, 1200, (1000.0, 1000.0, 800.0, 600.0), "test", True)
    fi = FlightInput("t", Path("."), imgs, cam, AttitudeInput(0, 0, 0, None, None, None, "given", "manual"),
                     parse_marker_layout(GOOD_LAYOUT))
    pairs = footprint_pairs(fi, 1000.0, 1600, 1200, min_overlap=0.15)
    assert ("0.jpg", "1.jpg") in pairs and ("0.jpg", "3.jpg") in pairs
    assert not any("2.jpg" in p for p in pairs)


def test_marker_vertical_stretch_seen_on_side_markers():
    rng = np.random.default_rng(13)
    top = np.concatenate(list(layout_corners(MACHINE).values()))
    side = np.array([[1.7, -0.25, 1.13], [1.7, 0.25, 1.13], [1.7, 0.25, 0.63], [1.7, -0.25, 0.63],
                     [-1.7, 0.25, 1.13], [-1.7, -0.25, 1.13], [-1.7, -0.25, 0.63], [-1.7, 0.25, 0.63]])
    lay = np.concatenate([top, side])
    mapped = lay.copy()
    mapped[:, 2] = 1.5 + (mapped[:, 2] - 1.5) * 1.02
    mapped = correct.Sim3(1.001, euler_to_matrix(0.1, 0.0, 3.0), np.array([0.01, 0.0, 0.0])).apply(mapped)
    mapped += rng.normal(scale=0.001, size=mapped.shape)
    k, k_std = correct.estimate_marker_vertical_stretch(mapped, lay)
    assert k == pytest.approx(1.02, abs=3 * k_std) and k_std < 0.005


def test_marker_stretch_decision_corrects_a_clear_stretch_and_says_so():
    from slopemap.pipeline import focal
    from slopemap.pipeline.confs import get_conf

    gc = get_conf("fast")["gravity_stretch"]
    top = np.concatenate(list(layout_corners(MACHINE).values()))
    side = np.array([[1.7, -0.25, 1.13], [1.7, 0.25, 1.13], [1.7, 0.25, 0.63], [1.7, -0.25, 0.63]])
    lay = np.concatenate([top, side])
    mapped = lay.copy()
    mapped[:, 2] = 1.5 + (mapped[:, 2] - 1.5) * 1.05
    d = focal.marker_decision(mapped, lay, gc)
    assert d.applied and d.factor == pytest.approx(1 / 1.05, rel=1e-3) and d.report["applied"] is True
    assert d.report["rms_after_m"] < 1e-6 and "too tall" in d.warning
    assert not focal.marker_decision(lay.copy(), lay, gc).applied
    level = top.copy()
    level[:, 2] = 1.6
    flat = focal.marker_decision(level, level, gc)
    assert not flat.applied and "cannot be checked" in flat.report["note"]
    check = focal.FocalCheck({"note": "x"}, None, None, d)
    assert check.to_json_dict() == {"note": "x", "markers": d.report} and check.warnings == [d.warning]


def test_stage_runner_skips_a_stage_whose_key_is_unchanged_and_redoes_what_depends_on_a_rerun(tmp_path):
    from slopemap.pipeline.stages import Cached, StageRunner

    calls = []

    def stage(name, value):
        def compute():
            calls.append(name)
            return {"v": value}
        return compute

    def cache(name):
        return Cached(tmp_path / f"{name}.json", dict, lambda d: d)

    def run(a_key, progress=None):
        s = StageRunner(progress)
        a = s.run("g.a", stage("a", a_key), key={"a": a_key}, cache=cache("a"))
        b = s.run("g.b", stage("b", a["v"] * 2), key={"a": s.stamp("g.a")}, cache=cache("b"))
        return s, b

    seen = []
    s, b = run(1, lambda st, f, m: seen.append((st, f)))
    assert b == {"v": 2} and calls == ["a", "b"] and s.skipped_stages == []
    assert set(s.timings_s) == {"g.a", "g.b"} and seen == [("a", 0.0), ("a", 1.0), ("b", 0.0), ("b", 1.0)]
    s, b = run(1)
    assert calls == ["a", "b"] and s.skipped_stages == ["g.a", "g.b"] and b == {"v": 2}
    s, b = run(3)
    assert calls == ["a", "b", "a", "b"] and b == {"v": 6}
    (tmp_path / "a.json").unlink()  # a lost record: `a` runs again, and so does `b` built on it
    s, b = run(3)
    assert calls[-2:] == ["a", "b"] and s.skipped_stages == []


def test_stage_runner_survives_a_broken_progress_sink_and_records_nothing_for_a_failed_stage():
    from slopemap.pipeline.stages import StageRunner

    def boom(*_):
        raise RuntimeError("sink down")

    s = StageRunner(boom)
    assert s.run("ok", lambda: 1) == 1

    def fail():
        raise ValueError("no")

    with pytest.raises(ValueError):
        s.run("bad", fail)
    assert list(s.timings_s) == ["ok"]


def test_dem_npz_can_be_written_after_importing_the_sfm_stage_first(tmp_path):
    """pycolmap bundles its own libz: loaded before Python's zlib, np.savez_compressed crashes."""
    import subprocess
    import sys

    code = ("import slopemap.pipeline.process, numpy as np, sys; "
            "np.savez_compressed(sys.argv[1], a=np.random.rand(300, 300)); print('ok')")
    r = subprocess.run([sys.executable, "-c", code, str(tmp_path / "x.npz")], capture_output=True, text=True,
                       timeout=60)
    assert r.returncode == 0 and r.stdout.strip() == "ok", r.stderr[-2000:]


# -- {W} east-north-up and true north ---------------------------------------------------------------

@pytest.mark.parametrize("lat0, lon0", [(46.84, -91.99), (35.68, 139.77), (0.5, 10.0)])
def test_gps_to_local_metres_is_ellipsoidal_to_a_millimetre_per_100_m(lat0, lon0):
    """The photos' GPS → {W} metres agrees with the WGS 84 ellipsoid's geodesics (pyproj's Geod), not a sphere."""
    from pyproj import Geod

    from slopemap.pipeline.source import enu_from_geodetic, geodetic_from_enu

    geod = Geod(ellps="WGS84")
    az = np.array([0.0, 90.0, 45.0, 200.0])
    dist = np.array([100.0, 100.0, 141.42, 300.0])
    lon, lat, _ = geod.fwd(np.full(4, lon0), np.full(4, lat0), az, dist)
    want = np.column_stack([dist * np.sin(np.radians(az)), dist * np.cos(np.radians(az))])
    en = enu_from_geodetic(lat, lon, lat0, lon0)
    assert np.all(np.hypot(*(en - want).T) < 1e-3 * dist / 100.0), en - want
    la, lo = geodetic_from_enu(30.0, -40.0, lat0, lon0)
    np.testing.assert_allclose(enu_from_geodetic([la], [lo], lat0, lon0), [[30.0, -40.0]], atol=1e-6)


def test_the_local_plane_is_the_one_the_gis_products_declare():
    """One definition: the fit's GPS metres and the GeoTIFF's CRS for {W} are the same plane."""
    from pyproj import CRS

    from slopemap.core.geodesy import plane_proj
    from slopemap.pipeline import gis

    geo = {"origin_lat_deg": 46.8426, "origin_lon_deg": -91.994}
    assert gis.local_crs(geo) == CRS.from_proj4(plane_proj(46.8426, -91.994))


def test_the_report_corner_coordinates_are_the_geotiff_crs_own():
    """The report's corner lat/lon are where the GeoTIFF's CRS puts those {W} corners (to ~1 mm)."""
    from pyproj import Transformer

    from slopemap.pipeline import gis
    from slopemap.pipeline.report_figures import Extent, corner_coordinates

    geo = {"origin_lat_deg": 46.8426, "origin_lon_deg": -91.994}
    e = Extent(west=-90.0, east=110.0, south=-80.0, north=95.0, north_up=True)
    to_geo = Transformer.from_crs(gis.local_crs(geo), "EPSG:4326", always_xy=True)
    corners = corner_coordinates(e, geo)
    for name, (x, y) in {"north-west": (e.west, e.north), "south-east": (e.east, e.south)}.items():
        lon, lat = to_geo.transform(x, y)
        assert corners[name] == pytest.approx((lat, lon), abs=1e-8), name


def test_fit_heading_finds_an_exact_turn_and_leaves_a_jumped_fix_out():
    rng = np.random.default_rng(3)
    m = rng.uniform(-20, 20, size=(12, 2))
    g = math.radians(-5.0)
    rot = np.array([[math.cos(g), -math.sin(g)], [math.sin(g), math.cos(g)]])
    gps = m @ rot.T + [3.0, -2.0]
    gps[4] += [15.0, 0.0]  # a GPS jump
    h = correct.fit_heading(m, gps, lever_arm_m=0.0)
    assert h.rotation_deg == pytest.approx(-5.0, abs=1e-9)
    np.testing.assert_allclose(h.offset_m, [3.0, -2.0], atol=1e-9)
    assert h.inliers == 11 and h.used == 12 and h.residual_rms_m < 1e-9 and h.sigma_deg < 1e-6


def test_fit_heading_sigma_is_noise_over_lever_and_the_antenna_lever_arm():
    # Four points at radius 10 m: rho = 10, N = 4; zero noise leaves the lever arm: atan(0.1 / 10).
    m = np.array([[10.0, 0.0], [0.0, 10.0], [-10.0, 0.0], [0.0, -10.0]])
    h = correct.fit_heading(m, m, lever_arm_m=0.1)
    assert h.sigma_deg == pytest.approx(math.degrees(0.1 / 10.0), rel=1e-9)
    noisy = m + np.array([[0.0, 0.1], [-0.1, 0.0], [0.0, 0.1], [-0.1, 0.0]])
    h = correct.fit_heading(m, noisy, lever_arm_m=0.0)
    assert h.sigma_deg > 0 and h.residual_rms_m > 0
    with pytest.raises(ValueError):
        correct.fit_heading(m[:2], m[:2])
    with pytest.raises(ValueError):
        correct.fit_heading(np.zeros((5, 2)), np.zeros((5, 2)))


def test_decide_north_prefers_gps_and_measures_the_compass_error():
    h = correct.fit_heading(np.array([[10.0, 0], [0, 10.0], [-10.0, 0], [0, -10.0]]),
                            np.array([[10.0, 0], [0, 10.0], [-10.0, 0], [0, -10.0]]) @ correct.attitude_matrix(
                                0, 0, -5.0)[:2, :2].T)
    # Compass yaw 30 (true 32.9 + declination −7.9 + disturbance 5), declination −7.9.
    n = correct.decide_north(30.0, "north", -7.9, h)
    assert n.label == "true north (GPS)" and n.yaw_deg == pytest.approx(37.9 - 5.0)
    assert n.disturbance_deg == pytest.approx(5.0)
    j = n.to_json_dict()
    assert j["yaw_true_deg"] == pytest.approx(32.9) and j["heading_true_deg"] == pytest.approx(360 - 32.9)
    m = correct.decide_north(30.0, "north", -7.9, None)
    assert m.label == "true north (magnetometer + declination)" and m.yaw_deg == pytest.approx(37.9)
    assert m.sigma_deg > 4.0 and m.disturbance_deg is None
    assert correct.decide_north(30.0, "north", None, None).label == "magnetic north"
    assert correct.decide_north(0.0, "machine", None, None).to_json_dict()["yaw_true_deg"] is None


def test_declination_from_the_world_magnetic_model():
    # WMM2025 at Tokyo, early 2027: about 7.9° west.
    assert correct.declination_deg(35.6812, 139.7671, 40.0, 2027.0) == pytest.approx(-7.93, abs=0.05)


def test_world_from_machine_in_enu_faces_north_at_yaw_zero():
    M = correct.world_from_machine(0.0, 0.0, correct.yaw_from_north_to_enu(0.0))
    np.testing.assert_allclose(M[:3, :3] @ [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], atol=1e-12)
    # Yaw 90 (counter-clockwise from north) faces west: −x in east-north-up.
    M = correct.world_from_machine(0.0, 0.0, correct.yaw_from_north_to_enu(90.0))
    np.testing.assert_allclose(M[:3, :3] @ [1.0, 0.0, 0.0], [-1.0, 0.0, 0.0], atol=1e-12)


def test_fit_heading_sigma_floor_stands_for_the_gnss_wander_the_residuals_miss():
    m = np.array([[10.0, 0.0], [0.0, 10.0], [-10.0, 0.0], [0.0, -10.0]])
    h = correct.fit_heading(m, m, lever_arm_m=0.0, sigma_floor_m=0.5)
    assert h.sigma_deg == pytest.approx(math.degrees(0.5 / (10.0 * 2.0)), rel=1e-9)


def test_top_markers_tilted_with_the_machine_do_not_check_the_vertical_scale():
    """The demo 'after-move' map: four top markers in one plane, the machine on a 7° slope, so the corners
    span ~0.34 m in height. A 0.2 % horizontal anisotropy of the map (the size of a good map's own) read as
    a 13 % vertical stretch and bent the map; such a layout cannot tell the two apart."""
    from slopemap.pipeline import focal
    from slopemap.pipeline.confs import get_conf

    gc = get_conf("fast")["gravity_stretch"]
    top = np.array([[1.25, 1.0, 1.6], [1.25, 0.5, 1.6], [0.75, 0.5, 1.6], [0.75, 1.0, 1.6],
                    [1.25, -0.5, 1.6], [1.25, -1.0, 1.6], [0.75, -1.0, 1.6], [0.75, -0.5, 1.6],
                    [-0.75, -1.0, 1.6], [-1.25, -1.0, 1.6], [-1.25, -0.5, 1.6], [-0.75, -0.5, 1.6],
                    [-1.25, 0.5, 1.6], [-1.25, 1.0, 1.6], [-0.75, 1.0, 1.6], [-0.75, 0.5, 1.6]])
    lay_w = top @ euler_to_matrix(3.0, 7.0, 40.0).T
    assert np.ptp(lay_w[:, 2]) > 0.3  # the old check's 0.3 m height span passes
    mapped = lay_w.copy()
    mapped[:, 0] *= 1.002  # the map 0.2 % longer east-west than north-south
    mapped += np.random.default_rng(5).normal(scale=0.0005, size=mapped.shape)
    assert correct.stretch_leverage_m(lay_w) < 0.02
    d = focal.marker_decision(mapped, lay_w, gc)
    assert not d.applied and d.factor is None and "cannot be checked" in d.report["note"]
    assert d.report["leverage_m"] < gc["min_marker_stretch_leverage_m"]
    # The same top markers with two side faces can: a 5 % stretch is seen and removed.
    side = np.array([[1.7, -0.25, 1.13], [1.7, 0.25, 1.13], [1.7, 0.25, 0.63], [1.7, -0.25, 0.63],
                     [-1.7, 0.25, 1.13], [-1.7, -0.25, 1.13], [-1.7, -0.25, 0.63], [-1.7, 0.25, 0.63]])
    lay_w = np.concatenate([top, side]) @ euler_to_matrix(3.0, 7.0, 40.0).T
    assert correct.stretch_leverage_m(lay_w) > 0.3
    stretched = lay_w.copy()
    stretched[:, 2] = 1.5 + (stretched[:, 2] - 1.5) * 1.05
    d = focal.marker_decision(stretched, lay_w, gc)
    assert d.applied and d.factor == pytest.approx(1 / 1.05, rel=2e-3)
