"""The simulated site: geometry, rendered photos, markers, IMU signal, flight and truth agree.

The `tiny` scenario is rendered once per test session into a temporary cache (about 10 s on two
cores); everything else is geometry and takes milliseconds.
"""

from __future__ import annotations

import json
import math

import cv2
import numpy as np
import pytest

from slopemap.core.rotations import euler_to_matrix, roll_pitch_from_gravity
from slopemap.drivers.imu.attitude import AttitudeEstimator
from slopemap.drivers.imu.sample import ImuSample
from slopemap.drivers.sim.imu import SimulatedImu
from slopemap.drivers.sim.site import ScenarioError, Site, load_scenario, loads_scenario
from slopemap.drivers.sim.site.camera import CameraIntrinsics
from slopemap.drivers.sim.site.frames import camera_ned_euler, camera_rotation, geodetic_to_world
from slopemap.drivers.sim.site.machine import read_marker_layout
from slopemap.drivers.sim.site.truth import marker_views

TINY_IDS = {0, 1, 2, 3}


@pytest.fixture(scope="session")
def cache_dir(tmp_path_factory):
    return tmp_path_factory.mktemp("simcache")


@pytest.fixture(scope="session")
def tiny(cache_dir) -> Site:
    site = Site(load_scenario("tiny"), cache_dir=cache_dir, workers=2)
    site.render()
    return site


@pytest.fixture(scope="session")
def tiny_files(tiny, tmp_path_factory):
    return tiny.write(tmp_path_factory.mktemp("tiny-out"))


@pytest.fixture(scope="session")
def detector():
    det = cv2.aruco.ArucoDetector(cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_4X4_50))
    params = cv2.aruco.DetectorParameters()
    params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
    det.setDetectorParameters(params)
    return det


def edge_fitted_corners(gray: np.ndarray, quad: np.ndarray) -> np.ndarray | None:
    """Corners as intersections of straight lines fitted to the tag's four outer edges.

    An edge's 50 % crossing is where the edge is, however blurred; cornerSubPix instead pulls a
    convex corner of a blurred tag inwards by ~0.2 px at this size. So this measures the renderer,
    not the detector.
    """
    g = gray.astype(np.float32)
    centre = quad.mean(axis=0)
    lines = []
    for k in range(4):
        a, b = quad[k], quad[(k + 1) % 4]
        t = (b - a) / np.linalg.norm(b - a)
        n = np.array([-t[1], t[0]])
        if n @ (a - centre) < 0:
            n = -n
        offs = np.linspace(-3.0, 3.0, 25)
        pts = []
        for f in np.linspace(0.1, 0.9, 24):
            p = a + (b - a) * f
            xy = (p[None, :] + offs[:, None] * n[None, :]).astype(np.float32)
            prof = cv2.remap(g, xy[:, 0].reshape(1, -1), xy[:, 1].reshape(1, -1), cv2.INTER_LINEAR)[0]
            lo, hi = prof[:6].mean(), prof[-6:].mean()
            mid = (lo + hi) / 2
            cross = np.nonzero((prof[:-1] < mid) & (prof[1:] >= mid))[0]
            if hi - lo < 30 or len(cross) != 1:
                continue
            i = cross[0]
            pts.append(p + (offs[i] + (mid - prof[i]) / (prof[i + 1] - prof[i]) * (offs[1] - offs[0])) * n)
        if len(pts) < 8:
            return None
        pts = np.array(pts)
        c = pts.mean(axis=0)
        lines.append((c, np.linalg.svd(pts - c)[2][0]))
    out = []
    for k in range(4):
        (c1, d1), (c2, d2) = lines[(k - 1) % 4], lines[k]
        s = np.linalg.solve(np.array([d1, -d2]).T, c2 - c1)
        out.append(c1 + s[0] * d1)
    return np.array(out)


# -- the camera model -------------------------------------------------------------------------------

