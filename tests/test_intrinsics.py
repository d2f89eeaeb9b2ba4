"""The camera's focal length from the photos' own metadata (pipeline/intrinsics.py, core/exif.py).

Small synthetic JPEGs with EXIF written by Pillow (and DJI XMP packets written by hand, as DJI
cameras do), read back through the real `exifread` path; the priority camera file > XMP >
CAMERA_INFORMATION > sensor table > focal-plane resolution > 35 mm equivalent > default.
"""

from __future__ import annotations

import io
import json
import math
import struct

import numpy as np
import pytest
from PIL import Image
from PIL.TiffImagePlugin import IFDRational

from slopemap.core import flight_record as fr
from slopemap.core.exif import parse_photo_meta, read_photo_meta, with_gps_exif
from slopemap.pipeline.errors import InputError
from slopemap.pipeline.intrinsics import focal_35mm_px, focal_from_photo, sensor_width_mm
from slopemap.pipeline.source import _camera_from_record, from_image_folder, photos_in_folder


def _jpeg(w: int = 400, h: int = 225, *, make=None, model=None, focal_mm=None, f35=None, plane_px_per_mm=None,
          exif_width=None, xmp: dict | None = None) -> bytes:
    img = Image.fromarray((np.random.default_rng(0).random((h, w, 3)) * 255).astype(np.uint8))
    ex = Image.Exif()
    if make:
        ex[0x010F] = make
    if model:
        ex[0x0110] = model
    e = ex.get_ifd(0x8769)
    if focal_mm is not None:
        e[0x920A] = IFDRational(int(round(focal_mm * 1000)), 1000)
    if f35 is not None:
        e[0xA405] = int(f35)
    if plane_px_per_mm is not None:
        e[0xA20E] = IFDRational(int(round(plane_px_per_mm * 1000)), 1000)
        e[0xA210] = 4  # millimetres
    if exif_width is not None:
        e[0xA002] = exif_width
    buf = io.BytesIO()
    img.save(buf, "JPEG", exif=ex.tobytes())
    data = buf.getvalue()
    return _with_xmp(data, xmp) if xmp else data


def _with_xmp(jpeg: bytes, fields: dict) -> bytes:
    """A DJI-style XMP APP1 segment (attributes in the drone-dji namespace) right after SOI."""
    attrs = " ".join(f'drone-dji:{k}="{v}"' for k, v in fields.items())
    packet = ('<?xpacket begin="\ufeff" id="W5M0MpCehiHzreSzNTczkc9d"?><x:xmpmeta xmlns:x="adobe:ns:meta/">'
              '<rdf:RDF xmlns:rdf="http://www.w3.org/1999/02/22-rdf-syntax-ns#"><rdf:Description rdf:about="DJI Meta Data" '
              f'xmlns:drone-dji="http://www.dji.com/drone-dji/1.0/" {attrs}/></rdf:RDF></x:xmpmeta>'
              '<?xpacket end="w"?>').encode("utf-8")
    payload = b"http://ns.adobe.com/xap/1.0/\0" + packet
    return jpeg[:2] + b"\xff\xe1" + struct.pack(">H", len(payload) + 2) + payload + jpeg[2:]


def test_sensor_table_focal_is_lens_over_sensor_width_times_long_side():
    meta = parse_photo_meta(_jpeg(make="DJI", model="FC300S", focal_mm=3.61, f35=20))
    assert (meta.make, meta.model, meta.focal_mm, meta.focal_35mm) == ("DJI", "FC300S", 3.61, 20.0)
    est = focal_from_photo(meta, 400, 225)
    assert est.source == "exif_sensor_table" and not est.known
    assert est.focal_px == pytest.approx(3.61 / 6.17 * 400)
    assert (est.cx, est.cy) == (200.0, 112.5)
    # Portrait photos: the long side still spans the sensor's width.
    assert focal_from_photo(meta, 225, 400).focal_px == pytest.approx(3.61 / 6.17 * 400)
    assert sensor_width_mm("Hasselblad", "L1D-20c") == 13.2 and sensor_width_mm("DJI", " fc300s ") == 6.17
    assert sensor_width_mm("Nobody", "X-1") is None and sensor_width_mm(None, None) is None


def test_35mm_equivalent_uses_the_cipa_diagonal():
    # 3:2 sensor: exactly f35 / 36 × width.
    assert focal_35mm_px(36.0, 300, 200) == pytest.approx(300.0)
    # 4:3 sensor: f35 / 43.27 × the diagonal (width × 1.25).
    assert focal_35mm_px(20.0, 400, 300) == pytest.approx(20.0 / math.hypot(36, 24) * 500.0)
    # 16:9 photo: a crop of a 4:3 sensor, so the same focal as the 4:3 photo of the same width.
    assert focal_35mm_px(20.0, 4000, 2250) == pytest.approx(focal_35mm_px(20.0, 4000, 3000))
    assert focal_35mm_px(20.0, 4000, 2250) == pytest.approx(2311, abs=1)  # brighton's FC300S: 2,340 by the lens
    est = focal_from_photo(parse_photo_meta(_jpeg(make="Acme", model="Unknown 1", focal_mm=5.0, f35=20)), 400, 225)
    assert est.source == "exif_35mm" and est.focal_px == pytest.approx(focal_35mm_px(20.0, 400, 225))


