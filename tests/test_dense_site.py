"""The dense stage on the simulated tiny site (against the simulator's true terrain) and on the real
brighton-beach survey (its DEM must be measured over ≥ 90 % of the photos' common footprint).

The real photos are read from ``../shared/data/brighton-beach`` (or ``$SLOPEMAP_SHARED_DATA``) and
never copied; the test skips where they are absent.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pytest

from harness.simrecord import write_sim_flight_record

pytestmark = [pytest.mark.slow, pytest.mark.timeout(900)]

SHARED = Path(os.environ.get("SLOPEMAP_SHARED_DATA", Path(__file__).resolve().parents[2] / "shared" / "data"))
BRIGHTON = SHARED / "brighton-beach"


@pytest.fixture(scope="module")
def tiny_processed(tmp_path_factory):
    from slopemap.drivers.sim.site.scenario import load_scenario
    from slopemap.drivers.sim.site.site import Site
    from slopemap.pipeline.process import process_record

    site = Site(load_scenario("tiny"), workers=2)
    d = tmp_path_factory.mktemp("tiny-site")
    site.write(d)
    rec = write_sim_flight_record(site, d, tmp_path_factory.mktemp("rec") / "flight.mcap")
    out = tmp_path_factory.mktemp("out")
    report = process_record(rec, out, "fast")
    return report, out, d


def test_tiny_dense_points_lie_on_the_true_terrain(tiny_processed):
    import pycolmap

    from slopemap.pipeline import dense
    from slopemap.pipeline.confs import get_conf
    from slopemap.pipeline.evaluate import _true_height_grid, truth_to_w
    from slopemap.pipeline.stages import StageRunner

    report, out, d = tiny_processed
    assert report.ok, report.failure
    truth = json.loads((d / "truth.json").read_text())
    rec = pycolmap.Reconstruction(str(out / "model"))
    res = dense.run(get_conf("fast"), rec, out / "work" / "images", StageRunner())
    assert res.summary["pairs"] >= 8 and len(res.xyz) > 3000
    _, to_world = truth_to_w(truth, float(report.attitude["yaw_deg"]))
    pw = to_world(res.xyz)
    m = truth["machine"]
    pr = (pw - np.asarray(m["position"], float)) @ np.asarray(m["R_world_machine"], float)
    box = m["body"]["box_machine_frame"]
    off_machine = ~np.all((pr[:, :2] >= np.asarray(box["min"][:2]) - 0.6) &
                          (pr[:, :2] <= np.asarray(box["max"][:2]) + 0.6), axis=1)
    dz = pw[:, 2] - _true_height_grid(d / "truth.json", truth)(pw[:, 0], pw[:, 1])
    dz = dz[off_machine & np.isfinite(dz)]
    assert len(dz) > 1000
    assert abs(np.median(dz)) < 0.03
    assert np.percentile(np.abs(dz), 90) < 0.10


def test_tiny_report_and_products_carry_the_confidence_band(tiny_processed):
    import tifffile

    from slopemap.pipeline import terrain

    report, out, _ = tiny_processed
    t = report.data["terrain"]
    cov = t["coverage"]
    # Measured nearly everywhere but under the machine (its own points are not ground).
    assert cov["footprint_cells"] > 2000 and cov["measured_fraction"] >= 0.8 and cov["dense_fraction"] >= 0.7
    assert cov["measured_fraction"] + cov["interpolated_fraction"] + cov["empty_fraction"] == pytest.approx(1, abs=1e-3)
    assert t["dense"]["pairs"] > 0 and t["points_dense"] > 0
    npz = np.load(out / "dem.npz")
    band = npz["confidence"]
    assert band.shape == npz["heights"].shape and set(np.unique(band)) <= {0, 1, 2, 3}
    assert np.isfinite(npz["heights"][band >= terrain.INTERPOLATED]).all()
    assert not np.isfinite(npz["heights"][band == terrain.EMPTY]).any()
    tif = tifffile.imread(out / "dem.tif")
    assert tif.shape == (2,) + band.shape
    np.testing.assert_array_equal(tif[1], band)
    side = json.loads((out / "dem.json").read_text())
    assert len(side["bands"]) == 2 and "confidence" in side["bands"][1]


def _gps_aligned_brighton(work: Path, camera: Path):
    import pycolmap

    from slopemap.pipeline import reconstruct
    from slopemap.pipeline.confs import get_conf
    from slopemap.pipeline.correct import apply_sim3_to_reconstruction, umeyama_sim3
    from slopemap.pipeline.source import AttitudeInput, FlightInput, photos_in_folder
    from slopemap.pipeline.stages import StageRunner

    conf = get_conf("fast")
    records, cam, skipped = photos_in_folder(BRIGHTON, camera, conf["camera"]["model"])
    flight = FlightInput("brighton", BRIGHTON, records, cam, AttitudeInput(0, 0, 0, 0, 0, None, "given", "manual"),
                         None, skipped_images=skipped)
    sfm = reconstruct.run(conf, flight, work, StageRunner(), feature_cache=work / "features")
    rec = pycolmap.Reconstruction(str(sfm.model_dir))
    ok, pos = flight.local_positions()
    gps = dict(zip([im.name for im, g in zip(flight.images, ok) if g], pos))
    ids = [i for i in rec.reg_image_ids() if rec.image(i).name in gps]
    src = np.array([rec.image(i).projection_center() for i in ids])
    apply_sim3_to_reconstruction(rec, umeyama_sim3(src, np.array([gps[rec.image(i).name] for i in ids])))
    return conf, flight, rec


@pytest.mark.skipif(not BRIGHTON.is_dir(), reason="real photos absent (../shared/data/brighton-beach)")
def test_brighton_dem_is_measured_over_90_percent_of_the_common_footprint(tmp_path):
    """SfM with f = 2,340 px (the EXIF focal), placed on the GPS positions (no markers), then dense."""
    from slopemap.pipeline import dense, terrain_stage
    from slopemap.pipeline.stages import StageRunner

    camera = tmp_path / "camera.toml"
    camera.write_text('model = "OPENCV"\nwidth = 4000\nheight = 2250\n'
                      "params = [2340.0, 2340.0, 2000.0, 1125.0, 0.0, 0.0, 0.0, 0.0]\n")
    conf, flight, rec = _gps_aligned_brighton(tmp_path / "work", camera)
    assert rec.num_reg_images() == 18
    stages = StageRunner()
    res = dense.run(conf, rec, flight.images_dir, stages)
    before = terrain_stage.run(conf, rec, np.eye(4), None, 20.0, StageRunner())
    after = terrain_stage.run(conf, rec, np.eye(4), None, 20.0, StageRunner(), res)
    assert before.coverage["measured_fraction"] < 0.1
    assert after.coverage["footprint_cells"] == before.coverage["footprint_cells"] > 50_000
    assert after.coverage["measured_fraction"] >= 0.90, after.coverage
    assert after.coverage["interpolated_fraction"] < 0.10