def test_camera_projection_matches_opencv_projectpoints():
    intr = CameraIntrinsics(1600, 1200, 1067.3, 1066.1, 806.0, 595.5, -0.045, 0.012, 0.0004, -0.0003)
    rng = np.random.default_rng(3)
    r = camera_rotation(1.5, -80.0, 33.0)
    c = np.array([3.0, -2.0, 20.0])
    pts = c + (r @ np.stack([rng.uniform(-0.7, 0.7, 200), rng.uniform(-0.5, 0.5, 200), np.ones(200)]) * 18.0).T
    mine, depth = intr.project(r, c, pts)
    rvec, _ = cv2.Rodrigues(r.T)
    theirs, _ = cv2.projectPoints(pts, rvec, -r.T @ c, intr.K, intr.dist)
    assert (depth > 0).all()
    assert np.abs(mine - theirs.reshape(-1, 2)).max() < 1e-6
    x, y = intr.pixel_to_normalized(mine[:, 0], mine[:, 1])
    back = np.stack(intr.normalized_to_pixel(x, y), axis=1)
    assert np.abs(back - mine).max() < 1e-8


def test_camera_rotation_follows_mavlink_ned_convention():
    down = camera_rotation(0.0, -90.0, 0.0)
    assert np.allclose(down @ [0, 0, 1], [0, 0, -1])  # optical axis straight down
    assert np.allclose(down @ [1, 0, 0], [0, -1, 0])  # image right = east (world −y)
    assert np.allclose(down @ [0, -1, 0], [1, 0, 0])  # image top = north at yaw 0
    for angles in [(2.0, -60.0, 135.0), (-1.0, -30.0, 300.0)]:
        got = camera_ned_euler(camera_rotation(*angles))
        assert np.allclose([got[0], got[1], got[2] % 360], angles, atol=1e-9)


# -- rendered photos --------------------------------------------------------------------------------

def test_rendered_rays_reproject_to_their_pixels(tiny):
    renderer = tiny.renderer()
    intr = tiny.intrinsics
    rng = np.random.default_rng(5)
    machine_hits = 0
    for shot in (tiny.shots[0], tiny.shots[6], tiny.shots[-1]):
        u = rng.uniform(0, intr.width - 1, 400)
        v = rng.uniform(0, intr.height - 1, 400)
        pts, what, _ = renderer.trace(shot, u, v)
        hit = what != -2
        px, _ = intr.project(shot.rotation, shot.centre, pts[hit])
        assert np.abs(px - np.stack([u, v], axis=1)[hit]).max() < 1e-3
        # Ground hits lie on the terrain, machine hits on the box.
        ground = pts[what == -1]
        assert np.abs(ground[:, 2] - tiny.terrain.height(ground[:, 0], ground[:, 1])).max() < 1e-5
        box = tiny.machine_pose.to_machine(pts[what >= 0])
        ms = tiny.scenario.machine
        half = np.array([ms.length_m / 2, ms.width_m / 2])
        assert (np.abs(box[:, :2]) <= half + 1e-6).all() and (box[:, 2] >= -1e-6).all()
        assert (np.isclose(np.abs(box[:, :2]), half, atol=1e-6).any(axis=1) | np.isclose(box[:, 2], ms.height_m)).all()
        machine_hits += len(box)
    assert machine_hits > 20


