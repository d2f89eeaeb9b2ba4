"""Marker detection per photo: the downscaled search refined at full size, and the per-photo cache the
in-flight worker fills and the pipeline's markers stage reads."""

from __future__ import annotations

import json

import numpy as np


def _layout(d):
    from slopemap.pipeline.markers_layout import load_marker_layout

    return load_marker_layout(d / "markers.toml")


def test_downscaled_search_is_as_accurate_as_full_size(tiny):
    """Against the rendered truth: corners refined at full size after a search on a copy at 400 px
    (0.625 ×) are as close as the full-size detector's; the search may lose the smallest tags, never add."""
    from slopemap.pipeline.markers import detect_photo

    site, d = tiny
    layout = _layout(d)
    truth = json.loads((d / "truth.json").read_text())
    errors: dict[int, list] = {0: [], 400: []}
    for cam in truth["cameras"]:
        true = {m["id"]: np.asarray(m["corners_px"]) for m in cam["markers"]}
        full, _ = detect_photo(d / "photos" / cam["name"], layout, 0)
        small, _ = detect_photo(d / "photos" / cam["name"], layout, 400)
        assert set(small) <= set(full), cam["name"]
        for size, found in ((0, full), (400, small)):
            errors[size] += [np.linalg.norm(found[k] - 0.5 - true[k], axis=1) for k in found if k in true]
    full_err, small_err = np.concatenate(errors[0]), np.concatenate(errors[400])
    assert len(small_err) >= 0.6 * len(full_err)
    assert np.median(small_err) <= np.median(full_err) + 0.05 and np.median(small_err) < 0.4


def test_marker_cache_round_trip_and_damaged_entry(tiny, tmp_path):
    from slopemap.pipeline.markers import MarkerCache, detect_markers

    site, d = tiny
    layout = _layout(d)
    names = sorted(p.name for p in (d / "photos").iterdir())[:4]
    cache = MarkerCache(tmp_path / "markers")
    first = detect_markers(d / "photos", names, layout, cache=cache)
    entries = sorted((tmp_path / "markers").glob("*/*.json"))
    assert len(entries) == 4
    entries[0].write_text("{not json")  # damaged: searched again, never trusted
    again = detect_markers(d / "photos", names, layout, cache=cache)
    assert json.dumps(first.to_json_dict()["per_image"]) == json.dumps(again.to_json_dict()["per_image"])
    assert json.loads(entries[0].read_text())["found"]
    # Other settings (a different search size) are another entry, not a reuse.
    detect_markers(d / "photos", names[:1], layout, max_size=400, cache=cache)
    assert len(list((tmp_path / "markers").iterdir())) == 2
