"""The 12-megapixel scenario: `paper`'s site and flight with a 4000 × 3000 camera of the same field of view.

Geometry is checked against `paper` (milliseconds); windows of two photos are rendered at full
resolution (the same rays as the full photo) to check that the markers are found, with corners where
the truth puts them, and that SIFT at the pipeline's scale finds its share of features on the ground.
"""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from slopemap.drivers.sim.site import Site, load_scenario
from slopemap.drivers.sim.site.render import texture_key
from slopemap.drivers.sim.site.truth import marker_views


@pytest.fixture(scope="module")
def sites() -> tuple[Site, Site]:
    return Site(load_scenario("paper")), Site(load_scenario("paper-12mp"))


def test_same_flight_and_footprint_as_paper_with_a_12mp_camera(sites):
    paper, mp12 = sites
    a, b = paper.intrinsics, mp12.intrinsics
    assert (b.width, b.height) == (4000, 3000)
    assert math.isclose(b.fx / a.fx, 2.5, rel_tol=1e-12) and math.isclose(b.fy, b.fx)
    assert (b.k1, b.k2, b.p1, b.p2) == (a.k1, a.k2, a.p1, a.p2)
    # The same ray through the same relative image position (corners and centre): the same footprint.
    rel = np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0], [1.0, 1.0], [0.5, 0.5]])
    ra = a.pixel_to_normalized(rel[:, 0] * a.width - 0.5, rel[:, 1] * a.height - 0.5)
    rb = b.pixel_to_normalized(rel[:, 0] * b.width - 0.5, rel[:, 1] * b.height - 0.5)
    assert np.allclose(ra, rb, atol=2e-3)  # the principal point is 6.5 px (16.25 px) off centre in both
    assert len(mp12.shots) == len(paper.shots) == 81
    for s, t in zip(paper.shots, mp12.shots):
        assert s.name == t.name and np.array_equal(s.centre, t.centre) and np.array_equal(s.rotation, t.rotation)
    assert [g.distance_m for g in paper.gauges] == [g.distance_m for g in mp12.gauges]
    # The same textures: one render cache entry serves both scenarios.
    assert texture_key(paper.scene_model(), paper.ground_inputs()) == \
        texture_key(mp12.scene_model(), mp12.ground_inputs())
    cam = mp12.sim_camera()
    assert cam.resolution == (4000, 3000) and cam.sensor_width_mm == 6.17
    assert 4.1 < cam.focal_length_mm / 1.02 < 4.2  # the data sheet's lens (the nominal focal is 2 % long)


def _low_shot_over_the_machine(site: Site):
    """The 5 m photo that shows the most markers well enough to be found (geometry only)."""
    low = [s for s in site.shots if s.centre[2] - site.terrain.point(*s.centre[:2])[2] < 8.0]
    return max(low, key=lambda s: sum(v["detectable"] for v in marker_views(site, s)))


def _crop_renderer(site: Site, x0: int, y0: int, w: int, h: int):
    """A renderer of the window [x0, x0 + w) × [y0, y0 + h) of the full 4000 × 3000 photo: the same
    focal length and distortion with the principal point moved, so each pixel sees exactly the ray it
    sees in the full photo (a full 12 MP render is ~30 s of one core; the window a tenth of it)."""
    from slopemap.drivers.sim.site.camera import CameraIntrinsics

    i = site.intrinsics
    return site.renderer(CameraIntrinsics(w, h, i.fx, i.fy, i.cx - x0, i.cy - y0, i.k1, i.k2, i.p1, i.p2))


@pytest.mark.slow
@pytest.mark.timeout(300)
def test_12mp_photos_show_the_markers_and_enough_ground_texture(sites):
    _, site = sites
    shot = _low_shot_over_the_machine(site)
    expected = {v["id"]: np.asarray(v["corners_px"]) for v in marker_views(site, shot) if v["detectable"]}
    assert len({0, 1, 2, 3} & set(expected)) >= 3, expected.keys()
    # The window around the markers, with room for their white plates.
    allc = np.concatenate(list(expected.values()))
    x0, y0 = (np.floor(allc.min(axis=0)) - 250).clip(0).astype(int)
    x1, y1 = np.minimum(np.ceil(allc.max(axis=0)) + 250, [site.intrinsics.width, site.intrinsics.height]).astype(int)
    gray = cv2.cvtColor(_crop_renderer(site, x0, y0, x1 - x0, y1 - y0).render(shot), cv2.COLOR_BGR2GRAY)
    det = cv2.aruco.ArucoDetector(cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_4X4_50))
    params = cv2.aruco.DetectorParameters()
    params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
    det.setDetectorParameters(params)
    corners, ids, _ = det.detectMarkers(gray)
    found = {int(i): c.reshape(4, 2) + (x0, y0) for i, c in zip(np.ravel(ids if ids is not None else []), corners)}
    assert set(expected) <= set(found), (sorted(found), sorted(expected))
    worst = max(float(np.abs(found[i] - expected[i]).max()) for i in expected)
    assert worst < 1.5, worst  # pixels of 1.9 mm at 5 m: the corners are where the truth puts them

    # Ground texture: the central quarter of a high photo, shrunk as the pipeline shrinks the whole photo
    # (4000 → 1280 px), holds its quarter of the 2,048 features the pipeline asks for.
    high = next(s for s in site.shots if s.centre[2] - site.terrain.point(*s.centre[:2])[2] > 15.0)
    g = cv2.cvtColor(_crop_renderer(site, 1000, 750, 2000, 1500).render(high), cv2.COLOR_BGR2GRAY)
    small = cv2.resize(g, (640, 480), interpolation=cv2.INTER_AREA)
    kps = cv2.SIFT_create(nfeatures=512).detect(small, None)
    assert len(kps) >= 450, len(kps)