def test_markers_detected_exactly_where_truth_says_with_subpixel_corners(tiny, detector):
    raw_err, edge_err, signed = [], [], []
    detectable = 0
    for shot in tiny.shots:
        img = cv2.imread(str(tiny.photo_path(shot)))
        assert img.shape == (tiny.intrinsics.height, tiny.intrinsics.width, 3)
        corners, ids, _ = detector.detectMarkers(img)
        found = {} if ids is None else {int(i): c.reshape(4, 2) for i, c in zip(ids.ravel(), corners)}
        views = {v["id"]: v for v in marker_views(tiny, shot)}
        # Nothing of ours is found where truth says it cannot be seen ...
        assert set(found) & TINY_IDS <= set(views), (shot.name, set(found), set(views))
        gray = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
        for mid, v in views.items():
            if not v["detectable"]:
                continue
            detectable += 1
            # ... and everything truth calls detectable is found, at the true corners.
            assert mid in found, (shot.name, mid, v)
            true = np.asarray(v["corners_px"])
            raw_err.extend(np.linalg.norm(found[mid] - true, axis=1))
            fitted = edge_fitted_corners(gray, found[mid])
            assert fitted is not None
            edge_err.extend(np.linalg.norm(fitted - true, axis=1))
            signed.extend(fitted - true)
    assert detectable >= 24
    assert max(raw_err) < 0.5
    assert max(edge_err) < 0.12 and np.mean(edge_err) < 0.05
    assert np.abs(np.mean(signed, axis=0)).max() < 0.03  # no half-pixel convention slip anywhere


def test_every_marker_seen_in_at_least_three_photos(tiny):
    seen = {m.id: 0 for m in tiny.markers}
    for shot in tiny.shots:
        for v in marker_views(tiny, shot):
            seen[v["id"]] += v["detectable"]
    assert min(seen.values()) >= 3, seen


def test_render_cache_is_reused(tiny, cache_dir):
    again = Site(load_scenario("tiny"), cache_dir=cache_dir)
    report = again.render()
    assert report.rendered == 0 and report.reused == len(tiny.shots)
    assert again.photos_dir == tiny.photos_dir


def test_photos_are_deterministic(tiny):
    renderer = tiny.renderer()
    a = renderer.render(tiny.shots[3])
    b = renderer.render(tiny.shots[3])
    assert np.array_equal(a, b)
    assert a.std() > 10  # textured, not flat
    img = cv2.imread(str(tiny.photo_path(tiny.shots[3])))
    assert np.abs(img.astype(float) - a).mean() < 3  # the cached JPEG is this photo


# -- files: layout and truth ------------------------------------------------------------------------

def test_marker_layout_round_trips_through_the_machine_pose(tiny_files):
    truth = json.loads(tiny_files.truth.read_text())
    dictionary, layout = read_marker_layout(tiny_files.markers)
    assert dictionary == "DICT_4X4_50"
    m = truth["machine"]
    r = euler_to_matrix(m["roll_deg"], m["pitch_deg"], m["yaw_deg"])
    assert np.allclose(r, m["R_world_machine"], atol=1e-12)
    items = {it["id"]: it for it in truth["markers"]["items"]}
    assert set(layout) == set(items) == TINY_IDS
    for mid, corners in layout.items():
        world = corners @ r.T + np.asarray(m["position"])
        assert np.abs(world - np.asarray(items[mid]["corners_world"])).max() < 1e-8
        sides = np.linalg.norm(np.roll(corners, -1, axis=0) - corners, axis=1)
        assert np.allclose(sides, 0.5, atol=1e-9)
        # The printed tag faces up (its corners run clockwise seen from above: normal along +z).
        n = np.cross(corners[1] - corners[0], corners[3] - corners[0])
        assert n[2] < 0 and abs(n[0]) < 1e-9 and abs(n[1]) < 1e-9


def test_layout_file_has_exactly_the_pipeline_format(tiny_files):
    import tomllib

    data = tomllib.loads(tiny_files.markers.read_text())
    assert set(data) == {"dictionary", "markers"}
    for m in data["markers"]:
        assert set(m) == {"id", "corners"}
        assert len(m["corners"]) == 4 and all(len(c) == 3 for c in m["corners"])


