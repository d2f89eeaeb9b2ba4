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


def _timed_jpeg(original: str | None = None, offset: str | None = None, gps: tuple | None = None,
                subsec: str | None = None, position: tuple | None = None) -> bytes:
    """A JPEG whose EXIF (written by Pillow, an independent writer) holds the times a camera writes."""
    import io

    from PIL import Image

    ex = Image.Exif()
    ex[0x010F] = "TestCam"
    exif_ifd = ex.get_ifd(0x8769)
    if original:
        exif_ifd[0x9003] = original                   # DateTimeOriginal
    if offset:
        exif_ifd[0x9011] = offset                     # OffsetTimeOriginal
    if subsec:
        exif_ifd[0x9291] = subsec                     # SubSecTimeOriginal
    if gps or position:
        lat, lon = position or (47.1, 8.5)
        g = ex.get_ifd(0x8825)
        g[0x0001], g[0x0002] = ("N" if lat >= 0 else "S"), (float(int(abs(lat))), 0.0, (abs(lat) % 1) * 3600)
        g[0x0003], g[0x0004] = ("E" if lon >= 0 else "W"), (float(int(abs(lon))), 0.0, (abs(lon) % 1) * 3600)
        g[0x0005], g[0x0006] = b"\x00", 200.0
    if gps:
        date, (h, m, s) = gps
        g[0x0007], g[0x001D] = (float(h), float(m), float(s)), date   # GPSTimeStamp (UTC), GPSDateStamp
    buf = io.BytesIO()
    Image.fromarray(np.zeros((16, 16, 3), np.uint8)).save(buf, format="JPEG", exif=ex)
    return buf.getvalue()


def _utc_ns(*ymdhms) -> int:
    from datetime import datetime, timezone

    return int(datetime(*ymdhms, tzinfo=timezone.utc).timestamp()) * 1_000_000_000


def test_photo_time_from_date_time_original_with_its_offset():
    from slopemap.core.exif import parse_photo_meta

    t = parse_photo_meta(_timed_jpeg("2016:06:23 16:31:59", "-05:00", subsec="25")).time
    assert t is not None and t.zone_known
    assert t.ns == _utc_ns(2016, 6, 23, 21, 31, 59) + 250_000_000
    assert "OffsetTimeOriginal" in t.source


def test_photo_time_from_gps_is_utc_and_preferred_over_the_camera_clock():
    from slopemap.core.exif import parse_photo_meta

    t = parse_photo_meta(_timed_jpeg("2016:06:23 16:31:59", gps=("2016:06:23", (21, 32, 1)))).time
    assert t is not None and t.zone_known and t.ns == _utc_ns(2016, 6, 23, 21, 32, 1) and "GPS" in t.source


def test_a_camera_clock_without_offset_is_local_time_of_unknown_zone():
    from slopemap.core.exif import parse_photo_meta

    t = parse_photo_meta(_timed_jpeg("2016:06:23 16:31:59")).time
    assert t is not None and not t.zone_known
    assert t.ns == _utc_ns(2016, 6, 23, 16, 31, 59)   # the clock's reading, kept as it is
    assert "DateTimeOriginal" in t.source and "no time zone" in t.source
    for bad in ("0000:00:00 00:00:00", "    :  :     :  :  ", "2016:13:45 99:00:00"):
        assert parse_photo_meta(_timed_jpeg(bad)).time is None
    assert parse_photo_meta(_jpeg()).time is None


def test_image_folder_photos_get_their_time(tmp_path):
    from slopemap.pipeline.source import _exif_record

    p = tmp_path / "DJI_0002.JPG"
    p.write_bytes(_timed_jpeg("2016:06:23 16:31:59", "+02:00"))
    assert _exif_record(p, 0).time_ns == _utc_ns(2016, 6, 23, 14, 31, 59)


def test_a_folder_run_knows_when_and_where_and_says_how_sure(tmp_path):
    """The folder's photos give the report its time (with where it came from) and `--site` its name."""
    import argparse

    from slopemap.pipeline.cli import _folder_input
    from slopemap.pipeline.confs import get_conf
    from slopemap.pipeline.report import flight_context

    for k, clock in enumerate(("2016:06:23 16:31:59", "2016:06:23 16:40:10", "2016:06:23 16:35:00")):
        lat, lon = 46.8423 + 1e-4 * k, -91.9945 + 1e-4 * k
        (tmp_path / f"DJI_{k:04d}.JPG").write_bytes(_timed_jpeg(clock, position=(lat, lon)))
    args = argparse.Namespace(images=str(tmp_path), markers=None, camera=None, climb_limit=None,
                              site="Brighton beach", site_description="the shore path")
    flight = _folder_input(args, None, get_conf("fast"))
    assert [im.has_gps for im in flight.images] == [True] * 3
    ctx = flight_context(flight)
    assert ctx["site"] == {"name": "Brighton beach", "description": "the shore path"}
    assert ctx["time"]["start_ns"] == _utc_ns(2016, 6, 23, 16, 31, 59)
    assert ctx["time"]["end_ns"] == _utc_ns(2016, 6, 23, 16, 40, 10)
    assert ctx["time"]["zone_known"] is False and "DateTimeOriginal" in ctx["time"]["source"]
    # The declination is looked up for the photos' date, not today's.
    from slopemap.pipeline import correction

    year = 2016 + (31 + 29 + 31 + 30 + 31 + 22) / 366
    assert correction._declination(flight) == pytest.approx(
        correction.correct.declination_deg(46.8424, -91.9944, 200.0, year), abs=0.01)
