"""Simulated before/after pairs: the after scenarios, the truth of their change, and its evaluation.

The truth is what the change between two flights is judged against, so it is checked against what it
must be independently: a pit's volume from its closed form, a moved mound's cut equal to its fill,
the machine's move as the scenario sets it. The pairs render (tiny only: seconds) with unchanged
ground looking the same in both flights, and the before scenarios' renders stay what they were.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from slopemap.drivers.sim.site.render import flight_key, texture_key
from slopemap.drivers.sim.site.scenario import load_scenario, loads_scenario
from slopemap.drivers.sim.site.site import Site
from slopemap.drivers.sim.site.truth import CHANGE_GRID_FILE, change_truth, change_truth_grid, slope_region_truth
from slopemap.pipeline.evaluate import evaluate_change, format_change_table

PAIRS = ("tiny-after-dig", "tiny-after-move", "demo-after-dig", "demo-after-move")


def _pit_closed_form(depth: float, radius: float, wall: float) -> float:
    """π D (R − w)² for the flat bottom plus the smoothstep wall: 2π D w (R/2 − 0.35 w)."""
    return math.pi * depth * (radius - wall) ** 2 + 2 * math.pi * depth * wall * (radius / 2 - 0.35 * wall)


def _after(text: str) -> Site:
    return Site(loads_scenario('before = "tiny"\nname = "t-after"\n' + text))


@pytest.mark.parametrize("name", PAIRS)
def test_after_scenarios_name_their_before_and_keep_its_flight(name):
    after = Site.load(name)
    before = after.before_site()
    assert before is not None and before.scenario.name == name.split("-after-")[0]
    assert after.scenario.seed == before.scenario.seed
    assert len(after.shots) == len(before.shots)
    # The same survey: photo positions within the terrain-following's few centimetres.
    d = max(float(np.linalg.norm(np.asarray(a.centre) - np.asarray(b.centre)))
            for a, b in zip(after.shots, before.shots))
    assert d < 0.05, f"{name}: photos moved by up to {d:.3f} m"
    # Stable ground's texture inputs are the before's: its marks and tracks are all still there.
    gb, ga = before.ground_inputs(), after.ground_inputs()
    assert ga.detail_centre == gb.detail_centre
    assert set(gb.marks) <= set(ga.marks) and ga.tracks[:len(gb.tracks)] == gb.tracks
    # The changes keep off the slope region, so its gauge measures the same slope in both flights.
    assert slope_region_truth(after)["slope_deg"] == pytest.approx(slope_region_truth(before)["slope_deg"], abs=1e-9)


def test_a_pit_dug_has_its_closed_form_volume():
    after = _after("[[terrain.pits]]\ncentre_m = [-2.5, 6.0]\nradius_m = 1.6\ndepth_m = 0.4\nwall_m = 0.6\n"
                   "[[terrain.pits]]\ncentre_m = [5.0, -4.8]\nradius_m = 2.2\ndepth_m = 0.6\nwall_m = 0.6\n")
    t = change_truth(after.before_site(), after, 0.05)
    expected = _pit_closed_form(0.6, 2.2, 0.6)
    assert expected > 5.0
    [r] = t["regions"]
    assert r["feature"] == "pit dug" and r["kind"] == "cut" and r["covered_fraction"] == 1.0
    assert r["volume_m3"] == pytest.approx(expected, rel=2e-3)
    assert -r["analytic_volume_m3"] == pytest.approx(expected, rel=1e-4)
    assert t["cut_m3"] == pytest.approx(expected, rel=2e-3) and t["fill_m3"] == pytest.approx(0.0, abs=1e-9)
    # Changed: the pit inside the radius where its depth reaches 10 cm (smoothstep(u) = 1/6 at u ≈ 0.2697).
    r_10 = 2.2 - 0.6 * 0.2697
    assert r["area_m2"] == pytest.approx(math.pi * r_10 ** 2, rel=0.02)
    # Its centre in the before {W}: east = -(y - y_R), north = x - x_R, the machine at (1.0, -0.5).
    assert r["centre_m"] == pytest.approx([-(-4.8 + 0.5), 5.0 - 1.0], abs=0.01)


def test_a_moved_mound_cuts_what_it_fills():
    t = change_truth(*(lambda a: (a.before_site(), a))(Site.load("tiny-after-dig")), 0.05)
    kinds = {r["feature"]: r for r in t["regions"] if r["radius_m"] == 1.8}
    assert kinds["mound removed"]["volume_m3"] == pytest.approx(kinds["mound added"]["volume_m3"], rel=1e-3)
    assert kinds["mound added"]["volume_m3"] == pytest.approx(math.pi * 1.8 ** 2 * 0.7 / 3, rel=2e-3)
    assert t["net_m3"] == pytest.approx(t["fill_m3"] - t["cut_m3"], abs=1e-9)
    assert t["machine_moved"] is False and t["machine_shift_horizontal_m"] == 0.0


def test_the_machine_move_is_reported_as_the_scenario_sets_it():
    after = Site.load("tiny-after-move")
    before = after.before_site()
    t, dod = change_truth_grid(before, after, 0.05)
    # Set in the TOML: (1.0, -0.5) yaw 30° → (3.6, 1.0) yaw 50°; in ENU: east = -Δy, north = Δx.
    assert t["machine_shift_m"][:2] == pytest.approx([-1.5, 2.6], abs=1e-9)
    assert t["machine_shift_m"][2] == pytest.approx(after.machine_pose.position[2] - before.machine_pose.position[2])
    assert t["machine_turn_deg"] == pytest.approx(20.0, abs=0.05)
    assert t["machine_moved"] is True
    # The machine's box in either flight is not terrain: outside the compared area, and no change there.
    box = (3.4 + 0.6) * (2.6 + 0.6)
    assert 1.9 * box > t["machine_excluded_m2"] > 1.5 * box
    assert [r["feature"] for r in t["regions"]] == ["mound added"]
    assert np.nansum(np.abs(dod) >= 0.1) * 0.05 ** 2 == pytest.approx(t["changed_area_m2"])


def test_plain_scenarios_render_what_they_rendered():
    """tiny's digest and render cache keys as they were before after scenarios existed (a renderer
    version bump changes them on purpose: then update these)."""
    s = Site.load("tiny")
    tk = texture_key(s.scene_model(), s.ground_inputs())
    assert s.scenario.digest() == "7e58d7023490bbcb159cd2fe4bf7a7fc0a9a8e6268b6ed8493aea5aafb31732d"
    assert tk == "07297a335dfd84e1759c9f6c17b892048ebc701e302f893864942802e13ad586"
    assert flight_key(s.scene_model(), tk, s.intrinsics, s.shots) == \
        "8f39f2accc213d7b3b7b876aaa1b7d99b03dd5754a2e628cdda0d00920b09cbc"
    assert "before" not in s.scenario.to_dict() and load_scenario("tiny-after-dig").to_dict()["before"] == "tiny"


@pytest.fixture(scope="module")
def tiny_dig(tmp_path_factory):
    out = tmp_path_factory.mktemp("pair")
    after = Site.load("tiny-after-dig")
    before = after.before_site()
    before.write(out / "before")
    files = after.write(out / "after")
    return before, after, files


def test_a_tiny_pair_renders_with_stable_ground_unchanged(tiny_dig):
    before, after, files = tiny_dig
    truth = json.loads(files.truth.read_text())
    assert truth["change"]["before"] == "tiny" and (files.out_dir / CHANGE_GRID_FILE).is_file()
    import cv2

    shot = before.shots[5]
    a = cv2.imread(str(after.photo_path(shot)), cv2.IMREAD_GRAYSCALE).astype(float)
    b = cv2.imread(str(before.photo_path(shot)), cv2.IMREAD_GRAYSCALE).astype(float)
    # Which pixels see changed ground: trace the after photo's rays to the ground.
    h, w = a.shape
    v, u = np.mgrid[0:h:4, 0:w:4]
    pts, what, _ = after.renderer().trace(shot, u.ravel(), v.ravel())
    near = np.zeros(u.size, bool)
    t = after.scenario.terrain
    for f in [*t.pits, *t.mounds, *before.scenario.terrain.mounds]:
        near |= np.hypot(pts[:, 0] - f.centre_m[0], pts[:, 1] - f.centre_m[1]) < f.radius_m + 0.6
    stable = (what == -1) & ~near
    diff = np.abs(a[v.ravel(), u.ravel()] - b[v.ravel(), u.ravel()])
    assert stable.sum() > 1000
    assert np.median(diff[stable]) <= 1.0 and np.mean(diff[stable]) < 2.0
    changed = (what == -1) & near
    if changed.sum() > 200:
        assert np.mean(diff[changed]) > np.mean(diff[stable]) + 3.0


def test_a_perfect_change_meets_every_target(tiny_dig, tmp_path):
    """evaluate_change on a change made from the truth itself: exact volumes, all found, none flagged."""
    _, _, files = tiny_dig
    tc = json.loads(files.truth.read_text())["change"]
    dod = np.load(files.out_dir / CHANGE_GRID_FILE).astype(float)
    g = tc["grid"]
    regions = [{"id": i, "kind": r["kind"], "area_m2": r["area_m2"], "volume_m3": r["volume_m3"],
                "centroid_w": r["centre_m"]} for i, r in enumerate(tc["regions"])]
    summary = {"grid": {k: g[k] for k in ("x_min", "y_max", "cell_m")}, "cut_m3": tc["cut_m3"],
               "fill_m3": tc["fill_m3"], "net_m3": tc["net_m3"], "regions": regions,
               "alignment": {"method": "markers", "rms_m": 0.004, "trustworthy": True, "machine_moved": False,
                             "machine_shift_m": [0.0, 0.0, 0.0], "machine_turn_deg": 0.0}}
    (tmp_path / "change.json").write_text(json.dumps(summary))
    np.savez(tmp_path / "change.npz", dod=dod, changed=np.abs(np.nan_to_num(dod)) >= 0.1)
    ev = evaluate_change(tmp_path, files.truth)
    assert all(abs(ev["volumes"][k]["error_pct"]) < 1e-6 for k in ("cut_m3", "fill_m3"))
    assert all(r["error_pct"] == pytest.approx(0.0, abs=1e-6) for r in ev["volumes"]["regions"])
    assert ev["cells"]["recall_pct"] == pytest.approx(100.0) and ev["cells"]["flagged_unchanged_pct"] == 0.0
    assert ev["cells"]["stable_dod_rms_m"] < 1e-3 and ev["machine"]["shift_error_m"] == 0.0
    # A one-cell shift of the estimate is no longer perfect: the evaluation can fail.
    np.savez(tmp_path / "change.npz", dod=np.roll(dod, 8, axis=1),
             changed=np.roll(np.abs(np.nan_to_num(dod)) >= 0.1, 8, axis=1))
    worse = evaluate_change(tmp_path, files.truth)
    assert worse["cells"]["recall_pct"] < 95.0 and worse["cells"]["flagged_unchanged_pct"] > 0.1
    assert "pit dug" in format_change_table(ev)