def test_gauge_distances_equal_their_endpoints(tiny_files, tiny):
    truth = json.loads(tiny_files.truth.read_text())
    kinds = {g["kind"] for g in truth["gauges"]}
    assert kinds == {"road_width", "pit_size", "machine_distance"}
    for g in truth["gauges"]:
        a, b = np.asarray(g["from"]), np.asarray(g["to"])
        assert math.isclose(g["distance_m"], float(np.linalg.norm(b - a)), rel_tol=1e-12)
        for p in (a, b):  # on the ground
            assert abs(p[2] - float(tiny.terrain.height(p[:1], p[1:2])[0])) < 1e-9
    road = next(g for g in truth["gauges"] if g["kind"] == "road_width")
    assert math.isclose(road["distance_m"], tiny.scenario.terrain.road.width_m, rel_tol=1e-9)  # level across


def test_truth_file_describes_the_site(tiny_files, tiny):
    truth = json.loads(tiny_files.truth.read_text())
    assert truth["schema"] == "slopemap.sim.truth" and truth["schema_version"] == 1
    assert len(truth["cameras"]) == len(tiny.shots) == 16
    grid = np.load(tiny_files.terrain_grid)
    g = truth["terrain"]["grid"]
    assert list(grid.shape) == g["shape"]
    i, j = 37, 211
    x, y = g["x0_m"] + i * g["cell_m"], g["y0_m"] + j * g["cell_m"]
    assert abs(grid[i, j] - float(tiny.terrain.height(np.array([x]), np.array([y]))[0])) < 1e-12
    region = truth["slope_region"]
    assert abs(region["slope_deg"] - 7.0) < 0.3 and abs(region["mean_local_slope_deg"] - region["slope_deg"]) < 0.2
    assert abs((region["aspect_deg"] - 200.0 + 180) % 360 - 180) < 5.0
    cam = truth["cameras"][0]
    r = np.asarray(cam["R_world_cam"])
    assert np.allclose(r.T @ r, np.eye(3), atol=1e-12)
    assert np.allclose(np.asarray(cam["t_cam_world"]), -r.T @ np.asarray(cam["centre"]))
    colmap = truth["intrinsics"]["true"]["colmap"]
    opencv = truth["intrinsics"]["true"]["opencv"]
    assert colmap["model"] == "OPENCV" and colmap["params"][2] == opencv["cx"] + 0.5
    assert (tiny_files.photos_dir / cam["name"]).is_file()


# -- the IMU --------------------------------------------------------------------------------------

def _mean_specific_force(settings, n: int = 4000) -> np.ndarray:
    imu = SimulatedImu("/nonexistent/never-opened", settings)  # not started: no pty
    return np.mean([imu.truth().accel_g for _ in range(n)], axis=0)


def test_imu_signal_decodes_to_the_true_attitude(tiny):
    s = tiny.imu_settings()
    pose = tiny.machine_pose
    assert (s.roll_deg, s.pitch_deg, s.yaw_deg) == (pose.roll_deg, pose.pitch_deg, pose.yaw_deg)
    roll, pitch = roll_pitch_from_gravity(_mean_specific_force(s))
    assert abs(roll - pose.roll_deg) < 0.05 and abs(pitch - pose.pitch_deg) < 0.05
    # Through the daemon's estimator too (stationary-gravity path).
    imu = SimulatedImu("/nonexistent/never-opened", s)
    est = AttitudeEstimator(100.0)
    for k in range(600):
        t = imu.truth()
        est.update(ImuSample(protocol=s.protocol, gyro_dps=t.gyro_dps, accel_g=t.accel_g, mag_ut=t.mag_ut,
                             temperature_c=t.temperature_c))
        if k % 10 == 9:
            a = est.estimate()
    assert a is not None and a.gravity is not None
    assert abs(a.gravity.roll_deg - pose.roll_deg) < 0.05 and abs(a.gravity.pitch_deg - pose.pitch_deg) < 0.05


