"""The change maths on synthetic maps with a known answer: volumes, noise, footprints, slopes, refusals."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from harness import mapsynth as ms
from slopemap.pipeline import change_maths as cm
from slopemap.pipeline.align import align_maps
from slopemap.pipeline.change import compute_change
from slopemap.pipeline.confs import get_conf
from slopemap.pipeline.errors import ChangeError

CONF = get_conf()
PIT = ms.pit(6, 10, 3, 7, 0.5)                    # 8 m³ exactly
MOUND = ms.frustum(-7, -6, 1.0, 2.5, 0.6)         # π h (R² + R r + r²) / 3


def _change(old, new):
    a = align_maps(old, new, CONF)
    assert a.trustworthy, a.reason
    return compute_change(old, new, a, CONF)


@pytest.fixture(scope="module")
def old():
    return ms.make_map(ms.ground, seed=10, per_cell=12)


def test_pit_and_mound_volumes_within_one_percent(old):
    new = ms.make_map(lambda x, y: ms.ground(x, y) + PIT(x, y) + MOUND(x, y), seed=20, per_cell=12)
    r = _change(old, new)
    assert r.cut_m3 == pytest.approx(8.0, rel=0.01)
    assert r.fill_m3 == pytest.approx(ms.frustum_volume(1.0, 2.5, 0.6), rel=0.01)
    assert r.net_m3 == pytest.approx(r.fill_m3 - r.cut_m3)
    kinds = sorted((g.kind, round(g.centroid_w[0]), round(g.centroid_w[1])) for g in r.regions)
    assert kinds == [("cut", 8, 5), ("fill", -7, -6)]
    cut = next(g for g in r.regions if g.kind == "cut")
    assert cut.area_m2 == pytest.approx(16.0, rel=0.05) and cut.max_abs_m == pytest.approx(0.5, abs=0.1)
    assert 0 < r.volume_sigma_m3 < 0.5
    assert r.grid.shape == old.dem.shape and r.dod.shape == old.dem.shape
    js = r.to_json_dict()
    assert js["cut_m3"] == r.cut_m3 and len(js["regions"]) == 2 and js["alignment"]["method"] == "markers"


def test_noise_only_pair_flags_under_one_percent(old):
    new = ms.make_map(ms.ground, seed=21, per_cell=12, noise_m=0.02)
    r = _change(old, new)
    compared = np.isfinite(r.dod)
    assert compared.sum() > 0.9 * compared.size
    assert r.changed.sum() / compared.sum() < 0.01
    assert np.nanmin(r.threshold_m) >= CONF["change"]["min_detectable_m"]


def test_a_ten_centimetre_change_is_detected(old):
    step = lambda x, y: np.where((x > -12) & (x < -6) & (y > 4) & (y < 10), 0.12, 0.0)  # noqa: E731
    r = _change(old, ms.make_map(lambda x, y: ms.ground(x, y) + step(x, y), seed=22, per_cell=12))
    X, Y = old.dem.centres()
    inside = (X > -11.5) & (X < -6.5) & (Y > 4.5) & (Y < 9.5)
    assert r.changed[inside].mean() > 0.9
    outside = ~((X > -12.3) & (X < -5.7) & (Y > 3.7) & (Y < 10.3))    # the step's edge cells straddle it
    assert r.changed[outside & np.isfinite(r.dod)].mean() < 0.01


def test_the_machine_footprints_are_not_compared(old):
    r = _change(old, ms.make_map(ms.ground, seed=23, per_cell=12))
    X, Y = old.dem.centres()
    assert np.isnan(r.dod[(np.abs(X) < 1.0) & (np.abs(Y) < 1.4)]).all()   # the roof, 2.5 m up, is not a mound
    assert not r.changed.any()


def test_a_slope_over_the_climb_limit_is_reported(old):
    ramp = lambda x, y: np.clip((x - 4.0) * 0.6, 0.0, 1.8) * ((y > -12) & (y < -6))  # noqa: E731
    r = _change(old, ms.make_map(lambda x, y: ms.ground(x, y) + ramp(x, y), seed=24, per_cell=12))
    X, Y = old.dem.centres()
    hits = r.slope_now_over_limit
    assert hits.sum() > 20
    assert ((X[hits] > 3.5) & (X[hits] < 7.5) & (Y[hits] > -12.5) & (Y[hits] < -5.5)).mean() > 0.9


def test_an_untrusted_alignment_is_refused(old):
    a = dataclasses.replace(align_maps(old, old, CONF), trustworthy=False, reason="because")
    with pytest.raises(ChangeError, match="because"):
        compute_change(old, old, a, CONF)


def test_rigid_fit_recovers_a_known_motion():
    rng = np.random.default_rng(0)
    src = rng.normal(size=(20, 3))
    T = ms.rz(33.0, (1.0, -2.0, 0.5))
    fit, rms = cm.rigid_fit(src, cm.transform(T, src))
    assert np.allclose(fit, T, atol=1e-9) and rms < 1e-9


def test_surface_sampling_is_bilinear_with_its_gradient():
    h = np.add.outer(-np.arange(5.0) * 2.0, np.arange(6.0) * 3.0)   # z = 3 (x-col) ... rows go south
    z, gx, gy = cm.sample_surface(h, 0.0, 5.0, 1.0, np.array([2.2, 10.0]), np.array([3.1, 3.0]))
    assert gx[0] == pytest.approx(3.0) and gy[0] == pytest.approx(2.0)
    assert z[0] == pytest.approx(3 * (2.2 - 0.5) - 2 * (5.0 - 3.1 - 0.5)) and np.isnan(z[1])


def test_a_gap_beside_the_machine_is_not_filled_from_its_roof():
    """A gap in the new cloud right beside the machine closes from the ground around it, never from the
    roof's 2.5 m heights inside the footprint (the footprint is blanked before the holes are filled)."""
    conf = {**CONF, "terrain": {**CONF["terrain"], "machine_margin_m": 0.0}}
    old = ms.make_map(ms.flat, seed=26, per_cell=12)             # flat: any slope or height beside it is the roof's
    new = ms.make_map(ms.flat, seed=25, per_cell=12)
    x, y = new.cloud[:, 0], new.cloud[:, 1]
    gap = (x > 1.0) & (x < 1.5) & (np.abs(y) < 1.0)           # 2 cells wide along the roof's east edge
    new = dataclasses.replace(new, cloud=new.cloud[~gap])
    a = align_maps(old, new, conf)
    assert a.trustworthy, a.reason
    r = compute_change(old, new, a, conf)
    X, Y = old.dem.centres()
    beside = (X > 1.0) & (X < 1.5) & (np.abs(Y) < 1.0)
    assert np.isfinite(r.dod[beside]).any()                   # the gap was filled (from the ground)
    assert np.nanmax(np.abs(r.dod[beside])) < 0.05
    assert not r.changed.any() and r.fill_m3 == 0.0
    assert not r.slope_now_over_limit.any()
