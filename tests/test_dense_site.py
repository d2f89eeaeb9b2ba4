"""The dense stage on the simulated tiny site, against the simulator's true terrain.

The real brighton-beach survey's coverage (≥ 90 % of the common footprint measured) is checked on
the real CLI's output in test_real_photos.py, so the suite runs one SfM of it, not two.
"""

from __future__ import annotations

import json

import numpy as np
import pytest


pytestmark = [pytest.mark.slow, pytest.mark.timeout(900)]



@pytest.fixture
def tiny_processed(processed, tiny):
    """(report, output folder, site folder) of the session's processed `tiny` flight (conftest)."""
    report, out, _, _ = processed
    return report, out, tiny[1]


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
    _, to_world = truth_to_w(truth, float(report.attitude["yaw_map_deg"]))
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


def test_pairs_measured_on_threads_give_the_points_measured_one_by_one(tiny_processed, monkeypatch):
    import pycolmap

    from slopemap.pipeline import dense
    from slopemap.pipeline.confs import get_conf
    from slopemap.pipeline.stages import StageRunner

    _, out, _ = tiny_processed
    rec = pycolmap.Reconstruction(str(out / "model"))
    runs = {}
    for threads in (1, 4):
        said: list[str] = []
        monkeypatch.setattr(dense, "PAIR_THREADS", threads)
        runner = StageRunner(progress=lambda stage, frac, msg: said.append(msg) if stage == "dense" else None)
        runs[threads] = dense.run(get_conf("fast"), rec, out / "work" / "images", runner)
    one, four = runs[1], runs[4]
    assert one.summary["pairs"] >= 8
    assert [(p["a"], p["b"], p["kept"]) for p in four.summary["per_pair"]] == \
        [(p["a"], p["b"], p["kept"]) for p in one.summary["per_pair"]]
    np.testing.assert_array_equal(four.xyz, one.xyz)
    np.testing.assert_array_equal(four.rgb, one.rgb)
    # Progress still counts the pairs up in order on the caller's thread.
    counts = [int(m.split("/")[0]) for m in said if m.endswith("photo pairs")]
    assert counts and counts == sorted(counts)


def test_tiny_report_and_products_carry_the_confidence_band(tiny_processed):
    import rasterio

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
    with rasterio.open(out / "dem.tif") as f:  # reprojected (nearest) into the UTM zone when georeferenced
        tif = f.read()
    conf = tif[1][np.isfinite(tif[1])]
    assert tif.shape[0] == 2 and set(np.unique(conf)) <= {0, 1, 2, 3}
    for k in range(4):
        assert abs(np.mean(conf == k) - np.mean(band == k)) < 0.03, k
    side = json.loads((out / "dem.json").read_text())
    assert len(side["bands"]) == 2 and "confidence" in side["bands"][1]