def test_imu_bias_and_mounting_shift_the_reading_as_truth_predicts():
    sc = load_scenario("tiny", overrides={"imu.accel_bias_g": "[0.002, -0.0015, 0.001]",
                                          "imu.mounting_deg": "[1.5, -2.0, 90.0]"})
    site = Site(sc)
    s = site.imu_settings()
    f_sensor = _mean_specific_force(s)
    roll, pitch = roll_pitch_from_gravity(euler_to_matrix(*s.mounting_deg) @ f_sensor)
    exp_roll, exp_pitch = site.imu_expected_gravity_attitude()
    assert abs(roll - exp_roll) < 0.05 and abs(pitch - exp_pitch) < 0.05
    p = site.machine_pose
    assert 0.05 < math.hypot(exp_roll - p.roll_deg, exp_pitch - p.pitch_deg) < 0.3  # the bias shows


# -- the flight -----------------------------------------------------------------------------------

def test_uav_mission_carries_the_photos_and_noisy_positions(tiny, tiny_files):
    mission = tiny.uav_mission()
    truth = json.loads(tiny_files.truth.read_text())
    assert [c.name for c in mission.captures] == [s.name for s in tiny.shots]
    assert mission.path[0].rel_alt_m == 0 and mission.path[-1].rel_alt_m == 0
    assert mission.takeoff_t_s is not None and mission.touchdown_t_s > mission.captures[-1].t_s
    errors = []
    for cap, shot, cam in zip(mission.captures, tiny.shots, truth["cameras"]):
        assert cap.data == tiny.photo_bytes(shot) and cap.data[:2] == b"\xff\xd8"
        xyz = geodetic_to_world(cap.lat_deg, cap.lon_deg, cap.alt_amsl_m, tiny.scenario.origin)
        assert np.allclose(xyz, cam["reported"]["world"], atol=1e-6)
        errors.append(np.asarray(xyz) - np.asarray(cam["centre"]))
        # The vehicle really is at the photo's true position when it takes it.
        pose = mission.pose_at(cap.t_s)
        true_geo = geodetic_to_world(pose.lat_deg, pose.lon_deg, pose.alt_amsl_m, tiny.scenario.origin)
        assert np.allclose(true_geo, shot.centre, atol=1e-6)
        roll, pitch, yaw = cam["true_ned_deg"]
        assert abs(pitch - cap.pitch_deg) < 3.0
    errors = np.asarray(errors)
    assert 0.05 < np.abs(errors).max() < 10.0  # GPS noise, metres, not millimetres or kilometres
    assert mission.camera.resolution == (640, 480)


def test_paper_scenario_is_the_studys_flight():
    site = Site(load_scenario("paper"))
    assert len(site.shots) == 81
    assert site.intrinsics.width == 1600 and site.intrinsics.height == 1200
    heights = sorted({round(layer["height_m"]) for layer in site.flight.layer_summary})
    assert heights == [5, 20]
    assert site.scenario.terrain.extent_m == (70.0, 70.0)
    assert abs(math.hypot(site.machine_pose.roll_deg, site.machine_pose.pitch_deg) - 7.0) < 0.5
    assert math.isclose(site.nominal_intrinsics.fx / site.intrinsics.fx, 1.02)
    demo = Site(load_scenario("demo"))
    assert 25 <= len(demo.shots) <= 40 and demo.intrinsics.width == 1024


# -- scenario validation ---------------------------------------------------------------------------

LAYER = """
[[flight.layers]]
height_m = 10.0
area_m = [4.0, 4.0]
"""
BASE = 'name = "t"\n' + LAYER


def _doc(extra: str) -> str:
    """A scenario with `extra` (top-level keys or tables) before the flight layer."""
    return 'name = "t"\n' + extra + "\n" + LAYER


def _problems(text: str) -> list[str]:
    with pytest.raises(ScenarioError) as e:
        loads_scenario(text, "test.toml")
    assert "test.toml" in str(e.value)
    return e.value.problems