def test_focal_plane_resolution_is_rescaled_to_the_stored_width():
    # 8.8 mm lens on a 13.2 mm sensor, 4000 px at EXIF time, the file stored at 400 px.
    data = _jpeg(make="Acme", model="Unknown 2", focal_mm=8.8, plane_px_per_mm=4000 / 13.2, exif_width=4000)
    est = focal_from_photo(parse_photo_meta(data), 400, 225)
    assert est.source == "exif_focal_plane"
    assert est.focal_px == pytest.approx(8.8 / 13.2 * 400, rel=1e-4)


def test_dji_xmp_calibration_wins_over_exif():
    data = _jpeg(make="DJI", model="FC300S", focal_mm=3.61, f35=20,
                 xmp={"CalibratedFocalLength": "250.50", "CalibratedOpticalCenterX": "201.25",
                      "CalibratedOpticalCenterY": "110.75", "RelativeAltitude": "+39.80"})
    meta = parse_photo_meta(data)
    assert meta.xmp["RelativeAltitude"] == "+39.80"
    est = focal_from_photo(meta, 400, 225)
    assert (est.source, est.known) == ("xmp", True)
    assert (est.focal_px, est.cx, est.cy) == (250.5, 201.25, 110.75)
    # An implausible calibrated focal (a broken tag) falls through to the next source.
    bad = parse_photo_meta(_jpeg(make="DJI", model="FC300S", focal_mm=3.61, xmp={"CalibratedFocalLength": "1e9"}))
    assert focal_from_photo(bad, 400, 225).source == "exif_sensor_table"


def test_broken_xmp_and_missing_tags_give_no_estimate():
    meta = parse_photo_meta(_with_xmp(_jpeg(), {"CalibratedFocalLength": '"><broken'}))
    assert meta.xmp == {} and meta.focal_mm is None
    assert focal_from_photo(meta, 400, 225) is None
    assert parse_photo_meta(b"not a jpeg").focal_mm is None


def test_gps_and_relative_altitude_read_through_exifread(tmp_path):
    """The simulator's hand-written GPS segment, read back by exifread, with DJI's relative altitude."""
    data = with_gps_exif(_jpeg(make="DJI", model="FC300S", focal_mm=3.61), -33.8688, 151.2093, 41.5, 30.1)
    p = tmp_path / "a.jpg"
    p.write_bytes(data)
    m = read_photo_meta(p)
    assert m.gps.lat == pytest.approx(-33.8688, abs=1e-7) and m.gps.lon == pytest.approx(151.2093, abs=1e-7)
    assert m.gps.alt == pytest.approx(41.5, abs=1e-4) and m.gps.rel_alt == pytest.approx(30.1)


def _folder(tmp_path, data: bytes, n: int = 1):
    d = tmp_path / "photos"
    d.mkdir(parents=True)
    for i in range(n):
        (d / f"IMG_{i:04d}.JPG").write_bytes(data)
    return d


def test_folder_priority_camera_file_then_exif_then_default(tmp_path):
    d = _folder(tmp_path, _jpeg(make="DJI", model="FC300S", focal_mm=3.61, f35=20))
    notes: list[str] = []
    _, cam, _ = photos_in_folder(d, None, "OPENCV", notes)
    assert cam.source == "exif_sensor_table" and cam.focal_px == pytest.approx(3.61 / 6.17 * 400)
    assert any("exif_sensor_table" in n for n in notes)
    assert cam.to_json_dict()["source"] == "exif_sensor_table"
    camfile = tmp_path / "cam.toml"
    camfile.write_text("model = \"PINHOLE\"\nwidth = 400\nheight = 225\nparams = [300.0, 300.0, 200.0, 112.5]\n")
    _, cam, _ = photos_in_folder(d, camfile)
    assert (cam.source, cam.focal_px) == ("camera_file", 300.0)
    bare = _folder(tmp_path / "b", _jpeg())
    notes = []
    _, cam, _ = photos_in_folder(bare, None, "OPENCV", notes)
    assert cam.source == "default" and cam.focal_px == pytest.approx(480.0)
    assert any("guessed" in w for w in notes)
    with pytest.raises(InputError, match="no photo has a GPS position") as e:  # nothing would scale the map
        from_image_folder(bare)
    assert e.value.code == "no_scale"


def test_record_priority_camera_information_before_exif(tmp_path):
    photo = tmp_path / "IMG_0001.JPG"
    photo.write_bytes(_jpeg(make="DJI", model="FC300S", focal_mm=3.61, f35=20))
    info = json.dumps({"focal_length_mm": 4.0, "sensor_size_mm": [8.0, 4.5]})
    w: list[str] = []
    cam, _ = _camera_from_record(fr.CameraMetadata(information=info), 400, 225, None, "OPENCV", w, photo)
    assert (cam.source, cam.focal_px) == ("camera_information", pytest.approx(200.0))
    cam, _ = _camera_from_record(fr.CameraMetadata(), 400, 225, None, "OPENCV", w, photo)
    assert cam.source == "exif_sensor_table"
    calib = json.dumps({"model": "PINHOLE", "width": 400, "height": 225, "params": [310.0, 310.0, 200.0, 112.5]})
    cam, _ = _camera_from_record(fr.CameraMetadata(information=info, calibration=calib), 400, 225, None, "OPENCV", w,
                                 photo)
    assert (cam.source, cam.focal_px) == ("calibration", 310.0)
    cam, _ = _camera_from_record(fr.CameraMetadata(), 400, 225, None, "OPENCV", w, tmp_path / "missing.jpg")
    assert cam.source == "default"
