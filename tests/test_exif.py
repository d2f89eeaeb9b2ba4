"""EXIF GPS reading (core/exif.py) on JPEGs written with the simulated camera's GPS segment."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from slopemap.core.exif import jpeg_size, parse_jpeg_gps, read_gps, with_gps_exif


def _jpeg() -> bytes:
    img = (np.random.default_rng(0).random((60, 80, 3)) * 255).astype(np.uint8)
    ok, buf = cv2.imencode(".jpg", img)
    assert ok
    return buf.tobytes()


@pytest.mark.parametrize("lat,lon,alt,rel", [(35.681236, 139.767125, 41.5, 30.1), (-33.8688, -70.6483, -12.25, None),
                                             (0.5, -0.25, 0.0, -2.0)])
def test_gps_round_trip(tmp_path, lat, lon, alt, rel):
    data = with_gps_exif(_jpeg(), lat, lon, alt, rel)
    p = tmp_path / "x.jpg"
    p.write_bytes(data)
    g = read_gps(p)
    assert g is not None
    assert g.lat == pytest.approx(lat, abs=1e-7) and g.lon == pytest.approx(lon, abs=1e-7)
    assert g.alt == pytest.approx(alt, abs=1e-4)
    assert g.rel_alt == (pytest.approx(rel, abs=0.005) if rel is not None else None)
    # The photo still decodes.
    assert cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR).shape == (60, 80, 3)


def test_no_exif_garbage_and_zero_fix_give_none():
    assert parse_jpeg_gps(_jpeg()) is None
    assert parse_jpeg_gps(b"not a jpeg at all") is None
    assert parse_jpeg_gps(with_gps_exif(_jpeg(), 0.0, 0.0, 10.0)) is None  # a camera without a fix
    # A cut EXIF segment: no prior, never an exception.
    data = with_gps_exif(_jpeg(), 10.0, 20.0, 5.0)
    i = data.index(b"Exif")
    assert parse_jpeg_gps(data[: i + 40]) is None


def test_image_folder_photos_get_their_gps_prior(tmp_path):
    from slopemap.pipeline.source import _exif_record

    p = tmp_path / "DJI_0001.JPG"
    p.write_bytes(with_gps_exif(_jpeg(), 47.1, 8.5, 512.0, 35.0))
    r = _exif_record(p, 0)
    assert r.has_gps and r.rel_alt_m == pytest.approx(35.0) and r.alt_amsl_m == pytest.approx(512.0)


def test_jpeg_size_from_the_header():
    data = with_gps_exif(_jpeg(), 10.0, 20.0, 5.0)
    assert jpeg_size(data) == (80, 60)
    ok, png = cv2.imencode(".png", np.zeros((5, 7), np.uint8))
    assert jpeg_size(png.tobytes()) is None and jpeg_size(b"") is None