def test_minimal_scenario_is_valid():
    sc = loads_scenario(BASE)
    assert sc.name == "t" and sc.terrain.slope_deg == 7.0 and len(sc.gauges) == 1


@pytest.mark.parametrize("extra, key, words", [
    ("[terrain]\nslope_dge = 7.0", "terrain.slope_dge", "unknown key"),
    ("[terrain]\nslope_deg = 'seven'", "terrain.slope_deg", "expected a number"),
    ("[terrain]\nslope_deg = 45.0", "terrain.slope_deg", "<= 30"),
    ("[camera]\nimage_size = [640]", "camera.image_size", "array of 2"),
    ("[camera]\nnominal_distortion = 'maybe'", "camera.nominal_distortion", "expected one of"),
    ("[machine]\nmarker_ids = [0, 1, 2, 2]", "machine.marker_ids", "unique"),
    ("[machine]\nmarker_ids = [0, 1, 2, 60]", "machine.marker_ids", "0..49"),
    ("[machine]\nmarker_rotations_deg = [0, 45, 0, 0]", "machine.marker_rotations_deg[1]", "multiple of 90"),
    ("[machine]\nmarker_spacing_m = [3.5, 1.5]", "machine.marker_spacing_m", "do not fit"),
    ("[machine]\nside_markers = 1", "machine.side_markers", "true or false"),
    ("[[terrain.pits]]\ncentre_m = [3.0, -2.0]\nradius_m = 2.0\ndepth_m = 0.5", "terrain.pits[0].centre_m", "footprint"),
    ("[[terrain.mounds]]\ncentre_m = [10.0, 10.0]\nradius_m = 1.0", "terrain.mounds[0].height_m", "missing"),
    ("[[gauges]]\nkind = 'pit_size'", "gauges[0].pit", "there are 0"),
    ("[[gauges]]\nkind = 'width'", "gauges[0].kind", "expected one of"),
    ("[slope_region]\npolygon_m = [[0, 0], [1, 0]]", "slope_region.polygon_m", "at least 3"),
    ("seed = -1", "seed", "between 0 and"),
])
def test_scenario_errors_name_the_key(extra, key, words):
    problems = _problems(_doc(extra))
    assert any(p.startswith(f"{key}:") and words in p for p in problems), problems


def test_scenario_problems_are_all_reported_at_once():
    problems = _problems(_doc("[terrain]\nslope_deg = 40.0\nbogus = 1\n[render]\njpeg_quality = 5\n"))
    keys = {p.split(":")[0] for p in problems}
    assert {"terrain.slope_deg", "terrain.bogus", "render.jpeg_quality"} <= keys


def test_layer_needs_both_counts_or_neither():
    problems = _problems(BASE.replace("area_m = [4.0, 4.0]", "area_m = [4.0, 4.0]\nlegs = 2"))
    assert any(p.startswith("flight.layers[0].photos_per_leg:") for p in problems)


def test_unknown_scenario_name_lists_the_known_ones():
    with pytest.raises(ScenarioError) as e:
        load_scenario("no-such-scenario")
    assert "paper" in str(e.value) and "tiny" in str(e.value)


def test_override_with_a_bad_value_names_the_key():
    with pytest.raises(ScenarioError) as e:
        load_scenario("tiny", overrides={"camera.hfov_deg": "wide"})
    assert "camera.hfov_deg" in str(e.value)


# -- the command line -----------------------------------------------------------------------------

def test_cli_renders_writes_and_flies(tiny, cache_dir, tmp_path, capsys):
    from slopemap.drivers.sim.site.cli import main

    out = tmp_path / "out"
    rc = main(["--scenario", "tiny", "--out", str(out), "--cache-dir", str(cache_dir), "--connect",
               "udpout:127.0.0.1:9", "--imu-link", str(tmp_path / "imu"), "--time-scale", "40", "--linger", "0"])
    assert rc == 0
    got = capsys.readouterr()
    text = got.out
    assert "all 16 photos from the cache" in text and "disarmed" in text and "16 photos taken" in text
    # The flight's progress goes to stderr, as whole lines when it is not a terminal.
    assert "sim: photos taken 16/16 photos" in got.err and "\r" not in got.err + text
    assert (out / "truth.json").is_file() and (out / "markers.toml").is_file()
    assert len(list((out / "photos").glob("*.JPG"))) == 16
    assert not (tmp_path / "imu").exists()  # the IMU's pty link is gone once it stops


def test_cli_rejects_a_bad_scenario(tmp_path, capsys):
    from slopemap.drivers.sim.site.cli import main

    bad = tmp_path / "bad.toml"
    bad.write_text(_doc("[camera]\nhfov_deg = 500.0\n"))
    assert main(["--scenario", str(bad), "--render-only", "--out", str(tmp_path / "o")]) == 2
    assert "camera.hfov_deg" in capsys.readouterr().err


def test_simulated_uav_reports_each_photo_as_the_site_planned(tiny):
    """The site's mission on the real simulated UAV: CAMERA_IMAGE_CAPTURED carries the noisy GPS and attitude."""
    import socket
    import time

    from slopemap.core.rotations import quaternion_to_matrix
    from slopemap.drivers.mavlink.mav import mavutil
    from slopemap.drivers.sim.site.frames import R_BODY_CV, R_WORLD_NED, rotation_angle_deg
    from slopemap.drivers.sim.uav import SimulatedUav

    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    ground = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=255, source_component=190)
    uav = SimulatedUav(f"udpout:127.0.0.1:{port}", tiny.uav_mission(), time_scale=40.0)
    uav.start()
    got = {}
    try:
        end = time.monotonic() + 10.0
        while len(got) < len(tiny.shots) and time.monotonic() < end:
            msg = ground.recv_match(type="CAMERA_IMAGE_CAPTURED", blocking=True, timeout=0.1)
            if msg is not None:
                got[msg.image_index] = msg
    finally:
        uav.stop()
        ground.close()
    assert sorted(got) == list(range(len(tiny.shots)))
    for shot in tiny.shots:
        msg = got[shot.index]
        assert msg.file_url.endswith(shot.name)
        assert abs(msg.lat / 1e7 - shot.gps_geodetic[0]) < 2e-7 and abs(msg.lon / 1e7 - shot.gps_geodetic[1]) < 2e-7
        # The reported quaternion is the nominal camera attitude: within the gimbal jitter of the truth.
        reported = R_WORLD_NED @ quaternion_to_matrix(*msg.q) @ R_BODY_CV
        assert rotation_angle_deg(reported, shot.rotation) < 3 * tiny.scenario.flight.attitude_jitter_deg + 0.01


def test_the_simulated_compass_reads_true_yaw_plus_declination_and_machine_disturbance(tmp_path):
    """World x is true north; the simulated IMU's field is turned by the declination and the machine's
    disturbance, so a yaw read from it is the true yaw plus both (counter-clockwise, degrees)."""
    from slopemap.drivers.sim.imu import SimImuSettings, SimulatedImu, magnetic_field_world
    from slopemap.drivers.sim.imu_frames import device_euler_deg

    s = SimImuSettings(roll_deg=3.0, pitch_deg=-2.0, yaw_deg=30.0, declination_deg=-7.9, mag_disturbance_deg=5.0,
                       accel_noise_g=0.0, gyro_noise_dps=0.0, mag_noise_ut=0.0)
    yaw = device_euler_deg(SimulatedImu(tmp_path / "imu.pty", s).truth())[2]
    assert yaw == pytest.approx(30.0 - 7.9 + 5.0, abs=1e-6)
    f = magnetic_field_world(10.0)  # magnetic north 10° east of true north: east is −y
    assert math.degrees(math.atan2(-f[1], f[0])) == pytest.approx(10.0)
